"""Thresholds from collision-free logs (``jointguard calibrate --log``), fixed or motion-dependent.

Owns calibrating the detection thresholds from recorded collision-free trajectories: the fixed
per-joint levels with the margin rule of the simulated calibration
(``sim.closed_loop.thresholds_from_peak``: (contact, collision) = CALIBRATION_MARGINS × the
largest |r|), and the coefficients of the motion-dependent threshold
``r_th,i = c0,i + c1,i·|q̇_i| + c2,i·|τ_m,i|`` (``sim.observer.motion_threshold_nm``), and the
small TOML file that carries those coefficients to ``jointguard replay --motion-thresholds``.
It runs the float observer through ``host_tools.replay`` and holds no observer arithmetic.

Motion-dependent fit, per joint: the collision-free |r_k| against ``[1, |q̇_k|, |τ_m,k|]``,
least squares with coefficients >= 0 (the shape: how much of the residual grows with speed and
load, i.e. model error that scales with them), then c0 raised by the largest excess of |r_k|
over that curve, so the curve envelopes every sample (the analogue of "the largest |r|"), then
the same margins: contact = 1.3 ×, collision = 1.6 × the envelope's coefficients.  Where the
arm is slow and lightly loaded this threshold sits well below the fixed one, which is what buys
detection speed; it is never below the largest collision-free |r| seen at that speed and load.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np

from jointguard.sim.closed_loop import CALIBRATION_MARGINS, thresholds_from_peak
from jointguard.sim.dynamics import Dynamics
from jointguard.sim.observer import motion_threshold_nm

from .identify import nonnegative_lstsq
from .replay import replay

__all__ = ["calibrate_from_logs", "fit_motion_thresholds", "write_motion_thresholds", "read_motion_thresholds"]


def fit_motion_thresholds(residual_nm, velocity_rad_s, motor_torque_nm, margins=CALIBRATION_MARGINS):
    """``(contact, collision)`` coefficient arrays (n, 3) from collision-free samples (m, n)
    (module docstring); c0 is at least 1 % of the largest |r| (a zero level would flag noise)."""
    r = np.abs(np.asarray(residual_nm, dtype=float))
    v = np.abs(np.asarray(velocity_rad_s, dtype=float))
    tau = np.abs(np.asarray(motor_torque_nm, dtype=float))
    n = r.shape[1]
    envelope = np.zeros((n, 3))
    for j in range(n):
        a = np.column_stack([np.ones(r.shape[0]), v[:, j], tau[:, j]])
        c = nonnegative_lstsq(a, r[:, j])
        excess = float(np.max(r[:, j] - a @ c))
        c[0] = max(c[0] + max(excess, 0.0), 0.01 * float(r[:, j].max()), 1e-6)
        envelope[j] = c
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
    """
    rows = lambda coeffs: "[" + ", ".join("[" + ", ".join(repr(float(x)) for x in c) + "]" for c in coeffs) + "]"  # noqa: E731
    text = ("# jointguard calibrate --log --motion: r_th,i = c0 + c1*|qd_i| + c2*|tau_m,i| per joint,\n"
            f"# [c0 N m, c1 N m s/rad, c2]; gain {calibration['gain_per_s']} 1/s, friction "
            f"{calibration['friction_kind']}, from {', '.join(calibration['logs'])}\n"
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
