"""HDL (observer engine + joint control) against the bit-exact models on recorded closed-loop runs.

A closed-loop run with the bit-exact FPGA controller (``host_tools.control_sim.record_closed_loop``:
``host_tools.runs`` with the FPGA controller) is replayed through the gateware, engine and
controller together (``host_tools.control_sim.EngineWithControl``), and the current commands are
compared update by update with the model's: in the Amaranth simulator
(``simulate_engine_and_control``) and, for the long runs, on the Verilog Amaranth emits under
Icarus (``tests/cocotb_control.py``, run through ``tests/cocotb_support.run_cocotb``).  The
recorded runs collide (paper-sheet), react (zero-g), are released (reaction reset) and track a
segment back to the start pose.  Build artefacts go to pytest's ``tmp_path``.
"""

import time
from dataclasses import replace

import numpy as np
import pytest

from cocotb_support import icarus_available, run_cocotb
from jointguard.host_tools.export import module_name, write_verilog
from jointguard.hdl.joint_control import REACTION_NONE, REACTION_ZERO_G
from jointguard.host_tools.control_sim import EngineWithControl, model_engine_and_control, simulate_engine_and_control
from jointguard.host_tools.recording import record_closed_loop
from jointguard.sim.closed_loop import SimulationSettings
from jointguard.sim.robot import load_robot

needs_icarus = pytest.mark.skipif(not icarus_available(),
                                  reason="Icarus Verilog not found (iverilog, vvp): apt-get install iverilog")

#: Engine-only runs are clocked at the target's 50 MHz (the period only scales the time axis).
CLOCK_PERIOD_PS = 20_000


def record(robot_name: str, duration_s: float | None = None):
    """paper-sheet with zero-g, released 1 s after the reaction, back to the start 0.5 s later."""
    settings = SimulationSettings.for_robot(load_robot(robot_name), scenario="paper-sheet", observer="fixed",
                                            reaction="zero-g", duration_s=duration_s)
    return record_closed_loop(settings, reset_after_s=1.0, return_after_s=0.5)


@pytest.fixture(scope="module")
def paper_2r():
    return record("paper-2r")


def control_stimulus(steps, hold_counts) -> dict:
    """The ``.npz`` contents ``tests/cocotb_control.py`` replays, from ``ControlStep`` s (the
    engine restarted at the first only) and the controller's start pose."""
    steps = list(steps)
    assert steps[0].restart and not any(s.restart for s in steps[1:])
    assert not any(s.writes or s.control_writes for s in steps)
    segments = np.array([(k, *seg) for k, s in enumerate(steps) for seg in s.segments], dtype=np.int64).reshape(-1, 4)

    def column(name, fallback):
        return np.array([getattr(s, name) if getattr(s, name) is not None else getattr(s, fallback) for s in steps],
                        dtype=np.int64)
    return {"current": column("current_codes", "current_codes"), "position": column("position_counts", "position_counts"),
            "velocity": column("velocity_codes", "velocity_codes"),
            "control_position": column("control_position", "position_counts"),
            "control_velocity": column("control_velocity", "velocity_codes"),
            "seg_update": segments[:, 0], "seg_joint": segments[:, 1], "seg_target": segments[:, 2],
            "seg_duration": segments[:, 3],
            "reset_before": np.array([k for k, s in enumerate(steps) if s.reaction_reset], dtype=np.int64),
            "clear_before": np.array([k for k, s in enumerate(steps) if s.clear], dtype=np.int64),
            "hold_counts": np.array(hold_counts, dtype=np.int64), "clock_period_ps": np.int64(CLOCK_PERIOD_PS)}


def collision_window(recording, before: int = 150, after: int = 150, settle: int = 60):
    """Steps of a window around the collision that the HDL can start on: the engine restarts at
    its first update (p_prev = 0: the first residuals may latch flags), the controller starts
    holding the position measured there; after ``settle`` updates (the start-up residual has
    decayed below the thresholds) the flags are cleared and the reaction reset, and the next update re-offers the running segments for their remaining
    updates.  The expected commands are the bit-exact models' on the same steps."""
    entered = int(np.argmax(recording.reaction != REACTION_NONE))
    k0 = entered - before
    steps = list(recording.steps(k0, entered + after))
    steps = [replace(s, segments=()) for s in steps]
    steps[settle] = replace(steps[settle], clear=True, reaction_reset=True)
    offered = tuple((j, target, k + n - (k0 + settle + 1)) for k, j, target, n in recording.segments
                    if k < k0 < k + n - settle - 2)
    steps[settle + 1] = replace(steps[settle + 1], segments=offered)
    return steps, tuple(recording.position[k0]), offered


def write_top(recording, build_dir):
    name = module_name("control", recording.program.robot_name)
    top = EngineWithControl(recording.program, recording.config)
    return write_verilog(top, build_dir / f"{name}.v", name), name


def icarus_replay(recording, tmp_path, steps, hold_counts, expected) -> dict:
    path, top = write_top(recording, tmp_path)
    results, wall = run_cocotb(path, top, "cocotb_control", control_stimulus(steps, hold_counts), tmp_path / "run")
    expected = np.asarray(expected, dtype=np.int64)
    got = results["command"]
    mismatches = int(np.count_nonzero(np.any(got != expected[:len(got)], axis=1))) + len(expected) - len(got)
    print(f"{recording.program.robot_name} engine + control on Icarus: {len(got)} updates, "
          f"{mismatches} command mismatches, {int(results['sim_cycles'])} cycles in {float(results['wall_s']):.1f} s "
          f"({results['sim_cycles'] / results['wall_s']:.0f} cycles/s; {wall:.1f} s with build and start-up)")
    assert len(got) == len(expected)
    assert mismatches == 0
    return results


