"""Run the observer engine and the joint control together in the Amaranth simulator, update by update.

Owns the simulation top of the FPGA's update path (:class:`EngineWithControl`: the engine's
``done`` starts :class:`~jointguard.hdl.joint_control.JointControl`, which reads the engine's
g(q), residual and latched flags, as on the FPGA), the driver of that top from a (possibly lazy)
stream of :class:`ControlStep` (:func:`simulate_engine_and_control`, the counterpart of
``host_tools.engine_sim.simulate_engine``) and the bit-exact models over the same steps
(:func:`model_engine_and_control`); recorded runs are ``host_tools.recording``'s.  It must not
model the engine or the controller (``host_tools.bitexact``, ``host_tools.bitexact_control``) and does not
change ``sim/`` or the loop adapters: it wraps their instances.  The closed loop with the HDL in
it is ``host_tools.hdl_loop``.
"""

from __future__ import annotations

from dataclasses import dataclass

from amaranth.hdl import Module
from amaranth.lib import stream, wiring
from amaranth.lib.wiring import In, Out

from jointguard.hdl.joint_control import ControlConfig, JointControl
from jointguard.hdl.observer_engine import ObserverEngine
from jointguard.hdl.qformat import CURRENT_A, POSITION_COUNTS, VELOCITY_CPS
from jointguard.hdl.trajectory import segment_layout

from .bitexact import ObserverOutputs
from .engine_sim import offer, pulse, read_engine_outputs, run_testbench, write_registers
from .program import ObserverProgram

__all__ = ["EngineWithControl", "ControlStep", "ControlOutputs", "simulate_engine_and_control",
           "model_engine_and_control"]


class EngineWithControl(wiring.Component):
    """Observer engine + joint control, wired as on the FPGA (a simulation and export top).

    Parameters
    ----------
    program : the compiled observer (``gravity=True``); config : the controller's
        :class:`~jointguard.hdl.joint_control.ControlConfig` built from the same program.

    Interface attributes
    --------------------
    current, position, velocity, update, restart, clear, reg_address, reg_data, reg_write;
    reg_error, reg_status, residual, gravity, contact, collision, torque_enable, cycles
        The engine's ports (``hdl.observer_engine``), ``engine_done`` its ``done``.
    control_position : In(POSITION_COUNTS).array(n), control_velocity : In(VELOCITY_CPS).array(n)
        The sample the controller uses (on the FPGA the front end's, the same as the engine's;
        separate here so that a replay gives the controller exactly what its model saw).
    segment : In(stream.Signature(segment_layout)); segment_status : Out(3)
    reaction_reset, control_reg_address, control_reg_data, control_reg_write; control_reg_error
        The controller's ports (``hdl.joint_control``).
    control_start : In(1)
        Start the controller without an engine update: with ``reaction_reset`` it takes
        ``control_position`` as the hold position (the start pose the bit-exact model is given).
    current_command : Out(CURRENT_A).array(n); reaction : Out(2); done : Out(1)
        The controller's commands (A), its reaction and its ``done`` (the end of the update).
    cycle_count : Out(32)
        Clock cycles since reset (the testbench's clock count).
    """

    def __init__(self, program: ObserverProgram, config: ControlConfig):
        if program.gravity_format is None:
            raise ValueError("the observer program has no gravity outputs; compile it with gravity=True")
        if config.n != program.n_dof or config.word_width != program.word_width:
            raise ValueError(f"control config for {config.n} joints, {config.word_width}-bit words; the program "
                             f"has {program.n_dof} joints, {program.word_width}-bit words")
        self.program, self.config = program, config
        self.engine = ObserverEngine.from_program(program)
        self.control = JointControl(config)
        n = config.n
        engine_ports = {name: member for name, member in self.engine.signature.members.items() if name != "done"}
        super().__init__({
            **engine_ports,
            "engine_done": Out(1),
            "control_position": In(POSITION_COUNTS.shape()).array(n),
            "control_velocity": In(VELOCITY_CPS.shape()).array(n),
            "segment": In(stream.Signature(segment_layout)),
            "segment_status": Out(3),
            "reaction_reset": In(1),
            "control_reg_address": In(8),
            "control_reg_data": In(32),
            "control_reg_write": In(1),
            "control_reg_error": Out(1),
            "control_start": In(1),
            "current_command": Out(CURRENT_A.shape()).array(n),
            "reaction": Out(2),
            "done": Out(1),
            "cycle_count": Out(32),
        })

    def elaborate(self, platform):
        m = Module()
        m.d.sync += self.cycle_count.eq(self.cycle_count + 1)
        m.submodules.engine = engine = self.engine
        m.submodules.control = control = self.control
        n = self.config.n
        for name, member in engine.signature.members.items():
            if name == "done":
                continue
            ours, theirs = getattr(self, name), getattr(engine, name)
            pairs = zip(ours, theirs) if member.dimensions else [(ours, theirs)]
            for a, b in pairs:
                m.d.comb += (b.eq(a) if member.flow == In else a.eq(b))
        m.d.comb += [self.engine_done.eq(engine.done), control.start.eq(engine.done | self.control_start),
                     control.contact.eq(engine.contact), control.collision.eq(engine.collision),
                     control.reaction_reset.eq(self.reaction_reset),
                     control.reg_address.eq(self.control_reg_address), control.reg_data.eq(self.control_reg_data),
                     control.reg_write.eq(self.control_reg_write), self.control_reg_error.eq(control.reg_error),
                     self.segment_status.eq(control.segment_status), self.reaction.eq(control.reaction),
                     self.done.eq(control.done)]
        for j in range(n):
            m.d.comb += [control.gravity[j].eq(engine.gravity[j]), control.residual[j].eq(engine.residual[j]),
                         control.position[j].eq(self.control_position[j]),
                         control.velocity[j].eq(self.control_velocity[j]),
                         self.current_command[j].eq(control.current_command[j])]
        wiring.connect(m, wiring.flipped(self.segment), control.segment)
        return m


