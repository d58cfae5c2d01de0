"""Fixed point against the float reference itself: the compiled program (bit-exact model,
host_tools/bitexact.py) and sim.observer.MomentumObserver, configured as the closed loop runs it
(Stribeck friction, eq. 16 stick branch at rest, exact discretization, friction in the
integrand), fed the same sensor streams.

The float observer gets what the FPGA's sensors give: ADC codes, encoder counts and the front
end's edge-timed (M/T) velocity in rad/s.  The fixed-point observer gets the same samples in the
engine's input formats: currents as CURRENT_A codes of the nominal decoder's amps, the velocity
as VELOCITY_CPS codes of the same velocity in counts/s.  Streams: recorded closed-loop runs
(sim.closed_loop) and an inverse-dynamics stream whose joints reverse and dwell, so that the
stick branch, the Stribeck region and a collision are all exercised."""

import math

import numpy as np
import pytest

from jointguard.hdl.qformat import CURRENT_A, VELOCITY_CPS
from jointguard.host_tools.bitexact import BitExactObserver
from jointguard.host_tools.compiler import compile_observer
from jointguard.sim.closed_loop import SimulationSettings, simulate
from jointguard.sim.dynamics import Dynamics
from jointguard.sim.friction import FrictionModel
from jointguard.sim.observer import MomentumObserver
from jointguard.sim.robot import load_robot
from jointguard.sim.sensors import CurrentDecoder, EdgeTimedVelocity, JointSensors
from jointguard.sim.trajectory import Quintic
from configs import config_for

PERIOD = 1e-3


def closed_loop_stream(robot, scenario, duration_s=None):
    """(ADC codes, counts, velocity rad/s) per tick of a closed-loop run: the run records the
    nominal decoder's amps and the counts' angles, both exact images of the integers."""
    result = simulate(SimulationSettings.for_robot(robot, scenario=scenario, duration_s=duration_s))
    decoder = CurrentDecoder.from_robot(robot)
    cpr = np.array([j.counts_per_joint_rev for j in robot.joints])
    codes = np.rint(result.series["current_meas_a"] / decoder.amps_per_code + decoder.zero_code).astype(int)
    assert all(np.allclose(decoder.current(c), i, rtol=0, atol=1e-9)
               for c, i in zip(codes, result.series["current_meas_a"]))
    counts = np.rint(result.series["q_meas_rad"] * cpr / (2 * math.pi)).astype(int)
    return list(zip(codes, counts, result.series["qd_est_rad_s"]))


def dwell_and_reverse_stream(robot, dyn, duration_s, seed, *, substeps=10):
    """A stream from the inverse dynamics: every joint moves back and forth with quintic moves
    separated by dwells (at rest the drive holds a slowly varying torque below the break-away,
    as a PD loop against stiction does), under a Stribeck friction that differs from the
    observer's, with an external torque of twice the collision level on the last joint from 40 to
    50 % of the run.  Sensors: Hall + ADC (JointSensors) and the edge-timed velocity tracked at
    ``substeps`` per period."""
    rng = np.random.default_rng(seed)
    n = robot.n_dof
    lim = robot.position_limits()
    centre = lim.mean(axis=1)
    half = 0.2 * (lim[:, 1] - lim[:, 0]) / 2
    v_limit = robot.velocity_limits()
    moves = []
    for j in range(n):
        t, q, sign, joint_moves = rng.uniform(0.05, 0.15), centre[j], rng.choice((-1.0, 1.0)), []
        while t < duration_s:
            goal = centre[j] + sign * half[j] * rng.uniform(0.4, 1.0)
            # a quintic peaks at 1.875·Δq/T: stay below 60 % of the velocity limit
            duration = max(rng.uniform(0.3, 0.7), 1.875 * abs(goal - q) / (0.6 * v_limit[j]))
            joint_moves.append(Quintic(np.array([q]), np.array([goal]), duration, t))
            q, sign = goal, -sign
            t += duration + rng.uniform(0.08, 0.25)
        moves.append(joint_moves)

    def state(t):
        q, qd, qdd = centre.copy(), np.zeros(n), np.zeros(n)
        for j, joint_moves in enumerate(moves):
            for move in joint_moves:
                if t >= move.t0_s:
                    sample = move.sample(t)
                    q[j], qd[j], qdd[j] = sample[0][0], sample[1][0], sample[2][0]
        return q, qd, qdd

    true_friction = FrictionModel.from_robot(robot, "stribeck").perturbed(
        scale_static=0.9, scale_coulomb=1.1, scale_viscous=1.2, scale_stribeck_velocity=1.3)
    hold_phase = rng.uniform(0, 2 * math.pi, n)
    collision = np.array(robot.collision_threshold_nm)
    kt = robot.torque_per_amp()
    sensors = JointSensors(robot, seed=seed)
    velocity = EdgeTimedVelocity.from_robot(robot)
    q0 = state(0.0)[0]
    sensors.reset(dyn.gravity(q0) / kt, q0)
    velocity.reset(q0, 0.0)
    stream = []
    for k in range(int(round(duration_s / PERIOD))):
        t = k * PERIOD
        for s in range(1, substeps + 1):
            velocity.track(state(t - PERIOD + s * PERIOD / substeps)[0].tolist(), t - PERIOD + s * PERIOD / substeps)
        q, qd, qdd = state(t)
        holding = 0.6 * true_friction.break_away_nm * np.sin(2 * math.pi * 0.4 * t + hold_phase)
        friction = np.where(qd == 0.0, holding, true_friction.torque(qd))
        external = np.zeros(n)
        if 0.4 * duration_s <= t < 0.5 * duration_s:
            external[-1] = 2.0 * collision[-1]
        current = (dyn.inverse_dynamics(q, qd, qdd) + friction - external) / kt
        codes, counts = sensors.sample(current, q, PERIOD)
        stream.append((codes, counts, velocity.sample(t)))
    return stream


