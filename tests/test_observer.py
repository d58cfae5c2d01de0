"""Float reference momentum observer: lag response, discretizations, latency, isolation,
identification, actuator-fault diagnosis, friction compensation and input validation.

The closed-form case: a prescribed joint trajectory q(t) (sinusoids, so q̇, q̈ are exact) and
a known external torque τ_ext(t).  The motor torque that makes the arm follow q(t) under τ_ext is
``τ_m = M q̈ + C q̇ + g − τ_ext`` (inverse dynamics of the robot's own model); the drive holds it
over each sample, so the test gives the observer its mean over the sample (Gauss–Legendre).
Then the residual must be exactly the discrete first-order lag of τ_ext, up to the trapezoidal
quadrature of the smooth terms — no ODE integrator error enters.
"""

import math

import numpy as np
import pytest

from jointguard.sim.dynamics import Dynamics
from jointguard.sim.friction import FrictionModel
from jointguard.sim.observer import MomentumObserver
from jointguard.sim.robot import load_robot
from jointguard.sim.sensors import JointSensors

T = 1e-3                                  # observer period (s)
_NODES, _WEIGHTS = np.polynomial.legendre.leggauss(3)


@pytest.fixture(scope="module")
def arm():
    robot = load_robot("paper-2r")
    return robot, Dynamics(robot)


@pytest.fixture(scope="module")
def ur5():
    robot = load_robot("ur5")
    return robot, Dynamics(robot)


def swing(t):
    """Paper-2r excitation (rad, rad/s, rad/s²): both joints swing through most of their range."""
    w = np.array([2 * math.pi * 0.5, 2 * math.pi * 0.75])
    amp, centre = np.array([0.5, 0.7]), np.array([0.3, -0.4])
    return centre + amp * (1 - np.cos(w * t)), amp * w * np.sin(w * t), amp * w * w * np.cos(w * t)


def held_torque(dyn, trajectory, t0, t1, friction=None):
    """Mean over [t0, t1] of the torque the drives must make to follow ``trajectory`` (N·m)."""
    total = 0.0
    for x, w in zip(_NODES, _WEIGHTS):
        t = 0.5 * (t0 + t1) + 0.5 * (t1 - t0) * x
        q, qd, qdd = trajectory(t)
        tau = dyn.inverse_dynamics(q, qd, qdd)
        if friction is not None:
            tau = tau + friction.torque(qd)
        total = total + 0.5 * w * tau
    return total


def run_prescribed(robot, dyn, observer, trajectory, steps, external=lambda t, q: 0.0, friction=None,
                   torque_scale=None):
    """Feed exact samples of ``trajectory`` with ``external(t, q)`` (constant over each sample,
    evaluated at its end) to ``observer.update_physical``; ``torque_scale`` (n,) multiplies the
    measured motor torque (a torque-loss fault: the drive delivers 1/scale of what it measures)."""
    q, qd, _ = trajectory(0.0)
    observer.reset_physical(q, qd)
    outputs = []
    for k in range(1, steps + 1):
        t = k * T
        q, qd, _ = trajectory(t)
        tau = held_torque(dyn, trajectory, t - T, t, friction) - external(t, q)
        if torque_scale is not None:
            tau = tau * torque_scale
        outputs.append(observer.update_physical(tau / robot.torque_per_amp(), q, qd))
    return outputs


def at_rest(q):
    return lambda t: (np.asarray(q, dtype=float), np.zeros(len(q)), np.zeros(len(q)))


# ----------------------------------------------------------------------------- lag response

