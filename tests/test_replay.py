"""host_tools.replay: the observers over recorded logs reproduce the simulated run, handle
variable time steps exactly, estimate missing velocities, take joint torques, inject test torques."""

import json
import math

import numpy as np
import pytest

from jointguard.cli import main
from jointguard.host_tools.logs import read_log, write_log
from jointguard.host_tools.replay import Injection, estimated_velocity, parse_injection, replay
from jointguard.sim.dynamics import Dynamics
from jointguard.sim.observer_config import ObserverConfig
from jointguard.sim.robot import load_robot


@pytest.fixture(scope="module")
def robot():
    return load_robot("paper-2r")


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """``jointguard simulate --out`` of the paper's sheet experiment (2.5 s)."""
    out = tmp_path_factory.mktemp("sim")
    assert main(["simulate", "--robot", "paper-2r", "--scenario", "paper-sheet", "--duration", "2.5",
                 "--out", str(out), "--json"]) == 0
    table = np.genfromtxt(out / "timeseries.csv", delimiter=",", names=True)
    summary = json.loads((out / "summary.json").read_text())
    return out / "timeseries.csv", table, summary


def _residuals(table, n=2):
    return np.column_stack([table[f"residual_j{j + 1}_nm"] for j in range(n)])


def test_float_replay_reproduces_the_simulated_run(robot, simulated):
    path, table, summary = simulated
    assert summary["detected"]
    log = read_log(path, robot)
    result = replay(robot, log, ObserverConfig.for_robot(robot), onset_s=summary["collision_onset_s"])
    # the observer saw: currents decoded from the ADC codes, positions from the counts, the
    # front end's velocity estimate — all in the CSV to 9 digits
    assert np.max(np.abs(result.series["residual_nm"] - _residuals(table))) < 1e-6
    assert result.summary["first_alarm_s"] == pytest.approx(summary["detection_time_s"], abs=1e-9)
    assert result.summary["detection_delay_ms"] == pytest.approx(summary["detection_delay_ms"], abs=1e-6)
    assert result.summary["false_alarms"] == summary["false_alarms"] == 0
    assert result.summary["max_abs_residual_before_onset_nm"] == pytest.approx(
        summary["max_abs_residual_before_onset_nm"], abs=1e-4)


def test_fixed_replay_within_the_compilers_bound(robot, simulated):
    path, table, summary = simulated
    result = replay(robot, read_log(path, robot), ObserverConfig.for_robot(robot), observer="fixed")
    assert result.summary["resampled_to_hz"] == 1000.0 and "resampled" in result.summary["note"]
    assert result.summary["within_bound"]
    bound = np.array(result.summary["error_bound_nm"])
    # against the simulated float run too: within the bound plus the input quantization's share
    assert np.all(np.max(np.abs(result.series["residual_nm"] - _residuals(table)), axis=0) < 2 * bound)
    assert abs(result.summary["first_alarm_s"] - summary["detection_time_s"]) <= 0.001 + 1e-9


def _resting_log(tmp_path, robot, steps_s, q0):
    """The arm holding still at ``q0`` against gravity, sampled at the given steps."""
    t = np.concatenate([[0.0], np.cumsum(steps_s)])
    current = Dynamics(robot).gravity(q0) / robot.torque_per_amp()
    n = len(t)
    return write_log(tmp_path / "rest.csv", t, np.tile(q0, (n, 1)), velocity_rad_s=np.zeros((n, 2)),
                     current_a=np.tile(current, (n, 1))), t


