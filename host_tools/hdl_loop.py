"""The gateware in the closed loop: the engine (and the FPGA's joint controller) in the Amaranth simulator.

Owns :class:`HdlLoopObserver`, the observer of ``--observer hdl``: it drives the whole
``sim.closed_loop.ClosedLoop`` from a testbench of the engine (``host_tools.engine_sim``), or of
engine + joint controller (``host_tools.control_sim``) when the loop runs the FPGA's controller,
each update feeding the HDL's outputs back to the loop.  The bit-exact observer it wraps
(``host_tools.loop_observers.FixedPointLoopObserver``) supplies the program and the conversions;
its model is not run.  It must not model the gateware.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from jointguard.hdl.qformat import CURRENT_A, VELOCITY_CPS

from .control_sim import ControlStep, simulate_engine_and_control
from .engine_sim import EngineStep, simulate_engine
from .loop_controllers import FpgaJointController
from .loop_observers import FixedPointLoopObserver, front_end_codes

__all__ = ["HdlLoopObserver"]


def _engine_state(engine_outputs) -> SimpleNamespace:
    """What the FPGA controller reads of the engine after an update (as ``BitExactObserver``)."""
    return SimpleNamespace(
        residual_codes=list(engine_outputs.residual_codes), gravity_codes=list(engine_outputs.gravity_codes),
        flags=sum((int(c) << (2 * i)) | (int(k) << (2 * i + 1))
                  for i, (c, k) in enumerate(zip(engine_outputs.contact, engine_outputs.collision))))


class HdlLoopObserver:
    """``--observer hdl``: :meth:`run` drives the loop with the gateware in the simulator
    (``simulator``: ``"amaranth"`` or ``"cxxrtl"``)."""

    def __init__(self, fixed: FixedPointLoopObserver, simulator: str = "amaranth"):
        self.fixed = fixed
        self.program = fixed.program
        self.simulator = simulator

    def run(self, loop) -> None:
        """Run ``loop`` to its end with the engine (and the FPGA's controller, when the loop uses
        it) in the Amaranth simulator."""
        if isinstance(loop.controller, FpgaJointController):
            self._run_with_control(loop, loop.controller)
        else:
            self._run_engine(loop)

    def _run_engine(self, loop) -> None:
        fixed, pending = self.fixed, {}

        def steps():
            first = True
            while not loop.done:
                codes, counts, velocity = loop.sample()
                currents, velocities = front_end_codes(fixed.robot, codes, velocity)
                pending["counts"], pending["velocity"] = counts, velocity
                yield EngineStep(tuple(currents), tuple(int(c) for c in counts), tuple(velocities), restart=first)
                first = False

        def on_update(index, out):
            fixed.engine_state = _engine_state(out)
            loop.advance(fixed.output(out, pending["counts"], pending["velocity"]))

        simulate_engine(self.program, steps(), on_update=on_update, simulator=self.simulator)

    def _run_with_control(self, loop, controller: FpgaJointController) -> None:
        """Engine + controller in one simulation; each update the HDL's commands replace the
        model's (the loop's controller is swapped for a shim returning them; the model is not
        run).  Afterwards ``controller.hdl_commands`` holds the commands (CURRENT_A codes) and
        ``controller.refusals`` the refused segments."""
        fixed, robot = self.fixed, self.fixed.robot
        hold = tuple(st.hold for st in controller.model.trajectory.joints)
        pending = {}
        commands = controller.hdl_commands = []

        class _Shim:
            """The loop's controller: the HDL's commands of the update (``trigger`` is the
            engine's own stop in hardware; recorded only)."""

            reacting = False
            reacted_at_s = None

            def trigger(self, t_s, q_meas):
                if not self.reacting:
                    self.reacting, self.reacted_at_s = True, t_s
                    controller.reacting, controller.reacted_at_s = True, t_s

            def command_a(self, t_s, q_meas, qd_est, reference_now, residual_nm, period_s):
                return np.array(pending["command"], dtype=float) * CURRENT_A.lsb

        kind = loop.controller_kind
        loop.set_controller(_Shim(), kind)

        def steps():
            first = True
            k = 0
            while not loop.done:
                codes, counts, velocity = loop.sample()
                currents, velocities = front_end_codes(robot, codes, velocity)
                # the controller's sample as FpgaJointController computes it from the loop's output
                control_position = tuple(robot.to_counts(robot.to_rad(counts)))
                control_velocity = tuple(VELOCITY_CPS.to_int(float(v), saturate=True)
                                         for v in robot.to_counts_per_s(velocity))
                pending["counts"], pending["velocity"] = counts, velocity
                pending["segments"] = tuple(controller.segments.get(k, ()))
                yield ControlStep(tuple(currents), tuple(int(c) for c in counts), tuple(velocities),
                                  segments=pending["segments"], control_position=control_position,
                                  control_velocity=control_velocity, restart=first)
                first = False
                k += 1

        def on_update(index, out):
            for seg, status in zip(pending["segments"], out.segment_statuses):
                if status:
                    controller.refusals.append((index, seg, status))
            pending["command"] = out.current_codes
            commands.append(out.current_codes)
            fixed.engine_state = _engine_state(out.engine)
            loop.advance(fixed.output(out.engine, pending["counts"], pending["velocity"]))

        try:
            simulate_engine_and_control(self.program, controller.config, steps(), hold_counts=hold,
                                        on_update=on_update, simulator=self.simulator)
        finally:
            loop.set_controller(controller, kind)
            controller.k = len(commands)