@pytest.mark.parametrize("discretization", ["exact", "euler"])
def test_residual_is_the_first_order_lag_of_a_step(arm, discretization):
    robot, dyn = arm
    gain = np.array([10.0, 25.0])
    step_at, tau_ext = 0.1, np.array([5.0, -3.0])
    obs = MomentumObserver(robot, dyn, T, gain, 20.0, 30.0, discretization=discretization)
    outputs = run_prescribed(robot, dyn, obs, swing, 500,
                             external=lambda t, q: tau_ext if t > step_at + 1e-9 else 0.0)
    worst = 0.0
    for k, out in enumerate(outputs, start=1):
        samples_on = round((k * T - step_at) / T)
        if samples_on <= 0:
            expected = np.zeros(2)
        elif discretization == "exact":
            expected = tau_ext * (1 - np.exp(-gain * T * samples_on))
        else:
            expected = tau_ext * (1 - (1 - gain * T) ** samples_on)
        worst = max(worst, float(np.max(np.abs(out.residual_nm - expected))))
    assert worst < 3e-5                     # measured 9e-6 N·m (of a 5 N·m step)


def test_exact_form_matches_the_continuous_lag_at_the_samples(arm):
    """1 − e^{−Kt} of the continuous observer, not only of its own recursion."""
    robot, dyn = arm
    obs = MomentumObserver(robot, dyn, T, 10.0, 20.0, 30.0)
    outputs = run_prescribed(robot, dyn, obs, swing, 300, external=lambda t, q: np.array([5.0, 2.0]))
    t = T * np.arange(1, 301)
    r = np.array([o.residual_nm for o in outputs])
    np.testing.assert_allclose(r, np.outer(1 - np.exp(-10.0 * t), [5.0, 2.0]), atol=3e-5)


def test_euler_diverges_for_large_gain_period_product_and_exact_stays_stable(arm):
    robot, dyn = arm
    tau_ext = np.array([5.0, -3.0])
    hold = at_rest([0.3, 0.5])
    results = {}
    for kt in (0.01, 1.5, 2.5):
        for disc in ("exact", "euler"):
            obs = MomentumObserver(robot, dyn, T, kt / T, 20.0, 30.0, discretization=disc)
            outs = run_prescribed(robot, dyn, obs, hold, 60, external=lambda t, q: tau_ext)
            results[kt, disc] = np.array([o.residual_nm for o in outs])
    # K·T = 2.5: Euler's pole is −1.5, the error grows as 1.5^k; the exact form has converged
    assert np.abs(results[2.5, "euler"][-1] - tau_ext).max() > 1e9
    np.testing.assert_allclose(results[2.5, "exact"][-1], tau_ext, atol=1e-9)
    # K·T = 1.5: Euler overshoots by 50 % on the first sample and rings, yet converges
    np.testing.assert_allclose(results[1.5, "euler"][0], 1.5 * tau_ext, rtol=1e-9)
    np.testing.assert_allclose(results[1.5, "euler"][-1], tau_ext, atol=1e-9)
    assert np.all(np.abs(results[1.5, "exact"]) <= np.abs(tau_ext) + 1e-9)   # no overshoot
    # K·T = 0.01: the two agree to O(K·T) of the step
    assert np.abs(results[0.01, "euler"] - results[0.01, "exact"]).max() < 0.01 * 5.0
    assert MomentumObserver(robot, dyn, T, 2500.0, 20.0, 30.0, discretization="euler").discrete_pole[0] == \
        pytest.approx(-1.5)


# ----------------------------------------------------------------------------- detection latency

def expected_latency_s(step, threshold, gain):
    return -math.log(1 - threshold / step) / gain


@pytest.mark.parametrize("discretization, first_sample", [("exact", 52), ("euler", 51)])
def test_detection_latency_of_a_5nm_step_against_2nm(arm, discretization, first_sample):
    robot, dyn = arm
    assert expected_latency_s(5.0, 2.0, 10.0) == pytest.approx(0.05108, abs=1e-5)   # design.md §4
    obs = MomentumObserver(robot, dyn, T, 10.0, 2.0, 4.0, discretization=discretization)
    outs = run_prescribed(robot, dyn, obs, at_rest([0.2, -0.3]), 80,
                          external=lambda t, q: np.array([0.0, 5.0]))
    flagged = [o.sample_index for o in outs if o.contact[1]]
    assert flagged[0] == first_sample
    # exact form: the first sample at or after the continuous latency (51.08 ms)
    if discretization == "exact":
        assert 0 <= flagged[0] * T - expected_latency_s(5.0, 2.0, 10.0) < T
    assert not any(o.contact[0] for o in outs)


