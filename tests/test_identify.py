"""host_tools.identify: friction (and armature) from collision-free logs, cross-validated."""

import tomllib
from pathlib import Path

import numpy as np
import pytest

from jointguard.host_tools.identify import identify, nonnegative_lstsq, write_robot_file
from jointguard.host_tools.logs import read_log, write_log
from jointguard.host_tools.plots import timeseries_columns
from jointguard.sim.closed_loop import PlantConfig, SimulationSettings, simulate
from jointguard.sim.dynamics import Dynamics
from jointguard.sim.friction import FrictionModel
from jointguard.sim.observer_config import ObserverConfig
from jointguard.sim.robot import load_robot
from jointguard.sim.robot_model import FrictionParams

UR10_DATA = Path(__file__).parent / "data" / "ur10-ext-observer"


@pytest.fixture(scope="module")
def robot():
    return load_robot("paper-2r")


def _synthetic_log(tmp_path, robot, friction: FrictionModel, armature_kgm2=None):
    """A smooth swing at variable steps whose motor torque is exactly M q̈ + C q̇ + g + τ_f
    (+ J_a q̈): what the observer's model explains up to the friction (and armature)."""
    rng = np.random.default_rng(7)
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.0008, 0.0015, 5000))])
    w = np.array([2.1, 2.9])
    q = np.array([0.3, -0.2]) + np.array([0.6, 0.5]) * np.sin(np.outer(t, w))
    qd = np.array([0.6, 0.5]) * w * np.cos(np.outer(t, w))
    qdd = -np.array([0.6, 0.5]) * w ** 2 * np.sin(np.outer(t, w))
    dyn = Dynamics(robot)
    tau = np.array([dyn.inverse_dynamics(a, b, c) for a, b, c in zip(q, qd, qdd)]) + friction.torque(qd)
    if armature_kgm2 is not None:
        tau = tau + armature_kgm2 * qdd
    return read_log(write_log(tmp_path / "swing.csv", t, q, velocity_rad_s=qd, torque_nm=tau), robot)


def test_recovers_known_paper_friction_and_armature(tmp_path, robot):
    truth = [FrictionParams(coulomb_nm=1.7, viscous_nm_s_rad=0.6, zero_velocity_band_rad_s=1e-3),
             FrictionParams(coulomb_nm=0.5, viscous_nm_s_rad=1.9, zero_velocity_band_rad_s=1e-3)]
    armature = np.array([0.02, 0.05])
    log = _synthetic_log(tmp_path, robot, FrictionModel.from_params(truth, "paper"), armature)
    config = ObserverConfig.for_robot(robot, gain_per_s=30.0, friction_kind="paper", rest_friction="model")
    result = identify(robot, [log], config, friction_kind="paper", armature=True)
    for fitted, true in zip(result.friction, truth):
        assert fitted.coulomb_nm == pytest.approx(true.coulomb_nm, rel=0.02)
        assert fitted.viscous_nm_s_rad == pytest.approx(true.viscous_nm_s_rad, rel=0.02)
    np.testing.assert_allclose(result.armature_kgm2, armature, rtol=0.05)
    # the robot carries it: n²·J_rotor grew by the armature
    added = np.array([j.reflected_inertia_kgm2 for j in result.robot.joints]) - \
        np.array([j.reflected_inertia_kgm2 for j in robot.joints])
    np.testing.assert_allclose(added, result.armature_kgm2, rtol=1e-9)
    held = result.validation
    assert all(i < 0.05 * nom for i, nom in zip(held["identified"]["rms_nm"], held["nominal"]["rms_nm"]))


def test_simulated_run_friction_closer_to_the_plants_truth(tmp_path, robot):
    """The plant's friction is the robot file's Stribeck model scaled (PlantConfig.friction_scale)
    with gear ripple, behind current loops and Hall noise; the fit must land nearer to it than
    the nominal model, and lower the held-back residual."""
    config = ObserverConfig.for_robot(robot, threshold_nm=1e6)
    run = simulate(SimulationSettings.for_robot(robot, scenario="free", observer_config=config, duration_s=12.0,
                                                seed=5, reaction="none"))
    names, table = timeseries_columns(run.series)
    path = tmp_path / "free.csv"
    np.savetxt(path, table, delimiter=",", header=",".join(names), comments="", fmt="%.9g")
    result = identify(robot, [read_log(path, robot)], config, friction_kind="stribeck")
    s_static, s_coulomb, s_viscous = PlantConfig().friction_scale
    for fitted, joint in zip(result.friction, robot.joints):
        nominal = joint.friction
        for name, scale in (("static_nm", s_static), ("coulomb_nm", s_coulomb), ("viscous_nm_s_rad", s_viscous)):
            true = scale * getattr(nominal, name)
            assert abs(getattr(fitted, name) - true) < abs(getattr(nominal, name) - true), name
    held = result.validation
    assert np.all(np.array(held["identified"]["rms_nm"]) < 0.7 * np.array(held["nominal"]["rms_nm"]))
    assert result.validation_samples == 12000 - int(round(12000 * 0.7))


def test_ur10_logs_identified_friction_beats_the_nominal_model():
    robot = load_robot(UR10_DATA / "ur10.toml")
    logs = [read_log(UR10_DATA / name, robot, "ur10-ext-observer") for name in ("no_torque.csv", "ur-static.csv")]
    config = ObserverConfig.for_robot(robot, gain_per_s=10.0)
    result = identify(robot, logs, config, friction_kind="paper")
    nominal, identified = result.validation["nominal"], result.validation["identified"]
    assert np.all(np.array(identified["rms_nm"]) < 0.5 * np.array(nominal["rms_nm"]))
    assert np.all(np.array(identified["max_nm"]) < np.array(nominal["max_nm"]))
    # the big joints carry tens of N·m of friction (the source's own model has ~10–21 N·m)
    assert result.friction[0].coulomb_nm > 5 and result.friction[1].coulomb_nm > 5


