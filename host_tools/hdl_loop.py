"""The gateware in the closed loop: the engine (and the FPGA's joint controller) in a gateware simulator.

Owns :class:`HdlLoopObserver`, the observer of ``--observer hdl``: it drives the whole
``sim.closed_loop.ClosedLoop`` from a testbench of the engine (``host_tools.engine_sim``), or of
engine + joint controller (``host_tools.control_sim``) when the loop runs the FPGA's controller,
each update feeding the HDL's outputs back to the loop.  The bit-exact observer it wraps
(``host_tools.loop_observers.FixedPointLoopObserver``) supplies the program and the conversions;
its model is not run.  It must not model the gateware.

On CXXRTL the same port protocol as those testbenches (the strobes, the inputs, ``update``, the
waits for ``done``, the reads) runs as :class:`~jointguard.host_tools.cxxrtl.PortSequence` objects
(:class:`SequencedUpdatePath`): one call into the compiled model per update instead of one per
``ctx.set``/``ctx.get``/wait; the outputs are read by the testbenches' own readers
(``engine_sim.read_engine_outputs``).  ``tests/test_cxxrtl.py`` checks it against the Amaranth
testbench, update by update.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
from amaranth.hdl import Const

from jointguard.hdl.observer_engine import ObserverEngine
from jointguard.hdl.qformat import CURRENT_A, VELOCITY_CPS

from .control_sim import ControlOutputs, ControlStep, EngineWithControl, simulate_engine_and_control
from .engine_sim import EngineStep, read_engine_outputs, simulate_engine
from .loop_controllers import FpgaJointController
from .loop_observers import FixedPointLoopObserver, front_end_codes

__all__ = ["HdlLoopObserver", "SequencedUpdatePath"]


def _engine_state(engine_outputs) -> SimpleNamespace:
    """What the FPGA controller reads of the engine after an update (as ``BitExactObserver``)."""
    return SimpleNamespace(
        residual_codes=list(engine_outputs.residual_codes), gravity_codes=list(engine_outputs.gravity_codes),
        flags=sum((int(c) << (2 * i)) | (int(k) << (2 * i + 1))
                  for i, (c, k) in enumerate(zip(engine_outputs.contact, engine_outputs.collision))))


class _Reads:
    """A ``ctx`` for the testbenches' readers: ``get`` of the values a sequence read."""

    def __init__(self):
        self.slots, self.values = {}, ()

    def read(self, sequence, signal) -> None:
        self.slots[id(signal)] = sequence.get(signal)

    def get(self, signal):
        return self.values[self.slots[id(signal)]]