def test_latency_through_the_sensor_chain(arm):
    """ADC codes with Hall noise and encoder counts: the same 52 ms within one sample."""
    robot, dyn = arm
    q = np.array([0.2, -0.3])
    sensors = JointSensors(robot, seed=11)
    sensors.reset(q_rad=q)
    obs = MomentumObserver(robot, dyn, T, 10.0, 2.0, 4.0)
    obs.reset(sensors.encoder.counts(q))
    gravity = dyn.gravity(sensors.encoder.position(sensors.encoder.counts(q)))
    first = None
    for k in range(1, 101):
        tau = gravity - (np.array([0.0, 5.0]) if k > 20 else 0.0)
        out = obs.update(*sensors.sample(tau / robot.torque_per_amp(), q, T))
        if k <= 20:
            assert np.abs(out.residual_nm).max() < 0.1          # noise floor at rest
        if first is None and out.contact[1]:
            first = k - 20
    assert first in (51, 52, 53)


# ----------------------------------------------------------------------------- isolation / identification

def contact_torque(dyn, name, force):
    link, point = dyn.robot.contact_points[name]
    return lambda t, q: dyn.jacobian(q, link, point)[:3].T @ force


@pytest.mark.parametrize("point, link", [("link1_mid", 0), ("sheet", 1), ("tip", 1)])
def test_isolation_names_the_link_of_the_contact(arm, point, link):
    robot, dyn = arm
    obs = MomentumObserver(robot, dyn, T, 10.0, 2.0, 4.0)
    force = np.array([-20.0, 25.0, 0.0])                        # N, in the plane of the arm
    outs = run_prescribed(robot, dyn, obs, at_rest([0.4, 0.8]), 400, external=contact_torque(dyn, point, force))
    last = outs[-1]
    assert last.isolated_link == link
    if link == 0:
        assert abs(last.external_torque_nm[1]) < 1e-9         # nothing after the contact link
        assert not last.contact_latched[1]
    assert last.stop and last.collision_latched[link]


def test_latched_flags_hold_until_cleared(arm):
    robot, dyn = arm
    obs = MomentumObserver(robot, dyn, T, 50.0, 2.0, 4.0)
    pulse = lambda t, q: np.array([0.0, 6.0]) if t < 0.1 else 0.0
    outs = run_prescribed(robot, dyn, obs, at_rest([0.1, 0.1]), 400, external=pulse)
    assert outs[99].collision[1] and not outs[-1].collision[1] and not outs[-1].contact[1]
    assert outs[-1].stop and outs[-1].collision_latched[1] and outs[-1].contact_latched[1]
    obs.clear_latch()
    q = np.array([0.1, 0.1])
    out = obs.update_physical(dyn.gravity(q) / robot.torque_per_amp(), q, np.zeros(2))
    assert not out.stop and not out.contact_latched.any()


def test_identification_recovers_the_contact_force_paper_2r(arm):
    robot, dyn = arm
    obs = MomentumObserver(robot, dyn, T, 50.0, 2.0, 4.0)
    force = np.array([-12.0, 18.0, 0.0])
    run_prescribed(robot, dyn, obs, at_rest([0.4, 0.8]), 400, external=contact_torque(dyn, "sheet", force))
    settled = 1 - math.exp(-50.0 * 0.4)
    np.testing.assert_allclose(obs.identify("sheet"), settled * force, atol=1e-6)
    # on link 1 (index 0) only the force component perpendicular to the link is observable
    obs2 = MomentumObserver(robot, dyn, T, 50.0, 2.0, 4.0)
    run_prescribed(robot, dyn, obs2, at_rest([0.4, 0.8]), 400, external=contact_torque(dyn, "link1_mid", force))
    seen = obs2.identify("link1_mid")
    link_dir = dyn.frames([0.4, 0.8])[0][:3, 0]
    assert abs(seen @ link_dir) < 1e-9
    perpendicular = force - (force @ link_dir) * link_dir
    np.testing.assert_allclose(seen, settled * perpendicular, atol=1e-6)


