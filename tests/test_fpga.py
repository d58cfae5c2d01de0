# amaranth: UnusedElaboratable=no
"""Tests of hdl/fpga.py: the whole FPGA (top + CAN node) driven through its CAN frame ports only.

One Amaranth simulation of paper-2r's FPGA at a reduced clock (2 MHz, 1 kHz updates): SDO
writes by frames reach the top's registers (thresholds at their lowest, a homing offset that
makes g(q) and so the residual non-zero), NMT start; the collision event frame is offered
within 100 clocks (2 µs at 50 MHz) of the engine latching the flag; the master's heartbeat then
stops and the top enters its fault reaction within the consumer timeout plus one update.
"""

from __future__ import annotations

from amaranth.sim import Simulator

from protocol_support import device, sdo_download, sdo_upload

from jointguard.hdl.can_node import CanFrame
from jointguard.protocol.registers import REACTION_LEVELS, object_of

CLOCK_HZ = 2_000_000
MS = CLOCK_HZ // 1000
TIMEOUT_MS = 3


def test_fpga_over_can_collision_latency_and_heartbeat_loss():
    dev = device("paper-2r", CLOCK_HZ)
    fpga = dev.fpga()
    p, rmap = dev.profile, dev.register_map
    log = {"frames": [], "answers": []}

    async def bench(ctx):
        ctx.set(fpga.can_tx.ready, 1)
        cycle = 0
        rise = None
        previous = 0

        async def tick():
            nonlocal cycle, rise, previous
            await ctx.tick()
            cycle += 1
            flags = ctx.get(fpga.top.contact) | ctx.get(fpga.top.collision) << 2
            if flags & ~previous and rise is None:
                rise = cycle
            previous = flags
            if ctx.get(fpga.can_tx.valid):
                frame = ctx.get(fpga.can_tx.payload)
                log["frames"].append((cycle, frame.id, int(frame.data).to_bytes(8, "little")[:frame.dlc]))
                if frame.id == p.event_tpdo.cob_id and "latency" not in log:
                    log["latency"] = cycle - rise

        async def send(can_id, data):
            ctx.set(fpga.can_rx.payload, CanFrame.const({"id": can_id, "dlc": len(data),
                                                         "data": int.from_bytes(data.ljust(8, b"\0"), "little")}))
            ctx.set(fpga.can_rx.valid, 1)
            await tick()
            ctx.set(fpga.can_rx.valid, 0)
            for _ in range(40):
                await tick()

        for j in range(p.n_joints):
            for name in ("contact_threshold_nm", "collision_threshold_nm"):
                await send(0x601, sdo_download(*object_of(rmap[name, j]), rmap[name, j].min_code, 4))
        home = int(dev.robot.joints[0].counts_per_joint_rev / 8)
        await send(0x601, sdo_download(*object_of(rmap["home_offset", 0]), home, 4))
        await send(0x601, sdo_upload(*object_of(rmap["home_offset", 0])))
        await send(0x601, sdo_download(0x1016, 1, 0x7F << 16 | TIMEOUT_MS, 4))
        await send(0x000, bytes([1, 0]))
        await send(0x77F, b"\x05")                    # the master's last heartbeat
        log["last_heartbeat"] = cycle
        while not (ctx.get(fpga.top.reaction_level) == REACTION_LEVELS.index("fault")):
            await tick()
            if ctx.get(fpga.node.fault) and "fault" not in log:
                log["fault"] = cycle
            assert cycle < log["last_heartbeat"] + 10 * MS
        log["reaction"] = cycle

    sim = Simulator(fpga)
    sim.add_clock(1 / CLOCK_HZ)
    sim.add_testbench(bench)
    sim.run()
    answers = [d for _, i, d in log["frames"] if i == 0x581]
    assert all(a[0] == 0x60 for a in answers[:5]) and answers[5][0] == 0x43
    home = int(dev.robot.joints[0].counts_per_joint_rev / 8)
    assert int.from_bytes(answers[5][4:8], "little", signed=True) == home
    # the collision event: queued <= 100 clocks after the flag (measured: 1)
    assert 0 < log["latency"] <= 100
    events = [d for _, i, d in log["frames"] if i == p.event_tpdo.cob_id]
    assert events and events[0][2] in (1, 2)
    # heartbeat loss: fault after the timeout (the timer's resolution is 1 ms), the fault reaction
    # at the end of the next update
    lost_after = log["fault"] - log["last_heartbeat"]
    assert TIMEOUT_MS * MS <= lost_after <= (TIMEOUT_MS + 1) * MS
    update_path = dev.program.cycles_per_update() + dev.control.cycles_bound
    assert log["reaction"] - log["fault"] <= CLOCK_HZ // 1000 + update_path
    emcy = [d for _, i, d in log["frames"] if i == 0x81 and d[:2] == bytes([0x30, 0x81])]
    assert emcy and emcy[0][3] == 0x7F
