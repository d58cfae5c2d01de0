"""Tests of host_tools/bitexact.py: the generated model equals the checking interpreter, it runs
faster than 1 kHz real time, and fixed vs float stays within the documented accuracy and the
compiler's bound on physically consistent data."""


import numpy as np
import pytest

from jointguard.hdl.qformat import CURRENT_A, VELOCITY_CPS, FixedPointRangeError
from jointguard.host_tools.bitexact import (REG_BAD_ADDRESS, REG_OUT_OF_RANGE, BitExactObserver,
                                            ClampAllowance, ProgramFloatObserver)
from jointguard.host_tools.compiler import compile_observer
from jointguard.host_tools.streams import smooth_motion_codes
from jointguard.sim.dynamics import Dynamics
from jointguard.sim.robot import load_robot
from configs import config_for

PERIOD = 1e-3


def physical_stream(robot, dyn, steps, seed, **kwargs):
    """A smooth motion from rest as input codes (``host_tools.streams``), 1 kHz updates."""
    return smooth_motion_codes(robot, dyn, steps, PERIOD, seed, **kwargs)


@pytest.fixture(scope="module", params=["paper-2r", "ur5"])
def setup(request):
    robot = load_robot(request.param)
    dyn = Dynamics(robot)
    return robot, dyn


VARIANTS = [("exact", "paper", "model"), ("euler", "paper", "model"), ("exact", "stribeck", "stiction"),
            ("exact", "sigmoid", "model"), ("euler", "stribeck", "model")]


@pytest.mark.parametrize("integration,kind,rest", VARIANTS)
def test_generated_code_equals_interpreter(setup, integration, kind, rest):
    robot, dyn = setup
    program = compile_observer(robot, config_for(robot, PERIOD, integration=integration, friction_kind=kind, rest_friction=rest), dynamics=dyn)
    fast, checked = BitExactObserver(program), BitExactObserver(program)
    rng = np.random.default_rng(3)
    n = robot.n_dof
    for k in range(150):
        velocity = rng.integers(-2 ** 22, 2 ** 22, n)
        velocity[rng.random(n) < 0.2] = 0                 # at rest: the stick branch
        state = ([int(x) for x in rng.integers(CURRENT_A.min_int, CURRENT_A.max_int, n)],
                 [int(x) for x in rng.integers(-2 ** 31, 2 ** 31, n)],
                 [int(x) for x in velocity])
        if k == 70:
            fast.restart()
            checked.restart()
        assert fast.update(*state) == checked.update_checked(*state)
    state = program.state_registers["residual"] + program.state_registers["momentum_prev"]
    assert [fast.registers[a] for a in state] == [checked.registers[a] for a in state]


@pytest.mark.parametrize("integration,kind,rest", VARIANTS[:4])
def test_fixed_vs_float(setup, integration, kind, rest):
    """Against the same equations on the same codes (the arithmetic alone; tests/
    test_fixed_vs_float.py compares with sim.observer itself)."""
    robot, dyn = setup
    program = compile_observer(robot, config_for(robot, PERIOD, integration=integration, friction_kind=kind, rest_friction=rest), dynamics=dyn)
    fixed, ref = BitExactObserver(program), ProgramFloatObserver(program, dyn)
    worst = np.zeros(robot.n_dof)
    for codes in physical_stream(robot, dyn, 1500, seed=1, friction_scale=1.3):
        out = fixed.update(*codes)
        expected = ref.update(*codes)
        assert np.all(np.abs(expected["disturbance_nm"]) < np.array(program.torque_clamp_nm))
        worst = np.maximum(worst, np.abs(np.array(out.residual_nm) - expected["detection_nm"]))
    bound = np.array(program.error_bound_nm)
    assert np.all(worst <= bound), (worst, bound)
    if robot.name == "paper-2r":
        assert worst.max() <= 0.01
    else:
        smallest = min(p.fmt.to_float(p.init_code) for p in program.params if p.name.endswith("threshold_nm"))
        assert worst.max() <= 0.01 * smallest


