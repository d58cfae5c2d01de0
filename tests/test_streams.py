"""Tests of host_tools/streams.py: the smooth motion starts at rest, its counts and counts/s
agree, and an external torque lowers the motor currents by exactly that torque."""

import numpy as np

from jointguard.hdl.qformat import CURRENT_A, VELOCITY_CPS
from jointguard.host_tools.streams import smooth_motion_codes
from jointguard.sim.dynamics import Dynamics
from jointguard.sim.robot import load_robot

PERIOD = 1e-3


def test_starts_at_rest_and_counts_follow_the_velocity():
    robot = load_robot("paper-2r")
    stream = smooth_motion_codes(robot, Dynamics(robot), 400, PERIOD, seed=5)
    assert len(stream) == 400
    _, counts0, velocity0 = stream[0]
    assert velocity0 == [0, 0]
    counts = np.array([row[1] for row in stream], dtype=float)
    cps = np.array([[VELOCITY_CPS.to_float(v) for v in row[2]] for row in stream])
    # the counts' finite difference is the reported counts/s (central difference, to rounding)
    diff = (counts[2:] - counts[:-2]) / (2 * PERIOD)
    assert np.max(np.abs(diff - cps[1:-1])) < 1.0 / PERIOD + 0.01 * np.max(np.abs(cps))
    assert np.max(np.abs(cps)) > 100            # it moves


def test_current_is_inverse_dynamics_plus_friction_minus_external():
    robot = load_robot("paper-2r")
    dyn = Dynamics(robot)
    base = smooth_motion_codes(robot, dyn, 50, PERIOD, seed=2, friction_scale=0.0)
    pushed = smooth_motion_codes(robot, dyn, 50, PERIOD, seed=2, friction_scale=0.0, external_nm=2.0)
    kt = robot.torque_per_amp()
    for (i0, q0, v0), (i1, q1, v1) in zip(base, pushed):
        assert (q0, v0) == (q1, v1)
        shift_a = [(a - b) * CURRENT_A.lsb for a, b in zip(i0, i1)]
        assert np.allclose(shift_a, 2.0 / kt, atol=2 * CURRENT_A.lsb)
