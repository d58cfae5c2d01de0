"""Campaign speed: the batch kernel's throughput per core, the single-run path's, a 1-hour
collision-free run per arm, and optionally a whole campaign on the local cluster.

    python benchmarks/bench_campaign.py                       # throughput, paper-2r and ur5
    python benchmarks/bench_campaign.py --hour                # + 1 h collision-free per arm (false alarms/h)
    python benchmarks/bench_campaign.py --campaign ur5 --runs 10000 --workers 2 --out out/bench-ur5

Throughput is simulated seconds per CPU second of this process (``time.process_time``), so it
is per core and does not depend on what else runs on the machine; the kernels are compiled
(and cached) before timing.  Issue 16's targets: >= 50x real time per core for the UR5,
>= 200x for paper-2r.
"""

from __future__ import annotations

import argparse
import copy
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

from jointguard.host_tools.campaign_families import FAMILIES, draw_run
from jointguard.sim.batch import BatchSimulator
from jointguard.sim.closed_loop import SimulationSettings, simulate
from jointguard.sim.dynamics import Dynamics
from jointguard.sim.observer_config import ObserverConfig
from jointguard.sim.robot import load_robot
from jointguard.sim.scenarios import Scenario
from jointguard.sim.trajectory import RandomExcitation


def throughput(name: str, runs: int, single_runs: int) -> None:
    robot = load_robot(name)
    dynamics = Dynamics(robot)
    config = ObserverConfig.for_robot(robot)
    draws = [draw_run(robot, dynamics, 2026, i, tuple(FAMILIES)) for i in range(runs)]
    simulator = BatchSimulator(robot, config)
    simulator.run([(copy.deepcopy(draws[0].scenario), draws[0].sim_seed)])           # compile / load
    batch = [(copy.deepcopy(d.scenario), d.sim_seed) for d in draws]
    cpu, wall = time.process_time(), time.perf_counter()
    results = simulator.run(batch)
    cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    simulated = sum(r.duration_s for r in results)
    print(f"{name}: batch kernel, {runs} runs (all families), {simulated:.1f} simulated s: "
          f"{simulated / cpu:.1f}x real time per core (CPU {cpu:.2f} s, wall {wall:.2f} s)")
    cpu_records = time.process_time()
    from jointguard.host_tools.campaign import CampaignSpec, run_record
    from jointguard.host_tools.campaign_diagnosis import Diagnoser
    spec = CampaignSpec(robot=name, runs=runs, families=tuple(FAMILIES))
    diagnoser = Diagnoser(robot, config, dynamics)
    for draw, result in zip(draws, results):
        run_record(spec, None, draw, result.series, result.onset_s, result.peak_contact_force_n, "batch",
                   diagnoser, config)
    cpu_records = time.process_time() - cpu_records
    print(f"{name}: scoring (monitors + diagnosis) {1e3 * cpu_records / runs:.1f} ms CPU per run; "
          f"kernel + scoring: {simulated / (cpu + cpu_records):.1f}x real time per core")
    if single_runs:
        cpu = time.process_time()
        simulated = 0.0
        for draw in draws[:single_runs]:
            settings = SimulationSettings.for_robot(robot, scenario="free", observer_config=config, seed=draw.sim_seed)
            simulated += simulate(settings, scenario=copy.deepcopy(draw.scenario)).summary["duration_s"]
        cpu = time.process_time() - cpu
        print(f"{name}: single-run path (sim.closed_loop.simulate), {single_runs} runs: "
              f"{simulated / cpu:.1f}x real time per core (includes per-contact-point kernel loads)")


def hour(name: str, seconds: float) -> None:
    """One long collision-free run (random excitation, reaction none): false alarms per hour."""
    robot = load_robot(name)
    config = ObserverConfig.for_robot(robot)
    home = robot.position_limits().mean(axis=1) if robot.home_rad is None else np.asarray(robot.home_rad, float)
    scenario = Scenario("hour", home, RandomExcitation(robot, home, seed=4242), None, (), seconds, None)
    simulator = BatchSimulator(robot, config, reaction="none")
    cpu = time.process_time()
    result = simulator.run([(scenario, 4242)], record=False)[0]
    cpu = time.process_time() - cpu
    print(f"{name}: {seconds:.0f} s collision-free (reaction none): {result.false_alarms} collision-flag rising "
          f"edges = {result.false_alarms * 3600.0 / seconds:.2f} false alarms per hour; max |r| per joint "
          f"{np.round(result.max_abs_residual_before_onset_nm, 3).tolist()} N·m vs collision thresholds "
          f"{list(config.collision_threshold_nm)}; {seconds / cpu:.1f}x real time per core")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robots", default="paper-2r,ur5")
    parser.add_argument("--runs", type=int, default=64, help="runs per throughput measurement")
    parser.add_argument("--single-runs", type=int, default=4)
    parser.add_argument("--hour", action="store_true", help="also a 1-hour collision-free run per robot")
    parser.add_argument("--hour-s", type=float, default=3600.0)
    parser.add_argument("--campaign", default=None, metavar="ROBOT", help="run a whole campaign instead")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    if args.campaign:
        from jointguard.host_tools.campaign import CampaignSpec, run_campaign
        spec = CampaignSpec(robot=args.campaign, runs=args.runs, families=tuple(FAMILIES), seed=2026)
        out = Path(args.out or f"out/bench-campaign-{args.campaign}-{args.runs}")
        load_before = os.getloadavg()
        client_cpu, children = time.process_time(), resource.getrusage(resource.RUSAGE_CHILDREN)
        elapsed = time.perf_counter()
        stats = run_campaign(spec, out, workers=args.workers, progress=sys.stderr.isatty())
        elapsed = time.perf_counter() - elapsed
        client_cpu = time.process_time() - client_cpu
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        # the LocalCluster's processes are reaped when it closes, so their CPU time is in RUSAGE_CHILDREN
        workers_cpu = (after.ru_utime + after.ru_stime) - (children.ru_utime + children.ru_stime)
        done = max(1, stats["simulated_now"])
        print(f"campaign {args.campaign}: {stats['runs']} runs ({stats['simulated_now']} simulated now) in "
              f"{stats['wall_s']:.1f} s wall on {stats['workers']} workers = {stats['simulated_now'] / stats['wall_s']:.1f} "
              f"runs/s; CPU per run {1e3 * workers_cpu / done:.1f} ms in the workers + {1e3 * client_cpu / done:.1f} ms "
              f"in the client; load average {load_before[0]:.1f} before, {os.getloadavg()[0]:.1f} after; "
              f"{elapsed:.1f} s with the report; report {out / 'report.md'}")
        print((out / "report.md").read_text())
        return 0
    for name in args.robots.split(","):
        throughput(name, args.runs, args.single_runs)
        if args.hour:
            hour(name, args.hour_s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