def test_identification_recovers_a_3d_force_on_the_ur5(ur5):
    robot, dyn = ur5
    q = np.array([0.3, -1.2, 1.4, -0.9, 1.1, 0.2])
    obs = MomentumObserver(robot, dyn, T, 100.0, 5.0, 10.0)
    force = np.array([15.0, -10.0, 25.0])
    run_prescribed(robot, dyn, obs, at_rest(q), 200, external=contact_torque(dyn, "forearm", force))
    out = obs.last_output
    assert out.isolated_link == 2
    np.testing.assert_allclose(obs.identify("forearm"), (1 - math.exp(-20.0)) * force, atol=1e-5)
    wrench = obs.contact_force(2, robot.contact_points["forearm"][1], wrench=True)
    assert wrench.shape == (6,)


# ----------------------------------------------------------------------------- actuator faults

def fault_window(t, start=0.5):
    return t > start


@pytest.mark.parametrize("joint, end_s", [(0, 1.2), (1, 0.8)])
def test_torque_loss_on_one_actuator_is_diagnosed_as_a_fault(arm, joint, end_s):
    """τ_delivered = (1 − α)·τ_measured on one joint from t = 0.5 s, while the arm swings.

    On joint 0 the motor torque is mostly gravity, which a constant force on link 1 mimics over
    a short window (the diagnosis stays ambiguous until the motion has varied the torque
    enough): the check is at 1.2 s there, at 0.8 s on joint 1.
    """
    robot, dyn = arm
    alpha = 0.5
    obs = MomentumObserver(robot, dyn, T, 10.0, 1.0, 4.0)
    q, qd, _ = swing(0.0)
    obs.reset_physical(q, qd)
    for k in range(1, int(round(end_s / T)) + 1):
        t = k * T
        q, qd, _ = swing(t)
        tau = held_torque(dyn, swing, t - T, t)
        if t > 0.5:
            tau = tau.copy()
            tau[joint] /= 1 - alpha                   # the drive delivers (1 − α) of what it measures
        out = obs.update_physical(tau / robot.torque_per_amp(), q, qd)
    assert out.contact[joint] and not out.contact[1 - joint]
    diagnosis = obs.diagnose()
    assert diagnosis.kind == "actuator_fault", diagnosis.reason
    assert diagnosis.actuator == joint and not diagnosis.ambiguous
    assert diagnosis.torque_loss_fraction == pytest.approx(alpha, abs=1e-3)
    assert diagnosis.torque_offset_nm == 0.0


@pytest.mark.parametrize("force", [[30.0, 0.0, 0.0], [10.0, -15.0, 0.0]])
def test_collision_during_motion_is_not_an_actuator_fault(arm, force):
    """A constant force at the sheet point from t = 0.5 s.  The second force leaves joint 2's
    residual below its threshold, a single-residual signature like an actuator fault's; the
    history fit still finds the contact, on link index 1, and the force."""
    robot, dyn = arm
    obs = MomentumObserver(robot, dyn, T, 10.0, 2.0, 4.0)
    force = np.array(force)
    push = contact_torque(dyn, "sheet", force)
    run_prescribed(robot, dyn, obs, swing, 700, external=lambda t, q: push(t, q) if t > 0.5 else 0.0)
    diagnosis = obs.diagnose()
    assert diagnosis.kind == "collision" and diagnosis.link == 1, diagnosis.reason
    assert diagnosis.contact_point == "sheet" and not diagnosis.ambiguous
    # from the history fit, not the lagged residual (86 % settled 0.2 s after the onset)
    np.testing.assert_allclose(diagnosis.force_n, force, atol=0.2)


