"""sim.observer_config: one observer configuration, and the same program from every command."""

import json

import pytest

from jointguard.cli import main
from jointguard.sim.observer_config import DEFAULTS, ObserverConfig
from jointguard.sim.robot import load_robot


def test_defaults_and_robot_file_and_overrides():
    robot = load_robot("paper-2r")
    config = ObserverConfig.for_robot(robot)
    # the robot file stores calibrated thresholds; the rest are the one set of defaults
    assert config.contact_threshold_nm == tuple(robot.contact_threshold_nm)
    assert config.collision_threshold_nm == tuple(robot.collision_threshold_nm)
    assert config.friction_kind == DEFAULTS["friction_kind"] and config.rest_friction == DEFAULTS["rest_friction"]
    assert config.integration == DEFAULTS["integration"] and config.update_hz == DEFAULTS["update_hz"]
    assert config.friction == tuple(j.friction for j in robot.joints)
    tuned = ObserverConfig.for_robot(robot, gain_per_s=25.0, threshold_nm=3.0, friction_kind="paper",
                                     rest_friction="model", integration="euler")
    assert tuned.gain_per_s == (25.0, 25.0)
    assert tuned.collision_threshold_nm == (3.0, 3.0) and tuned.contact_threshold_nm == (1.5, 1.5)
    assert (tuned.friction_kind, tuned.rest_friction, tuned.integration) == ("paper", "model", "euler")
    assert tuned.sample_period_s == pytest.approx(1e-3)


def test_robot_without_stored_thresholds_uses_the_coulomb_rule():
    from dataclasses import replace
    robot = replace(load_robot("paper-2r"), contact_threshold_nm=None, collision_threshold_nm=None)
    config = ObserverConfig.for_robot(robot)
    coulomb = [max(j.friction.coulomb_nm, 0.1) for j in robot.joints]
    assert config.collision_threshold_nm == pytest.approx([DEFAULTS["collision_per_coulomb"] * c for c in coulomb])
    assert config.contact_threshold_nm == pytest.approx(
        [DEFAULTS["contact_fraction"] * c for c in config.collision_threshold_nm])


