"""Joint friction models: the observer's compensation and the plant's "true" friction.

Owns the friction torque of every joint as a function of joint velocity, vectorized over joints
(numpy arrays of shape ``(n,)``, or ``(..., n)`` for batches of velocities), for three model
families, and the stiction (stick/slip) rule the plant needs at rest.  It must not integrate
anything (``sim.plant``) nor know about sensors or the observer's state (``sim.observer``).

Sign convention (design.md §4): ``M q̈ + C q̇ + g = τ_m − τ_f + τ_ext``, so the friction torque
``τ_f`` returned here points *along* the velocity (it is subtracted from the motor torque).

Models (``kind``), per joint, with v the joint velocity (rad/s):

``"paper"``
    The seed paper's eq. 16–17: Coulomb plus viscous while sliding,
    ``τ_f = τ_c·sgn(v) + b·v``; stiction at v = 0: the friction balances the applied torque up to
    the break-away torque τ_s (eq. 16).  The paper writes the Coulomb term as ``μ_c·τ_N``; a
    joint's normal load is not measured, so ``coulomb_nm`` is that product, identified per joint.
``"stribeck"``
    ``τ_f = (τ_c + (τ_s − τ_c)·exp(−(v/v_s)²))·sgn(v) + b·v`` (the classical Stribeck curve
    with a Gaussian decay; Armstrong-Hélouvry, Dupont & Canudas de Wit, Automatica 1994).
``"sigmoid"``
    Gaz, Cognetti, Oliva, Robuffo Giordano & De Luca, "Dynamic identification of the Franka
    Emika Panda robot with retrieval of feasible parameters using penalty-based optimization",
    RA-L 2019: ``τ_f = A/(1 + e^{−α(v+φ)}) − A/(1 + e^{−αφ})``, plus ``b·v`` unless
    ``sigmoid_viscous=False``.  It is smooth and zero at v = 0 by construction; for φ = 0 it
    spans ``−A/2 … A/2``, which is why our robot files set ``A = 2·τ_c``.  Gaz et al. fit the pure
    sigmoid (no viscous term); our robot files size α steep and keep the viscous term, so the
    sigmoid replaces ``sgn(v)`` only.

Behaviour at v = 0 — chosen deliberately
----------------------------------------
*Observer compensation* (:meth:`FrictionModel.torque`): the observer knows the motor torque but
not the external torque, so it cannot tell stiction from a push (both hold the joint still).
Inside the zero-velocity band ``|v| <= zero_velocity_band_rad_s`` the model therefore returns
**0** by default (``rest="zero"``): at rest the momentum residual then reports the whole
imbalance of applied torques, which is the only honest estimate, and a stationary arm under
gravity compensation shows r ≈ 0.  Returning ±τ_s or ±τ_c there would inject a torque of
unknown sign; clamping (τ_m − g) to ±τ_s would hide every push smaller than τ_s on a resting arm.
The estimated velocity comes from encoder differences, so its smallest non-zero magnitude is one
count per observer period (0.0153 rad/s for paper-2r at 1 kHz, see ``sim.sensors``): the band
only has to catch the exact zero of that estimator.  ``rest="tanh"`` replaces ``sgn(v)`` by
``tanh(v / band)``, a continuous alternative for models that must be smooth (e.g. a stiff
integrator); it also returns 0 at v = 0.

*Plant* (:meth:`FrictionModel.stiction_torque`): given the net applied torque that would
accelerate the joint without friction, a joint inside the band whose applied torque is below the
break-away torque sticks, and friction equals the applied torque (eq. 16, first case); above it
friction is ``τ_s·sgn(applied)`` (eq. 16, second case) and the joint breaks away.  The break-away
torque is ``max(static_nm, coulomb_nm)`` for ``"paper"``/``"stribeck"`` (a description with no
static value then sticks at the Coulomb level) and 0 for ``"sigmoid"`` (a smooth model with no
stiction; friction is the continuous curve).

The plant's "true" friction should differ from the observer's model, as on a real robot: build
it with :meth:`FrictionModel.perturbed` (scaled coefficients, optionally another ``kind``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Sequence

import numpy as np

from .kernels import jit

__all__ = ["FRICTION_KINDS", "REST_BEHAVIOURS", "FrictionModel"]

FRICTION_KINDS = ("paper", "stribeck", "sigmoid")
REST_BEHAVIOURS = ("zero", "tanh")
_KIND_CODES = {kind: code for code, kind in enumerate(FRICTION_KINDS)}      # the kernel's ``kind``

_ARRAY_FIELDS = ("static_nm", "coulomb_nm", "viscous_nm_s_rad", "stribeck_velocity_rad_s",
                 "sigmoid_amplitude_nm", "sigmoid_steepness_s_rad", "sigmoid_offset_rad_s",
                 "zero_velocity_band_rad_s")
_NON_NEGATIVE = ("static_nm", "coulomb_nm", "viscous_nm_s_rad", "sigmoid_amplitude_nm",
                 "zero_velocity_band_rad_s")
_POSITIVE = ("stribeck_velocity_rad_s", "sigmoid_steepness_s_rad")


@jit
def _logistic(x):
    """1 / (1 + e^{−x}) without overflow for large |x|."""
    # e^{−|x|} underflows to 0 for |x| > 745, which is the right limit; clip to keep it quiet.
    e = math.exp(-min(abs(x), 700.0))
    return 1.0 / (1.0 + e) if x >= 0 else e / (1.0 + e)


@jit
def _sgn(x):
    return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)


@jit
def _friction_kernel(kind, tanh_rest, sigmoid_viscous, stiction, table, v, applied, out, stuck):
    """The models of this module on (m, n) arrays, into ``out`` (and ``stuck`` with ``stiction``).

    ``kind`` indexes :data:`FRICTION_KINDS`; ``table`` rows are :data:`_ARRAY_FIELDS` then the
    break-away torque.  One definition for every caller (observer, plant checks, batches).
    """
    for i in range(v.shape[0]):
        for j in range(v.shape[1]):
            static, coulomb, viscous_coefficient, stribeck = table[0, j], table[1, j], table[2, j], table[3, j]
            amplitude, steepness, offset, band, limit = table[4, j], table[5, j], table[6, j], table[7, j], table[8, j]
            x = v[i, j]
            viscous = viscous_coefficient * x
            if kind == 2:
                curve = amplitude * (_logistic(steepness * (x + offset)) - _logistic(steepness * offset))
                sliding = curve + viscous if sigmoid_viscous else curve
            else:
                if tanh_rest:
                    # a zero band would divide by zero: the sign function there
                    sign = math.tanh(x / band) if band > 0 else _sgn(x)
                else:
                    sign = 0.0 if abs(x) <= band else _sgn(x)
                if kind == 0:
                    sliding = coulomb * sign + viscous
                else:
                    ratio = x / stribeck
                    decay = math.exp(-min(ratio * ratio, 700.0))
                    sliding = (coulomb + (static - coulomb) * decay) * sign + viscous
                if not tanh_rest and abs(x) <= band:
                    sliding = 0.0
            result = sliding
            if stiction and abs(x) <= band:
                push = applied[i, j]
                if abs(push) < limit:
                    result = push
                    stuck[i, j] = True
                elif limit > 0:
                    result = limit * _sgn(push)
            out[i, j] = result


@dataclass(frozen=True)
class FrictionModel:
    """Friction of ``n`` joints, one model family for all of them.

    Build it with :meth:`from_robot` (the observer's model from the robot description) and derive
    the plant's "true" friction with :meth:`perturbed`.  All coefficient attributes are float
    arrays of shape ``(n,)``; the meaning of each is in ``jointguard.sim.robot.FrictionParams``.

    Attributes
    ----------
    kind : {"paper", "stribeck", "sigmoid"}
        Model family (see the module docstring).
    static_nm : break-away torque τ_s (N·m).
    coulomb_nm : Coulomb torque τ_c (N·m).
    viscous_nm_s_rad : viscous coefficient b (N·m·s/rad).
    stribeck_velocity_rad_s : Stribeck velocity v_s (rad/s).
    sigmoid_amplitude_nm, sigmoid_steepness_s_rad, sigmoid_offset_rad_s : A (N·m), α (s/rad),
        φ (rad/s) of the sigmoid model.
    zero_velocity_band_rad_s : |v| at or below this is "at rest" (rad/s).
    sigmoid_viscous : bool
        Add ``b·v`` to the sigmoid model.
    rest : {"zero", "tanh"}
        What :meth:`torque` does near v = 0 (module docstring).
    """

    kind: str
    static_nm: np.ndarray
    coulomb_nm: np.ndarray
    viscous_nm_s_rad: np.ndarray
    stribeck_velocity_rad_s: np.ndarray
    sigmoid_amplitude_nm: np.ndarray
    sigmoid_steepness_s_rad: np.ndarray
    sigmoid_offset_rad_s: np.ndarray
    zero_velocity_band_rad_s: np.ndarray
    sigmoid_viscous: bool = True
    rest: str = "zero"

    def __post_init__(self):
        if self.kind not in FRICTION_KINDS:
            raise ValueError(f"friction kind {self.kind!r}; expected one of {FRICTION_KINDS}")
        if self.rest not in REST_BEHAVIOURS:
            raise ValueError(f"friction rest behaviour {self.rest!r}; expected one of {REST_BEHAVIOURS}")
        arrays = {name: np.atleast_1d(np.asarray(getattr(self, name), dtype=float)) for name in _ARRAY_FIELDS}
        n = arrays["coulomb_nm"].shape[0]
        for name, arr in arrays.items():
            if arr.ndim != 1:
                raise ValueError(f"friction {name}: shape {arr.shape}; expected one value per joint")
            if arr.shape[0] == 1 and n > 1:
                arr = np.repeat(arr, n)
            if arr.shape != (n,):
                raise ValueError(f"friction {name}: {arr.shape[0]} values; expected {n} (one per joint)")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"friction {name} = {arr.tolist()}; expected finite numbers")
            if name in _NON_NEGATIVE and np.any(arr < 0):
                raise ValueError(f"friction {name} = {arr.tolist()}; expected >= 0")
            if name in _POSITIVE and np.any(arr <= 0):
                raise ValueError(f"friction {name} = {arr.tolist()}; expected > 0")
            arr = arr.copy()
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_params(cls, params: Sequence, kind: str = "paper", *, rest: str = "zero",
                    sigmoid_viscous: bool = True) -> "FrictionModel":
        """Model from one ``FrictionParams`` per joint (``jointguard.sim.robot``)."""
        values = {name: [float(getattr(p, name)) for p in params] for name in _ARRAY_FIELDS}
        return cls(kind=kind, rest=rest, sigmoid_viscous=sigmoid_viscous, **values)

    @classmethod
    def from_robot(cls, robot, kind: str = "paper", *, rest: str = "zero",
                   sigmoid_viscous: bool = True) -> "FrictionModel":
        """The observer's friction model from the robot description's ``[joint.friction]`` tables.

        Parameters
        ----------
        robot : jointguard.sim.robot.Robot
        kind : {"paper", "stribeck", "sigmoid"}
        rest : {"zero", "tanh"}
            Behaviour of :meth:`torque` inside the zero-velocity band.
        sigmoid_viscous : bool
            Add the viscous term to the sigmoid model.
        """
        return cls.from_params([j.friction for j in robot.joints], kind, rest=rest,
                               sigmoid_viscous=sigmoid_viscous)

    def perturbed(self, *, scale_static=1.0, scale_coulomb=1.0, scale_viscous=1.0,
                  scale_stribeck_velocity=1.0, scale_sigmoid_amplitude=1.0, scale_sigmoid_steepness=1.0,
                  sigmoid_offset_shift_rad_s=0.0, kind: str | None = None,
                  rest: str | None = None) -> "FrictionModel":
        """A copy with scaled coefficients: the plant's "true" friction on a real robot.

        Every ``scale_*`` is a factor (scalar or one per joint, >= 0; > 0 for the velocities and
        the steepness); ``sigmoid_offset_shift_rad_s`` adds to φ.  ``kind`` and ``rest`` switch
        the family or the rest behaviour (e.g. a Stribeck plant under a paper-model observer).
        """
        scaled = {
            "static_nm": self.static_nm * np.asarray(scale_static, dtype=float),
            "coulomb_nm": self.coulomb_nm * np.asarray(scale_coulomb, dtype=float),
            "viscous_nm_s_rad": self.viscous_nm_s_rad * np.asarray(scale_viscous, dtype=float),
            "stribeck_velocity_rad_s": self.stribeck_velocity_rad_s * np.asarray(scale_stribeck_velocity, dtype=float),
            "sigmoid_amplitude_nm": self.sigmoid_amplitude_nm * np.asarray(scale_sigmoid_amplitude, dtype=float),
            "sigmoid_steepness_s_rad": self.sigmoid_steepness_s_rad * np.asarray(scale_sigmoid_steepness, dtype=float),
            "sigmoid_offset_rad_s": self.sigmoid_offset_rad_s + np.asarray(sigmoid_offset_shift_rad_s, dtype=float),
        }
        return replace(self, kind=self.kind if kind is None else kind, rest=self.rest if rest is None else rest,
                       **scaled)

    # ----------------------------------------------------------------- evaluation
    @property
    def n(self) -> int:
        """Number of joints."""
        return self.coulomb_nm.shape[0]

    @property
    def break_away_nm(self) -> np.ndarray:
        """Torque (N·m) a resting joint holds before it slips (0 for the sigmoid model)."""
        if self.kind == "sigmoid":
            return np.zeros(self.n)
        return np.maximum(self.static_nm, self.coulomb_nm)

    def _velocity(self, velocity_rad_s) -> np.ndarray:
        v = np.asarray(velocity_rad_s, dtype=float)
        if v.ndim == 0 or v.shape[-1] != self.n:
            raise ValueError(f"joint velocity: shape {v.shape}; expected (..., {self.n})")
        if not np.isfinite(v).all():
            raise ValueError(f"joint velocity contains non-finite values: {v.tolist()}")
        return v

    def _table(self) -> np.ndarray:
        """The coefficients as the kernel's (9, n) table (rows: :data:`_ARRAY_FIELDS`, break-away)."""
        table = self.__dict__.get("_kernel_table")
        if table is None:
            table = np.array([getattr(self, name) for name in _ARRAY_FIELDS] + [self.break_away_nm])
            object.__setattr__(self, "_kernel_table", table)     # a cache, not a field
        return table

    def _evaluate(self, v: np.ndarray, applied: np.ndarray | None):
        shape = v.shape
        flat_v = v.reshape(-1, self.n) if v.flags.c_contiguous else np.ascontiguousarray(v).reshape(-1, self.n)
        out = np.empty(flat_v.shape)
        stuck = np.zeros(flat_v.shape, dtype=np.bool_)
        if applied is None:
            flat_applied = flat_v
        else:
            flat_applied = np.ascontiguousarray(applied).reshape(-1, self.n)
        _friction_kernel(_KIND_CODES[self.kind], self.rest == "tanh", self.sigmoid_viscous,
                         applied is not None, self._table(), flat_v, flat_applied, out, stuck)
        return out.reshape(shape), stuck.reshape(shape)

    def torque(self, velocity_rad_s) -> np.ndarray:
        """Friction torque τ_f(v) (N·m) without applied-torque knowledge: the observer's term.

        Parameters
        ----------
        velocity_rad_s : array_like, shape (n,) or (..., n)
            Joint velocities (rad/s).

        Returns
        -------
        ndarray, same shape
            Friction torque along the velocity (N·m).  Inside the zero-velocity band it is 0,
            viscous term included, for ``rest="zero"`` (paper and Stribeck; the sigmoid is
            continuous and 0 at v = 0 by construction, so it has no band).
        """
        return self._evaluate(self._velocity(velocity_rad_s), None)[0]

    def stiction_torque(self, velocity_rad_s, applied_torque_nm) -> tuple[np.ndarray, np.ndarray]:
        """Friction with the stick/slip rule of eq. 16, for the plant.

        Parameters
        ----------
        velocity_rad_s : array_like, shape (n,) or (..., n)
            Joint velocities (rad/s).
        applied_torque_nm : array_like, same shape
            Net torque on each joint that friction has to balance to hold it (N·m): the torque
            that would accelerate the joint if there were no friction (e.g. τ_m + τ_ext − C q̇ − g
            projected on the joint, as the plant defines it).

        Returns
        -------
        friction_nm : ndarray
            Friction torque along the velocity (N·m).  Inside the zero-velocity band: the applied
            torque itself if it is below the break-away torque (the joint sticks), else
            ``break_away · sgn(applied)``; outside the band: :meth:`torque`.
        stuck : ndarray of bool
            True where the joint sticks (the plant should hold its velocity at zero).
        """
        v = self._velocity(velocity_rad_s)
        applied = np.asarray(applied_torque_nm, dtype=float)
        if applied.shape != v.shape:
            raise ValueError(f"applied torque: shape {applied.shape}; expected {v.shape} (as the velocity)")
        if not np.isfinite(applied).all():
            raise ValueError(f"applied torque contains non-finite values: {applied.tolist()}")
        return self._evaluate(v, applied)

    def describe(self) -> dict:
        """JSON-friendly parameters (for logs and ``jointguard`` CLI output)."""
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            out[f.name] = value.tolist() if isinstance(value, np.ndarray) else value
        return out
