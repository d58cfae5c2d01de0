"""The families of a campaign and how one run is drawn from its own seed.

Owns what a campaign run *is*: from ``(campaign seed, run index)`` alone (numpy ``SeedSequence``
with the index as spawn key, so the draw does not depend on which worker runs it, nor on how
many there are) it draws a family, the arm's motion, the timing and the family's parameters, and
builds the ``sim.scenarios.Scenario`` both simulators run (``sim.closed_loop.simulate(...,
scenario=)`` and ``sim.batch``), with the ground truth the diagnosis is scored against.  It must
not simulate or score anything.

Families (:data:`FAMILIES`): collisions at one of the robot file's ``[contact_points]`` (a random
point, stiffness, approach speed — the move's duration — and direction — the plane's normal tilted
up to 30° from the point's velocity): ``hard-hit``, ``clamp``, ``iso-hand`` (ISO/TS 15066 hand);
the actuator fault ``torque-loss``; the sensor faults ``current-offset``, ``current-gain``,
``encoder-loss``, ``adc-stuck``, ``adc-saturated``; and ``free`` (collision-free random
excitation, for false alarms).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jointguard.sim.batch_faults import AdcSaturated, AdcStuck, CurrentGainDrift, EncoderCountLoss
from jointguard.sim.contact import ISO_TS_15066_BODY_REGIONS, BodyRegion, Clamp, Obstacle, SensorOffset, TorqueLoss
from jointguard.sim.dynamics import Dynamics
from jointguard.sim.robot import Robot
from jointguard.sim.scenarios import Scenario
from jointguard.sim.sensors import CurrentDecoder
from jointguard.sim.trajectory import Quintic, RandomExcitation

__all__ = ["FAMILIES", "COLLISION_FAMILIES", "SENSOR_FAMILIES", "DIAGNOSIS_CLASSES", "RunDraw", "draw_run",
           "run_rng", "parse_families"]

#: family -> (diagnosis class it must be named as, one line)
FAMILIES = {
    "hard-hit": ("collision", "a stiff obstacle (20-80 kN/m) at a random contact point"),
    "clamp": ("collision", "a soft object (1-4 kN/m, 5-20 mm) pushed against a wall (50 kN/m)"),
    "iso-hand": ("collision", "a human hand, ISO/TS 15066 (75 N/mm, 0.6 kg, 140 N permissible)"),
    "torque-loss": ("actuator_fault", "a drive delivers (1 - alpha) of its torque, alpha 0.3-0.9"),
    "current-offset": ("current_offset", "a Hall sensor reads +-0.05-0.2 V off"),
    "current-gain": ("current_gain", "a Hall sensor's sensitivity drifts by +-15-40 %"),
    "encoder-loss": ("encoder_loss", "a decoder loses 50-2000 counts at once"),
    "adc-stuck": ("adc_stuck", "an ADC repeats one code"),
    "adc-saturated": ("adc_saturated", "an ADC reads full scale or 0"),
    "free": ("none", "collision-free random excitation (false alarms)"),
}
COLLISION_FAMILIES = ("hard-hit", "clamp", "iso-hand")
SENSOR_FAMILIES = ("current-offset", "current-gain", "encoder-loss", "adc-stuck", "adc-saturated")
#: Every class the diagnosis can name (rows and columns of the confusion matrix).
DIAGNOSIS_CLASSES = ("collision", "actuator_fault", "current_offset", "current_gain", "encoder_loss", "adc_stuck",
                     "adc_saturated", "none")

_HOLD_S = 0.3            # at rest before the move (s)
_AFTER_S = 0.8           # after the move (s)
_FREE_S = 5.0            # a collision-free run (s)
_MAX_TILT_RAD = np.radians(30.0)


@dataclass(frozen=True)
class RunDraw:
    """One drawn run: ``scenario`` for the simulators, ``sim_seed`` for the sensors' noise, and
    the truth: ``family``, ``truth_class`` (:data:`DIAGNOSIS_CLASSES`), ``truth_joint`` (1-based
    joint of a fault, or link of a collision; None for ``free``), ``parameters`` (JSON)."""

    index: int
    family: str
    scenario: Scenario
    sim_seed: int
    truth_class: str
    truth_joint: int | None
    parameters: dict


def parse_families(text: str | None) -> tuple[str, ...]:
    """``"all"``/None or a comma-separated list of :data:`FAMILIES`; ValueError naming a bad one."""
    if text is None or text.strip() in ("", "all"):
        return tuple(FAMILIES)
    names = tuple(dict.fromkeys(s.strip() for s in text.split(",") if s.strip()))
    bad = [n for n in names if n not in FAMILIES]
    if bad or not names:
        raise ValueError(f"--families {text!r}: unknown {bad}; expected 'all' or names from {', '.join(FAMILIES)}")
    return names


def run_rng(seed: int, index: int) -> np.random.Generator:
    """The run's own generator: ``SeedSequence(seed, spawn_key=(index,))``, the index-th child of
    the campaign's seed (what ``SeedSequence(seed).spawn`` gives), whoever runs it."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(int(index),)))


