"""Reaction latency of the daemon in real time: the collision event frame → the daemon's first reaction frame.

Three processes on loopback: the bus server, ``jointguard emulate --realtime --scenario
stiff-hit`` (paper-2r, bit-exact FPGA) and ``jointguard daemon`` (collision: FPGA zero-g, daemon
back-off).  Repeated: move home → goal, the arm hits the obstacle, the FPGA reacts, the daemon
sends ``reaction_reset`` and backs off; ``ctl reset``; move home.  Printed: the daemon's own
measure (its send time − the event frame's timestamp, what ``ctl status`` reports) and a third
client's (the arrival of the event frame → the arrival of the daemon's reaction frame, through
the bus server), median and p99 over the repetitions.  Target (README): p99 ≤ 2 ms on paper-2r.

    .venv/bin/python benchmarks/bench_daemon_latency.py [--repeats 10]
"""

from __future__ import annotations

import argparse
import math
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
from jointguard.host_tools.bus_server import BusServer                                      # noqa: E402
from jointguard.protocol.registers import object_of                                         # noqa: E402


def _p99(values):
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, math.ceil(0.99 * len(ordered)) - 1)]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args()
    dev = device(ROBOT)
    robot = dev.robot
    gains = pd_gain_codes(dev, np.asarray(robot.home_rad, dtype=float))
    event_cob = dev.profile.event_tpdo.cob_id
    reset_index, _ = object_of(dev.register_map["reaction_reset"])
    with tempfile.TemporaryDirectory() as tmp, BusServer(0) as server:
        tmp = pathlib.Path(tmp)
        config = _config(tmp, server.config, gains)
        sock = tmp / "ctl.sock"
        emu = _emulator(server.config, tmp / "run", "--scenario", "stiff-hit")
        watcher = _Watcher(server.config)
        daemon = None
        try:
            time.sleep(2.0)
            daemon = _daemon(config)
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
                request(sock, {"command": "reset"})
                _wait_state(config, ("ready",), 10.0)
                request(sock, {"command": "move", "target_rad": list(robot.home_rad)})
                _wait_state(config, ("ready",), 30.0)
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
        print(f"paper-2r, emulate --realtime --scenario stiff-hit, SYNC every 10 updates; {done} cycles")
        if own.get("count"):
            print(f"  daemon's measure (event frame timestamp -> its first reaction frame sent): n = {own['count']}, "
                  f"median {own['median_ms']:.2f} ms, p99 {own['p99_ms']:.2f} ms, max {own['max_ms']:.2f} ms")
        if seen:
            print(f"  third client (event frame received -> reaction frame received, via the bus server): "
                  f"n = {len(seen)}, median {statistics.median(seen) * 1e3:.2f} ms, p99 {_p99(seen) * 1e3:.2f} ms; "
                  f"{unanswered} collision event frames without a reaction frame within 100 ms (the daemon was "
                  "already reacting: they are reported only)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
