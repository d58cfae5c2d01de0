"""The simulated joint controller: the PD law's compiled command against its numpy form."""

import numpy as np
import pytest

from jointguard.sim.controller import JointController
from jointguard.sim.dynamics import Dynamics
from jointguard.sim.robot import load_robot


@pytest.mark.parametrize("name", ["paper-2r", "ur5"])
def test_pd_command_is_the_numpy_law_bit_for_bit(name):
    """``pd``: clamp((g(q) + Kp·e + Kd·ė + M(q_d)·q̈_d) / (n·T_c), ±limit), the compiled sum
    (``_pd_command``) equal to numpy's element-wise form, saturated commands included; lists as
    inputs take numpy's path and give the same."""
    robot = load_robot(name)
    dyn = Dynamics(robot)
    q0 = np.asarray(robot.home_rad, dtype=float)
    ctrl = JointController(robot, dyn, q0)
    limit = np.array([j.current_limit_a for j in robot.joints])
    rng = np.random.default_rng(11)
    saturated = 0
    for _ in range(200):
        size = rng.choice([0.002, 0.3])                  # small errors, and saturating ones
        q_meas, qd_est = q0 + rng.normal(0, size, robot.n_dof), rng.normal(0, 3 * size, robot.n_dof)
        reference = (q0 + rng.normal(0, size, robot.n_dof), rng.normal(0, 3 * size, robot.n_dof),
                     rng.normal(0, 15 * size, robot.n_dof))
        tau = (dyn.gravity(q_meas) + ctrl.kp * (reference[0] - q_meas) + ctrl.kd * (reference[1] - qd_est)
               + dyn.mass_matrix(reference[0]) @ reference[2])
        want = np.minimum(np.maximum(tau / robot.torque_per_amp(), -limit), limit)
        got = ctrl.command_a(0.0, q_meas, qd_est, reference, np.zeros(robot.n_dof), 1e-3)
        assert np.array_equal(got, want)
        listed = ctrl.command_a(0.0, q_meas.tolist(), qd_est.tolist(), reference, np.zeros(robot.n_dof), 1e-3)
        assert np.array_equal(listed, want)
        saturated += int(np.any(np.abs(want) == limit))
    assert 0 < saturated < 200
