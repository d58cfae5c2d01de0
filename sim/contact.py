"""Contact and fault models of the plant: what touches the arm, and what breaks in a drive.

Owns the environment side of a scenario: a compliant sheet that tears (the paper's Fig. 7), a
stiff obstacle, a clamp, an ISO/TS 15066 body-region contact, and actuator / sensor faults.
Contacts act along one normal at one point fixed on one link; they return the force the
environment applies to the robot (N, base frame) and keep their own state (torn, body
position).  They must not integrate the robot (``sim.plant``) or detect anything.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

__all__ = ["PlaneContact", "Sheet", "Obstacle", "Clamp", "BodyRegion", "TorqueLoss", "SensorOffset",
           "ISO_TS_15066_BODY_REGIONS"]


@dataclass
class PlaneContact:
    """A plane through ``plane_point_m`` that pushes back along ``normal`` (unit, base frame).

    Penetration δ (m) = −normal·(p − plane_point); the force is ``spring(δ) + damping·δ̇``
    along ``normal`` while δ > 0, never pulling.  ``link_index`` / ``point_m`` name the point on
    the robot that can touch it (link frame, m).
    """

    link_index: int
    point_m: np.ndarray
    plane_point_m: np.ndarray
    normal: np.ndarray
    stiffness_n_m: float
    damping_n_s_m: float = 0.0
    peak_force_n: float = 0.0
    first_contact_s: float | None = None
    #: Whether :meth:`force_n` changes the contact's state even without penetration (the plant
    #: then calls it at every step once the contact began; otherwise only while δ > 0).
    acts_apart: ClassVar[bool] = False

    def __post_init__(self):
        self.normal = np.asarray(self.normal, dtype=float) / np.linalg.norm(self.normal)
        self.plane_point_m = np.asarray(self.plane_point_m, dtype=float)
        self.point_m = np.asarray(self.point_m, dtype=float)
        if self.stiffness_n_m <= 0 or self.damping_n_s_m < 0:
            raise ValueError(f"contact stiffness {self.stiffness_n_m} N/m must be > 0, damping >= 0")

    def spring_n(self, depth_m: float) -> float:
        return self.stiffness_n_m * depth_m

    def force_n(self, t_s: float, position_m: np.ndarray, velocity_m_s: np.ndarray, dt_s: float) -> np.ndarray:
        depth = -float(self.normal @ (position_m - self.plane_point_m))
        if depth <= 0.0:
            return np.zeros(3)
        rate = -float(self.normal @ velocity_m_s)
        magnitude = max(0.0, self.spring_n(depth) + self.damping_n_s_m * rate)
        if magnitude > 0.0 and self.first_contact_s is None:
            self.first_contact_s = t_s
        magnitude = self._limit(magnitude, t_s)
        self.peak_force_n = max(self.peak_force_n, magnitude)
        return magnitude * self.normal

    def _limit(self, magnitude: float, t_s: float) -> float:
        return magnitude


@dataclass
class Sheet(PlaneContact):
    """The paper's sheet of paper held in the arm's path: compliant, tears above ``breaking_force_n``.

    Values are assumptions (the paper gives none): a hand-held A4 sheet is soft (~2 kN/m) and
    tears at some tens of newtons.
    """

    breaking_force_n: float = 20.0
    torn: bool = False
    torn_at_s: float | None = None

    def force_n(self, t_s, position_m, velocity_m_s, dt_s):
        if self.torn:
            return np.zeros(3)
        return super().force_n(t_s, position_m, velocity_m_s, dt_s)

    def _limit(self, magnitude, t_s):
        if magnitude > self.breaking_force_n:
            self.torn, self.torn_at_s = True, t_s
            return 0.0
        return magnitude


@dataclass
class Obstacle(PlaneContact):
    """A stiff obstacle (a hit): high stiffness, light damping, never gives way."""


@dataclass
class Clamp(PlaneContact):
    """An object pushed against a wall: soft for ``soft_travel_m`` (the object), then stiff (the wall)."""

    soft_travel_m: float = 0.01
    wall_stiffness_n_m: float = 50_000.0

    def spring_n(self, depth_m):
        if depth_m <= self.soft_travel_m:
            return self.stiffness_n_m * depth_m
        return self.stiffness_n_m * self.soft_travel_m + self.wall_stiffness_n_m * (depth_m - self.soft_travel_m)


#: ISO/TS 15066:2016 Annex A (Tables A.2 and A.3): effective spring constant (N/m), effective
#: mass (kg), and permissible quasi-static contact force (N) for some body regions.
ISO_TS_15066_BODY_REGIONS = {
    "hand": {"stiffness_n_m": 75_000.0, "mass_kg": 0.6, "permissible_force_n": 140.0},
    "lower-arm": {"stiffness_n_m": 40_000.0, "mass_kg": 2.0, "permissible_force_n": 160.0},
    "chest": {"stiffness_n_m": 25_000.0, "mass_kg": 40.0, "permissible_force_n": 140.0},
    "thigh": {"stiffness_n_m": 50_000.0, "mass_kg": 75.0, "permissible_force_n": 220.0},
}


@dataclass
class BodyRegion(PlaneContact):
    """Transient contact with a human body region (ISO/TS 15066): the region is a free mass.

    The body part of effective mass ``body_mass_kg`` sits at the plane and is pushed along
    −normal through a spring of the region's effective stiffness; a weak support spring
    (``support_n_m``, the person holding still) brings it back.
    """

    body_mass_kg: float = 0.6
    support_n_m: float = 500.0
    region: str = "hand"
    permissible_force_n: float = 140.0
    _body_m: float = 0.0
    _body_m_s: float = 0.0
    acts_apart: ClassVar[bool] = True          # the body moves back on its support spring

    def force_n(self, t_s, position_m, velocity_m_s, dt_s):
        depth = -float(self.normal @ (position_m - self.plane_point_m)) - self._body_m
        rate = -float(self.normal @ velocity_m_s) - self._body_m_s
        magnitude = max(0.0, self.stiffness_n_m * depth + self.damping_n_s_m * rate) if depth > 0 else 0.0
        # The body's own motion (semi-implicit Euler, as the plant).
        accel = (magnitude - self.support_n_m * self._body_m) / self.body_mass_kg
        self._body_m_s += accel * dt_s
        self._body_m += self._body_m_s * dt_s
        if magnitude > 0.0 and self.first_contact_s is None:
            self.first_contact_s = t_s
        self.peak_force_n = max(self.peak_force_n, magnitude)
        return magnitude * self.normal


@dataclass(frozen=True)
class TorqueLoss:
    """Actuator fault (De Luca & Mattone 2003): joint ``joint`` delivers (1 − α)·τ_cmd from ``onset_s``."""

    joint: int
    alpha: float
    onset_s: float

    def __post_init__(self):
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"torque-loss alpha {self.alpha}; expected 0 < alpha <= 1")


@dataclass(frozen=True)
class SensorOffset:
    """Current-sensor fault: the Hall sensor of ``joint`` reads ``offset_v`` volts high from ``onset_s``."""

    joint: int
    offset_v: float
    onset_s: float
