"""jointguard replay / identify / calibrate --log: exit codes, outputs, one-line errors."""

import json
from pathlib import Path

import numpy as np
import pytest

from jointguard.cli import main
from jointguard.sim.robot import load_robot

UR10 = Path(__file__).parent / "data" / "ur10-ext-observer"
UR10_ARGS = ["--robot", str(UR10 / "ur10.toml"), "--columns", "ur10-ext-observer"]


def test_replay_ur10_with_injection_writes_the_run_files(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["replay", *UR10_ARGS, "--log", str(UR10 / "no_torque.csv"), "--gain", "10", "--threshold", "80",
                 "--inject", "joint=3,step=-120,at=4.0", "--out", str(out), "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["samples"] == 531 and summary["velocity"] == "logged (point)"
    assert summary["detected"] and 0 < summary["detection_delay_ms"] < 200
    assert summary["false_alarms"] == 0
    assert {p.name for p in out.iterdir()} == {"timeseries.csv", "summary.json", "residual.png"}
    header = (out / "timeseries.csv").read_text().splitlines()[0].split(",")
    assert header[:2] == ["t_s", "q_meas_j1_rad"] and "tau_inj_j3_nm" in header
    table = np.genfromtxt(out / "timeseries.csv", delimiter=",", names=True)
    assert table["tau_inj_j3_nm"].min() == -120 and table.shape[0] == 531


def test_replay_fixed_says_it_resampled(capsys):
    code = main(["replay", *UR10_ARGS, "--log", str(UR10 / "3times.csv"), "--observer", "fixed", "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["resampled_to_hz"] == 1000.0 and summary["within_bound"]


def test_bad_log_exits_2_with_one_line(tmp_path, capsys):
    path = tmp_path / "bad.csv"
    path.write_text("t_s,q_j1_rad,q_j2_rad,current_j1_a,current_j2_a\n0,0,0,0,0\n0.001,0,nan,0,0\n")
    assert main(["replay", "--robot", "paper-2r", "--log", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "row 3, q_j2_rad (position of joint 2)" in err
    assert main(["replay", "--robot", "paper-2r", "--log", str(UR10 / "3times.csv"), "--columns",
                 "ur10-ext-observer"]) == 2
    assert "6 joints in the log; the robot 'paper-2r' has 2" in capsys.readouterr().err
    assert main(["replay", "--robot", "paper-2r", "--log", str(tmp_path / "none.csv")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_identify_writes_a_loadable_robot_file(tmp_path, capsys):
    out = tmp_path / "ur10-identified.toml"
    code = main(["identify", *UR10_ARGS, "--log", str(UR10 / "no_torque.csv"), str(UR10 / "ur-static.csv"),
                 "--gain", "10", "--friction", "paper", "--payload", "--out", str(out)])
    assert code == 0
    text = capsys.readouterr().out
    assert "identified rms" in text and f"wrote {out}" in text and "payload: " in text
    robot = load_robot(out)
    assert robot.joints[0].friction.coulomb_nm > 5
    assert robot.observer_options.get("friction_kind") == "paper"
    # the payload fit (a point mass at the last link's origin) is in the file and in the model
    import tomllib
    payload = tomllib.loads(out.read_text())["payload"]
    assert payload["mass_kg"] >= 0 and payload["com_m"] == [0.0, 0.0, 0.0]
    nominal = load_robot(UR10 / "ur10.toml")
    assert robot.joints[-1].link.mass_kg == pytest.approx(nominal.joints[-1].link.mass_kg + payload["mass_kg"])
    assert main(["identify", *UR10_ARGS, "--log", str(UR10 / "none.csv"), "--payload-com", "1,2"]) == 2
    assert "--payload-com '1,2'; expected X,Y,Z in m" in capsys.readouterr().err


def test_calibrate_from_logs_with_motion_thresholds(tmp_path, capsys):
    motion = tmp_path / "motion.toml"
    code = main(["calibrate", *UR10_ARGS, "--log", str(UR10 / "no_torque.csv"), "--gain", "10",
                 "--motion", str(motion)])
    assert code == 0
    text = capsys.readouterr().out
    assert "[observer]" in text and "collision_threshold_nm = [" in text and motion.is_file()
    code = main(["replay", *UR10_ARGS, "--log", str(UR10 / "no_torque.csv"), "--gain", "10",
                 "--motion-thresholds", str(motion), "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["false_alarms"] == 0 and len(summary["motion_thresholds"]["collision"]) == 6
    # the engine computes the same thresholds (issue 15): the fixed-point replay takes them too
    code = main(["replay", *UR10_ARGS, "--log", str(UR10 / "no_torque.csv"), "--gain", "10", "--observer", "fixed",
                 "--motion-thresholds", str(motion), "--json"])
    assert code == 0
    fixed = json.loads(capsys.readouterr().out)
    assert fixed["within_bound"] and fixed["motion_thresholds"] == summary["motion_thresholds"]
    assert len(fixed["threshold_error_bound_nm"]) == 6
    assert main(["calibrate", "--robot", "paper-2r", "--motion", str(motion)]) == 2
    assert "--motion needs --log" in capsys.readouterr().err
