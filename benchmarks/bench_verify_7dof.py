"""``jointguard verify`` on a 7-DOF arm: the whole FPGA top on CXXRTL with the device models compiled in.

Run: ``python benchmarks/bench_verify_7dof.py [--updates 1000] [--urdf PATH] [--seed 0]``.

The Franka Panda of ``example-robot-data`` (``panda_description/urdf/panda.urdf``, the README's
benchmark row) or ``--urdf``: ``host_tools.verify.verify`` with ``simulator="cxxrtl"`` as
``jointguard verify`` runs it (the closed loop recorded, the top built at its reduced clock, the
replay against the bit-exact top, the float reference).  First the design is built once and its
compiled model made or found in the cache (``$JOINTGUARD_CXXRTL_CACHE``; cold compile time
printed apart, not in the figures).  Then the measured run: wall and CPU seconds of the whole
``verify`` call and of its steps (recording + build, the replay, the float reference),
simulated clock cycles per wall second of the replay, peak resident memory of the process
(``ru_maxrss``, the warm-up included: it builds the same design) and the load average before and
after (the machine may be shared: CPU seconds are the steadier figure).  Exit status 1 if the
report is not a pass (mismatches, out of bound).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time

from jointguard.host_tools import cxxrtl, top_sim
from jointguard.host_tools.verify import prepare, verify
from jointguard.sim.robot import example_robot_data_dir, robot_from_urdf

PANDA = "panda_description/urdf/panda.urdf"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--urdf", default=None, help=f"default: example-robot-data's {PANDA}")
    args = parser.parse_args()
    robot = robot_from_urdf(args.urdf or example_robot_data_dir() / PANDA)

    start = time.perf_counter()
    run = prepare(robot, updates=args.updates, seed=args.seed)
    model = cxxrtl.build_model(run.top, harness=top_sim._DEVICES_CXX,
                               on_compile=lambda key: print(f"compiling model {key[:12]} (a cache miss)", flush=True))
    state = "cached" if model.cached else f"compiled cold in {model.build_s:.1f} s"
    print(f"warm-up: {robot.name}, {robot.n_dof} joints, clock {run.simulation_clock_hz / 1e6:g} MHz; model {state}; "
          f"RTLIL (the cache key, in every run) {model.rtlil_s:.1f} s; warm-up {time.perf_counter() - start:.1f} s")
    del run

    load_before = os.getloadavg()
    timings = {}
    wall, cpu = time.perf_counter(), time.process_time()
    report = verify(robot, updates=args.updates, seed=args.seed, simulator="cxxrtl", timings=timings)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    load_after = os.getloadavg()
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    cycles = report["simulated_cycles"]
    print(f"verify {robot.name}, {report['updates']} updates, {cycles:,} cycles at "
          f"{report['simulation_clock_hz'] / 1e6:g} MHz, simulator {report['simulator']}")
    print(f"  wall {wall:.1f} s, CPU {cpu:.1f} s; steps (wall): " +
          ", ".join(f"{k[:-2]} {v:.1f} s" for k, v in timings.items()))
    print(f"  replay: {cycles / timings['replay_s']:,.0f} cycles/s (wall, model loading included)")
    print(f"  peak RSS {peak_mb:,.0f} MB; load average before {load_before[0]:.2f}, after {load_after[0]:.2f} "
          f"(1 min), {os.cpu_count()} CPUs")
    print(f"  mismatches {report['hdl_vs_model_mismatches']}, within bound {report['within_bound']}, "
          f"ADC timing violations {report['adc_timing_violations']}, "
          f"updates outside the clamp {report['disturbance_outside_clamp_updates']}")
    print(json.dumps(report))
    return 0 if report["hdl_vs_model_mismatches"] == 0 and report["within_bound"] else 1


if __name__ == "__main__":
    sys.exit(main())
