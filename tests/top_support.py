# amaranth: UnusedElaboratable=no
"""Shared set-up of the FPGA top's tests (``tests/test_top.py``, ``tests/test_registers.py``):
the one place that compiles a robot's observer for the top, so that a change of the compiler's
call is made here only."""

from __future__ import annotations

from jointguard.hdl.frontend import SensorFrontEnd
from jointguard.hdl.joint_control import ControlConfig
from jointguard.hdl.top import JointGuardTop
from jointguard.host_tools.compiler import compile_observer
from jointguard.host_tools.register_map import register_map_for
from jointguard.sim.observer_config import ObserverConfig
from jointguard.sim.robot import load_robot


def compile_program(robot, update_hz: float = 1000.0, **observer_options):
    """The robot's observer program for the top (default observer configuration)."""
    return compile_observer(robot, ObserverConfig.for_robot(robot, update_hz=update_hz, **observer_options))


def build_top(robot_name: str, clock_hz: float, update_hz: float = 1000.0, program=None, control=None,
              make_top: bool = True, **control_options):
    """``(robot, program, control config, front end, register map, top)``; the controller's
    gains 0 unless given (``ControlConfig.from_robot`` options); top None unless ``make_top``."""
    robot = load_robot(robot_name)
    program = compile_program(robot, update_hz) if program is None else program
    control = ControlConfig.from_robot(robot, program, int(update_hz), **control_options) if control is None else control
    frontend = SensorFrontEnd.from_robot(robot, clock_hz=clock_hz, update_hz=update_hz)
    rmap = register_map_for(robot, program, control, frontend)
    top = JointGuardTop(frontend, program, control, rmap) if make_top else None
    return robot, program, control, frontend, rmap, top
