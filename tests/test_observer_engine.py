"""Tests of hdl/observer_engine.py against the bit-exact model (host_tools/bitexact.py): zero
mismatches over random input streams with register writes and control strobes, the stop latency,
refused register writes, and the cycle budget."""

import numpy as np
import pytest
from amaranth.sim import Simulator

from jointguard.hdl.observer_engine import ObserverEngine
from jointguard.host_tools.bitexact import REG_BAD_ADDRESS, REG_OUT_OF_RANGE, BitExactObserver
from jointguard.host_tools.compiler import compile_observer
from jointguard.host_tools.engine_sim import EngineStep, simulate_engine
from jointguard.hdl.qformat import CURRENT_A
from jointguard.sim.robot import example_robot_data_dir, load_robot, robot_from_urdf
from configs import config_for

PERIOD = 1e-3


def random_steps(program, count, seed, *, writes=True):
    rng = np.random.default_rng(seed)
    n = program.n_dof
    steps = []
    for k in range(count):
        w = []
        if writes and k % 17 == 5:
            spec = program.params[int(rng.integers(len(program.params)))]
            choice = rng.integers(4)
            code = [int(rng.integers(spec.min_code, spec.max_code + 1)), spec.max_code + 1, -1,
                    spec.init_code][choice]
            w.append((spec.address, code))
        if writes and k % 41 == 7:
            w.append((len(program.params) + 1, 0))             # unknown address: refused
        velocity = rng.integers(-2 ** 21, 2 ** 21, n)
        velocity[rng.random(n) < 0.25] = 0                  # at rest: the friction's stick branch
        steps.append(EngineStep(
            tuple(int(x) for x in rng.integers(-4000, 4000, n)),
            tuple(int(x) for x in rng.integers(-2 ** 31, 2 ** 31, n)),
            tuple(int(x) for x in velocity),
            writes=tuple(w), clear=(k % 53 == 20), restart=(k % 97 == 50)))
    return steps


def model_outputs(program, steps):
    model = BitExactObserver(program)
    out = []
    for s in steps:
        if s.clear:
            model.clear()
        for address, code in s.writes:
            model.write_register(address, code)
        if s.restart:
            model.restart()
        out.append((model.update(s.current_codes, s.position_counts, s.velocity_codes), model.reg_error,
                    model.reg_status))
    return out


def compare(program, steps):
    hdl, info = simulate_engine(program, steps)
    expected = model_outputs(program, steps)
    mismatches = 0
    for got, (want, _, _) in zip(hdl, expected):
        if (got.residual_codes, got.contact, got.collision, got.torque_enable) != \
                (want.residual_codes, want.contact, want.collision, want.torque_enable):
            mismatches += 1
    assert all(c == program.cycles_per_update() for c in info["cycles"])
    return mismatches, info


@pytest.mark.parametrize("integration,kind,rest,count", [("exact", "paper", "model", 100),
                                                       ("euler", "stribeck", "stiction", 100),
                                                       ("exact", "stribeck", "stiction", 50),
                                                       ("exact", "sigmoid", "model", 60)])
def test_paper_2r_matches_bit_exact(integration, kind, rest, count):
    program = compile_observer(load_robot("paper-2r"), config_for(load_robot("paper-2r"), PERIOD, integration=integration, friction_kind=kind, rest_friction=rest, contact_threshold_nm=5.0, collision_threshold_nm=40.0))
    mismatches, info = compare(program, random_steps(program, count, seed=1))
    assert mismatches == 0
    assert info["cycles"][0] <= 2500           # >= 20 kHz at 50 MHz


def test_motion_thresholds_match_bit_exact():
    """Thresholds that follow the motion (c0 + c1·|q̇| + c2·|τ_m| computed by the program) with the
    sigmoid friction: the engine equals the bit-exact model, and the slopes change the flags."""
    robot = load_robot("paper-2r")
    base = config_for(robot, PERIOD, friction_kind="sigmoid", contact_threshold_nm=0.3, collision_threshold_nm=0.6)
    config = base.with_motion_thresholds([[0.3, 1.0, 0.03], [0.3, 1.0, 0.03]], [[0.6, 2.0, 0.06], [0.6, 2.0, 0.06]])
    program = compile_observer(robot, config)
    steps = random_steps(program, 60, seed=5)
    mismatches, info = compare(program, steps)
    assert mismatches == 0
    moving = [out.collision for out, _, _ in model_outputs(program, steps)]
    fixed = [out.collision for out, _, _ in model_outputs(compile_observer(robot, base), steps)]
    assert moving != fixed
    print(f"paper-2r sigmoid + motion thresholds: {info['cycles'][0]} cycles per update")


def test_ur5_matches_bit_exact():
    program = compile_observer(load_robot("ur5"), config_for(load_robot("ur5"), PERIOD, friction_kind="stribeck", rest_friction="stiction", contact_threshold_nm=20.0, collision_threshold_nm=200.0))
    mismatches, info = compare(program, random_steps(program, 6, seed=2))
    assert mismatches == 0
    assert info["cycles"][0] <= 5000           # >= 10 kHz at 50 MHz


def test_unseen_urdf_arm_panda():
    """A URDF arm never used in development compiles and matches with no code change."""
    robot = robot_from_urdf(example_robot_data_dir() / "panda_description/urdf/panda.urdf")
    program = compile_observer(robot, config_for(robot, PERIOD, integration="euler"))
    mismatches, _ = compare(program, random_steps(program, 3, seed=3, writes=False))
    assert mismatches == 0


