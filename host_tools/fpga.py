"""The whole FPGA of one robot, built once: observer program, controller constants, front end, register map, top.

Owns the one recipe that turns a robot description and its observer configuration into the
gateware's parameters — the compiled program (``host_tools.compiler``), the joint controller's
constants (``hdl.joint_control.ControlConfig``: PD gains critically damped on the diagonal of
M(q0), the reactions), the front end (``hdl.frontend.SensorFrontEnd.from_robot``), the register
map (``host_tools.register_map``) — and the top (``hdl.top.JointGuardTop``).  ``hdl export``,
``hdl report``, the FPGA controller in the closed loop and the emulator all build from here, so
they build the same FPGA.  It holds no gateware and no arithmetic of the models.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from jointguard.board import FPGA_CLOCK_HZ
from jointguard.hdl.frontend import SensorFrontEnd
from jointguard.hdl.joint_control import ControlConfig
from jointguard.protocol.registers import RegisterMap
from jointguard.sim.dynamics import Dynamics
from jointguard.sim.observer_config import ObserverConfig

from .compiler import compile_observer
from .program import ObserverProgram
from .register_map import register_map_for

__all__ = ["FpgaDesign", "build_fpga", "control_config_for", "CONTROL_BANDWIDTH_HZ"]

#: Closed-loop bandwidth of each joint's position loop (Hz), as the float controller's
#: (``sim.controller.JointController``).
CONTROL_BANDWIDTH_HZ = 6.0


def control_config_for(robot, program: ObserverProgram, dynamics: Dynamics, q0=None, *,
                       bandwidth_hz: float = CONTROL_BANDWIDTH_HZ, collision_reaction: str = "zero-g",
                       contact_reaction: str = "none", reflex_gain: float = 1.0, **options) -> ControlConfig:
    """The FPGA controller's constants: PD gains critically damped at ``bandwidth_hz`` on the
    diagonal of M(``q0``) (default the robot's home pose, else 0), the reactions and the
    reflex gain; ``options`` go to ``ControlConfig.from_robot``."""
    if q0 is None:
        q0 = robot.home_rad if robot.home_rad is not None else np.zeros(robot.n_dof)
    omega = 2 * math.pi * bandwidth_hz
    inertia = np.diag(dynamics.mass_matrix(np.asarray(q0, dtype=float)))
    return ControlConfig.from_robot(
        robot, program, round(1.0 / program.sample_period_s), kp_nm_rad=list(inertia * omega ** 2),
        kd_nm_s_rad=list(inertia * 2 * omega), reflex_gain=reflex_gain, contact_reaction=contact_reaction,
        collision_reaction=collision_reaction, **options)


@dataclass(frozen=True)
class FpgaDesign:
    """What the FPGA of ``robot`` is made of (:func:`build_fpga`)."""

    robot: object
    config: ObserverConfig
    program: ObserverProgram
    control: ControlConfig
    frontend: SensorFrontEnd        # its settings (never elaborated; :meth:`top` makes its own)
    register_map: RegisterMap
    clock_hz: int

    def new_frontend(self) -> SensorFrontEnd:
        """A new front end of this design (an elaboratable is used once: one per netlist)."""
        return SensorFrontEnd.from_robot(self.robot, clock_hz=self.clock_hz, update_hz=self.config.update_hz)

    def top(self):
        """A new ``hdl.top.JointGuardTop`` of this design, with a front end of its own (one per
        simulation or netlist)."""
        from jointguard.hdl.top import JointGuardTop
        return JointGuardTop(self.new_frontend(), self.program, self.control, self.register_map)


def build_fpga(robot, config: ObserverConfig | None = None, *, clock_hz: float = FPGA_CLOCK_HZ, program=None,
               dynamics: Dynamics | None = None, **control_options) -> FpgaDesign:
    """The FPGA of ``robot`` with the observer ``config`` (default the robot file's) at
    ``clock_hz``; ``program`` reuses an already compiled one; ``control_options`` go to
    :func:`control_config_for`.  Raises ValueError when the clock cannot follow the encoders
    or the update path does not fit one update period (the top's checks)."""
    config = config if config is not None else ObserverConfig.for_robot(robot)
    dynamics = dynamics if dynamics is not None else Dynamics(robot)
    program = program if program is not None else compile_observer(robot, config, dynamics=dynamics)
    control = control_config_for(robot, program, dynamics, **control_options)
    frontend = SensorFrontEnd.from_robot(robot, clock_hz=clock_hz, update_hz=config.update_hz)
    # this one describes the front end's settings (the register map's resets, the design file);
    # it is never elaborated, which Amaranth would otherwise warn about
    frontend._MustUse__silence = True
    register_map = register_map_for(robot, program, control, frontend)
    from jointguard.hdl.top import JointGuardTop
    JointGuardTop.check_parameters(frontend, program, control, register_map)     # before any top exists
    return FpgaDesign(robot, config, program, control, frontend, register_map, int(clock_hz))
