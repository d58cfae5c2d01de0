"""Tests of host_tools/compiler.py: soundness of the range analysis (no overflow at random and
corner states, with the registers as compiled and at the ends of their writable ranges), the
error bounds against float evaluation of the DAG and of sim.friction, the Stribeck decay, and
clear refusals."""

import math
from dataclasses import replace
from itertools import product

import numpy as np
import pytest

from jointguard.hdl.qformat import CURRENT_A, VELOCITY_CPS, FixedPointRangeError
from jointguard.host_tools.bitexact import BitExactObserver
from jointguard.host_tools.compiler import (PARAM_KINDS, ObserverCompileError, Opcode, compile_observer,
                                            stribeck_decay_plan)
from jointguard.sim.dynamics import Dynamics
from jointguard.sim.friction import FrictionModel
from jointguard.sim.robot import load_robot
from configs import config_for

PERIOD = 1e-3
VARIANTS = [("paper-2r", "paper", "model"), ("paper-2r", "stribeck", "stiction"), ("ur5", "paper", "model"),
            ("ur5", "stribeck", "stiction")]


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
    if program.rest_friction == "stiction":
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
    with pytest.raises(ObserverCompileError, match="friction kind 'sigmoid': the engine runs paper, stribeck"):
        compile_observer(robot, config_for(robot, PERIOD, friction_kind="sigmoid"))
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
