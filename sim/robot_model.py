"""The robot data model: joints, link inertias, drives, sensors, friction and stored observer settings.

Owns the classes every description format is read into (``sim.robot_dh``, ``sim.robot_urdf``,
``sim.robot_toml`` build them) and their validation; ``sim.robot`` is the entry point (the
registry of built-in robots and :func:`~jointguard.sim.robot.load_robot`) and re-exports these
names.  It must not compute dynamics (``sim.dynamics``), simulate anything (``sim.plant``) or
parse description formats.

Conventions
-----------
Every joint is stored the URDF way, whatever the input format: a fixed transform ``origin``
from the parent link frame to the joint frame (at q = 0), then a motion about/along ``axis``
(a unit vector in the joint frame).  The child link's frame is the joint frame after the
motion; its inertial data (mass, centre of mass, inertia about the centre of mass) are expressed
in it.  DH parameters are converted on load.  Lengths in m, angles in rad, masses in kg,
inertias in kg·m², torques in N·m, currents in A.  Gravity is a vector in the base frame (m/s²).

Drive quantities are on the motor side where the datasheet gives them (torque constant
``torque_constant_nm_a``, rotor inertia ``rotor_inertia_kgm2``, encoder lines, motor current
limit) and on the joint side otherwise (position and velocity limits, friction torques).
Joint torque from current: ``tau_m = gear_ratio * torque_constant_nm_a * i_m``.
"""


from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

__all__ = [
    "RobotDescriptionError", "Inertial", "FrictionParams", "CurrentSensor", "Encoder",
    "Joint", "Robot", "example_robot_data_dir", "OBSERVER_OPTION_KEYS", "checked_observer_options",
]

#: The optional observer settings a robot can store (TOML ``[observer]``) besides the gain and
#: the two thresholds; their meaning, choices and defaults are ``sim.observer_config``'s.
OBSERVER_OPTION_KEYS = ("friction_kind", "rest_friction", "integration", "friction_compensation",
                        "update_hz", "word_width", "contact_threshold_motion", "collision_threshold_motion")


class RobotDescriptionError(ValueError):
    """A robot description is malformed or physically impossible; the message names the item."""


