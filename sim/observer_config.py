"""The observer configuration: one frozen value that every consumer of the observer reads.

Owns the one set of defaults and the one set of choice lists of the momentum observer's
settings — gain K, the two thresholds, the friction model (kind and per-joint parameters), the
rest-friction rule, the integration, the update rate and the engine's word width — and how they
are resolved from a robot file's ``[observer]`` table and the command line's overrides
(:meth:`ObserverConfig.for_robot`).  The float observer (``sim.observer``), the model compiler
and the bit-exact model (``host_tools``), ``simulate``, ``verify``, ``calibrate``, ``hdl
export`` and ``hdl report`` all take an :class:`ObserverConfig`: the same robot file and the
same options give the same program everywhere.  It must not hold observer arithmetic.

Resolution order, per field: the explicit override, else the robot file's ``[observer]`` value,
else :data:`DEFAULTS`.  Thresholds: ``threshold_nm`` (one collision level for all joints, the
contact level half of it), else explicit per-joint levels, else the robot file's calibrated
levels (``jointguard calibrate``), else ``collision_per_coulomb`` × each joint's Coulomb
friction (at least 0.1 N·m), the contact level ``contact_fraction`` of it.

Motion-dependent thresholds ``r_th,i = c0,i + c1,i·|q̇_i| + c2,i·|τ_m,i|`` (``sim.observer``'s
``motion_threshold_nm``): c0 is the level above; ``contact_threshold_motion`` and
``collision_threshold_motion`` give ``(c1 N·m·s/rad, c2)`` per joint — the explicit
``motion_thresholds`` override (``(contact, collision)`` arrays (n, 3) of ``jointguard calibrate
--log --motion``, which also set c0), else the robot file's ``[observer]`` keys of the same names,
else none (fixed levels: c1 = c2 = 0, stored as empty tuples, so a configuration with zero
slopes equals one without).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from .friction import FRICTION_KINDS

__all__ = ["ObserverConfig", "DEFAULTS", "INTEGRATIONS", "FRICTION_KINDS", "REST_FRICTIONS",
           "FRICTION_COMPENSATIONS", "PAPER_SETTING"]

#: Integration of the residual's first-order lag over one sample: the exact solution
#: (weights 1 − e^{−KT}) or the paper's forward Euler (K·T).
INTEGRATIONS = ("exact", "euler")
#: Friction of a joint at rest: the model's value ("model": 0 inside the zero-velocity band) or
#: the paper's eq. 16 stick branch ("stiction": clip(τ_m − g, ±τ_s)).
REST_FRICTIONS = ("model", "stiction")
#: Where the friction model enters the observer: subtracted in the integrand, added to the
#: residual before the comparison, or not at all.
FRICTION_COMPENSATIONS = ("integrand", "comparison", "none")

#: The paper's setting: K = 10 1/s, r_th = 2 N·m on every joint.
PAPER_SETTING = {"gain_per_s": 10.0, "threshold_nm": 2.0}

#: The defaults (README, "Why these defaults"); see the module docstring for the thresholds.
DEFAULTS = {
    "gain_per_s": 60.0,
    "friction_kind": "stribeck",
    "rest_friction": "stiction",
    "integration": "exact",
    "friction_compensation": "integrand",
    "update_hz": 1000.0,
    "word_width": 36,
    "collision_per_coulomb": 0.75,
    "contact_fraction": 0.6,
}


def _choice(value, choices, what: str) -> str:
    if value not in choices:
        raise ValueError(f"{what} {value!r}; expected one of {', '.join(choices)}")
    return value


def _per_joint(value, n: int, what: str, unit: str) -> tuple[float, ...]:
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.ndim != 1 or arr.shape[0] not in (1, n):
        raise ValueError(f"{what}: {np.asarray(value).tolist()}; expected one value or {n} (one per joint)")
    arr = np.broadcast_to(arr, (n,))
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"{what} = {arr.tolist()}; expected finite values > 0 ({unit})")
    return tuple(float(x) for x in arr)


@dataclass(frozen=True)
class ObserverConfig:
    """Everything that decides what the observer computes (module docstring).

    Attributes
    ----------
    gain_per_s : per joint, K (1/s).
    contact_threshold_nm, collision_threshold_nm : per joint, the two levels (N·m),
        0 < contact <= collision.
    friction_kind : one of :data:`FRICTION_KINDS` ("paper": Coulomb + viscous, eq. 17;
        "stribeck"; "sigmoid": Gaz et al. 2019).
    friction : per joint, the friction parameters (``sim.robot.FrictionParams``; by default
        the robot file's ``[joint.friction]``).
    rest_friction : one of :data:`REST_FRICTIONS`.
    integration : one of :data:`INTEGRATIONS`.
    friction_compensation : one of :data:`FRICTION_COMPENSATIONS`.
    update_hz : observer (and FPGA control) update rate (Hz); the sample period is 1/update_hz.
    word_width : the engine's register width W (bits), 32..48.
    contact_threshold_motion, collision_threshold_motion : per joint ``(c1, c2)`` of the
        motion-dependent thresholds (c1 N·m·s/rad, c2 N·m per N·m of motor torque, >= 0,
        contact <= collision), or ``()``: fixed levels (module docstring).
    """

    gain_per_s: tuple
    contact_threshold_nm: tuple
    collision_threshold_nm: tuple
    friction_kind: str
    friction: tuple
    rest_friction: str
    integration: str
    friction_compensation: str = DEFAULTS["friction_compensation"]
    update_hz: float = DEFAULTS["update_hz"]
    word_width: int = DEFAULTS["word_width"]
    contact_threshold_motion: tuple = ()
    collision_threshold_motion: tuple = ()

    def __post_init__(self):
        n = len(self.gain_per_s)
        if n < 1 or len(self.contact_threshold_nm) != n or len(self.collision_threshold_nm) != n \
                or len(self.friction) != n:
            raise ValueError(f"observer config: {n} gains, {len(self.contact_threshold_nm)} contact and "
                             f"{len(self.collision_threshold_nm)} collision thresholds, {len(self.friction)} "
                             "friction entries; expected one per joint")
        _per_joint(self.gain_per_s, n, "gain_per_s", "1/s")
        contact = _per_joint(self.contact_threshold_nm, n, "contact_threshold_nm", "N·m")
        collision = _per_joint(self.collision_threshold_nm, n, "collision_threshold_nm", "N·m")
        bad = [i for i in range(n) if contact[i] > collision[i]]
        if bad:
            raise ValueError(f"thresholds out of order on joint(s) {bad}: contact {list(contact)} > collision "
                             f"{list(collision)} N·m; expected contact <= collision")
        _choice(self.friction_kind, FRICTION_KINDS, "friction kind")
        _choice(self.rest_friction, REST_FRICTIONS, "rest friction")
        _choice(self.integration, INTEGRATIONS, "integration")
        _choice(self.friction_compensation, FRICTION_COMPENSATIONS, "friction compensation")
        if not (isinstance(self.update_hz, (int, float)) and math.isfinite(self.update_hz) and self.update_hz > 0):
            raise ValueError(f"update_hz = {self.update_hz!r}; expected a rate > 0 Hz")
        if not (isinstance(self.word_width, int) and 32 <= self.word_width <= 48):
            raise ValueError(f"word_width = {self.word_width!r}; expected 32..48 bits")
        slopes = {}
        for what in ("contact_threshold_motion", "collision_threshold_motion"):
            slopes[what] = _motion_slopes(getattr(self, what), n, what)
        if any(slopes.values()):
            contact_slopes, collision_slopes = (slopes[w] or ((0.0, 0.0),) * n for w in slopes)
            bad = [i for i in range(n) if any(a > b for a, b in zip(contact_slopes[i], collision_slopes[i]))]
            if bad:
                raise ValueError(f"motion-threshold slopes out of order on joint(s) {bad}: contact "
                                 f"{list(contact_slopes)} > collision {list(collision_slopes)}; expected contact "
                                 "<= collision")
        else:
            slopes = dict.fromkeys(slopes, ())      # all zero: the fixed levels
        for what, value in slopes.items():
            object.__setattr__(self, what, value)

    # ----------------------------------------------------------------- construction
    @classmethod
    def for_robot(cls, robot, *, gain_per_s=None, threshold_nm: float | None = None,
                  contact_threshold_nm=None, collision_threshold_nm=None, friction_kind: str | None = None,
                  rest_friction: str | None = None, integration: str | None = None,
                  friction_compensation: str | None = None, update_hz: float | None = None,
                  word_width: int | None = None, friction=None, motion_thresholds=None) -> "ObserverConfig":
        """The configuration of ``robot`` (``sim.robot.Robot``) with the given overrides (None:
        the robot file's ``[observer]`` value, else :data:`DEFAULTS`; module docstring).

        ``motion_thresholds``: ``(contact, collision)`` coefficient arrays (n, 3), [c0 N·m, c1
        N·m·s/rad, c2] per joint (``jointguard calibrate --log --motion``): c0 replaces the
        thresholds, (c1, c2) the motion slopes.

        Raises ValueError naming the value and the allowed range (a gain or threshold <= 0,
        an unknown choice, thresholds out of order)."""
        n = robot.n_dof
        stored = robot_observer_table(robot)

        def pick(name, override):
            if override is not None:
                return override
            if stored.get(name) is not None:
                return stored[name]
            return DEFAULTS[name]

        gain = pick("gain_per_s", gain_per_s)
        if isinstance(gain, (int, float)) and not (math.isfinite(gain) and gain > 0):
            raise ValueError(f"gain {gain}; expected a positive number of 1/s")
        gains = _per_joint(gain, n, "gain_per_s", "1/s")
        if threshold_nm is not None:
            if not (isinstance(threshold_nm, (int, float)) and math.isfinite(threshold_nm) and threshold_nm > 0):
                raise ValueError(f"threshold {threshold_nm}; expected a positive torque in N·m")
            collision = (float(threshold_nm),) * n
            contact = tuple(0.5 * c for c in collision)
        elif collision_threshold_nm is not None:
            collision = _per_joint(collision_threshold_nm, n, "collision_threshold_nm", "N·m")
            contact = (_per_joint(contact_threshold_nm, n, "contact_threshold_nm", "N·m")
                       if contact_threshold_nm is not None else tuple(0.5 * c for c in collision))
        elif stored.get("collision_threshold_nm") is not None:
            collision = tuple(float(x) for x in stored["collision_threshold_nm"])
            contact = tuple(float(x) for x in stored["contact_threshold_nm"])
        else:
            coulomb = np.array([j.friction.coulomb_nm for j in robot.joints])
            collision = tuple(float(x) for x in DEFAULTS["collision_per_coulomb"] * np.maximum(coulomb, 0.1))
            contact = tuple(DEFAULTS["contact_fraction"] * c for c in collision)
        if friction is None:
            friction = tuple(j.friction for j in robot.joints)
        config = cls(
            gain_per_s=gains, contact_threshold_nm=tuple(contact), collision_threshold_nm=tuple(collision),
            friction_kind=pick("friction_kind", friction_kind), friction=tuple(friction),
            rest_friction=pick("rest_friction", rest_friction), integration=pick("integration", integration),
            friction_compensation=pick("friction_compensation", friction_compensation),
            update_hz=float(pick("update_hz", update_hz)), word_width=int(pick("word_width", word_width)),
            contact_threshold_motion=tuple(stored.get("contact_threshold_motion") or ()),
            collision_threshold_motion=tuple(stored.get("collision_threshold_motion") or ()))
        if motion_thresholds is not None:
            config = config.with_motion_thresholds(*motion_thresholds)
        return config

    def with_options(self, **changes) -> "ObserverConfig":
        """A copy with some fields replaced (validated again)."""
        return replace(self, **changes)

    def with_motion_thresholds(self, contact, collision) -> "ObserverConfig":
        """A copy whose thresholds follow the motion: ``contact``, ``collision`` (n, 3) arrays of
        [c0 N·m, c1 N·m·s/rad, c2] per joint (c0 > 0; c1, c2 >= 0; contact <= collision)."""
        n = self.n_dof
        arrays = []
        for what, value in (("contact", contact), ("collision", collision)):
            arr = np.asarray(value, dtype=float)
            if arr.shape != (n, 3) or not np.all(np.isfinite(arr)) or np.any(arr < 0) or np.any(arr[:, 0] <= 0):
                raise ValueError(f"{what} motion-threshold coefficients {np.asarray(value).tolist()}; expected "
                                 f"({n}, 3) finite values (c0 > 0 N·m, c1 >= 0 N·m·s/rad, c2 >= 0)")
            arrays.append(arr)
        return replace(self, contact_threshold_nm=tuple(float(x) for x in arrays[0][:, 0]),
                       collision_threshold_nm=tuple(float(x) for x in arrays[1][:, 0]),
                       contact_threshold_motion=tuple((float(a), float(b)) for a, b in arrays[0][:, 1:]),
                       collision_threshold_motion=tuple((float(a), float(b)) for a, b in arrays[1][:, 1:]))

    # ----------------------------------------------------------------- derived
    @property
    def n_dof(self) -> int:
        return len(self.gain_per_s)

    @property
    def sample_period_s(self) -> float:
        return 1.0 / self.update_hz

    @property
    def motion_thresholds(self):
        """``(contact, collision)`` coefficient arrays (n, 3) [c0, c1, c2] per joint, or None
        for fixed levels (``sim.observer.motion_threshold_nm``'s form)."""
        if not (self.contact_threshold_motion or self.collision_threshold_motion):
            return None
        zeros = ((0.0, 0.0),) * self.n_dof
        return tuple(np.column_stack([np.array(levels, dtype=float), np.array(slopes or zeros, dtype=float)])
                     for levels, slopes in ((self.contact_threshold_nm, self.contact_threshold_motion),
                                            (self.collision_threshold_nm, self.collision_threshold_motion)))

    def threshold_slopes(self, level: str, joint: int) -> tuple[float, float]:
        """``(c1, c2)`` of ``level`` ("contact" or "collision") on ``joint``; (0, 0) for fixed levels."""
        slopes = getattr(self, f"{level}_threshold_motion")
        return tuple(slopes[joint]) if slopes else (0.0, 0.0)

    def describe(self) -> dict:
        """JSON-friendly form (what the run files and the design file record)."""
        out = asdict(self)
        out["friction"] = [asdict(f) for f in self.friction]
        for key in ("gain_per_s", "contact_threshold_nm", "collision_threshold_nm"):
            out[key] = list(out[key])
        return out


def _motion_slopes(value, n: int, what: str) -> tuple:
    """``value`` as n ``(c1, c2)`` pairs of finite values >= 0, or ``()`` if empty or all zero."""
    if value is None or len(value) == 0:
        return ()
    arr = np.asarray(value, dtype=float)
    if arr.shape != (n, 2) or not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ValueError(f"{what} = {np.asarray(value).tolist()}; expected {n} pairs [c1 N·m·s/rad, c2] of finite "
                         "values >= 0 (one per joint)")
    if not np.any(arr):
        return ()
    return tuple((float(a), float(b)) for a, b in arr)


def robot_observer_table(robot) -> dict:
    """The observer settings a robot file stores (``[observer]``), as
    :meth:`ObserverConfig.for_robot` reads them: the keys of :data:`DEFAULTS` plus the two
    threshold lists, None where the file is silent."""
    table = dict(getattr(robot, "observer_options", None) or {})
    table.setdefault("gain_per_s", getattr(robot, "observer_gain_per_s", None))
    table.setdefault("contact_threshold_nm", getattr(robot, "contact_threshold_nm", None))
    table.setdefault("collision_threshold_nm", getattr(robot, "collision_threshold_nm", None))
    return table