@dataclass(frozen=True)
class ControlStep:
    """One update's inputs.

    ``current_codes``, ``position_counts``, ``velocity_codes``: the engine's (CURRENT_A, counts,
    VELOCITY_CPS); ``segments``: ``(joint, target counts, N updates)`` offered to the trajectory
    before the update; ``control_position``/``control_velocity``: the controller's sample (None:
    the engine's); ``reaction_reset``: leave the reaction at this update; ``writes`` /
    ``control_writes``: register writes ``(address, code)`` of the engine / the controller;
    ``clear``, ``restart``: the engine's strobes (as ``host_tools.engine_sim.EngineStep``).
    """

    current_codes: tuple
    position_counts: tuple
    velocity_codes: tuple
    segments: tuple = ()
    control_position: tuple | None = None
    control_velocity: tuple | None = None
    reaction_reset: bool = False
    writes: tuple = ()
    control_writes: tuple = ()
    clear: bool = False
    restart: bool = False


@dataclass(frozen=True)
class ControlOutputs:
    """What the ports showed after one update: ``current_codes`` (CURRENT_A codes), the
    controller's ``reaction`` code, the status of each segment offered (``REFUSE_*``), and the
    engine's outputs as ``host_tools.bitexact.ObserverOutputs``."""

    current_codes: tuple
    reaction: int
    segment_statuses: tuple
    engine: ObserverOutputs


