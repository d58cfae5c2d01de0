"""Tests of host_tools/compiler.py: soundness of the range analysis (no overflow at random and
corner states, with the registers as compiled and at the ends of their writable ranges), the
error bounds against float evaluation of the DAG and of sim.friction, the Stribeck decay, the
sigmoid's logistic, the motion-dependent thresholds, and clear refusals."""

import math
from dataclasses import replace
from itertools import product

import numpy as np
import pytest

from jointguard.hdl.qformat import CURRENT_A, VELOCITY_CPS, FixedPointRangeError
from jointguard.host_tools.bitexact import BitExactObserver
from jointguard.host_tools.compiler import (PARAM_KINDS, ObserverCompileError, Opcode, compile_observer,
                                            sigmoid_plan, stribeck_decay_plan)
from jointguard.sim.dynamics import Dynamics
from jointguard.sim.friction import FrictionModel
from jointguard.sim.robot import load_robot
from configs import config_for

PERIOD = 1e-3
VARIANTS = [("paper-2r", "paper", "model"), ("paper-2r", "stribeck", "stiction"), ("ur5", "paper", "model"),
            ("ur5", "stribeck", "stiction"), ("paper-2r", "sigmoid", "model"), ("ur5", "sigmoid", "stiction")]


@pytest.fixture(scope="module", params=VARIANTS, ids=["-".join(v) for v in VARIANTS])
def compiled(request):
    name, kind, rest = request.param
    robot = load_robot(name)
    dyn = Dynamics(robot)
    return robot, dyn, compile_observer(robot, config_for(robot, PERIOD, friction_kind=kind, rest_friction=rest), dynamics=dyn)


def _states(robot, program, rng, count, corners):
    """(current codes, counts, velocity codes) at random states and at the corners of the ranges,
    including inputs beyond the limits (the engine clamps them)."""
    n = robot.n_dof
    cpr = np.array([j.counts_per_joint_rev for j in robot.joints])
    v_max = np.array(program.velocity_range_rad_s) * cpr / (2 * math.pi)
    i_max = np.array(program.current_range_a)
    lim = robot.position_limits()
    out = []
    for _ in range(count):
        q = rng.uniform(lim[:, 0], lim[:, 1])
        out.append(([CURRENT_A.to_int(x) for x in rng.uniform(-i_max, i_max)],
                    [int(x) for x in np.round(q * cpr / (2 * math.pi))],
                    [VELOCITY_CPS.to_int(x) for x in rng.uniform(-v_max, v_max)]))
    for signs in corners:
        signs = np.array(signs)
        q = np.where(signs > 0, lim[:, 1], lim[:, 0])
        out.append(([CURRENT_A.max_int if s > 0 else CURRENT_A.min_int for s in signs],
                    [int(x) for x in np.round(q * cpr / (2 * math.pi))],
                    [VELOCITY_CPS.to_int(s * 1.5 * v) for s, v in zip(signs, v_max)]))
        out.append(([CURRENT_A.to_int(s * i) for s, i in zip(signs, i_max)],
                    [int(x) for x in rng.integers(-2 ** 31, 2 ** 31, n)],
                    [VELOCITY_CPS.to_int(s * v) for s, v in zip(signs, v_max)]))
    return out


def test_program_fits_the_engine_budget(compiled):
    robot, _, program = compiled
    budget = 2500 if robot.n_dof <= 2 else 5000        # 20 kHz / 10 kHz at 50 MHz
    assert program.cycles_per_update() <= budget
    assert program.word_width == 36 and program.alu_width == 76
    assert all(v is None or v.fmt.width <= program.word_width for v in program.values)
    assert len(program.params) == len(PARAM_KINDS) * robot.n_dof


def test_no_overflow_and_ranges_sound(compiled):
    """Every written value fits its format and stays within the analysed magnitude, at random
    states and at every corner of the velocity/current/position ranges (the overflow check)."""
    robot, _, program = compiled
    rng = np.random.default_rng(11)
    n = robot.n_dof
    corners = list(product((-1, 1), repeat=n)) if n <= 6 else [rng.choice((-1, 1), n) for _ in range(64)]
    states = _states(robot, program, rng, 40, corners)
    for registers in ("compiled", "max", "zero"):
        model = BitExactObserver(program)
        if registers != "compiled":       # the formats cover every writable register value
            for spec in program.params:
                assert model.write_register(spec.address, spec.max_code if registers == "max" else spec.min_code)
        for state in states if registers == "compiled" else states[::4]:
            trace = []
            model.update_checked(*state, trace=trace)        # raises on any format overflow
            for k, code in trace:
                info = program.values[k]
                if program.instructions[k].op == Opcode.SINCOS:
                    info = program.sincos_values[program.instructions[k].dst][0]
                assert abs(code * info.fmt.lsb) <= info.magnitude * (1 + 1e-12), (k, info.name, registers)