def _home(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    limits = robot.position_limits()
    home = np.asarray(robot.home_rad, dtype=float) if robot.home_rad is not None else limits.mean(axis=1)
    return np.clip(home, limits[:, 0], limits[:, 1]), limits


def _motion(robot: Robot, rng: np.random.Generator):
    """A quintic from the robot's home to a random goal: per joint ±(40-100 %) of min(25 % of the
    range, 0.6 rad), in 1.5-3.5 s (the approach speed)."""
    home, limits = _home(robot)
    reach = np.minimum(0.25 * (limits[:, 1] - limits[:, 0]), 0.6)
    sign = np.where(rng.random(robot.n_dof) < 0.5, -1.0, 1.0)
    goal = np.clip(home + sign * rng.uniform(0.4, 1.0, robot.n_dof) * reach, limits[:, 0], limits[:, 1])
    move_s = float(rng.uniform(1.5, 3.5))
    return home, Quintic(home, goal, move_s, _HOLD_S), move_s


#: (id(dynamics), link, point) -> (dynamics, compiled point kinematics): tracing and compiling one
#: costs ~16 ms, more than a UR5 run's monitors and diagnosis together; the dynamics object is
#: kept in the value so that its id cannot be reused while the entry lives.
_KINEMATICS: dict = {}


def _point_kinematics(dynamics: Dynamics, link: int, point) -> callable:
    key = (id(dynamics), int(link), tuple(float(x) for x in point))
    entry = _KINEMATICS.get(key)
    if entry is None or entry[0] is not dynamics:
        entry = _KINEMATICS[key] = (dynamics, dynamics.point_kinematics(int(link), point))
    return entry[1]


def _tilted(direction: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``direction`` (unit) tilted by up to 30° about a random axis perpendicular to it."""
    other = rng.normal(size=3)
    other -= (other @ direction) * direction
    other /= np.linalg.norm(other)
    angle = float(rng.uniform(0.0, _MAX_TILT_RAD))
    tilted = np.cos(angle) * direction + np.sin(angle) * other
    return tilted / np.linalg.norm(tilted)


def draw_run(robot: Robot, dynamics: Dynamics, seed: int, index: int, families) -> RunDraw:
    """Run ``index`` of the campaign ``seed`` over ``families`` (see the module docstring)."""
    rng = run_rng(seed, index)
    family = str(families[int(rng.integers(len(families)))])
    sim_seed = int(rng.integers(2 ** 31 - 1))
    n = robot.n_dof
    if family == "free":
        home, _ = _home(robot)
        motion = RandomExcitation(robot, home, seed=sim_seed)
        scenario = Scenario("campaign-free", home, motion, None, (), _FREE_S, None)
        return RunDraw(index, family, scenario, sim_seed, "none", None, {"duration_s": _FREE_S})
    home, motion, move_s = _motion(robot, rng)
    onset = _HOLD_S + float(rng.uniform(0.35, 0.65)) * move_s
    duration = _HOLD_S + move_s + _AFTER_S
    truth_class = FAMILIES[family][0]
    joint = int(rng.integers(n))
    decoder = CurrentDecoder.from_robot(robot)
    params: dict = {"move_s": round(move_s, 4), "onset_s": round(onset, 4), "joint": joint + 1}
    faults: tuple = ()
    contact = None
    if family == "torque-loss":
        alpha = float(rng.uniform(0.3, 0.9))
        faults, params["alpha"] = (TorqueLoss(joint, alpha, onset),), round(alpha, 4)
    elif family == "current-offset":
        offset = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.05, 0.2))
        faults, params["offset_v"] = (SensorOffset(joint, offset, onset),), round(offset, 4)
    elif family == "current-gain":
        gain = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.15, 0.4))
        faults = (CurrentGainDrift(joint, gain, onset, zero_code=float(decoder.zero_code[joint]),
                                   max_code=int(decoder.max_code[joint])),)
        params["gain_error"] = round(gain, 4)
    elif family == "encoder-loss":
        lost = int(rng.choice([-1, 1]) * rng.integers(50, 2001))
        faults, params["lost_counts"] = (EncoderCountLoss(joint, lost, onset),), lost
    elif family == "adc-stuck":
        faults = (AdcStuck(joint, onset),)
    elif family == "adc-saturated":
        high = bool(rng.random() < 0.5)
        faults, params["high"] = (AdcSaturated(joint, onset, high, int(decoder.max_code[joint])),), high
    else:
        names = sorted(robot.contact_points)
        if not names:
            raise ValueError(f"robot '{robot.name}' has no [contact_points]; collision families need at least one")
        name = names[int(rng.integers(len(names)))]
        link, point = robot.contact_points[name]
        kinematics = _point_kinematics(dynamics, link, point)
        for _ in range(50):
            q_c, qd_c, _ = motion.sample(onset)
            position, jac = kinematics(list(q_c))
            velocity = jac @ qd_c
            speed = float(np.linalg.norm(velocity))
            if speed >= 0.01:
                break
            # the point hardly moves on this motion (e.g. only its own axis turns): draw another
            home, motion, move_s = _motion(robot, rng)
            onset = _HOLD_S + float(rng.uniform(0.35, 0.65)) * move_s
            duration = _HOLD_S + move_s + _AFTER_S
            params.update(move_s=round(move_s, 4), onset_s=round(onset, 4))
        else:
            raise ValueError(f"run {index}: contact point '{name}' never moves faster than 0.01 m/s at the onset")
        normal = _tilted(-velocity / speed, rng)
        common = dict(link_index=int(link), point_m=np.asarray(point, float), plane_point_m=position, normal=normal)
        if family == "hard-hit":
            stiffness = float(rng.uniform(20_000.0, 80_000.0))
            contact = Obstacle(stiffness_n_m=stiffness, damping_n_s_m=float(rng.uniform(20.0, 80.0)), **common)
        elif family == "clamp":
            stiffness = float(rng.uniform(1_000.0, 4_000.0))
            contact = Clamp(stiffness_n_m=stiffness, damping_n_s_m=20.0, soft_travel_m=float(rng.uniform(0.005, 0.02)),
                            wall_stiffness_n_m=50_000.0, **common)
        else:
            region = ISO_TS_15066_BODY_REGIONS["hand"]
            stiffness = region["stiffness_n_m"]
            contact = BodyRegion(stiffness_n_m=stiffness, damping_n_s_m=20.0, body_mass_kg=region["mass_kg"],
                                 region="hand", permissible_force_n=region["permissible_force_n"], **common)
        params.update(contact_point=name, stiffness_n_m=round(stiffness, 1), approach_speed_m_s=round(speed, 4),
                      tilt_deg=round(float(np.degrees(np.arccos(np.clip(-normal @ velocity / speed, -1, 1)))), 2))
        del params["joint"]
        joint = int(link)
    scenario = Scenario(f"campaign-{family}", home, motion, contact, faults, duration, onset)
    return RunDraw(index, family, scenario, sim_seed, truth_class, joint + 1, params)
