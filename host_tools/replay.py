"""Replay: the observers run over a recorded trajectory (``jointguard replay``).

Owns running the float observer or the bit-exact model over a ``host_tools.logs.JointLog``, the
test-torque injection (:class:`Injection`) and the replay's summary (detections, false alarms,
residual statistics per joint).  It holds no observer arithmetic (``sim.observer``,
``host_tools.bitexact``) and does not parse logs (``host_tools.logs``).

What the observers see
----------------------
* τ_m per sample: the logged currents × n·T_c (the robot's drive data), or the logged joint
  torques, minus the injected test torque.  Each sample's τ_m is taken as held over the step
  that ends at its time stamp (``sim.observer``'s convention).
* q: the logged positions.  q̇: the logged velocities; without them, the front end's estimate,
  the position difference over each step (the mean velocity over the step; the first row gets
  the first step's).
* **float** (:func:`replay`, ``observer="float"``): :meth:`MomentumObserver.update_logged` on
  every row after the first, with the row's own Δt (the exact discretization over each step;
  no resampling).  It starts at row 0 with r = 0 and p(0) from row 0's q and q̇.
* **fixed**: the engine runs at one fixed rate (``config.update_hz``), so the log is
  **resampled** to that grid first: positions interpolated linearly and rounded to encoder
  counts, velocities interpolated (or, without logged velocities, the count difference per
  period), τ_m held from the row that ends the step containing the grid instant.  The summary
  says so (``resampled_to_hz``) and gives the largest difference to the float observer fed with
  the same resampled, quantized inputs, against the compiler's error bound.

Injection ("what would it have detected")
-----------------------------------------
A test torque τ_inj(t) on one joint (step, ramp or pulse) is added as an external torque with
the logged motion unchanged: the drives would then have needed ``τ_m − τ_inj``, so that is what
the observers get, over each step the value at the step's start (a step on a sample instant acts
from that instant on).  Its time is counted from the log's first time stamp.  The summary counts a
**detection** at the first collision flag at or after the injection's start, and **false
alarms** as the rising edges of the collision flags before it (or over the whole log without an
injection).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from jointguard.sim.dynamics import Dynamics
from jointguard.sim.observer import MomentumObserver, motion_threshold_nm

from .logs import JointLog

__all__ = ["Injection", "ReplayResult", "INJECTION_SHAPES", "parse_injection", "replay", "estimated_velocity",
           "detection_summary"]

#: Shapes of the test torque: a step of ``size`` at ``at``; a ramp from 0 at ``at`` to ``size`` at
#: ``at + duration``, then held; a pulse of ``size`` from ``at`` for ``duration``.
INJECTION_SHAPES = ("step", "ramp", "pulse")


@dataclass(frozen=True)
class Injection:
    """A test torque on one joint (module docstring).

    Attributes
    ----------
    joint : 1-based joint number.
    shape : one of :data:`INJECTION_SHAPES`.
    size_nm : its size (N·m, signed).
    at_s : its start (s after the log's first time stamp).
    duration_s : ramp rise time or pulse width (s); unused for a step.
    """

    joint: int
    shape: str
    size_nm: float
    at_s: float
    duration_s: float = 0.0

    def torque_nm(self, t_s: np.ndarray, n: int) -> np.ndarray:
        """(m, n) the injected torque at the times ``t_s`` (s after the log's start)."""
        t = np.asarray(t_s, dtype=float)
        if self.shape == "step":
            level = (t >= self.at_s).astype(float)
        elif self.shape == "ramp":
            level = np.clip((t - self.at_s) / self.duration_s, 0.0, 1.0)
        else:
            level = ((t >= self.at_s) & (t < self.at_s + self.duration_s)).astype(float)
        out = np.zeros((t.shape[0], n))
        out[:, self.joint - 1] = self.size_nm * level
        return out

    def describe(self) -> str:
        text = f"joint={self.joint},{self.shape}={self.size_nm:g},at={self.at_s:g}"
        return text + (f",duration={self.duration_s:g}" if self.shape != "step" else "")


def parse_injection(text: str, n_dof: int) -> Injection:
    """``"joint=2,step=10,at=5.0"`` (N·m, s); ramps and pulses add ``duration=…`` (s)."""
    fields = {}
    for part in text.split(","):
        key, sep, value = part.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--inject {text!r}: {part!r} is not key=value; expected e.g. 'joint=2,step=10,at=5.0'")
        try:
            fields[key] = float(value)
        except ValueError:
            raise ValueError(f"--inject {text!r}: {key} = {value!r} is not a number") from None
    shapes = [s for s in INJECTION_SHAPES if s in fields]
    unknown = set(fields) - {"joint", "at", "duration", *INJECTION_SHAPES}
    if unknown:
        raise ValueError(f"--inject {text!r}: unknown keys {sorted(unknown)}; expected joint, at, duration and one "
                         f"of {', '.join(INJECTION_SHAPES)}")
    if len(shapes) != 1:
        raise ValueError(f"--inject {text!r}: expected exactly one of {', '.join(INJECTION_SHAPES)} (its size in N·m)")
    if "joint" not in fields or "at" not in fields:
        raise ValueError(f"--inject {text!r}: needs joint=<1..{n_dof}> and at=<s>")
    joint = fields["joint"]
    if joint != int(joint) or not 1 <= joint <= n_dof:
        raise ValueError(f"--inject {text!r}: joint {joint:g}; expected 1..{n_dof}")
    shape = shapes[0]
    duration = fields.get("duration", 0.0)
    if shape != "step" and not (math.isfinite(duration) and duration > 0):
        raise ValueError(f"--inject {text!r}: a {shape} needs duration=<s> > 0")
    if not (math.isfinite(fields["at"]) and fields["at"] >= 0) or not math.isfinite(fields[shape]):
        raise ValueError(f"--inject {text!r}: at = {fields['at']:g} s, {shape} = {fields[shape]:g} N·m; expected "
                         "finite values, at >= 0 (s after the log's start)")
    return Injection(int(joint), shape, fields[shape], fields["at"], duration)


@dataclass
class ReplayResult:
    """``series``: name → array over the replayed samples (names end in their unit, as
    ``timeseries.csv``; ``collision_threshold_nm`` is the level each sample was compared with);
    ``summary``: the JSON; ``title``: for figures."""

    series: dict
    summary: dict
    title: str


def estimated_velocity(time_s: np.ndarray, position_rad: np.ndarray) -> np.ndarray:
    """The front end's velocity from positions alone: the difference over each step, the mean
    velocity over it (rad/s); row 0 gets the first step's."""
    diff = np.diff(position_rad, axis=0) / np.diff(time_s)[:, None]
    return np.vstack([diff[:1], diff])


def _injected(injection: Injection | None, t: np.ndarray, n: int) -> np.ndarray:
    """(m, n) the test torque over the step that ends at each sample: its value at the step's
    start, so a step at a sample instant acts from that instant on (as the observer's exact
    discretization assumes for a step on a sample instant)."""
    if injection is None:
        return np.zeros((t.shape[0], n))
    return injection.torque_nm(np.concatenate([t[:1], t[:-1]]), n)


def _log_inputs(robot, log: JointLog):
    t = log.time_s - log.time_s[0]
    tau = log.motor_torque_nm(robot)
    if log.velocity_rad_s is not None:
        velocity, sampling, source = log.velocity_rad_s, log.velocity_sampling, f"logged ({log.velocity_sampling})"
    else:
        velocity, sampling, source = estimated_velocity(log.time_s, log.position_rad), "mean", "estimated"
    return t, tau, velocity, sampling, source


def _float_replay(robot, dynamics, config, t, tau, q, velocity, sampling):
    observer = MomentumObserver.from_config(robot, dynamics, config)      # motion thresholds included
    observer.reset_physical(q[0], velocity[0])
    m, n = q.shape
    residual = np.zeros((m, n))
    friction = np.zeros((m, n))
    contact = np.zeros((m, n), dtype=bool)
    collision = np.zeros((m, n), dtype=bool)
    steps = np.diff(t)
    for k in range(1, m):
        out = observer.update_logged(tau[k], q[k], velocity[k], steps[k - 1], point_velocity=sampling == "point")
        residual[k], friction[k] = out.external_torque_nm, out.friction_torque_nm
        contact[k], collision[k] = out.contact, out.collision
    return residual, friction, contact, collision


def _fixed_replay(robot, dynamics, config, t, tau, q, velocity, has_velocity, injection):
    from jointguard.hdl.qformat import CURRENT_A, VELOCITY_CPS
    from .bitexact import BitExactObserver
    from .compiler import compile_observer
    program = compile_observer(robot, config, dynamics=dynamics)
    period = config.sample_period_s
    grid = np.arange(int(math.floor(t[-1] / period * (1 + 1e-12))) + 1) * period
    n = robot.n_dof
    q_grid = np.column_stack([np.interp(grid, t, q[:, j]) for j in range(n)])
    counts = np.array([robot.to_counts(row) for row in q_grid])
    if has_velocity:
        cps = robot.to_counts_per_s(np.column_stack([np.interp(grid, t, velocity[:, j]) for j in range(n)]))
    else:
        cps = np.vstack([np.zeros((1, n)), np.diff(counts, axis=0) / period])
    # τ_m held over (t_{k−1}, t_k]: the grid instant takes the first row at or after it
    # (a tolerance of 1e-6 period keeps grid instants that coincide with rows on those rows).
    rows = np.minimum(np.searchsorted(t, grid - 1e-6 * period, side="left"), len(t) - 1)
    injected = _injected(injection, grid, n)
    torque = tau[rows] - injected
    current = torque / robot.torque_per_amp()[None, :]
    model = BitExactObserver(program)
    model.restart()
    reference = MomentumObserver.from_config(robot, dynamics, config)
    reference.reset(counts[0])
    m = grid.shape[0]
    residual = np.zeros((m, n))
    contact = np.zeros((m, n), dtype=bool)
    collision = np.zeros((m, n), dtype=bool)
    error = np.zeros(n)
    for k in range(m):
        codes = program.input_codes(current[k], counts[k], cps[k])
        out = model.update(codes[:n], codes[n:2 * n], codes[2 * n:])
        residual[k] = out.residual_nm
        contact[k], collision[k] = out.contact_now, out.collision_now
        ref = reference.update_currents(np.array(codes[:n]) * CURRENT_A.lsb, counts[k],
                                        robot.to_rad(np.array(codes[2 * n:]) * VELOCITY_CPS.lsb))
        error = np.maximum(error, np.abs(residual[k] - ref.residual_nm))
    extra = {"resampled_to_hz": config.update_hz,
             "note": f"the fixed-point engine runs at {config.update_hz:g} Hz: the log was resampled to that rate",
             "max_abs_error_vs_float_nm": error.round(9).tolist(),
             "error_bound_nm": [round(b, 9) for b in program.error_bound_nm],
             "within_bound": bool(np.all(error <= np.array(program.error_bound_nm))),
             "threshold_error_bound_nm": [round(b, 9) for b in program.threshold_error_bound_nm],
             "program_sha256": program.sha256}
    return grid, q_grid, robot.to_rad(cps), torque, injected, residual, contact, collision, extra


def replay(robot, log: JointLog, config, *, observer: str = "float", injection: Injection | None = None,
           onset_s: float | None = None, motion_thresholds=None, dynamics: Dynamics | None = None) -> ReplayResult:
    """Run ``observer`` ("float" or "fixed") of ``config`` (``ObserverConfig``) over ``log``
    (module docstring).

    ``onset_s``: a known contact onset (s after the log's start) for the detection statistics,
    instead of the injection's start.  ``motion_thresholds``: ``(contact, collision)``
    coefficient arrays (n, 3) of ``sim.observer.motion_threshold_nm`` instead of the
    configuration's thresholds (``ObserverConfig.with_motion_thresholds``: both observers; the
    engine computes them in its program).  Raises ValueError for a log whose joint count is not
    the robot's."""
    if observer not in ("float", "fixed"):
        raise ValueError(f"observer {observer!r}; expected float or fixed")
    if motion_thresholds is not None:
        config = config.with_motion_thresholds(*motion_thresholds)
    motion_thresholds = config.motion_thresholds
    if log.n_dof != robot.n_dof:
        raise ValueError(f"{log.path}: {log.n_dof} joints in the log; the robot '{robot.name}' has {robot.n_dof}")
    if injection is not None and not injection.at_s < log.time_s[-1] - log.time_s[0]:
        raise ValueError(f"--inject at={injection.at_s:g} s; the log lasts "
                         f"{log.time_s[-1] - log.time_s[0]:.6g} s from its first time stamp")
    dynamics = dynamics or Dynamics(robot)
    t, tau, velocity, sampling, source = _log_inputs(robot, log)
    q = log.position_rad
    extra = {}
    if observer == "float":
        injected = _injected(injection, t, robot.n_dof)
        tau = tau - injected
        residual, friction, contact, collision = _float_replay(robot, dynamics, config, t, tau, q, velocity, sampling)
        times, positions, velocities, torques = t, q, velocity, tau
    else:
        times, positions, velocities, torques, injected, residual, contact, collision, extra = _fixed_replay(
            robot, dynamics, config, t, tau, q, velocity, log.velocity_rad_s is not None, injection)
        friction = np.zeros_like(residual)
    stop = np.logical_or.accumulate(collision.any(axis=1))
    if motion_thresholds is None:
        threshold = np.broadcast_to(np.array(config.collision_threshold_nm), residual.shape).copy()
    else:
        threshold = motion_threshold_nm(motion_thresholds[1], velocities, torques)
    series = {"t_s": times, "q_meas_rad": positions, "qd_est_rad_s": velocities, "tau_m_nm": torques,
              "tau_inj_nm": injected, "residual_nm": residual, "friction_model_nm": friction,
              "collision_threshold_nm": threshold, "contact_flag": contact, "collision_flag": collision,
              "stop": stop}
    summary = {"robot": robot.name, "log": log.path, "observer": observer, "samples": int(log.samples),
               "log_t0_s": float(log.time_s[0]), "span_s": round(float(t[-1]), 6),
               "step_min_ms": round(float(np.min(np.diff(t))) * 1e3, 6),
               "step_max_ms": round(float(np.max(np.diff(t))) * 1e3, 6),
               "torque_input": "joint torques" if log.torque_nm is not None else "motor currents",
               "velocity": source,
               "gain_per_s": list(config.gain_per_s),
               "contact_threshold_nm": np.round(config.contact_threshold_nm, 4).tolist(),
               "collision_threshold_nm": np.round(config.collision_threshold_nm, 4).tolist(),
               "friction_kind": config.friction_kind, "rest_friction": config.rest_friction,
               "integration": config.integration, "friction_compensation": config.friction_compensation,
               "injection": injection.describe() if injection is not None else None,
               "motion_thresholds": None if motion_thresholds is None else
               {"contact": np.round(motion_thresholds[0], 6).tolist(),
                "collision": np.round(motion_thresholds[1], 6).tolist()}}
    if onset_s is None and injection is not None:
        onset_s = injection.at_s
    summary.update(detection_summary(times, residual, collision, onset_s))
    summary.update(extra)
    title = f"{robot.name} / {log.path.rsplit('/', 1)[-1]} ({observer})"
    return ReplayResult(series, summary, title)


def detection_summary(t_s, residual_nm, collision, onset_s) -> dict:
    """Detection, false alarms and residual statistics per joint (module docstring), with the
    onset ``onset_s`` (s, same clock as ``t_s``) or None."""
    t = np.asarray(t_s)
    raised = collision.any(axis=1)
    rising = raised & ~np.concatenate([[False], raised[:-1]])
    before = t < onset_s if onset_s is not None else np.ones_like(t, dtype=bool)
    after = ~before
    detection = None
    if onset_s is not None and np.any(raised & after):
        detection = float(t[np.flatnonzero(raised & after)[0]])
    first_alarm = float(t[np.argmax(raised)]) if raised.any() else None
    quiet = np.abs(residual_nm[before]) if before.any() else np.zeros((1, residual_nm.shape[1]))
    return {"onset_s": onset_s,
            "detected": detection is not None,
            "detection_time_s": detection,
            "detection_delay_ms": round((detection - onset_s) * 1e3, 3) if detection is not None else None,
            "first_alarm_s": first_alarm,
            "false_alarms": int(np.count_nonzero(rising & before)),
            "max_abs_residual_before_onset_nm": quiet.max(axis=0).round(4).tolist(),
            "rms_residual_before_onset_nm": np.sqrt(np.mean(quiet ** 2, axis=0)).round(4).tolist(),
            "max_abs_residual_nm": np.abs(residual_nm).max(axis=0).round(4).tolist()}
