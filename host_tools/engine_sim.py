"""Run the observer engine (``hdl.observer_engine``) in the Amaranth simulator on recorded inputs.

Owns the glue between a recorded input stream and the cycle-accurate simulation of the gateware:
:func:`simulate_engine` drives the engine's ports update by update (optionally with run-time
register writes between updates) and returns what its ports showed after each update, in the
same form as the bit-exact model (``host_tools.bitexact.ObserverOutputs``), so ``jointguard
verify`` and the tests can compare the two.  It must not model the engine itself.
"""

from __future__ import annotations

from dataclasses import dataclass

from jointguard.hdl.observer_engine import ObserverEngine

from .bitexact import ObserverOutputs
from .program import ObserverProgram

__all__ = ["EngineStep", "simulate_engine", "read_engine_outputs", "run_testbench", "pulse", "offer", "write_registers"]


@dataclass(frozen=True)
class EngineStep:
    """One update's inputs: codes as the engine's ports take them, plus register writes
    ``(address, code)`` applied (one per cycle) before the update, and control strobes."""

    current_codes: tuple
    position_counts: tuple
    velocity_codes: tuple
    writes: tuple = ()
    clear: bool = False
    restart: bool = False


def run_testbench(dut, bench, *, vcd_path=None, simulator="amaranth", vcd_window=None) -> None:
    """Simulate ``dut`` with the async testbench ``bench`` (1 MHz simulated clock: cycles, not
    time, matter here), writing a VCD to ``vcd_path`` if given.  ``simulator``: ``"amaranth"``
    or ``"cxxrtl"`` (``host_tools.cxxrtl``; the Amaranth simulator, with a warning, where no C++
    compiler exists).  ``vcd_window = (start, stop)``: only those clock cycles in the VCD
    (CXXRTL; the Amaranth simulator writes them all)."""
    from .cxxrtl import CxxrtlSimulator, make_simulator

    sim = make_simulator(dut, simulator)
    sim.add_clock(1e-6)
    sim.add_testbench(bench)
    if vcd_path is None:
        sim.run()
        return
    window = {"window": vcd_window} if isinstance(sim, CxxrtlSimulator) and vcd_window is not None else {}
    with sim.write_vcd(str(vcd_path), **window):
        sim.run()


async def pulse(ctx, signal, tick=None) -> None:
    """Hold ``signal`` at 1 for one clock (``tick``: the bench's clock coroutine, default
    ``ctx.tick``)."""
    ctx.set(signal, 1)
    await (ctx.tick() if tick is None else tick(ctx))
    ctx.set(signal, 0)


async def offer(ctx, port, payload, tick=None) -> None:
    """Offer ``payload`` on the stream ``port``: ``valid`` held until the clock edge at which
    ``ready`` is high too (the transfer), then dropped (``tick`` as :func:`pulse`)."""
    ctx.set(port.payload, payload)
    ctx.set(port.valid, 1)
    taken = False
    while not taken:
        taken = ctx.get(port.ready)
        await (ctx.tick() if tick is None else tick(ctx))
    ctx.set(port.valid, 0)


async def write_registers(ctx, address, data, strobe, writes, tick=None) -> None:
    """Register writes ``(address, code)`` over a bus (``address``, ``data``, ``strobe`` ports),
    one per clock, in order."""
    for reg, code in writes:
        ctx.set(address, reg)
        ctx.set(data, code)
        await pulse(ctx, strobe, tick)


def read_engine_outputs(ctx, dut, program: ObserverProgram, prev_flags: int):
    """The engine's ports after an update as ``ObserverOutputs`` (``*_now``: the flags that rose
    since ``prev_flags``), and the latched flags as one integer (bit 2i contact, 2i + 1 collision
    of joint i).  ``dut`` is the engine, or a top level with the same port names."""
    n = program.n_dof
    lsb = program.residual_format.lsb
    contact = ctx.get(dut.contact)
    collision = ctx.get(dut.collision)
    flags = sum(((contact >> i) & 1) << (2 * i) | ((collision >> i) & 1) << (2 * i + 1) for i in range(n))
    risen = flags & ~prev_flags
    codes = tuple(ctx.get(dut.residual[k]) for k in range(n))
    gravity = (tuple(ctx.get(dut.gravity[k]) for k in range(n))
               if program.gravity_format is not None else ())
    g_lsb = program.gravity_format.lsb if program.gravity_format is not None else 0.0
    out = ObserverOutputs(
        residual_codes=codes, residual_nm=tuple(c * lsb for c in codes),
        contact_now=tuple(bool(risen >> (2 * i) & 1) for i in range(n)),
        collision_now=tuple(bool(risen >> (2 * i + 1) & 1) for i in range(n)),
        contact=tuple(bool(contact >> i & 1) for i in range(n)),
        collision=tuple(bool(collision >> i & 1) for i in range(n)),
        torque_enable=bool(ctx.get(dut.torque_enable)),
        gravity_codes=gravity, gravity_nm=tuple(c * g_lsb for c in gravity))
    return out, flags


def simulate_engine(program: ObserverProgram, steps, *, vcd_path=None, on_update=None, engine=None,
                    simulator="amaranth", vcd_window=None):
    """Simulate the engine over ``steps`` (an iterable of :class:`EngineStep` or of
    ``(current_codes, position_counts, velocity_codes)``); ``simulator``, ``vcd_window``: as
    :func:`run_testbench`.

    Returns
    -------
    outputs : list of ObserverOutputs, one per update (``contact_now``/``collision_now`` are
        the flags that rose during that update).
    info : dict with ``cycles`` (per update, from the engine's counter), ``reg_status`` (after
        each step's writes) and ``reg_error``.
    """
    dut = engine if engine is not None else ObserverEngine.from_program(program)
    n = program.n_dof
    outputs, cycles, statuses = [], [], []
    # Lazily: a closed loop produces each step from the previous outputs (``on_update``).
    steps = (s if isinstance(s, EngineStep) else EngineStep(*s) for s in steps)

    async def bench(ctx):
        prev_flags = 0
        for step in steps:
            if step.clear:
                await pulse(ctx, dut.clear)
            await write_registers(ctx, dut.reg_address, dut.reg_data, dut.reg_write, step.writes)
            statuses.append((ctx.get(dut.reg_error), ctx.get(dut.reg_status)))
            if step.restart:
                await pulse(ctx, dut.restart)
            for k in range(n):
                ctx.set(dut.current[k], int(step.current_codes[k]))
                ctx.set(dut.position[k], int(step.position_counts[k]))
                ctx.set(dut.velocity[k], int(step.velocity_codes[k]))
            ctx.set(dut.update, 1)
            await ctx.tick()
            ctx.set(dut.update, 0)
            await ctx.tick().until(dut.done)
            out, flags = read_engine_outputs(ctx, dut, program, prev_flags)
            prev_flags = flags
            outputs.append(out)
            cycles.append(ctx.get(dut.cycles))
            if on_update is not None:
                on_update(len(outputs) - 1, out)
            if step.clear:
                prev_flags = 0

    run_testbench(dut, bench, vcd_path=vcd_path, simulator=simulator, vcd_window=vcd_window)
    return outputs, {"cycles": cycles, "reg_status": statuses}
