"""host_tools.campaign_diagnosis on the campaign's families: sensor faults told from collisions,
with the joint named; the monitors stay quiet on collision-free motion; a torque loss told from
a contact (closed-form residuals, and seeded runs)."""

from collections import Counter
from dataclasses import asdict

import numpy as np
import pytest
from jointguard.host_tools.campaign import CampaignSpec, run_chunk
from jointguard.host_tools.campaign_diagnosis import Diagnoser, STUCK_SAMPLES
from jointguard.host_tools.campaign_families import SENSOR_FAMILIES
from jointguard.sim.dynamics import Dynamics
from jointguard.sim.observer_config import ObserverConfig
from jointguard.sim.robot import load_robot


def _records(families, runs, seed):
    spec = CampaignSpec(robot="paper-2r", runs=runs, families=families, seed=seed)
    return run_chunk(asdict(spec), None, list(range(runs)))


def test_sensor_faults_are_named_with_their_joint():
    records = _records(SENSOR_FAMILIES, 50, 21)
    by_family = Counter(r["family"] for r in records)
    right = Counter(r["family"] for r in records
                    if r["diagnosis"] == r["truth_class"] and r["diagnosis_joint"] == r["truth_joint"])
    assert set(by_family) == set(SENSOR_FAMILIES)
    for family, count in by_family.items():
        assert right[family] >= 0.9 * count, (family, right[family], count)
    assert sum(right.values()) >= 0.95 * len(records)
    assert all(r["monitor_s"] is not None and r["monitor_s"] >= r["onset_s"] for r in records)


def test_collisions_and_free_motion_do_not_trip_the_monitors():
    records = _records(("hard-hit", "clamp", "iso-hand", "free"), 24, 22)
    for r in records:
        assert r["monitor_s"] is None and r["monitor_false_alarms"] == 0, r["family"]
        if r["family"] != "free":
            assert r["diagnosis"] == "collision", (r["index"], r["diagnosis_reason"])


def test_monitors_on_synthetic_streams():
    robot = load_robot("paper-2r")
    diagnoser = Diagnoser(robot, ObserverConfig.for_robot(robot))
    ticks, n = 400, robot.n_dof
    rng = np.random.default_rng(0)
    command = np.tile(np.linspace(0.2, 1.0, ticks)[:, None], (1, n))
    noise = diagnoser.current_sigma_a * rng.standard_normal((ticks, n))
    measured = np.vstack([command[:1], command[:-1]]) + noise
    series = {"t_s": np.arange(ticks) * 1e-3, "current_cmd_a": command, "current_meas_a": measured,
              "q_meas_rad": np.zeros((ticks, n)), "qd_est_rad_s": np.zeros((ticks, n))}
    assert diagnoser.monitors(series) == []
    offset = dict(series, current_meas_a=measured + np.where(np.arange(ticks)[:, None] >= 200, [0.0, 0.3], 0.0))
    (tick, joint, kind), = diagnoser.monitors(offset)
    assert (joint, kind) == (1, "current") and 200 <= tick <= 240
    assert diagnoser._current_kind(offset, tick, joint) == "current_offset"
    gain = dict(series, current_meas_a=measured * np.where(np.arange(ticks)[:, None] >= 200, [1.0, 1.3], 1.0))
    (tick, joint, kind), = diagnoser.monitors(gain)
    assert diagnoser._current_kind(gain, tick, joint) == "current_gain"
    stuck = measured.copy()
    stuck[100:, 0] = stuck[100, 0]
    trips = diagnoser.monitors(dict(series, current_meas_a=stuck))
    assert (100 + STUCK_SAMPLES - 1, 0, "adc_stuck") in trips
    lost = -100 * 2 * np.pi / robot.joints[1].counts_per_joint_rev          # 100 counts (rad)
    jump = dict(series, q_meas_rad=np.where(np.arange(ticks)[:, None] >= 300, [0.0, lost], 0.0))
    assert diagnoser.monitors(jump) == [(300, 1, "encoder_loss")]


# ----------------------------------------------------------------------------- collision or actuator fault

