"""host_tools.loop_observers (through host_tools.runs): the bit-exact observer closes the loop like the float one."""

import numpy as np

from jointguard.host_tools.loop_observers import front_end_codes
from jointguard.host_tools.runs import simulate_run
from jointguard.sim.closed_loop import SimulationSettings
from jointguard.sim.robot import load_robot
from jointguard.sim.sensors import CurrentDecoder


def test_fixed_point_loop_behaves_like_the_float_loop():
    """``--observer fixed`` runs the bit-exact observer and the FPGA's controller (bit-exact):
    the experiment's outcome and its figures match the float loop's."""
    robot = load_robot("paper-2r")
    runs = {kind: simulate_run(SimulationSettings.for_robot(robot, scenario="paper-sheet", observer=kind))
            for kind in ("float", "fixed")}
    fixed, float_ = runs["fixed"].summary, runs["float"].summary
    assert fixed["controller"] == "fpga" and float_["controller"] == "float"
    assert fixed["detected"] and fixed["sheet_torn"] is False and fixed["false_alarms"] == 0
    assert abs(fixed["detection_delay_ms"] - float_["detection_delay_ms"]) <= 1.0
    assert np.allclose(fixed["max_abs_residual_before_onset_nm"], float_["max_abs_residual_before_onset_nm"],
                       atol=0.05)
    # the FPGA controller tracks the quintic: within 10 mrad before the contact
    series = runs["fixed"].series
    before = series["t_s"] < fixed["collision_onset_s"]
    assert np.abs(series["q_ref_rad"][before] - series["q_true_rad"][before]).max() < 0.01
    # zero-g holds the arm floating once it has backed off: no drift (stiction > model error)
    settled = series["t_s"] > fixed["detection_time_s"] + 1.0
    assert np.abs(series["qd_true_rad_s"][settled]).max() < 1e-3


def test_front_end_codes_match_the_nominal_decoder():
    robot = load_robot("paper-2r")
    codes = [100, 2048]
    currents, velocities = front_end_codes(robot, codes, [0.5, -0.25])
    expected = CurrentDecoder.from_robot(robot).current(codes)
    assert np.array(currents) * 2.0 ** -11 == __import__("pytest").approx(expected, abs=2.0 ** -11)
    cps = 0.5 * robot.joints[0].counts_per_joint_rev / (2 * np.pi)
    assert abs(velocities[0] / 256 - cps) <= 1 / 256


def test_front_end_codes_are_numpys_products_and_refuse_a_wrong_length():
    """The velocity codes are VELOCITY_CPS of numpy's float64 product counts/rad · rad/s (bit for
    bit, array or list input, int64 or Python-int ADC codes); one value per joint or a ValueError
    naming the counts."""
    import pytest
    from jointguard.hdl.qformat import VELOCITY_CPS
    from jointguard.host_tools.loop_observers import FrontEndCodes
    robot = load_robot("paper-2r")
    front = FrontEndCodes(robot)
    rng = np.random.default_rng(3)
    for _ in range(200):
        velocity = rng.normal(0, 2, 2)
        codes = rng.integers(0, 4096, 2)
        cps = np.asarray(robot.counts_per_rad(), dtype=float) * velocity
        expected = [VELOCITY_CPS.to_int(v, saturate=True) for v in cps]
        assert front(codes, velocity) == front(codes.tolist(), list(velocity))
        assert front(codes, velocity) == front_end_codes(robot, codes, velocity)
        assert front(codes, velocity)[1] == expected
    with pytest.raises(ValueError, match="2 current codes and 1 velocities; expected 2 of each"):
        front([100, 2048], [0.5])
    with pytest.raises(ValueError, match="3 current codes and 2 velocities"):
        front([100, 2048, 7], [0.5, 0.1])