def run_both(robot, dyn, stream, integration="exact", friction_kind="stribeck", motion_slopes=None):
    """Residuals of MomentumObserver and of the compiled program on one stream, the program, and
    per-sample flags of both.  ``motion_slopes``: (c1, c2) of motion-dependent thresholds (the
    collision level's twice the contact level's), in both observers."""
    gain = robot.observer_gain_per_s
    contact, collision = robot.contact_threshold_nm, robot.collision_threshold_nm
    config = config_for(robot, PERIOD, gain_per_s=gain, contact_threshold_nm=contact, collision_threshold_nm=collision,
                        integration=integration, friction_kind=friction_kind, rest_friction="stiction")
    if motion_slopes is not None:
        n = robot.n_dof
        config = config.with_motion_thresholds(
            np.column_stack([contact, [motion_slopes[0]] * n, [motion_slopes[1]] * n]),
            np.column_stack([collision, [2 * motion_slopes[0]] * n, [2 * motion_slopes[1]] * n]))
    program = compile_observer(robot, config, dynamics=dyn)
    reference = MomentumObserver.from_config(robot, dyn, config)
    assert reference.friction.kind == friction_kind and reference.rest_friction == "stiction"
    fixed = BitExactObserver(program)
    decoder = CurrentDecoder.from_robot(robot)
    counts_per_rad = np.array([j.counts_per_joint_rev for j in robot.joints]) / (2 * math.pi)
    reference.reset(stream[0][1])
    r_float, r_fixed, v_all, flags = [], [], [], []
    for codes, counts, v in stream:
        out = reference.update(codes, counts, v)
        got = fixed.update([CURRENT_A.to_int(x) for x in decoder.current(codes)], [int(c) for c in counts],
                           [VELOCITY_CPS.to_int(x) for x in np.asarray(v) * counts_per_rad])
        r_float.append(out.residual_nm)
        r_fixed.append(got.residual_nm)
        v_all.append(v)
        flags.append((out.contact, out.collision, got.contact_now, got.collision_now))
    return np.array(r_float), np.array(r_fixed), np.array(v_all), flags, program