def test_momentum_and_bias_within_error_bound(compiled):
    """The fixed-point p and β against the float evaluation of the DAG at the same inputs."""
    robot, dyn, program = compiled
    n = robot.n_dof
    where = {}
    for k, ins in enumerate(program.instructions):
        for i in range(n):
            if ins.note in (f"momentum p{i}", f"bias β{i}"):
                where[ins.note] = k
    rng = np.random.default_rng(5)
    cpr = np.array([j.counts_per_joint_rev for j in robot.joints])
    model = BitExactObserver(program)
    worst_p, worst_b = np.zeros(n), np.zeros(n)
    for cur, counts, vel in _states(robot, program, rng, 60, []):
        trace = []
        model.update_checked(cur, counts, vel, trace=trace)
        values = dict(trace)
        q = np.array(counts) * 2 * math.pi / cpr
        qd = np.array(vel) * VELOCITY_CPS.lsb * 2 * math.pi / cpr
        p, beta = dyn.observer_terms(q, qd)
        for i in range(n):
            if f"momentum p{i}" in where:
                k = where[f"momentum p{i}"]
                worst_p[i] = max(worst_p[i], abs(values[k] * program.values[k].fmt.lsb - p[i]))
            if f"bias β{i}" in where:
                k = where[f"bias β{i}"]
                worst_b[i] = max(worst_b[i], abs(values[k] * program.values[k].fmt.lsb - beta[i]))
    assert np.all(worst_p <= np.array(program.momentum_error_bound_nms)), (worst_p, program.momentum_error_bound_nms)
    assert np.all(worst_b <= np.array(program.bias_error_bound_nm)), (worst_b, program.bias_error_bound_nm)


def test_absurd_velocity_limit_is_refused_by_name():
    robot = load_robot("paper-2r")
    bad = replace(robot, joints=(replace(robot.joints[0], velocity_limit=1e9),) + robot.joints[1:])
    with pytest.raises(ObserverCompileError, match=r"velocity limit of joint 'joint1' = 1e\+09 rad/s"):
        compile_observer(bad, config_for(bad, PERIOD))


def test_absurd_masses_are_refused_by_name():
    robot = load_robot("paper-2r")
    heavy = tuple(replace(j, link=replace(j.link, mass_kg=j.link.mass_kg * 1e12,
                                          inertia_kgm2=j.link.inertia_kgm2 * 1e12)) for j in robot.joints)
    with pytest.raises(ObserverCompileError, match=r"value '.*' ranges over .* needs \d+ integer bits"):
        compile_observer(replace(robot, joints=heavy), config_for(replace(robot, joints=heavy), PERIOD))


def test_options_checked():
    robot = load_robot("paper-2r")
    with pytest.raises(ValueError, match="integration 'rk4'; expected one of exact, euler"):
        config_for(robot, PERIOD, integration="rk4")
    with pytest.raises(ObserverCompileError, match="K·T"):
        compile_observer(robot, config_for(robot, PERIOD), gain_max_per_s=5000)
    with pytest.raises(ValueError, match="update_hz = -1.0; expected a rate > 0 Hz"):
        config_for(robot, -1.0)
    with pytest.raises(ObserverCompileError, match="observer config for 6 joints"):
        compile_observer(robot, config_for(load_robot("ur5"), PERIOD))


def test_param_codes_and_ranges():
    program = compile_observer(load_robot("paper-2r"), config_for(load_robot("paper-2r"), PERIOD, gain_per_s=25.0))
    spec = program.param("gain_per_s", 1)
    assert spec.fmt.to_float(spec.init_code) == 25.0
    address, code = program.param_code("collision_threshold_nm", 0, 5.0)
    assert program.params[address].name == "collision_threshold_nm"
    with pytest.raises(FixedPointRangeError, match="outside the writable range"):
        program.param_code("gain_per_s", 0, 1e4)
    with pytest.raises(FixedPointRangeError, match="outside the writable range"):
        program.param_code("coulomb_nm", 0, -1.0)