def test_variable_steps_are_integrated_exactly(tmp_path, robot):
    rng = np.random.default_rng(3)
    steps = rng.uniform(0.0007, 0.0088, 400)            # 0.7 … 8.8 ms, as the log
    path, _ = _resting_log(tmp_path, robot, steps, np.array([0.4, -0.3]))
    config = ObserverConfig.for_robot(robot, gain_per_s=25.0, threshold_nm=2.0).with_options(
        friction_compensation="none")
    log = read_log(path, robot)
    t, at = log.time_s, float(log.time_s[150])           # as written (9 digits)
    result = replay(robot, log, config, injection=Injection(2, "step", 3.0, at))
    expected = np.where(t > at, 3.0 * -np.expm1(-25.0 * np.clip(t - at, 0, None)), 0.0)
    # the closed form of the lag, to the rounding of the 9-digit CSV (currents, time stamps)
    assert np.max(np.abs(result.series["residual_nm"][:, 1] - expected)) < 1e-6
    assert np.max(np.abs(result.series["residual_nm"][:, 0])) < 1e-6
    first = t[np.argmax(expected > 2.0)]
    assert result.summary["detection_time_s"] == pytest.approx(first)
    assert result.summary["detection_delay_ms"] == pytest.approx((first - at) * 1e3, abs=1e-3)
    # the same log integrated as if it had one 1 ms step is wrong by far more than rounding
    uniform = write_log(tmp_path / "uniform.csv", np.arange(len(t)) * 1e-3, read_log(path, robot).position_rad,
                        velocity_rad_s=np.zeros((len(t), 2)), current_a=read_log(path, robot).current_a)
    wrong = replay(robot, read_log(uniform, robot), config, injection=Injection(2, "step", 3.0, 150e-3))
    assert np.max(np.abs(wrong.series["residual_nm"][:, 1] - expected)) > 0.5


def test_missing_velocities_are_estimated_from_positions(tmp_path, robot, simulated):
    path, table, summary = simulated
    q = np.column_stack([table["q_meas_j1_rad"], table["q_meas_j2_rad"]])
    current = np.column_stack([table["current_meas_j1_a"], table["current_meas_j2_a"]])
    bare = write_log(tmp_path / "bare.csv", table["t_s"], q, current_a=current)
    result = replay(robot, read_log(bare, robot), ObserverConfig.for_robot(robot))
    assert result.summary["velocity"] == "estimated"
    np.testing.assert_allclose(result.series["qd_est_rad_s"][1:], np.diff(q, axis=0) / 1e-3, rtol=1e-6, atol=1e-6)
    # count differences (one count per ms = 0.0153 rad/s steps) instead of the front end's
    # edge-timed estimate: a noisier momentum, the same detection within a few samples
    before = table["t_s"] < summary["collision_onset_s"]
    assert np.max(np.abs(result.series["residual_nm"] - _residuals(table))[before]) < 0.5
    assert result.summary["first_alarm_s"] == pytest.approx(summary["detection_time_s"], abs=0.005)


def test_joint_torques_in_place_of_currents(tmp_path, robot, simulated):
    path, table, summary = simulated
    q = np.column_stack([table["q_meas_j1_rad"], table["q_meas_j2_rad"]])
    qd = np.column_stack([table["qd_est_j1_rad_s"], table["qd_est_j2_rad_s"]])
    tau = np.column_stack([table["current_meas_j1_a"], table["current_meas_j2_a"]]) * robot.torque_per_amp()
    with_currents = replay(robot, read_log(path, robot), ObserverConfig.for_robot(robot))
    torque_log = read_log(write_log(tmp_path / "tau.csv", table["t_s"], q, velocity_rad_s=qd, torque_nm=tau), robot)
    torque_log = type(torque_log)(**{**vars(torque_log), "velocity_sampling": "mean"})
    result = replay(robot, torque_log, ObserverConfig.for_robot(robot))
    assert result.summary["torque_input"] == "joint torques"
    assert np.max(np.abs(result.series["residual_nm"] - with_currents.series["residual_nm"])) < 1e-6


