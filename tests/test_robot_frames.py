"""sim.robot_frames: rotations, URDF rpy, and moving / lumping link inertias (closed forms)."""

import math

import numpy as np
import pytest

from jointguard.sim.robot import Inertial
from jointguard.sim.robot_frames import inertial_in_parent, lumped_inertial, rot_x, rot_z, rpy_rotation, transform


def test_rpy_is_rz_ry_rx():
    r, p, y = 0.3, -0.7, 1.9
    c, s = math.cos(p), math.sin(p)
    rot_y = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    assert rpy_rotation(r, p, y) == pytest.approx(rot_z(y) @ rot_y @ rot_x(r), abs=1e-15)
    assert rot_z(math.pi / 2) @ [1, 0, 0] == pytest.approx([0, 1, 0], abs=1e-15)
    assert rot_x(math.pi / 2) @ [0, 0, 1] == pytest.approx([0, -1, 0], abs=1e-15)


def test_inertial_in_parent_rotates_the_tensor_and_moves_the_centre_of_mass():
    body = Inertial(2.0, np.array([0.1, 0.0, 0.0]), np.diag([1.0, 2.0, 3.0]))
    moved = inertial_in_parent(transform(rot_z(math.pi / 2), [0.0, 0.0, 0.5]), body)
    assert moved.mass_kg == 2.0
    assert moved.com_m == pytest.approx([0.0, 0.1, 0.5], abs=1e-15)
    assert moved.inertia_kgm2 == pytest.approx(np.diag([2.0, 1.0, 3.0]), abs=1e-15)


def test_lumping_two_point_masses_is_the_parallel_axis_theorem():
    m, x = 0.5, 0.2
    left = Inertial(m, np.array([-x, 0.0, 0.0]), np.zeros((3, 3)))
    right = Inertial(m, np.array([x, 0.0, 0.0]), np.zeros((3, 3)))
    lumped = lumped_inertial(left, right)
    assert lumped.mass_kg == 2 * m
    assert lumped.com_m == pytest.approx([0, 0, 0], abs=1e-15)
    assert lumped.inertia_kgm2 == pytest.approx(np.diag([0.0, 2 * m * x * x, 2 * m * x * x]), abs=1e-15)
    massless = lumped_inertial(Inertial(0.0, np.zeros(3), np.eye(3)), Inertial(0.0, np.ones(3), np.eye(3)))
    assert massless.mass_kg == 0.0 and massless.inertia_kgm2 == pytest.approx(2 * np.eye(3))