def check(robot, r_float, r_fixed, velocity, flags, program, thresholds=None):
    worst = np.abs(r_fixed - r_float).max(axis=0)
    bound = np.array(program.error_bound_nm)
    print(f"{robot.name}: max |r_fixed − r_float| = {np.array2string(worst, precision=6)} N·m, "
          f"bound {np.array2string(bound, precision=6)}")
    assert np.all(worst <= bound), (worst, bound)
    if robot.name == "paper-2r":
        assert worst.max() <= 0.01
    else:
        assert worst.max() <= 0.01 * min(robot.collision_threshold_nm)
    # the stream exercised what it is meant to: joints at rest (stick branch) and moving through
    # the Stribeck region (band < |v| < 3 v_s) on every joint, and a collision that both see alike
    band = np.array([j.friction.zero_velocity_band_rad_s for j in robot.joints])
    v_s = np.array([j.friction.stribeck_velocity_rad_s for j in robot.joints])
    assert np.all((np.abs(velocity) <= band).mean(axis=0) > 0.05)
    assert np.all(((np.abs(velocity) > band) & (np.abs(velocity) < 3 * v_s)).sum(axis=0) >= 10)
    # the flags agree wherever the float residual is further than the bound from a threshold
    # (motion-dependent thresholds: per sample, and the threshold's own bound added)
    if thresholds is None:
        thresholds = {"contact": robot.contact_threshold_nm, "collision": robot.collision_threshold_nm}
    bound = bound + np.array(program.threshold_error_bound_nm)
    for level, (float_flag, fixed_flag) in (("contact", (0, 2)), ("collision", (1, 3))):
        float_flags = np.array([f[float_flag] for f in flags])
        fixed_flags = np.array([f[fixed_flag] for f in flags])
        assert float_flags.any(), f"no {level} in the stream"
        differ = float_flags != fixed_flags
        margin = np.abs(np.abs(r_float) - np.array(thresholds[level]))
        assert np.all(margin[differ] <= np.broadcast_to(bound, margin.shape)[differ]), level


@pytest.fixture(scope="module", params=["paper-2r", "ur5"])
def arm(request):
    robot = load_robot(request.param)
    return robot, Dynamics(robot)


def test_closed_loop_recording(arm):
    robot, dyn = arm
    scenario = "paper-sheet" if robot.name == "paper-2r" else "stiff-hit"
    stream = closed_loop_stream(robot, scenario, None if robot.name == "paper-2r" else 2.5)
    check(robot, *run_both(robot, dyn, stream))


def test_dwell_and_reverse(arm):
    robot, dyn = arm
    stream = dwell_and_reverse_stream(robot, dyn, 2.0 if robot.name == "paper-2r" else 1.5, seed=7)
    check(robot, *run_both(robot, dyn, stream))


def test_euler_discretization():
    robot = load_robot("paper-2r")
    dyn = Dynamics(robot)
    stream = dwell_and_reverse_stream(robot, dyn, 1.5, seed=8)
    check(robot, *run_both(robot, dyn, stream, integration="euler"))


def test_sigmoid_friction(arm):
    """The sigmoid friction model (Gaz et al.) in both observers: the compiled logistic (EXPNEG +
    Newton reciprocal) against sim.friction's, on the dwell-and-reverse stream."""
    robot, dyn = arm
    stream = dwell_and_reverse_stream(robot, dyn, 1.5 if robot.name == "paper-2r" else 1.0, seed=9)
    check(robot, *run_both(robot, dyn, stream, friction_kind="sigmoid"))


def test_motion_thresholds():
    """Thresholds that follow the motion in both observers (sim.observer.motion_threshold_nm and
    the program's c0 + c1·|q̇| + c2·|τ_m|): the flags agree away from the threshold, which moves."""
    from jointguard.sim.observer import motion_threshold_nm
    robot = load_robot("paper-2r")
    dyn = Dynamics(robot)
    stream = dwell_and_reverse_stream(robot, dyn, 1.5, seed=10)
    r_float, r_fixed, velocity, flags, program = run_both(robot, dyn, stream, motion_slopes=(0.3, 0.02))
    kt = robot.torque_per_amp()
    decoder = CurrentDecoder.from_robot(robot)
    tau_m = np.array([kt * decoder.current(codes) for codes, _, _ in stream])
    contact, collision = program.config.motion_thresholds
    levels = {"contact": motion_threshold_nm(contact, velocity, tau_m),
              "collision": motion_threshold_nm(collision, velocity, tau_m)}
    assert np.ptp(levels["collision"], axis=0).min() > 0.1
    check(robot, r_float, r_fixed, velocity, flags, program, thresholds=levels)