def whole_run(recording, tmp_path):
    """The whole recorded run from its first update: the HDL's commands equal the loop's."""
    assert model_engine_and_control(recording.program, recording.config, recording.steps(),
                                    hold_counts=recording.hold_counts) == [tuple(c) for c in recording.command.tolist()]
    results = icarus_replay(recording, tmp_path, recording.steps(), recording.hold_counts, recording.command)
    assert np.array_equal(results["reaction"], recording.reaction)
    assert results["status"].tolist() == recording.statuses
    return results


def test_recording_exercises_the_reaction(paper_2r):
    """The recorded run collides, reacts at once (zero-g), is released and tracks again."""
    rec = paper_2r
    assert rec.summary["detected"] and rec.summary["controller"] == "fpga"
    entered = int(np.argmax(rec.reaction != REACTION_NONE))
    assert rec.reaction[entered] == REACTION_ZERO_G and rec.reaction_resets and rec.reaction_resets[0] > entered
    assert rec.reaction[rec.reaction_resets[0]] == REACTION_NONE and rec.reaction[-1] == REACTION_NONE
    assert rec.statuses == [0] * len(rec.segments) and len(rec.segments) == 4
    # the controller saw the engine's own sample
    assert np.array_equal(rec.control_position, rec.position) and np.array_equal(rec.control_velocity, rec.velocity)


def test_amaranth_start_of_the_run(paper_2r):
    """The Amaranth simulation of engine + control from the start pose: the loop's commands."""
    rec = paper_2r
    updates = 30
    start = time.perf_counter()
    outputs, info = simulate_engine_and_control(rec.program, rec.config, rec.steps(0, updates),
                                                hold_counts=rec.hold_counts)
    wall = time.perf_counter() - start
    print(f"Amaranth: {updates} updates, {info['sim_cycles']} cycles in {wall:.1f} s "
          f"({info['sim_cycles'] / wall:.0f} cycles/s)")
    got = np.array([o.current_codes for o in outputs])
    assert np.array_equal(got, rec.command[:updates])
    assert all(c == rec.program.cycles_per_update() for c in info["cycles"])
    assert max(info["control_cycles"]) <= rec.config.cycles_bound      # what the top's fit check assumes
    print(f"control: {min(info['control_cycles'])}..{max(info['control_cycles'])} cycles per update "
          f"(bound {rec.config.cycles_bound})")


def test_closed_loop_with_the_hdl_controller():
    """``host_tools.hdl_loop``: the HDL's commands drive the plant; over the first updates they
    are the bit-exact loop's (which runs the same plant and sensors)."""
    from jointguard.host_tools.hdl_loop import HdlLoopObserver
    from jointguard.host_tools.runs import fixed_point_observer, fpga_controller
    from jointguard.sim.closed_loop import ClosedLoop

    settings = SimulationSettings.for_robot(load_robot("paper-2r"), scenario="paper-sheet", observer="fixed",
                                            reaction="zero-g", duration_s=0.02)
    loop = ClosedLoop(settings)
    observer = HdlLoopObserver(fixed_point_observer(loop))
    loop.set_controller(*fpga_controller(loop, observer))
    controller = loop.controller
    observer.run(loop)
    assert loop.done and loop.result().summary["controller"] == "fpga"
    assert np.array_equal(np.array(controller.hdl_commands), record_closed_loop(settings).command)


@needs_icarus
def test_icarus_around_the_collision(paper_2r, tmp_path):
    """Icarus, 180 updates around the collision (restart, release, the segment re-offered,
    contact, collision, zero-g): the bit-exact models' commands on the same steps."""
    steps, hold, offered = collision_window(paper_2r, after=30)
    expected = model_engine_and_control(paper_2r.program, paper_2r.config, steps, hold_counts=hold)
    results = icarus_replay(paper_2r, tmp_path, steps, hold, expected)
    assert len(offered) == 2 and results["status"].tolist() == [0, 0]
    reaction = results["reaction"]
    # tracking after the release, then the sheet: the reaction enters at the collision
    assert reaction[61] == REACTION_NONE and reaction[-1] == REACTION_ZERO_G
    assert results["torque_enable"][61] == 1 and results["torque_enable"][-1] == 0
    entered = int(np.argmax(reaction[61:] != REACTION_NONE)) + 61
    assert 140 <= entered <= 160


@pytest.mark.slow
@needs_icarus
def test_icarus_whole_run_paper_2r(paper_2r, tmp_path):
    """Icarus over the whole 4.5 s run: collision, reaction, release, return to the start pose."""
    whole_run(paper_2r, tmp_path)


@pytest.mark.slow
@needs_icarus
def test_icarus_long_paper_2r(tmp_path):
    """50,000 updates (50 s) of the 2R arm: 0 command mismatches."""
    rec = record("paper-2r", duration_s=50.0)
    assert rec.updates >= 50_000
    whole_run(rec, tmp_path)


@pytest.mark.slow
@needs_icarus
def test_icarus_ur5(tmp_path):
    """The UR5 (6 DOF) paper-sheet run: 0 command mismatches."""
    rec = record("ur5")
    assert rec.summary["detected"] and rec.reaction_resets
    whole_run(rec, tmp_path)