def test_friction_term_matches_sim_friction(compiled):
    """The program's τ̂_f against sim.friction at the same inputs, within its error bound: the
    Stribeck curve (with the fixed-point e^{−y}), the zero band and the eq. 16 stick branch
    (clip(τ_m + β, ±max(τ_s, τ_c)) at rest), over velocities that sweep the band, the Stribeck
    region and beyond."""
    robot, dyn, program = compiled
    n = robot.n_dof
    model = FrictionModel.from_robot(robot, program.friction_kind)
    where = {i: next(k for k, ins in enumerate(program.instructions) if ins.note == f"friction τ_f{i}")
             for i in range(n)}
    cpr = np.array([j.counts_per_joint_rev for j in robot.joints])
    v_s = np.array([j.friction.stribeck_velocity_rad_s for j in robot.joints])
    band = np.array([j.friction.zero_velocity_band_rad_s for j in robot.joints])
    kt = robot.torque_per_amp()
    rng = np.random.default_rng(21)
    lim = robot.position_limits()
    fixed = BitExactObserver(program)
    # (clear of the band edge itself, where the two may disagree on "at rest")
    speeds = np.array(3 * [np.zeros(n), 0.5 * band, 1.01 * band] + [f * v_s for f in np.geomspace(0.23, 6.0, 25)])
    seen = {"rest": 0, "stuck": 0, "slipping": 0, "stribeck": 0}
    for speed in speeds:
        qd_cps = speed * rng.choice((-1.0, 1.0), n) * cpr / (2 * math.pi)
        vel = [VELOCITY_CPS.to_int(x) for x in qd_cps]
        q = rng.uniform(lim[:, 0], lim[:, 1])
        # gravity plus up to twice the break-away torque: joints at rest both stick and slip
        cur = [CURRENT_A.to_int(x) for x in
               (dyn.gravity(q) + rng.uniform(-2, 2, n) * np.maximum(model.break_away_nm, 0.5)) / kt]
        counts = [int(x) for x in np.round(q * cpr / (2 * math.pi))]
        trace = []
        fixed.update_checked(cur, counts, vel, trace=trace)
        values = dict(trace)
        qd = np.array(vel) * VELOCITY_CPS.lsb * 2 * math.pi / cpr
        q = np.array(counts) * 2 * math.pi / cpr
        applied = kt * np.array(cur) * CURRENT_A.lsb + dyn.observer_terms(q, qd)[1]
        if program.rest_friction == "stiction":
            expected, stuck = model.stiction_torque(qd, applied)
        else:
            expected, stuck = model.torque(qd), np.zeros(n, dtype=bool)
        at_rest = np.abs(qd) <= band
        seen["rest"] += int(at_rest.sum())
        seen["stuck"] += int(stuck.sum())
        seen["slipping"] += int((at_rest & ~stuck).sum())
        seen["stribeck"] += int(((np.abs(qd) > band) & (np.abs(qd) < 2 * v_s)).sum())
        for i in range(n):
            info = program.values[where[i]]
            got = values[where[i]] * info.fmt.lsb
            assert abs(got - expected[i]) <= info.error, (i, speed[i], got, expected[i], info.error)
    assert seen["rest"] and seen["stribeck"]
    if program.rest_friction == "stiction" and program.friction_kind != "sigmoid":    # the sigmoid never sticks
        assert seen["stuck"] and seen["slipping"]


def test_stribeck_decay_plan_bound():
    """The polynomial raised to 2^S against e^{−y} (in double precision, densely), within the
    plan's Taylor remainder amplified by the squarings, plus the cut-off beyond Y."""
    for word in (32, 36, 48):
        plan = stribeck_decay_plan(word)
        assert plan["error_estimate"] <= math.ldexp(1.0, -(word - 10))
        y = np.linspace(0.0, 2 * plan["cutoff"], 20001)
        clamped = np.minimum(y, plan["cutoff"])
        poly = np.polynomial.polynomial.polyval(clamped, plan["coefficients"]) ** (2 ** plan["squarings"])
        worst = np.max(np.abs(poly - np.exp(-y)))
        assert worst <= math.ldexp(plan["taylor_error"], plan["squarings"]) * 1.01 + plan["cutoff_error"] + 1e-15
    program = compile_observer(load_robot("paper-2r"), config_for(load_robot("paper-2r"), PERIOD, friction_kind="stribeck"))
    plan = stribeck_decay_plan(program.word_width)
    assert (program.stribeck["squarings"], program.stribeck["degree"]) == (plan["squarings"], plan["degree"])
    assert len(program.stribeck["decay_error_bound"]) == 2 and max(program.stribeck["decay_error_bound"]) < 1e-4


