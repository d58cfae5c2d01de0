"""Reaction latency of the daemon in real time: the collision event frame → the daemon's first reaction frame.

Three processes on loopback: the bus server, ``jointguard emulate --realtime --scenario
stiff-hit`` (paper-2r, bit-exact FPGA) and ``jointguard daemon`` (collision: FPGA zero-g, daemon
back-off).  Repeated: move home → goal, the arm hits the obstacle, the FPGA reacts, the daemon
sends ``reaction_reset`` and backs off; ``ctl reset``; move home.  Printed: the daemon's own
measure (its send time − the event frame's timestamp, what ``ctl status`` reports) and a third
client's (the arrival of the event frame → the arrival of the daemon's reaction frame, through
the bus server), median and p99 over the repetitions, and the daemon's internal part (python-can
handing it the event frame → its first reaction frame sent; the rest of its measure is the bus
server's transit to the daemon).  Target (README): p99 ≤ 2 ms on paper-2r.

    .venv/bin/python benchmarks/bench_daemon_latency.py [--repeats 50] [--protocol socketcand] [--rt-priority N]

``--rt-priority N``: the bus server, the emulator and the daemon with SCHED_FIFO priority N (the
watcher, this process, stays at normal priority).
"""

from __future__ import annotations

import argparse
import math
import os
import pathlib
import statistics
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from emulator_support import pd_gain_codes, stop                                          # noqa: E402
from protocol_support import device                                                       # noqa: E402
from test_daemon_integration import (ROBOT, _config, _daemon, _emulator, _status, _wait_state,  # noqa: E402
                                     _wait_stderr, _wait_telemetry, _Watcher)

from jointguard.daemon.control import request                                              # noqa: E402
from jointguard.host_tools.bus_server import PROTOCOLS, BusServer                           # noqa: E402
from jointguard.protocol.registers import object_of                                         # noqa: E402


def _p99(values):
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, math.ceil(0.99 * len(ordered)) - 1)]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--protocol", default=PROTOCOLS[0], choices=PROTOCOLS, help="bus server")
    parser.add_argument("--rt-priority", type=int, default=None, metavar="N",
                        help="SCHED_FIFO priority of the bus server, the emulator and the daemon")
    args = parser.parse_args()
    priority = [] if args.rt_priority is None else ["--rt-priority", str(args.rt_priority)]
    load_start = os.getloadavg()[0]
    dev = device(ROBOT)
    robot = dev.robot
    gains = pd_gain_codes(dev, np.asarray(robot.home_rad, dtype=float))
    event_cob = dev.profile.event_tpdo.cob_id
    reset_index, _ = object_of(dev.register_map["reaction_reset"])
    with tempfile.TemporaryDirectory() as tmp, BusServer(0, protocol=args.protocol,
                                                         rt_priority=args.rt_priority) as server:
        tmp = pathlib.Path(tmp)
        config = _config(tmp, server.config, gains)
        sock = tmp / "ctl.sock"
        emu = _emulator(server.config, tmp / "run", "--scenario", "stiff-hit", *priority)
        watcher = _Watcher(server.config)
        daemon = None
        try:
            time.sleep(2.0)
            daemon = _daemon(config, "daemon", *priority)
            _wait_stderr(daemon, "ready:")
            _wait_telemetry(config)
            done = 0
            for k in range(args.repeats):
                answer = request(sock, {"command": "move", "target_rad": list(robot.goal_rad)})
                if not answer["ok"]:
                    print(f"  repeat {k}: move refused: {answer['error']}")
                    break
                status = _wait_state(config, ("holding", "ready"), 30.0)
                if status["state"] != "holding":
                    print(f"  repeat {k}: no collision (the move ended)")
                elif "failed" in status["detail"]:
                    print(f"  repeat {k}: {status['detail']}")
                for attempt in range(3):           # home again (a contact on the way back: reset, retry)
                    request(sock, {"command": "reset"})
                    _wait_state(config, ("ready",), 10.0)
                    request(sock, {"command": "move", "target_rad": list(robot.home_rad)})
                    if _wait_state(config, ("ready", "holding"), 30.0)["state"] == "ready":
                        break
                    print(f"  repeat {k}: a collision on the way home ({attempt + 1}); reset and home again")
                else:
                    print(f"  repeat {k}: not home after 3 attempts; stopping")
                    break
                done += 1
            status = _status(config)
        finally:
            watcher.close()
            if daemon is not None:
                stop(daemon)
            stop(emu)
        own = status["reaction_latency"]
        # the third client's view: each collision event frame → the next reaction_reset SDO request
        frames = watcher.frames
        seen, unanswered = [], 0
        for n, (t, i, d) in enumerate(frames):
            if i == event_cob and len(d) > 2 and d[2] == 2:
                reply = next((t2 for t2, i2, d2 in frames[n + 1:] if i2 == 0x601 and d2[0] >> 5 == 1
                              and d2[1] | d2[2] << 8 == reset_index), None)
                if reply is not None and reply - t < 0.1:
                    seen.append(reply - t)
                else:
                    unanswered += 1
        print(f"paper-2r, emulate --realtime --scenario stiff-hit, SYNC every 10 updates; {done} cycles; bus server "
              f"{args.protocol}; {' '.join(priority) or 'normal priority'}; load average {load_start:.2f} at start, "
              f"{os.getloadavg()[0]:.2f} at end")
        if own.get("count"):
            print(f"  daemon's measure (event frame timestamp -> its first reaction frame sent): n = {own['count']}, "
                  f"median {own['median_ms']:.2f} ms, p99 {own['p99_ms']:.2f} ms, max {own['max_ms']:.2f} ms")
            inside = own.get("internal", {})
            if inside.get("count"):
                print(f"    of which inside the daemon (frame handed over by python-can -> reaction frame sent): "
                      f"median {inside['median_ms']:.2f} ms, p99 {inside['p99_ms']:.2f} ms, max {inside['max_ms']:.2f} "
                      "ms; the rest: the server's transit to the daemon")
        if seen:
            print(f"  third client (event frame received -> reaction frame received, via the bus server): "
                  f"n = {len(seen)}, median {statistics.median(seen) * 1e3:.2f} ms, p99 {_p99(seen) * 1e3:.2f} ms; "
                  f"{unanswered} collision event frames without a reaction frame within 100 ms (the daemon was "
                  "already reacting: they are reported only)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