def _synthetic_run(robot_name, disturbance, *, ticks=1400, onset=800, seed=0, motor_torque=None):
    """A moving arm's recorded streams with the residual the observer leaves for
    ``disturbance(t_s, q, tau_m) -> d (n,)`` from ``onset``: the closed form of its recursion
    r_k = pole·r_{k−1} + (1 − pole)·d_k, plus the motion's model error before the onset (5 % of
    the contact level) and measurement noise (2 %) after it.  ``motor_torque(t_s, alarm) ->
    (ticks, n)`` N·m replaces the default motor torques; it is called again with the alarm tick
    (None the first time), as a reaction changes them from the alarm on."""
    robot = load_robot(robot_name)
    config = ObserverConfig.for_robot(robot)
    diagnoser = Diagnoser(robot, config)
    n = robot.n_dof
    t = np.arange(ticks) * config.sample_period_s
    phase = np.arange(n)
    home = robot.position_limits().mean(axis=1)
    q = home + 0.3 * np.sin(2 * np.pi * 0.4 * t[:, None] + phase)
    qd = 0.3 * 2 * np.pi * 0.4 * np.cos(2 * np.pi * 0.4 * t[:, None] + phase)
    pole = diagnoser._pole
    level = np.asarray(config.contact_threshold_nm)

    def record(tau_m):
        rng = np.random.default_rng(seed)
        residual = np.zeros((ticks, n))
        state = np.zeros(n)
        for k in range(ticks):
            d = disturbance(t[k], q[k], tau_m[k]) if k >= onset else np.zeros(n)
            state = pole * state + (1 - pole) * d
            residual[k] = state + rng.normal(0.0, 0.05 if k < onset else 0.02, n) * level
        crossings = np.flatnonzero((np.abs(residual[onset:]) > np.asarray(config.collision_threshold_nm)).any(axis=1))
        return residual, onset + int(crossings[0]) if crossings.size else None

    if motor_torque is None:
        tau_m = (20.0 + 8.0 * np.sin(2 * np.pi * 3.0 * t[:, None] + 2 * phase)) * np.linspace(1.0, 0.2, n)
        residual, alarm = record(tau_m)
    else:
        residual, alarm = record(motor_torque(t, None))
        # the residual up to the alarm does not depend on the torques after it: the same alarm
        tau_m = motor_torque(t, alarm)
        residual, alarm = record(tau_m)
    series = {"t_s": t, "residual_nm": residual, "current_meas_a": tau_m / robot.torque_per_amp(),
              "q_meas_rad": q, "qd_est_rad_s": qd}
    return robot, diagnoser, series, alarm


def test_a_torque_loss_is_the_residual_following_its_motor_torque():
    """r_j = lag(−α·τ_m,j) on joint j alone: a torque loss of joint j with that α."""
    for joint, alpha in ((1, 0.5), (4, 0.7)):
        def loss(t, q, tau_m):
            d = np.zeros(tau_m.size)
            d[joint] = -alpha * tau_m[joint]
            return d
        _, diagnoser, series, alarm = _synthetic_run("ur5", loss)
        explanation = diagnoser.explain(series, alarm)
        found = explanation.torque_loss()
        assert found is not None, explanation.hypotheses[:3]
        assert found.joint == joint and abs(found.parameters[0] - alpha) < 0.05
        assert 800 <= explanation.start < alarm < explanation.stop      # from the last quiet sample on


def test_a_contact_force_is_a_collision_on_its_link():
    """r = lag(J_c(q)ᵀF) of a constant force at a contact point: that point, that link, that force."""
    robot = load_robot("ur5")
    dynamics = Dynamics(robot)
    onset_q = _synthetic_run("ur5", lambda t, q, tau_m: np.zeros(robot.n_dof))
    for name, side in (("forearm", np.array([10.0, -20.0, 5.0])), ("upper_arm", np.array([0.0, 15.0, -25.0]))):
        link, point = robot.contact_points[name]
        # the obstacle pushes back against the point's motion at the onset (and somewhat sideways)
        series0 = onset_q[2]
        velocity = dynamics.jacobian(series0["q_meas_rad"][801], int(link), point)[:3] @ series0["qd_est_rad_s"][801]
        force = -40.0 * velocity / np.linalg.norm(velocity) + side - (side @ velocity) * velocity / (velocity @ velocity)

        def contact(t, q, tau_m):
            return dynamics.jacobian(q, int(link), point)[:3].T @ force
        _, diagnoser, series, alarm = _synthetic_run("ur5", contact)
        explanation = diagnoser.explain(series, alarm)
        assert explanation.torque_loss() is None
        best = explanation.contact()
        assert (best.point, best.joint) == (name, int(link))
        # the joint torques of the fitted force (a force along the null space of J_cᵀ shows on no joint)
        jac_t = dynamics.jacobian(series["q_meas_rad"][alarm], int(link), point)[:3].T
        assert np.allclose(jac_t @ np.asarray(best.parameters[:3]), jac_t @ force, atol=0.05 * np.abs(jac_t @ force).max())