def test_comparison_mode_and_detection(setup):
    robot, dyn = setup
    program = compile_observer(robot, config_for(robot, PERIOD, friction_compensation="comparison", contact_threshold_nm=1.0, collision_threshold_nm=3.0), dynamics=dyn)
    fixed, ref = BitExactObserver(program), ProgramFloatObserver(program, dyn)
    worst = np.zeros(robot.n_dof)
    stream = physical_stream(robot, dyn, 400, seed=2, external_nm=5.0)
    for codes in stream:
        out = fixed.update(*codes)
        expected = ref.update(*codes)
        worst = np.maximum(worst, np.abs(np.array(out.residual_nm) - expected["residual_nm"]))
    assert np.all(worst <= np.array(program.residual_error_bound_nm)), worst
    # a 5 N·m external torque on every joint trips both levels and the stop
    assert all(out.contact) and all(out.collision) and not out.torque_enable
    fixed.clear()
    assert fixed.flags == 0


def test_register_writes_are_checked(setup):
    robot, dyn = setup
    program = compile_observer(robot, config_for(robot, PERIOD), dynamics=dyn)
    model = BitExactObserver(program)
    before = list(model.params)
    spec = program.param("gain_per_s", 0)
    assert not model.write_register(spec.address, spec.max_code + 1)
    assert model.reg_error and model.reg_status == REG_OUT_OF_RANGE and model.params == before
    assert not model.write_register(len(program.params), 0)
    assert model.reg_status == REG_BAD_ADDRESS and model.params == before
    assert model.write_register(spec.address, spec.max_code)
    assert model.params[spec.address] == spec.max_code
    for name in ("static_nm", "inverse_stribeck_velocity_s_rad"):
        spec = program.param(name, robot.n_dof - 1)
        before = list(model.params)
        assert not model.write_register(spec.address, spec.max_code + 1)
        assert not model.write_register(spec.address, -1)
        assert model.reg_status == REG_OUT_OF_RANGE and model.params == before
    with pytest.raises(FixedPointRangeError, match="stribeck_velocity_rad_s"):
        model.set_param("stribeck_velocity_rad_s", 0, 1e-6)
    assert model.params == before
    model.set_param("stribeck_velocity_rad_s", 0, 0.1)
    spec = program.param("inverse_stribeck_velocity_s_rad", 0)
    assert model.params[spec.address] == spec.fmt.to_int(10.0)


def test_motion_thresholds_flags(setup):
    """Thresholds that follow the motion (c0 + c1·|q̇| + c2·|τ_m|, computed in the program): the
    fixed model's flags equal the float equations' wherever the detected torque is further from
    the threshold than the two bounds; the slopes make the level move with the motion; and an
    external torque trips both."""
    robot, dyn = setup
    base = config_for(robot, PERIOD, friction_kind="sigmoid", contact_threshold_nm=1.0, collision_threshold_nm=2.0)
    n = robot.n_dof
    config = base.with_motion_thresholds(np.column_stack([[1.0] * n, [1.0] * n, [0.02] * n]),
                                         np.column_stack([[2.0] * n, [2.0] * n, [0.04] * n]))
    program = compile_observer(robot, config, dynamics=dyn)
    fixed, ref = BitExactObserver(program), ProgramFloatObserver(program, dyn)
    margin = np.array(program.error_bound_nm) + np.array(program.threshold_error_bound_nm)
    levels, raised = [], np.zeros(n, dtype=bool)
    for codes in physical_stream(robot, dyn, 600, seed=3, external_nm=4.0):
        out = fixed.update(*codes)
        expected = ref.update(*codes)
        levels.append(expected["collision_threshold_nm"])
        for flags, level in ((out.contact_now, "contact"), (out.collision_now, "collision")):
            threshold = expected[f"{level}_threshold_nm"]
            clear = np.abs(np.abs(expected["detection_nm"]) - threshold) > margin
            assert np.all((np.array(flags) == (np.abs(expected["detection_nm"]) > threshold))[clear]), level
        raised |= np.array(out.collision_now)
    levels = np.array(levels)
    assert np.all(levels.max(axis=0) - levels.min(axis=0) > 0.1)          # the level moved
    assert raised.any() and not fixed.update(*codes).torque_enable


