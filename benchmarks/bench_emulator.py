"""The emulator in real time: real-time factor and lateness at the default SYNC rate.

Run: ``python benchmarks/bench_emulator.py [--duration S] [--robots paper-2r ur5] [--lockstep] [--rt-priority N]
[--protocol socketcand remote]`` (default 60 s each, the default protocol).

Per robot: the loopback bus server (``--protocol``; with ``--rt-priority`` the socketcand one at
that SCHED_FIFO priority too), ``jointguard emulate --realtime --duration S`` in its own process,
and this process as the master: it waits for the boot-up, starts the node (NMT) and sends SYNC
at the default SYNC period (object 0x3000 of the generated profile) with python-can's
``send_periodic``, so that every SYNC's TPDOs go out.  Prints what the emulator reports: the
real-time factor (simulated / wall seconds), the computing real-time factor (simulated seconds
per wall second spent in updates, and per CPU second of the emulator's thread), the lateness of
the updates against the wall clock (p50, p99, p99.9, max) and how often it fell behind (an
update later than one SYNC period).  Before each run, the same count for the machine alone
(:func:`machine_stalls`: a deadline loop at the update period doing nothing, at the emulator's
priority): the floor that no emulator on this machine can go under; and :func:`clock_gaps`, a
loop that never waits: its gaps longer than a SYNC period are time in which the machine did not
run it at all.

``--lockstep`` instead: ``emulate --lockstep``, the master sends each SYNC as soon as the node's
last TPDO of the previous one arrived (as fast as the emulator and the bus allow) for
``--duration`` simulated seconds: prints simulated seconds per wall second, with the bus in the loop.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import can

from jointguard.can_bus import bus_arguments
from jointguard.host_tools.bus_server import PROTOCOLS, BusServer
from jointguard.host_tools.protocol_export import robot_device
from jointguard.protocol.messages import HEARTBEAT_BASE, NMT_COB_ID, SYNC_COB_ID, NmtCommand


def run(robot: str, duration_s: float, protocol: str, priority: list) -> dict:
    profile = robot_device(robot).profile
    sync_s = profile.sync_period_updates / profile.update_hz
    # the emulator's log to a file: a pipe read only at the end fills (64 KiB: some 400 "behind"
    # lines) and then blocks the emulator's writes, which made it fall ever further behind
    # with --rt-priority the bus server runs SCHED_FIFO too, as the emulator's one peer on the
    # path of every frame (socketcand only: python-can-remote's server has no such option)
    server_priority = int(priority[1]) if priority and protocol == "socketcand" else None
    with BusServer(0, protocol=protocol, rt_priority=server_priority) as server, tempfile.TemporaryFile() as log:
        master = can.Bus(**server.config)
        emulator = subprocess.Popen([sys.executable, "-m", "jointguard", "emulate", "--robot", robot, "--realtime",
                                     "--duration", str(duration_s), *bus_arguments(server.config), *priority,
                                     "--json"], stdout=subprocess.PIPE, stderr=log)
        while (msg := master.recv(60.0)) is not None and msg.arbitration_id != HEARTBEAT_BASE + profile.node_id:
            pass
        master.send(can.Message(arbitration_id=NMT_COB_ID, data=[NmtCommand.START, 0], is_extended_id=False))
        task = master.send_periodic(can.Message(arbitration_id=SYNC_COB_ID, data=b"", is_extended_id=False), sync_s)
        start = time.monotonic()
        received = 0
        while emulator.poll() is None and time.monotonic() - start < duration_s + 60:
            if master.recv(0.5) is not None:
                received += 1
        task.stop()
        out, _ = emulator.communicate(timeout=60)
        master.shutdown()
        log.seek(0)
        err = log.read()
    if emulator.returncode != 0:
        raise SystemExit(f"emulator failed: {err.decode()[-2000:]}")
    summary = json.loads(out)
    summary["master_received_frames"] = received
    summary["sync_hz"] = 1 / sync_s
    return summary


def machine_stalls(duration_s: float, period_s: float, threshold_s: float) -> dict:
    """The machine's own scheduling stalls, as the emulator would count them: a deadline loop
    that does nothing but wait for update k's due time (``period_s`` apart, this process, no bus)
    and counts "behind" the emulator's way (later than ``threshold_s``; caught up at half of it).
    The floor under the emulator's count: its updates cannot be on time when the interpreter is
    not run at all."""
    lateness, events, behind = [], 0, False
    start = time.monotonic()
    for k in range(round(duration_s / period_s)):
        due = start + k * period_s
        while (wait := due - time.monotonic()) > 0:
            if wait > 1e-4:
                time.sleep(wait - 5e-5)
        late = time.monotonic() - due
        lateness.append(late)
        if not behind and late > threshold_s:
            events, behind = events + 1, True
        elif behind and late <= threshold_s / 2:
            behind = False
    lateness.sort()
    n = len(lateness)
    return {"falls_behind": events, "p99_ms": round(lateness[int(n * 0.99)] * 1e3, 3),
            "p99.9_ms": round(lateness[int(n * 0.999)] * 1e3, 3), "max_ms": round(lateness[-1] * 1e3, 3)}


def clock_gaps(duration_s: float, threshold_s: float, burst_s: float = 0.5) -> dict:
    """Gaps in a loop that only reads the clock (bursts of ``burst_s`` spinning, as long idle in
    between, so that a SCHED_FIFO caller stays inside the kernel's RT budget of 95 % per
    second): a gap longer than ``threshold_s`` is time in which this thread did not run although
    it never waited; at SCHED_FIFO nothing of the machine's own (but interrupts) preempts it."""
    gaps, spun = [], 0.0
    while spun < duration_s:
        start = last = time.monotonic()
        while (now := time.monotonic()) - start < burst_s:
            if now - last > threshold_s:
                gaps.append(now - last)
            last = now
        spun += now - start
        time.sleep(burst_s)
    return {"spun_s": round(spun, 1), "gaps": len(gaps), "max_ms": round(max(gaps, default=0.0) * 1e3, 3)}