def test_injection_shapes_and_parsing():
    step = parse_injection("joint=2,step=10,at=5.0", 6)
    assert step == Injection(2, "step", 10.0, 5.0)
    t = np.array([4.0, 5.0, 5.05, 5.2])
    np.testing.assert_allclose(step.torque_nm(t, 6)[:, 1], [0, 10, 10, 10])
    ramp = parse_injection("joint=1,ramp=-4,at=5,duration=0.1", 2)
    np.testing.assert_allclose(ramp.torque_nm(t, 2)[:, 0], [0, 0, -2, -4])
    pulse = parse_injection("joint=1,pulse=3,at=5,duration=0.1", 2)
    np.testing.assert_allclose(pulse.torque_nm(t, 2)[:, 0], [0, 3, 3, 0])
    for bad, message in (("joint=7,step=1,at=0", "joint 7; expected 1..6"), ("joint=1,at=0", "exactly one of"),
                         ("joint=1,ramp=1,at=0", "needs duration"), ("joint=1,step=x,at=0", "is not a number"),
                         ("joint=1,step=1", "needs joint"), ("joint=1,step=1,at=0,colour=2", "unknown keys")):
        with pytest.raises(ValueError, match=message):
            parse_injection(bad, 6)


def test_fixed_replay_runs_the_sigmoid_model(robot, simulated):
    """--friction sigmoid in the engine: the bit-exact replay against the float observer with the
    same model, within the compiler's bound."""
    path, _, _ = simulated
    result = replay(robot, read_log(path, robot), ObserverConfig.for_robot(robot, friction_kind="sigmoid"),
                    observer="fixed")
    assert result.summary["within_bound"] and result.summary["friction_kind"] == "sigmoid"
    assert 0 < max(result.summary["max_abs_error_vs_float_nm"]) <= max(result.summary["error_bound_nm"])


def test_injection_after_the_log_is_refused(tmp_path, robot):
    path, _ = _resting_log(tmp_path, robot, np.full(10, 0.001), np.array([0.1, 0.2]))
    with pytest.raises(ValueError, match="the log lasts"):
        replay(robot, read_log(path, robot), ObserverConfig.for_robot(robot), injection=Injection(1, "step", 1, 5.0))


def test_motion_dependent_thresholds(tmp_path, robot, simulated):
    path, table, summary = simulated
    log = read_log(path, robot)
    config = ObserverConfig.for_robot(robot)
    collision = np.array([[0.3, 0.5, 0.01], [0.2, 0.4, 0.01]])
    result = replay(robot, log, config, motion_thresholds=(0.5 * collision, collision))
    level = result.series["collision_threshold_nm"]
    expected = collision[:, 0] + collision[:, 1] * np.abs(result.series["qd_est_rad_s"]) \
        + collision[:, 2] * np.abs(result.series["tau_m_nm"])
    np.testing.assert_allclose(level, expected)
    flags = np.abs(result.series["residual_nm"]) > level
    flags[0] = False
    np.testing.assert_array_equal(result.series["collision_flag"], flags)
    # the engine computes the same thresholds in its program: its flags are the float comparison's
    # of its own residual wherever that is clear of the level by the threshold's bound
    fixed = replay(robot, log, config, observer="fixed", motion_thresholds=(0.5 * collision, collision))
    assert fixed.summary["within_bound"] and fixed.summary["motion_thresholds"]["collision"] == collision.tolist()
    level = fixed.series["collision_threshold_nm"]
    expected = collision[:, 0] + collision[:, 1] * np.abs(fixed.series["qd_est_rad_s"]) \
        + collision[:, 2] * np.abs(fixed.series["tau_m_nm"])
    np.testing.assert_allclose(level, expected)
    residual = np.abs(fixed.series["residual_nm"])
    margin = np.array(fixed.summary["threshold_error_bound_nm"]) + 1e-9      # the summary's rounding
    clear = np.abs(residual - level) > margin
    assert clear.mean() > 0.99 and fixed.series["collision_flag"].any()
    np.testing.assert_array_equal(fixed.series["collision_flag"][clear], (residual > level)[clear])
    assert fixed.summary["program_sha256"] != replay(robot, log, config, observer="fixed").summary["program_sha256"]


def test_estimated_velocity_is_the_step_mean():
    t = np.array([0.0, 0.001, 0.003])
    q = np.array([[0.0], [0.002], [0.004]])
    np.testing.assert_allclose(estimated_velocity(t, q)[:, 0], [2.0, 2.0, 1.0])
    assert math.isclose(estimated_velocity(t, q)[2, 0], 0.002 / 0.002)
