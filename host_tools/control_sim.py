"""Run the observer engine and the joint control together in the Amaranth simulator, update by update.

Owns the simulation top of the FPGA's update path (:class:`EngineWithControl`: the engine's
``done`` starts :class:`~jointguard.hdl.joint_control.JointControl`, which reads the engine's
g(q), residual and latched flags, as on the FPGA), the driver of that top from a (possibly lazy)
stream of :class:`ControlStep` (:func:`simulate_engine_and_control`, the counterpart of
``host_tools.engine_sim.simulate_engine``), the recording of a closed-loop run with the
bit-exact FPGA controller as such a stream (:func:`record_closed_loop`), and the closed loop with
the HDL controller in it (:func:`run_closed_loop_hdl_control`).  It must not model the engine or
the controller (``host_tools.bitexact``, ``host_tools.bitexact_control``) and does not change
``sim/`` or the loop adapters: it wraps their instances.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
from amaranth.hdl import Module
from amaranth.lib import stream, wiring
from amaranth.lib.wiring import In, Out

from jointguard.hdl.joint_control import ControlConfig, JointControl
from jointguard.hdl.observer_engine import ObserverEngine
from jointguard.hdl.qformat import CURRENT_A, POSITION_COUNTS, VELOCITY_CPS
from jointguard.hdl.trajectory import segment_layout

from .bitexact import ObserverOutputs
from .compiler import ObserverProgram
from .engine_sim import pulse, read_engine_outputs, run_testbench, write_registers

__all__ = ["EngineWithControl", "ControlStep", "ControlOutputs", "ControlRecording", "simulate_engine_and_control",
           "model_engine_and_control", "record_closed_loop", "run_closed_loop_hdl_control"]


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
        })

    def elaborate(self, platform):
        m = Module()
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

    async def tick(ctx, count=1):
        for _ in range(count):
            await ctx.tick()
        clock["cycles"] += count

    async def bench(ctx):
        if hold_counts is not None:
            for j in range(n):
                ctx.set(dut.control_position[j], int(hold_counts[j]))
            await pulse(ctx, dut.reaction_reset, tick)
            await pulse(ctx, dut.control_start, tick)
            while not ctx.get(dut.done):
                await tick(ctx)
        prev_flags = 0
        for step in steps:
            if step.clear:
                await pulse(ctx, dut.clear, tick)
            await write_registers(ctx, dut.reg_address, dut.reg_data, dut.reg_write, step.writes, tick)
            await write_registers(ctx, dut.control_reg_address, dut.control_reg_data, dut.control_reg_write,
                                  step.control_writes, tick)
            statuses = []
            for joint, target, duration in step.segments:
                ctx.set(dut.segment.payload, {"joint": int(joint), "target": int(target), "duration": int(duration)})
                await pulse(ctx, dut.segment.valid, tick)
                statuses.append(ctx.get(dut.segment_status))
            if step.reaction_reset:
                await pulse(ctx, dut.reaction_reset, tick)
            if step.restart:
                await pulse(ctx, dut.restart, tick)
            position = step.position_counts if step.control_position is None else step.control_position
            velocity = step.velocity_codes if step.control_velocity is None else step.control_velocity
            for k in range(n):
                ctx.set(dut.current[k], int(step.current_codes[k]))
                ctx.set(dut.position[k], int(step.position_counts[k]))
                ctx.set(dut.velocity[k], int(step.velocity_codes[k]))
                ctx.set(dut.control_position[k], int(position[k]))
                ctx.set(dut.control_velocity[k], int(velocity[k]))
            ctx.set(dut.update, 1)
            await tick(ctx)
            ctx.set(dut.update, 0)
            while not ctx.get(dut.engine_done):
                await tick(ctx)
            engine_done = clock["cycles"]
            engine, flags = read_engine_outputs(ctx, dut, program, prev_flags)
            prev_flags = 0 if step.clear else flags
            cycles.append(ctx.get(dut.cycles))
            while not ctx.get(dut.done):
                await tick(ctx)
            control_cycles.append(clock["cycles"] - engine_done)
            out = ControlOutputs(current_codes=tuple(ctx.get(dut.current_command[k]) for k in range(n)),
                                 reaction=ctx.get(dut.reaction), segment_statuses=tuple(statuses), engine=engine)
            outputs.append(out)
            if on_update is not None:
                on_update(len(outputs) - 1, out)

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


# ------------------------------------------------------------------------------------ recording
@dataclass
class ControlRecording:
    """A closed-loop run with the bit-exact FPGA controller, as the stream the HDL replays.

    Arrays ``(updates, n)``: ``current``, ``position``, ``velocity`` (engine input codes),
    ``control_position``, ``control_velocity`` (the controller model's inputs), ``command``
    (the model's current commands, CURRENT_A codes); ``reaction`` (updates,) the model's reaction
    after each update; ``segments`` [(update, joint, target, N)] offered before the update's
    command, ``statuses`` the model's answer to each; ``reaction_resets`` [update];
    ``hold_counts`` the controller's start pose; ``program``, ``config``; ``summary`` of the run.
    """

    program: ObserverProgram
    config: ControlConfig
    hold_counts: tuple
    current: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    control_position: np.ndarray
    control_velocity: np.ndarray
    command: np.ndarray
    reaction: np.ndarray
    segments: list = field(default_factory=list)
    statuses: list = field(default_factory=list)
    reaction_resets: list = field(default_factory=list)
    summary: dict = field(default_factory=dict)

    @property
    def updates(self) -> int:
        return len(self.command)

    def steps(self, start: int = 0, stop: int | None = None):
        """:class:`ControlStep` of updates ``start``..``stop`` (lazily; a window not starting at 0
        restarts the engine and starts the controller afresh, so compare from 0)."""
        stop = self.updates if stop is None else stop
        by_update: dict = {}
        for k, joint, target, duration in self.segments:
            by_update.setdefault(k, []).append((joint, target, duration))
        resets = set(self.reaction_resets)
        for k in range(start, stop):
            yield ControlStep(tuple(self.current[k]), tuple(self.position[k]), tuple(self.velocity[k]),
                              segments=tuple(by_update.get(k, ())), control_position=tuple(self.control_position[k]),
                              control_velocity=tuple(self.control_velocity[k]), reaction_reset=k in resets,
                              restart=k == start)


def record_closed_loop(settings, *, reset_after_s: float | None = None, return_after_s: float | None = None,
                       return_duration_s: float = 3.0) -> ControlRecording:
    """Run ``settings`` (``observer="fixed"``) as ``sim.closed_loop.simulate`` does, with the
    bit-exact FPGA controller (``use_fpga_controller``), and record every update's inputs and
    the model's commands.

    ``reset_after_s``: ``reaction_reset`` that long after the reaction began (the operator's
    release); ``return_after_s``: that long after the reset, a segment per joint back to the
    start pose over ``return_duration_s`` (tracking resumed after the reaction).
    """
    from jointguard.sim.closed_loop import ClosedLoop

    from .loop_controllers import FpgaJointController
    from .loop_observers import FixedPointLoopObserver

    if settings.observer != "fixed":
        raise ValueError(f"observer '{settings.observer}': the recording needs the bit-exact observer ('fixed')")
    loop = ClosedLoop(settings)
    observer = FixedPointLoopObserver(settings, loop.dynamics, loop.period)
    loop.use_fpga_controller(observer)
    controller = loop.controller
    if not isinstance(controller, FpgaJointController):
        raise ValueError(f"scenario '{settings.scenario}' with reaction '{settings.reaction}' does not run the FPGA "
                         "controller (a quintic move and a reaction the FPGA implements are needed)")
    model, engine_model = controller.model, observer.model
    hold = tuple(st.hold for st in model.trajectory.joints)
    rec = {key: [] for key in ("current", "position", "velocity", "control_position", "control_velocity", "command",
                               "reaction")}
    segments, statuses, resets = [], [], []
    update_hz = round(1.0 / loop.period)
    plan = {"reset_at": None, "return_at": None}

    engine_update, push, control_update = engine_model.update, model.push_segment, model.update

    def recorded_engine_update(currents, counts, velocities):
        rec["current"].append([int(c) for c in currents])
        rec["position"].append([int(c) for c in counts])
        rec["velocity"].append([int(v) for v in velocities])
        return engine_update(currents, counts, velocities)

    def recorded_push(joint, target, duration):
        reason = push(joint, target, duration)
        segments.append((len(rec["current"]) - 1, int(joint), int(target), int(duration)))
        statuses.append(reason)
        return reason

    def recorded_control_update(position, velocity, gravity, residual, contact, collision):
        k = len(rec["current"]) - 1
        if plan["reset_at"] is None and reset_after_s is not None and model.reaction != 0:
            plan["reset_at"] = k + round(reset_after_s * update_hz)
        if k == plan["reset_at"]:
            # the reset arrives before this update: as a CPU write between updates
            model.reaction_reset()
            resets.append(k)
            if return_after_s is not None:
                plan["return_at"] = k + round(return_after_s * update_hz)
                n_updates = round(return_duration_s * update_hz)
                controller.segments.setdefault(plan["return_at"], [])
                # pushed by command_a of that update, before this function is called
                controller.segments[plan["return_at"]] += [(j, q, n_updates) for j, q in enumerate(hold)]
        rec["control_position"].append([int(c) for c in position])
        rec["control_velocity"].append([int(v) for v in velocity])
        codes = control_update(position, velocity, gravity, residual, contact, collision)
        rec["command"].append(list(codes))
        rec["reaction"].append(model.reaction)
        return codes

    engine_model.update, model.push_segment, model.update = recorded_engine_update, recorded_push, \
        recorded_control_update
    observer.reset(loop.initial_counts())
    while not loop.done:
        codes, counts, velocity = loop.sample()
        loop.advance(observer.update(codes, counts, velocity), observer)
    n = settings.robot.n_dof
    arrays = {key: np.array(value, dtype=np.int64).reshape(-1, n) for key, value in rec.items() if key != "reaction"}
    return ControlRecording(program=observer.program, config=controller.config, hold_counts=hold,
                            reaction=np.array(rec["reaction"], dtype=np.int64), segments=segments, statuses=statuses,
                            reaction_resets=resets, summary=loop.result().summary, **arrays)


# ------------------------------------------------------------------------------------ closed loop
def run_closed_loop_hdl_control(loop, observer, controller) -> None:
    """Run ``loop`` (``sim.closed_loop.ClosedLoop``) to its end with engine + controller in the
    Amaranth simulator in the loop, as ``FixedPointLoopObserver.run_hdl`` does for the engine:
    ``observer`` is the run's ``FixedPointLoopObserver`` (its program), ``controller`` the
    ``FpgaJointController`` of the loop (its config, segments and start pose).  Each update the
    HDL's commands replace the model's: the loop's ``controller`` is swapped for a shim that
    returns them; the model is not run.  Afterwards ``controller.hdl_commands`` holds the
    commands (CURRENT_A codes) and ``controller.refusals`` the refused segments."""
    robot, n = observer.robot, observer.robot.n_dof
    from .loop_observers import front_end_codes

    cpr = np.array([j.counts_per_joint_rev for j in robot.joints], dtype=float)
    hold = tuple(st.hold for st in controller.model.trajectory.joints)
    pending = {}
    commands = controller.hdl_commands = []

    class _Shim:
        """The loop's controller: the HDL's commands of the update (``trigger`` is the engine's
        own stop in hardware; recorded only)."""

        reacting = False
        reacted_at_s = None

        def trigger(self, t_s, q_meas):
            if not self.reacting:
                self.reacting, self.reacted_at_s = True, t_s
                controller.reacting, controller.reacted_at_s = True, t_s

        def command_a(self, t_s, q_meas, qd_est, reference_now, residual_nm, period_s):
            return np.array(pending["command"], dtype=float) * CURRENT_A.lsb

    shim = _Shim()
    kind = loop.controller_kind
    loop.controller = shim

    def steps():
        first = True
        k = 0
        while not loop.done:
            codes, counts, velocity = loop.sample()
            currents, velocities = front_end_codes(robot, codes, velocity)
            # the controller's sample as FpgaJointController computes it from the loop's output
            q_meas = np.asarray(counts) * (2 * math.pi / cpr)
            control_position = tuple(int(round(q * c / (2 * math.pi))) for q, c in zip(q_meas, cpr))
            control_velocity = tuple(VELOCITY_CPS.to_int(float(v) * c / (2 * math.pi), saturate=True)
                                     for v, c in zip(velocity, cpr))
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
        observer.engine_state = SimpleNamespace(
            residual_codes=list(out.engine.residual_codes), gravity_codes=list(out.engine.gravity_codes),
            flags=sum((int(c) << (2 * i)) | (int(k) << (2 * i + 1))
                      for i, (c, k) in enumerate(zip(out.engine.contact, out.engine.collision))))
        loop.advance(observer._output(out.engine, pending["counts"], pending["velocity"]))

    try:
        simulate_engine_and_control(observer.program, controller.config, steps(), hold_counts=hold,
                                    on_update=on_update)
    finally:
        loop.controller = controller
        loop.controller_kind = kind
        controller.k = len(commands)
    assert n == controller.config.n
