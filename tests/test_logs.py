"""host_tools.logs: the log format, the column maps and the one-line errors for bad logs."""

from pathlib import Path

import numpy as np
import pytest

from jointguard.host_tools.logs import COLUMN_MAPS, LogError, read_log, write_log
from jointguard.sim.robot import load_robot

UR10_DATA = Path(__file__).parent / "data" / "ur10-ext-observer"


@pytest.fixture(scope="module")
def robot():
    return load_robot("paper-2r")


def _native(tmp_path, text: str) -> Path:
    path = tmp_path / "log.csv"
    path.write_text(text)
    return path


GOOD = "t_s,q_j1_rad,q_j2_rad,current_j1_a,current_j2_a\n0,0.1,0.2,1,2\n0.002,0.11,0.21,1.5,2.5\n0.005,0.12,0.2,1,2\n"


def test_native_format_reads_values_and_units(tmp_path, robot):
    log = read_log(_native(tmp_path, GOOD), robot)
    assert log.samples == 3 and log.n_dof == 2
    np.testing.assert_allclose(log.steps_s, [0.002, 0.003])
    assert log.velocity_rad_s is None and log.torque_nm is None
    np.testing.assert_allclose(log.position_rad[1], [0.11, 0.21])
    # τ_m = n·T_c·i from the robot's drive data
    np.testing.assert_allclose(log.motor_torque_nm(robot)[0], robot.torque_per_amp() * [1, 2])


def test_joint_torques_and_velocities(tmp_path, robot):
    text = "t_s,q_j1_rad,q_j2_rad,qd_j1_rad_s,qd_j2_rad_s,tau_j1_nm,tau_j2_nm\n0,0,0,1,2,3,4\n1,0,0,1,2,3,4\n"
    log = read_log(_native(tmp_path, text), robot)
    assert log.velocity_sampling == "point" and log.current_a is None
    np.testing.assert_allclose(log.motor_torque_nm(robot), [[3, 4], [3, 4]])


def test_timeseries_names_pick_what_the_observer_saw(tmp_path, robot):
    # q_true and current_true must not be taken for the measurements
    text = ("t_s,q_true_j1_rad,q_true_j2_rad,q_meas_j1_rad,q_meas_j2_rad,qd_est_j1_rad_s,qd_est_j2_rad_s,"
            "current_true_j1_a,current_true_j2_a,current_meas_j1_a,current_meas_j2_a,tau_ext_true_j1_nm,"
            "tau_ext_true_j2_nm\n0,9,9,1,2,0,0,9,9,3,4,9,9\n0.001,9,9,1,2,0,0,9,9,3,4,9,9\n")
    log = read_log(_native(tmp_path, text), robot)
    assert log.columns["position"] == ["q_meas_j1_rad", "q_meas_j2_rad"]
    assert log.velocity_sampling == "mean"
    np.testing.assert_allclose(log.current_a[0], [3, 4])
    assert log.torque_nm is None


def test_ur10_builtin_map():
    log = read_log(UR10_DATA / "no_torque.csv", None, "ur10-ext-observer")
    assert log.samples == 531 and log.n_dof == 6
    assert 0.0099 < log.steps_s.min() and log.steps_s.max() < 0.0121
    assert np.abs(log.velocity_rad_s).max() == pytest.approx(1.0643, abs=1e-3)
    assert COLUMN_MAPS["ur10-ext-observer"].current == tuple(range(13, 19))


def test_column_map_from_toml(tmp_path, robot):
    (tmp_path / "map.toml").write_text('[log]\nheader = false\ndelimiter = ";"\ntime = 0\nposition = [2, 1]\n'
                                       'torque = [3, 4]\ntime_scale_s = 0.001\n')
    path = tmp_path / "log.csv"
    path.write_text("0;1;2;3;4\n5;1;2;3;4\n")
    log = read_log(path, robot, str(tmp_path / "map.toml"))
    np.testing.assert_allclose(log.time_s, [0, 0.005])
    np.testing.assert_allclose(log.position_rad[0], [2, 1])


def test_write_log_round_trip(tmp_path, robot):
    t = np.array([0.0, 0.0013, 0.004])
    q = np.array([[0.1, 0.2], [0.2, 0.3], [0.3, 0.4]])
    path = write_log(tmp_path / "w.csv", t, q, velocity_rad_s=q * 2, torque_nm=q * 3)
    log = read_log(path, robot)
    np.testing.assert_allclose(log.time_s, t)
    np.testing.assert_allclose(log.torque_nm, q * 3)


@pytest.mark.parametrize("text, message", [
    ("t_s,q_j1_rad,q_j2_rad\n0,0,0\n1,0,0\n", "neither motor currents"),
    ("t_s,q_j1_rad,q_j3_rad,current_j1_a,current_j3_a\n0,0,0,0,0\n1,0,0,0,0\n", "column 'q_j2_rad' missing"),
    ("t_s,q_j1_rad,q_j2_rad,current_j1_a\n0,0,0,0\n1,0,0,0\n", "'current_j2_a' missing"),
    ("q_j1_rad,q_j2_rad,current_j1_a,current_j2_a\n0,0,0,0\n1,0,0,0\n", "no time column 't_s'"),
    (GOOD.replace("0.11,", "nan,"), "row 3, q_j1_rad (position of joint 1): 'nan' is not a finite number"),
    (GOOD.replace("0.11,", "abc,"), "row 3, q_j1_rad (position of joint 1): 'abc'"),
    (GOOD.replace("0.005,", "0.002,"), "row 4, t_s: time stamp 0.002 s repeats"),
    (GOOD.replace("0.005,", "0.001,"), "row 4, t_s: time stamp 0.001 s goes back"),
    (GOOD.replace("1.5,2.5", "1.5"), "row 3 has 4 columns; expected at least 5"),
    ("t_s,q_j1_rad,current_j1_a\n0,0,0\n1,0,0\n", "1 joints in the log; the robot 'paper-2r' has 2"),
])
def test_bad_logs_name_row_and_column(tmp_path, robot, text, message):
    with pytest.raises(LogError) as info:
        read_log(_native(tmp_path, text), robot)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_bad_column_maps(tmp_path, robot):
    with pytest.raises(LogError, match="neither a built-in map"):
        read_log(_native(tmp_path, GOOD), robot, "no-such-map")
    (tmp_path / "m.toml").write_text("[log]\nposition = [1]\ncurrent = [2]\ntorque = [3]\n")
    with pytest.raises(LogError, match="both 'current' and 'torque'"):
        read_log(_native(tmp_path, GOOD), robot, str(tmp_path / "m.toml"))
    (tmp_path / "m.toml").write_text("[log]\nposition = [1]\ncurrent = [2]\ncolour = 3\n")
    with pytest.raises(LogError, match="unknown keys"):
        read_log(_native(tmp_path, GOOD), robot, str(tmp_path / "m.toml"))
