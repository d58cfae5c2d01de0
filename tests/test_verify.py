"""host_tools.verify: the whole FPGA top (device models → front end → engine → joint control)
vs its bit-exact model vs the float reference."""

import pytest

from jointguard.host_tools.verify import simulation_clock_hz, verify
from jointguard.sim.robot import load_robot


#: The short stream of the default suite (the whole top in the Amaranth simulator, the slow side).
SHORT_UPDATES, SHORT_SEED = 20, 3


@pytest.fixture(scope="module")
def short_stream():
    """One verify run of paper-2r in the Amaranth simulator, shared by the tests that read it."""
    return verify(load_robot("paper-2r"), updates=SHORT_UPDATES, seed=SHORT_SEED, simulator="amaranth")


def test_paper_2r_short_stream(short_stream):
    report = dict(short_stream)
    assert report["updates"] == SHORT_UPDATES
    assert report["hdl_vs_model_mismatches"] == 0
    assert report["within_bound"]
    assert max(report["max_abs_error_vs_float_nm"]) <= 0.01
    # 20 updates end before the obstacle: no detection anywhere, so nothing to agree on
    assert report["first_detection_update"] == {"hdl": None, "model": None, "float": None}
    assert report["detection_agreement"] is False
    assert report["adc_timing_violations"] == 0
    assert report["cycles_per_update"] <= 2500 and report["update_rate_hz"] >= 20e3


@pytest.mark.slow
def test_paper_2r_with_a_collision():
    report = verify(load_robot("paper-2r"), updates=300, seed=0)
    assert report["hdl_vs_model_mismatches"] == 0 and report["within_bound"]
    assert report["first_detection_update"]["hdl"] is not None and report["detection_agreement"]


@pytest.mark.slow
def test_ur5_stream():
    report = verify(load_robot("ur5"), updates=60, seed=1)
    assert report["hdl_vs_model_mismatches"] == 0 and report["within_bound"]
    assert report["cycles_per_update"] <= 5000


def test_too_few_updates_refused():
    with pytest.raises(ValueError, match="--updates 5"):
        verify(load_robot("paper-2r"), updates=5)


def test_simulation_clock_fits_the_update_path():
    """The reduced clock leaves the top's update path (observer + the controller's bound) room
    in the period; a clock too slow for it is refused by the top's check, naming the cycles."""
    robot = load_robot("paper-2r")
    clock = simulation_clock_hz(robot, 904 + 484, 1000.0)
    assert clock % 100_000 == 0 and (904 + 484 + 4) * 1000 < clock <= 2_000_000
    assert simulation_clock_hz(robot, 904 + 484, 1000.0, peak_counts_s=1e6) == 4_000_000
    with pytest.raises(ValueError, match="update path needs"):
        verify(robot, updates=20, clock_hz=1_000_000)


@pytest.mark.slow
def test_an_unseen_urdf_arm_verifies_with_no_code_change():
    from jointguard.sim.robot import example_robot_data_dir, robot_from_urdf
    robot = robot_from_urdf(example_robot_data_dir() / "so_arm_description/urdf/so100.urdf")
    report = verify(robot, updates=30)
    assert report["hdl_vs_model_mismatches"] == 0 and report["within_bound"]


def test_cxxrtl_gives_the_amaranth_simulators_report(short_stream):
    """``--simulator cxxrtl`` (the command line's default where g++ exists) runs the same
    top, device models and comparison: the same report, update for update."""
    amaranth = dict(short_stream)
    compiled = verify(load_robot("paper-2r"), updates=SHORT_UPDATES, seed=SHORT_SEED, simulator="cxxrtl")
    assert amaranth.pop("simulator") == "amaranth" and compiled.pop("simulator") == "cxxrtl"
    assert compiled == amaranth


@pytest.mark.slow
def test_panda_disturbance_beyond_the_clamp_is_reported_not_a_mismatch():
    """The 7-DOF Panda (example-robot-data, default drives): its loop chatters at the current
    limit and the float reference's disturbance leaves the program's ±τ_clamp.  verify counts
    those updates and compares within the bound plus the clamp's allowance (it exited 1 before)."""
    from jointguard.sim.robot import example_robot_data_dir, robot_from_urdf
    robot = robot_from_urdf(example_robot_data_dir() / "panda_description/urdf/panda.urdf")
    report = verify(robot, updates=30, simulator="cxxrtl")
    assert report["hdl_vs_model_mismatches"] == 0 and report["within_bound"]
    assert report["disturbance_outside_clamp_updates"] > 0
    beyond = [e > b for e, b in zip(report["max_abs_error_vs_float_nm"], report["error_bound_nm"])]
    assert any(beyond) and all(a > 0 for a, out in zip(report["max_clamp_allowance_nm"], beyond) if out)
