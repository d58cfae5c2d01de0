"""Diagnosis of one run: collision, actuator fault or which sensor fault, and on which joint.

Owns the sensor-fault diagnosis of issue 16 and the verdict a campaign scores: from a run's
recorded streams (the ``ClosedLoop`` columns, the same from ``sim.closed_loop.simulate`` and
``sim.batch``) it runs causal plausibility monitors on what the FPGA sees, then, for an alarm
the monitors do not explain, a collision / actuator-fault diagnosis of the residual history
(:meth:`Diagnoser.explain`; the in-loop ``MomentumObserver.diagnose`` is not used: it read the
ties between a torque loss and a constant force as collisions).  It must not simulate.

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

A torque loss leaves all of them quiet (the drive's current is right, its torque is not).  An
alarm of the observer that no monitor explains is then a collision or an actuator fault, told
apart by which model of the disturbance explains the residual history (:meth:`Diagnoser.explain`):

* **torque loss** of joint j (De Luca & Mattone 2003): the drive delivers (1 − α)·τ_m,j, so the
  disturbance is ``d = −α·τ_m,j·e_j`` — on joint j alone, proportional to that joint's motor
  torque and following it over time (1 parameter, 0 < α <= 1);
* **contact** at one of the robot's ``[contact_points]``: ``d = J_c(q)ᵀF`` on every joint up to
  the link, through the contact Jacobian, whatever the motor torques do, with F constant (3
  parameters), changing linearly over the window (6: a spring being compressed), or constant
  until the contact ended (4: the arm bounced off or the reaction backed it away — a hand's
  impact is a pulse of a few ms, after which the residual only decays).  A passive object only
  pushes back against the motion that runs into it, so a fitted force with a component along
  the point's velocity at the onset (joints inside the rest band counted still) is no contact
  at that point (a person pushing a moving arm from behind would be misread: the campaign's
  contacts are all the arm running into something).

Both are regressions of the residual after the onset (in the residual domain, through the
observer's own lag, as ``MomentumObserver._hypothesis_fits``), weighted per joint by the contact
level.  A joint at rest under the observer's stiction rule has its torques taken up by the
friction model (``sim.friction``), so a hypothesis acts there only while the joint moves.  The
models are compared by the Bayesian information criterion with the effective number of samples
of a low-passed signal (one per observer time constant 1/K and joint), so a 3- or 6-parameter
contact must explain the data clearly better than the 1-parameter torque loss to win, and an
exact tie goes to the simpler model.  A joint that stays below its contact level and runs at or
below its Stribeck velocity in the window (the move's end, a reversal: where the friction model
is least accurate) carries model error, not the disturbance: fitting it earns no credit.  A
torque loss is an exact model of the residual, so what it leaves must also be consistent with
the same run's collision-free residual (its mean square per joint over the motion before the
onset): a chi-square test with the window's effective samples at
:data:`NOISE_TEST_PROBABILITY`; when it fails, no model explains the alarm and the reading is the
safe one, a collision.

The window: from the onset (the last sample with every residual below :data:`QUIET_FRACTION` of
its contact level) — or, when the alarmed joints had an earlier excursion above that level
lasting the residual's half-life (ln 2 time constants) within
:data:`EXPLAIN_HISTORY_S` (a hand's first impacts, after
which the residual fell back), from before that excursion: a torque loss cannot make a
disturbance come and go while its motor torque stays — to one time constant after the alarm, or
up to :data:`EXPLAIN_AFTER_MAX_TIME_CONSTANTS` while every joint moving faster than its Stribeck
velocity at the alarm still does.  After the alarm the reaction changes the motor torques
(zero-g: gravity compensation), which a torque loss follows and a contact force does not;
slower, the arm braking through zero velocity, the friction model's error dominates.
"""

from __future__ import annotations

from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

from jointguard.sim.dynamics import Dynamics
from jointguard.sim.observer import MomentumObserver
from jointguard.sim.observer_config import ObserverConfig
from jointguard.sim.robot import Robot
from jointguard.sim.sensors import CurrentDecoder, EncoderQuantizer

