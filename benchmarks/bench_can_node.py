"""Clock cycles of the CAN node's gateware: SDO round trip, SYNC handling, collision event latency.

Runs ``hdl.can_node.CanNode`` in the Amaranth simulator (``host_tools.node_sim.run_hdl``, the top
being its bit-exact model behind a register bus that answers 2 clocks after the strobe, as
``hdl.top`` does at best 3 clocks) for paper-2r and ur5 and prints, in clocks (and µs at 50 MHz):
an SDO upload from the frame's arrival to the answer offered on ``tx``; a SYNC from its arrival to
the last TPDO offered; the collision event frame from the flag's rise to the frame offered.
Owns nothing else.  Run: ``python benchmarks/bench_can_node.py``.
"""

from __future__ import annotations

import argparse

from jointguard.host_tools.bitexact_top import BitExactTop
from jointguard.host_tools.node_sim import Script, run_hdl
from jointguard.host_tools.protocol_export import robot_device
from jointguard.protocol.registers import object_of

CLOCK_HZ = 200_000            # the node's millisecond timers only; the figures are in clocks


def measure(robot: str) -> dict:
    dev = robot_device(robot)
    p, rmap = dev.profile, dev.register_map
    make_top = lambda: BitExactTop(dev.program, dev.control, dev.register_map)   # noqa: E731
    s = Script()
    n = p.n_joints
    s.frame(1020, 0x601, bytes([0x40, 0x50, 0x20, 1, 0, 0, 0, 0]))                 # position of joint 1
    s.frame(1220, 0x601, bytes([0x40, 0x00, 0x10, 0, 0, 0, 0, 0]))                 # a constant
    for k, name in enumerate(("contact_threshold_nm", "collision_threshold_nm")):
        for j in range(n):
            index, sub = object_of(rmap[name, j])
            s.frame(1400 + 40 * (k * n + j), 0x601, bytes([0x23, index & 0xFF, index >> 8, sub])
                    + rmap[name, j].min_code.to_bytes(4, "little", signed=True))
    index, sub = object_of(rmap["home_offset", 0])
    s.frame(2000, 0x601, bytes([0x23, index & 0xFF, index >> 8, sub]) + (50_000).to_bytes(4, "little"))
    s.frame(2220, 0x000, bytes([1, 0]))
    s.frame(2420, 0x080)
    s.update(2820, [0] * n, [0] * n, [0] * n, [0] * n)
    run = run_hdl(p, make_top, CLOCK_HZ, s, tail_cycles=400)
    answers = [c for (i, _), c in zip(run.frames, run.cycles) if i == 0x581]
    sync_ids = {t.cob_id for t in p.tpdos if t.synchronous}
    tpdo_cycles = [c for (i, _), c in zip(run.frames, run.cycles) if i in sync_ids]
    return {"sdo_register_upload": answers[0] - 1020, "sdo_constant_upload": answers[1] - 1220,
            "sync_to_last_tpdo": max(tpdo_cycles) - 2420, "tpdos": len(tpdo_cycles),
            "event_latency_max": max(run.event_latency), "events": len(run.event_latency)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", nargs="+", default=["paper-2r", "ur5"])
    args = parser.parse_args()
    for robot in args.robots:
        figures = measure(robot)
        print(f"{robot}:")
        for key, cycles in figures.items():
            unit = "" if key in ("tpdos", "events") else f" clocks = {cycles / 50:.2f} µs at 50 MHz"
            print(f"  {key:22s} {cycles}{unit}")


if __name__ == "__main__":
    main()
