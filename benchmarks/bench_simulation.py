"""Closed-loop simulation speed: simulated seconds per wall-clock second (10 kHz plant, 1 kHz control).

Run: ``python benchmarks/bench_simulation.py [--duration S] [--repeat N] [--baseline REV]``.

Prints, per robot (paper-2r, ur5), the real-time factor of ``simulate`` (``free`` scenario, float
observer, no reaction): simulated seconds per wall-clock second, and per CPU second of this
process; best of ``--repeat`` runs after one warm-up run (the warm-up loads or compiles the numba
kernels; its time is printed as "first run").  Pin it to one core for the
issue-12 figure: ``taskset -c 0 python benchmarks/bench_simulation.py``.

``--baseline REV`` also runs the same measurement on the code of git revision ``REV`` (e.g. the
commit before the compiled plant, ``8b66834``), extracted to a temporary directory, and prints
both ("before" / "after").
"""

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROBOTS = ("paper-2r", "ur5")
_PACKAGES = {"jointguard": "jointguard", "jointguard/hdl": "hdl", "jointguard/daemon": "daemon",
             "jointguard/protocol": "protocol", "jointguard/host_tools": "host_tools", "jointguard/sim": "sim"}


def measure(duration_s: float, repeat: int) -> dict:
    """{robot: (first-run wall s, best wall-clock real-time factor, best CPU-time real-time factor)}
    for this interpreter's ``jointguard``.  On a shared machine the CPU-time figure (the process's
    own CPU seconds) is the one that does not depend on what else runs."""
    from jointguard.sim.closed_loop import SimulationSettings, simulate
    from jointguard.sim.robot import load_robot
    out = {}
    for name in ROBOTS:
        robot = load_robot(name)
        settings = SimulationSettings.for_robot(robot, scenario="free", reaction="none", duration_s=duration_s)
        start = time.perf_counter()
        simulate(settings)
        first = time.perf_counter() - start
        best = best_cpu = float("inf")
        for _ in range(repeat):
            start, start_cpu = time.perf_counter(), time.process_time()
            simulate(settings)
            best = min(best, time.perf_counter() - start)
            best_cpu = min(best_cpu, time.process_time() - start_cpu)
        out[name] = (first, duration_s / best, duration_s / best_cpu)
    return out


def _baseline(rev: str, duration_s: float, repeat: int) -> dict:
    """``measure`` on the code of ``rev``, in a subprocess with that tree as ``jointguard``."""
    root = Path(subprocess.run(["git", "rev-parse", "--show-toplevel"], capture_output=True, text=True,
                               check=True, cwd=Path(__file__).parent).stdout.strip())
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "tree"
        tree.mkdir()
        archive = subprocess.run(["git", "archive", rev], capture_output=True, check=True, cwd=root).stdout
        subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
        site = Path(tmp) / "site"
        (site / "jointguard").mkdir(parents=True)
        for target, folder in _PACKAGES.items():
            if target == "jointguard":
                for item in (tree / folder).iterdir():
                    (site / target / item.name).symlink_to(item)
            else:
                (site / target).symlink_to(tree / folder)
        env = dict(os.environ, PYTHONPATH=str(site))
        code = (f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import bench_simulation as b; "
                f"print(repr(b.measure({duration_s!r}, {repeat!r})))")
        result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp)
        if result.returncode:
            raise SystemExit(f"baseline {rev} failed:\n{result.stderr}")
        return eval(result.stdout.strip().splitlines()[-1])  # noqa: S307 - our own repr of a dict


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--duration", type=float, default=3.0, help="simulated seconds per run")
    parser.add_argument("--repeat", type=int, default=3, help="timed runs per robot (best is printed)")
    parser.add_argument("--baseline", metavar="REV", help="also measure git revision REV (before)")
    args = parser.parse_args()
    before = _baseline(args.baseline, args.duration, args.repeat) if args.baseline else None
    after = measure(args.duration, args.repeat)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(f"simulate, scenario free, float observer, {args.duration:g} s simulated, best of {args.repeat}, "
          f"{cores} core(s) allowed")
    for name in ROBOTS:
        first, factor, factor_cpu = after[name]
        line = f"{name:9s} after {factor:6.2f}x real time ({factor_cpu:6.2f}x per CPU second; first run {first:5.2f} s)"
        if before:
            old_first, old_factor, old_cpu = before[name]
            line += (f"   before {old_factor:6.2f}x ({old_cpu:6.2f}x per CPU second)"
                     f"   speed-up {factor / old_factor:5.2f}")
        print(line)


if __name__ == "__main__":
    main()
