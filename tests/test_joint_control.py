"""Tests of hdl/joint_control.py against host_tools/bitexact_control.py: zero mismatches over
random inputs (gains, flags, segments, resets), the reaction timing (the first command after the
flag), zero-g and reflex commands, the current clamp and the register refusals."""


import numpy as np
import pytest
from amaranth.sim import Simulator

from jointguard.hdl.joint_control import (REACTION_NAMES, REACTION_NONE, REACTION_REFLEX, REACTION_STOP, REACTION_ZERO_G,
                                          ControlConfig, JointControl)
from jointguard.hdl.qformat import CURRENT_A
from jointguard.host_tools.bitexact_control import BitExactJointControl
from jointguard.host_tools.engine_sim import offer
from jointguard.host_tools.compiler import compile_observer
from jointguard.sim.robot import load_robot
from configs import config_for

UPDATE_HZ = 1000


@pytest.fixture(scope="module")
def setup():
    robot = load_robot("paper-2r")
    program = compile_observer(robot, config_for(robot, 1.0 / UPDATE_HZ))
    config = ControlConfig.from_robot(robot, program, UPDATE_HZ, kp_nm_rad=[150.0, 60.0], kd_nm_s_rad=[8.0, 3.0],
                                      reflex_gain=1.5, contact_reaction="none", collision_reaction="zero-g")
    return robot, program, config


def run_hdl(config, steps):
    """Drive the component with ``steps``: dicts with ``segments`` [(joint, target, N)], ``writes``
    [(address, code)], ``reset``, and the update inputs ``position``, ``velocity``, ``gravity``,
    ``residual``, ``contact``, ``collision``.  Returns per step (commands, segment statuses,
    reaction, setpoints, reg_error)."""
    dut = JointControl(config)
    n = config.n
    results = []

    async def bench(ctx):
        for step in steps:
            statuses = []
            for joint, target, duration in step.get("segments", ()):
                await offer(ctx, dut.segment, {"joint": joint, "target": target, "duration": duration})
                await ctx.tick()
                statuses.append(ctx.get(dut.segment_status))
            for address, code in step.get("writes", ()):
                ctx.set(dut.reg_address, address)
                ctx.set(dut.reg_data, code)
                ctx.set(dut.reg_write, 1)
                await ctx.tick()
                ctx.set(dut.reg_write, 0)
            if step.get("reset"):
                ctx.set(dut.reaction_reset, 1)
                await ctx.tick()
                ctx.set(dut.reaction_reset, 0)
            for j in range(n):
                ctx.set(dut.position[j], step["position"][j])
                ctx.set(dut.velocity[j], step["velocity"][j])
                ctx.set(dut.gravity[j], step["gravity"][j])
                ctx.set(dut.residual[j], step["residual"][j])
            ctx.set(dut.contact, step["contact"])
            ctx.set(dut.collision, step["collision"])
            ctx.set(dut.start, 1)
            await ctx.tick()
            ctx.set(dut.start, 0)
            await ctx.tick().until(dut.done)
            results.append((tuple(ctx.get(dut.current_command[j]) for j in range(n)), tuple(statuses),
                            ctx.get(dut.reaction),
                            tuple(ctx.get(dut.position_setpoint[j]) for j in range(n)),
                            tuple(ctx.get(dut.velocity_setpoint[j]) for j in range(n)),
                            ctx.get(dut.reg_error)))

    sim = Simulator(dut)
    sim.add_clock(1e-6)
    sim.add_testbench(bench)
    sim.run()
    return results


def run_model(config, steps):
    model = BitExactJointControl(config)
    results = []
    for step in steps:
        statuses = tuple(model.push_segment(*s) for s in step.get("segments", ()))
        for address, code in step.get("writes", ()):
            model.write_register(address, code)
        if step.get("reset"):
            model.reaction_reset()
        commands = model.update(step["position"], step["velocity"], step["gravity"], step["residual"],
                                step["contact"], step["collision"])
        traj = model.trajectory
        results.append((tuple(commands), statuses, model.reaction, tuple(traj.position), tuple(traj.velocity),
                        int(model.reg_error)))
    return results


