"""Thresholds from collision-free logs (``jointguard calibrate --log``), fixed or motion-dependent.

Owns calibrating the detection thresholds from recorded collision-free trajectories: the fixed
per-joint levels with the margin rule of the simulated calibration
(``sim.closed_loop.thresholds_from_peak``: (contact, collision) = CALIBRATION_MARGINS × the
largest |r|), and the coefficients of the motion-dependent threshold
``r_th,i = c0,i + c1,i·|q̇_i| + c2,i·|τ_m,i|`` (``sim.observer.motion_threshold_nm``), and the
small TOML file that carries those coefficients to ``jointguard replay --motion-thresholds``.
It runs the float observer through ``host_tools.replay`` and holds no observer arithmetic.

Motion-dependent fit, per joint: the envelope ``c0 + c1·|q̇| + c2·|τ_m|`` >= every
collision-free |r_k| whose mean level over the samples is least — a small linear programme,
solved on a lattice of (c1, c2) (c0 is then the largest excess of |r| over ``c1·|q̇| + c2·|τ_m|``;
c1 = c2 = 0, the fixed level, is on the lattice, so the envelope is never higher on average than
the fixed level) — then the same margins: contact = 1.3 ×, collision = 1.6 × its coefficients.
Where the arm is slow and lightly loaded this threshold sits below the fixed one, which is what
buys detection speed; it is never below the largest collision-free |r| seen at that speed and
load (times the margin).
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np

from jointguard.sim.closed_loop import CALIBRATION_MARGINS, thresholds_from_peak
from jointguard.sim.dynamics import Dynamics
from jointguard.sim.observer import motion_threshold_nm

from .replay import replay

__all__ = ["calibrate_from_logs", "fit_motion_thresholds", "write_motion_thresholds", "read_motion_thresholds"]

#: Lattice size per coefficient of the motion-dependent fit.
_GRID = 41


def fit_motion_thresholds(residual_nm, velocity_rad_s, motor_torque_nm, margins=CALIBRATION_MARGINS,
                          grid: int = _GRID):
    """``(contact, collision)`` coefficient arrays (n, 3) from collision-free samples (m, n)
    (module docstring): per joint the envelope of least mean level on a ``grid`` × ``grid``
    lattice of (c1, c2), times the margins."""
    r = np.abs(np.asarray(residual_nm, dtype=float))
    v = np.abs(np.asarray(velocity_rad_s, dtype=float))
    tau = np.abs(np.asarray(motor_torque_nm, dtype=float))
    n = r.shape[1]
    envelope = np.zeros((n, 3))
    for j in range(n):
        peak = float(r[:, j].max())
        c1s = np.linspace(0.0, 2.0 * peak / max(float(v[:, j].max()), 1e-9), grid)
        c2s = np.linspace(0.0, 2.0 * peak / max(float(tau[:, j].max()), 1e-9), grid)
        best = (np.inf, peak, 0.0, 0.0)            # (mean level, c0, c1, c2); c1 = c2 = 0 is the fixed level
        for c1 in c1s:
            # c0 for every c2 at once: the largest excess of |r| over c1|q̇| + c2|τ_m|
            excess = r[:, j][:, None] - c1 * v[:, j][:, None] - tau[:, j][:, None] * c2s[None, :]
            c0 = np.maximum(excess.max(axis=0), 0.01 * peak + 1e-9)
            mean = c0 + c1 * float(v[:, j].mean()) + c2s * float(tau[:, j].mean())
            k = int(np.argmin(mean))
            if mean[k] < best[0]:
                best = (float(mean[k]), float(c0[k]), float(c1), float(c2s[k]))
        envelope[j] = best[1:]
    return margins[0] * envelope, margins[1] * envelope


def calibrate_from_logs(robot, logs, config, *, margins=CALIBRATION_MARGINS, motion: bool = False) -> dict:
    """Thresholds from collision-free ``logs`` (``JointLog``) with the float observer of
    ``config``: the same keys as ``sim.closed_loop.calibrate_thresholds`` (the fixed levels),
    plus, with ``motion``, ``motion_contact`` and ``motion_collision`` coefficient lists
    (n × [c0 N·m, c1 N·m·s/rad, c2]) and the share of samples where the motion threshold is
    below the fixed one."""
    if not logs:
        raise ValueError("calibrate --log needs at least one log")
    dynamics = Dynamics(robot)
    quiet = config.with_options(contact_threshold_nm=(1e9,) * robot.n_dof, collision_threshold_nm=(1e9,) * robot.n_dof)
    rows = {"r": [], "v": [], "tau": []}
    for log in logs:
        series = replay(robot, log, quiet, dynamics=dynamics).series
        rows["r"].append(series["residual_nm"][1:])
        rows["v"].append(series["qd_est_rad_s"][1:])
        rows["tau"].append(series["tau_m_nm"][1:])
    r, v, tau = (np.vstack(rows[key]) for key in ("r", "v", "tau"))
    out = {"gain_per_s": config.gain_per_s[0], "friction_kind": config.friction_kind,
           "rest_friction": config.rest_friction, "integration": config.integration,
           "logs": [log.path for log in logs], "samples": int(r.shape[0]),
           **thresholds_from_peak(np.abs(r).max(axis=0), margins)}
    if motion:
        contact, collision = fit_motion_thresholds(r, v, tau, margins)
        level = motion_threshold_nm(collision, v, tau)
        out["motion_contact"] = contact.round(6).tolist()
        out["motion_collision"] = collision.round(6).tolist()
        out["motion_below_fixed_share"] = np.mean(level < np.array(out["collision_threshold_nm"])[None, :],
                                                  axis=0).round(4).tolist()
    return out


def write_motion_thresholds(path, calibration: dict) -> Path:
    """The coefficients of ``calibrate_from_logs(..., motion=True)`` as a TOML file::

        [motion_thresholds]        # r_th = c0 + c1·|q̇| + c2·|τ_m| per joint: [c0 N·m, c1 N·m·s/rad, c2]
        contact = [[...], ...]
        collision = [[...], ...]

    preceded by the same thresholds in the robot file's ``[observer]`` form, as comments to
    paste (``sim.observer_config``: the levels c0 and the slopes ``[c1, c2]``), so that every
    command (simulate, verify, the engine's program) uses them.
    """
    def rows(coeffs) -> str:
        return "[" + ", ".join("[" + ", ".join(repr(float(x)) for x in c) + "]" for c in coeffs) + "]"

    observer = "".join(f"#   {level}_threshold_nm = {[float(c[0]) for c in calibration[f'motion_{level}']]}\n"
                       f"#   {level}_threshold_motion = {rows([c[1:] for c in calibration[f'motion_{level}']])}\n"
                       for level in ("contact", "collision"))
    text = ("# jointguard calibrate --log --motion: r_th,i = c0 + c1*|qd_i| + c2*|tau_m,i| per joint,\n"
            f"# [c0 N m, c1 N m s/rad, c2]; gain {calibration['gain_per_s']} 1/s, friction "
            f"{calibration['friction_kind']}, from {', '.join(calibration['logs'])}\n"
            "# in a robot file's [observer] table (every command, the engine included):\n" + observer +
            "[motion_thresholds]\n"
            f"contact = {rows(calibration['motion_contact'])}\n"
            f"collision = {rows(calibration['motion_collision'])}\n")
    path = Path(path)
    path.write_text(text)
    return path


def read_motion_thresholds(path, n_dof: int):
    """``(contact, collision)`` arrays (n, 3) from a file of :func:`write_motion_thresholds`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"motion thresholds {path}: no such file")
    try:
        table = tomllib.loads(path.read_text()).get("motion_thresholds")
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"motion thresholds {path}: not valid TOML ({exc})") from None
    if not isinstance(table, dict) or "contact" not in table or "collision" not in table:
        raise ValueError(f"motion thresholds {path}: expected a [motion_thresholds] table with contact and collision")
    out = []
    for key in ("contact", "collision"):
        arr = np.asarray(table[key], dtype=float)
        if arr.shape != (n_dof, 3):
            raise ValueError(f"motion thresholds {path}: {key} has shape {arr.shape}; expected ({n_dof}, 3), "
                             "one [c0, c1, c2] per joint")
        out.append(arr)
    return out[0], out[1]
