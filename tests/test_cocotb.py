"""Independent verification of the emitted Verilog: cocotb 2 testbenches on Icarus Verilog.

The Verilog that ``host_tools/export.py`` writes (the observer engine alone, and the whole pipeline of
front end + engine) is simulated by Icarus under cocotb (``cocotb_tools.runner``), on recorded
closed-loop runs, and compared update by update with the bit-exact model
(``host_tools.bitexact``): residuals, latched contact/collision flags and torque enable.  The
pipeline runs with cocotb device models of the AD7476 ADCs and of the encoders and is also
compared with the Amaranth simulation of the same design on the same stimulus.  The HDL-side
modules are ``tests/cocotb_engine.py`` and ``tests/cocotb_pipeline.py``; the host side is
``tests/cocotb_support.py``.  Build artefacts go to pytest's ``tmp_path``.
"""

import numpy as np
import pytest

from cocotb_support import (SIM_CLOCK_HZ, count_mismatches, engine_stimulus, flag_plan, icarus_available,
                            amaranth_pipeline, model_outputs, observer_program, pipeline_stimulus, record_run,
                            run_cocotb, write_engine, write_pipeline)
from jointguard.sim.robot import load_robot

pytestmark = pytest.mark.skipif(not icarus_available(),
                                reason="Icarus Verilog not found (iverilog, vvp): apt-get install iverilog")

#: Length of the recorded runs (ticks at 1 kHz): random-hit reaches its obstacle at 60 %.
RUN_TICKS = 3000


@pytest.fixture(scope="module")
def paper_2r():
    robot = load_robot("paper-2r")
    return robot, observer_program(robot), record_run(robot, RUN_TICKS)


def _speed(results) -> str:
    return f"{int(results['sim_cycles'])} cycles in {float(results['wall_s']):.1f} s " \
           f"({results['sim_cycles'] / results['wall_s']:.0f} cycles/s)"


def _check_engine(program, recording, tmp_path, *, start: int, updates: int, clear_at: int) -> dict:
    window = slice(start, start + updates)
    strobes = flag_plan(program, recording.current[window], recording.position[window],
                        recording.velocity[window], clear_at)
    path, top = write_engine(program, tmp_path)
    results, _ = run_cocotb(path, top, "cocotb_engine",
                            engine_stimulus(recording, updates, start=start, strobes=strobes), tmp_path / "run")
    want = model_outputs(program, recording.current[window], recording.position[window],
                         recording.velocity[window], strobes)
    mismatches = count_mismatches(results, want)
    print(f"{program.robot_name} engine: {len(results['residual'])} updates, {mismatches} mismatches, "
          f"{_speed(results)}")
    assert len(results["residual"]) == updates
    assert mismatches == 0
    assert np.all(results["cycles"] == program.cycles_per_update())
    return results


def _check_pipeline(robot, program, recording, tmp_path, *, start: int, updates: int, clear_at: int,
                    amaranth_updates: int) -> dict:
    clock = SIM_CLOCK_HZ[robot.name]
    window = slice(start, start + updates)
    # the pipeline's counters start at 0 at reset: plan the thresholds on relative positions
    relative = recording.position[window] - recording.position[start - 1]
    strobes = flag_plan(program, recording.current[window], relative, recording.velocity[window], clear_at)
    stimulus = pipeline_stimulus(recording, updates, clock, start=start, strobes=strobes)
    path, top, pipeline = write_pipeline(robot, program, clock, tmp_path)
    got, _ = run_cocotb(path, top, "cocotb_pipeline", stimulus, tmp_path / "run")
    assert len(got["residual"]) == updates
    want = model_outputs(program, got["current"], got["position"], got["velocity"], strobes)
    mismatches = count_mismatches(got, want)
    print(f"{robot.name} pipeline at {clock / 1e6:g} MHz: {updates} updates, {mismatches} mismatches against the "
          f"bit-exact model fed with the engine's inputs, {len(stimulus['event_cycle'])} encoder edges, "
          f"{int(got['frames'])} ADC frames, {_speed(got)}")
    assert mismatches == 0
    # the sensor path: every update's current is the front end's correction of the recorded code
    assert np.array_equal(got["current"], recording.current[window])
    # the encoders: the decoded motion is the recorded one (within a count or two: the front end
    # captures the position at its sampling instant, the recording at the tick)
    moved = got["position"][-1] - got["position"][0]
    assert np.all(np.abs(moved - (recording.position[start + updates - 1] - recording.position[start])) <= 2)
    assert np.count_nonzero(moved) >= 1 and np.any(got["velocity"] != 0)
    # R conversions per update, none lost (the next period's may have started by the end)
    assert int(got["frames"]) // updates == pipeline.frontend.schedule.oversampling
    assert np.all(np.diff(got["done_edge"]) == stimulus["period_cycles"])
    # the flags say something: released at the clear, raised again later
    assert got["torque_enable"][clear_at] == 1 and (got["contact"][clear_at:] != 0).any()
    if amaranth_updates:
        twin, wall, cycles = amaranth_pipeline(robot, program, stimulus, amaranth_updates)
        print(f"{robot.name} pipeline, Amaranth simulator: {amaranth_updates} updates, {cycles} cycles in "
              f"{wall:.1f} s ({cycles / wall:.0f} cycles/s)")
        for key in ("current", "position", "velocity", "residual", "contact", "collision", "torque_enable"):
            assert np.array_equal(twin[key], got[key][:amaranth_updates]), key
    return got


def test_engine_paper_2r(paper_2r, tmp_path):
    """The engine's Verilog on 400 updates of the 2R run around its collision: 0 mismatches."""
    robot, program, recording = paper_2r
    results = _check_engine(program, recording, tmp_path, start=1700, updates=400, clear_at=60)
    assert results["torque_enable"][60] == 1 and results["torque_enable"][-1] == 0


def test_pipeline_paper_2r(paper_2r, tmp_path):
    """Front end + engine on the 2R run at 2 MHz, with AD7476 and encoder models: equal to the
    bit-exact model on the engine's inputs, and to the Amaranth simulation of the same design."""
    robot, program, recording = paper_2r
    _check_pipeline(robot, program, recording, tmp_path, start=1770, updates=80, clear_at=15, amaranth_updates=8)


@pytest.mark.slow
@pytest.mark.parametrize("name, updates", [("paper-2r", 100_000), ("ur5", 10_000)])
def test_engine_long(tmp_path, name, updates):
    """A long recorded run through the engine's Verilog: 100,000 updates of the 2R arm (100 s,
    collision at 60 s), 10,000 of the UR5 (collision at 6 s)."""
    robot = load_robot(name)
    _check_engine(observer_program(robot), record_run(robot, updates), tmp_path, start=0, updates=updates,
                  clear_at=200)


@pytest.mark.slow
def test_pipeline_ur5(tmp_path):
    """The 6-DOF pipeline at 5 MHz around the UR5's collision."""
    robot = load_robot("ur5")
    recording = record_run(robot, RUN_TICKS)
    _check_pipeline(robot, observer_program(robot), recording, tmp_path, start=1740, updates=80, clear_at=30,
                    amaranth_updates=3)