def random_steps(config, program, count, seed):
    rng = np.random.default_rng(seed)
    n = config.n
    steps = []
    contact = collision = 0
    q = [0] * n
    for k in range(count):
        step = {}
        if k % 7 == 1:
            joint = int(rng.integers(0, n + 1))             # n: no such joint
            lim = config.limits[min(joint, n - 1)]
            target = int(rng.integers(lim.position_min - 1000, lim.position_max + 1000))
            step["segments"] = [(joint, target, int(rng.integers(0, 400)))]
        if k % 11 == 3:
            step["segments"] = step.get("segments", []) + [(0, int(rng.integers(-3000, 3000)), int(rng.integers(5, 30)))]
        if k % 13 == 4:
            address = int(rng.integers(0, 3 * n + 3))
            step["writes"] = [(address, int(rng.integers(0, 1 << 32)) if rng.random() < 0.3 else
                               int(rng.integers(0, 4)) if address >= 3 * n else int(rng.integers(0, 1 << 18)))]
        if k % 17 == 9:
            contact |= int(rng.integers(0, 1 << n))
        if k % 29 == 14:
            collision |= int(rng.integers(0, 1 << n))
        if k % 31 == 20:
            step["reset"] = True
            contact = collision = 0
        q = [int(x) + int(d) for x, d in zip(q, rng.integers(-300, 300, n))]
        w = program.word_width
        step.update(position=q, velocity=[int(x) for x in rng.integers(-2 ** 24, 2 ** 24, n)],
                    gravity=[int(x) for x in rng.integers(-2 ** (w - 2), 2 ** (w - 2), n)],
                    residual=[int(x) for x in rng.integers(-2 ** (w - 4), 2 ** (w - 4), n)],
                    contact=contact, collision=collision)
        steps.append(step)
    return steps


def test_hdl_matches_bit_exact_random(setup):
    _, program, config = setup
    steps = random_steps(config, program, 300, seed=1)
    hdl, model = run_hdl(config, steps), run_model(config, steps)
    mismatches = sum(a != b for a, b in zip(hdl, model))
    assert mismatches == 0, next((k, a, b) for k, (a, b) in enumerate(zip(hdl, model)) if a != b)
    reactions = {r[2] for r in model}
    assert {REACTION_NONE, REACTION_ZERO_G} <= reactions or len(reactions) > 1


def quiet_step(config, q, gravity=None, residual=None, contact=0, collision=0, **kw):
    n = config.n
    return dict(position=list(q), velocity=[0] * n, gravity=gravity or [0] * n, residual=residual or [0] * n,
                contact=contact, collision=collision, **kw)


def test_reaction_on_the_first_command_after_the_flag(setup):
    """Zero-g is taken in the update whose inputs first carry the flag; only reset leaves it;
    during the reaction the command is g/(n·Tc) whatever the position error."""
    robot, program, config = setup
    g_code = program.gravity_format.to_int(5.0)
    q = [0, 0]
    steps = [quiet_step(config, q, segments=[(0, 4000, 200)])]
    steps += [quiet_step(config, q, gravity=[g_code, 0]) for _ in range(20)]
    steps += [quiet_step(config, q, gravity=[g_code, 0], collision=0b10)]
    steps += [quiet_step(config, q, gravity=[g_code, 0], collision=0b10) for _ in range(3)]
    steps += [quiet_step(config, q, gravity=[g_code, 0], collision=0b10, segments=[(0, 0, 50)])]
    steps += [quiet_step(config, q, gravity=[g_code, 0], reset=True)]
    steps += [quiet_step(config, q, gravity=[g_code, 0])]
    hdl, model = run_hdl(config, steps), run_model(config, steps)
    assert hdl == model
    reactions = [r[2] for r in hdl]
    assert reactions[:21] == [REACTION_NONE] * 21
    assert reactions[21:26] == [REACTION_ZERO_G] * 5          # the flag's update on, until reset
    assert hdl[25][1] == (2,)                                  # segment refused: reaction active
    assert reactions[26:] == [REACTION_NONE] * 2
    zero_g = round(5.0 / robot.joints[0].torque_per_amp_nm_a / CURRENT_A.lsb)
    assert abs(hdl[21][0][0] - zero_g) <= 1                    # g/(n·Tc) only
    assert hdl[20][0][0] > zero_g + 10                         # before: PD pulls towards the setpoint
    assert hdl[26][3][0] == 0 and hdl[26][4][0] == 0           # resumed at the measured position