@pytest.mark.parametrize("case", ["torque_loss", "contact"])
def test_fault_or_collision_through_the_sensor_chain(arm, case):
    """ADC codes with noise, encoder counts, friction in the plant and in the observer:
    a torque loss on joint 2 (index 1) vs a force on link 2 whose joint-2 residual stays small."""
    robot, dyn = arm
    model = FrictionModel.from_robot(robot, "paper")
    sensors = JointSensors(robot, seed=2)
    q0 = swing(0.0)[0]
    sensors.reset(q_rad=q0)
    obs = MomentumObserver(robot, dyn, T, 10.0, 1.0, 4.0, friction=model)
    obs.reset(sensors.encoder.counts(q0))
    force = np.array([10.0, -15.0, 0.0])
    sheet_link, sheet_point = robot.contact_points["sheet"]
    for k in range(1, 801):
        t = k * T
        q = swing(t)[0]
        tau = held_torque(dyn, swing, t - T, t, friction=model)
        if t > 0.5 and case == "torque_loss":
            tau[1] /= 0.5
        elif t > 0.5:
            tau = tau - dyn.jacobian(q, sheet_link, sheet_point)[:3].T @ force
        out = obs.update(*sensors.sample(tau / robot.torque_per_amp(), q, T))
    diagnosis = obs.diagnose()
    if case == "torque_loss":
        assert out.isolated_link == 1
        assert diagnosis.kind == "actuator_fault" and diagnosis.actuator == 1, diagnosis.reason
        assert diagnosis.torque_loss_fraction == pytest.approx(0.5, abs=0.005)
    else:
        assert out.isolated_link == 0                       # only joint 1's residual is large
        assert diagnosis.kind == "collision" and diagnosis.link == 1, diagnosis.reason
        np.testing.assert_allclose(diagnosis.force_n, force, atol=0.5)


def test_push_on_the_first_link_at_rest_is_a_collision_flagged_ambiguous(arm):
    robot, dyn = arm
    obs = MomentumObserver(robot, dyn, T, 10.0, 2.0, 4.0)
    run_prescribed(robot, dyn, obs, at_rest([0.4, 0.8]), 500,
                   external=lambda t, q: contact_torque(dyn, "link1_mid", np.array([-20.0, 25.0, 0.0]))(t, q)
                   if t > 0.2 else 0.0)
    diagnosis = obs.diagnose()
    assert diagnosis.kind == "collision" and diagnosis.link == 0
    assert diagnosis.ambiguous and diagnosis.contact_consistent


def test_current_sensor_offset_on_a_ur5_wrist_no_contact_explains(ur5):
    robot, dyn = ur5
    q = np.array([0.3, -1.2, 1.4, -0.9, 1.1, 0.2])
    offset_a = np.zeros(6)
    offset_a[3] = 0.8                                          # A, measured − true
    obs = MomentumObserver(robot, dyn, T, 20.0, 3.0, 50.0)
    obs.reset_physical(q)
    gravity = dyn.gravity(q)
    for k in range(300):
        out = obs.update_physical(gravity / robot.torque_per_amp() + offset_a, q, np.zeros(6))
    assert out.isolated_link == 3
    diagnosis = obs.diagnose()
    assert diagnosis.kind == "actuator_fault" and diagnosis.actuator == 3, diagnosis.reason
    assert diagnosis.contact_consistent is False
    assert diagnosis.current_offset_a == pytest.approx(0.8, rel=1e-3)


def test_no_residual_means_no_diagnosis(arm):
    robot, dyn = arm
    obs = MomentumObserver(robot, dyn, T, 10.0, 2.0, 4.0)
    run_prescribed(robot, dyn, obs, swing, 100)
    assert obs.diagnose().kind == "none"


# ----------------------------------------------------------------------------- friction compensation

def glide(t):
    """Constant speed, no zero crossing (rad, rad/s, rad/s²)."""
    v = np.array([0.4, -0.6])
    return np.array([-0.3, 0.2]) + v * t, v, np.zeros(2)