__all__ = ["RunDiagnosis", "Hypothesis", "Explanation", "Diagnoser", "STUCK_SAMPLES", "ENCODER_JUMP_COUNTS",
           "CURRENT_WINDOW", "CURRENT_SIGMAS", "EXPLAIN_AFTER_TIME_CONSTANTS", "EXPLAIN_AFTER_MAX_TIME_CONSTANTS",
           "EXPLAIN_HISTORY_S", "QUIET_FRACTION", "EXCURSION_TIME_CONSTANTS", "NOISE_TEST_PROBABILITY"]

#: Identical ADC codes in a row that mean a stuck converter.
STUCK_SAMPLES = 10
#: Counts by which a period's count difference may differ from velocity × period.
ENCODER_JUMP_COUNTS = 20.0
#: Samples averaged by the current-consistency monitor, and its level in standard errors.
CURRENT_WINDOW = 32
CURRENT_SIGMAS = 6.0
#: The observer alarm's window ends this many observer time constants (1/K) after the alarm.
EXPLAIN_AFTER_TIME_CONSTANTS = 1.0
#: ... or later, up to this many, while every joint moving at the alarm still moves faster than
#: its Stribeck velocity (the reaction changes the motor torques there, a contact force does not
#: follow them; slower, the friction model is least accurate).
EXPLAIN_AFTER_MAX_TIME_CONSTANTS = 4.0
#: A torque loss is rejected when what it leaves exceeds the collision-free level by more than
#: chance would at this probability (chi-square with the window's effective samples).
NOISE_TEST_PROBABILITY = 0.01
#: Longest history before the alarm that the window holds (s).
EXPLAIN_HISTORY_S = 0.5
#: The onset of the disturbance: the last sample with every residual below this share of its
#: contact level.
QUIET_FRACTION = 0.5
#: An excursion above the quiet level that lasts this many observer time constants (ln 2: the
#: half-life of the residual after a pulse) is a disturbance, not a noise spike.
EXCURSION_TIME_CONSTANTS = float(np.log(2.0))
#: Unexplained residual below 1 % of the contact level (rms) is noise (as ``MomentumObserver.diagnose``).
_FLOOR = 0.01
#: Candidate end samples of a contact that ended within the window (evenly spread).
_END_CANDIDATES = 40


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


@dataclass(frozen=True)
class Hypothesis:
    """One model of the disturbance behind an observer alarm, fitted to the window.

    ``kind``: ``"torque_loss"`` or ``"contact"``; ``joint``: 0-based joint of the loss, or link
    index of the contact point ``point``; ``parameters``: α, or the force (N, base frame): F, F at
    the start and its change over the window, or F and when the contact ended (s after the
    window's start); ``unexplained``: the weighted residual sum of
    squares left (per joint in units of its contact level, squared); ``score``: the Bayesian
    information criterion (lower is better)."""

    kind: str
    joint: int
    point: str | None
    parameters: tuple
    unexplained: float
    score: float


@dataclass(frozen=True)
class Explanation:
    """:meth:`Diagnoser.explain`'s result: every hypothesis (best first), the window
    ``[start, stop]`` (ticks), the weighted residual energy in it, the run's collision-free
    residual level over the same samples (``noise``, same units) and the most a torque loss may
    leave (``noise_limit``: ``noise`` times the chi-square ratio at
    :data:`NOISE_TEST_PROBABILITY`)."""

    hypotheses: tuple
    start: int
    stop: int
    energy: float
    noise: float
    noise_limit: float

    @property
    def best(self) -> Hypothesis:
        return self.hypotheses[0]

    def torque_loss(self) -> Hypothesis | None:
        """The torque loss, when it is the best model and what it leaves passes the chi-square
        test against the collision-free level (``noise_limit``); else None (then a contact is the
        reading)."""
        best = self.best
        return best if best.kind == "torque_loss" and best.unexplained <= self.noise_limit else None

    def contact(self) -> Hypothesis | None:
        """The best contact hypothesis, None without contact points."""
        return next((h for h in self.hypotheses if h.kind == "contact"), None)


def _first_run(mask: np.ndarray, length: int) -> int | None:
    """First index at which ``mask`` has been True for ``length`` samples in a row (1-D)."""
    if length <= 1:
        hits = np.flatnonzero(mask)
        return int(hits[0]) if hits.size else None
    run = np.convolve(mask.astype(np.int64), np.ones(length, dtype=np.int64), mode="full")[: mask.size]
    hits = np.flatnonzero(run >= length)
    return int(hits[0]) if hits.size else None


