"""The gateware in the closed loop on CXXRTL: ``simulate --observer hdl`` real-time factor.

Run: ``python benchmarks/bench_cxxrtl_loop.py [--duration S] [--robots paper-2r,ur5] [--repeat N]``.

Per robot, the paper-sheet scenario with the zero-g reaction (the FPGA's joint controller and the
engine on CXXRTL, ``host_tools.hdl_loop``), as ``jointguard simulate --observer hdl`` runs it:
simulated seconds per wall second and per CPU second of this process, of the whole run and of
the run without its start-up (elaborating the design to RTLIL, the cache look-up and loading
the compiled model: ``CxxrtlSimulator`` construction, timed apart), the simulated clock cycles
per second (the top's own ``cycle_count``) and the same run's summary against ``--observer
fixed`` (the bit-exact models: the detection must agree).  The first run compiles the model if
the cache does not hold it (``$JOINTGUARD_CXXRTL_CACHE``); its time is printed apart.  Best of
``--repeat`` runs.
"""

from __future__ import annotations

import argparse
import os
import time

from jointguard.host_tools import cxxrtl
from jointguard.host_tools.runs import simulate_run
from jointguard.sim.closed_loop import SimulationSettings
from jointguard.sim.robot import load_robot


def _timed_start_up():
    """Wrap ``CxxrtlSimulator.__init__`` to time it (a list of (wall s, CPU s) per construction)
    and to keep the simulators made (their ``cycles``)."""
    spent, made = [], []
    original = cxxrtl.CxxrtlSimulator.__init__

    def timed(self, *args, **kwargs):
        start, start_cpu = time.perf_counter(), time.process_time()
        original(self, *args, **kwargs)
        spent.append((time.perf_counter() - start, time.process_time() - start_cpu))
        made.append(self)

    cxxrtl.CxxrtlSimulator.__init__ = timed
    return spent, made


def measure(robot_name: str, duration_s: float, repeat: int) -> dict:
    robot = load_robot(robot_name)
    settings = SimulationSettings.for_robot(robot, scenario="paper-sheet", observer="hdl", reaction="zero-g",
                                            duration_s=duration_s)
    spent, made = _timed_start_up()
    start = time.perf_counter()
    result = simulate_run(settings, simulator="cxxrtl")
    first = time.perf_counter() - start
    best = None
    for _ in range(repeat):
        spent.clear()
        made.clear()
        start, start_cpu = time.perf_counter(), time.process_time()
        result = simulate_run(settings, simulator="cxxrtl")
        wall, cpu = time.perf_counter() - start, time.process_time() - start_cpu
        up_wall, up_cpu = (sum(s[0] for s in spent), sum(s[1] for s in spent))
        cycles = sum(sim.cycles for sim in made)
        run = {"wall": wall, "cpu": cpu, "start_wall": up_wall, "start_cpu": up_cpu, "cycles": cycles}
        if best is None or run["cpu"] < best["cpu"]:
            best = run
    fixed = simulate_run(SimulationSettings.for_robot(robot, scenario="paper-sheet", observer="fixed",
                                                      reaction="zero-g", duration_s=duration_s))
    keys = ("detected", "detection_delay_ms", "isolated_link", "sheet_torn", "false_alarms")
    agree = all(result.summary.get(k) == fixed.summary.get(k) for k in keys)
    return {"first": first, **best, "summary": {k: result.summary.get(k) for k in keys}, "agrees": agree,
            "duration": duration_s}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=4.5, help="simulated seconds (default 4.5)")
    parser.add_argument("--robots", default="paper-2r,ur5")
    parser.add_argument("--repeat", type=int, default=2)
    args = parser.parse_args()
    print(f"simulate --observer hdl --simulator cxxrtl, paper-sheet, zero-g, {args.duration:g} s simulated, "
          f"best of {args.repeat} (CPU); cache {cxxrtl.default_cache_dir()}; load average "
          f"{os.getloadavg()[0]:.1f}")
    for name in args.robots.split(","):
        m = measure(name, args.duration, args.repeat)
        d = m["duration"]
        loop_wall, loop_cpu = m["wall"] - m["start_wall"], m["cpu"] - m["start_cpu"]
        print(f"{name:9s} whole run {d / m['wall']:5.2f}x real time ({d / m['cpu']:5.2f}x per CPU s); without "
              f"start-up ({m['start_wall']:.2f} s) {d / loop_wall:5.2f}x ({d / loop_cpu:5.2f}x per CPU s); "
              f"{m['cycles'] / loop_wall:,.0f} cycles/s; first run {m['first']:.1f} s")
        print(f"          summary {m['summary']}; same detection as --observer fixed: {m['agrees']}")


if __name__ == "__main__":
    main()
