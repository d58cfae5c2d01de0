"""A robot's CAN device: its node profile, the device files written to disk, and its bus load.

Owns :func:`robot_device` (a robot → its FPGA design, ``host_tools.fpga.build_fpga``, and the
CANopen :class:`~jointguard.protocol.dictionary.DeviceProfile` of its node),
:func:`export_protocol` (``jointguard protocol export``: EDS, DBC, register map and PDO packing
JSON) and :func:`bus_load_report` (``jointguard bus load``).  It must not define an object, a
frame or a formula (``protocol`` does).
"""

from __future__ import annotations

import pathlib
from dataclasses import dataclass

from jointguard.board import FPGA_CLOCK_HZ
from jointguard.protocol.busload import LOAD_LIMIT_PERCENT, BusLoadError, bus_load
from jointguard.protocol.device_files import dbc_text, eds_text, packing_json
from jointguard.protocol.dictionary import DeviceProfile, device_profile
from jointguard.sim.robot import Robot, load_robot

from .fpga import FpgaDesign, build_fpga

__all__ = ["RobotDevice", "robot_device", "export_protocol", "bus_load_report", "file_stem"]


@dataclass(frozen=True)
class RobotDevice:
    """One robot's FPGA design (``host_tools.fpga.build_fpga``) and its node's profile."""

    design: FpgaDesign
    profile: DeviceProfile

    robot = property(lambda self: self.design.robot)
    program = property(lambda self: self.design.program)
    control = property(lambda self: self.design.control)
    frontend = property(lambda self: self.design.frontend)
    register_map = property(lambda self: self.design.register_map)

    def fpga(self):
        """A new whole FPGA (``hdl.fpga.JointGuardFpga``: top + node) of this device, with a
        front end of its own (as ``FpgaDesign.top``)."""
        from jointguard.hdl.fpga import JointGuardFpga
        d = self.design
        return JointGuardFpga(d.new_frontend(), d.program, d.control, d.register_map, self.profile, d.clock_hz)


def robot_device(robot, *, clock_hz: float = FPGA_CLOCK_HZ, node_id: int = 1, config=None,
                 **options) -> RobotDevice:
    """The device of ``robot`` (a Robot, a built-in name or a file): ``build_fpga`` (the
    observer ``config``, default the robot file's; ``options`` to it) at ``clock_hz``, and the
    node's profile at ``node_id``."""
    robot = robot if isinstance(robot, Robot) else load_robot(robot)
    design = build_fpga(robot, config, clock_hz=clock_hz, **options)
    update_hz = round(design.config.update_hz)
    profile = device_profile(design.register_map, update_hz=update_hz, robot_name=robot.name, node_id=node_id)
    return RobotDevice(design, profile)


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
