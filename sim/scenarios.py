"""Scenarios: the motion, the contact or fault, and the start pose of one simulated run.

Owns the catalogue listed by ``jointguard scenarios`` and builds each for any robot: contact
geometry is placed from the robot's own nominal trajectory (the plane goes through the contact
point's planned position at the planned collision time, facing its velocity), so every scenario
works on the 2R arm, the UR5 or a user's URDF without per-robot code.  It must not run the
simulation (``sim.closed_loop``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .contact import (ISO_TS_15066_BODY_REGIONS, BodyRegion, Clamp, Obstacle, PlaneContact, SensorOffset,
                      Sheet, TorqueLoss)
from .dynamics import Dynamics
from .robot import Robot
from .trajectory import Quintic, RandomExcitation

__all__ = ["SCENARIOS", "Scenario", "ScenarioError", "build_scenario", "MOVE_DURATION_S", "scenario_poses"]


class ScenarioError(ValueError):
    """Unknown scenario or one that cannot be built for this robot."""


#: name -> one-line description (what ``jointguard scenarios`` prints).
SCENARIOS = {
    "free": "random smooth excitation inside the joint limits, no contact (false-alarm test)",
    "paper-sheet": "the paper's Fig. 7: a hand-held sheet (500 N/m) in the path of link 2 (the "
                   "robot's 'sheet' contact point) that tears above 20 N",
    "stiff-hit": "the link hits a stiff obstacle (50 kN/m)",
    "clamp": "the link pushes a soft object (2 kN/m for 10 mm) against a wall (50 kN/m)",
    "iso-hand": "transient contact with a human hand, ISO/TS 15066 (75 N/mm, 0.6 kg, 140 N permissible)",
    "random-hit": "random smooth excitation that runs into a padded obstacle (5 kN/m) near 60 % of "
                  "the run, from outside it (what `jointguard verify` replays)",
    "torque-loss": "actuator fault: the last joint's drive loses 50 % of its torque mid-motion",
    "sensor-offset": "current-sensor fault: joint 1's Hall sensor reads +0.1 V high mid-motion",
}

_HOLD_S = 0.5            # at rest before the move (s)
_MOVE_S = 3.0            # quintic move duration (s)
_CONTACT_FRACTION = 0.5  # planned collision at this fraction of the move


@dataclass
class Scenario:
    """Everything a run needs from the scenario.

    Attributes
    ----------
    name : scenario name.
    q0 : start pose (rad).
    reference : trajectory with ``sample(t) -> (q, q̇, q̈)``.
    contact : contact model or None.
    faults : fault models.
    default_duration_s : run length when the user gives none (s).
    planned_onset_s : when the contact or fault is planned to begin (s), None for ``free``.
    """

    name: str
    q0: np.ndarray
    reference: object
    contact: PlaneContact | None
    faults: tuple
    default_duration_s: float
    planned_onset_s: float | None


def _poses(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    limits = robot.position_limits()
    home = np.asarray(robot.home_rad, dtype=float) if robot.home_rad is not None else limits.mean(axis=1)
    if robot.goal_rad is not None:
        goal = np.asarray(robot.goal_rad, dtype=float)
    else:
        goal = home + np.minimum(0.25 * (limits[:, 1] - limits[:, 0]), 0.6)
    return np.clip(home, limits[:, 0], limits[:, 1]), np.clip(goal, limits[:, 0], limits[:, 1])


def _contact_point(robot: Robot) -> tuple[int, np.ndarray]:
    if "sheet" in robot.contact_points:
        link, point = robot.contact_points["sheet"]
    elif robot.contact_points:
        link, point = next(iter(robot.contact_points.values()))
    else:
        link, point = robot.n_dof - 1, np.zeros(3)
    return int(link), np.asarray(point, dtype=float)


def build_scenario(name: str, robot: Robot, dynamics: Dynamics, seed: int = 0,
                   duration_s: float | None = None) -> Scenario:
    """The scenario ``name`` for ``robot`` (see :data:`SCENARIOS`).

    ``duration_s`` (s) matters to ``random-hit`` only: its excitation is sped up to show some
    motion within a short run, and the obstacle is placed where the arm is near 60 % of it
    (:func:`_free_onset_s`: the arm must not be inside it before).
    """
    if name not in SCENARIOS:
        raise ScenarioError(f"unknown scenario '{name}'; expected one of {sorted(SCENARIOS)}")
    home, goal = _poses(robot)
    if name == "free":
        return Scenario(name, home, RandomExcitation(robot, home, seed=seed), None, (), 10.0, None)
    if name == "random-hit":
        duration = 6.0 if duration_s is None else float(duration_s)
        # Short runs (verify replays a few hundred updates through the HDL) get faster, harder
        # motion so that they still cross the Stribeck region, reversals and stiction.
        motion = RandomExcitation(robot, home, seed=seed, base_hz=max(0.1, 0.6 / duration),
                                  ramp_s=min(1.0, 0.2 * duration),
                                  accel_limit_rad_s2=min(20.0, 4.0 * max(1.0, 3.0 / duration)))
        onset = 0.6 * duration
    else:
        motion = Quintic(home, goal, _MOVE_S, _HOLD_S)
        onset = _HOLD_S + _CONTACT_FRACTION * _MOVE_S
        duration = _HOLD_S + _MOVE_S + 1.0
    move = motion
    if name == "torque-loss":
        return Scenario(name, home, move, None, (TorqueLoss(robot.n_dof - 1, 0.5, onset),), duration, onset)
    if name == "sensor-offset":
        return Scenario(name, home, move, None, (SensorOffset(0, 0.1, onset),), duration, onset)
    link, point = _contact_point(robot)
    kinematics = dynamics.point_kinematics(link, point)
    if name == "random-hit":
        onset = _free_onset_s(move, kinematics, onset, duration)
    q_c, qd_c, _ = move.sample(onset)
    position, jac = kinematics(list(q_c))
    velocity = jac @ qd_c
    speed = float(np.linalg.norm(velocity))
    if speed < 1e-6:
        raise ScenarioError(f"scenario '{name}': the contact point does not move at the planned collision")
    normal = -velocity / speed
    common = dict(link_index=link, point_m=point, plane_point_m=position, normal=normal)
    if name == "paper-sheet":
        contact = Sheet(stiffness_n_m=500.0, damping_n_s_m=2.0, breaking_force_n=20.0, **common)
    elif name == "random-hit":
        contact = Obstacle(stiffness_n_m=5_000.0, damping_n_s_m=20.0, **common)
    elif name == "stiff-hit":
        contact = Obstacle(stiffness_n_m=50_000.0, damping_n_s_m=50.0, **common)
    elif name == "clamp":
        contact = Clamp(stiffness_n_m=2_000.0, damping_n_s_m=20.0, soft_travel_m=0.01,
                        wall_stiffness_n_m=50_000.0, **common)
    else:
        region = ISO_TS_15066_BODY_REGIONS["hand"]
        contact = BodyRegion(stiffness_n_m=region["stiffness_n_m"], damping_n_s_m=20.0,
                             body_mass_kg=region["mass_kg"], region="hand",
                             permissible_force_n=region["permissible_force_n"], **common)
    return Scenario(name, home, move, contact, (), duration, onset)


def _free_onset_s(motion, kinematics, preferred_s: float, duration_s: float, samples: int = 240) -> float:
    """The planned collision time of a wandering motion: the time nearest ``preferred_s``, within
    30–90 % of the run, such that the contact point's path before it stays on the free side of
    the plane placed there (through the point, facing its velocity).  A random excitation can
    come back: the plane at an arbitrary time may have the start pose, or an earlier part of the
    path, inside the obstacle (a run in contact from t = 0)."""
    times = np.linspace(0.0, duration_s, samples + 1)
    states = [motion.sample(t) for t in times]
    positions = np.array([kinematics(list(q))[0] for q, _, _ in states])
    candidates = [k for k in range(1, samples + 1) if 0.3 * duration_s <= times[k] <= 0.9 * duration_s]
    for k in sorted(candidates, key=lambda k: abs(times[k] - preferred_s)):
        velocity = kinematics(list(states[k][0]))[1] @ states[k][1]
        speed = float(np.linalg.norm(velocity))
        if speed >= 1e-6 and np.all((positions[:k] - positions[k]) @ (velocity / speed) < 0.0):
            return float(times[k])
    raise ScenarioError(f"scenario 'random-hit': the contact point's path comes back over every plane placed in "
                        f"30-90 % of the {duration_s:g} s run; try another seed or duration")


#: Duration of the scenarios' quintic move, s (``_MOVE_S``): what a master must plan for the
#: planned contact to be met at the same speed.
MOVE_DURATION_S = _MOVE_S


def scenario_poses(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """(start, goal) poses of the scenarios' move (rad): the robot file's ``home``/``goal``,
    else the middle of the limits and a quarter of the range (at most 0.6 rad) further."""
    return _poses(robot)
