"""Frames per second through the loopback bus server between processes, and the round trip.

Run: ``python benchmarks/bench_bus_server.py [--frames N] [--protocol socketcand remote]``.

Per protocol, starts ``host_tools.bus_server.BusServer`` (socketcand: ours; remote:
python-can-remote; both on 127.0.0.1), a sender process
that sends ``--frames`` 8-byte frames as fast as it can, and receives them in this process:
prints frames/s (first to last frame received) and whether all arrived in order.  Then a
ping-pong with an echo process (it answers each frame with one of its own): the round-trip time
median / p99 / max over 2000 exchanges, what a master's request → node answer costs on this bus.
"""

import argparse
import json
import os
import subprocess
import sys
import time

import can
import numpy as np

from jointguard.host_tools.bus_server import PROTOCOLS, BusServer

_SENDER = """
import json, sys, can
bus = can.Bus(**json.loads(sys.argv[1]))
for i in range(int(sys.argv[2])):
    bus.send(can.Message(arbitration_id=0x181, data=i.to_bytes(8, "little"), is_extended_id=False))
bus.shutdown()
"""
_ECHO = """
import json, sys, can
bus = can.Bus(**json.loads(sys.argv[1]))
print("ready", flush=True)
while (msg := bus.recv(5.0)) is not None:
    if msg.arbitration_id == 0x601:
        bus.send(can.Message(arbitration_id=0x581, data=msg.data, is_extended_id=False))
bus.shutdown()
"""


def throughput(config: dict, n: int) -> tuple[float, bool]:
    bus = can.Bus(**config)
    sender = subprocess.Popen([sys.executable, "-c", _SENDER, json.dumps(config), str(n)])
    got, first = [], None
    while len(got) < n and (msg := bus.recv(20.0)) is not None:
        first = first or time.perf_counter()
        got.append(int.from_bytes(msg.data, "little"))
    last = time.perf_counter()
    sender.wait(30)
    bus.shutdown()
    return (len(got) - 1) / (last - first), got == list(range(n))


def round_trip(config: dict, n: int = 2000) -> np.ndarray:
    bus = can.Bus(**config)
    echo = subprocess.Popen([sys.executable, "-c", _ECHO, json.dumps(config)], stdout=subprocess.PIPE)
    echo.stdout.readline()
    time.sleep(0.5)                  # past the server's join grace (socketcand: frames held 0.2 s)
    times = []
    for i in range(n):
        t = time.perf_counter()
        bus.send(can.Message(arbitration_id=0x601, data=i.to_bytes(8, "little"), is_extended_id=False))
        while (msg := bus.recv(5.0)) is not None and msg.data != i.to_bytes(8, "little"):
            pass
        times.append(time.perf_counter() - t)
    bus.shutdown()
    echo.wait(30)
    return np.array(times) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20000)
    parser.add_argument("--protocol", nargs="+", default=list(PROTOCOLS), choices=PROTOCOLS)
    args = parser.parse_args()
    for protocol in args.protocol:
        with BusServer(0, protocol=protocol) as server:
            load = os.getloadavg()[0]
            rate, ordered = throughput(server.config, args.frames)
            print(f"{protocol} bus server, process to process: {rate:,.0f} frames/s ({args.frames} frames, "
                  f"{'all, in order' if ordered else 'LOST OR REORDERED'}; load average {load:.2f})")
            rtt = round_trip(server.config)
            print(f"{protocol} round trip (request -> answer from another process): median {np.median(rtt):.3f} ms, "
                  f"p99 {np.percentile(rtt, 99):.3f} ms, max {rtt.max():.3f} ms; load average {os.getloadavg()[0]:.2f}",
                  flush=True)


if __name__ == "__main__":
    main()