def test_paper_2r_joint_1_torque_loss_or_link_1_contact_by_the_reaction():
    """On paper-2r joint 1 alone carries a joint-1 torque loss and any contact on link 1, and in
    the window before the alarm both are a nearly constant disturbance.  At the alarm the
    reaction (zero-g) changes the motor torque to gravity compensation: a torque loss
    lag(−α·τ_m,1) follows it, a contact's lag(J_cᵀF) does not — each is named right."""
    robot = load_robot("paper-2r")
    dynamics = Dynamics(robot)
    link, point = robot.contact_points["link1_mid"]

    def holding(t, alarm):
        # joint 1 holds about 5 N·m against gravity while moving; from the alarm on, 2 N·m (gravity only)
        tau_m = np.tile([-5.0, 0.4], (t.size, 1)) + 0.05 * np.sin(2 * np.pi * 1.5 * t)[:, None]
        if alarm is not None:
            tau_m[alarm:] = [-2.0, -0.8]
        return tau_m

    def loss(t, q, tau_m):
        return np.array([-0.3 * tau_m[0], 0.0])            # a drive keeping 70 % of its torque

    _, diagnoser, series, alarm = _synthetic_run("paper-2r", loss, motor_torque=holding)
    explanation = diagnoser.explain(series, alarm)
    assert explanation.stop - alarm > diagnoser._after        # the window reaches past the reaction
    found = explanation.torque_loss()
    assert found is not None and found.joint == 0 and abs(found.parameters[0] - 0.3) < 0.05, explanation.hypotheses[:3]

    free = _synthetic_run("paper-2r", lambda t, q, tau_m: np.zeros(2), motor_torque=holding)[2]
    velocity = dynamics.jacobian(free["q_meas_rad"][801], int(link), point)[:3] @ free["qd_est_rad_s"][801]
    force = -15.0 * velocity / np.linalg.norm(velocity)        # 15 N back against the point's motion

    def contact(t, q, tau_m):
        return dynamics.jacobian(q, int(link), point)[:3].T @ force

    _, diagnoser, series, alarm = _synthetic_run("paper-2r", contact, motor_torque=holding)
    explanation = diagnoser.explain(series, alarm)
    assert explanation.torque_loss() is None, explanation.hypotheses[:3]
    best = explanation.contact()
    assert (best.point, best.joint) == ("link1_mid", int(link))


def test_the_offset_or_gain_fit_uses_the_whole_record():
    """A gain drift while the command is constant is an offset to any fit; once the command
    changes (here 1.2 s after the trip, later than the 1 s the fit used to look), only the gain
    explains the error."""
    robot = load_robot("paper-2r")
    diagnoser = Diagnoser(robot, ObserverConfig.for_robot(robot))
    ticks, n, trip = 3000, robot.n_dof, 300
    rng = np.random.default_rng(3)
    command = np.full((ticks, n), 0.8)
    command[trip + 1200:, 1] = np.linspace(0.8, -0.4, ticks - trip - 1200)
    noise = diagnoser.current_sigma_a * rng.standard_normal((ticks, n))
    previous = np.vstack([command[:1], command[:-1]])
    after = np.arange(ticks)[:, None] >= trip
    gain = dict(current_cmd_a=command, current_meas_a=previous * np.where(after, [1.0, 1.25], 1.0) + noise)
    offset = dict(current_cmd_a=command, current_meas_a=previous + np.where(after, [0.0, 0.2], 0.0) + noise)
    assert diagnoser._current_kind(gain, trip, 1) == "current_gain"
    assert diagnoser._current_kind(offset, trip, 1) == "current_offset"
    short = {key: value[: trip + 1000] for key, value in gain.items()}
    assert diagnoser._current_kind(short, trip, 1) == "current_offset"      # the tie a 1 s window leaves


def _accuracy(robot, families, runs, seed):
    spec = CampaignSpec(robot=robot, runs=runs, families=families, seed=seed)
    records = run_chunk(asdict(spec), None, list(range(runs)))
    detected = [r for r in records if r["diagnosis"] != "none"]
    right = Counter(r["family"] for r in detected
                    if r["diagnosis"] == r["truth_class"]
                    and (r["truth_class"] == "collision" or r["diagnosis_joint"] == r["truth_joint"]))
    total = Counter(r["family"] for r in detected)
    return {family: right[family] / total[family] for family in total}, total


def test_torque_losses_and_collisions_on_a_seeded_paper_2r_set():
    accuracy, total = _accuracy("paper-2r", ("torque-loss", "hard-hit", "iso-hand"), 60, 5)
    assert set(total) == {"torque-loss", "hard-hit", "iso-hand"}
    assert accuracy["torque-loss"] >= 0.85, (accuracy, total)    # 97 % over 1,000 runs (README)
    assert accuracy["hard-hit"] == 1.0 and accuracy["iso-hand"] >= 0.9, (accuracy, total)


@pytest.mark.slow
def test_torque_losses_and_collisions_on_a_seeded_ur5_set():
    accuracy, total = _accuracy("ur5", ("torque-loss", "hard-hit", "clamp", "iso-hand"), 160, 6)
    assert accuracy["torque-loss"] >= 0.95, (accuracy, total)
    assert min(accuracy[f] for f in ("hard-hit", "clamp", "iso-hand")) >= 0.95, (accuracy, total)