def _finite(value, what: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise RobotDescriptionError(f"{what}: expected finite numbers, got {value!r}")
    return arr


def checked_observer_options(options: dict, where: str) -> dict:
    """``options`` (keys of :data:`OBSERVER_OPTION_KEYS`) checked, with ``update_hz`` as float.

    The four choices must be one of ``sim.observer_config``'s lists, ``update_hz`` a rate > 0 Hz
    and ``word_width`` an integer 32..48 (bits); ``contact_threshold_motion`` and
    ``collision_threshold_motion`` one ``[c1, c2]`` pair of numbers >= 0 per joint (the slopes of
    the motion-dependent thresholds).  Raises :class:`RobotDescriptionError`
    "``where`` key = value; expected ...".
    """
    if not options:
        return {}
    # Imported on use: sim.observer_config is built on this module's Robot, not the other way
    # round, so a module-level import would tie the base data model to it at import time.
    from .observer_config import FRICTION_COMPENSATIONS, FRICTION_KINDS, INTEGRATIONS, REST_FRICTIONS

    choices = {"friction_kind": FRICTION_KINDS, "rest_friction": REST_FRICTIONS,
               "integration": INTEGRATIONS, "friction_compensation": FRICTION_COMPENSATIONS}
    out = {}
    for key, value in options.items():
        if key in choices:
            if not (isinstance(value, str) and value in choices[key]):
                raise RobotDescriptionError(f"{where} {key} = {value!r}; expected one of {', '.join(choices[key])}")
            out[key] = value
        elif key == "update_hz":
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not (math.isfinite(value) and value > 0):
                raise RobotDescriptionError(f"{where} update_hz = {value!r}; expected a rate > 0 Hz")
            out[key] = float(value)
        elif key == "word_width":
            if isinstance(value, bool) or not isinstance(value, int) or not 32 <= value <= 48:
                raise RobotDescriptionError(f"{where} word_width = {value!r}; expected an integer 32..48 (bits)")
            out[key] = value
        elif key in ("contact_threshold_motion", "collision_threshold_motion"):
            # the motion-dependent thresholds' slopes: one [c1 N·m·s/rad, c2] per joint (the
            # joint count is checked by ObserverConfig)
            pairs = value if isinstance(value, (list, tuple)) else None
            if pairs is None or not all(
                    isinstance(p, (list, tuple)) and len(p) == 2
                    and all(not isinstance(c, bool) and isinstance(c, (int, float)) and math.isfinite(c) and c >= 0
                            for c in p) for p in pairs):
                raise RobotDescriptionError(f"{where} {key} = {value!r}; expected one [c1, c2] pair of numbers >= 0 "
                                            "per joint (c1 N·m·s/rad, c2 N·m per N·m of motor torque)")
            out[key] = tuple((float(p[0]), float(p[1])) for p in pairs)
        else:
            raise RobotDescriptionError(
                f"{where} {key!r} is not an observer option; expected one of {', '.join(OBSERVER_OPTION_KEYS)}")
    return out


@dataclass(frozen=True)
class Inertial:
    """Rigid-body inertia of one link, expressed in that link's frame.

    Attributes
    ----------
    mass_kg : float
    com_m : (3,) array, centre of mass in the link frame (m).
    inertia_kgm2 : (3, 3) array, inertia tensor about the centre of mass (kg·m²).
    """

    mass_kg: float
    com_m: np.ndarray
    inertia_kgm2: np.ndarray

    def validated(self, where: str, inertia_note: str = "") -> "Inertial":
        """This body checked (finite, mass >= 0, a physical inertia tensor), arrays reshaped.

        ``inertia_note`` is appended to the errors about the tensor's principal moments: a
        reader says there how it built the tensor (e.g. which order of six values it assumed).
        """
        mass = float(_finite(self.mass_kg, f"{where}: mass"))
        if mass < 0:
            raise RobotDescriptionError(f"{where}: mass {mass} kg is negative; expected >= 0")
        com = _finite(self.com_m, f"{where}: centre of mass").reshape(3)
        inertia = _finite(self.inertia_kgm2, f"{where}: inertia").reshape(3, 3)
        if not np.allclose(inertia, inertia.T, atol=1e-12):
            raise RobotDescriptionError(f"{where}: inertia tensor is not symmetric: {inertia.tolist()}")
        eig = np.linalg.eigvalsh(inertia)
        tol = 1e-9 * max(1.0, float(np.max(np.abs(eig))))
        if eig[0] < -tol:
            raise RobotDescriptionError(
                f"{where}: inertia tensor has a negative principal moment {eig[0]:.3g} kg·m²{inertia_note}")
        a, b, c = np.sort(eig)
        if a + b < c - tol:
            raise RobotDescriptionError(
                f"{where}: principal moments {a:.3g}, {b:.3g}, {c:.3g} kg·m² violate the "
                f"triangle inequality; expected a physical rigid body{inertia_note}")
        return Inertial(mass, com, inertia)


@dataclass(frozen=True)
class FrictionParams:
    """Joint-side friction parameters (the observer's model; the plant perturbs them).

    Attributes
    ----------
    static_nm : break-away (stiction) torque, N·m; >= coulomb_nm.
    coulomb_nm : Coulomb torque, N·m.
    viscous_nm_s_rad : viscous coefficient, N·m·s/rad.
    stribeck_velocity_rad_s : Stribeck velocity, rad/s (Stribeck model).
    sigmoid_amplitude_nm, sigmoid_steepness_s_rad, sigmoid_offset_rad_s : the parameters
        A, alpha, phi of the sigmoid model of Gaz et al. (RA-L 2019).
    zero_velocity_band_rad_s : speeds below this count as "at rest" (v = 0 in the paper's
        eq. 16); the observer's model returns zero friction there (see ``sim.friction``).
    """

    static_nm: float = 0.0
    coulomb_nm: float = 0.0
    viscous_nm_s_rad: float = 0.0
    stribeck_velocity_rad_s: float = 0.05
    sigmoid_amplitude_nm: float = 0.0
    sigmoid_steepness_s_rad: float = 50.0
    sigmoid_offset_rad_s: float = 0.0
    zero_velocity_band_rad_s: float = 1e-3

    def validated(self, where: str) -> "FrictionParams":
        for name in ("static_nm", "coulomb_nm", "viscous_nm_s_rad", "sigmoid_amplitude_nm",
                     "zero_velocity_band_rad_s"):
            value = float(_finite(getattr(self, name), f"{where}: friction {name}"))
            if value < 0:
                raise RobotDescriptionError(f"{where}: friction {name} = {value} is negative; expected >= 0")
        for name in ("stribeck_velocity_rad_s", "sigmoid_steepness_s_rad"):
            value = float(_finite(getattr(self, name), f"{where}: friction {name}"))
            if value <= 0:
                raise RobotDescriptionError(f"{where}: friction {name} = {value}; expected > 0")
        _finite(self.sigmoid_offset_rad_s, f"{where}: friction sigmoid_offset_rad_s")
        if self.static_nm and self.static_nm < self.coulomb_nm:
            raise RobotDescriptionError(
                f"{where}: friction static_nm = {self.static_nm} is below coulomb_nm = "
                f"{self.coulomb_nm}; expected static >= Coulomb")
        return self


@dataclass(frozen=True)
class CurrentSensor:
    """Hall-effect current sensor (ACS712/ACS724 class) and its 12-bit SPI ADC (AD7476 class).

    Defaults: Allegro ACS712ELCTR-20A datasheet (100 mV/A, V_cc/2 = 2.5 V at 0 A, 80 kHz
    bandwidth, 11 mV rms noise at 80 kHz is typ. 21 mV p-p / ~ 7 mV rms at the filtered
    bandwidth; we take 6 mV rms), AD7476 datasheet (12 bit, reference = V_DD = 5 V).
    """

    sensitivity_v_a: float = 0.100
    zero_current_v: float = 2.5
    noise_v_rms: float = 0.006
    bandwidth_hz: float = 80e3
    adc_reference_v: float = 5.0
    adc_bits: int = 12

    def validated(self, where: str) -> "CurrentSensor":
        if not (self.sensitivity_v_a > 0 and self.adc_reference_v > 0 and self.bandwidth_hz > 0):
            raise RobotDescriptionError(f"{where}: current sensor sensitivity, reference and bandwidth must be > 0")
        if not 0 < self.zero_current_v < self.adc_reference_v:
            raise RobotDescriptionError(
                f"{where}: current sensor zero_current_v = {self.zero_current_v} V outside the ADC "
                f"range (0, {self.adc_reference_v}) V")
        if self.noise_v_rms < 0:
            raise RobotDescriptionError(f"{where}: current sensor noise_v_rms = {self.noise_v_rms} is negative")
        if not 8 <= int(self.adc_bits) <= 16:
            raise RobotDescriptionError(f"{where}: adc_bits = {self.adc_bits}; expected 8..16")
        return self

    @property
    def amps_per_code(self) -> float:
        """Current of one ADC code step (A/LSB)."""
        return self.adc_reference_v / (1 << self.adc_bits) / self.sensitivity_v_a

    def measurable_range_a(self) -> tuple[float, float]:
        """Currents that map inside the ADC's input range (A)."""
        lo = -self.zero_current_v / self.sensitivity_v_a
        hi = (self.adc_reference_v - self.zero_current_v) / self.sensitivity_v_a
        return lo, hi


@dataclass(frozen=True)
class Encoder:
    """Incremental quadrature encoder on the motor shaft.

    ``lines_per_rev`` lines give ``4 * lines_per_rev`` counts per motor revolution (4x decoding),
    ``4 * lines_per_rev * gear_ratio`` counts per joint revolution.
    """

    lines_per_rev: int = 1024
    has_index: bool = True

    def validated(self, where: str) -> "Encoder":
        if int(self.lines_per_rev) != self.lines_per_rev or self.lines_per_rev < 1:
            raise RobotDescriptionError(f"{where}: encoder lines_per_rev = {self.lines_per_rev}; expected an integer >= 1")
        return self


@dataclass(frozen=True)
class Joint:
    """One joint of the chain, its child link, its drive and its sensors (see module docstring)."""

    name: str
    kind: str                      # "revolute" or "prismatic"
    origin: np.ndarray             # (4, 4) parent link frame -> joint frame at q = 0
    axis: np.ndarray               # (3,) unit vector in the joint frame
    link: Inertial
    link_name: str = ""
    gear_ratio: float = 100.0
    torque_constant_nm_a: float = 0.05
    rotor_inertia_kgm2: float = 0.0
    position_limits: tuple[float, float] = (-math.pi, math.pi)   # rad (or m)
    velocity_limit: float = 2.0                                  # rad/s (or m/s), joint side
    current_limit_a: float = 5.0                                 # motor current
    friction: FrictionParams = field(default_factory=FrictionParams)
    encoder: Encoder = field(default_factory=Encoder)
    current_sensor: CurrentSensor = field(default_factory=CurrentSensor)

    @property
    def torque_per_amp_nm_a(self) -> float:
        """Joint torque per motor ampere, n·Tc (N·m/A)."""
        return self.gear_ratio * self.torque_constant_nm_a

    @property
    def reflected_inertia_kgm2(self) -> float:
        """Rotor inertia seen at the joint, n²·J_rotor (kg·m²)."""
        return self.gear_ratio ** 2 * self.rotor_inertia_kgm2

    @property
    def counts_per_joint_rev(self) -> int:
        """Encoder counts per joint revolution after 4x decoding."""
        return int(round(4 * self.encoder.lines_per_rev * self.gear_ratio))

    @property
    def torque_limit_nm(self) -> float:
        """Largest joint torque the drive can make, n·Tc·i_max (N·m)."""
        return self.torque_per_amp_nm_a * self.current_limit_a

    def validated(self) -> "Joint":
        where = f"joint '{self.name}'"
        if self.kind not in ("revolute", "prismatic"):
            raise RobotDescriptionError(f"{where}: type '{self.kind}'; expected revolute or prismatic")
        origin = _finite(self.origin, f"{where}: origin").reshape(4, 4)
        rot = origin[:3, :3]
        if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-9) or not np.allclose(origin[3], [0, 0, 0, 1]):
            raise RobotDescriptionError(f"{where}: origin is not a rigid transform")
        axis = _finite(self.axis, f"{where}: axis").reshape(3)
        norm = float(np.linalg.norm(axis))
        if norm < 1e-9:
            raise RobotDescriptionError(f"{where}: axis {axis.tolist()} has zero length")
        for name in ("gear_ratio", "torque_constant_nm_a", "velocity_limit", "current_limit_a"):
            value = float(_finite(getattr(self, name), f"{where}: {name}"))
            if value <= 0:
                raise RobotDescriptionError(f"{where}: {name} = {value}; expected > 0")
        rotor = float(_finite(self.rotor_inertia_kgm2, f"{where}: rotor_inertia_kgm2"))
        if rotor < 0:
            raise RobotDescriptionError(f"{where}: rotor_inertia_kgm2 = {rotor} is negative; expected >= 0")
        lo, hi = (float(v) for v in _finite(self.position_limits, f"{where}: position_limits"))
        if not lo < hi:
            raise RobotDescriptionError(
                f"{where}: position limits out of order: lower {lo} >= upper {hi}")
        return replace(
            self, origin=origin, axis=axis / norm, link=self.link.validated(f"{where} (link '{self.link_name}')"),
            position_limits=(lo, hi), rotor_inertia_kgm2=rotor,
            friction=self.friction.validated(where), encoder=self.encoder.validated(where),
            current_sensor=self.current_sensor.validated(where))


