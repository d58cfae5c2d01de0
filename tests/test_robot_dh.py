"""sim.robot_dh: DH and modified-DH rows give the textbook chain transforms, and each row's
inertial sits in the link frame the module docstring names."""

import math

import numpy as np
import pytest

from jointguard.sim.robot import Inertial, RobotDescriptionError
from jointguard.sim.robot_dh import robot_from_dh


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _tx(x):
    out = np.eye(4)
    out[0, 3] = x
    return out


def _tz(z):
    out = np.eye(4)
    out[2, 3] = z
    return out


def _rows(seed: int, n: int = 4):
    rng = np.random.default_rng(seed)
    return [dict(a=rng.uniform(-0.4, 0.4), alpha=rng.uniform(-math.pi, math.pi), d=rng.uniform(-0.3, 0.3),
                 theta=rng.uniform(-math.pi, math.pi),
                 inertial=Inertial(1.0, rng.uniform(-0.1, 0.1, 3), np.diag([0.01, 0.012, 0.015])))
            for _ in range(n)]


def _moved_joint_frames(robot, q):
    """Base -> joint frame i after its motion Rz(q_i), for every joint (our stored convention)."""
    frame, out = np.eye(4), []
    for joint, qi in zip(robot.joints, q):
        assert joint.axis == pytest.approx([0, 0, 1])
        frame = frame @ joint.origin @ _rz(qi)
        out.append(frame)
    return out


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_standard_rows_give_rz_tz_tx_rx_and_inertia_at_the_far_end(seed):
    rows = _rows(seed)
    robot = robot_from_dh("s", rows, "standard")
    q = np.random.default_rng(100 + seed).uniform(-2, 2, len(rows))
    dh = np.eye(4)
    for i, (row, frame) in enumerate(zip(rows, _moved_joint_frames(robot, q))):
        before = dh
        dh = dh @ _rz(row["theta"] + q[i]) @ _tz(row["d"]) @ _tx(row["a"]) @ _rx(row["alpha"])
        # The moving frame of joint i is DH frame i-1 turned by theta_i + q_i ...
        assert frame == pytest.approx(before @ _rz(row["theta"] + q[i]), abs=1e-12)
        # ... and the row's centre of mass, given in DH frame i (far end of link i), lands at
        # the same base point through either route.
        com_base = frame[:3, :3] @ robot.joints[i].link.com_m + frame[:3, 3]
        assert com_base == pytest.approx((dh @ np.append(row["inertial"].com_m, 1.0))[:3], abs=1e-12)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_modified_row_i_carries_a_and_alpha_of_link_i_minus_1(seed):
    rows = _rows(seed)
    robot = robot_from_dh("m", rows, "modified")
    q = np.random.default_rng(200 + seed).uniform(-2, 2, len(rows))
    craig = np.eye(4)
    for i, (row, frame) in enumerate(zip(rows, _moved_joint_frames(robot, q))):
        # Craig: T_{i-1,i} = Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(theta_i + q_i) Tz(d_i), row i holding
        # alpha_{i-1}, a_{i-1}: so the row's a, alpha act *before* its joint's rotation.
        craig = craig @ _rx(row["alpha"]) @ _tx(row["a"]) @ _rz(row["theta"] + q[i]) @ _tz(row["d"])
        assert frame @ _tz(row["d"]) == pytest.approx(craig, abs=1e-12)
        # The row's inertial is in Craig's frame i, on joint axis i.
        com_base = frame[:3, :3] @ robot.joints[i].link.com_m + frame[:3, 3]
        assert com_base == pytest.approx((craig @ np.append(row["inertial"].com_m, 1.0))[:3], abs=1e-12)
    # The first row's a, alpha place joint 1 in the base frame.
    assert robot.joints[0].origin[:3, 3] == pytest.approx([rows[0]["a"], 0, 0])


def test_unknown_convention_and_missing_inertial_are_named():
    with pytest.raises(RobotDescriptionError, match="DH convention 'craig'; expected standard or modified"):
        robot_from_dh("x", _rows(1), "craig")
    with pytest.raises(RobotDescriptionError, match="DH row 1: missing inertial"):
        robot_from_dh("x", [dict(a=0.1)])