def _chi_square_ratio(dof: float) -> float:
    """χ²_p(ν)/ν at :data:`NOISE_TEST_PROBABILITY` p (upper tail) for ν = ``dof`` (at least
    1): the Wilson–Hilferty approximation (within a few % for ν >= 1), so that no statistics
    package is needed; 1.0 when the probability is 0 (the strict test)."""
    if NOISE_TEST_PROBABILITY <= 0.0:
        return 1.0
    z = NormalDist().inv_cdf(1.0 - NOISE_TEST_PROBABILITY)
    nu = max(float(dof), 1.0)
    return max(1.0 - 2.0 / (9.0 * nu) + z * np.sqrt(2.0 / (9.0 * nu)), 0.0) ** 3


class Diagnoser:
    """The monitors and the observer's diagnosis for one robot and observer configuration."""

    def __init__(self, robot: Robot, config: ObserverConfig, dynamics: Dynamics | None = None):
        self.robot, self.config = robot, config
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
        observer = MomentumObserver.from_config(robot, self.dynamics, config)
        #: the observer's discrete pole per joint: r_k = pole·r_{k−1} + (1 − pole)·d_k
        self._pole = observer.discrete_pole
        self._contact_nm = np.asarray(config.contact_threshold_nm, dtype=float)
        friction = observer.friction
        self._rest_band = (np.asarray(friction.zero_velocity_band_rad_s, dtype=float)
                           if friction is not None and observer.rest_friction == "stiction" else None)
        self._torque_per_amp = robot.torque_per_amp()
        self._points = [(name, int(link), self.dynamics.point_kinematics(int(link), point, raw=True))
                        for name, (link, point) in sorted(robot.contact_points.items())]
        time_constant = 1.0 / (float(np.min(config.gain_per_s)) * self.period)
        self._after = max(1, int(round(EXPLAIN_AFTER_TIME_CONSTANTS * time_constant)))
        self._excursion = max(1, int(round(EXCURSION_TIME_CONSTANTS * time_constant)))
        self._after_max = max(self._after, int(round(EXPLAIN_AFTER_MAX_TIME_CONSTANTS * time_constant)))
        self._stribeck = (np.asarray(friction.stribeck_velocity_rad_s, dtype=float) if friction is not None
                          else np.zeros(self.n))
        self._history = max(2, int(round(EXPLAIN_HISTORY_S / self.period)))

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
        """Offset or gain: which explains the current error from the trip to the end of the record
        better.  The two differ only where the command changes (an offset is the same error at any
        current, a gain error follows the current), so the fit takes every sample it has: a
        shorter window (it was 1 s) named 4 % of the UR5's gain drifts offsets, on joints whose
        command hardly changed in that second."""
        # from the trip on: every sample there is after the fault's onset (the window before may not be)
        start = max(1, tick)
        stop = series["current_meas_a"].shape[0]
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
        explanation = self.explain(series, stop_tick)
        alarm_s = float(t[stop_tick])
        loss = explanation.torque_loss()
        if loss is not None:
            return RunDiagnosis("actuator_fault", loss.joint + 1, alarm_s, monitor_s,
                                f"joint {loss.joint + 1}'s residual follows its motor torque: a torque loss "
                                f"alpha = {loss.parameters[0]:.2f} explains it best (unexplained "
                                f"{loss.unexplained:.3g} <= collision-free limit {explanation.noise_limit:.3g})")
        contact = explanation.contact()
        if contact is not None:
            why = ("a contact explains it best" if explanation.best.kind == "contact" else
                   f"no torque loss explains it down to the collision-free level ({explanation.best.unexplained:.3g} > "
                   f"{explanation.noise_limit:.3g})")
            return RunDiagnosis("collision", contact.joint + 1, alarm_s, monitor_s,
                                f"{why}: a contact at '{contact.point}' on link {contact.joint + 1}")
        residual = series["residual_nm"][explanation.start:explanation.stop + 1]
        flagged = np.flatnonzero((np.abs(residual) > self._contact_nm).any(axis=0))
        link = int(flagged[-1]) + 1 if flagged.size else None
        return RunDiagnosis("collision", link, alarm_s, monitor_s,
                            "no torque loss explains the residual and the robot has no contact points: a collision"
                            + (f" on link {link} (the last joint above its contact level)" if link else ""))

    # ----------------------------------------------------------------- collision or actuator fault
    def _lag(self, inputs: np.ndarray) -> np.ndarray:
        """The observer's lag of ``inputs`` (m, n, ...) from a zero state: the residual a
        disturbance ``inputs`` alone would leave."""
        pole = self._pole.reshape((-1,) + (1,) * (inputs.ndim - 2))
        out = np.empty_like(inputs)
        state = np.zeros(inputs.shape[1:])
        for k in range(inputs.shape[0]):
            state = pole * state + (1.0 - pole) * inputs[k]
            out[k] = state
        return out

    def explain(self, series: dict, alarm_tick: int) -> Explanation:
        """Fit the torque-loss and contact models (module docstring) to the residual around the
        observer alarm at ``alarm_tick``, over the window of the module docstring (from the
        onset, or before an earlier excursion of the alarmed joints, at most
        :data:`EXPLAIN_HISTORY_S` back, to one to :data:`EXPLAIN_AFTER_MAX_TIME_CONSTANTS` time
        constants after the alarm).  ``series`` needs ``residual_nm``, ``current_meas_a``,
        ``q_meas_rad`` and ``qd_est_rad_s``."""
        residual = np.asarray(series["residual_nm"], dtype=float)
        ticks, n = residual.shape
        if not 0 <= alarm_tick < ticks:
            raise ValueError(f"alarm tick {alarm_tick}; expected 0..{ticks - 1}")
        level = self._contact_nm
        quiet = np.flatnonzero(np.all(np.abs(residual[:alarm_tick + 1]) < QUIET_FRACTION * level, axis=1))
        start = min(max(int(quiet[-1]) if quiet.size else 0, alarm_tick - self._history), max(alarm_tick - 1, 0))
        # an earlier excursion within the history (a hand's first impacts, after which the residual
        # fell back below the quiet level): the window starts before it, so that a model must also
        # explain that the disturbance came and went (a torque loss cannot, its motor torque stayed)
        first = max(0, alarm_tick - self._history)
        alarmed = np.abs(residual[alarm_tick]) >= QUIET_FRACTION * level
        loud = np.any(np.abs(residual[first:start + 1, alarmed]) >= QUIET_FRACTION * level[alarmed], axis=1)
        held = np.flatnonzero(np.convolve(loud.astype(np.int64), np.ones(self._excursion, dtype=np.int64),
                                          mode="valid") >= self._excursion)
        if held.size:
            calm = np.flatnonzero(~loud[:int(held[0])])
            if calm.size:
                start = first + int(calm[-1])
        stop = min(ticks - 1, alarm_tick + self._after)
        velocity = np.asarray(series["qd_est_rad_s"], dtype=float)
        if self._after_max > self._after:
            fast = np.abs(velocity[alarm_tick]) > self._stribeck
            later = velocity[alarm_tick + 1:min(ticks, alarm_tick + self._after_max + 1)]
            slowed = np.flatnonzero((np.abs(later[:, fast]) <= self._stribeck[fast]).any(axis=1))
            if fast.any():
                stop = max(stop, min(ticks - 1, alarm_tick + (int(slowed[0]) if slowed.size else later.shape[0])))
        if stop <= start:
            raise ValueError(f"alarm tick {alarm_tick} of {ticks}: no history to explain")
        m = stop - start
        rows = slice(start + 1, stop + 1)
        steps = np.arange(1, m + 1)[:, None]
        # the residual after the onset minus the free decay of its value at the onset
        y = (residual[rows] - self._pole[None, :] ** steps * residual[start][None, :]) / level
        energy = float(np.sum(y * y))
        band = self._rest_band if self._rest_band is not None else np.zeros(n)
        # the run's collision-free residual level: its mean square over the motion before the onset
        before = residual[:start][(np.abs(velocity[:start]) > band).any(axis=1)] / level
        variance = np.maximum(np.mean(before * before, axis=0) if before.size else 0.0, _FLOOR ** 2)
        noise = m * float(np.sum(variance))
        if self._rest_band is not None:
            moving = np.abs(velocity[rows]) > self._rest_band
        else:
            moving = np.ones((m, n), dtype=bool)
        torque = np.asarray(series["current_meas_a"], dtype=float)[rows] * self._torque_per_amp
        q = np.asarray(series["q_meas_rad"], dtype=float)[rows]
        ramp = (np.arange(1, m + 1) / m)[:, None, None]
        columns = [(-torque * moving)[:, :, None]]
        for _, _, kinematics in self._points:
            jac_t = np.empty((m, n, 3))
            for k in range(m):
                jac_t[k] = np.asarray(kinematics(list(q[k]))[3:]).reshape(3, n).T
            jac_t *= moving[:, :, None]
            columns += [jac_t, jac_t * ramp]
        lagged = self._lag(np.concatenate(columns, axis=2)) / level[None, :, None]
        samples = m * n
        effective = max(1.0, m * float(np.sum(1.0 - self._pole)))
        floor = samples * _FLOOR ** 2

        column_energy = np.sum(y * y, axis=0)
        # a joint that stays below its contact level and runs at or below its Stribeck velocity
        # somewhere in the window (the motion's end, a reversal) carries the friction model's error,
        # not the disturbance's: a model that fits it there (a contact's force has the freedom to)
        # earns no credit for that, and doing worse there still costs
        slow = np.any(np.abs(velocity[start:stop + 1]) <= self._stribeck, axis=0)
        quiet_joint = (np.max(np.abs(residual[start:stop + 1]), axis=0) < level) & slow
        credit_floor = np.where(quiet_joint, column_energy, 0.0)

        def score(per_joint, count):
            unexplained = float(np.sum(np.maximum(per_joint, credit_floor)))
            return effective * float(np.log(max(unexplained, floor) / samples)) + count * float(np.log(effective))

        hypotheses = []
        loss = lagged[:, :, 0]
        for j in range(n):
            x, target = loss[:, j], y[:, j]
            xx = float(x @ x)
            # least squares under the constraint 0 <= alpha <= 1 (a drive cannot invert or amplify its torque)
            alpha = min(max(float(x @ target) / xx, 0.0), 1.0) if xx > 0 else 0.0
            left = target - alpha * x
            per_joint = column_energy.copy()
            per_joint[j] = float(left @ left)
            hypotheses.append(Hypothesis("torque_loss", j, None, (alpha,), float(per_joint.sum()), score(per_joint, 1)))
        flat = y.reshape(-1)
        # the free decay after a sample: powers[i, j] = pole_j^(i + 1)
        powers = self._pole[None, :] ** np.arange(1, m + 1)[:, None]
        ends = range(1, m, max(1, m // _END_CANDIDATES))
        # the arm's motion at the onset: joints inside the rest band count as still
        approach = np.where(moving[0], velocity[start + 1], 0.0)
        for p, (name, link, kinematics) in enumerate(self._points):
            block = lagged[:, :, 1 + 6 * p: 7 + 6 * p]
            point_velocity = np.asarray(kinematics(list(q[0]))[3:]).reshape(3, n) @ approach
            fits = []
            for count in (3, 6):
                regressors = block[:, :, :count].reshape(samples, count)
                force, *_ = np.linalg.lstsq(regressors, flat, rcond=None)
                left = regressors @ force - flat
                fits.append((np.sum(left.reshape(m, n) ** 2, axis=0), count, tuple(np.round(force, 6))))
            # a contact that ended at sample e (the arm bounced off or the reaction backed it away):
            # a constant force before, none after, so the residual then decays freely
            constant = block[:, :, :3]
            for end in ends:
                regressors = np.concatenate([constant[:end], constant[end - 1][None] * powers[:m - end, :, None]])
                regressors = regressors.reshape(samples, 3)
                force, *_ = np.linalg.lstsq(regressors, flat, rcond=None)
                left = regressors @ force - flat
                fits.append((np.sum(left.reshape(m, n) ** 2, axis=0), 4,
                             tuple(np.round(force, 6)) + (round((end - 1) * self.period, 6),)))
            for per_joint, count, parameters in fits:
                mean_force = np.asarray(parameters[:3]) + (np.asarray(parameters[3:6]) / 2 if count == 6 else 0.0)
                if float(mean_force @ point_velocity) > 0.0:
                    # a passive object only pushes back against the motion that runs into it: a force
                    # along the point's own motion at the onset is no contact at that point
                    continue
                hypotheses.append(Hypothesis("contact", link, name, parameters, float(per_joint.sum()),
                                             score(per_joint, count)))
        hypotheses.sort(key=lambda h: (h.score, h.kind != "torque_loss"))
        return Explanation(tuple(hypotheses), start, stop, energy, noise, noise * _chi_square_ratio(effective - 1.0))
