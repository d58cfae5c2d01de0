"""What a SIGKILL of the daemon loses from its raw bus log, per format (.blf, .asc, .log).

A child process writes frames through the daemon's own bus log (``daemon.logs.RunLogs``, the
python-can ``SizedRotatingLogger`` it uses) at a paper-2r-like rate and reports on stdout how
many it has handed to the writer; the parent kills it with SIGKILL at a random moment and reads
back what the file holds (``can.LogReader``).  Printed per format: frames written, frames
readable, frames lost, lost as bus time at the given rate, and whether the file still parses.
Also: a clean stop (SIGTERM → ``RunLogs.close()``) loses nothing.

    .venv/bin/python benchmarks/bench_daemon_logs.py [--rate 4000] [--trials 5]
"""

from __future__ import annotations

import argparse
import os
import pathlib
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import time

import can

_CHILD = r"""
import signal, sys, time
import can
from jointguard.daemon.logs import RunLogs
fmt, directory, rate = sys.argv[1], sys.argv[2], float(sys.argv[3])
logs = RunLogs(directory, fmt, 1 << 40, mcap=False)
stop = False
def on_term(signum, frame):
    global stop
    stop = True
signal.signal(signal.SIGTERM, on_term)
k, t0 = 0, time.monotonic()
while not stop:
    msg = can.Message(timestamp=time.time(), arbitration_id=0x181 + (k % 7), data=k.to_bytes(4, "little") * 2,
                      is_extended_id=False)
    logs.bus_listener.on_message_received(msg)
    k += 1
    if k % 20 == 0:
        print(k, flush=True)
    delay = t0 + k / rate - time.monotonic()
    if delay > 0:
        time.sleep(delay)
logs.close()
print("closed", k, flush=True)
"""


def _trial(fmt: str, rate: float, kill_after_s: float, sig=signal.SIGKILL) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        child = subprocess.Popen([sys.executable, "-c", _CHILD, fmt, tmp, str(rate)], stdout=subprocess.PIPE,
                                 text=True)
        written = 0
        deadline = time.monotonic() + kill_after_s
        while time.monotonic() < deadline:
            line = child.stdout.readline()
            if line.strip().isdigit():
                written = int(line)
        os.kill(child.pid, sig)
        rest = child.stdout.read()
        child.wait()
        for line in rest.splitlines():
            parts = line.split()
            if parts and parts[-1].isdigit():
                written = int(parts[-1])
        path = pathlib.Path(tmp) / f"bus.{fmt}"
        size = path.stat().st_size
        readable, parses = 0, True
        try:
            for _ in can.LogReader(str(path)):
                readable += 1
        except Exception:                      # a truncated file: count what came before
            parses = False
        return {"written": written, "readable": readable, "lost": max(0, written - readable), "bytes": size,
                "parses": parses}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=4000.0, help="frames/s (paper-2r default SYNC: ~3,500)")
    parser.add_argument("--trials", type=int, default=5)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    rng = random.Random(args.seed)
    print(f"raw bus log under SIGKILL, {args.rate:.0f} frames/s, {args.trials} kills per format "
          "(a 'written' frame was handed to the writer; 'lost' = written - readable after the kill)")
    for fmt in ("blf", "asc", "log"):
        results = [_trial(fmt, args.rate, rng.uniform(1.0, 3.0)) for _ in range(args.trials)]
        lost = [r["lost"] for r in results]
        print(f"  .{fmt}: lost median {statistics.median(lost):.0f} frames, max {max(lost)} "
              f"({max(lost) / args.rate * 1e3:.0f} ms of bus at this rate); files parse: "
              f"{sum(r['parses'] for r in results)}/{len(results)}; "
              f"written {[r['written'] for r in results]}, readable {[r['readable'] for r in results]}")
    clean = _trial("blf", args.rate, 1.5, signal.SIGTERM)
    print(f"  .blf after SIGTERM (RunLogs.close): written {clean['written']}, readable {clean['readable']}, "
          f"lost {clean['lost']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
