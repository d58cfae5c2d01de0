"""Rigid-body frame arithmetic shared by the robot-description readers.

Owns the elementary rotations, URDF roll-pitch-yaw, homogeneous transforms, and the two
operations on link inertias that the readers need when they move a body between frames:
re-expressing an :class:`~jointguard.sim.robot.Inertial` given in a child frame in its parent
frame, and lumping two bodies into one (parallel-axis theorem), which also puts a payload on an
arm's last link (:func:`with_payload`).  The DH reader (``sim.robot_dh``), the URDF reader
(``sim.robot_urdf``) and the robot files' ``[payload]`` (``sim.robot_toml``) use it.  It must not read files,
validate descriptions (``sim.robot``) or compute dynamics (``sim.dynamics``).

Angles in rad, lengths in m, masses in kg, inertias in kg·m².  A transform ``parent_from_child``
is a (4, 4) array that maps child-frame coordinates to parent-frame coordinates.
"""

from __future__ import annotations

import math

import numpy as np

from dataclasses import replace

from .robot_model import Inertial, RobotDescriptionError

__all__ = ["rot_x", "rot_z", "rpy_rotation", "transform", "inertial_in_parent", "lumped_inertial", "with_payload"]


def rot_x(a: float) -> np.ndarray:
    """Rotation by ``a`` rad about x."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_z(a: float) -> np.ndarray:
    """Rotation by ``a`` rad about z."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def rpy_rotation(r: float, p: float, y: float) -> np.ndarray:
    """URDF roll-pitch-yaw: R = Rz(y) Ry(p) Rx(r)."""
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def transform(rot: np.ndarray, xyz) -> np.ndarray:
    """The (4, 4) homogeneous transform of rotation ``rot`` and translation ``xyz`` (m)."""
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = xyz
    return out


def inertial_in_parent(parent_from_child: np.ndarray, inertial: Inertial) -> Inertial:
    """Re-express ``inertial`` (given in a child frame) in the parent frame."""
    rot = parent_from_child[:3, :3]
    return Inertial(inertial.mass_kg, parent_from_child[:3, :3] @ inertial.com_m + parent_from_child[:3, 3],
                    rot @ inertial.inertia_kgm2 @ rot.T)


def lumped_inertial(a: Inertial, b: Inertial) -> Inertial:
    """Lump two bodies given in one frame into one (parallel-axis theorem)."""
    mass = a.mass_kg + b.mass_kg
    if mass == 0:
        return Inertial(0.0, np.zeros(3), a.inertia_kgm2 + b.inertia_kgm2)
    com = (a.mass_kg * a.com_m + b.mass_kg * b.com_m) / mass

    def shifted(body: Inertial) -> np.ndarray:
        d = body.com_m - com
        return body.inertia_kgm2 + body.mass_kg * (np.dot(d, d) * np.eye(3) - np.outer(d, d))

    return Inertial(mass, com, shifted(a) + shifted(b))


def with_payload(robot, mass_kg: float, com_m):
    """``robot`` (``sim.robot.Robot``) with a point-mass payload of ``mass_kg`` (kg, >= 0) at
    ``com_m`` (m, in the last link's frame, the frame its inertia is given in) lumped into the
    last link; its momentum and gravity terms are linear in ``mass_kg``."""
    mass = float(mass_kg)
    com = np.asarray(com_m, dtype=float)
    if not (math.isfinite(mass) and mass >= 0) or com.shape != (3,) or not np.all(np.isfinite(com)):
        raise RobotDescriptionError(f"payload mass {mass_kg!r} kg at {np.asarray(com_m).tolist()} m; expected a "
                                    "finite mass >= 0 at a finite point [x, y, z]")
    last = robot.joints[-1]
    link = lumped_inertial(replace(last.link, com_m=np.asarray(last.link.com_m, dtype=float)),
                           Inertial(mass, com, np.zeros((3, 3))))
    return replace(robot, joints=robot.joints[:-1] + (replace(last, link=link),))
