"""Robots from our TOML robot files (the format of ``sim/robots/*.toml``).

Owns reading a TOML robot file: the ``[robot]`` head, the ``[[joint]]`` tables (DH rows or the
drive fields of a URDF's movable joints), ``[joint.link]`` inertias, ``[joint.friction]``,
``[joint.encoder]``, ``[joint.current_sensor]``, ``[contact_points]``, ``[payload]`` and
``[observer]``, and turning them into the arguments of the DH reader (``sim.robot_dh``) or the
URDF reader (``sim.robot_urdf``).  It must not build frames itself, hold defaults of the observer
(``sim.observer_config`` owns them; the ``[observer]`` table is only checked here), or compute
dynamics.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np

from .robot_model import (OBSERVER_OPTION_KEYS, CurrentSensor, Encoder, FrictionParams, Inertial, Robot,
                    RobotDescriptionError, checked_observer_options, example_robot_data_dir)
from .robot_dh import robot_from_dh
from .robot_frames import with_payload
from .robot_urdf import robot_from_urdf

__all__ = ["robot_from_toml", "INERTIA_ORDERS"]


_DRIVE_KEYS = {"gear_ratio", "torque_constant_nm_a", "rotor_inertia_kgm2", "position_limits",
               "velocity_limit", "current_limit_a"}


def _drive_fields(table: dict, where: str) -> dict:
    out = {}
    for key, value in table.items():
        if key in _DRIVE_KEYS:
            out[key] = tuple(value) if key == "position_limits" else value
        elif key == "friction":
            out["friction"] = FrictionParams(**_checked_keys(value, FrictionParams, f"{where} friction"))
        elif key == "encoder":
            out["encoder"] = Encoder(**_checked_keys(value, Encoder, f"{where} encoder"))
        elif key == "current_sensor":
            out["current_sensor"] = CurrentSensor(**_checked_keys(value, CurrentSensor, f"{where} current_sensor"))
    return out


def _checked_keys(table: dict, cls, where: str) -> dict:
    allowed = set(cls.__dataclass_fields__)
    unknown = set(table) - allowed
    if unknown:
        raise RobotDescriptionError(f"{where}: unknown keys {sorted(unknown)}; expected some of {sorted(allowed)}")
    return dict(table)


#: The orders of the six-value inertia form ``inertia_kgm2 = [...]`` that ``inertia_order``
#: selects; the products are the tensor's off-diagonal entries (I_xy = −∫xy dm, URDF's ``ixy``).
#: The first is the default (what this reader has always assumed): diagonal terms first; the
#: second is the upper triangle row by row, URDF's ``ixx ixy ixz iyy iyz izz``.
INERTIA_ORDERS = ("xx_yy_zz_xy_xz_yz", "xx_xy_xz_yy_yz_zz")


def _inertial_from_table(table: dict, where: str) -> Inertial:
    if "mass_kg" not in table:
        raise RobotDescriptionError(f"{where}: missing mass_kg")
    inertia = table.get("inertia_kgm2")
    if inertia is None:
        raise RobotDescriptionError(
            f"{where}: missing inertia_kgm2 (3 principal moments, 6 values [xx, yy, zz, xy, xz, yz] "
            f"or, with inertia_order = \"{INERTIA_ORDERS[1]}\", [xx, xy, xz, yy, yz, zz], or 3x3)")
    order = table.get("inertia_order", INERTIA_ORDERS[0])
    if order not in INERTIA_ORDERS:
        raise RobotDescriptionError(
            f"{where}: inertia_order = {order!r}; expected one of {', '.join(INERTIA_ORDERS)}")
    arr = np.asarray(inertia, dtype=float)
    if "inertia_order" in table and arr.shape != (6,):
        raise RobotDescriptionError(
            f"{where}: inertia_order = {order!r} given but inertia_kgm2 has shape {arr.shape}; "
            "inertia_order applies to the 6-value form only")
    note = ""
    if arr.shape == (3,):
        tensor = np.diag(arr)
    elif arr.shape == (6,):
        if order == "xx_yy_zz_xy_xz_yz":
            xx, yy, zz, xy, xz, yz = arr
        else:
            xx, xy, xz, yy, yz, zz = arr
        tensor = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
        other = INERTIA_ORDERS[1 - INERTIA_ORDERS.index(order)]
        note = (f" (inertia_kgm2 read as [{order.replace('_', ', ')}]; if the file lists "
                f"[{other.replace('_', ', ')}], set inertia_order = \"{other}\" in this [joint.link])")
    elif arr.shape == (3, 3):
        tensor = arr
    else:
        raise RobotDescriptionError(f"{where}: inertia_kgm2 has shape {arr.shape}; expected 3, 6 or 3x3 values")
    return Inertial(float(table["mass_kg"]), np.asarray(table.get("com_m", [0, 0, 0]), dtype=float),
                    tensor).validated(where, inertia_note=note)


def robot_from_toml(path: str | Path) -> Robot:
    """Load a TOML robot description (format documented in README, "Robot files").

    ``[robot] name, kind = "dh"|"mdh"|"urdf", gravity_m_s2``; for DH kinds one ``[[joint]]``
    table per joint with ``a, alpha, d, theta, type``, drive fields and ``[joint.link]`` inertia
    (``mass_kg, com_m, inertia_kgm2``) in the DH link frame; for ``urdf`` a ``file`` (relative
    to the TOML file or ``example-robot-data:<path>``), optional ``tip_link`` and one
    ``[[joint]]`` of drive fields per movable joint.  ``[joint.friction]``, ``[joint.encoder]``
    and ``[joint.current_sensor]`` tables give those parameters.

    ``[joint.link] inertia_kgm2`` (kg·m², about the centre of mass, in the link frame) takes
    three forms: 3 principal moments ``[xx, yy, zz]``; 6 values, by default in the order
    **[xx, yy, zz, xy, xz, yz]** (``inertia_order = "xx_yy_zz_xy_xz_yz"``), or in URDF's
    attribute order [xx, xy, xz, yy, yz, zz] with ``inertia_order = "xx_xy_xz_yy_yz_zz"``; or a
    3x3 tensor.  The products of inertia are the tensor's off-diagonal entries (as URDF's
    ``ixy``...).  A 6-value tensor that is not physical (a negative principal moment, the
    triangle inequality broken) is reported with the order that was assumed.

    ``[payload]`` (optional): ``mass_kg`` and ``com_m`` (the last link's frame, default its
    origin), a point mass added to the last link (``sim.robot_frames.with_payload``;
    ``jointguard identify --payload`` writes it).

    ``[observer]`` may give ``gain_per_s`` (1/s), ``contact_threshold_nm`` and
    ``collision_threshold_nm`` (N·m per joint, both or neither), ``calibration`` (accepted, not
    read), and any of :data:`~jointguard.sim.robot.OBSERVER_OPTION_KEYS`:
    ``friction_kind``, ``rest_friction``, ``integration``, ``friction_compensation`` (one of
    ``sim.observer_config``'s choice lists), ``update_hz`` (> 0 Hz), ``word_width`` (an
    integer 32..48, bits) and ``contact_threshold_motion``/``collision_threshold_motion`` (per
    joint ``[c1 N·m·s/rad, c2]``: r_th = threshold + c1·|q̇| + c2·|τ_m|);
    ``Robot.observer_options`` holds these last eight.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise RobotDescriptionError(f"robot file '{path}': cannot read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise RobotDescriptionError(f"robot file '{path}': not valid TOML: {exc}") from None
    head = data.get("robot")
    if not isinstance(head, dict):
        raise RobotDescriptionError(f"robot file '{path}': missing [robot] table")
    name = head.get("name", path.stem)
    kind = head.get("kind", "dh")
    rows = data.get("joint", [])
    if not isinstance(rows, list) or not rows:
        raise RobotDescriptionError(f"robot file '{path}': no [[joint]] tables")
    robot_kw = {"source": str(path)}
    if "gravity_m_s2" in head:
        robot_kw["gravity_m_s2"] = np.asarray(head["gravity_m_s2"], dtype=float)
    contacts = {}
    for key, value in data.get("contact_points", {}).items():
        if not (isinstance(value, dict) and "link" in value and "point_m" in value):
            raise RobotDescriptionError(f"robot file '{path}': contact point '{key}' needs link and point_m")
        contacts[key] = (int(value["link"]) - 1, np.asarray(value["point_m"], dtype=float))
    robot_kw["contact_points"] = contacts
    for label in ("home_rad", "goal_rad"):
        if label in head:
            robot_kw[label] = tuple(head[label])
    observer = data.get("observer", {})
    known = ("gain_per_s", "contact_threshold_nm", "collision_threshold_nm", "calibration", *OBSERVER_OPTION_KEYS)
    unknown = set(observer) - set(known)
    if unknown:
        raise RobotDescriptionError(
            f"robot file '{path}': [observer] has unknown keys {sorted(unknown)}; expected some of {', '.join(known)}")
    robot_kw["observer_options"] = checked_observer_options(
        {key: observer[key] for key in OBSERVER_OPTION_KEYS if key in observer}, f"robot file '{path}': [observer]")
    if "gain_per_s" in observer:
        robot_kw["observer_gain_per_s"] = observer["gain_per_s"]
    for key in ("contact_threshold_nm", "collision_threshold_nm"):
        if key in observer:
            robot_kw[key] = tuple(observer[key])
    try:
        if kind in ("dh", "mdh"):
            dh_rows = []
            for index, row in enumerate(rows):
                where = f"robot file '{path}': joint {index + 1}"
                if "link" not in row:
                    raise RobotDescriptionError(f"{where}: missing [joint.link] (mass_kg, com_m, inertia_kgm2)")
                dh = {k: row[k] for k in ("a", "alpha", "d", "theta", "type", "name", "link_name") if k in row}
                dh["inertial"] = _inertial_from_table(row["link"], f"{where} link")
                dh.update(_drive_fields(row, where))
                dh_rows.append(dh)
            robot = robot_from_dh(name, dh_rows, "standard" if kind == "dh" else "modified", **robot_kw)
            return _apply_payload_table(robot, data.get("payload"), path)
        if kind == "urdf":
            file = head.get("file")
            if not file:
                raise RobotDescriptionError(f"robot file '{path}': kind = 'urdf' needs file = '...'")
            if file.startswith("example-robot-data:"):
                urdf_path = example_robot_data_dir() / file.split(":", 1)[1]
            else:
                urdf_path = (path.parent / file)
            drives = [_drive_fields(row, f"robot file '{path}': joint {i + 1}") for i, row in enumerate(rows)]
            robot_kw.pop("source")
            robot = robot_from_urdf(urdf_path, name=name, tip_link=head.get("tip_link"), drives=drives, **robot_kw)
            robot = replace(robot, source=f"{path} ({urdf_path.name})")
            return _apply_payload_table(robot, data.get("payload"), path)
    except TypeError as exc:
        raise RobotDescriptionError(f"robot file '{path}': {exc}") from None
    raise RobotDescriptionError(f"robot file '{path}': kind '{kind}'; expected dh, mdh or urdf")


def _apply_payload_table(robot, table, path):
    """``robot`` with the ``[payload]`` table's point mass on its last link (none: unchanged)."""
    if table is None:
        return robot
    expected = ("expected mass_kg (kg, >= 0) and optionally com_m ([x, y, z] m in the last link's frame, "
                "default its origin)")
    if not isinstance(table, dict) or "mass_kg" not in table or set(table) - {"mass_kg", "com_m"}:
        raise RobotDescriptionError(f"robot file '{path}': [payload] = {table!r}; {expected}")
    mass, com = table["mass_kg"], table.get("com_m", [0.0, 0.0, 0.0])
    numbers = [mass, *com] if isinstance(com, list) and len(com) == 3 else None
    if numbers is None or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                                  for x in numbers) or mass < 0:
        raise RobotDescriptionError(f"robot file '{path}': [payload] mass_kg = {mass!r}, com_m = {com!r}; {expected}")
    return with_payload(robot, float(mass), np.asarray(com, dtype=float))

