"""Robots from URDF files: the serial chain of a ``<robot>``, its inertias and its limits.

Owns reading a URDF (links' ``<inertial>``, joints' ``<origin>``, ``<axis>``, ``<limit>``),
choosing the chain (to a named tip link, or along the one branch that keeps moving joints), and
merging fixed joints and locked side branches into the moving links as rigid mass.  It must not
read our TOML files (``sim.robot_toml`` passes the drive fields a URDF lacks as ``drives``),
look at visual or collision elements (meshes), or compute dynamics.

A URDF's ``<inertia>`` is read by attribute name (``ixx ixy ixz iyy iyz izz``, about the
centre of mass, in the ``<inertial><origin>`` frame), so its order never matters here.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from .robot_model import Inertial, Joint, Robot, RobotDescriptionError, _finite
from .robot_frames import inertial_in_parent, lumped_inertial, rpy_rotation, transform

__all__ = ["robot_from_urdf"]


def robot_from_urdf(path: str | Path, name: str | None = None, tip_link: str | None = None,
                    drives: list[dict] | None = None, **robot_kw) -> Robot:
    """Load the serial chain of a URDF, from its root link to ``tip_link``.

    Without ``tip_link`` the chain goes to the deepest link reached through the most movable
    joints (fingers of a gripper, being a branch of the same length or shorter, are left out).
    Fixed joints are merged into their parent link; visual and collision elements (meshes) are
    ignored.  ``drives`` gives per-joint drive fields (gear ratio, limits, friction, ...).
    """
    import xml.etree.ElementTree as ET

    path = Path(path)
    label = name or path.stem
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise RobotDescriptionError(f"URDF '{path}': cannot parse: {exc}") from None
    if root.tag != "robot":
        raise RobotDescriptionError(f"URDF '{path}': root element <{root.tag}>; expected <robot>")

    def floats(text: str | None, count: int, what: str, default: str) -> np.ndarray:
        parts = (text if text is not None else default).split()
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise RobotDescriptionError(f"URDF '{path}': {what} = '{text}'; expected {count} numbers") from None
        if len(values) != count:
            raise RobotDescriptionError(f"URDF '{path}': {what} = '{text}'; expected {count} numbers")
        return _finite(values, f"URDF '{path}': {what}")

    def origin_of(element, what: str) -> np.ndarray:
        node = element.find("origin")
        if node is None:
            return np.eye(4)
        xyz = floats(node.get("xyz"), 3, f"{what} origin xyz", "0 0 0")
        rpy = floats(node.get("rpy"), 3, f"{what} origin rpy", "0 0 0")
        return transform(rpy_rotation(*rpy), xyz)

    links: dict[str, Inertial] = {}
    for link in root.findall("link"):
        lname = link.get("name")
        inertial = link.find("inertial")
        if inertial is None:
            links[lname] = Inertial(0.0, np.zeros(3), np.zeros((3, 3)))
            continue
        where = f"URDF '{path}': link '{lname}'"
        mass_node, inertia_node = inertial.find("mass"), inertial.find("inertia")
        if mass_node is None or mass_node.get("value") is None:
            raise RobotDescriptionError(f"{where}: <inertial> without <mass value=...>")
        if inertia_node is None:
            raise RobotDescriptionError(f"{where}: missing inertia (<inertial> has no <inertia>)")
        mass = floats(mass_node.get("value"), 1, f"link '{lname}' mass", "")[0]
        try:
            terms = {k: float(inertia_node.get(k, "0")) for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")}
        except ValueError:
            raise RobotDescriptionError(f"{where}: inertia entries must be numbers: {dict(inertia_node.attrib)}") from None
        tensor = np.array([[terms["ixx"], terms["ixy"], terms["ixz"]],
                           [terms["ixy"], terms["iyy"], terms["iyz"]],
                           [terms["ixz"], terms["iyz"], terms["izz"]]])
        frame = origin_of(inertial, f"link '{lname}' inertial")
        body = Inertial(mass, np.zeros(3), tensor).validated(where)
        links[lname] = inertial_in_parent(frame, body)

    children: dict[str, list] = {}
    parents: set[str] = set()
    child_links: set[str] = set()
    for joint in root.findall("joint"):
        parent, child = joint.find("parent"), joint.find("child")
        if parent is None or child is None:
            raise RobotDescriptionError(f"URDF '{path}': joint '{joint.get('name')}' lacks <parent> or <child>")
        for lname in (parent.get("link"), child.get("link")):
            if lname not in links:
                raise RobotDescriptionError(f"URDF '{path}': joint '{joint.get('name')}' names unknown link '{lname}'")
        children.setdefault(parent.get("link"), []).append(joint)
        parents.add(parent.get("link"))
        child_links.add(child.get("link"))
    roots = [l for l in links if l not in child_links]
    if len(roots) != 1:
        raise RobotDescriptionError(f"URDF '{path}': expected one root link, found {roots}")

    movable = ("revolute", "continuous", "prismatic")

    def child_of(joint) -> str:
        return joint.find("child").get("link")

    def has_movable(joint) -> bool:
        return joint.get("type") in movable or any(has_movable(j) for j in children.get(child_of(joint), []))

    if tip_link is not None:
        if tip_link not in links:
            raise RobotDescriptionError(f"URDF '{path}': tip link '{tip_link}' not found")

        def path_to(lname: str) -> list | None:
            if lname == tip_link:
                return []
            for joint in children.get(lname, []):
                rest = path_to(child_of(joint))
                if rest is not None:
                    return [joint] + rest
            return None

        chain = path_to(roots[0])
    else:
        # Follow the one branch that still has movable joints; where two or more do (the
        # fingers of a gripper), stop: those are locked and carried as rigid mass.
        chain, lname = [], roots[0]
        while True:
            moving = [j for j in children.get(lname, []) if has_movable(j)]
            if len(moving) != 1:
                break
            chain.append(moving[0])
            lname = child_of(moving[0])
    movable_count = sum(j.get("type") in movable for j in chain)
    if movable_count == 0:
        raise RobotDescriptionError(f"URDF '{path}': no movable joint in the chain")
    drives = list(drives or [])
    if drives and len(drives) != movable_count:
        raise RobotDescriptionError(
            f"URDF '{path}': {len(drives)} drive entries for {movable_count} movable joints")
    on_chain = {id(j) for j in chain}

    def rigid_subtree(lname: str, frame: np.ndarray, skip_chain: bool) -> Inertial:
        """Mass of ``lname`` and everything below it (joints locked at 0), in ``frame``'s parent."""
        body = inertial_in_parent(frame, links[lname])
        for joint in children.get(lname, []):
            if skip_chain and id(joint) in on_chain:
                continue
            if joint.get("type") not in movable + ("fixed", "floating", "planar"):
                raise RobotDescriptionError(f"URDF '{path}': joint '{joint.get('name')}' has unsupported type '{joint.get('type')}'")
            body = lumped_inertial(body, rigid_subtree(child_of(joint), frame @ origin_of(joint, f"joint '{joint.get('name')}'"), False))
        return body

    joints: list[Joint] = []
    pending = np.eye(4)       # transform from the last moving link frame to the current link
    for joint in chain:
        jname, jtype = joint.get("name"), joint.get("type")
        child = child_of(joint)
        origin = origin_of(joint, f"joint '{jname}'")
        if jtype not in movable:
            if jtype != "fixed":
                raise RobotDescriptionError(f"URDF '{path}': joint '{jname}' has unsupported type '{jtype}'")
            pending = pending @ origin
            if joints:
                last = joints[-1]
                joints[-1] = replace(last, link=lumped_inertial(last.link, rigid_subtree(child, pending, True)))
            continue
        axis = floats(joint.find("axis").get("xyz") if joint.find("axis") is not None else None, 3,
                      f"joint '{jname}' axis", "1 0 0")
        limit = joint.find("limit")
        drive = dict(drives[len(joints)]) if drives else {}
        if limit is not None and jtype != "continuous":
            lower = float(limit.get("lower", "0"))
            upper = float(limit.get("upper", "0"))
            drive.setdefault("position_limits", (lower, upper))
        elif jtype == "continuous":
            drive.setdefault("position_limits", (-2 * math.pi, 2 * math.pi))
        if limit is not None and limit.get("velocity") is not None:
            drive.setdefault("velocity_limit", float(limit.get("velocity")))
        joints.append(Joint(name=jname, kind="prismatic" if jtype == "prismatic" else "revolute",
                            origin=pending @ origin, axis=axis, link=rigid_subtree(child, np.eye(4), True),
                            link_name=child, **drive))
        pending = np.eye(4)
    return Robot(name=label, joints=tuple(joints), source=str(path), **robot_kw).validated()

