"""cocotb testbench of the CAN node (``hdl.can_node.CanNode``) on the Verilog Amaranth emits (Icarus).

Owns the HDL side of the node's Icarus check: it replays a script (``JG_STIMULUS``: ``.npz`` with
``robot``, ``clock_hz``, ``tail_cycles`` and ``script``: the JSON of ``host_tools.node_sim.Script``
items) exactly as ``host_tools.node_sim.run_hdl`` does in the Amaranth simulator — the register
bus answered from a bit-exact top 2 clocks after the strobe, the top's flags one per clock in
the program's CMP order, then ``update_done`` — and writes the frames the node offered on
``tx`` (``JG_RESULTS``: ``ids``, ``data`` as 8 bytes each, ``dlc``).  Inputs are driven and
outputs read at falling edges: a value set in cycle k is what the rising edge k+1 samples, as an
Amaranth testbench's ``ctx.set`` after tick k.  The comparison with the model is the pytest
side's (``tests/test_can_node.py``).
"""

from __future__ import annotations

import json
import os

import numpy as np

import cocotb
from cocotb.triggers import FallingEdge, RisingEdge

from cocotb_common import start_clock


@cocotb.test()
async def node_stream(dut):
    from jointguard.hdl.isa import Opcode
    from jointguard.host_tools.bitexact_top import BitExactTop
    from jointguard.host_tools.protocol_export import robot_device
    from jointguard.protocol.registers import Status

    with np.load(os.environ["JG_STIMULUS"]) as stimulus:
        robot = str(stimulus["robot"])
        clock_hz = int(stimulus["clock_hz"])
        tail = int(stimulus["tail_cycles"])
        items = json.loads(str(stimulus["script"]))
    dev = robot_device(robot)
    top = BitExactTop(dev.program, dev.control, dev.register_map)
    n = dev.profile.n_joints
    order = [ins.flag for ins in top.program.instructions if ins.op == Opcode.CMP]
    for name in ("rst", "rx__valid", "rx__payload", "bus__ack", "bus__read_data", "bus__status", "contact",
                 "collision", "contact_event", "collision_event", "update_done", "reaction", "reaction_level",
                 "timestamp", *(f"sensor_flags__{j}" for j in range(n))):
        getattr(dut, name).value = 0
    dut.tx__ready.value = 1
    start_clock(dut, 10**12 // clock_hz)
    frames = []
    state = {"cycle": 0, "done": False}

    def masks():
        flags = top.observer.flags
        return (sum(((flags >> (2 * j)) & 1) << j for j in range(n)),
                sum(((flags >> (2 * j + 1)) & 1) << j for j in range(n)))

    def show_status():
        contact, collision = masks()
        dut.contact.value, dut.collision.value = contact, collision
        dut.reaction.value, dut.reaction_level.value = top.control.reaction, top.control.reaction_level

    async def responder():
        await RisingEdge(dut.clk)                 # the comb outputs are X before the first edge
        await FallingEdge(dut.clk)
        while not state["done"]:
            write, read = int(dut.bus__write.value), int(dut.bus__read.value)
            if write or read:
                address, data = int(dut.bus__address.value), int(dut.bus__write_data.value)
                if write:
                    status, word = top.write(address, data), 0
                    show_status()
                else:
                    status, word = top.read(address)
                await FallingEdge(dut.clk)
                await FallingEdge(dut.clk)
                dut.bus__ack.value = 1
                dut.bus__status.value = int(status)
                dut.bus__read_data.value = word if status == Status.OK else 0
                await FallingEdge(dut.clk)
                dut.bus__ack.value = 0
                dut.bus__read_data.value = 0
                continue
            await FallingEdge(dut.clk)

    async def monitor():
        await RisingEdge(dut.clk)
        while not state["done"]:
            await FallingEdge(dut.clk)
            state["cycle"] += 1
            if int(dut.tx__valid.value):
                payload = int(dut.tx__payload.value)
                frames.append((payload & 0x7FF, (payload >> 11) & 0xF, payload >> 15))

    cocotb.start_soon(responder())
    cocotb.start_soon(monitor())

    async def tick():
        await FallingEdge(dut.clk)

    for cycle, kind, payload in sorted(items, key=lambda item: item[0]):
        while state["cycle"] < cycle:
            await tick()
        if kind == "frame":
            can_id, data = payload[0], bytes.fromhex(payload[1])
            dut.rx__payload.value = can_id | len(data) << 11 | int.from_bytes(data.ljust(8, b"\0"), "little") << 15
            dut.rx__valid.value = 1
            await tick()
            dut.rx__valid.value = 0
            continue
        top.fault = bool(int(dut.fault.value))
        before = top.observer.flags
        top.update(*payload)
        after = top.observer.flags
        flags = before
        for f in order:
            if (after & ~flags) >> f & 1:
                flags |= 1 << f
                dut.contact.value = sum(((flags >> (2 * j)) & 1) << j for j in range(n))
                dut.collision.value = sum(((flags >> (2 * j + 1)) & 1) << j for j in range(n))
                dut.contact_event.value, dut.collision_event.value = 1 - (f & 1), f & 1
                dut.timestamp.value = state["cycle"]
                await tick()
                dut.contact_event.value, dut.collision_event.value = 0, 0
        show_status()
        for j in range(n):
            getattr(dut, f"sensor_flags__{j}").value = top.sample["sensor_flags"][j]
        dut.update_done.value = 1
        await tick()
        dut.update_done.value = 0
    end = max(item[0] for item in items) + tail
    while state["cycle"] < end:
        await tick()
    state["done"] = True
    np.savez(os.environ["JG_RESULTS"], ids=np.array([f[0] for f in frames], dtype=np.int64),
             dlc=np.array([f[1] for f in frames], dtype=np.int64),
             data=np.array([f[2] for f in frames], dtype=np.uint64))