def test_friction_compensation_modes(arm):
    robot, dyn = arm
    model = FrictionModel.from_robot(robot, "paper")
    tau_ext = np.array([3.0, -2.5])
    expected_friction = model.torque(glide(0.0)[1])
    results = {}
    for label, kw in {"integrand": dict(friction=model), "comparison": dict(friction=model,
                      friction_compensation="comparison"), "none": dict()}.items():
        obs = MomentumObserver(robot, dyn, T, 50.0, 20.0, 30.0, **kw)
        outs = run_prescribed(robot, dyn, obs, glide, 300, external=lambda t, q: tau_ext, friction=model)
        results[label] = outs[-1]
    settled = 1 - math.exp(-50.0 * 0.3)
    np.testing.assert_allclose(results["integrand"].residual_nm, settled * tau_ext, atol=1e-5)
    np.testing.assert_allclose(results["integrand"].external_torque_nm, settled * tau_ext, atol=1e-5)
    np.testing.assert_allclose(results["comparison"].residual_nm, settled * (tau_ext - expected_friction), atol=1e-5)
    np.testing.assert_allclose(results["comparison"].external_torque_nm,
                               settled * (tau_ext - expected_friction) + expected_friction, atol=1e-5)
    np.testing.assert_allclose(results["none"].external_torque_nm, settled * (tau_ext - expected_friction), atol=1e-5)


def test_counts_path_noise_floor_with_friction_compensation(arm):
    """Quantized, noisy inputs along the swing with the exact friction in the plant: no false alarm."""
    robot, dyn = arm
    model = FrictionModel.from_robot(robot, "paper")
    sensors = JointSensors(robot, seed=2)
    q0 = swing(0.0)[0]
    sensors.reset(q_rad=q0)
    obs = MomentumObserver(robot, dyn, T, 10.0, 2.0, 4.0, friction=model)
    obs.reset(sensors.encoder.counts(q0))
    worst = np.zeros(2)
    for k in range(1, 1501):
        t = k * T
        q = swing(t)[0]
        tau = held_torque(dyn, swing, t - T, t, friction=model)
        out = obs.update(*sensors.sample(tau / robot.torque_per_amp(), q, T))
        worst = np.maximum(worst, np.abs(out.residual_nm))
    assert not out.contact_latched.any()
    # The one-count velocity quantization and the sign of the friction model at the velocity
    # reversals dominate: measured 0.08 / 0.04 N·m.
    assert np.all(worst < 0.25), worst


# ----------------------------------------------------------------------------- validation

def test_constructor_rejects_bad_parameters(arm):
    robot, dyn = arm
    with pytest.raises(ValueError, match="gain_per_s"):
        MomentumObserver(robot, dyn, T, 0.0, 2.0, 4.0)
    with pytest.raises(ValueError, match="gain_per_s"):
        MomentumObserver(robot, dyn, T, [10.0, -1.0], 2.0, 4.0)
    with pytest.raises(ValueError, match="out of order"):
        MomentumObserver(robot, dyn, T, 10.0, 5.0, 4.0)
    with pytest.raises(ValueError, match="contact_threshold_nm"):
        MomentumObserver(robot, dyn, T, 10.0, [2.0, np.nan], 4.0)
    with pytest.raises(ValueError, match="sample_period_s"):
        MomentumObserver(robot, dyn, 0.0, 10.0, 2.0, 4.0)
    with pytest.raises(ValueError, match="discretization"):
        MomentumObserver(robot, dyn, T, 10.0, 2.0, 4.0, discretization="tustin")
    with pytest.raises(ValueError, match="friction model has"):
        MomentumObserver(robot, dyn, T, 10.0, 2.0, 4.0, friction=FrictionModel.from_robot(load_robot("ur5")))


