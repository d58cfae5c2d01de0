"""The CAN node's gateware (``hdl.can_node.CanNode``) in the Amaranth simulator against its bit-exact model, on one script.

Owns :func:`run_hdl` and :func:`run_model`: the same :class:`Script` (frames received and top
updates, each at a clock cycle) through the gateware node and through
:class:`~jointguard.host_tools.bitexact_node.BitExactNode`, the top being in both cases a
:class:`~jointguard.host_tools.bitexact_top.BitExactTop` (for the gateware, a testbench answers
the node's register-bus requests from it, 2 clocks after the strobe, and drives the top's event
and status ports from its updates: one flag per clock in the order of the program's CMP
instructions, as the engine latches them).  Both return the frames sent, in order.  It must
not interpret a frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from amaranth.sim import Simulator

from jointguard.hdl.can_node import CanFrame, CanNode
from jointguard.hdl.isa import Opcode
from jointguard.protocol.registers import Status

from .bitexact_node import BitExactNode
from .bitexact_top import BitExactTop

__all__ = ["Script", "run_hdl", "run_model", "NodeRun"]


@dataclass
class Script:
    """Stimulus: ``items`` of ``(cycle, "frame", (can_id, bytes))`` or ``(cycle, "update",
    (currents, positions, velocities, sensor_flags))``, cycles increasing; ``end`` the last cycle."""

    items: list = field(default_factory=list)
    end: int = 0

    def frame(self, cycle: int, can_id: int, data=b"") -> "Script":
        self.items.append((cycle, "frame", (can_id, bytes(data))))
        self.end = max(self.end, cycle)
        return self

    def update(self, cycle: int, currents, positions, velocities, sensor_flags=None) -> "Script":
        self.items.append((cycle, "update", (list(currents), list(positions), list(velocities),
                                             None if sensor_flags is None else list(sensor_flags))))
        self.end = max(self.end, cycle)
        return self


@dataclass
class NodeRun:
    """Frames sent ``(can_id, bytes)`` and, for the gateware, the cycle each was offered; the
    ``fault`` output after each update; the event latencies (clocks from the flag to the frame)."""

    frames: list = field(default_factory=list)
    cycles: list = field(default_factory=list)
    faults: list = field(default_factory=list)
    event_latency: list = field(default_factory=list)


def run_model(profile, make_top, clock_hz: int, script: Script, *, tail_cycles: int = 2000) -> NodeRun:
    """The script through the model (``make_top()`` a fresh :class:`BitExactTop`)."""
    node = BitExactNode(profile, make_top(), clock_hz)
    run = NodeRun()
    for cycle, kind, payload in sorted(script.items, key=lambda item: item[0]):
        node.advance(cycle - node.cycle)
        if kind == "frame":
            node.receive(*payload)
        else:
            node.update(*payload)
            run.faults.append(node.fault)
    node.advance(script.end + tail_cycles - node.cycle)
    run.frames = node.take()
    return run


def run_hdl(profile, make_top, clock_hz: int, script: Script, *, tail_cycles: int = 2000) -> NodeRun:
    """The script through the gateware node, ``tail_cycles`` more at the end."""
    dut = CanNode(profile, clock_hz)
    top: BitExactTop = make_top()
    n = profile.n_joints
    flag_order = [ins.flag for ins in top.program.instructions if ins.op == Opcode.CMP]
    run = NodeRun()
    now = {"cycle": 0}
    events = []

    async def responder(ctx):
        """The top's register bus, answered from the model 2 clocks after the strobe."""
        while True:
            _, _, write, read, address, data = await ctx.tick().sample(dut.bus.write, dut.bus.read, dut.bus.address,
                                                                       dut.bus.write_data)
            if not (write or read):
                continue
            if write:
                status, word = top.write(address, data), 0
                contact, collision = masks()            # a write (clear_flags, reaction_reset) acts on the ports
                ctx.set(dut.contact, contact)
                ctx.set(dut.collision, collision)
                ctx.set(dut.reaction, top.control.reaction)
                ctx.set(dut.reaction_level, top.control.reaction_level)
            else:
                status, word = top.read(address)
            await ctx.tick()
            ctx.set(dut.bus.ack, 1)
            ctx.set(dut.bus.status, int(status))
            ctx.set(dut.bus.read_data, word if status == Status.OK else 0)
            await ctx.tick()
            ctx.set(dut.bus.ack, 0)
            ctx.set(dut.bus.read_data, 0)

    async def monitor(ctx):
        ctx.set(dut.tx.ready, 1)
        async for clk_edge, rst, valid, payload in ctx.tick().sample(dut.tx.valid, dut.tx.payload):
            now["cycle"] += 1
            if valid:
                can_id, dlc = payload.id, payload.dlc
                raw = payload.data
                run.frames.append((can_id, int(raw).to_bytes(8, "little")[:dlc]))
                run.cycles.append(now["cycle"])
                if can_id == profile.event_tpdo.cob_id and events:
                    run.event_latency.append(now["cycle"] - events.pop(0))

    def masks():
        flags = top.observer.flags
        return (sum(((flags >> (2 * j)) & 1) << j for j in range(n)),
                sum(((flags >> (2 * j + 1)) & 1) << j for j in range(n)))

    async def bench(ctx):
        for cycle, kind, payload in sorted(script.items, key=lambda item: item[0]):
            while now["cycle"] < cycle:
                await ctx.tick()
            if kind == "frame":
                can_id, data = payload
                ctx.set(dut.rx.payload, CanFrame.const({"id": can_id, "dlc": len(data),
                                                        "data": int.from_bytes(data.ljust(8, b"\0"), "little")}))
                ctx.set(dut.rx.valid, 1)
                await ctx.tick()
                ctx.set(dut.rx.valid, 0)
                continue
            top.fault = bool(ctx.get(dut.fault))
            before = top.observer.flags
            top.update(*payload)
            after = top.observer.flags
            flags = before
            for f in flag_order:                      # one flag per clock, as the engine's CMPs
                if (after & ~flags) >> f & 1:
                    flags |= 1 << f
                    contact = sum(((flags >> (2 * j)) & 1) << j for j in range(n))
                    collision = sum(((flags >> (2 * j + 1)) & 1) << j for j in range(n))
                    ctx.set(dut.contact, contact)
                    ctx.set(dut.collision, collision)
                    ctx.set(dut.contact_event, 1 - (f & 1))
                    ctx.set(dut.collision_event, f & 1)
                    ctx.set(dut.timestamp, now["cycle"])
                    events.append(now["cycle"])
                    await ctx.tick()
                    ctx.set(dut.contact_event, 0)
                    ctx.set(dut.collision_event, 0)
            contact, collision = masks()
            ctx.set(dut.contact, contact)
            ctx.set(dut.collision, collision)
            ctx.set(dut.reaction, top.control.reaction)
            ctx.set(dut.reaction_level, top.control.reaction_level)
            for j in range(n):
                ctx.set(dut.sensor_flags[j], top.sample["sensor_flags"][j])
            ctx.set(dut.update_done, 1)
            await ctx.tick()
            ctx.set(dut.update_done, 0)
            run.faults.append(bool(ctx.get(dut.fault)))
        while now["cycle"] < script.end + tail_cycles:
            await ctx.tick()

    sim = Simulator(dut)
    sim.add_clock(1 / clock_hz)
    sim.add_process(responder)
    sim.add_process(monitor)
    sim.add_testbench(bench)
    sim.run()
    return run
