"""Independent verification of the emitted Verilog: cocotb 2 testbenches on Icarus Verilog.

The Verilog that ``host_tools/export.py`` writes (the observer engine alone, and the whole FPGA
top: front end → engine → joint control → register bus) is simulated by Icarus under cocotb
(``cocotb_tools.runner``), on recorded closed-loop runs, and compared update by update with the
bit-exact models: the engine's residuals, latched contact/collision flags and torque enable with
``host_tools.bitexact``; the top's current commands, flags, reaction, drive enable and residuals
with ``host_tools.bitexact_top`` fed with the samples the Verilog's front end produced.  The top
runs with cocotb device models of the AD7476 ADCs and of the encoders, the host homing it over
the register bus.  (``tests/test_top.py`` runs the top on Icarus against its Amaranth
simulation.)  The HDL-side modules are ``tests/cocotb_engine.py`` and ``tests/cocotb_top.py``;
the host side is ``tests/cocotb_support.py``.  Build artefacts go to pytest's ``tmp_path``.
"""

import numpy as np
import pytest

from cocotb_support import (SIM_CLOCK_HZ, count_mismatches, engine_stimulus, flag_plan, homing_requests,
                            icarus_available, icarus_top, model_outputs, observer_program, record_run, run_cocotb,
                            write_engine)
from jointguard.host_tools.fpga import build_fpga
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


def _check_top(robot, program, recording, tmp_path, *, start: int, updates: int, clear_at: int) -> dict:
    """The whole top's Verilog (``build_fpga``: front end → engine → joint control → register
    bus) on ``updates`` updates of the recording from ``start``, with AD7476 and encoder models:
    the host homes the encoders, resets the reaction, and after update ``clear_at`` clears the
    flags (the observer starts afresh in motion: its start-up residual latches them)."""
    clock = SIM_CLOCK_HZ[robot.name]
    top = build_fpga(robot, clock_hz=clock, program=program).top()
    rmap = top.register_map
    requests = {-1: homing_requests(top, robot, recording, start),
                clear_at: [(rmap["clear_flags"].address, 1), (rmap["reaction_reset"].address, 1)]}
    got = icarus_top(top, robot, recording, start=start, updates=updates, requests=requests, work_dir=tmp_path)
    assert len(got["current_command"]) == updates
    print(f"{robot.name} top at {clock / 1e6:g} MHz: {updates} updates, {got['mismatches']} mismatches against the "
          f"bit-exact top fed with the front end's samples, {got['encoder_edges']} encoder edges, "
          f"{int(got['frames'])} ADC frames, {_speed(got)}")
    assert got["mismatches"] == 0
    assert got["req_status"].tolist() == got["model_status"]
    window = slice(start, start + updates)
    # the sensor path: every update's current is the front end's correction of the recorded code
    assert np.array_equal(got["engine_current"], recording.current[window])
    # the encoders, homed: the recording's absolute counts within a few (the front end captures
    # the position at its sampling instant, before the tick at which the recording counts), and
    # its motion within a count or two
    assert np.all(np.abs(got["engine_position"] - recording.position[window]) <= 4)
    moved, recorded = got["engine_position"] - got["engine_position"][0], recording.position[window] - recording.position[start]
    assert np.all(np.abs(moved - recorded) <= 2) and np.count_nonzero(moved[-1]) >= 1
    assert np.any(got["engine_velocity"] != 0)
    # R conversions per update, none lost (the next period's may have started by the end)
    assert int(got["frames"]) // updates == top.frontend.schedule.oversampling
    return got


def test_engine_paper_2r(paper_2r, tmp_path):
    """The engine's Verilog on 180 updates of the 2R run around its collision (the flags cleared
    at 60, the collision's stop at 146): 0 mismatches."""
    robot, program, recording = paper_2r
    results = _check_engine(program, recording, tmp_path, start=1900, updates=180, clear_at=60)
    assert results["torque_enable"][60] == 1 and results["torque_enable"][-1] == 0


def test_top_paper_2r(paper_2r, tmp_path):
    """The whole top on 12 updates of the 2R run at 2 MHz, with AD7476 and encoder models: equal
    to the bit-exact top on the front end's samples; the flags cleared, drives enabled."""
    robot, program, recording = paper_2r
    got = _check_top(robot, program, recording, tmp_path, start=1770, updates=12, clear_at=3)
    assert all(got["drive_enable"])


@pytest.mark.slow
@pytest.mark.parametrize("name, updates", [("paper-2r", 100_000), ("ur5", 10_000)])
def test_engine_long(tmp_path, name, updates):
    """A long recorded run through the engine's Verilog: 100,000 updates of the 2R arm (100 s,
    collision at 60 s), 10,000 of the UR5 (collision at 6 s)."""
    robot = load_robot(name)
    _check_engine(observer_program(robot), record_run(robot, updates), tmp_path, start=0, updates=updates,
                  clear_at=200)


@pytest.mark.slow
def test_top_ur5(tmp_path):
    """The 6-DOF whole top at 6.25 MHz, 80 updates around the UR5's collision."""
    robot = load_robot("ur5")
    recording = record_run(robot, RUN_TICKS)
    _check_top(robot, observer_program(robot), recording, tmp_path, start=1740, updates=80, clear_at=30)
