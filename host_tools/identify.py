"""Friction identification from collision-free logs (``jointguard identify``).

Owns the least-squares fit of per-joint friction parameters (and optionally the reflected rotor
inertia, "armature", and a payload's mass) from recorded trajectories, its cross-validation on a held-back part of the
logs, and writing the identified robot file.  It holds no observer arithmetic (it runs
``sim.observer`` through ``host_tools.replay``) and no friction formula (``sim.friction``
evaluates the basis functions).

Method: the filtered (momentum) form, no accelerations
------------------------------------------------------
The observer run *without* friction compensation, gain λ, over a collision-free log gives
``r = L_λ[τ_ext − τ_f − J_a·q̈ − e]`` with ``τ_ext = 0``: L_λ is the observer's own first-order
lag over the logged steps (``sim.observer.lag_weights``), e the rest of the model error.  The
friction models are linear in their coefficients once their shape parameter is fixed
(``τ_f = Σ θ_i·φ_i(q̇)``), and the lag is linear, so

    −r_j ≈ Σ_i θ_ij · L_λ[φ_i(q̇_j)]  (+ J_a,j · L_λ[Δq̇_j/Δt])

is a linear least-squares problem per joint, in the residual's own domain: no differentiation of
noisy data (the armature regressor is the momentum difference the observer itself uses), and
the fit minimises the very residual the detector will see.  The basis functions are the
friction model evaluated with unit coefficients, so the zero-velocity band and the sign
conventions are the observer's.  Coefficients must be >= 0: a negative one is dropped and the
fit repeated (a small active-set loop).  Per kind:

* ``paper``: θ = (τ_c, b); τ_s (used at rest only, the eq. 16 stick branch) is the largest
  ``|τ_m − g(q)|`` the fit part shows at rest (a held torque the joint did not slip under),
  at least τ_c.
* ``stribeck``: θ = (τ_c, τ_s, b) for each Stribeck velocity of a grid; the best fit wins.  τ_s
  is the curve's peak, fitted on sliding samples only; it is *not* raised to the held torques
  at rest (one τ_s serves the curve and the eq. 16 break-away, and a peak of the size of the
  held torques makes every zero crossing of the velocity a residual spike: tried on the UR10
  logs, it doubled the held-back RMS residual).
* ``sigmoid``: θ = (A, b) for each steepness α of a grid, φ = 0; the best fit wins.

Payload (``payload=True``): a point mass m >= 0 at a given point of the last link (its frame;
``sim.robot_frames.with_payload``).  p and Cᵀq̇ − g are linear in m, and so is the frictionless
observer's residual over the same log: ``r(m) = r(0) + m·(r(1 kg) − r(0)) ≈ −L_λ[τ_f]`` with
the true mass, so ``r(1 kg) − r(0)`` (two replays) is one more column, common to all joints: the shapes
are chosen per joint with a per-joint mass column, then all joints' coefficients and the one
mass are fitted together (the same non-negative least squares).  The payload's own inertia
about its centre is neglected (a point mass); its centre is an input, not fitted (with the
mass it would make the problem nonlinear).

Samples where the joint was at rest (|q̇| inside the zero band) within the last 3/λ are left
out of the sliding fit: at rest the friction is the unknown holding torque, which no velocity
function describes.

Cross-validation: each log is split in time; the first ``1 − holdout`` of its rows is fitted,
the rest is held back, and the observer (with the robot file's other settings) is replayed on
the held-back parts with the nominal and with the identified friction: max and RMS |r| per
joint on data not used for the fit.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from jointguard.sim.dynamics import Dynamics
from jointguard.sim.friction import FRICTION_KINDS, FrictionModel
from jointguard.sim.observer import lag_weights
from jointguard.sim.robot_frames import with_payload
from jointguard.sim.robot_model import FrictionParams

from .logs import JointLog
from .replay import replay

__all__ = ["IdentificationResult", "identify", "split_log", "write_robot_file", "nonnegative_lstsq",
           "STRIBECK_VELOCITIES_RAD_S", "SIGMOID_STEEPNESSES_S_RAD", "DEFAULT_HOLDOUT"]

#: Share of each log's rows (its end) held back for validation.
DEFAULT_HOLDOUT = 0.3
#: Grid of Stribeck velocities tried (rad/s).
STRIBECK_VELOCITIES_RAD_S = tuple(float(x) for x in np.geomspace(0.005, 0.5, 13))
#: Grid of sigmoid steepnesses tried (s/rad).
SIGMOID_STEEPNESSES_S_RAD = tuple(float(x) for x in np.geomspace(5.0, 500.0, 13))
#: Rest within this many time constants 1/λ excludes a sample from the sliding fit.
_REST_MEMORY_TIME_CONSTANTS = 3.0


@dataclass
class IdentificationResult:
    """What :func:`identify` found.

    Attributes
    ----------
    robot : the robot with the identified friction (and armature) in its joints.
    friction_kind : the fitted kind.
    friction : per joint, the identified ``FrictionParams``.
    armature_kgm2 : (n,) identified reflected rotor inertia n²·J (kg·m²), or None (not fitted).
    gain_per_s : λ of the fit and of the validation (1/s).
    fit_samples, validation_samples : rows used per joint for the sliding fit / held back.
    validation : {"nominal": {...}, "identified": {...}}: per model, max and RMS |r| (N·m) per
        joint on the held-back rows, and the same on the fit rows ("fit_max_nm", "fit_rms_nm").
    payload_kg : the identified payload mass (kg), or None (not fitted); payload_com_m : its
        point (m, the last link's frame).
    """

    robot: object
    friction_kind: str
    friction: tuple
    armature_kgm2: np.ndarray | None
    gain_per_s: float
    fit_samples: list
    validation_samples: int
    validation: dict
    payload_kg: float | None = None
    payload_com_m: tuple = (0.0, 0.0, 0.0)

    def summary(self) -> dict:
        return {"robot": self.robot.name, "friction_kind": self.friction_kind, "gain_per_s": self.gain_per_s,
                "friction": [{k: round(v, 6) for k, v in vars(f).items()} for f in self.friction],
                "armature_kgm2": None if self.armature_kgm2 is None else self.armature_kgm2.round(6).tolist(),
                "payload_kg": None if self.payload_kg is None else round(self.payload_kg, 6),
                "payload_com_m": list(self.payload_com_m),
                "fit_samples_per_joint": self.fit_samples, "validation_samples": self.validation_samples,
                "validation": self.validation}


def _lag(inputs: np.ndarray, old: np.ndarray, new: np.ndarray) -> np.ndarray:
    """The observer's lag of ``inputs`` (m, ...) with per-step weights (m,) (row 0 stays 0)."""
    out = np.zeros_like(inputs)
    state = np.zeros(inputs.shape[1:])
    for k in range(1, inputs.shape[0]):
        state = old[k] * state + new[k] * inputs[k]
        out[k] = state
    return out


def _interval_mean(values: np.ndarray, point: bool) -> np.ndarray:
    """A signal's mean over each step as the observer forms it: the trapezoid of point samples,
    or the newest value for a velocity that is already a mean (``sim.observer``)."""
    if not point:
        return values
    mean = values.copy()
    mean[1:] = 0.5 * (values[1:] + values[:-1])
    return mean


def _basis(kind: str, velocity: np.ndarray, band: np.ndarray, shape: float | None) -> list[np.ndarray]:
    """Columns φ_i(v) (m, n) of the linear-in-coefficients form of ``kind`` (module docstring),
    each the friction model with one unit coefficient."""
    n = velocity.shape[1]

    def model(**values):
        params = [FrictionParams(**{k: (v[j] if isinstance(v, np.ndarray) else v) for k, v in values.items()},
                                 zero_velocity_band_rad_s=float(band[j])) for j in range(n)]
        return FrictionModel.from_params(params, kind).torque(velocity)

    if kind == "paper":
        return [model(coulomb_nm=1.0), model(viscous_nm_s_rad=1.0)]
    if kind == "stribeck":
        return [model(coulomb_nm=1.0, stribeck_velocity_rad_s=shape),
                model(static_nm=1.0, stribeck_velocity_rad_s=shape),
                model(viscous_nm_s_rad=1.0, stribeck_velocity_rad_s=shape)]
    return [model(sigmoid_amplitude_nm=1.0, sigmoid_steepness_s_rad=shape), model(viscous_nm_s_rad=1.0)]


def nonnegative_lstsq(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """min |a·x − b| with x >= 0: drop the most negative coefficient and refit until none is."""
    active = list(range(a.shape[1]))
    x = np.zeros(a.shape[1])
    while active:
        sol, *_ = np.linalg.lstsq(a[:, active], b, rcond=None)
        if np.all(sol >= 0):
            x[active] = sol
            return x
        active.pop(int(np.argmin(sol)))
    return x


@dataclass
class _Segment:
    """One fit segment's regression data."""

    target: np.ndarray       # (m, n) −r of the frictionless observer
    velocity: np.ndarray     # (m, n) the velocity the observer used
    point: bool
    old: np.ndarray          # (m, n) lag weights per row
    new: np.ndarray
    sliding: np.ndarray      # (m, n) bool: no rest within the memory
    armature: np.ndarray     # (m, n) L[Δq̇/Δt]
    rest_load_nm: np.ndarray  # (n,) largest |τ_m − g| at rest (0 without rest samples)
    payload: np.ndarray | None = None   # (m, n) r(1 kg) − r(0): the payload mass's column


def _segment(robot, dynamics, log: JointLog, config, gain: float, unit_payload=None) -> _Segment:
    """The fit data of one log; ``unit_payload``: (robot, dynamics) with 1 kg of payload, for the
    payload column."""
    frictionless = config.with_options(friction_compensation="none", gain_per_s=(gain,) * robot.n_dof)
    result = replay(robot, log, frictionless, dynamics=dynamics)
    series = result.series
    t, velocity = series["t_s"], series["qd_est_rad_s"]
    point = result.summary["velocity"] == "logged (point)"
    steps = np.concatenate([[np.inf], np.diff(t)])
    old, new = lag_weights(np.full(robot.n_dof, gain)[None, :], steps[:, None], config.integration)
    band = np.array([f.zero_velocity_band_rad_s for f in config.friction])
    at_rest = np.abs(velocity) <= band[None, :]
    memory = _REST_MEMORY_TIME_CONSTANTS / gain
    last_rest = np.full(robot.n_dof, -np.inf)
    sliding = np.zeros_like(at_rest)
    for k in range(t.shape[0]):
        last_rest = np.where(at_rest[k], t[k], last_rest)
        sliding[k] = t[k] - last_rest > memory
    sliding[0] = False
    accel = np.zeros_like(velocity)
    accel[1:] = np.diff(velocity, axis=0) / np.diff(t)[:, None]
    armature = _lag(accel, old, new)
    rest_load = np.zeros(robot.n_dof)
    rows = np.flatnonzero(at_rest.any(axis=1))
    if rows.size:
        for k in rows:
            load = np.abs(series["tau_m_nm"][k] - dynamics.gravity(log.position_rad[k]))
            rest_load = np.where(at_rest[k], np.maximum(rest_load, load), rest_load)
    payload = None
    if unit_payload is not None:
        loaded = replay(unit_payload[0], log, frictionless, dynamics=unit_payload[1]).series["residual_nm"]
        payload = loaded - series["residual_nm"]
    return _Segment(-series["residual_nm"], velocity, point, old, new, sliding, armature, rest_load, payload)


def _columns(kind: str, segments, band: np.ndarray, shape, with_armature: bool) -> list:
    """Per segment, the lag of every basis column of every joint at once: (m, n, p), then the
    armature and the payload columns where fitted."""
    lagged = []
    for seg in segments:
        basis = np.stack([_interval_mean(phi, seg.point) for phi in _basis(kind, seg.velocity, band, shape)], -1)
        columns = _lag(basis, seg.old[:, :, None], seg.new[:, :, None])
        if with_armature:
            columns = np.concatenate([columns, seg.armature[:, :, None]], axis=-1)
        if seg.payload is not None:
            columns = np.concatenate([columns, seg.payload[:, :, None]], axis=-1)
        lagged.append(columns)
    return lagged


def _joint_rows(lagged, segments, j: int):
    """(regressor, target) of joint ``j``'s sliding samples."""
    a = np.vstack([cols[seg.sliding[:, j], j, :] for cols, seg in zip(lagged, segments)])
    b = np.concatenate([seg.target[seg.sliding[:, j], j] for seg in segments])
    return a, b


def _fit(kind: str, segments, band: np.ndarray, with_armature: bool) -> list:
    """Per joint, the best (coefficients, shape parameter, sum of squares, samples), or None
    with too few sliding samples (a payload column, if any, is fitted per joint here)."""
    shapes = {"paper": (None,), "stribeck": STRIBECK_VELOCITIES_RAD_S, "sigmoid": SIGMOID_STEEPNESSES_S_RAD}[kind]
    n = band.shape[0]
    best = [None] * n
    for shape in shapes:
        lagged = _columns(kind, segments, band, shape, with_armature)
        for j in range(n):
            a, b = _joint_rows(lagged, segments, j)
            if a.shape[0] < a.shape[1] + 2:
                continue
            x = nonnegative_lstsq(a, b)
            ss = float(np.sum((a @ x - b) ** 2))
            if best[j] is None or ss < best[j][2]:
                best[j] = (x, shape, ss, int(a.shape[0]))
    return best


def _fit_payload(kind: str, segments, band: np.ndarray, with_armature: bool, fits: list) -> tuple[list, float]:
    """All joints' coefficients and the one payload mass together, at each joint's shape of
    ``fits``: (per joint coefficients without the mass, the mass in kg)."""
    blocks, targets, sizes = [], [], [len(fit[0]) - 1 for fit in fits]
    total = sum(sizes) + 1
    start = 0
    for j, fit in enumerate(fits):
        a, b = _joint_rows(_columns(kind, segments, band, fit[1], with_armature), segments, j)
        block = np.zeros((a.shape[0], total))
        block[:, start:start + sizes[j]] = a[:, :-1]
        block[:, -1] = a[:, -1]
        blocks.append(block)
        targets.append(b)
        start += sizes[j]
    x = nonnegative_lstsq(np.vstack(blocks), np.concatenate(targets))
    bounds = np.cumsum([0] + sizes)
    return [x[bounds[j]:bounds[j + 1]] for j in range(len(fits))], float(x[-1])


def _params(kind: str, base: FrictionParams, x: np.ndarray, shape, rest_load: float) -> FrictionParams:
    if kind == "paper":
        coulomb, viscous = float(x[0]), float(x[1])
        return replace(base, coulomb_nm=coulomb, viscous_nm_s_rad=viscous, static_nm=max(coulomb, rest_load))
    if kind == "stribeck":
        coulomb, static, viscous = float(x[0]), float(x[1]), float(x[2])
        return replace(base, coulomb_nm=coulomb, static_nm=max(static, coulomb), viscous_nm_s_rad=viscous,
                       stribeck_velocity_rad_s=float(shape))
    return replace(base, sigmoid_amplitude_nm=float(x[0]), viscous_nm_s_rad=float(x[1]),
                   sigmoid_steepness_s_rad=float(shape), sigmoid_offset_rad_s=0.0)


def _statistics(robot, dynamics, logs, config) -> dict:
    """Max and RMS |r| per joint (N·m) of the float observer over ``logs`` (all rows after the first)."""
    peaks, squares, count = np.zeros(robot.n_dof), np.zeros(robot.n_dof), 0
    for log in logs:
        residual = replay(robot, log, config, dynamics=dynamics).series["residual_nm"][1:]
        peaks = np.maximum(peaks, np.abs(residual).max(axis=0))
        squares += np.sum(residual ** 2, axis=0)
        count += residual.shape[0]
    return {"max_nm": peaks.round(4).tolist(), "rms_nm": np.sqrt(squares / max(count, 1)).round(4).tolist()}


def split_log(log: JointLog, holdout: float = DEFAULT_HOLDOUT) -> tuple[JointLog, JointLog]:
    """(fit part, held-back part) of one log: its first ``1 − holdout`` of the rows, the rest."""
    cut = int(round(log.samples * (1 - holdout)))
    if cut < 3 or log.samples - cut < 3:
        raise ValueError(f"{log.path}: {log.samples} rows cannot be split {1 - holdout:.0%}/{holdout:.0%} "
                         "into fit and validation parts of at least 3 rows")
    return log.slice(0, cut), log.slice(cut, log.samples)


def identify(robot, logs, config, *, friction_kind: str | None = None, armature: bool = False,
             holdout: float = DEFAULT_HOLDOUT, gain_per_s: float | None = None, payload: bool = False,
             payload_com_m=(0.0, 0.0, 0.0)) -> IdentificationResult:
    """Identify per-joint friction of ``friction_kind`` (default ``config.friction_kind``) from
    collision-free ``logs`` (``JointLog``), cross-validated (module docstring).

    ``config`` (``ObserverConfig``) gives the observer's other settings; λ is ``gain_per_s``
    (default the config's gain of joint 1).  ``holdout``: share of each log's rows held back
    (0 < holdout < 1).  ``payload``: also the mass of a point payload at ``payload_com_m`` (m,
    the last link's frame) that the robot's model lacks."""
    kind = friction_kind or config.friction_kind
    if kind not in FRICTION_KINDS:
        raise ValueError(f"friction kind {kind!r}; expected one of {', '.join(FRICTION_KINDS)}")
    if not 0 < holdout < 1:
        raise ValueError(f"holdout {holdout}; expected a share of the rows between 0 and 1")
    if not logs:
        raise ValueError("identify needs at least one log")
    gain = float(gain_per_s if gain_per_s is not None else config.gain_per_s[0])
    if not (math.isfinite(gain) and gain > 0):
        raise ValueError(f"gain {gain}; expected > 0 1/s")
    n = robot.n_dof
    fit_logs, held_logs = [], []
    for log in logs:
        if log.n_dof != n:
            raise ValueError(f"{log.path}: {log.n_dof} joints in the log; the robot '{robot.name}' has {n}")
        fit, held = split_log(log, holdout)
        fit_logs.append(fit)
        held_logs.append(held)
    dynamics = Dynamics(robot)
    band = np.array([f.zero_velocity_band_rad_s for f in config.friction])
    com = np.asarray(payload_com_m, dtype=float)
    if com.shape != (3,) or not np.all(np.isfinite(com)):
        raise ValueError(f"payload_com_m = {np.asarray(payload_com_m).tolist()}; expected [x, y, z] m (finite)")
    unit_payload = None
    if payload:
        loaded = with_payload(robot, 1.0, com)
        unit_payload = (loaded, Dynamics(loaded))
    segments = [_segment(robot, dynamics, log, config, gain, unit_payload) for log in fit_logs]
    rest_load = np.max([seg.rest_load_nm for seg in segments], axis=0)
    friction, samples, arm = [], [], np.zeros(n)
    fits = _fit(kind, segments, band, armature)
    for j in range(n):
        if fits[j] is None:
            raise ValueError(f"joint {j + 1}: too few moving samples in the fit part of the logs to identify "
                             f"its friction (|q̇| above the zero band {band[j]:g} rad/s for longer than "
                             f"{_REST_MEMORY_TIME_CONSTANTS:g}/λ)")
    mass = None
    if payload:
        coefficients, mass = _fit_payload(kind, segments, band, armature, fits)
        fits = [(x, shape, ss, count) for x, (_, shape, ss, count) in zip(coefficients, fits)]
    for j in range(n):
        x, shape, _, count = fits[j]
        friction.append(_params(kind, config.friction[j], x, shape, float(rest_load[j])))
        samples.append(count)
        if armature:
            arm[j] = float(x[-1])
    joints = []
    for j, joint in enumerate(robot.joints):
        changes = {"friction": friction[j]}
        if armature:
            changes["rotor_inertia_kgm2"] = joint.rotor_inertia_kgm2 + arm[j] / joint.gear_ratio ** 2
        joints.append(replace(joint, **changes))
    identified = replace(robot, joints=tuple(joints))
    if mass is not None:
        identified = with_payload(identified, mass, com)
    nominal_config = config.with_options(gain_per_s=(gain,) * n)
    identified_config = nominal_config.with_options(friction_kind=kind, friction=tuple(friction))
    validation = {}
    for name, bot, cfg in (("nominal", robot, nominal_config), ("identified", identified, identified_config)):
        dyn = dynamics if bot is robot else Dynamics(bot)
        held = _statistics(bot, dyn, held_logs, cfg)
        fit = _statistics(bot, dyn, fit_logs, cfg)
        validation[name] = {"max_nm": held["max_nm"], "rms_nm": held["rms_nm"],
                            "fit_max_nm": fit["max_nm"], "fit_rms_nm": fit["rms_nm"]}
    validation["nominal"]["friction_kind"] = config.friction_kind
    return IdentificationResult(identified, kind, tuple(friction), arm if armature else None, gain, samples,
                                int(sum(log.samples for log in held_logs)), validation, mass,
                                tuple(float(c) for c in com))


# ----------------------------------------------------------------- robot file
def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(float(value)) if isinstance(value, float) else str(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + " }"
    raise ValueError(f"cannot write {value!r} to TOML")


def _toml_table(lines: list, name: str, table: dict, array: bool = False) -> None:
    inline = name == "contact_points"         # {name: { link = …, point_m = […] }} stays inline
    scalars = {k: v for k, v in table.items()
               if (inline or not isinstance(v, dict)) and not _is_table_array(v)}
    lines.append("")
    lines.append(f"[[{name}]]" if array else f"[{name}]")
    lines.extend(f"{k} = {_toml_value(v)}" for k, v in scalars.items())
    for key, value in table.items():
        if isinstance(value, dict) and not inline:
            _toml_table(lines, f"{name}.{key}", value)
        elif _is_table_array(value):
            for item in value:
                _toml_table(lines, f"{name}.{key}", item, array=True)


def _is_table_array(value) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(v, dict) for v in value)


def write_robot_file(source_path, result: IdentificationResult, out_path, note: str = "") -> Path:
    """The robot file ``source_path`` (TOML) with each joint's ``[joint.friction]`` (and, with an
    armature fit, ``rotor_inertia_kgm2``; with a payload fit, ``[payload]`` mass_kg grown by the
    identified mass) replaced by the identified values and
    ``[observer] friction_kind`` set; a relative ``[robot] file`` is rewritten to stay valid from
    ``out_path``.  Comments of the source are not kept; ``note`` heads the file."""
    source = Path(source_path)
    data = tomllib.loads(source.read_text())
    head = data.get("robot", {})
    file = head.get("file")
    out = Path(out_path)
    if isinstance(file, str) and not file.startswith("example-robot-data:") and not Path(file).is_absolute():
        head["file"] = str((source.parent / file).resolve())
    for row, joint in zip(data.get("joint", []), result.robot.joints):
        row["friction"] = {k: float(v) for k, v in vars(joint.friction).items()}
        if result.armature_kgm2 is not None:
            row["rotor_inertia_kgm2"] = float(joint.rotor_inertia_kgm2)
    if result.payload_kg is not None:
        # the fit adds to what the source's model had: its [payload] at the same point, if any
        before = data.get("payload", {"mass_kg": 0.0, "com_m": list(result.payload_com_m)})
        if not np.allclose(before.get("com_m", [0.0, 0.0, 0.0]), result.payload_com_m):
            raise ValueError(f"robot file '{source}': [payload] com_m = {before.get('com_m')}; the payload was fitted "
                             f"at {list(result.payload_com_m)} m (a point mass: fit it at the same point)")
        data["payload"] = {"mass_kg": float(before["mass_kg"]) + result.payload_kg,
                           "com_m": [float(c) for c in result.payload_com_m]}
    observer = data.setdefault("observer", {})
    observer["friction_kind"] = result.friction_kind
    lines = [f"# {line}" if line else "#" for line in note.splitlines()]
    for key, value in data.items():
        if isinstance(value, dict):
            _toml_table(lines, key, value)
        elif _is_table_array(value):
            for item in value:
                _toml_table(lines, key, item, array=True)
        else:
            lines.insert(len(note.splitlines()), f"{key} = {_toml_value(value)}")
    out.write_text("\n".join(lines).lstrip("\n") + "\n")
    return out