def test_panda_chatter_beyond_the_disturbance_clamp():
    """Regression: ``jointguard verify`` on the Franka Panda (example-robot-data, default drives:
    25 N·m) exited 1, fixed against float 3–16 N·m apart.  Its PD loop chatters at the current
    limit (joints 1 and 3 are coaxial at the start pose), and the disturbance estimate leaves the
    program's ±τ_clamp (100 N·m): the engine clamps it, as the compiler documents.  The compiled
    equations with their clamps (ProgramFloatObserver) stay within the bound; sim.observer, which
    has no clamp, stays within the bound plus the clamp's allowance, and only with it."""
    from jointguard.sim.closed_loop import SimulationSettings, simulate
    from jointguard.sim.observer import MomentumObserver
    from jointguard.sim.robot import example_robot_data_dir, robot_from_urdf
    robot = robot_from_urdf(example_robot_data_dir() / "panda_description/urdf/panda.urdf")
    dyn = Dynamics(robot)
    settings = SimulationSettings.for_robot(robot, scenario="random-hit", reaction="none", duration_s=0.06, seed=0)
    run = simulate(settings)
    program = compile_observer(robot, settings.observer_config, dynamics=dyn)
    fixed, equations = BitExactObserver(program), ProgramFloatObserver(program, dyn)
    reference = MomentumObserver.from_config(robot, dyn, settings.observer_config)
    allowance = ClampAllowance(program)
    cpr = np.array([j.counts_per_joint_rev for j in robot.joints])
    counts = np.rint(run.series["q_meas_rad"] * cpr / (2 * np.pi)).astype(int)
    bound = np.array(program.error_bound_nm)
    reference.reset(counts[0])
    worst_equations, worst_reference, clamped = np.zeros(robot.n_dof), np.zeros(robot.n_dof), 0
    for current_a, position, velocity_rad_s in zip(run.series["current_meas_a"], counts, run.series["qd_est_rad_s"]):
        codes = program.input_codes(current_a, position, velocity_rad_s * cpr / (2 * np.pi))
        n = robot.n_dof
        out = fixed.update_checked(codes[:n], codes[n:2 * n], codes[2 * n:])   # no value leaves its format
        expected = equations.update(codes[:n], codes[n:2 * n], codes[2 * n:])
        clamped += bool(expected["disturbance_clamped"].any())
        residual = np.array(out.residual_nm)
        worst_equations = np.maximum(worst_equations, np.abs(residual - expected["detection_nm"]))
        ref = reference.update_currents(np.array(codes[:n]) * CURRENT_A.lsb, position,
                                        robot.to_rad(np.array(codes[2 * n:]) * VELOCITY_CPS.lsb))
        error = np.abs(residual - ref.residual_nm)
        worst_reference = np.maximum(worst_reference, error)
        assert np.all(error <= bound + allowance.update(ref.residual_nm)), (error, bound, allowance.allowance_nm)
    print(f"panda: max |fixed − equations| {np.array2string(worst_equations, precision=7)}, |fixed − sim.observer| "
          f"{np.array2string(worst_reference, precision=4)}, bound {np.array2string(bound, precision=5)}, "
          f"clamp allowance {np.array2string(allowance.peak_nm, precision=3)}, {clamped} updates clamped")
    assert clamped > 0 and allowance.outside_updates == clamped      # the same event, seen two ways
    assert np.all(worst_equations <= bound), (worst_equations, bound)
    assert np.any(worst_reference > bound)                            # the allowance was needed
