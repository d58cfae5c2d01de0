"""A robot's CAN device: its node profile, the device files written to disk, and its bus load.

Owns :func:`robot_device` (a robot → its compiled observer, controller constants, front end,
register map and CANopen :class:`~jointguard.protocol.dictionary.DeviceProfile`, as the FPGA
of ``hdl.fpga`` is built from them), :func:`export_protocol` (``jointguard protocol export``:
EDS, DBC, register map and PDO packing JSON) and :func:`bus_load_report` (``jointguard bus
load``).  It must not define an object, a frame or a formula (``protocol`` does).
"""

from __future__ import annotations

import pathlib
from dataclasses import dataclass

from jointguard.board import FPGA_CLOCK_HZ
from jointguard.hdl.frontend import SensorFrontEnd
from jointguard.hdl.joint_control import ControlConfig
from jointguard.protocol.busload import LOAD_LIMIT_PERCENT, BusLoadError, bus_load
from jointguard.protocol.device_files import dbc_text, eds_text, packing_json
from jointguard.protocol.dictionary import DeviceProfile, device_profile
from jointguard.protocol.registers import RegisterMap

from jointguard.sim.robot import Robot, load_robot

from .export import observer_program
from .register_map import register_map_for

__all__ = ["RobotDevice", "robot_device", "export_protocol", "bus_load_report", "file_stem"]


@dataclass
class RobotDevice:
    """What the FPGA of one robot is built from (``hdl.fpga.JointGuardFpga``)."""

    robot: object
    program: object
    control: ControlConfig
    frontend: SensorFrontEnd
    register_map: RegisterMap
    profile: DeviceProfile


def robot_device(robot, *, clock_hz: float = FPGA_CLOCK_HZ, node_id: int = 1, config=None, program=None,
                 **control_options) -> RobotDevice:
    """The device of ``robot`` (a Robot, a built-in name or a file): the observer of the robot
    file (``export.observer_program``), ``ControlConfig.from_robot`` (``control_options``), the
    front end at ``clock_hz``, the register map and the node's profile."""
    robot = robot if isinstance(robot, Robot) else load_robot(robot)
    program = observer_program(robot, config) if program is None else program
    update_hz = round(1.0 / program.sample_period_s)
    control = ControlConfig.from_robot(robot, program, update_hz, **control_options)
    frontend = SensorFrontEnd.from_robot(robot, clock_hz=clock_hz, update_hz=update_hz)
    frontend._MustUse__silence = True           # a protocol export reads its settings only; a top may elaborate it
    rmap = register_map_for(robot, program, control, frontend)
    profile = device_profile(rmap, update_hz=update_hz, robot_name=robot.name, node_id=node_id)
    return RobotDevice(robot, program, control, frontend, rmap, profile)


def file_stem(robot_name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in robot_name).strip("_") or "robot"


def export_protocol(robot, out_dir, *, node_id: int = 1) -> list[pathlib.Path]:
    """Write ``<robot>.eds``, ``<robot>.dbc`` (cp1252, as DBC tools read it), the register map
    and the PDO packing (JSON) of ``robot``'s node into ``out_dir``; returns the paths."""
    device = robot_device(robot, node_id=node_id)
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stem = file_stem(device.robot.name)
    files = [(f"{stem}.eds", eds_text(device.profile), "utf-8"),
             (f"{stem}.dbc", dbc_text(device.profile), "cp1252"),
             (f"{stem}_registers.json", device.register_map.to_json(), "utf-8"),
             (f"{stem}_pdo.json", packing_json(device.profile), "utf-8")]
    paths = []
    for name, text, encoding in files:
        path = out / name
        path.write_text(text, encoding=encoding)
        paths.append(path)
    return paths


def bus_load_report(robot, *, fd: bool = False, sync_hz: float | None = None) -> dict:
    """``protocol.busload.bus_load`` of ``robot``'s default configuration (at ``sync_hz`` if
    given).  Raises :class:`BusLoadError` (one line) above the 70 % limit."""
    report = bus_load(robot_device(robot).profile, fd=fd, sync_hz=sync_hz)
    if not report["fits"]:
        raise BusLoadError(f"bus load {report['total_percent']:.1f} % on {report['bus']} at SYNC {report['sync_hz']:g} Hz "
                           f"for {report['robot']}; expected at most {LOAD_LIMIT_PERCENT} % (lower --sync-hz"
                           + ("" if fd else " or use --fd") + ")")
    return report
