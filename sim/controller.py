"""The simulated joint controller and its reaction strategies (Haddadin et al., IROS 2008).

Owns the control law that turns measured positions, estimated velocities and a reference into
motor current commands, and what it does once a collision is flagged: ``none``, ``stop`` (hold
the position where the collision was detected), ``zero-g`` (gravity compensation only, the
paper's reaction), ``reflex`` (τ = g(q) + K_R·r), ``cut-torque`` (the drives disabled: no current; on
a real arm its brakes hold it) and ``admittance`` (q̇_d = K_A·r under position control).  It reads only measured quantities, never the plant's state.
"""

from __future__ import annotations

import numpy as np

from .dynamics import Dynamics
from .kernels import jit
from .robot import Robot

__all__ = ["JointController", "REACTIONS", "CONTROL_LAWS"]

REACTIONS = ("none", "stop", "zero-g", "reflex", "cut-torque", "admittance")
CONTROL_LAWS = ("pd", "computed-torque")


class JointController:
    """PD + gravity compensation, or computed torque, with a reaction on collision.

    Parameters
    ----------
    robot, dynamics : the model the controller uses (the same nominal model as the observer).
    law : ``pd`` (τ = g(q) + Kp e + Kd ė + M(q_d) q̈_d) or ``computed-torque``
        (τ = M(q)(q̈_d + Kp e + Kd ė) + C q̇ + g).
    bandwidth_hz : closed-loop bandwidth of each joint's position loop; gains follow from the
        diagonal of M at the start pose (critically damped).
    reaction : one of :data:`REACTIONS`.
    reflex_gain : K_R of the reflex reaction (dimensionless, τ per N·m of residual).
    admittance_gain_rad_s_nm : K_A of the admittance reaction (rad/s per N·m).
    """

    def __init__(self, robot: Robot, dynamics: Dynamics, q0, law: str = "pd", bandwidth_hz: float = 6.0,
                 reaction: str = "zero-g", reflex_gain: float = 1.0, admittance_gain_rad_s_nm: float = 0.5):
        if law not in CONTROL_LAWS:
            raise ValueError(f"control law '{law}'; expected one of {CONTROL_LAWS}")
        if reaction not in REACTIONS:
            raise ValueError(f"reaction '{reaction}'; expected one of {REACTIONS}")
        self.robot, self.dynamics, self.law, self.reaction = robot, dynamics, law, reaction
        omega = 2 * np.pi * bandwidth_hz
        inertia = np.diag(dynamics.mass_matrix(q0))
        if law == "pd":
            self.kp, self.kd = inertia * omega ** 2, inertia * 2 * omega
        else:
            self.kp, self.kd = np.full(robot.n_dof, omega ** 2), np.full(robot.n_dof, 2 * omega)
        self.reflex_gain = reflex_gain
        self.admittance_gain = admittance_gain_rad_s_nm
        self._kt = robot.torque_per_amp()
        self._limit = np.array([j.current_limit_a for j in robot.joints])
        self._gravity = np.empty(robot.n_dof)
        self.reacting = False
        self.reacted_at_s: float | None = None
        self._hold = None

    def trigger(self, t_s: float, q_meas: np.ndarray) -> None:
        """Enter the reaction (called once, on the first latched collision flag)."""
        if self.reacting or self.reaction == "none":
            return
        self.reacting, self.reacted_at_s = True, t_s
        self._hold = np.array(q_meas, dtype=float)

    def command_a(self, t_s: float, q_meas: np.ndarray, qd_est: np.ndarray, reference_now, residual_nm: np.ndarray,
                  period_s: float) -> np.ndarray:
        """Motor current commands (A), clamped to the current limits.

        ``reference_now`` is the reference ``(q_d, q̇_d, q̈_d)`` at ``t_s`` (rad, rad/s, rad/s²).
        """
        dyn = self.dynamics
        if self.reacting and self.reaction == "cut-torque":
            return np.zeros(self.robot.n_dof)
        if self.reacting and self.reaction == "zero-g":
            tau = dyn.gravity(q_meas)
        elif self.reacting and self.reaction == "reflex":
            tau = dyn.gravity(q_meas) + self.reflex_gain * residual_nm
        else:
            if self.reacting and self.reaction == "stop":
                q_d, qd_d, qdd_d = self._hold, np.zeros_like(self._hold), np.zeros_like(self._hold)
            elif self.reacting and self.reaction == "admittance":
                qd_d = self.admittance_gain * residual_nm
                self._hold = self._hold + qd_d * period_s
                q_d, qdd_d = self._hold, np.zeros_like(self._hold)
            else:
                q_d, qd_d, qdd_d = reference_now
            if self.law == "pd":
                if (type(q_meas) is np.ndarray and type(qd_est) is np.ndarray and type(q_d) is np.ndarray
                        and type(qd_d) is np.ndarray and q_meas.dtype == np.float64 and qd_est.dtype == np.float64
                        and q_d.dtype == np.float64 and qd_d.dtype == np.float64):
                    # numpy's M(q_d)·q̈_d (its BLAS may fuse multiply-adds), the rest compiled
                    dyn.gravity_into(np.ascontiguousarray(q_meas), self._gravity)
                    feedforward = dyn.mass_matrix(q_d) @ qdd_d
                    command = np.empty(self._gravity.shape[0])
                    _pd_command(self._gravity, self.kp, self.kd, q_d, q_meas, qd_d, qd_est, feedforward, self._kt,
                                self._limit, command)
                    return command
                error, derror = q_d - q_meas, qd_d - qd_est
                mass_d = dyn.mass_matrix(q_d)
                tau = dyn.gravity(q_meas) + self.kp * error + self.kd * derror + mass_d @ qdd_d
            else:
                error, derror = q_d - q_meas, qd_d - qd_est
                mass, bias = dyn.plant_terms(list(q_meas), list(qd_est))
                tau = mass @ (qdd_d + self.kp * error + self.kd * derror) + bias
        # np.minimum/np.maximum: np.clip's own overhead is most of this line's cost
        return np.minimum(np.maximum(tau / self._kt, -self._limit), self._limit)


@jit
def _pd_command(gravity, kp, kd, q_d, q_meas, qd_d, qd_est, feedforward, kt, limit, out):
    """The ``pd`` law's current command (A), clamped: ``g + Kp·e + Kd·ė + M(q_d)·q̈_d`` over
    ``n·T_c``, numpy's element-wise operations of :meth:`JointController.command_a` in their order."""
    for j in range(out.shape[0]):
        tau = gravity[j] + kp[j] * (q_d[j] - q_meas[j]) + kd[j] * (qd_d[j] - qd_est[j]) + feedforward[j]
        command = tau / kt[j]
        if command < -limit[j]:          # np.maximum(…, −limit); a NaN stays NaN as there
            command = -limit[j]
        if command > limit[j]:           # np.minimum(…, limit)
            command = limit[j]
        out[j] = command