def test_bad_inputs_leave_the_state_unchanged(arm):
    robot, dyn = arm
    obs = MomentumObserver(robot, dyn, T, 10.0, 2.0, 4.0)
    with pytest.raises(RuntimeError, match="reset"):
        obs.update([2048, 2048], [0, 0])
    obs.reset(np.array([1000, -2000]))
    good = obs.update([2100, 2000], [1003, -2001])
    before = (obs.residual_nm, good.sample_index)
    for codes, counts, message in [([2048], [0, 0], "shape"), ([2048, 4096], [0, 0], "outside"),
                                   ([2048, 2048], [0.5, 0], "integers"), ([2048, 2048], [0, 0, 0], "shape")]:
        with pytest.raises(ValueError, match=message):
            obs.update(codes, counts)
    np.testing.assert_array_equal(obs.residual_nm, before[0])
    again = obs.update([2100, 2000], [1006, -2002])
    assert again.sample_index == before[1] + 1
    with pytest.raises(ValueError, match="out of order"):
        obs.set_thresholds([3.0, 3.0], [2.0, 4.0])
    np.testing.assert_array_equal(obs.contact_threshold_nm, [2.0, 2.0])
    with pytest.raises(ValueError, match="gain_per_s"):
        obs.set_gain(-3.0)
    np.testing.assert_array_equal(obs.gain_per_s, [10.0, 10.0])

    phys = MomentumObserver(robot, dyn, T, 10.0, 2.0, 4.0)
    phys.reset_physical([0.1, 0.2])
    phys.update_physical([0.1, 0.1], [0.1, 0.2], [0.0, 0.0])
    state = phys.residual_nm
    with pytest.raises(ValueError, match="i_motor_a"):
        phys.update_physical([np.nan, 0.1], [0.1, 0.2], [0.0, 0.0])
    with pytest.raises(ValueError, match="qd_rad_s"):
        phys.update_physical([0.1, 0.1], [0.1, 0.2], [0.0])
    np.testing.assert_array_equal(phys.residual_nm, state)


def _numpy_step(observer, state, tau_m, q, velocity, trapezoid, interval_s=None):
    """The observer's recursion as numpy array operations (its form before the compiled
    ``_lag_step``): the reference the kernel must reproduce bit for bit.  ``state``: dict of the
    previous sample's momentum, smooth, friction, residual, lagged friction and latches."""
    from jointguard.sim.observer import lag_weights, motion_threshold_nm
    if interval_s is None:
        period, old, new = observer.sample_period_s, observer._weight_old, observer._weight_new
    else:
        period = interval_s
        old, new = lag_weights(observer.gain_per_s, period, observer.discretization)
    momentum, bias = observer.dynamics.observer_terms(q, velocity)
    model = observer.friction
    if model is not None and observer.rest_friction == "stiction":
        friction = model.stiction_torque(velocity, tau_m + bias)[0]
    else:
        friction = np.zeros(observer.n) if model is None else model.torque(velocity)
    smooth = bias - (friction if observer.friction_compensation == "integrand" else 0.0 * friction)
    if trapezoid:
        smooth_mean, friction_mean = 0.5 * (smooth + state["smooth"]), 0.5 * (friction + state["friction"])
    else:
        smooth_mean, friction_mean = smooth, friction
    disturbance = (momentum - state["momentum"]) / period - (tau_m + smooth_mean)
    residual = old * state["residual"] + new * disturbance
    comparison = model is not None and observer.friction_compensation == "comparison"
    external = residual + friction if comparison else residual
    lagged = old * state["lagged"] + new * friction_mean if comparison else state["lagged"]
    if observer.motion_thresholds is None:
        contact_level, collision_level = observer.contact_threshold_nm, observer.collision_threshold_nm
    else:
        contact_level = motion_threshold_nm(observer.motion_thresholds[0], velocity, tau_m)
        collision_level = motion_threshold_nm(observer.motion_thresholds[1], velocity, tau_m)
    contact, collision = np.abs(external) > contact_level, np.abs(external) > collision_level
    state.update(momentum=momentum, smooth=smooth, friction=friction, residual=residual, lagged=lagged,
                 contact_latched=state["contact_latched"] | contact, collision_latched=state["collision_latched"] | collision)
    return {"residual_nm": residual, "external_torque_nm": external, "friction_torque_nm": friction,
            "momentum_nms": momentum, "contact": contact, "collision": collision,
            "contact_latched": state["contact_latched"], "collision_latched": state["collision_latched"],
            "stop": bool(state["collision_latched"].any()),
            "isolated_link": int(np.flatnonzero(contact)[-1]) if contact.any() else None,
            "history_e": residual + lagged}


