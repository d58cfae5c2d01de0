"""host_tools.thresholds: thresholds from collision-free logs, fixed and motion-dependent."""

from pathlib import Path

import numpy as np
import pytest

from jointguard.host_tools.logs import read_log
from jointguard.host_tools.replay import replay
from jointguard.host_tools.thresholds import (calibrate_from_logs, fit_motion_thresholds, read_motion_thresholds,
                                              write_motion_thresholds)
from jointguard.sim.closed_loop import CALIBRATION_MARGINS
from jointguard.sim.observer import motion_threshold_nm
from jointguard.sim.observer_config import ObserverConfig
from jointguard.sim.robot import load_robot

UR10_DATA = Path(__file__).parent / "data" / "ur10-ext-observer"


@pytest.fixture(scope="module")
def ur10():
    robot = load_robot(UR10_DATA / "ur10.toml")
    logs = [read_log(UR10_DATA / name, robot, "ur10-ext-observer") for name in ("no_torque.csv", "3times.csv")]
    return robot, logs


def test_fixed_levels_follow_the_margin_rule(ur10):
    robot, logs = ur10
    config = ObserverConfig.for_robot(robot, gain_per_s=10.0)
    result = calibrate_from_logs(robot, logs, config)
    peak = np.max([np.abs(replay(robot, log, config).series["residual_nm"]).max(axis=0) for log in logs], axis=0)
    np.testing.assert_allclose(result["max_abs_residual_nm"], peak, atol=1e-4)
    np.testing.assert_allclose(result["contact_threshold_nm"], CALIBRATION_MARGINS[0] * peak, atol=2e-3)
    np.testing.assert_allclose(result["collision_threshold_nm"], CALIBRATION_MARGINS[1] * peak, atol=2e-3)
    assert result["samples"] == sum(log.samples - 1 for log in logs)
    # replayed with those levels, the calibration logs raise no alarm
    calibrated = config.with_options(contact_threshold_nm=tuple(result["contact_threshold_nm"]),
                                     collision_threshold_nm=tuple(result["collision_threshold_nm"]))
    assert all(replay(robot, log, calibrated).summary["false_alarms"] == 0 for log in logs)


def test_motion_fit_finds_a_tight_envelope():
    rng = np.random.default_rng(1)
    v = rng.uniform(-1, 1, (2000, 2))
    tau = rng.uniform(-20, 20, (2000, 2))
    true = np.array([[0.4, 2.0, 0.0], [0.2, 0.0, 0.05]])
    level = true[:, 0] + true[:, 1] * np.abs(v) + true[:, 2] * np.abs(tau)
    r = level * rng.uniform(0.0, 1.0, (2000, 2)) * rng.choice([-1, 1], (2000, 2))
    r[:20] = level[:20]                 # some samples on the envelope itself
    contact, collision = fit_motion_thresholds(r, v, tau)
    envelope = collision / CALIBRATION_MARGINS[1]
    fitted = motion_threshold_nm(envelope, v, tau)
    assert np.all(np.abs(r) <= fitted + 1e-12)                       # covers every sample
    assert np.all(fitted.mean(axis=0) <= 1.05 * level.mean(axis=0))  # about as tight as the truth
    assert np.all(fitted.mean(axis=0) < 0.7 * np.abs(r).max(axis=0))  # far below the fixed level
    np.testing.assert_allclose(contact / CALIBRATION_MARGINS[0], envelope)


def test_motion_thresholds_envelope_every_sample_and_sit_below_the_fixed_level(ur10, tmp_path):
    robot, logs = ur10
    config = ObserverConfig.for_robot(robot, gain_per_s=10.0)
    result = calibrate_from_logs(robot, logs, config, motion=True)
    collision = np.array(result["motion_collision"])
    assert collision.shape == (6, 3) and np.all(collision >= 0) and np.all(collision[:, 0] > 0)
    motion = (np.array(result["motion_contact"]), collision)
    for log in logs:
        run = replay(robot, log, config, motion_thresholds=motion)
        series = run.series
        envelope = motion_threshold_nm(collision, series["qd_est_rad_s"], series["tau_m_nm"]) / CALIBRATION_MARGINS[1]
        assert np.all(np.abs(series["residual_nm"][1:]) <= envelope[1:] + 1e-4)
        assert run.summary["false_alarms"] == 0
    assert any(share > 0.5 for share in result["motion_below_fixed_share"])
    path = write_motion_thresholds(tmp_path / "motion.toml", result)
    contact, again = read_motion_thresholds(path, 6)
    np.testing.assert_allclose(again, collision)
    np.testing.assert_allclose(contact, result["motion_contact"])
    # the commented [observer] form, pasted into a robot file, is the same configuration
    import tomllib
    pasted = tomllib.loads("\n".join(line[4:] for line in path.read_text().splitlines() if line.startswith("#   ")))
    assert config.with_options(**{key: tuple(tuple(v) if isinstance(v, list) else v for v in value)
                                  for key, value in pasted.items()}) \
        == config.with_motion_thresholds(contact, again)


def test_motion_threshold_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_motion_thresholds(tmp_path / "none.toml", 2)
    path = tmp_path / "m.toml"
    path.write_text("[motion_thresholds]\ncontact = [[1, 0, 0]]\ncollision = [[1, 0, 0]]\n")
    with pytest.raises(ValueError, match=r"expected \(2, 3\)"):
        read_motion_thresholds(path, 2)
    path.write_text("[other]\n")
    with pytest.raises(ValueError, match="expected a \\[motion_thresholds\\] table"):
        read_motion_thresholds(path, 2)
