"""Diagnosis of one run: collision, actuator fault or which sensor fault, and on which joint.

Owns the sensor-fault diagnosis of issue 16 and the verdict a campaign scores: from a run's
recorded streams (the ``ClosedLoop`` columns, the same from ``sim.closed_loop.simulate`` and
``sim.batch``) it runs causal plausibility monitors on what the FPGA sees, then, for an alarm
the monitors do not explain, the observer's own collision / actuator-fault diagnosis
(``MomentumObserver.diagnose`` on the recorded history, ``load_history``).  It must not
simulate.

Monitors (each names its joint; the first to trip wins):

* **ADC saturated**: a current code at 0 or full scale (the front end's ``saturated`` flag).
* **ADC stuck**: the same code for :data:`STUCK_SAMPLES` samples in a row: the Hall noise
  (several LSB rms) makes that improbable (≈ 0.07^9 per sample) for a working converter.
* **Encoder count loss**: the count difference over a period disagrees with the edge-timed
  velocity (measured from the same edges' timestamps) by more than :data:`ENCODER_JUMP_COUNTS`
  — missed edges move the count, not the edge timing (on the hardware the front end's illegal-
  transition counter flags the same event).
* **Current sensor offset / gain**: the FPGA computes each drive's current command; the measured
  current of sample k must equal the command of sample k−1 (the drives' current loops settle in
  ≈ 0.1 ms ≪ 1 ms) within the sensor's noise.  A mean error over :data:`CURRENT_WINDOW` samples
  above :data:`CURRENT_SIGMAS` standard errors flags it; an offset (constant error) and a gain
  drift (error proportional to the current) are told apart by which of the two fits the error
  over the following :data:`CURRENT_FIT_S` better.

A torque loss leaves all of them quiet (the drive's current is right, its torque is not): the
observer's ``diagnose`` then separates it from a collision by fitting the residual history.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jointguard.sim.closed_loop import DIAGNOSIS_DELAY_S, DIAGNOSIS_SPAN_S
from jointguard.sim.dynamics import Dynamics
from jointguard.sim.observer import MomentumObserver
from jointguard.sim.observer_config import ObserverConfig
from jointguard.sim.robot import Robot
from jointguard.sim.sensors import CurrentDecoder, EncoderQuantizer

__all__ = ["RunDiagnosis", "Diagnoser", "STUCK_SAMPLES", "ENCODER_JUMP_COUNTS", "CURRENT_WINDOW", "CURRENT_SIGMAS",
           "CURRENT_FIT_S"]

#: Identical ADC codes in a row that mean a stuck converter.
STUCK_SAMPLES = 10
#: Counts by which a period's count difference may differ from velocity × period.
ENCODER_JUMP_COUNTS = 20.0
#: Samples averaged by the current-consistency monitor, and its level in standard errors.
CURRENT_WINDOW = 32
CURRENT_SIGMAS = 6.0
#: How long after the current monitor trips the offset/gain fit looks (s).
CURRENT_FIT_S = 1.0


@dataclass(frozen=True)
class RunDiagnosis:
    """``kind``: one of ``host_tools.campaign_families.DIAGNOSIS_CLASSES``; ``joint``: 1-based
    joint of a fault or link of a collision (None for "none"); ``alarm_s``: when the first alarm
    (observer stop or monitor) rose (s, None without one); ``monitor_s``: the monitors' first
    trip (s, None); ``reason``: one line."""

    kind: str
    joint: int | None
    alarm_s: float | None
    monitor_s: float | None
    reason: str


def _first_run(mask: np.ndarray, length: int) -> int | None:
    """First index at which ``mask`` has been True for ``length`` samples in a row (1-D)."""
    if length <= 1:
        hits = np.flatnonzero(mask)
        return int(hits[0]) if hits.size else None
    run = np.convolve(mask.astype(np.int64), np.ones(length, dtype=np.int64), mode="full")[: mask.size]
    hits = np.flatnonzero(run >= length)
    return int(hits[0]) if hits.size else None


class Diagnoser:
    """The monitors and the observer's diagnosis for one robot and observer configuration."""

    def __init__(self, robot: Robot, config: ObserverConfig, dynamics: Dynamics | None = None, **diagnose_options):
        self.robot, self.config = robot, config
        #: keyword arguments of ``MomentumObserver.diagnose`` (fit_r2, decisive_ratio, ...)
        self.diagnose_options = {"window_s": 0.5, **diagnose_options}
        self.dynamics = dynamics or Dynamics(robot)
        self.n = robot.n_dof
        self.period = config.sample_period_s
        decoder = CurrentDecoder.from_robot(robot)
        self._apc = decoder.gain * decoder.amps_per_code
        self._zero_code = decoder.zero_code
        self._max_code = decoder.max_code
        self._cpr = EncoderQuantizer.from_robot(robot)._counts_per_rad
        sensors = [j.current_sensor for j in robot.joints]
        noise_a = np.array([s.noise_v_rms / s.sensitivity_v_a for s in sensors])
        #: standard deviation of one current sample (A): the Hall noise and the ADC's quantization
        self.current_sigma_a = np.sqrt(noise_a ** 2 + self._apc ** 2 / 12.0)
        self._observer = MomentumObserver.from_config(robot, self.dynamics, config)

    # ----------------------------------------------------------------- monitors
    def codes(self, current_meas_a: np.ndarray) -> np.ndarray:
        """The ADC codes behind decoded currents (the decoder is affine: exact to rounding)."""
        return np.rint(current_meas_a / self._apc + self._zero_code).astype(np.int64)

    def monitors(self, series: dict) -> list[tuple[int, int, str]]:
        """Every monitor's first trip: ``[(tick, joint 0-based, kind), ...]`` sorted by tick."""
        trips = []
        codes = self.codes(series["current_meas_a"])
        ticks = codes.shape[0]
        for j in range(self.n):
            k = _first_run((codes[:, j] <= 0) | (codes[:, j] >= self._max_code[j]), 1)
            if k is not None:
                trips.append((k, j, "adc_saturated"))
            same = np.concatenate([[False], codes[1:, j] == codes[:-1, j]])
            k = _first_run(same, STUCK_SAMPLES - 1)
            if k is not None:
                trips.append((k, j, "adc_stuck"))
        if ticks >= 2:
            counts = series["q_meas_rad"] * self._cpr
            jump = np.abs(np.diff(counts, axis=0) - series["qd_est_rad_s"][1:] * self.period * self._cpr)
            for j in range(self.n):
                hits = np.flatnonzero(jump[:, j] > ENCODER_JUMP_COUNTS)
                if hits.size:
                    trips.append((int(hits[0]) + 1, j, "encoder_loss"))
            error = series["current_meas_a"][1:] - series["current_cmd_a"][:-1]
            window = CURRENT_WINDOW
            if error.shape[0] >= window:
                kernel = np.ones(window) / window
                level = CURRENT_SIGMAS * self.current_sigma_a / np.sqrt(window)
                for j in range(self.n):
                    mean = np.convolve(error[:, j], kernel, mode="valid")
                    hits = np.flatnonzero(np.abs(mean) > level[j])
                    if hits.size:
                        trips.append((int(hits[0]) + window, j, "current"))
        return sorted(trips)

    def _current_kind(self, series: dict, tick: int, joint: int) -> str:
        """Offset or gain: which explains the current error after the trip better."""
        span = int(round(CURRENT_FIT_S / self.period))
        # from the trip on: every sample there is after the fault's onset (the window before may not be)
        start = max(1, tick)
        stop = min(series["current_meas_a"].shape[0], tick + span)
        if stop - start < 2:
            start = max(1, stop - CURRENT_WINDOW)
        error = series["current_meas_a"][start:stop, joint] - series["current_cmd_a"][start - 1:stop - 1, joint]
        command = series["current_cmd_a"][start - 1:stop - 1, joint]
        offset_ss = float(np.sum((error - error.mean()) ** 2))
        denominator = float(command @ command)
        gain = float(command @ error) / denominator if denominator > 0 else 0.0
        gain_ss = float(np.sum((error - gain * command) ** 2))
        return "current_offset" if offset_ss <= gain_ss else "current_gain"

    # ----------------------------------------------------------------- verdict
    def diagnose(self, series: dict, onset_s: float | None = None, trips=None) -> RunDiagnosis:
        """The verdict on one run (module docstring).  Alarms before ``onset_s`` are false
        alarms, not diagnosed: the first alarm at or after the onset is (the whole run without
        an onset).  ``trips``: :meth:`monitors` of the series, if already computed."""
        t = series["t_s"]
        start = int(np.searchsorted(t, onset_s - 1e-12)) if onset_s is not None else 0
        trips = [trip for trip in (self.monitors(series) if trips is None else trips) if trip[0] >= start]
        stop = np.asarray(series["stop"])
        # the observer's first alarm at or after the onset: a collision flag (latched stop) rising
        collision = np.asarray(series["collision_flag"]).any(axis=1)
        alarms = np.flatnonzero(collision[start:])
        stop_tick = int(alarms[0]) + start if alarms.size else None
        if stop_tick is None and stop[start:].any():
            stop_tick = int(np.argmax(stop[start:])) + start
        monitor_s = float(t[trips[0][0]]) if trips else None
        if trips:
            tick, joint, kind = trips[0]
            if stop_tick is None or tick <= stop_tick + int(round(0.05 / self.period)):
                if kind == "current":
                    kind = self._current_kind(series, tick, joint)
                alarm = min(tick, stop_tick) if stop_tick is not None else tick
                return RunDiagnosis(kind, joint + 1, float(t[alarm]), monitor_s,
                                    f"{kind} monitor of joint {joint + 1} tripped at {t[tick]:.3f} s")
        if stop_tick is None:
            return RunDiagnosis("none", None, None, monitor_s, "no alarm")
        residual = series["residual_nm"]
        decide = min(residual.shape[0] - 1, stop_tick + int(round(DIAGNOSIS_DELAY_S / self.period)))
        flagged = np.flatnonzero(np.abs(residual[decide]) > self.config.contact_threshold_nm)
        if flagged.size == 0:
            decide = stop_tick
            flagged = np.flatnonzero(np.abs(residual[decide]) > self.config.contact_threshold_nm)
        alarm_s = float(t[stop_tick])
        if flagged.size >= 2:
            link = int(flagged[-1]) + 1
            return RunDiagnosis("collision", link, alarm_s, monitor_s,
                                f"residuals on joints {(flagged + 1).tolist()}: a contact on link {link}")
        observer = self._observer
        torque = series["current_meas_a"] * self.robot.torque_per_amp()
        # as the loop does (sim.closed_loop): every 10 ms from DIAGNOSIS_DELAY_S after the alarm, for
        # at most DIAGNOSIS_SPAN_S; here it also waits out ambiguous verdicts (more history decides)
        last = min(residual.shape[0] - 1, stop_tick + int(round(DIAGNOSIS_SPAN_S / self.period)))
        step = max(1, int(round(0.01 / self.period)))
        verdict = None
        for at in range(decide, last + 1, step):
            observer.load_history(residual[: at + 1], torque[: at + 1], series["q_meas_rad"][: at + 1])
            attempt = observer.diagnose(contact_points=self.robot.contact_points, **self.diagnose_options)
            if attempt.kind == "none":
                continue
            verdict = attempt
            if not attempt.ambiguous:
                break
        if verdict is None:
            verdict = attempt
        if verdict.kind == "actuator_fault":
            return RunDiagnosis("actuator_fault", int(verdict.actuator) + 1, alarm_s, monitor_s, verdict.reason)
        if verdict.kind == "collision":
            return RunDiagnosis("collision", int(verdict.link) + 1, alarm_s, monitor_s, verdict.reason)
        return RunDiagnosis("collision", int(flagged[-1]) + 1 if flagged.size else None, alarm_s, monitor_s,
                            "alarm without a residual above the contact level at the decision: " + verdict.reason)
