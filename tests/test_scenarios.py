"""Tests of sim/scenarios.py: where the contact geometry is placed."""

import numpy as np
import pytest

from jointguard.sim.dynamics import Dynamics
from jointguard.sim.robot import example_robot_data_dir, load_robot, robot_from_urdf
from jointguard.sim.scenarios import build_scenario


def _robot(name):
    if name == "panda":
        return robot_from_urdf(example_robot_data_dir() / "panda_description/urdf/panda.urdf")
    return load_robot(name)


@pytest.fixture(scope="module", params=["paper-2r", "ur5", "panda"])
def arm(request):
    robot = _robot(request.param)
    return robot, Dynamics(robot)


@pytest.mark.parametrize("duration_s", [0.03, 0.3])
def test_random_hit_starts_outside_its_obstacle(arm, duration_s):
    """The planned path stays outside the obstacle until the planned collision, which comes near
    60 % of the run with the contact point on the plane and moving into it.  (The Panda, seed 0,
    30 updates used to start 4.6 µm inside it, seed 3 at 0.3 s 10 mm inside; paper-2r's seed 0
    at 0.3 s met it at 55 ms instead of 180 ms.)"""
    robot, dyn = arm
    for seed in range(4):
        scenario = build_scenario("random-hit", robot, dyn, seed=seed, duration_s=duration_s)
        contact, onset = scenario.contact, scenario.planned_onset_s
        assert 0.3 * duration_s <= onset <= 0.9 * duration_s
        kinematics = dyn.point_kinematics(contact.link_index, contact.point_m)

        def depth_m(t):
            return -float(contact.normal @ (kinematics(list(scenario.reference.sample(t)[0]))[0]
                                            - contact.plane_point_m))

        before = [depth_m(t) for t in np.linspace(0.0, onset, 400, endpoint=False)]
        assert max(before) < 0.0, (robot.name, seed, max(before))
        assert abs(depth_m(onset)) < 1e-12
        q, qd, _ = scenario.reference.sample(onset)
        assert float(contact.normal @ (kinematics(list(q))[1] @ qd)) < 0.0      # moving into it