@pytest.mark.parametrize("options", [
    {}, {"friction_compensation": "comparison"}, {"rest_friction": "stiction"}, {"friction": None},
    {"discretization": "euler"}, {"motion": True}, {"kind": "sigmoid"}, {"mode": "physical"}, {"mode": "logged"},
], ids=lambda options: "-".join(f"{k}={v}" for k, v in options.items()) or "default")
def test_update_is_the_numpy_recursion_bit_for_bit(arm, options):
    """The compiled update (``_lag_step``: friction, the lag, thresholds, latches in one kernel)
    gives the numpy recursion's numbers exactly, in every mode: the same operations element by
    element, with no fused multiply-add; and every ObserverOutput field is set."""
    from dataclasses import fields

    from jointguard.sim.observer import _FRICTION, _MOMENTUM, _SMOOTH, ObserverOutput
    robot, dyn = arm
    kind = options.get("kind", "stribeck")
    friction = None if "friction" in options else FrictionModel.from_robot(robot, kind)
    obs = MomentumObserver(robot, dyn, T, 10.0, 0.2, 0.4, friction=friction,
                           discretization=options.get("discretization", "exact"),
                           friction_compensation=options.get("friction_compensation", "integrand"),
                           rest_friction=options.get("rest_friction", "model"))
    if options.get("motion"):
        obs.set_motion_thresholds([[0.2, 0.1, 0.05]] * 2, [[0.4, 0.2, 0.1]] * 2)
    mode = options.get("mode", "counts")
    rng = np.random.default_rng(5)
    sensors = JointSensors(robot, seed=3)
    q0, _, _ = swing(0.0)
    if mode == "counts":
        sensors.reset(np.zeros(2), q0)
        obs.reset(sensors.read()[1])
    else:
        obs.reset_physical(q0)
    state = {"momentum": obs._rows[_MOMENTUM].copy(), "smooth": obs._rows[_SMOOTH].copy(),
             "friction": obs._rows[_FRICTION].copy(),
             "residual": np.zeros(2), "lagged": np.zeros(2), "contact_latched": np.zeros(2, bool),
             "collision_latched": np.zeros(2, bool)}
    names = [f.name for f in fields(ObserverOutput)]
    for k in range(1, 400):
        q, qd, _ = swing(k * T)
        current = rng.normal(0.0, 0.8, 2) + (1.5 if k > 250 else 0.0)        # a push: the flags rise
        velocity = qd + rng.normal(0.0, 0.02, 2) * (k % 7 == 0)               # sometimes inside the zero band
        velocity[k % 2] = 0.0 if k % 11 == 0 else velocity[k % 2]
        tau_m = obs.torque_per_amp_nm_a * current
        if mode == "counts":
            sensors.advance(current, q, T)
            codes, counts = sensors.read()
            out = obs.update(codes, counts, velocity)
            tau_m = obs.torque_per_amp_nm_a * obs.current_decoder.current(codes)
            position = obs.encoder.position(counts)
            want = _numpy_step(obs, state, tau_m, position, velocity, trapezoid=False)
        elif mode == "physical":
            out = obs.update_physical(current, q, velocity)
            want = _numpy_step(obs, state, tau_m, q, velocity, trapezoid=True)
        else:
            interval = T * (1.0 + 0.3 * math.sin(k))
            out = obs.update_logged(tau_m, q, velocity, interval)
            want = _numpy_step(obs, state, tau_m, q, velocity, trapezoid=True, interval_s=interval)
        assert set(out.__dict__) == set(names)
        history_e = obs._hist["e"][(obs._hist_pos - 1) % obs._history_len]
        for name, value in want.items():
            got = history_e if name == "history_e" else getattr(out, name)
            assert np.array_equal(got, value), (k, name, got, value)
    assert out.contact_latched.any()                  # the comparison covered raised flags