def simulate_engine_and_control(program: ObserverProgram, config: ControlConfig, steps, *, hold_counts=None,
                                on_update=None, vcd_path=None, dut=None, simulator="amaranth", vcd_window=None):
    """Simulate engine + controller over ``steps`` (an iterable of :class:`ControlStep`; it may be
    a generator that produces each step from the previous update's outputs, see ``on_update``).

    ``hold_counts``: the controller's start pose (counts), taken before the first update (the
    bit-exact model's ``trajectory.abort(q0)``); None leaves the reset hold of 0.
    ``on_update(index, ControlOutputs)`` is called after each update, before the next step is drawn.
    ``simulator``, ``vcd_window``: as ``host_tools.engine_sim.run_testbench``.

    Returns
    -------
    outputs : list of :class:`ControlOutputs`, one per update.
    info : dict with ``cycles`` (engine cycles per update), ``control_cycles`` (engine ``done``
        to controller ``done``) and ``sim_cycles`` (clock cycles simulated in all).
    """
    dut = dut if dut is not None else EngineWithControl(program, config)
    n = program.n_dof
    outputs, cycles, control_cycles = [], [], []
    clock = {"cycles": 0}

    # Waits are ``tick().until(...)`` (one call into a compiled simulator, not a Python loop per
    # clock); the clocks are counted by the top's own ``cycle_count``.
    async def bench(ctx):
        if hold_counts is not None:
            for j in range(n):
                ctx.set(dut.control_position[j], int(hold_counts[j]))
            await pulse(ctx, dut.reaction_reset)
            await pulse(ctx, dut.control_start)
            await ctx.tick().until(dut.done)
        prev_flags = 0
        for step in steps:
            if step.clear:
                await pulse(ctx, dut.clear)
            await write_registers(ctx, dut.reg_address, dut.reg_data, dut.reg_write, step.writes)
            await write_registers(ctx, dut.control_reg_address, dut.control_reg_data, dut.control_reg_write,
                                  step.control_writes)
            statuses = []
            for joint, target, duration in step.segments:
                await offer(ctx, dut.segment, {"joint": int(joint), "target": int(target), "duration": int(duration)})
                statuses.append(ctx.get(dut.segment_status))
            if step.reaction_reset:
                await pulse(ctx, dut.reaction_reset)
            if step.restart:
                await pulse(ctx, dut.restart)
            position = step.position_counts if step.control_position is None else step.control_position
            velocity = step.velocity_codes if step.control_velocity is None else step.control_velocity
            for k in range(n):
                ctx.set(dut.current[k], int(step.current_codes[k]))
                ctx.set(dut.position[k], int(step.position_counts[k]))
                ctx.set(dut.velocity[k], int(step.velocity_codes[k]))
                ctx.set(dut.control_position[k], int(position[k]))
                ctx.set(dut.control_velocity[k], int(velocity[k]))
            ctx.set(dut.update, 1)
            await ctx.tick()
            ctx.set(dut.update, 0)
            await ctx.tick().until(dut.engine_done)
            engine_done = ctx.get(dut.cycle_count)
            engine, flags = read_engine_outputs(ctx, dut, program, prev_flags)
            prev_flags = 0 if step.clear else flags
            cycles.append(ctx.get(dut.cycles))
            await ctx.tick().until(dut.done)
            control_cycles.append(ctx.get(dut.cycle_count) - engine_done)
            out = ControlOutputs(current_codes=tuple(ctx.get(dut.current_command[k]) for k in range(n)),
                                 reaction=ctx.get(dut.reaction), segment_statuses=tuple(statuses), engine=engine)
            outputs.append(out)
            if on_update is not None:
                on_update(len(outputs) - 1, out)
        clock["cycles"] = ctx.get(dut.cycle_count)

    run_testbench(dut, bench, vcd_path=vcd_path, simulator=simulator, vcd_window=vcd_window)
    return outputs, {"cycles": cycles, "control_cycles": control_cycles, "sim_cycles": clock["cycles"]}


def model_engine_and_control(program: ObserverProgram, config: ControlConfig, steps, *, hold_counts=None) -> list:
    """The bit-exact models (``BitExactObserver`` feeding ``BitExactJointControl`` as the HDL
    wires them) over the same ``steps`` and start pose as :func:`simulate_engine_and_control`:
    the current commands (CURRENT_A codes) per update, the expected values of a replay."""
    from .bitexact import BitExactObserver
    from .bitexact_control import BitExactJointControl

    engine, control = BitExactObserver(program), BitExactJointControl(config)
    if hold_counts is not None:
        control.trajectory.abort([int(q) for q in hold_counts])
    commands = []
    for step in steps:
        if step.clear:
            engine.clear()
        for address, code in step.writes:
            engine.write_register(address, code)
        for address, code in step.control_writes:
            control.write_register(address, code)
        for segment in step.segments:
            control.push_segment(*segment)
        if step.reaction_reset:
            control.reaction_reset()
        if step.restart:
            engine.restart()
        out = engine.update([int(c) for c in step.current_codes], [int(c) for c in step.position_counts],
                            [int(v) for v in step.velocity_codes])
        position = step.position_counts if step.control_position is None else step.control_position
        velocity = step.velocity_codes if step.control_velocity is None else step.control_velocity
        contact = sum(int(c) << i for i, c in enumerate(out.contact))
        collision = sum(int(c) << i for i, c in enumerate(out.collision))
        commands.append(tuple(control.update([int(q) for q in position], [int(v) for v in velocity],
                                             list(out.gravity_codes), list(out.residual_codes), contact, collision)))
    return commands