def run_lockstep(robot: str, duration_s: float, protocol: str) -> dict:
    profile = robot_device(robot).profile
    last = [t for t in profile.tpdos if t.synchronous][-1].cob_id
    syncs = round(duration_s * profile.update_hz / profile.sync_period_updates)
    with BusServer(0, protocol=protocol) as server:
        master = can.Bus(**server.config)
        emulator = subprocess.Popen([sys.executable, "-m", "jointguard", "emulate", "--robot", robot, "--lockstep",
                                     *bus_arguments(server.config), "--json"],
                                    stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
        while (msg := master.recv(60.0)) is not None and msg.arbitration_id != HEARTBEAT_BASE + profile.node_id:
            pass
        master.send(can.Message(arbitration_id=NMT_COB_ID, data=[NmtCommand.START, 0], is_extended_id=False))
        sync = can.Message(arbitration_id=SYNC_COB_ID, data=b"", is_extended_id=False)
        start = time.perf_counter()
        for _ in range(syncs):
            master.send(sync)
            while (msg := master.recv(10.0)) is not None and msg.arbitration_id != last:
                pass
        wall = time.perf_counter() - start
        emulator.send_signal(2)
        out, err = emulator.communicate(timeout=60)
        master.shutdown()
    summary = json.loads(out)
    summary["lockstep_real_time_factor"] = duration_s / wall
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0, help="simulated (= wall) seconds per robot")
    parser.add_argument("--robots", nargs="+", default=["paper-2r", "ur5"])
    parser.add_argument("--lockstep", action="store_true", help="lockstep throughput instead of real time")
    parser.add_argument("--protocol", nargs="+", default=[PROTOCOLS[0]], choices=PROTOCOLS, help="bus server(s)")
    parser.add_argument("--rt-priority", type=int, default=None, metavar="N",
                        help="the emulator with SCHED_FIFO priority N (emulate --rt-priority)")
    args = parser.parse_args()
    priority = [] if args.rt_priority is None else ["--rt-priority", str(args.rt_priority)]
    for robot, protocol in [(r, p) for r in args.robots for p in args.protocol]:
        load = os.getloadavg()[0]
        if args.lockstep:
            s = run_lockstep(robot, args.duration, protocol)
            print(f"{robot} lockstep ({protocol}, load average {load:.2f} at start, {os.getloadavg()[0]:.2f} at end): {s['syncs']} SYNCs, {s['duration_s']:.1f} simulated s at "
                  f"{s['lockstep_real_time_factor']:.2f}x real time with the bus in the loop (computing "
                  f"{s['compute_real_time_factor']}x wall / {s['cpu_real_time_factor']}x CPU of the updates / "
                  f"{s['process_cpu_real_time_factor']}x CPU of the process)", flush=True)
            continue
        profile = robot_device(robot).profile
        if args.rt_priority is not None:      # the floor at the emulator's own priority
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.rt_priority))
        threshold = profile.sync_period_updates / profile.update_hz
        floor = machine_stalls(args.duration, 1 / profile.update_hz, threshold)
        gaps = clock_gaps(args.duration / 2, threshold)
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        print(f"{robot}: the machine alone (a deadline loop at the update period, no work, {args.duration:.0f} s, "
              f"{'SCHED_FIFO ' + str(args.rt_priority) if args.rt_priority is not None else 'normal priority'}): "
              f"fell behind {floor['falls_behind']} times, lateness p99 {floor['p99_ms']} ms, p99.9 "
              f"{floor['p99.9_ms']} ms, max {floor['max_ms']} ms; a loop spinning on the clock for {gaps['spun_s']} s: "
              f"{gaps['gaps']} gaps longer than {threshold * 1e3:g} ms (max {gaps['max_ms']} ms)", flush=True)
        s = run(robot, args.duration, protocol, priority)
        late = s.get("lateness_ms", {})
        print(f"{robot} ({protocol}, {' '.join(priority) or 'normal priority'}, load average {load:.2f} at start, {os.getloadavg()[0]:.2f} at end): {s['duration_s']:.0f} s at SYNC {s['sync_hz']:.0f} Hz ({s['syncs']} SYNCs, {s['frames_out']} "
              f"frames out): real-time factor {s.get('real_time_factor')}, computing {s['compute_real_time_factor']}x "
              f"(wall) / {s['cpu_real_time_factor']}x (CPU of the updates) / {s['process_cpu_real_time_factor']}x "
              f"(CPU of the process); lateness p50 {late.get('p50')} ms, p99 {late.get('p99')} "
              f"ms, p99.9 {late.get('p99.9')} ms, max {late.get('max')} ms; fell behind {s['falls_behind']} times", flush=True)


if __name__ == "__main__":
    main()