@pytest.mark.parametrize("options, message", [
    ({"gain_per_s": 0.0}, "gain 0.0; expected a positive number of 1/s"),
    ({"threshold_nm": -1.0}, "threshold -1.0; expected a positive torque in N·m"),
    ({"friction_kind": "magic"}, "friction kind 'magic'; expected one of paper, stribeck, sigmoid"),
    ({"rest_friction": "glue"}, "rest friction 'glue'; expected one of model, stiction"),
    ({"integration": "rk4"}, "integration 'rk4'; expected one of exact, euler"),
    ({"update_hz": 0.0}, "update_hz = 0.0; expected a rate > 0 Hz"),
    ({"contact_threshold_nm": [5.0, 5.0], "collision_threshold_nm": [1.0, 1.0]}, "thresholds out of order"),
    ({"gain_per_s": [1.0, 2.0, 3.0]}, "expected one value or 2"),
])
def test_bad_options_are_refused_by_name(options, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        ObserverConfig.for_robot(load_robot("paper-2r"), **options)


def _cli_json(argv, capsys) -> dict:
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def _hashes(robot_name, options, tmp_path, capsys, monkeypatch, *, with_verify: bool) -> dict:
    """program_sha256 and cycles_per_update as simulate (fixed), verify, hdl export and hdl report print them."""
    out = {}
    run = _cli_json(["simulate", "--robot", robot_name, "--scenario", "paper-sheet", "--observer", "fixed",
                     "--duration", "0.02", "--json", *options], capsys)
    out["simulate"] = (run["program_sha256"], run["cycles_per_update"])
    if with_verify:
        # the Amaranth simulator: a CXXRTL model of each program would be compiled first (~1 min)
        report = _cli_json(["verify", "--robot", robot_name, "--updates", "20", "--simulator", "amaranth", "--json",
                            *options], capsys)
        out["verify"] = (report["program_sha256"], report["cycles_per_update"])
    assert main(["hdl", "export", "--robot", robot_name, "--out", str(tmp_path / "v"), *options]) == 0
    capsys.readouterr()
    design = json.loads(next((tmp_path / "v").glob("*.json")).read_text())
    out["export"] = (design["program_sha256"], design["cycles_per_update"])
    # the report's design is built for real; only the external tools' run is replaced
    from jointguard.host_tools import report as report_module

    def fake_flow(source, top, work, **kw):
        assert source.exists() and top in source.read_text() and kw["device"] == "25k"
        return {"luts": 1, "ffs": 1, "multipliers": 1, "brams": 1, "fmax_mhz": 60.0,
                "available": {"luts": 24288, "ffs": 24288, "multipliers": 28, "brams": 56},
                "clocks": {}, "critical_path": None, "meets_timing": True, "yosys_cells": {}, "tool_time_s": {},
                "synthesis": "fake"}
    monkeypatch.setattr(report_module, "run_flow", fake_flow)
    report = _cli_json(["hdl", "report", "--robot", robot_name, "--json", *options], capsys)
    out["report"] = (report["program_sha256"], report["cycles_per_update"])
    return out


@pytest.mark.parametrize("robot_name, options, with_verify", [
    # the default options of each robot: the same commands as with an option (slow: ~15-20 s each)
    pytest.param("paper-2r", [], True, marks=pytest.mark.slow),
    ("paper-2r", ["--gain", "25"], True),
    pytest.param("ur5", [], False, marks=pytest.mark.slow),
    ("ur5", ["--gain", "25"], False),
])
def test_every_command_builds_the_same_program(robot_name, options, with_verify, tmp_path, capsys, monkeypatch):
    got = _hashes(robot_name, options, tmp_path, capsys, monkeypatch, with_verify=with_verify)
    assert len(set(got.values())) == 1, got
    sha, cycles = next(iter(got.values()))
    assert len(sha) == 64 and cycles > 0


def test_the_gain_changes_the_program():
    """--gain is not ignored by the program the commands share (they build it as here: the
    parametrized test above shows every command's program is this one)."""
    from jointguard.host_tools.compiler import compile_observer
    robot = load_robot("paper-2r")
    default = compile_observer(robot, ObserverConfig.for_robot(robot)).sha256
    tuned = compile_observer(robot, ObserverConfig.for_robot(robot, gain_per_s=25.0)).sha256
    assert default != tuned


@pytest.mark.slow
def test_ur5_verify_builds_the_same_program(tmp_path, capsys, monkeypatch):
    got = _hashes("ur5", ["--gain", "25"], tmp_path, capsys, monkeypatch, with_verify=True)
    assert len(set(got.values())) == 1, got


# ------------------------------------------------------------------ motion-dependent thresholds (issue 15)

#: The defaults' programs before the motion-dependent thresholds and the sigmoid were added to
#: the compiler: fixed thresholds must keep them bit for bit (change only on purpose).
DEFAULT_PROGRAM_SHA256 = {
    "paper-2r": "bb0c950a31a60477fca52f81361d8fb92bc12e581b6d7586d242e57e5792bfc6",
}


def test_fixed_thresholds_keep_the_default_program():
    from jointguard.host_tools.compiler import compile_observer
    robot = load_robot("paper-2r")
    config = ObserverConfig.for_robot(robot)
    assert config.motion_thresholds is None and config.contact_threshold_motion == ()
    assert compile_observer(robot, config).sha256 == DEFAULT_PROGRAM_SHA256["paper-2r"]
    zero = ObserverConfig.for_robot(robot, motion_thresholds=(
        [[c, 0.0, 0.0] for c in config.contact_threshold_nm], [[c, 0.0, 0.0] for c in config.collision_threshold_nm]))
    assert zero == config


def _robot_file(tmp_path, lines: str):
    from importlib import resources
    text = (resources.files("jointguard.sim.robots") / "paper-2r.toml").read_text()
    path = tmp_path / "arm.toml"
    path.write_text(text.replace("gain_per_s = 60.0\n", "gain_per_s = 60.0\n" + lines, 1))
    return path


def test_motion_slopes_from_the_robot_file_and_the_override(tmp_path):
    path = _robot_file(tmp_path, "contact_threshold_motion = [[0.1, 0.01], [0.2, 0]]\n"
                                 "collision_threshold_motion = [[0.2, 0.02], [0.4, 0.01]]\n")
    robot = load_robot(path)
    config = ObserverConfig.for_robot(robot)
    contact, collision = config.motion_thresholds
    assert contact.tolist() == [[0.416, 0.1, 0.01], [0.245, 0.2, 0.0]]
    assert collision.tolist() == [[0.512, 0.2, 0.02], [0.301, 0.4, 0.01]]
    assert config.threshold_slopes("collision", 1) == (0.4, 0.01)
    # the explicit override (calibrate --log --motion's coefficients) wins, c0 included
    tuned = ObserverConfig.for_robot(robot, motion_thresholds=([[1, 0, 0.5], [1, 0, 0]], [[2, 0, 1], [2, 0, 0]]))
    assert tuned.collision_threshold_nm == (2.0, 2.0) and tuned.collision_threshold_motion == ((0.0, 1.0), (0.0, 0.0))
    # the float observer built from the configuration compares with the same levels
    from jointguard.sim.dynamics import Dynamics
    from jointguard.sim.observer import MomentumObserver
    observer = MomentumObserver.from_config(robot, Dynamics(robot), config)
    assert observer.motion_thresholds[1].tolist() == collision.tolist()


@pytest.mark.parametrize("lines, message", [
    ("contact_threshold_motion = [[0.1, -1], [0, 0]]\n", r"contact_threshold_motion = \[\[0.1, -1\], \[0, 0\]\]; expected "
                                                         "one \\[c1, c2\\] pair of numbers >= 0 per joint"),
    ("collision_threshold_motion = [0.1, 0.2]\n", "collision_threshold_motion = \\[0.1, 0.2\\]; expected one"),
])
def test_bad_motion_slopes_in_the_robot_file(tmp_path, lines, message):
    from jointguard.sim.robot import RobotDescriptionError
    with pytest.raises(RobotDescriptionError, match=message):
        load_robot(_robot_file(tmp_path, lines))


def test_bad_motion_slopes_are_refused_by_name():
    robot = load_robot("paper-2r")
    config = ObserverConfig.for_robot(robot)
    with pytest.raises(ValueError, match=r"contact_threshold_motion = \[\[0.1, 0.0\]\]; expected 2 pairs"):
        config.with_options(contact_threshold_motion=((0.1, 0.0),))
    with pytest.raises(ValueError, match="motion-threshold slopes out of order on joint"):
        config.with_options(contact_threshold_motion=((0.2, 0.0), (0.0, 0.0)),
                            collision_threshold_motion=((0.1, 0.0), (0.0, 0.0)))
    with pytest.raises(ValueError, match=r"collision motion-threshold coefficients .*; expected \(2, 3\)"):
        config.with_motion_thresholds([[1, 0, 0], [1, 0, 0]], [[0, 0, 0], [1, 0, 0]])