@dataclass(frozen=True)
class Robot:
    """A serial arm: its joints from base to tip, gravity and where the description came from.

    ``contact_points`` names points on links (link index, point in the link frame, m) where
    scenarios put contacts and where identification solves for a force.
    """

    name: str
    joints: tuple[Joint, ...]
    gravity_m_s2: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -9.81]))
    source: str = ""
    contact_points: dict = field(default_factory=dict)
    home_rad: tuple | None = None
    goal_rad: tuple | None = None
    #: Observer tuning stored with the robot (TOML ``[observer]``): gain K (1/s) and per-joint
    #: contact / collision thresholds (N·m), as written by ``jointguard calibrate``.
    observer_gain_per_s: float | None = None
    contact_threshold_nm: tuple | None = None
    collision_threshold_nm: tuple | None = None
    #: The other ``[observer]`` settings the file gives (keys of :data:`OBSERVER_OPTION_KEYS`
    #: only; absent keys take ``sim.observer_config.DEFAULTS``), checked by ``validated()``.
    observer_options: dict = field(default_factory=dict)

    @property
    def n_dof(self) -> int:
        return len(self.joints)

    def validated(self) -> "Robot":
        if not self.joints:
            raise RobotDescriptionError(f"robot '{self.name}': no movable joint")
        joints = tuple(j.validated() for j in self.joints)
        gravity = _finite(self.gravity_m_s2, f"robot '{self.name}': gravity").reshape(3)
        total_mass = sum(j.link.mass_kg for j in joints)
        if total_mass <= 0:
            raise RobotDescriptionError(f"robot '{self.name}': all links are massless")
        for key, (link, point) in self.contact_points.items():
            if not 0 <= int(link) < len(joints):
                raise RobotDescriptionError(
                    f"robot '{self.name}': contact point '{key}' on link {link}; expected 0..{len(joints) - 1}")
            _finite(point, f"robot '{self.name}': contact point '{key}'")
        for label in ("home_rad", "goal_rad"):
            pose = getattr(self, label)
            if pose is None:
                continue
            pose = _finite(pose, f"robot '{self.name}': {label}")
            if pose.shape != (len(joints),):
                raise RobotDescriptionError(
                    f"robot '{self.name}': {label} has {pose.size} values; expected {len(joints)}")
            for j, value in zip(joints, pose):
                lo, hi = j.position_limits
                if not lo <= value <= hi:
                    raise RobotDescriptionError(
                        f"robot '{self.name}': {label} {value} rad for joint '{j.name}' outside its limits [{lo}, {hi}]")
        if self.observer_gain_per_s is not None:
            gain = float(_finite(self.observer_gain_per_s, f"robot '{self.name}': observer gain_per_s"))
            if gain <= 0:
                raise RobotDescriptionError(f"robot '{self.name}': observer gain_per_s = {gain}; expected > 0 (1/s)")
        levels = [self.contact_threshold_nm, self.collision_threshold_nm]
        if any(level is not None for level in levels):
            if any(level is None for level in levels):
                raise RobotDescriptionError(
                    f"robot '{self.name}': [observer] needs both contact_threshold_nm and collision_threshold_nm")
            contact = _finite(levels[0], f"robot '{self.name}': contact_threshold_nm")
            collision = _finite(levels[1], f"robot '{self.name}': collision_threshold_nm")
            if contact.shape != (len(joints),) or collision.shape != (len(joints),):
                raise RobotDescriptionError(
                    f"robot '{self.name}': thresholds need {len(joints)} values each")
            if np.any(contact <= 0) or np.any(contact > collision):
                raise RobotDescriptionError(
                    f"robot '{self.name}': thresholds out of order: contact {contact.tolist()} must be "
                    f"> 0 and <= collision {collision.tolist()} N·m")
        options = checked_observer_options(self.observer_options, f"robot '{self.name}': observer option")
        return replace(self, joints=joints, gravity_m_s2=gravity, observer_options=options)

    def position_limits(self) -> np.ndarray:
        """(n, 2) array of joint position limits (rad or m)."""
        return np.array([j.position_limits for j in self.joints])

    def velocity_limits(self) -> np.ndarray:
        return np.array([j.velocity_limit for j in self.joints])

    def torque_per_amp(self) -> np.ndarray:
        return np.array([j.torque_per_amp_nm_a for j in self.joints])

    def counts_per_rad(self) -> np.ndarray:
        """(n,) encoder counts (4x decoded, motor side, through the gear) per joint radian: the
        one rad ↔ counts conversion of the project."""
        return np.array([j.counts_per_joint_rev for j in self.joints], dtype=float) / (2 * math.pi)

    def to_counts(self, q_rad) -> list[int]:
        """Joint angles (rad) → the nearest encoder counts (what the FPGA's position registers hold)."""
        return [int(round(float(x))) for x in np.asarray(q_rad, dtype=float) * self.counts_per_rad()]

    def to_counts_per_s(self, qd_rad_s) -> np.ndarray:
        """Joint velocities (rad/s) → counts/s (floats; ``VELOCITY_CPS`` codes are this × 2^8)."""
        return np.asarray(qd_rad_s, dtype=float) * self.counts_per_rad()

    def to_rad(self, counts) -> np.ndarray:
        """Encoder counts (or counts/s) → joint radians (or rad/s)."""
        return np.asarray(counts, dtype=float) / self.counts_per_rad()

    def torque_limits(self) -> np.ndarray:
        return np.array([j.torque_limit_nm for j in self.joints])

    def summary(self) -> dict:
        """A JSON-friendly dump of the parsed model (what ``jointguard robot show`` prints)."""
        return {
            "name": self.name, "source": self.source, "n_dof": self.n_dof,
            "gravity_m_s2": self.gravity_m_s2.tolist(),
            "observer": {"gain_per_s": self.observer_gain_per_s,
                         "contact_threshold_nm": self.contact_threshold_nm,
                         "collision_threshold_nm": self.collision_threshold_nm,
                         **self.observer_options},
            "joints": [{
                "name": j.name, "type": j.kind, "link": j.link_name,
                "origin_xyz_m": j.origin[:3, 3].round(6).tolist(),
                "origin_rotation": j.origin[:3, :3].round(6).tolist(),
                "axis": j.axis.round(6).tolist(),
                "mass_kg": j.link.mass_kg, "com_m": j.link.com_m.round(6).tolist(),
                "inertia_kgm2": j.link.inertia_kgm2.round(9).tolist(),
                "gear_ratio": j.gear_ratio, "torque_constant_nm_a": j.torque_constant_nm_a,
                "rotor_inertia_kgm2": j.rotor_inertia_kgm2,
                "reflected_inertia_kgm2": j.reflected_inertia_kgm2,
                "position_limits": list(j.position_limits), "velocity_limit": j.velocity_limit,
                "current_limit_a": j.current_limit_a, "torque_limit_nm": j.torque_limit_nm,
                "encoder_lines_per_rev": j.encoder.lines_per_rev,
                "counts_per_joint_rev": j.counts_per_joint_rev,
                "current_sensor": vars(j.current_sensor), "friction": vars(j.friction),
            } for j in self.joints],
            "contact_points": {k: [int(v[0]), list(map(float, v[1]))] for k, v in self.contact_points.items()},
        }


def example_robot_data_dir() -> Path:
    """Where the PyPI package example-robot-data keeps its robots (offline).

    pip puts it under ``<site-packages>/cmeel.prefix/share``; we look on ``sys.path`` rather than
    import ``cmeel`` (whose import leaves a temporary directory behind).
    """
    import sys
    import sysconfig
    roots = [sysconfig.get_paths()["purelib"], *sys.path]
    for root in roots:
        candidate = Path(root) / "cmeel.prefix/share/example-robot-data/robots"
        if candidate.is_dir():
            return candidate
    raise RobotDescriptionError("example-robot-data is not installed (pip install example-robot-data)")
