"""Closed-loop runs with the observer and controller the settings ask for.

Owns the choice that ``sim.closed_loop`` leaves to its caller: which observer object runs in the
loop (``settings.observer``: the float reference, the bit-exact model
``host_tools.loop_observers.FixedPointLoopObserver`` or the engine in the Amaranth simulator
``host_tools.hdl_loop.HdlLoopObserver``) and whether the FPGA's joint controller
(``host_tools.loop_controllers.FpgaJointController``) replaces the float controller.  It holds no
observer or controller arithmetic.
"""

from __future__ import annotations

from jointguard.sim.closed_loop import SimulationResult, SimulationSettings, simulate
from jointguard.sim.trajectory import Quintic

from .loop_controllers import FpgaJointController
from .loop_observers import FixedPointLoopObserver

__all__ = ["simulate_run", "fixed_point_observer", "fpga_controller"]


def fixed_point_observer(loop):
    """The bit-exact observer of ``loop``'s settings (a ``make_observer`` for ``simulate``)."""
    return FixedPointLoopObserver(loop.settings, loop.dynamics)


def fpga_controller(loop, observer):
    """``(FpgaJointController, "fpga")`` where the FPGA's controller can run the scenario — a
    quintic move and a reaction the FPGA implements (not the daemon's ``admittance``) — else
    None: the float controller stays (the summary's ``controller`` says which ran)."""
    if isinstance(loop.scenario.reference, Quintic) and loop.settings.reaction != "admittance":
        fixed = getattr(observer, "fixed", observer)
        return FpgaJointController.for_loop(loop, fixed), "fpga"
    return None


def simulate_run(settings: SimulationSettings, *, simulator: str = "amaranth") -> SimulationResult:
    """``sim.closed_loop.simulate`` with the observer of ``settings.observer`` ("float", "fixed"
    or "hdl"); the fixed-point observers run with the FPGA's controller where it applies.  The
    summary gains ``program_sha256`` and ``cycles_per_update`` of the compiled program (also
    for "float": the program the same configuration exports).  ``simulator``: the gateware's
    simulator for "hdl" (``"amaranth"`` or ``"cxxrtl"``)."""
    if settings.observer == "float":
        result = simulate(settings)
        from .compiler import compile_observer
        program = compile_observer(settings.robot, settings.observer_config)
    else:
        built = {}

        def make_observer(loop):
            fixed = fixed_point_observer(loop)
            built["program"] = fixed.program
            if settings.observer == "hdl":
                from .hdl_loop import HdlLoopObserver
                return HdlLoopObserver(fixed, simulator)
            return fixed

        result = simulate(settings, make_observer=make_observer, make_controller=fpga_controller)
        program = built["program"]
    result.summary["program_sha256"] = program.sha256
    result.summary["cycles_per_update"] = program.cycles_per_update()
    return result
