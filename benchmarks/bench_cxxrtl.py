"""Simulation speed: the Amaranth simulator against CXXRTL (``host_tools.cxxrtl``) on the same designs.

Run: ``python benchmarks/bench_cxxrtl.py [--quick] [--long]``.

Designs, each fed from the recorded runs the tests use (``tests/cocotb_support.py``,
``tests/test_control_sim.py``) and checked against the bit-exact models (mismatches printed):

* the observer engine alone, paper-2r and UR5 (the recorded random-hit run from its collision
  window, with the cocotb tests' strobes);
* engine + joint control (``EngineWithControl``), the recorded paper-2r paper-sheet run, by the
  testbench and by the closed loop's port sequences (``host_tools.hdl_loop.SequencedUpdatePath``);
* the whole paper-2r FPGA top (``host_tools.top_sim.replay_top``: front end, engine, joint
  control and register bus at 2 MHz) with the AD7476 and encoder device models as Python
  processes, and on CXXRTL also compiled into the model (``devices="compiled"``, what
  ``verify`` runs), against the bit-exact top.

For each: compile time of the CXXRTL model cold (an empty cache: RTLIL, Yosys ``write_cxxrtl``,
``g++ -O2``) and cached (RTLIL, cache look-up, loading the library), and simulated clock cycles
per second of wall time of the run itself in both simulators (the testbench, its Python work per
update included; start-up excluded: engine runs are timed as the difference between N updates
and 1, the top's as the whole ``replay_top``, the cached model's loading included).  ``--long``: the 100,000-update paper-2r engine run and the
10,000-update UR5 run on CXXRTL against the bit-exact model (recording included in the time
printed separately).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import numpy as np  # noqa: E402

from cocotb_support import (SIM_CLOCK_HZ, count_mismatches, engine_steps, engine_stimulus,  # noqa: E402
                            flag_plan, model_outputs, observer_program, outputs_as_results, record_run)
from jointguard.hdl.observer_engine import ObserverEngine  # noqa: E402
from jointguard.host_tools import cxxrtl, top_sim  # noqa: E402
from jointguard.host_tools.control_sim import (EngineWithControl, model_engine_and_control,  # noqa: E402
                                               simulate_engine_and_control)
from jointguard.host_tools.recording import record_closed_loop  # noqa: E402
from jointguard.host_tools.engine_sim import simulate_engine  # noqa: E402
from jointguard.host_tools.fpga import build_fpga  # noqa: E402
from jointguard.host_tools.hdl_loop import SequencedUpdatePath  # noqa: E402
from jointguard.host_tools.top_sim import replay_top  # noqa: E402
from jointguard.sim.closed_loop import SimulationSettings  # noqa: E402
from jointguard.sim.robot import load_robot  # noqa: E402

RUN_TICKS = 3000
ENGINE_START = 1900          # around the collision of the 3 s random-hit run (2.0 s)


def _compile_times(component_factory, label: str, harness: str = "") -> None:
    """Cold: the first build in the benchmark's (empty) cache; cached: a simulator of the same
    design made again (RTLIL, look-up, loading).  Leaves the model in the cache for the runs."""
    start = time.perf_counter()
    cold = cxxrtl.build_model(component_factory(), harness=harness)
    cold_s = time.perf_counter() - start
    start = time.perf_counter()
    sim = cxxrtl.CxxrtlSimulator(component_factory(), harness=harness)
    cached_s = time.perf_counter() - start
    sim.close()
    state = "compile cold" if not cold.cached else "(already cached)"
    print(f"  {label}: {state} {cold_s:5.1f} s (RTLIL {cold.rtlil_s:.2f} s, Yosys + g++ {cold.build_s:.1f} s); "
          f"cached start-up {cached_s:.2f} s (hit: {sim.model.cached})")


def _line(label: str, cycles: int, wall: float, extra: str = "") -> float:
    rate = cycles / wall
    print(f"  {label:<10s} {cycles:>10d} cycles in {wall:7.2f} s: {rate:>10.0f} cycles/s {extra}")
    return rate


def _marginal(run, updates: int) -> tuple[float, object]:
    """Wall time of ``run(updates)`` minus that of ``run(1)``: the simulation of ``updates - 1``
    updates without the start-up (elaboration, RTLIL and cache look-up, the simulator's set-up)."""
    start = time.perf_counter()
    run(1)
    one = time.perf_counter() - start
    start = time.perf_counter()
    result = run(updates)
    return time.perf_counter() - start - one, result


def _engine(robot_name: str, amaranth_updates: int, cxxrtl_updates: int, recording=None) -> None:
    robot = load_robot(robot_name)
    program = observer_program(robot)
    print(f"engine, {robot.name}: {program.cycles_per_update()} cycles per update")
    _compile_times(lambda: ObserverEngine.from_program(program), "CXXRTL model")
    recording = recording or record_run(robot, RUN_TICKS)
    updates = max(amaranth_updates, cxxrtl_updates)
    window = slice(ENGINE_START, ENGINE_START + updates)
    strobes = flag_plan(program, recording.current[window], recording.position[window],
                        recording.velocity[window], min(60, updates // 2))
    stimulus = engine_stimulus(recording, updates, start=ENGINE_START, strobes=strobes)
    steps = engine_steps(stimulus)
    want = model_outputs(program, recording.current[window], recording.position[window],
                         recording.velocity[window], strobes)
    rates = {}
    for simulator, count in (("amaranth", amaranth_updates), ("cxxrtl", cxxrtl_updates)):
        wall, (got, info) = _marginal(lambda k: simulate_engine(program, steps[:k], simulator=simulator), count)
        mismatches = count_mismatches(outputs_as_results(got), {k: v[:count] for k, v in want.items()})
        # per update: the update strobe's clock, the engine's cycles, the writes' and clear's clocks
        cycles = sum(1 + c + len(s.writes) + int(s.clear) for c, s in zip(info["cycles"][1:], steps[1:]))
        rates[simulator] = _line(simulator, cycles, wall, f"({count} updates, {mismatches} mismatches)")
    print(f"  CXXRTL / Amaranth: {rates['cxxrtl'] / rates['amaranth']:.0f}x")


def _control(amaranth_updates: int, cxxrtl_updates: int) -> None:
    settings = SimulationSettings.for_robot(load_robot("paper-2r"), scenario="paper-sheet", observer="fixed",
                                            reaction="zero-g")
    rec = record_closed_loop(settings, reset_after_s=1.0, return_after_s=0.5)
    print(f"engine + control, paper-2r paper-sheet ({rec.updates} updates recorded)")
    _compile_times(lambda: EngineWithControl(rec.program, rec.config), "CXXRTL model")
    rates = {}
    for simulator, updates in (("amaranth", amaranth_updates), ("cxxrtl", cxxrtl_updates)):
        def run(k):
            return simulate_engine_and_control(rec.program, rec.config, list(rec.steps(0, k)),
                                               hold_counts=rec.hold_counts, simulator=simulator)
        _, (_, first) = _marginal(run, 1)
        wall, (outputs, info) = _marginal(run, updates)
        steps = list(rec.steps(0, updates))
        expected = model_engine_and_control(rec.program, rec.config, steps, hold_counts=rec.hold_counts)
        got = [o.current_codes for o in outputs]
        mismatches = sum(g != tuple(w) for g, w in zip(got, expected)) + abs(len(got) - len(expected))
        same_as_loop = np.array_equal(np.array(got), rec.command[:updates])
        rates[simulator] = _line(simulator, info["sim_cycles"] - first["sim_cycles"], wall,
                                 f"({updates} updates, {mismatches} command mismatches, loop's commands: "
                                 f"{same_as_loop})")
    print(f"  CXXRTL / Amaranth: {rates['cxxrtl'] / rates['amaranth']:.0f}x")
    # the closed loop's driver: the same port protocol as port sequences, one call per update
    steps = list(rec.steps(0, cxxrtl_updates))
    expected = model_engine_and_control(rec.program, rec.config, steps, hold_counts=rec.hold_counts)
    sim = cxxrtl.CxxrtlSimulator(EngineWithControl(rec.program, rec.config))
    path = SequencedUpdatePath(sim, rec.program, hold_counts=rec.hold_counts)
    before = sim.cycles
    start = time.perf_counter()
    got = [path.step(step).current_codes for step in steps]
    wall = time.perf_counter() - start
    mismatches = sum(g != tuple(w) for g, w in zip(got, expected)) + abs(len(got) - len(expected))
    rate = _line("sequences", sim.cycles - before, wall, f"({cxxrtl_updates} updates, {mismatches} command "
                                                          "mismatches; host_tools.hdl_loop's driver)")
    print(f"  sequences / CXXRTL testbench: {rate / rates['cxxrtl']:.1f}x")


def _top(amaranth_updates: int, cxxrtl_updates: int, compiled_updates: int, recording) -> None:
    robot = recording.robot
    program = observer_program(robot)
    clock = SIM_CLOCK_HZ[robot.name]
    print(f"whole top, {robot.name} at {clock / 1e6:g} MHz with device models (Python processes; on CXXRTL "
          "also compiled into the model)")
    design = build_fpga(robot, clock_hz=clock, program=program)
    _compile_times(design.top, "CXXRTL model with the compiled devices", harness=top_sim._DEVICES_CXX)
    start, clear_at = 1770, min(15, max(amaranth_updates, cxxrtl_updates) // 2)
    rmap = design.register_map
    requests = {clear_at: [(rmap["clear_flags"].address, 1), (rmap["reaction_reset"].address, 1)]}
    rates = {}
    runs = (("amaranth", "python", amaranth_updates), ("cxxrtl", "python", cxxrtl_updates),
            ("cxxrtl", "compiled", compiled_updates))
    for simulator, devices, count in runs:
        top = design.top()
        began = time.perf_counter()
        replay = replay_top(top, robot, recording, start=start, updates=count, requests=requests, simulator=simulator,
                            devices=devices)
        wall = time.perf_counter() - began
        label = simulator if simulator == "amaranth" else f"{simulator}/{devices[:4]}"
        rates[label] = _line(label, replay.cycles, wall, f"({count} updates, {replay.mismatches} "
                                                         "mismatches against the bit-exact top)")
    print(f"  CXXRTL / Amaranth: {rates['cxxrtl/pyth'] / rates['amaranth']:.0f}x (Python devices), "
          f"{rates['cxxrtl/comp'] / rates['amaranth']:.0f}x (compiled devices)")


def _long(robot_name: str, updates: int) -> None:
    robot = load_robot(robot_name)
    program = observer_program(robot)
    start = time.perf_counter()
    recording = record_run(robot, updates)
    record_s = time.perf_counter() - start
    strobes = flag_plan(program, recording.current, recording.position, recording.velocity, 200)
    stimulus = engine_stimulus(recording, updates, strobes=strobes)
    steps = engine_steps(stimulus)
    cxxrtl.build_model(ObserverEngine.from_program(program))
    start = time.perf_counter()
    got, info = simulate_engine(program, steps, simulator="cxxrtl")
    wall = time.perf_counter() - start
    start = time.perf_counter()
    want = model_outputs(program, recording.current, recording.position, recording.velocity, strobes)
    model_s = time.perf_counter() - start
    mismatches = count_mismatches(outputs_as_results(got), want)
    cycles = sum(1 + c + len(s.writes) + int(s.clear) for c, s in zip(info["cycles"], steps))
    print(f"long run, {robot.name} engine on CXXRTL: {updates} updates, {mismatches} mismatches, {cycles} cycles "
          f"in {wall:.1f} s ({cycles / wall:.0f} cycles/s); recording {record_s:.1f} s, bit-exact model "
          f"{model_s:.1f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer updates (a smoke run)")
    parser.add_argument("--long", action="store_true", help="also the 100,000-update paper-2r and the "
                                                           "10,000-update UR5 engine runs")
    parser.add_argument("--cache-dir", help="the compiled-model cache (default: a new temporary directory, so "
                                            "that the compile times are those of a cold cache)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-cxxrtl-") as scratch:
        os.environ[cxxrtl.CACHE_ENV] = args.cache_dir or scratch
        _run(args)


def _run(args) -> None:
    try:
        print(f"C++ compiler: {cxxrtl.find_compiler()}; CXXRTL cache: {cxxrtl.default_cache_dir()}")
    except cxxrtl.CompilerNotFound as error:
        sys.exit(f"cxxrtl: {error}")
    scale = 0.2 if args.quick else 1.0
    paper = record_run(load_robot("paper-2r"), RUN_TICKS)
    _engine("paper-2r", int(50 * scale) or 2, int(1000 * scale), paper)
    _engine("ur5", 4, int(200 * scale))
    _control(int(30 * scale) or 2, int(1000 * scale))
    _top(4, max(20, int(40 * scale)), max(100, int(1000 * scale)), paper)
    if args.long:
        _long("paper-2r", 100_000)
        _long("ur5", 10_000)


if __name__ == "__main__":
    main()