class SequencedUpdatePath:
    """Engine updates (``dut``: an ``ObserverEngine``) or engine + control updates (``dut``: an
    ``EngineWithControl``) on a :class:`~jointguard.host_tools.cxxrtl.CxxrtlSimulator`, with the
    port protocol of ``engine_sim.simulate_engine`` / ``control_sim.simulate_engine_and_control``
    as port sequences: :meth:`step` takes an ``EngineStep`` / ``ControlStep`` and returns
    ``ObserverOutputs`` / ``ControlOutputs``.  ``hold_counts``: the controller's start pose (as
    ``simulate_engine_and_control``).  Register writes and ``clear`` run as small sequences of
    their own.  ``info`` collects ``cycles`` per update (and ``control_cycles`` with control;
    engine alone: ``reg_status`` after the steps that write registers)."""

    def __init__(self, sim, program, *, hold_counts=None):
        self.sim, self.program = sim, program
        dut = self.dut = sim.component
        self.control = isinstance(dut, EngineWithControl)
        n = self.n = program.n_dof
        limit = 16 * (program.cycles_per_update() + (dut.config.cycles_bound if self.control else 0)) + 64
        self.info = {"cycles": [], "control_cycles": []} if self.control else {"cycles": []}
        self._prev_flags = 0
        self._pulses = {}
        self._reads = _Reads()
        seq = self._update = sim.sequence()
        ports = [dut.current, dut.position, dut.velocity]
        if self.control:
            ports += [dut.control_position, dut.control_velocity]
        for group in ports:
            for k in range(n):
                seq.set(group[k])
        seq.set(dut.update, 1)
        seq.tick()
        seq.set(dut.update, 0)
        seq.until(dut.engine_done if self.control else dut.done, limit)
        reads = self._reads
        for signal in (dut.contact, dut.collision, dut.torque_enable, dut.cycles, *dut.residual[:n],
                       *(dut.gravity[:n] if program.gravity_format is not None else ())):
            reads.read(seq, signal)
        if self.control:
            self._engine_done = seq.get(dut.cycle_count)
            seq.until(dut.done, limit)
            self._control_done = seq.get(dut.cycle_count)
            for signal in (*dut.current_command[:n], dut.reaction):
                reads.read(seq, signal)
            offer = self._offer = sim.sequence()
            offer.set(dut.segment.payload)
            offer.set(dut.segment.valid, 1)
            offer.until(dut.segment.ready, limit)
            offer.set(dut.segment.valid, 0)
            offer.get(dut.segment_status)
            self._segment_shape = dut.segment.payload.shape()
            if hold_counts is not None:
                start = sim.sequence()
                for j in range(n):
                    start.set(dut.control_position[j], int(hold_counts[j]))
                self._pulse_into(start, dut.reaction_reset)
                self._pulse_into(start, dut.control_start)
                start.until(dut.done, limit)
                start.run()
        status = self._status = sim.sequence()
        self._status_error, self._status_code = status.get(dut.reg_error), status.get(dut.reg_status)

    @staticmethod
    def _pulse_into(seq, signal) -> None:
        seq.set(signal, 1)
        seq.tick()
        seq.set(signal, 0)

    def _pulse(self, signal) -> None:
        seq = self._pulses.get(id(signal))
        if seq is None:
            seq = self._pulses[id(signal)] = (self.sim.sequence(), signal)
            self._pulse_into(seq[0], signal)
        seq[0].run()

    def _writes(self, address, data, strobe, writes) -> None:
        if not writes:
            return
        seq = self.sim.sequence()
        for reg, code in writes:
            seq.set(address, int(reg))
            seq.set(data, int(code))
            self._pulse_into(seq, strobe)
        seq.run()

    def step(self, step):
        """One update (module docstring); returns its outputs."""
        dut, n = self.dut, self.n
        if step.clear:
            self._pulse(dut.clear)
        self._writes(dut.reg_address, dut.reg_data, dut.reg_write, step.writes)
        statuses = []
        if self.control:
            self._writes(dut.control_reg_address, dut.control_reg_data, dut.control_reg_write, step.control_writes)
            for joint, target, duration in step.segments:
                payload = Const.cast(self._segment_shape.const({"joint": int(joint), "target": int(target),
                                                                "duration": int(duration)})).value
                statuses.append(self._offer.run((payload,))[0])
            if step.reaction_reset:
                self._pulse(dut.reaction_reset)
        elif step.writes:
            self.info.setdefault("reg_status", []).append(tuple(self._status.run()))
        if step.restart:
            self._pulse(dut.restart)
        inputs = [*step.current_codes, *step.position_counts, *step.velocity_codes]
        if self.control:
            position = step.position_counts if step.control_position is None else step.control_position
            velocity = step.velocity_codes if step.control_velocity is None else step.control_velocity
            inputs += [*position, *velocity]
        values = self._reads.values = self._update.run(inputs)
        engine, flags = read_engine_outputs(self._reads, dut, self.program, self._prev_flags)
        self._prev_flags = 0 if step.clear else flags
        self.info["cycles"].append(values[self._reads.slots[id(dut.cycles)]])
        if not self.control:
            return engine
        self.info["control_cycles"].append(values[self._control_done] - values[self._engine_done])
        reads = self._reads
        return ControlOutputs(current_codes=tuple(reads.get(dut.current_command[k]) for k in range(n)),
                              reaction=reads.get(dut.reaction), segment_statuses=tuple(statuses), engine=engine)


def _cxxrtl_simulator(dut, simulator: str):
    """A :class:`CxxrtlSimulator` of ``dut`` when ``simulator`` is ``"cxxrtl"`` and a compiler
    exists (else None; ``make_simulator`` has warned in one line)."""
    if simulator != "cxxrtl":
        return None
    from .cxxrtl import CxxrtlSimulator, make_simulator
    sim = make_simulator(dut, "cxxrtl")
    return sim if isinstance(sim, CxxrtlSimulator) else None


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

        dut = ObserverEngine.from_program(self.program)
        sim = _cxxrtl_simulator(dut, self.simulator)
        if sim is None:
            simulate_engine(self.program, steps(), on_update=on_update, engine=dut, simulator="amaranth")
            return
        path = SequencedUpdatePath(sim, self.program)
        for index, step in enumerate(steps()):
            on_update(index, path.step(step))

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
            dut = EngineWithControl(self.program, controller.config)
            sim = _cxxrtl_simulator(dut, self.simulator)
            if sim is None:
                simulate_engine_and_control(self.program, controller.config, steps(), hold_counts=hold,
                                            on_update=on_update, dut=dut, simulator="amaranth")
            else:
                path = SequencedUpdatePath(sim, self.program, hold_counts=hold)
                for index, step in enumerate(steps()):
                    on_update(index, path.step(step))
        finally:
            loop.set_controller(controller, kind)
            controller.k = len(commands)