def test_friction_options_checked():
    robot = load_robot("paper-2r")
    with pytest.raises(ValueError, match="rest friction 'zero'; expected one of model, stiction"):
        config_for(robot, PERIOD, rest_friction="zero")
    with pytest.raises(ObserverCompileError, match="stribeck_velocity_min_rad_s of joint 'joint1' = 0.1 rad/s"):
        compile_observer(robot, config_for(robot, PERIOD, friction_kind="stribeck"), stribeck_velocity_min_rad_s=0.1)


def test_stribeck_registers():
    robot = load_robot("paper-2r")
    program = compile_observer(robot, config_for(robot, PERIOD, friction_kind="stribeck", rest_friction="stiction"), stribeck_velocity_min_rad_s=0.01)
    spec = program.param("inverse_stribeck_velocity_s_rad", 0)
    assert spec.unit == "s/rad" and spec.fmt.to_float(spec.init_code) == pytest.approx(20.0, abs=spec.fmt.lsb)
    address, code = program.param_code("stribeck_velocity_rad_s", 0, 0.02)
    assert address == spec.address and spec.fmt.to_float(code) == pytest.approx(50.0, abs=spec.fmt.lsb)
    assert program.param_code("stribeck_velocity_rad_s", 0, math.inf) == (spec.address, 0)
    assert program.param_code("stribeck_velocity_rad_s", 1, 0.01)[1] == spec.max_code
    for bad in (0.005, 0.0, -1.0, math.nan):
        with pytest.raises(FixedPointRangeError, match="stribeck_velocity_rad_s of joint 1"):
            program.param_code("stribeck_velocity_rad_s", 1, bad)
    static = program.param("static_nm", 1)
    assert static.fmt.to_float(static.init_code) == pytest.approx(1.1, abs=static.fmt.lsb)
    with pytest.raises(FixedPointRangeError, match="outside the writable range"):
        program.param_code("static_nm", 1, static.max_value * 2)


# ------------------------------------------------------------------ gravity outputs (issue 5)

def test_gravity_is_additive(compiled):
    """The observer part of the program (instructions, formats, bounds, registers) is the same
    with and without the gravity outputs; only instructions are appended."""
    robot, dyn, program = compiled
    observer_only = compile_observer(robot, config_for(robot, PERIOD, friction_kind=program.friction_kind, rest_friction=program.rest_friction), dynamics=dyn, gravity=False)
    k = len(observer_only.instructions)
    assert not observer_only.has_gravity and program.has_gravity
    assert [(i.op, i.la, i.lb, i.shift, i.gate, i.export, i.flag, i.note) for i in program.instructions[:k]] == \
        [(i.op, i.la, i.lb, i.shift, i.gate, i.export, i.flag, i.note) for i in observer_only.instructions]
    assert program.values[:k] == observer_only.values
    assert program.params == observer_only.params
    assert program.error_bound_nm == observer_only.error_bound_nm
    assert program.residual_format == observer_only.residual_format
    exports = sorted(i.export for i in program.instructions[k:] if i.export)
    assert exports == [robot.n_dof + 1 + j for j in range(robot.n_dof)]
    assert program.cycles_per_update() <= (2500 if robot.n_dof == 2 else 5000)


def test_gravity_within_error_bound(compiled):
    """g(q) from the program is within the reported bound of ``Dynamics.gravity`` at random
    positions inside the joint limits and at their corners (checked interpreter)."""
    robot, dyn, program = compiled
    rng = np.random.default_rng(5)
    model = BitExactObserver(program)
    cpr = np.array(program.counts_per_rev, dtype=float)
    bound = np.array(program.gravity_error_bound_nm)
    assert np.all(bound < 1e-5)
    worst = 0.0
    lim = robot.position_limits()
    corners = [np.where(np.array(signs) > 0, lim[:, 1], lim[:, 0]) for signs in product((-1, 1), repeat=robot.n_dof)]
    positions = [rng.uniform(lim[:, 0], lim[:, 1]) for _ in range(150)] + corners[:8]
    for q in positions:
        counts = [int(x) for x in np.round(q * cpr / (2 * math.pi))]
        out = model.update_checked([0] * robot.n_dof, counts, [0] * robot.n_dof)
        exact = dyn.gravity(np.array(counts) * 2 * math.pi / cpr)
        error = np.abs(np.array(out.gravity_nm) - exact)
        assert np.all(error <= bound), (error, bound)
        worst = max(worst, float((error / bound).max()))
    assert worst > 0.0


