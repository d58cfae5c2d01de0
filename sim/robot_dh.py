"""Robots from Denavit–Hartenberg tables: standard DH and modified (Craig) DH.

Owns the conversion of DH rows into the project's joint convention (``sim.robot``: a fixed
``origin`` from the parent link frame to the joint frame at q = 0, then a motion about/along the
joint frame's z).  It must not read files (``sim.robot_toml`` turns a TOML table into rows),
validate anything itself beyond the row's numbers (``Robot.validated`` does), or compute
dynamics.

Which row carries what
----------------------
Rows are numbered from 1 and row i describes joint i and the link it moves (link i).

* **Standard DH** (``convention="standard"``): row i holds a_i, alpha_i, d_i, theta_i and the
  link transform is ``T_{i-1,i} = Rz(theta_i + q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``.  Link frame i
  sits at the *far* end of link i (on the axis of joint i + 1); the row's ``inertial`` is
  expressed there.
* **Modified DH** (``convention="modified"``, Craig 1989): row i holds **a_{i-1}, alpha_{i-1}**
  (the common normal from axis i − 1 to axis i: the link *before* joint i) together with d_i,
  theta_i, and ``T_{i-1,i} = Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(theta_i + q_i) Tz(d_i)``.  So the
  first row's ``a``, ``alpha`` place joint 1 in the base frame (often 0, 0), each link length
  appears one row *later* than in standard DH, and the length of the last link (to the tool)
  appears in no row: it does not change the dynamics, which only need the last link's inertia.
  Link frame i sits on axis i (at the joint); the row's ``inertial`` is expressed there.

For a prismatic joint d_i is the offset added to the joint variable (theta_i stays fixed).
Lengths in m, angles in rad.
"""

from __future__ import annotations

import numpy as np

from .robot_model import Joint, Robot, RobotDescriptionError, _finite
from .robot_frames import inertial_in_parent, rot_x, rot_z, transform

__all__ = ["robot_from_dh"]


def robot_from_dh(name: str, rows: list[dict], convention: str = "standard", **robot_kw) -> Robot:
    """Build a robot from DH rows.

    Each row has ``a`` (m), ``alpha`` (rad), ``d`` (m), ``theta`` (rad, offset), ``type``
    (revolute/prismatic), ``inertial`` (an :class:`Inertial` in the DH link frame i) and any
    :class:`Joint` drive field.  ``convention`` is ``standard`` (T = Rz(θ)Tz(d)Tx(a)Rx(α),
    link frame i at the far end of link i) or ``modified`` (Craig: T = Rx(α)Tx(a)Rz(θ)Tz(d), row
    i carrying a_{i-1}, alpha_{i-1}, link frame i on joint axis i; see the module docstring).
    """
    if convention not in ("standard", "modified"):
        raise RobotDescriptionError(f"robot '{name}': DH convention '{convention}'; expected standard or modified")
    joints: list[Joint] = []
    pending = np.eye(4)       # fixed transform accumulated since the previous joint frame
    z_axis = np.array([0.0, 0.0, 1.0])
    for index, row in enumerate(rows):
        where = f"robot '{name}': DH row {index + 1}"
        try:
            a, alpha, d, theta = (float(row.get(k, 0.0)) for k in ("a", "alpha", "d", "theta"))
        except (TypeError, ValueError) as exc:
            raise RobotDescriptionError(f"{where}: {exc}") from None
        _finite([a, alpha, d, theta], where)
        kind = row.get("type", "revolute")
        drive = {k: v for k, v in row.items() if k not in ("a", "alpha", "d", "theta", "type", "inertial", "name", "link_name")}
        if "inertial" not in row:
            raise RobotDescriptionError(f"{where}: missing inertial (mass, com, inertia)")
        inertial = row["inertial"]
        if convention == "standard":
            # Motion Rz(q + θ) (or Tz(q + d)) first; the link frame follows after Tz(d) Tx(a) Rx(α).
            origin = pending @ transform(rot_z(theta), [0, 0, 0] if kind == "revolute" else [0, 0, d])
            post = transform(np.eye(3), [0, 0, d if kind == "revolute" else 0.0]) @ transform(rot_x(alpha), [a, 0, 0])
        else:
            origin = pending @ transform(rot_x(alpha), [a, 0, 0]) @ transform(rot_z(theta), [0, 0, 0])
            post = transform(np.eye(3), [0, 0, d]) if kind == "revolute" else np.eye(4)
            if kind == "prismatic":
                origin = origin @ transform(np.eye(3), [0, 0, d])
        link = inertial_in_parent(post, inertial)
        joints.append(Joint(name=row.get("name", f"joint{index + 1}"), kind=kind, origin=origin, axis=z_axis,
                            link=link, link_name=row.get("link_name", f"link{index + 1}"), **drive))
        pending = post
    return Robot(name=name, joints=tuple(joints), **robot_kw).validated()

