"""``jointguard demo``: the paper's experiment end to end (bus server, emulator and daemon as processes).

Owns its arguments, the progress line and the side-by-side summary only (``jointguard.cli``
owns the parser and the exit codes); the work is done by ``host_tools.demo``.  Exit codes: 0,
1 (a process failed: every process is stopped, the error names it), 2 (bad input),
130 (interrupted: every process stopped).
"""

from __future__ import annotations

import json
import signal
import sys
import time

__all__ = ["cmd_demo", "add_demo_parser"]

_RUN_LABELS = {"with_detection": "with detection", "without_detection": "without detection"}


class _Interrupted(Exception):
    pass


class _Progress:
    """One line on stderr: per run the daemon's phase and the simulated time, and the wall
    time (redrawn on a terminal, a line per phase change otherwise)."""

    def __init__(self, stream=sys.stderr):
        self.stream = stream
        self.tty = stream.isatty()
        self.start = time.monotonic()
        self.last = None

    def __call__(self, runs: dict) -> None:
        """``runs``: {run: (the daemon's phase, simulated time s)}."""
        text = "demo: " + " | ".join(f"{_RUN_LABELS.get(run, run)}: {phase} at {t:4.2f} s simulated"
                                     for run, (phase, t) in runs.items())
        text += f" | wall {time.monotonic() - self.start:5.1f} s"
        phases = tuple(phase for phase, _ in runs.values())
        if self.tty:
            self.stream.write("\r" + text + "  ")
            self.stream.flush()
        elif phases != self.last:
            print(text, file=self.stream, flush=True)
        self.last = phases

    def done(self) -> None:
        if self.tty and self.last is not None:
            self.stream.write("\n")
            self.stream.flush()


def _fmt(value, unit="", digits=1) -> str:
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    return f"{value:.{digits}f}{unit}"


def _print_summary(result: dict) -> None:
    a, b = result["with_detection"], result["without_detection"]
    rows = [("detected", _fmt(a["detected"]), _fmt(b["detected"])),
            ("detection delay", _fmt(a["detection_delay_ms"], " ms"), _fmt(b["detection_delay_ms"], " ms")),
            ("peak contact force", _fmt(a["peak_contact_force_n"], " N", 2), _fmt(b["peak_contact_force_n"], " N", 2)),
            ("sheet torn", _fmt(a["sheet_torn"]), _fmt(b["sheet_torn"])),
            ("FPGA / daemon reaction", f"{a['fpga_reaction'] or 'none'} / {a['daemon_reaction'] or 'none'}",
             f"{b['fpga_reaction'] or 'none'} / {b['daemon_reaction'] or 'none'}"),
            ("bus load", _fmt(a["bus_load_percent"], " %", 1), _fmt(b["bus_load_percent"], " %", 1))]
    print(f"{result['robot']}: the paper's experiment (FPGA: {result['fpga']}, {result['timing']})")
    print(f"  {'':24s} {'with detection':>18s} {'without detection':>18s}")
    for name, x, y in rows:
        print(f"  {name:24s} {x:>18s} {y:>18s}")
    parts = result["event_latency_parts_us"]
    print(f"  collision event on the bus: {result['event_latency_us']:.1f} µs after the sample (update path "
          f"{parts['update_path']:.1f} µs + frame {parts['frame_on_wire_1mbit']:.1f} µs at 1 Mbit/s)")
    latency = result["reaction_latency"]
    if latency.get("count"):
        print(f"  daemon reaction latency (event frame → its first reaction frame, wall clock): "
              f"{latency['median_ms']:.2f} ms")
    event = a["event_time"]
    if event is not None:
        agree = "agree" if result["event_times_agree"] else "DISAGREE"
        print(f"  event time: FPGA stamp in the daemon's log {event['daemon_event_fpga_time_s']:.4f} s, "
              f"emulator {event['emulator_detection_time_s']:.4f} s ({agree})")
    print(f"  logs: {result['log_dir']}/<run>/fpga (run file, frames.log), <run>/daemon (bus.blf, signals.mcap, "
          "events.jsonl)")
    for path in result["figures"].values():
        print(f"  figure: {path}")


def cmd_demo(args) -> int:
    from jointguard.cli import _load_robot
    from jointguard.host_tools.demo import DemoError, DemoSettings, estimate_wall_s, run_demo
    robot = _load_robot(args.robot)
    settings = DemoSettings(robot, robot_spec=args.robot, fpga=args.fpga, out_dir=args.out, seed=args.seed)
    estimate = estimate_wall_s(settings)
    print(f"demo: {robot.name}, --fpga {args.fpga}, lockstep: two runs (at once) of {estimate['sim_s']:.0f} s simulated; "
          f"expected wall time {estimate['text']}", file=sys.stderr, flush=True)
    progress = _Progress()

    def interrupted(signum, frame):
        raise _Interrupted(signal.Signals(signum).name)

    previous = signal.signal(signal.SIGTERM, interrupted)
    try:
        result = run_demo(settings, progress=progress)
    except DemoError as exc:
        progress.done()
        print(f"jointguard: error: {exc}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, _Interrupted) as exc:
        progress.done()
        print(f"jointguard demo: interrupted ({exc or 'SIGINT'}); every process it started is stopped", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    progress.done()
    if args.json:
        print(json.dumps(result))
    else:
        _print_summary(result)
    return 0


def add_demo_parser(sub) -> None:
    """``demo`` under the top-level subparsers ``sub``."""
    demo = sub.add_parser("demo", help="the paper's experiment end to end: bus server, emulated FPGA and daemon")
    demo.add_argument("--robot", default="paper-2r", help="built-in name or robot file (default paper-2r)")
    demo.add_argument("--fpga", choices=("model", "hdl"), default="model",
                      help="the emulated FPGA: the bit-exact models (default) or the HDL")
    demo.add_argument("--out", default="out/demo", help="logs, run files and figures (default out/demo)")
    demo.add_argument("--seed", type=int, default=0, help="sensor noise seed of the emulator")
    demo.add_argument("--json", action="store_true", help="one JSON object on stdout")
    demo.set_defaults(func=cmd_demo)