# ------------------------------------------------------------------ sigmoid friction (issue 15)

def _logistic_trace(program, velocity_codes):
    """The fixed σ(|x|) (the last Newton step) and the friction τ_f of joint 0, per velocity code."""
    n = program.n_dof
    last_step = max(k for k, ins in enumerate(program.instructions) if ins.note.startswith("1/d step")
                    and ins.note.endswith("[0]"))
    friction = next(k for k, ins in enumerate(program.instructions) if ins.note == "friction τ_f0")
    model = BitExactObserver(program)
    sigma, tau_f = [], []
    for code in velocity_codes:
        trace = []
        model.update_checked([0] * n, [0] * n, [int(code)] + [0] * (n - 1), trace=trace)
        values = dict(trace)
        sigma.append(values[last_step] * program.values[last_step].fmt.lsb)
        tau_f.append(values[friction] * program.values[friction].fmt.lsb)
    return np.array(sigma), np.array(tau_f), program.values[last_step], program.values[friction]


def test_sigmoid_plan_bound():
    """The plan's Newton count: the seed's 1/17 squared N times (with its rounding allowance) is
    at most a quarter of 2^−(W−10), and one step fewer is not."""
    for word in (32, 36, 48):
        plan = sigmoid_plan(word)
        target = math.ldexp(1.0, -(word - 10)) / 4
        assert plan["newton_error"] <= target
        assert (1 / 17) ** (2 ** (plan["newton_iterations"] - 1)) > target
        # the seed itself: |1 − (1 + e)(c0 + c1·e)| <= 1/17 on [0, 1], reached at e = 0, 1/2, 1
        e = np.linspace(0.0, 1.0, 10001)
        seed_error = np.abs(1 - (1 + e) * (plan["seed"][0] + plan["seed"][1] * e))
        assert seed_error.max() == pytest.approx(1 / 17, rel=1e-9)


def test_sigmoid_logistic_within_its_bound():
    """The fixed logistic σ(|α·q̇|) and τ_f against the exact ones over a dense sweep of velocity
    codes through the curve (|α·q̇| from 0 to beyond the cut-off Y): within the compiler's
    bounds, and the approximation alone (exact at the code's own velocity) far below them."""
    robot = load_robot("paper-2r")
    program = compile_observer(robot, config_for(robot, PERIOD, friction_kind="sigmoid"))
    fr = robot.joints[0].friction
    cpr = robot.joints[0].counts_per_joint_rev
    alpha = fr.sigmoid_steepness_s_rad
    x_max = 1.2 * program.sigmoid["cutoff"]
    codes = np.unique(np.round(np.concatenate([np.linspace(-x_max, x_max, 500), np.geomspace(1e-6, 1, 100)])
                               / alpha * cpr / (2 * math.pi) / VELOCITY_CPS.lsb))
    qd = codes * VELOCITY_CPS.lsb * 2 * math.pi / cpr
    sigma, tau_f, sigma_info, friction_info = _logistic_trace(program, codes)
    exact_sigma = 1 / (1 + np.exp(-np.abs(alpha * qd)))
    model = FrictionModel.from_robot(robot, "sigmoid")
    exact_tau = model.torque(np.column_stack([qd, np.zeros_like(qd)]))[:, 0]
    sigma_error, tau_error = np.abs(sigma - exact_sigma).max(), np.abs(tau_f - exact_tau).max()
    print(f"sigmoid: max |σ̃ − σ| = {sigma_error:.3g} (bound {sigma_info.error:.3g}, program {program.sigmoid['logistic_error_bound'][0]:.3g}); "
          f"max |τ̃_f − τ_f| = {tau_error:.3g} N·m (bound {friction_info.error:.3g})")
    assert sigma_error <= sigma_info.error and sigma_error <= program.sigmoid["logistic_error_bound"][0]
    assert tau_error <= friction_info.error
    # at the codes' own velocities the inputs are exact: what is left is the approximation
    assert sigma_error <= 1e-7 and friction_info.error <= 1e-4
    assert np.all(np.diff(tau_f[np.argsort(qd)]) >= -1e-9)            # monotonic, as the curve