@pytest.mark.parametrize("reaction", [REACTION_STOP, REACTION_REFLEX])
def test_stop_and_reflex(setup, reaction):
    robot, program, config = setup
    n = config.n
    r_code = program.residual_format.to_int(2.0)
    steps = [quiet_step(config, [0, 0], writes=[(3 * n + 1, reaction)], segments=[(1, 3000, 100)])]
    steps += [quiet_step(config, [10 * k, 20 * k]) for k in range(1, 30)]
    steps += [quiet_step(config, [300, 600], residual=[0, r_code], collision=0b01)]
    steps += [quiet_step(config, [300, 650 + 10 * k], residual=[0, r_code], collision=0b01) for k in range(5)]
    hdl, model = run_hdl(config, steps), run_model(config, steps)
    assert hdl == model
    assert hdl[30][2] == reaction
    if reaction == REACTION_STOP:
        # the setpoint holds the position measured at the detection
        assert all(r[3] == (300 << 16, 600 << 16) and r[4] == (0, 0) for r in hdl[30:])
    else:
        expected = round(1.5 * 2.0 / robot.joints[1].torque_per_amp_nm_a / CURRENT_A.lsb)
        assert abs(hdl[31][0][1] - expected) <= 1


def test_current_clamped_to_the_limit(setup):
    robot, program, config = setup
    g = program.gravity_format.to_int(7.0)       # 7 N·m > 4.5 A · 4.04 N·m/A? no: 1.7 A; push with error
    steps = [quiet_step(config, [-200000, 200000], gravity=[g, -g])]
    hdl, model = run_hdl(config, steps), run_model(config, steps)
    assert hdl == model
    assert hdl[0][0] == (config.current_limit[0], -config.current_limit[1])


def test_register_refusals(setup):
    _, _, config = setup
    n = config.n
    # a reaction code past the last one (REACTION_NAMES), then the first address past the map
    steps = [quiet_step(config, [0, 0], writes=[(3 * n, len(REACTION_NAMES))]),
             quiet_step(config, [0, 0], writes=[(config.register_count, 0)])]
    hdl, model = run_hdl(config, steps), run_model(config, steps)
    assert hdl == model and hdl[0][5] == 1


def test_closed_loop_paper_sheet_with_the_fpga_controller():
    """paper-2r, paper-sheet, zero-g: the bit-exact FPGA controller follows the quintic
    (segments) within a few mrad, the observer detects the sheet and the sheet is not torn."""
    from jointguard.host_tools.loop_controllers import FpgaJointController
    from jointguard.host_tools.loop_observers import FixedPointLoopObserver
    from jointguard.sim.closed_loop import ClosedLoop, SimulationSettings, run_loop

    robot = load_robot("paper-2r")
    settings = SimulationSettings.for_robot(robot, scenario="paper-sheet", observer="fixed", reaction="zero-g")
    loop = ClosedLoop(settings)
    observer = FixedPointLoopObserver(settings, loop.dynamics)
    controller = FpgaJointController.for_loop(loop, observer)
    loop.set_controller(controller, "fpga")
    run_loop(loop, observer)
    result = loop.result()
    series = result.series
    stop = series["stop"]
    first = int(np.argmax(stop))
    error = np.abs(series["q_ref_rad"] - series["q_meas_rad"])[:first].max(axis=0)
    assert controller.refusals == []
    assert np.all(error < 0.02)
    assert result.summary["detected"] and not result.summary["sheet_torn"]
    assert controller.model.reaction == REACTION_ZERO_G


def test_register_read_back_the_clock_after_its_address(setup):
    """Every local register reads back what was written (the reactions from flip-flops, the
    gains from their RAM, the limits from the trajectory's RAM): ``reg_read_data`` is valid the
    clock after ``reg_read_address``; a refused write leaves the code unchanged."""
    _, _, config = setup
    dut = JointControl(config)
    written = {}
    for address in range(config.register_count):
        low, high = config.register_range(config.register_kind(address)[0])
        written[address] = high - address if high - address >= low else low
    refused = config.register_address("velocity_max", 1)
    seen = {}

    async def bench(ctx):
        for address, code in written.items():
            ctx.set(dut.reg_address, address)
            ctx.set(dut.reg_data, code & 0xFFFFFFFF)
            ctx.set(dut.reg_write, 1)
            await ctx.tick()
        ctx.set(dut.reg_address, refused)
        ctx.set(dut.reg_data, 0)                          # below velocity_max's 1
        await ctx.tick()
        ctx.set(dut.reg_write, 0)
        seen["error"] = ctx.get(dut.reg_error)
        for address in written:
            ctx.set(dut.reg_read_address, address)
            await ctx.tick()
            seen[address] = ctx.get(dut.reg_read_data)

    sim = Simulator(dut)
    sim.add_clock(1e-6)
    sim.add_testbench(bench)
    sim.run()
    assert seen.pop("error") == 1
    assert seen == {address: code & 0xFFFFFFFF for address, code in written.items()}