def test_register_write_refused_and_state_unchanged():
    program = compile_observer(load_robot("paper-2r"), config_for(load_robot("paper-2r"), PERIOD))
    spec = program.param("collision_threshold_nm", 1)
    steps = [EngineStep((100, -50), (1000, 2000), (300, -300), writes=((spec.address, spec.max_code + 1),)),
             EngineStep((100, -50), (1000, 2000), (300, -300)),
             EngineStep((100, -50), (1000, 2000), (300, -300), writes=((len(program.params) + 3, 0),)),
             EngineStep((100, -50), (1000, 2000), (300, -300), clear=True)]
    hdl, info = simulate_engine(program, steps)
    assert info["reg_status"][0] == (1, REG_OUT_OF_RANGE)
    assert info["reg_status"][2] == (1, REG_BAD_ADDRESS)
    assert info["reg_status"][3] == (0, 0)                   # clear releases the error
    reference = BitExactObserver(program)                    # never written: state unchanged
    for step, got in zip(steps, hdl):
        assert got.residual_codes == reference.update(step.current_codes, step.position_counts,
                                                      step.velocity_codes).residual_codes


@pytest.mark.parametrize("kind,rest", [("paper", "model"), ("stribeck", "stiction"), ("sigmoid", "model")])
def test_stop_two_cycles_after_the_crossing(kind, rest):
    """torque_enable falls 2 cycles (40 ns at 50 MHz) after the residual that crosses the collision
    threshold is written, with no CPU in the path (the requirement is 100 cycles, 2 µs)."""
    program = compile_observer(load_robot("paper-2r"), config_for(load_robot("paper-2r"), PERIOD, friction_kind=kind, rest_friction=rest, contact_threshold_nm=0.5, collision_threshold_nm=1.0))
    dut = ObserverEngine(program)
    threshold = program.param("collision_threshold_nm", 1)
    limit = threshold.fmt.to_float(threshold.init_code)
    events = {}

    async def bench(ctx):
        cycle = 0
        # at rest, then a motor current step on joint 2 (7.2 N·m, above the break-away torque):
        # the residual of joint 2 grows past 1 N·m
        for k in range(40):
            current = (0, CURRENT_A.to_int(0.0)) if k < 2 else (0, CURRENT_A.to_int(2.0))
            for i in range(2):
                ctx.set(dut.current[i], current[i])
                ctx.set(dut.position[i], 0)
                ctx.set(dut.velocity[i], 0)
            ctx.set(dut.update, 1)
            await ctx.tick()
            cycle += 1
            ctx.set(dut.update, 0)
            while not ctx.get(dut.done):
                residual = ctx.get(dut.residual[1]) * program.residual_format.lsb
                if abs(residual) > limit and "crossed" not in events:
                    events["crossed"] = cycle
                if not ctx.get(dut.torque_enable) and "stop" not in events:
                    events["stop"] = cycle
                await ctx.tick()
                cycle += 1
            if "stop" in events:
                break

    sim = Simulator(dut)
    sim.add_clock(1e-6)
    sim.add_testbench(bench)
    sim.run()
    assert "crossed" in events and "stop" in events
    latency = events["stop"] - events["crossed"]
    print(f"stop latency {latency} cycles")
    # the documented latency (hdl.observer_engine: the CMP's operand and execute cycles)
    assert latency == 2


@pytest.mark.slow
@pytest.mark.parametrize("name, contact_nm, collision_nm, updates, seed",
                         [("paper-2r", 5.0, 40.0, 100_000, 10), ("ur5", 20.0, 200.0, 10_000, 11)])
def test_long_run(name, contact_nm, collision_nm, updates, seed):
    """Random inputs through the engine in the Amaranth simulator: 0 mismatches."""
    program = compile_observer(load_robot(name), config_for(load_robot(name), PERIOD, integration="euler", contact_threshold_nm=contact_nm, collision_threshold_nm=collision_nm))
    mismatches, _ = compare(program, random_steps(program, updates, seed=seed))
    assert mismatches == 0


@pytest.mark.slow
def test_long_run_sigmoid_and_motion_thresholds():
    """The sigmoid friction with thresholds that follow the motion, 3,000 random updates with
    register writes and strobes: 0 mismatches."""
    robot = load_robot("paper-2r")
    config = config_for(robot, PERIOD, friction_kind="sigmoid", contact_threshold_nm=0.3, collision_threshold_nm=0.6)
    config = config.with_motion_thresholds([[0.3, 1.0, 0.03], [0.3, 1.0, 0.03]], [[0.6, 2.0, 0.06], [0.6, 2.0, 0.06]])
    program = compile_observer(robot, config)
    mismatches, _ = compare(program, random_steps(program, 3000, seed=21))
    assert mismatches == 0


@pytest.mark.parametrize("name,count", [("paper-2r", 30), ("ur5", 4)])
def test_gravity_outputs_match_bit_exact(name, count):
    """The engine's ``gravity`` outputs equal the bit-exact model's at ``done``."""
    program = compile_observer(load_robot(name), config_for(load_robot(name), PERIOD, friction_kind="stribeck", rest_friction="stiction"))
    steps = random_steps(program, count, seed=4, writes=False)
    dut = ObserverEngine(program)
    n = program.n_dof
    got = []

    async def bench(ctx):
        for s in steps:
            for k in range(n):
                ctx.set(dut.current[k], s.current_codes[k])
                ctx.set(dut.position[k], s.position_counts[k])
                ctx.set(dut.velocity[k], s.velocity_codes[k])
            ctx.set(dut.update, 1)
            await ctx.tick()
            ctx.set(dut.update, 0)
            await ctx.tick().until(dut.done)
            got.append(tuple(ctx.get(dut.gravity[k]) for k in range(n)))

    sim = Simulator(dut)
    sim.add_clock(1e-6)
    sim.add_testbench(bench)
    sim.run()
    want = [out.gravity_codes for out, _, _ in model_outputs(program, steps)]
    assert got == want
    assert any(any(g) for g in got)