def test_written_robot_file_loads_with_the_identified_friction(tmp_path, robot):
    truth = [FrictionParams(coulomb_nm=1.0, viscous_nm_s_rad=1.0), FrictionParams(coulomb_nm=0.4, viscous_nm_s_rad=2.0)]
    log = _synthetic_log(tmp_path, robot, FrictionModel.from_params(truth, "paper"))
    config = ObserverConfig.for_robot(robot, gain_per_s=30.0, friction_kind="paper", rest_friction="model")
    result = identify(robot, [log], config, friction_kind="paper")
    from importlib import resources
    source = Path(str(resources.files("jointguard.sim.robots") / "paper-2r.toml"))
    out = write_robot_file(source, result, tmp_path / "identified.toml", note="test\nsecond line")
    again = load_robot(out)
    for joint, fitted in zip(again.joints, result.friction):
        assert joint.friction == fitted
    assert again.contact_points.keys() == robot.contact_points.keys()
    assert tomllib.loads(out.read_text())["observer"]["friction_kind"] == "paper"
    assert out.read_text().startswith("# test\n# second line\n")
    np.testing.assert_allclose(Dynamics(again).gravity([0.3, 0.2]), Dynamics(robot).gravity([0.3, 0.2]))


def test_bad_requests(tmp_path, robot):
    log = _synthetic_log(tmp_path, robot, FrictionModel.from_params([FrictionParams()] * 2, "paper"))
    config = ObserverConfig.for_robot(robot)
    with pytest.raises(ValueError, match="holdout"):
        identify(robot, [log], config, holdout=1.0)
    with pytest.raises(ValueError, match="friction kind"):
        identify(robot, [log], config, friction_kind="magic")
    with pytest.raises(ValueError, match="at least one log"):
        identify(robot, [], config)


def test_nonnegative_lstsq_drops_negative_coefficients():
    a = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    x = nonnegative_lstsq(a, np.array([1.0, -1.0, 0.0]))
    assert np.all(x >= 0) and x[1] == 0.0
    assert x[0] == pytest.approx(0.5)


def test_recovers_a_payload_the_model_lacks(tmp_path, robot):
    """A point payload on the last link that the robot file does not know (issue 15,
    ``--payload``): its mass and the friction come back together; the robot and the written
    robot file carry it, and the held-back residual drops."""
    truth = [FrictionParams(coulomb_nm=1.2, viscous_nm_s_rad=0.8, zero_velocity_band_rad_s=1e-3),
             FrictionParams(coulomb_nm=0.6, viscous_nm_s_rad=1.1, zero_velocity_band_rad_s=1e-3)]
    com = np.array([0.05, 0.02, 0.0])
    from jointguard.sim.robot_frames import with_payload
    loaded = with_payload(robot, 0.8, com)
    assert loaded.joints[-1].link.mass_kg == pytest.approx(robot.joints[-1].link.mass_kg + 0.8)
    log = _synthetic_log(tmp_path, loaded, FrictionModel.from_params(truth, "paper"))
    config = ObserverConfig.for_robot(robot, gain_per_s=30.0, friction_kind="paper", rest_friction="model")
    result = identify(robot, [log], config, friction_kind="paper", payload=True, payload_com_m=com)
    assert result.payload_kg == pytest.approx(0.8, rel=0.02)
    for fitted, true in zip(result.friction, truth):
        assert fitted.coulomb_nm == pytest.approx(true.coulomb_nm, rel=0.03, abs=0.02)
        assert fitted.viscous_nm_s_rad == pytest.approx(true.viscous_nm_s_rad, rel=0.03, abs=0.02)
    assert result.robot.joints[-1].link.mass_kg == pytest.approx(robot.joints[-1].link.mass_kg + result.payload_kg)
    without = identify(robot, [log], config, friction_kind="paper")
    held, unloaded = result.validation["identified"]["rms_nm"], without.validation["identified"]["rms_nm"]
    assert all(a < 0.2 * b for a, b in zip(held, unloaded)), (held, unloaded)
    # the written robot file's [payload] loads as the identified robot
    from importlib import resources
    source = Path(str(resources.files("jointguard.sim.robots") / "paper-2r.toml"))
    out = write_robot_file(source, result, tmp_path / "identified.toml")
    table = tomllib.loads(out.read_text())["payload"]
    assert table["mass_kg"] == pytest.approx(result.payload_kg) and table["com_m"] == pytest.approx(com.tolist())
    again = load_robot(out)
    np.testing.assert_allclose(again.joints[-1].link.inertia_kgm2, result.robot.joints[-1].link.inertia_kgm2)
    np.testing.assert_allclose(again.joints[-1].link.com_m, result.robot.joints[-1].link.com_m)


def test_bad_payload_table_is_refused(tmp_path):
    from importlib import resources
    from jointguard.sim.robot import RobotDescriptionError
    text = (resources.files("jointguard.sim.robots") / "paper-2r.toml").read_text()
    for table, message in (("[payload]\nmass_kg = -1.0\n", "mass_kg = -1.0"),
                           ("[payload]\nmass = 1.0\n", "expected mass_kg")):
        path = tmp_path / "arm.toml"
        path.write_text(text + "\n" + table)
        with pytest.raises(RobotDescriptionError, match=message):
            load_robot(path)
