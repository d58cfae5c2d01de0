"""sim.batch: the batch kernel gives the single-run path's results on the same seeds."""

import copy

import numpy as np
import pytest

from jointguard.host_tools.campaign_families import FAMILIES, draw_run
from jointguard.sim.batch import BatchSimulator, BatchUnsupported
from jointguard.sim.closed_loop import SimulationSettings, simulate
from jointguard.sim.contact import Obstacle
from jointguard.sim.dynamics import Dynamics
from jointguard.sim.robot import load_robot
from jointguard.sim.scenarios import Scenario
from jointguard.sim.trajectory import Quintic


@pytest.fixture(scope="module")
def paper():
    robot = load_robot("paper-2r")
    config = SimulationSettings.for_robot(robot, scenario="free").observer_config
    return robot, Dynamics(robot), config


def _one_per_family(robot, dynamics):
    draws = []
    for k, family in enumerate(FAMILIES):
        draws.append(draw_run(robot, dynamics, 11, k, (family,)))
    return draws


@pytest.mark.parametrize("reaction", ["zero-g", pytest.param("stop", marks=pytest.mark.slow),
                                      pytest.param("cut-torque", marks=pytest.mark.slow)])
def test_batch_equals_single_runs(paper, reaction):
    """Every family, same seed: same onset, same detection time, the same residuals (float
    rounding at most), the same contact-force peak."""
    robot, dynamics, config = paper
    draws = _one_per_family(robot, dynamics)
    batch = BatchSimulator(robot, config, reaction=reaction).run(
        [(copy.deepcopy(d.scenario), d.sim_seed) for d in draws])
    for draw, got in zip(draws, batch):
        scenario = copy.deepcopy(draw.scenario)
        settings = SimulationSettings.for_robot(robot, scenario="free", observer_config=config, reaction=reaction,
                                                seed=draw.sim_seed)
        single = simulate(settings, scenario=scenario)
        assert got.onset_s == single.summary["collision_onset_s"], draw.family
        assert got.detection_time_s == single.summary["detection_time_s"], draw.family
        assert got.false_alarms == single.summary["false_alarms"], draw.family
        # The kernel's only different operation is the controller's M(q_d)·q̈_d (numpy's BLAS
        # fuses multiply-adds): an ulp of current command, which an encoder edge's 20 ns
        # timestamp or a count can resolve differently later.  Until a quantized input differs,
        # everything agrees to rounding; after it, the residuals stay within 1 % of the threshold.
        quantized = ((got.series["q_meas_rad"] != single.series["q_meas_rad"])
                     | (got.series["qd_est_rad_s"] != single.series["qd_est_rad_s"])
                     | (got.series["current_meas_a"] != single.series["current_meas_a"])).any(axis=1)
        same_until = int(np.argmax(quantized)) if quantized.any() else quantized.shape[0]
        assert same_until > 0.2 * quantized.shape[0], draw.family
        for key in ("residual_nm", "current_cmd_a"):
            np.testing.assert_allclose(got.series[key][:same_until], single.series[key][:same_until], rtol=0,
                                       atol=1e-9, err_msg=f"{draw.family} {key}")
        np.testing.assert_allclose(got.series["residual_nm"], single.series["residual_nm"], rtol=0,
                                   atol=0.01 * float(np.min(config.collision_threshold_nm)), err_msg=draw.family)
        np.testing.assert_array_equal(got.series["stop"], single.series["stop"])
        if scenario.contact is not None:
            assert got.peak_contact_force_n == pytest.approx(scenario.contact.peak_force_n, rel=1e-9)
            assert got.peak_contact_force_n > 0


def test_batch_without_recording_keeps_the_summary(paper):
    robot, dynamics, config = paper
    draws = _one_per_family(robot, dynamics)[:4]
    runs = [(copy.deepcopy(d.scenario), d.sim_seed) for d in draws]
    simulator = BatchSimulator(robot, config)
    full, bare = simulator.run(runs), simulator.run([(copy.deepcopy(s), k) for s, k in runs], record=False)
    for a, b in zip(full, bare):
        assert b.series == {}
        assert (a.detection_time_s, a.onset_s, a.false_alarms) == (b.detection_time_s, b.onset_s, b.false_alarms)
        np.testing.assert_array_equal(a.max_abs_residual_before_onset_nm, b.max_abs_residual_before_onset_nm)


def test_batch_refuses_what_it_does_not_model(paper):
    robot, dynamics, config = paper
    with pytest.raises(BatchUnsupported, match="admittance"):
        BatchSimulator(robot, config, reaction="admittance")
    home = robot.position_limits().mean(axis=1)
    motion = Quintic(home, home + 0.3, 2.0, 0.3)
    elsewhere = Obstacle(link_index=1, point_m=np.array([0.05, 0.0, 0.0]), plane_point_m=np.zeros(3),
                         normal=np.array([1.0, 0.0, 0.0]), stiffness_n_m=1e4)
    scenario = Scenario("x", home, motion, elsewhere, (), 1.0, 0.5)
    with pytest.raises(BatchUnsupported, match="contact_points"):
        BatchSimulator(robot, config).run([(scenario, 0)])