def test_sigmoid_offset_and_registers():
    """A non-zero offset φ shifts the curve (A·(σ(α(q̇ + φ)) − σ(αφ)): still 0 at rest), and the
    register map is the same as for the other kinds."""
    robot = load_robot("paper-2r")
    friction = tuple(replace(j.friction, sigmoid_offset_rad_s=0.02) for j in robot.joints)
    program = compile_observer(robot, config_for(robot, PERIOD, friction_kind="sigmoid", friction=friction))
    assert [p.name for p in program.params] == [p.name for p in compile_observer(robot, config_for(robot, PERIOD)).params]
    cpr = robot.joints[0].counts_per_joint_rev
    qd = np.array([0.0, -0.03, -0.02, -0.005, 0.01, 0.2])
    codes = np.round(qd * cpr / (2 * math.pi) / VELOCITY_CPS.lsb)
    _, tau_f, _, info = _logistic_trace(program, codes)
    model = FrictionModel.from_params(friction, "sigmoid")
    exact = model.torque(np.column_stack([codes * VELOCITY_CPS.lsb * 2 * math.pi / cpr, np.zeros(len(qd))]))[:, 0]
    assert np.all(np.abs(tau_f - exact) <= info.error)
    assert abs(tau_f[0]) <= info.error


# ------------------------------------------------------------------ motion-dependent thresholds (issue 15)

def _motion_config(robot, slopes=(0.5, 0.05)):
    config = config_for(robot, PERIOD, friction_kind="stribeck", rest_friction="stiction")
    n = robot.n_dof
    c1, c2 = slopes
    return config.with_motion_thresholds(
        np.column_stack([config.contact_threshold_nm, [c1] * n, [c2] * n]),
        np.column_stack([config.collision_threshold_nm, [2 * c1] * n, [2 * c2] * n]))


def test_zero_slopes_are_the_fixed_program():
    """c1 = c2 = 0 is the fixed-threshold program, instruction for instruction (same hash)."""
    robot = load_robot("paper-2r")
    fixed = config_for(robot, PERIOD)
    zero = fixed.with_motion_thresholds(
        np.column_stack([fixed.contact_threshold_nm, np.zeros((2, 2))]),
        np.column_stack([fixed.collision_threshold_nm, np.zeros((2, 2))]))
    assert zero == fixed and zero.motion_thresholds is None
    assert compile_observer(robot, zero).sha256 == compile_observer(robot, fixed).sha256
    moving = compile_observer(robot, _motion_config(robot))
    assert moving.sha256 != compile_observer(robot, fixed).sha256
    assert len(moving.params) == len(PARAM_KINDS) * robot.n_dof


@pytest.mark.parametrize("name", ["paper-2r", "ur5"])
def test_motion_thresholds_within_their_bound(name):
    """The program's thresholds c0 + c1·|q̇| + c2·|τ_m| against sim.observer.motion_threshold_nm at
    the physical inputs, within threshold_error_bound_nm, at random states (inputs beyond the
    clamps included); and the test instructions follow the residual at once."""
    from jointguard.sim.observer import motion_threshold_nm
    robot = load_robot(name)
    config = _motion_config(robot)
    program = compile_observer(robot, config)
    n = robot.n_dof
    where = {(level, i): max(k for k, ins in enumerate(program.instructions) if ins.note == f"{level} threshold [{i}]")
             for level in ("contact", "collision") for i in range(n)}
    for i in range(n):
        residual = next(k for k, ins in enumerate(program.instructions) if ins.note == f"residual r{i}")
        assert [program.instructions[residual + d].op for d in (1, 2)] == [Opcode.CMP, Opcode.CMP]
    cpr = np.array([j.counts_per_joint_rev for j in robot.joints])
    kt = robot.torque_per_amp()
    model = BitExactObserver(program)
    rng = np.random.default_rng(4)
    worst = 0.0
    for cur, counts, vel in _states(robot, program, rng, 60, []):
        trace = []
        model.update_checked(cur, counts, vel, trace=trace)
        values = dict(trace)
        current = np.clip(np.array(cur) * CURRENT_A.lsb, -np.array(program.current_range_a), program.current_range_a)
        qd = np.clip(np.array(vel) * VELOCITY_CPS.lsb * 2 * math.pi / cpr, -np.array(program.velocity_range_rad_s),
                     program.velocity_range_rad_s)
        for k, level in enumerate(("contact", "collision")):
            exact = motion_threshold_nm(config.motion_thresholds[k], qd, kt * current)
            for i in range(n):
                got = values[where[(level, i)]] * program.values[where[(level, i)]].fmt.lsb
                worst = max(worst, abs(got - exact[i]) / program.threshold_error_bound_nm[i])
    assert worst <= 1.0
