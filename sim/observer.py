"""The floating-point reference momentum observer: residual, detection, isolation, identification.

Owns the float (numpy) model of the generalized-momentum observer of the seed paper (eq. 15;
De Luca & Mattone, ICRA 2003 — the paper's ref. 21) as the FPGA will run it: it consumes the
integers the FPGA sees (current ADC codes and encoder counts; the velocity is estimated from
positions, never taken from the simulator), and produces the residual, the two-level per-joint
detection flags with latching, the isolated link, the contact-force identification and the
actuator-fault diagnosis.  It is the reference the bit-exact fixed-point model and the HDL are
compared with.  It must not compute dynamics (``sim.dynamics``), model sensors (``sim.sensors``)
or friction (``sim.friction``), nor simulate the plant.

Model and sign convention
-------------------------
``M(q) q̈ + C(q,q̇) q̇ + g(q) = τ_m − τ_f + τ_ext`` (design.md §4), ``τ_m = n·T_c·i_m``,
``p = M(q) q̇``, ``ṗ = τ_m − τ_f + τ_ext + β`` with ``β = Cᵀq̇ − g``.  The paper (eq. 2, 11) puts
the external torque on the other side: ``τ_ext,paper = −τ_ext`` and its residual estimates
``τ_ext,paper + τ_f = −(τ_ext − τ_f)``; flags compare magnitudes, so only the sign of reported
torques differs.  The residual

    r(t) = K [ p(t) − p(0) − ∫₀ᵗ (τ_m − τ̂_f + β + r) ds ],   r(0) = 0

obeys ``ṙ = K (d − r)`` with the disturbance ``d = ṗ − u``, ``u = τ_m − τ̂_f + β`` the torque the
observer knows: ``d = τ_ext + (τ̂_f − τ_f)``, i.e. τ_ext plus the friction-model error.

Discretization (sample period T, per-joint gain K)
--------------------------------------------------
Over one sample ``[t_{k−1}, t_k]`` the lag has the exact solution

    r_k = e^{−KT} r_{k−1} + ∫ K e^{−K(t_k − s)} d(s) ds.

The observer knows p only at the samples, so it takes d constant over the sample and equal to its
mean ``d̄_k = (p_k − p_{k−1}) / T − ū_k``.  The momentum term is exact (∫ṗ = Δp); ``ū_k`` is the
mean of the known torque over the sample: the motor current sampled at t_k is taken as the one
held over ``(t_{k−1}, t_k]`` (the drive holds each current command for one period and the ADC
samples at its end — the plant must sample that way), and the smooth terms β − τ̂_f are taken at
the sample's middle: the trapezoid ``½(s_k + s_{k−1})`` of exact point samples
(:meth:`MomentumObserver.update_physical`), or the newest value when the velocity is an encoder
difference, which is already the mean over the sample (:meth:`MomentumObserver.update`, the
FPGA's form: no state beyond p_{k−1} and r_{k−1}).  Then, with ``a = e^{−KT}``:

* ``"exact"``:  ``r_k = a·r_{k−1} + (1 − a)·d̄_k``.  Exact at the samples when τ_ext is constant
  over each sample (e.g. a step on a sample instant) and ū is the true mean; stable for every
  K·T > 0 (0 < a < 1) and unbiased (unit DC gain).
* ``"euler"`` (the paper's forward-Euler integral): ``r_k = (1 − K·T)·r_{k−1} + K·T·d̄_k``, which
  is algebraically the same as ``r_k = K (p_k − p_0 − Σ_j T (ū_j + r_{j−1}))``.  Unit DC gain,
  but the step response is ``1 − (1 − KT)^k`` instead of ``1 − e^{−KTk}``: it overshoots and
  oscillates for 1 < K·T < 2 and diverges for K·T > 2.

Recorded logs have their own, varying steps: :meth:`MomentumObserver.update_logged` takes each
sample's interval Δt_k and uses ``a_k = e^{−K·Δt_k}`` and ``d̄_k = Δp/Δt_k − ū_k`` — the same
exact solution, with no resampling (:func:`lag_weights` gives the weights).

The momentum at a sample uses the velocity estimate from encoder differences, which is the mean
velocity over the last period (half a period old) and moves in steps of one count per period;
on paper-2r swings at 1 kHz (tests/test_observer.py) this costs at most about 0.07 N·m of
residual error against exact velocities (9e-6 N·m), far below the 2 N·m threshold.

Friction compensation
---------------------
With a friction model, the default ``friction_compensation="integrand"`` subtracts the model,
evaluated at the estimated velocity, inside the integral (``u = τ_m − τ̂_f + β``), so the residual
estimates τ_ext directly and detection is ``|r_i| > r_th,i``; friction-model jumps (a velocity
estimate crossing the zero band) are filtered by the same lag as everything else.
``"comparison"`` is the paper's form: the residual integrates ``τ_m + β`` only
(``r → τ_ext − τ_f``) and the model is added at the comparison, ``|r_i + τ̂_f,i| > r_th,i``
(design.md's ``|r_i − τ_f,model,i|`` in the paper's sign).  ``friction=None`` is the paper's
uncompensated residual.  The friction model's v = 0 behaviour is documented in ``sim.friction``.

Detection, isolation, identification, faults
--------------------------------------------
Two thresholds per joint: ``|τ̂_ext,i| > contact`` reports (contact flag), ``> collision`` sets
the stop flag; both latch until :meth:`MomentumObserver.clear_latch`.  A contact force F on link
c gives ``τ_ext = J_cᵀ F``, zero on the joints after c, so the last joint with a reportable
residual names the link (``isolated_link``, 0-based: the child link of that joint);
:meth:`MomentumObserver.contact_force` solves ``F = pinv(J_cᵀ) τ̂_ext``.  An actuator fault of
joint i (torque loss ``τ = (1 − α) τ_cmd``, current-sensor offset) shows on residual i alone:
:meth:`MomentumObserver.diagnose` separates it from a collision (see there).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .friction import _KIND_CODES, FrictionModel, _friction_kernel
from .kernels import jit
from .observer_config import FRICTION_COMPENSATIONS, INTEGRATIONS, REST_FRICTIONS, ObserverConfig
from .sensors import CurrentDecoder, EncoderQuantizer, VelocityEstimator, _all_finite

__all__ = ["ObserverOutput", "FaultDiagnosis", "MomentumObserver", "lag_weights", "motion_threshold_nm"]

#: Where the friction model enters (the observer_config choice "none" is ``friction=None`` here).
_COMPENSATIONS = tuple(c for c in FRICTION_COMPENSATIONS if c != "none")
# rest_friction (``sim.observer_config.REST_FRICTIONS``): what the friction model gives a joint
# whose estimated velocity is in the zero band: "model" — the model's own rest value (0,
# ``sim.friction``); "stiction" — the paper's eq. 16 stick branch, friction = clip(τ_m + β, ±τ_s),
# so stiction holding the motor's torque is not mistaken for a push (a push smaller than τ_s on a
# resting joint is then not seen: it does not move the joint either).


@dataclass(frozen=True)
class ObserverOutput:
    """One observer sample.  Arrays have shape (n,); torques in N·m.

    Attributes
    ----------
    sample_index : samples since reset (1 for the first update).
    residual_nm : the observer state r.
    external_torque_nm : τ̂_ext, what the thresholds see (= r, or r + τ̂_f in "comparison" mode).
    friction_torque_nm : friction model at the estimated velocity (0 without a model).
    motor_torque_nm : τ_m = n·T_c·i_m from the decoded currents.
    momentum_nms : p = M(q) q̇ (N·m·s).
    position_rad, velocity_rad_s : q from the counts, q̇ estimated from the counts.
    contact, collision : bool, |τ̂_ext| above the contact / collision threshold now.
    contact_latched, collision_latched : bool, ever set since reset or clear_latch().
    stop : bool, any collision_latched: the hardware stop request.
    isolated_link : int or None, the last joint with a contact flag now (its child link).
    """

    sample_index: int
    residual_nm: np.ndarray
    external_torque_nm: np.ndarray
    friction_torque_nm: np.ndarray
    motor_torque_nm: np.ndarray
    momentum_nms: np.ndarray
    position_rad: np.ndarray
    velocity_rad_s: np.ndarray
    contact: np.ndarray
    collision: np.ndarray
    contact_latched: np.ndarray
    collision_latched: np.ndarray
    stop: bool
    isolated_link: int | None


@dataclass(frozen=True)
class FaultDiagnosis:
    """What :meth:`MomentumObserver.diagnose` concluded.

    Attributes
    ----------
    kind : {"none", "collision", "actuator_fault"}
    link : int or None, link of the collision (0-based): the isolated link (last joint above its
        contact threshold), or the link of the contact point whose history fit decided, which can
        be further out when the later joints' residuals stay below their thresholds.
    actuator : int or None, faulty joint.
    torque_loss_fraction : float or None, α̂ of ``τ_delivered = (1 − α) τ_m`` (fault only).
    torque_offset_nm : float or None, constant torque the drive misses (N·m): a current-sensor
        offset δ (A) shows as ``n·T_c·δ``.
    current_offset_a : float or None, ``torque_offset_nm / (n·T_c)`` (A).
    force_n : (3,) array or None, contact force at the matching contact point (N, base frame).
    contact_point : str or None, name of that point in ``robot.contact_points``.
    contact_consistent : bool or None, whether a contact at a known point can produce the present
        residual (single-residual case; None when no point lies on a link that could).
    fit_r2 : float or None, share of the residual history's energy the deciding hypothesis
        explains (0 … 1).
    ambiguous : bool, a contact and an actuator fault explain the residual equally well (or
        there was too little history, or no contact point to test).
    reason : str, one sentence for logs.
    """

    kind: str
    link: int | None = None
    actuator: int | None = None
    torque_loss_fraction: float | None = None
    torque_offset_nm: float | None = None
    current_offset_a: float | None = None
    force_n: np.ndarray | None = None
    contact_point: str | None = None
    contact_consistent: bool | None = None
    fit_r2: float | None = None
    ambiguous: bool = False
    reason: str = ""


def lag_weights(gain_per_s, interval_s, discretization: str = "exact"):
    """``(old, new)`` weights of the residual recursion ``r_k = old·r_{k−1} + new·d̄_k`` over a
    sample of ``interval_s`` (s, scalar or array broadcasting with the gains, 1/s): ``new =
    1 − e^{−K·Δt}`` ("exact") or ``K·Δt`` ("euler"), ``old = 1 − new`` (module docstring)."""
    kt = np.asarray(gain_per_s, dtype=float) * np.asarray(interval_s, dtype=float)
    weight_new = -np.expm1(-kt) if discretization == "exact" else kt     # 1 − e^{−KT}, accurate for small KT
    return 1.0 - weight_new, weight_new


def motion_threshold_nm(coefficients, velocity_rad_s, motor_torque_nm) -> np.ndarray:
    """Motion-dependent threshold ``r_th,i = c0,i + c1,i·|q̇_i| + c2,i·|τ_m,i|`` (N·m).

    ``coefficients`` (n, 3): c0 (N·m), c1 (N·m·s/rad), c2 (N·m per N·m of motor torque);
    ``velocity_rad_s``, ``motor_torque_nm``: (..., n)."""
    c = np.asarray(coefficients, dtype=float)
    return c[:, 0] + c[:, 1] * np.abs(velocity_rad_s) + c[:, 2] * np.abs(motor_torque_nm)


def _finite_vector(value, n: int, what: str) -> np.ndarray:
    arr = np.array(value, dtype=float)          # a copy: callers may reuse their buffers
    if arr.shape != (n,):
        raise ValueError(f"{what}: shape {arr.shape}; expected ({n},)")
    if not _all_finite(arr):
        raise ValueError(f"{what} = {arr.tolist()}; expected finite numbers")
    return arr


def _per_joint_positive(value, n: int, what: str) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.ndim != 1 or arr.shape[0] not in (1, n):
        raise ValueError(f"{what}: shape {np.shape(value)}; expected a scalar or ({n},)")
    arr = np.broadcast_to(arr, (n,)).copy()
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"{what} = {arr.tolist()}; expected finite values > 0")
    return arr


_new_output = object.__new__

# Rows of the observer's state (one (7, n) array per sample, ``MomentumObserver._rows``); the
# first two are ``Dynamics.observer_terms``' output (p, β), written there directly.
_MOMENTUM, _BIAS, _SMOOTH, _FRICTION, _RESIDUAL, _LAGGED, _EXTERNAL = range(7)
_ROWS = 7


@jit
def _smooth_terms(velocity, tau_m, friction_mode, friction_table, rows):
    """``_state_terms`` of :class:`MomentumObserver` into ``rows``: β − τ̂_f in the integrand
    (_SMOOTH) and τ̂_f (_FRICTION) at one sample, from p (_MOMENTUM) and β (_BIAS) there.

    ``friction_mode`` (int64, 6): friction on, in the integrand, the stick branch (needs
    ``tau_m``), then ``sim.friction``'s kernel kind, tanh rest and sigmoid viscous flags.
    Returns False if the velocity is not finite (nothing useful written).
    """
    n = velocity.shape[0]
    for j in range(n):
        if not math.isfinite(velocity[j]):
            return False
    v = np.empty((1, n))
    applied = np.empty((1, n))
    friction = np.zeros((1, n))
    stuck = np.zeros((1, n), dtype=np.bool_)
    for j in range(n):
        v[0, j] = velocity[j]
        applied[0, j] = tau_m[j] + rows[_BIAS, j]
    if friction_mode[0] != 0:
        _friction_kernel(friction_mode[3], friction_mode[4] != 0, friction_mode[5] != 0, friction_mode[2] != 0,
                         friction_table, v, applied if friction_mode[2] != 0 else v, friction, stuck)
    for j in range(n):
        rows[_FRICTION, j] = friction[0, j]
        # bias − τ̂_f, or bias − 0·τ̂_f ("comparison": the model enters at the comparison)
        rows[_SMOOTH, j] = rows[_BIAS, j] - (friction[0, j] if friction_mode[1] != 0 else 0.0 * friction[0, j])
    return True


@jit
def _lag_step(tau_m, velocity, friction_mode, friction_table, previous, levels, period, trapezoid, comparison, rows,
              previous_flags, flags, history_e, position):
    """One sample of the residual recursion (``MomentumObserver._step``, module docstring) into
    ``rows`` (the new state, rows as ``previous``; p and β already there) and ``flags`` (contact, collision now; then the
    contact and collision latches: ``previous_flags``' latches or'ed with the flags now).
    ``levels``: the lag weights (old, new) and the thresholds (contact, collision), (4, n).

    When the result is finite, row ``position`` of ``history_e`` gets r + the lag of τ̂_f
    (``MomentumObserver._history_push``'s ``e``).  Returns (status, isolated, stop): status 0
    (ok), 1 (non-finite velocity) or 2 (non-finite residual: the latches and the history are
    then not written); isolated the last joint with a contact flag, −1 for none; stop, any
    collision latch set.  The operations are numpy's element-wise ones written out per joint, in
    the same order and with no fused multiply-add, so the results equal the numpy form's bit for
    bit (tests/test_observer.py).
    """
    n = tau_m.shape[0]
    if not _smooth_terms(velocity, tau_m, friction_mode, friction_table, rows):
        return 1, -1, False
    finite = True
    isolated = -1
    for j in range(n):
        smooth, friction = rows[_SMOOTH, j], rows[_FRICTION, j]
        if trapezoid:
            smooth_mean = 0.5 * (smooth + previous[_SMOOTH, j])
            friction_mean = 0.5 * (friction + previous[_FRICTION, j])
        else:
            smooth_mean, friction_mean = smooth, friction
        known_mean = tau_m[j] + smooth_mean
        disturbance = (rows[_MOMENTUM, j] - previous[_MOMENTUM, j]) / period - known_mean
        residual = levels[0, j] * previous[_RESIDUAL, j] + levels[1, j] * disturbance
        finite = finite and math.isfinite(residual)
        rows[_RESIDUAL, j] = residual
        rows[_EXTERNAL, j] = residual + friction if comparison else residual
        rows[_LAGGED, j] = (levels[0, j] * previous[_LAGGED, j] + levels[1, j] * friction_mean
                            if comparison else previous[_LAGGED, j])
        magnitude = abs(rows[_EXTERNAL, j])
        flags[0, j] = magnitude > levels[2, j]
        flags[1, j] = magnitude > levels[3, j]
        if flags[0, j]:
            isolated = j
    if not finite:
        return 2, -1, False
    stop = False
    for j in range(n):
        flags[2, j] = previous_flags[2, j] or flags[0, j]
        flags[3, j] = previous_flags[3, j] or flags[1, j]
        stop = stop or flags[3, j]
        history_e[position, j] = rows[_RESIDUAL, j] + rows[_LAGGED, j]
    return 0, isolated, stop


class MomentumObserver:
    """Generalized-momentum observer of one robot (module docstring for the method).

    Parameters
    ----------
    robot : jointguard.sim.robot.Robot
    dynamics : jointguard.sim.dynamics.Dynamics
        Its rigid-body model (``observer_terms`` gives p and β = Cᵀq̇ − g).
    sample_period_s : float
        Observer period T (s).
    gain_per_s : float or (n,) array
        Observer gain K per joint (1/s); the paper uses 10.
    contact_threshold_nm, collision_threshold_nm : float or (n,) array
        Per-joint thresholds (N·m), ``0 < contact <= collision``; the paper's single level is
        2 N·m; Franka's examples use 10–20 N·m.
    discretization : {"exact", "euler"}
    friction : FrictionModel or None
        The observer's friction model (``FrictionModel.from_robot``), or None for the paper's
        uncompensated residual.
    friction_compensation : {"integrand", "comparison"}
        Where the model is subtracted (module docstring).
    current_decoder : CurrentDecoder or None
        Code → current conversion; default the nominal ``CurrentDecoder.from_robot(robot)``.
    velocity_cutoff_hz : float or None
        Optional low-pass of the velocity estimate (``VelocityEstimator``); default none.
    history_s : float
        How much history (s) :meth:`diagnose` can look back on.
    rest_friction : {"model", "stiction"}
        Friction of a joint at rest (``sim.observer_config.REST_FRICTIONS``).

    Raises
    ------
    ValueError
        Any parameter out of range; the message names it and the allowed range.
    """

    def __init__(self, robot, dynamics, sample_period_s: float, gain_per_s, contact_threshold_nm,
                 collision_threshold_nm, *, discretization: str = "exact", friction: FrictionModel | None = None,
                 friction_compensation: str = "integrand", current_decoder: CurrentDecoder | None = None,
                 velocity_cutoff_hz=None, history_s: float = 1.0, rest_friction: str = "model"):
        if dynamics.n != robot.n_dof:
            raise ValueError(f"dynamics has {dynamics.n} DOF; the robot has {robot.n_dof}")
        self.robot = robot
        self.dynamics = dynamics
        self.n = n = robot.n_dof
        period = float(sample_period_s)
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"sample_period_s = {sample_period_s!r}; expected a finite value > 0 (s)")
        self.sample_period_s = period
        if discretization not in INTEGRATIONS:
            raise ValueError(f"discretization {discretization!r}; expected one of {INTEGRATIONS}")
        self.discretization = discretization
        if friction is not None:
            if not isinstance(friction, FrictionModel):
                raise ValueError(f"friction: {type(friction).__name__}; expected a FrictionModel or None")
            if friction.n != n:
                raise ValueError(f"friction model has {friction.n} joints; the robot has {n}")
        if friction_compensation not in _COMPENSATIONS:
            raise ValueError(f"friction_compensation {friction_compensation!r}; expected one of "
                             f"{_COMPENSATIONS}")
        self.friction = friction
        self.friction_compensation = friction_compensation
        if rest_friction not in REST_FRICTIONS:
            raise ValueError(f"rest_friction {rest_friction!r}; expected one of {REST_FRICTIONS}")
        self.rest_friction = rest_friction
        self._friction_mode_cache: dict = {}
        self.current_decoder = current_decoder or CurrentDecoder.from_robot(robot)
        if self.current_decoder.n != n:
            raise ValueError(f"current decoder has {self.current_decoder.n} joints; the robot has {n}")
        self.encoder = EncoderQuantizer.from_robot(robot)
        self._velocity = VelocityEstimator.from_robot(robot, period, velocity_cutoff_hz)
        self.torque_per_amp_nm_a = robot.torque_per_amp()
        history = float(history_s)
        if not (math.isfinite(history) and history >= 0):
            raise ValueError(f"history_s = {history_s!r}; expected a finite value >= 0 (s)")
        self._history_len = max(2, int(round(history / period)) + 1)
        self.set_gain(gain_per_s)
        self.set_thresholds(contact_threshold_nm, collision_threshold_nm)
        self._mode: str | None = None
        self._clear_state(np.zeros(n))

    @classmethod
    def from_config(cls, robot, dynamics, config: ObserverConfig, **kw) -> "MomentumObserver":
        """The observer ``config`` describes (``sim.observer_config``): the same settings the
        compiled program is built from.  ``kw``: the other constructor arguments."""
        friction = (None if config.friction_compensation == "none"
                    else FrictionModel.from_params(config.friction, config.friction_kind))
        observer = cls(robot, dynamics, config.sample_period_s, np.array(config.gain_per_s),
                       np.array(config.contact_threshold_nm), np.array(config.collision_threshold_nm),
                       discretization=config.integration, friction=friction,
                       friction_compensation="integrand" if friction is None else config.friction_compensation,
                       rest_friction=config.rest_friction, **kw)
        if config.motion_thresholds is not None:
            observer.set_motion_thresholds(*config.motion_thresholds)
        return observer

    # ----------------------------------------------------------------- configuration
    def set_gain(self, gain_per_s) -> None:
        """Set K (1/s, scalar or per joint, > 0); the residual state is kept.

        Any K·T is accepted so that the forward-Euler form can be studied; it is unstable for
        K·T > 2 (see :attr:`discrete_pole`).  :meth:`diagnose` assumes K did not change during
        the history it looks at.
        """
        gain = _per_joint_positive(gain_per_s, self.n, "gain_per_s")
        gain.setflags(write=False)          # read-only: set_gain is the way to change it
        self.gain_per_s = gain
        self._weight_old, self._weight_new = lag_weights(gain, self.sample_period_s, self.discretization)
        self._update_levels()

    def set_thresholds(self, contact_threshold_nm, collision_threshold_nm) -> None:
        """Set the two per-joint thresholds (N·m), ``0 < contact <= collision``."""
        contact = _per_joint_positive(contact_threshold_nm, self.n, "contact_threshold_nm")
        collision = _per_joint_positive(collision_threshold_nm, self.n, "collision_threshold_nm")
        bad = contact > collision
        if np.any(bad):
            raise ValueError(f"thresholds out of order on joint(s) {np.flatnonzero(bad).tolist()}: "
                             f"contact_threshold_nm {contact.tolist()} > collision_threshold_nm "
                             f"{collision.tolist()}; expected contact <= collision")
        contact.setflags(write=False)       # read-only: _update_levels keeps a copy for the update
        collision.setflags(write=False)
        self.contact_threshold_nm = contact
        self.collision_threshold_nm = collision
        self.motion_thresholds = None
        self._update_levels()

    def _update_levels(self) -> None:
        """:func:`_lag_step`'s (4, n) lag weights and fixed thresholds, kept with the settings."""
        if hasattr(self, "contact_threshold_nm"):
            self._levels = np.array([self._weight_old, self._weight_new, self.contact_threshold_nm,
                                     self.collision_threshold_nm], dtype=float)

    def set_motion_thresholds(self, contact_coefficients, collision_coefficients) -> None:
        """Thresholds that follow the motion (:func:`motion_threshold_nm`), replacing the fixed
        levels in the comparison: per joint ``(c0, c1, c2)``, arrays (n, 3), all >= 0, c0 > 0,
        contact <= collision coefficient by coefficient.  :meth:`set_thresholds` returns to
        fixed levels.  The compiled engine computes the same thresholds (``ObserverConfig``'s
        ``*_threshold_motion`` slopes, ``host_tools.compiler``)."""
        contact = np.array(contact_coefficients, dtype=float)
        collision = np.array(collision_coefficients, dtype=float)
        for what, c in (("contact", contact), ("collision", collision)):
            if c.shape != (self.n, 3) or not np.all(np.isfinite(c)) or np.any(c < 0) or np.any(c[:, 0] <= 0):
                raise ValueError(f"{what} motion-threshold coefficients {c.tolist()}; expected ({self.n}, 3) finite "
                                 "values (c0 > 0 N·m, c1 >= 0 N·m·s/rad, c2 >= 0)")
        if np.any(contact > collision):
            raise ValueError(f"motion-threshold coefficients out of order: contact {contact.tolist()} > collision "
                             f"{collision.tolist()}; expected contact <= collision")
        self.motion_thresholds = (contact, collision)

    @property
    def discrete_pole(self) -> np.ndarray:
        """Per-joint pole of the residual recursion (e^{−KT} or 1 − KT); stable iff |pole| < 1."""
        return self._weight_old.copy()

    # ----------------------------------------------------------------- state
    def _clear_state(self, q: np.ndarray) -> None:
        n, h = self.n, self._history_len
        # the last sample's p, β, β − τ̂_f (integrand part), τ̂_f, r, the lag of τ̂_f ("comparison"
        # mode only, for diagnose) and τ̂_ext, rows _MOMENTUM … _EXTERNAL: a new array each sample
        self._rows = np.zeros((_ROWS, n))
        self._q = q.copy()
        self._index = 0
        # the last sample's contact and collision flags, then its contact and collision latches
        self._flags = np.zeros((4, n), dtype=bool)
        self._last: ObserverOutput | None = None
        self._hist = {key: np.zeros((h, n)) for key in ("e", "tm", "q")}
        self._hist_pos = 0        # next row to write
        self._hist_count = 0

    def _history_push(self, e, tm, q) -> None:
        pos = self._hist_pos
        hist = self._hist
        hist["e"][pos] = e
        hist["tm"][pos] = tm
        hist["q"][pos] = q
        self._hist_pos = (pos + 1) % self._history_len
        self._hist_count = min(self._hist_count + 1, self._history_len)

    def _friction_mode(self, stiction: bool) -> tuple:
        """``(mode, table)`` of :func:`_lag_step` for the present friction settings."""
        friction = self.friction
        cached = self._friction_mode_cache.get(stiction)
        if (cached is not None and cached[0] is friction and cached[1] == self.friction_compensation
                and cached[2] == self.rest_friction):
            return cached[3]
        if friction is None:
            mode = (np.array([0, 1 if self.friction_compensation == "integrand" else 0, 0, 0, 0, 0]), np.zeros((9, self.n)))
        else:
            mode = (np.array([1, 1 if self.friction_compensation == "integrand" else 0,
                              1 if stiction and self.rest_friction == "stiction" else 0, _KIND_CODES[friction.kind],
                              1 if friction.rest == "tanh" else 0, 1 if friction.sigmoid_viscous else 0]),
                    friction._table())
        self._friction_mode_cache[stiction] = (friction, self.friction_compensation, self.rest_friction, mode)
        return mode

    def _state_terms(self, q, qd, tau_m=None):
        """(p, β − τ̂_f in the integrand, τ̂_f) at one sample.

        With ``rest_friction="stiction"`` and the motor torque known, a joint whose estimated
        velocity is inside the zero band gets the paper's eq. 16 stick branch: the friction
        balances what the observer knows acts on it, ``clip(τ_m + β, ±τ_s)``.
        """
        flat = np.zeros(_ROWS * self.n)
        qd = np.ascontiguousarray(qd, dtype=float)
        self.dynamics.observer_terms_into(np.ascontiguousarray(q, dtype=float), qd, flat)
        mode, table = self._friction_mode(tau_m is not None)
        rows = flat.reshape(_ROWS, self.n)
        if not _smooth_terms(qd, np.zeros(self.n) if tau_m is None else tau_m, mode, table, rows):
            raise ValueError(f"joint velocity contains non-finite values: {qd.tolist()}")
        return rows[_MOMENTUM], rows[_SMOOTH], rows[_FRICTION]

    def reset(self, q0_counts) -> None:
        """Start at rest at the angle given by encoder counts, with r = 0.

        Parameters
        ----------
        q0_counts : (n,) int
            Encoder counts now; the arm is assumed at rest (velocity estimate 0, so p(0) = 0).
            Latched flags are cleared.
        """
        q = self.encoder.position(q0_counts)          # validates shape and integer type
        terms = self._state_terms(q, np.zeros(self.n))
        self._velocity.reset(q0_counts)
        self._clear_state(q)
        self._mode = "counts"
        self._commit_initial(*terms)

    def reset_physical(self, q_rad, qd_rad_s=None) -> None:
        """Start from exact physical values (tests, and the float reference of exact data).

        Parameters
        ----------
        q_rad, qd_rad_s : (n,) joint angles (rad) and velocities (rad/s, default 0); p(0) is
            computed from them, so the arm need not be at rest.  Latched flags are cleared.
        """
        q = _finite_vector(q_rad, self.n, "q_rad")
        qd = np.zeros(self.n) if qd_rad_s is None else _finite_vector(qd_rad_s, self.n, "qd_rad_s")
        terms = self._state_terms(q, qd)
        self._clear_state(q)
        self._mode = "physical"
        self._commit_initial(*terms)

    def _commit_initial(self, momentum, smooth, friction) -> None:
        self._rows[_MOMENTUM] = momentum
        self._rows[_SMOOTH] = smooth
        self._rows[_FRICTION] = friction
        zero = np.zeros(self.n)
        self._history_push(e=zero, tm=zero, q=self._q)

    def load_history(self, residual_nm, motor_torque_nm, position_rad) -> None:
        """Make recorded rows (oldest first, each (m, n): residual N·m with the friction model in
        the integrand, motor torque N·m, joint angles rad) the history :meth:`diagnose` looks
        at, the last row the present output: the diagnosis of a run simulated elsewhere (the
        batch kernel, ``sim.batch``).  Only the newest ``history_s`` are kept."""
        rows = {"e": np.asarray(residual_nm, float), "tm": np.asarray(motor_torque_nm, float),
                "q": np.asarray(position_rad, float)}
        if any(r.ndim != 2 or r.shape[1] != self.n or r.shape[0] != rows["e"].shape[0] or r.shape[0] < 1
               for r in rows.values()):
            raise ValueError(f"history rows: shapes {[r.shape for r in rows.values()]}; expected equal (m >= 1, {self.n})")
        self._clear_state(rows["q"][-1])
        kept = min(rows["e"].shape[0], self._history_len)
        for key, row in rows.items():
            self._hist[key][:kept] = row[-kept:]
        self._hist_pos = kept % self._history_len
        self._hist_count = kept
        last = rows["e"][-1]
        zero = np.zeros(self.n)
        self._last = ObserverOutput(
            sample_index=rows["e"].shape[0], residual_nm=last, external_torque_nm=last, friction_torque_nm=zero,
            motor_torque_nm=rows["tm"][-1], momentum_nms=zero, position_rad=rows["q"][-1], velocity_rad_s=zero,
            contact=np.abs(last) > self.contact_threshold_nm, collision=np.abs(last) > self.collision_threshold_nm,
            contact_latched=np.zeros(self.n, bool), collision_latched=np.zeros(self.n, bool), stop=False,
            isolated_link=None)

    def clear_latch(self) -> None:
        """Release the latched contact/collision flags (after the reaction is complete)."""
        flags = self._flags.copy()          # the last output keeps its own latches
        flags[2:] = False
        self._flags = flags

    @property
    def residual_nm(self) -> np.ndarray:
        """Present residual r (N·m)."""
        return self._rows[_RESIDUAL].copy()

    @property
    def last_output(self) -> ObserverOutput | None:
        return self._last

    # ----------------------------------------------------------------- update
    def update(self, current_codes, encoder_counts, velocity_rad_s=None) -> ObserverOutput:
        """One sample from what the FPGA sees.

        Parameters
        ----------
        current_codes : (n,) int
            Hall-sensor ADC codes (0 … 2^bits − 1).
        encoder_counts : (n,) int
            Encoder counts after 4x decoding.
        velocity_rad_s : (n,) array, optional
            The front end's velocity estimate from the same encoders (edge-timed, M/T:
            ``sim.sensors.EdgeTimedVelocity``), when it has one; default the observer's own
            backward difference of the counts.

        Returns
        -------
        ObserverOutput

        Raises
        ------
        ValueError
            Wrong shape, non-integer or out-of-range codes; the state is unchanged.
        RuntimeError
            Called before :meth:`reset`, or after :meth:`reset_physical`.
        """
        if self._mode != "counts":
            raise RuntimeError("update() needs reset(q0_counts) first (update_physical() pairs with reset_physical())")
        current = self.current_decoder.current(current_codes)
        q = self.encoder.position(encoder_counts)
        if velocity_rad_s is None:
            velocity = self._velocity.peek(encoder_counts)
        elif (type(velocity_rad_s) is np.ndarray and velocity_rad_s.dtype == np.float64
              and velocity_rad_s.shape == (self.n,)):
            velocity = velocity_rad_s.copy()        # a copy: callers may reuse their buffers; _step checks it
        else:
            velocity = _finite_vector(velocity_rad_s, self.n, "velocity_rad_s")
        out = self._step(self.torque_per_amp_nm_a * current, q, velocity, trapezoid=False)
        self._velocity._consume(encoder_counts)
        return out

    def update_currents(self, i_motor_a, encoder_counts, velocity_rad_s) -> ObserverOutput:
        """:meth:`update` with the motor currents already decoded (A), e.g. the FPGA front end's
        corrected and averaged currents, as ``jointguard verify`` feeds them to all three models."""
        if self._mode != "counts":
            raise RuntimeError("update_currents() needs reset(q0_counts) first")
        current = _finite_vector(i_motor_a, self.n, "i_motor_a")
        q = self.encoder.position(encoder_counts)
        velocity = _finite_vector(velocity_rad_s, self.n, "velocity_rad_s")
        out = self._step(self.torque_per_amp_nm_a * current, q, velocity, trapezoid=False)
        self._velocity._consume(encoder_counts)
        return out

    def update_physical(self, i_motor_a, q_rad, qd_rad_s) -> ObserverOutput:
        """One sample from exact physical values: motor currents (A), angles (rad), velocities (rad/s).

        Raises
        ------
        ValueError
            Wrong shape or non-finite values; the state is unchanged.
        """
        if self._mode != "physical":
            raise RuntimeError("update_physical() needs reset_physical() first")
        current = _finite_vector(i_motor_a, self.n, "i_motor_a")
        q = _finite_vector(q_rad, self.n, "q_rad")
        qd = _finite_vector(qd_rad_s, self.n, "qd_rad_s")
        return self._step(self.torque_per_amp_nm_a * current, q, qd, trapezoid=True)

    def update_logged(self, motor_torque_nm, q_rad, qd_rad_s, interval_s: float, *,
                      point_velocity: bool = True) -> ObserverOutput:
        """One sample of a recorded log, ``interval_s`` after the previous one (variable steps).

        The same recursion as the fixed-period updates, discretized exactly over this sample's
        own interval Δt: ``a = e^{−K·Δt}`` ("exact") or ``1 − K·Δt`` ("euler") and
        ``d̄ = Δp/Δt − ū``.  ``motor_torque_nm`` is τ_m (N·m, n·T_c·i_m, or a measured joint
        torque) held over the interval; with ``point_velocity`` (a logged velocity sampled at the
        instant) the smooth terms are the trapezoid over the interval, as
        :meth:`update_physical`; without it (a backward difference or edge-timed estimate, the
        mean over the interval) the newest value, as :meth:`update`.  Pairs with
        :meth:`reset_physical`.

        Raises
        ------
        ValueError
            Wrong shape, non-finite values or ``interval_s <= 0``; the state is unchanged.
        """
        if self._mode != "physical":
            raise RuntimeError("update_logged() needs reset_physical() first")
        interval = float(interval_s)
        if not (math.isfinite(interval) and interval > 0):
            raise ValueError(f"interval_s = {interval_s!r}; expected a finite time step > 0 (s)")
        torque = _finite_vector(motor_torque_nm, self.n, "motor_torque_nm")
        q = _finite_vector(q_rad, self.n, "q_rad")
        qd = _finite_vector(qd_rad_s, self.n, "qd_rad_s")
        return self._step(torque, q, qd, trapezoid=point_velocity, interval_s=interval)

    def _step(self, tau_m: np.ndarray, q: np.ndarray, velocity: np.ndarray, trapezoid: bool,
              interval_s: float | None = None) -> ObserverOutput:
        # The recursion (:func:`_lag_step`) writes a new state array; the observer's state changes
        # only once it returned finite values, so an error leaves the observer as it was.
        # Mean of the known torque over the sample (t_{k−1}, t_k]: the motor current sampled at
        # t_k is the one held over the sample; the smooth terms are taken at the sample's middle,
        # which is the trapezoid of exact point samples, or the newest value when the velocity is
        # an encoder difference (already the sample's mean).
        n = self.n
        if interval_s is None and self.motion_thresholds is None:
            period, levels = self.sample_period_s, self._levels
        else:
            if interval_s is None:
                period, weight_old, weight_new = self.sample_period_s, self._weight_old, self._weight_new
            else:
                period = interval_s
                weight_old, weight_new = lag_weights(self.gain_per_s, period, self.discretization)
            if self.motion_thresholds is None:
                contact_level, collision_level = self.contact_threshold_nm, self.collision_threshold_nm
            else:
                contact_level = motion_threshold_nm(self.motion_thresholds[0], velocity, tau_m)
                collision_level = motion_threshold_nm(self.motion_thresholds[1], velocity, tau_m)
            levels = np.array([np.broadcast_to(weight_old, (n,)), np.broadcast_to(weight_new, (n,)),
                               contact_level, collision_level], dtype=float)
        flat = np.empty(_ROWS * n)
        self.dynamics.observer_terms_into(q, velocity, flat)        # p, β: rows _MOMENTUM, _BIAS
        rows = flat.reshape(_ROWS, n)
        mode, table = self._friction_mode(True)
        comparison = self.friction is not None and self.friction_compensation == "comparison"
        flags = np.empty((4, n), dtype=np.bool_)
        hist, position = self._hist, self._hist_pos
        status, isolated, stop = _lag_step(tau_m, velocity, mode, table, self._rows, levels, period, trapezoid,
                                           comparison, rows, self._flags, flags, hist["e"], position)
        if status == 1:         # as _finite_vector says it
            raise ValueError(f"velocity_rad_s = {np.asarray(velocity).tolist()}; expected finite numbers")
        if status == 2:
            raise ValueError(f"residual became non-finite ({rows[_RESIDUAL].tolist()}); the inputs or the gain "
                             f"(discrete pole {levels[0].tolist()}) are out of range")
        # commit
        self._rows = rows
        self._flags = flags
        self._q = q
        self._index += 1
        residual = rows[_RESIDUAL]
        # e (written by _lag_step): the residual the observer would have with the friction model
        # in the integrand, i.e. the lag of (τ_ext + model error) whatever the mode; diagnose()
        # fits hypotheses to it.
        hist["tm"][position] = tau_m
        hist["q"][position] = q
        self._hist_pos = (position + 1) % self._history_len
        if self._hist_count < self._history_len:
            self._hist_count += 1
        # ObserverOutput is frozen: its __init__ sets each field through object.__setattr__
        # (about 2 µs a sample); the fields go into the new instance's __dict__ at once instead
        # (tests/test_observer.py checks that every field is there)
        out = _new_output(ObserverOutput)
        out.__dict__.update(
            sample_index=self._index, residual_nm=residual, external_torque_nm=rows[_EXTERNAL] if comparison else residual,
            friction_torque_nm=rows[_FRICTION], motor_torque_nm=tau_m, momentum_nms=rows[_MOMENTUM], position_rad=q,
            velocity_rad_s=velocity, contact=flags[0], collision=flags[1],
            contact_latched=flags[2], collision_latched=flags[3], stop=bool(stop),
            isolated_link=isolated if isolated >= 0 else None)
        self._last = out
        return out

    # ----------------------------------------------------------------- identification
    def _torque_and_q(self, torque_nm, q_rad):
        if torque_nm is None or q_rad is None:
            if self._last is None:
                raise RuntimeError("no observer output yet: pass torque_nm and q_rad, or update() first")
        torque = self._last.external_torque_nm if torque_nm is None else _finite_vector(torque_nm, self.n, "torque_nm")
        q = self._last.position_rad if q_rad is None else _finite_vector(q_rad, self.n, "q_rad")
        return torque, q

    def contact_force(self, link_index: int, point_m, *, torque_nm=None, q_rad=None,
                      wrench: bool = False) -> np.ndarray:
        """Contact force from the external-torque estimate: ``F = pinv(J_cᵀ) τ̂_ext``.

        Parameters
        ----------
        link_index : int
            Link of the contact (0-based joint index; the point is in that joint's child frame).
        point_m : (3,) contact point in the link frame (m).
        torque_nm, q_rad : (n,), optional
            External torque (N·m) and configuration (rad); default the last output's.
        wrench : bool
            Solve for a 6-vector wrench [force N; moment N·m] (full Jacobian) instead of a pure
            force (its linear part).

        Returns
        -------
        ndarray, (3,) force (N) or (6,) wrench, base frame.  The minimum-norm least-squares
        solution: components the joints cannot feel (e.g. along a link through all axes, or out of
        a planar arm's plane) come out 0.
        """
        if not 0 <= int(link_index) < self.n:
            raise ValueError(f"link_index {link_index}; expected 0 … {self.n - 1}")
        torque, q = self._torque_and_q(torque_nm, q_rad)
        point = _finite_vector(point_m, 3, "point_m")
        jac = self.dynamics.jacobian(q, int(link_index), point)
        rows = jac if wrench else jac[:3]
        solution, *_ = np.linalg.lstsq(rows.T, torque, rcond=None)
        return solution

    def identify(self, contact_point: str, **kw) -> np.ndarray:
        """:meth:`contact_force` at a named point of ``robot.contact_points`` (force, N)."""
        if contact_point not in self.robot.contact_points:
            raise ValueError(f"contact point {contact_point!r}; expected one of {sorted(self.robot.contact_points)}")
        link, point = self.robot.contact_points[contact_point]
        return self.contact_force(link, point, **kw)

    # ----------------------------------------------------------------- fault diagnosis
    def _snapshot_hypotheses(self, torque, q, first_link, contact_points):
        """Fit τ = J_cᵀF at each known point on links >= first_link: [(name, link, F, explains)]."""
        results = []
        tolerance = 0.5 * self.contact_threshold_nm
        for name, (link, point) in contact_points.items():
            if int(link) < first_link:
                continue
            rows = self.dynamics.jacobian(q, int(link), point)[:3]
            force, *_ = np.linalg.lstsq(rows.T, torque, rcond=None)
            misfit = rows.T @ force - torque
            results.append((name, int(link), force, bool(np.all(np.abs(misfit) <= tolerance))))
        # the isolated link's own points first
        results.sort(key=lambda h: h[1] != first_link)
        return results

    def _history(self, key: str) -> np.ndarray:
        """History rows of ``key``, oldest first."""
        data = self._hist[key]
        if self._hist_count < self._history_len:
            return data[: self._hist_count]
        return np.roll(data, -self._hist_pos, axis=0)

    def _lag(self, inputs: np.ndarray) -> np.ndarray:
        """The observer's own lag applied to ``inputs`` (m, n, ...) from a zero state."""
        out = np.empty_like(inputs)
        shape = (-1,) + (1,) * (inputs.ndim - 2)
        old = self._weight_old.reshape(shape)
        new = self._weight_new.reshape(shape)
        state = np.zeros(inputs.shape[1:])
        for k in range(inputs.shape[0]):
            state = old * state + new * inputs[k]
            out[k] = state
        return out

    def _hypothesis_fits(self, joint: int, points: dict, window_s: float, min_samples: int,
                         jacobian_stride: int, onset_joints=None):
        """Least-squares fits of the residual history since the onset, one per hypothesis.

        In the residual domain: since ``r_k = a·r_{k−1} + (1 − a)·d_k``, the residual after a
        start sample k0 is the free response ``a^{k−k0} r_{k0}`` plus the observer's lag of the
        disturbance since k0, so each hypothesis on d is a linear regression on lag-filtered
        regressors, with no onset transient and no differentiation of noisy data:

        * torque loss of joint i: ``d = −α·τ_m,i·e_i``;
        * constant torque offset on joint i: ``d = −c·e_i`` (a current-sensor offset δ gives
          ``c = n·T_c·δ``);
        * a contact at a known point with a force F constant over the window: ``d = J_c(q)ᵀF``.

        k0 is the last sample where |r_j| was below a tenth of its contact threshold for every
        j in ``onset_joints`` (default: joint i), or the start of the window.  Returns None with
        fewer than ``min_samples`` samples since k0.
        """
        target = self._history("e")
        motor = self._history("tm")
        configuration = self._history("q")
        watch = [joint] if onset_joints is None else list(onset_joints)
        quiet = np.flatnonzero(np.all(np.abs(target[:, watch]) < 0.1 * self.contact_threshold_nm[watch], axis=1))
        window = max(1, int(round(window_s / self.sample_period_s)))
        start = max(int(quiet[-1]) if quiet.size else 0, target.shape[0] - 1 - window)
        count = target.shape[0] - 1 - start
        if count < min_samples:
            return None
        steps = np.arange(1, count + 1)[:, None]
        y = target[start + 1:] - self._weight_old[None, :] ** steps * target[start][None, :]
        energy = float(np.sum(y * y))
        others = energy - float(y[:, joint] @ y[:, joint])
        column = y[:, joint]
        fits = {"samples": count, "energy": energy}
        phi = self._lag(motor[start + 1:])[:, joint]
        alpha = -float(phi @ column) / float(phi @ phi) if float(phi @ phi) > 0 else 0.0
        fits["loss"] = (alpha, float((column + alpha * phi) @ (column + alpha * phi)) + others)
        psi = 1.0 - self._weight_old[joint] ** steps[:, 0]
        offset = -float(psi @ column) / float(psi @ psi)
        fits["offset"] = (offset, float((column + offset * psi) @ (column + offset * psi)) + others)
        contacts = []
        for name, (link, point) in points.items():
            if int(link) < joint:
                continue
            jac_t = np.empty((count, self.n, 3))
            for k in range(0, count, jacobian_stride):
                # one Jacobian per stride, at its middle sample, held over the stride
                middle = start + 1 + min(k + jacobian_stride // 2, count - 1)
                jac_t[k: k + jacobian_stride] = self.dynamics.jacobian(configuration[middle], int(link), point)[:3].T
            regressors = self._lag(jac_t).reshape(count * self.n, 3)
            force, *_ = np.linalg.lstsq(regressors, y.reshape(-1), rcond=None)
            misfit = regressors @ force - y.reshape(-1)
            contacts.append((float(misfit @ misfit), name, int(link), force))
        contacts.sort(key=lambda c: (c[0], c[2] != joint))
        fits["contacts"] = contacts
        return fits

    def diagnose(self, *, contact_points: dict | None = None, window_s: float = 0.5, min_samples: int = 30,
                 fit_r2: float = 0.95, decisive_ratio: float = 10.0) -> FaultDiagnosis:
        """Collision or actuator fault, from the present residual and its recent history.

        Rules, in order:

        1. No joint above its contact threshold: ``"none"``.
        2. Two or more joints above it: a single actuator fault shows on one residual only, so
           this is a ``"collision"`` on the link of the last such joint.  The force comes from
           the history fit of a constant force at the known points on links >= that one when one
           fits (unaffected by the observer's lag), else from the present residual
           (:meth:`contact_force`) at the first known point on the link.
        3. One joint i (the isolated link i).  The residual history since the onset is fitted
           with each hypothesis (see ``_hypothesis_fits``): torque loss ``τ = (1 − α)·τ_m`` on
           joint i (0 < α <= 1), a constant torque offset on joint i, and a constant force at
           each known contact point on links >= i.  A hypothesis *fits* when it explains at least
           ``fit_r2`` of the residual energy (all joints: an actuator fault must leave the other
           residuals at zero).  When both an actuator and a contact hypothesis fit, the one whose
           unexplained energy is ``decisive_ratio`` times smaller wins; if neither is, the result
           is a ``"collision"`` flagged ``ambiguous`` (a steady push on a resting link and a
           current-sensor offset look the same to any observer of this kind).  When only a fault
           fits: ``"actuator_fault"`` with its size.  When no hypothesis fits: ``"collision"``
           (the safe reading; e.g. a contact force that changes during the window).  Without
           enough history, a snapshot decides: if no contact at a known point explains the
           present residual, it is an actuator fault, otherwise an ambiguous collision.

        Parameters
        ----------
        contact_points : dict, optional
            ``{name: (link_index, point_m)}`` where contacts can happen; default
            ``robot.contact_points``.  With no point on links >= i, a contact cannot be ruled out
            and a fitting fault is reported ``ambiguous``.
        window_s : float
            Longest history used (s).
        min_samples : int
            Samples needed since the onset for the history fit.
        fit_r2 : float
            Share of the residual energy a hypothesis must explain (0 … 1].
        decisive_ratio : float
            How much better (in unexplained energy) one hypothesis must be to beat the other (> 1).
        """
        if self._last is None:
            raise RuntimeError("diagnose() needs at least one update()")
        if not 0 < fit_r2 <= 1:
            raise ValueError(f"fit_r2 = {fit_r2}; expected 0 < fit_r2 <= 1")
        if not decisive_ratio > 1:
            raise ValueError(f"decisive_ratio = {decisive_ratio}; expected > 1")
        points = self.robot.contact_points if contact_points is None else contact_points
        torque, q = self._last.external_torque_nm, self._last.position_rad
        flagged = np.flatnonzero(np.abs(torque) > self.contact_threshold_nm)
        if flagged.size == 0:
            return FaultDiagnosis("none", reason="no residual above its contact threshold")
        stride = max(1, int(round(0.005 / self.sample_period_s)))
        if flagged.size >= 2:
            link = int(flagged[-1])
            reason = f"residuals on joints {flagged.tolist()}: a contact on link {link}"
            # The force: from the history fit (unfiltered) when a known point explains it,
            # else from the present, lagged residual at the first point on the link.
            fits = self._hypothesis_fits(link, points, window_s, max(2, int(min_samples)), stride, flagged)
            if fits is not None and fits["contacts"] and fits["energy"] > 0:
                ss, name, plink, force = fits["contacts"][0]
                r2 = 1.0 - ss / fits["energy"]
                if r2 >= fit_r2:
                    return FaultDiagnosis("collision", link=plink, force_n=force, contact_point=name, fit_r2=r2,
                                          reason=reason + f", fits a constant force at '{name}' (R² = {r2:.3f})")
            force, name = None, None
            for pname, (plink, point) in points.items():
                if int(plink) == link:
                    force, name = self.contact_force(link, point), pname
                    break
            return FaultDiagnosis("collision", link=link, force_n=force, contact_point=name, reason=reason)
        joint = int(flagged[0])
        per_amp = float(self.torque_per_amp_nm_a[joint])
        snapshot = self._snapshot_hypotheses(torque, q, joint, points)
        explains = [h for h in snapshot if h[3]]
        consistent = bool(explains) if snapshot else None

        def fault(reason, alpha, offset, r2, ambiguous=False):
            return FaultDiagnosis("actuator_fault", actuator=joint, torque_loss_fraction=alpha,
                                  torque_offset_nm=offset, current_offset_a=offset / per_amp,
                                  contact_consistent=consistent, fit_r2=r2, ambiguous=ambiguous, reason=reason)

        def collision(reason, name=None, force=None, r2=None, ambiguous=False, link=joint):
            if name is None and explains:
                name, force = explains[0][0], explains[0][2]
            return FaultDiagnosis("collision", link=link, force_n=force, contact_point=name,
                                  contact_consistent=consistent, fit_r2=r2, ambiguous=ambiguous, reason=reason)

        fits = self._hypothesis_fits(joint, points, window_s, max(2, int(min_samples)), stride)
        if fits is None:
            if snapshot and not explains:
                return fault(f"only joint {joint} shows a residual and no contact at a known point explains it "
                             "(too little history for a fit)", 0.0, -float(torque[joint]), None)
            return collision(f"only joint {joint} shows a residual (too little history to tell a contact "
                             "from an actuator fault)", ambiguous=True)
        energy = fits["energy"]
        # Unexplained energy below 1 % of the contact threshold (rms per sample and joint) is noise:
        # without this floor, two perfect fits of exact data would be "decided" by rounding.
        floor = fits["samples"] * float(np.sum((0.01 * self.contact_threshold_nm) ** 2))
        alpha, ss_loss = fits["loss"]
        offset, ss_offset = fits["offset"]
        if not 0 < alpha <= 1:
            ss_loss = energy                 # not a torque loss: the drive cannot invert or amplify
        if ss_loss <= ss_offset:
            fault_kind, ss_fault = "torque loss", ss_loss
            fault_size = (alpha, 0.0)
        else:
            fault_kind, ss_fault = "constant offset", ss_offset
            fault_size = (0.0, offset)
        fault_r2 = 1.0 - ss_fault / energy if energy > 0 else 0.0
        fault_fits = fault_r2 >= fit_r2
        if fits["contacts"]:
            ss_contact, name, contact_link, force = fits["contacts"][0]
            contact_r2 = 1.0 - ss_contact / energy if energy > 0 else 0.0
        else:
            ss_contact, name, force, contact_r2 = energy, None, None, None
        contact_fits = contact_r2 is not None and contact_r2 >= fit_r2
        if fault_fits and not fits["contacts"]:
            return fault(f"joint {joint}'s residual fits a {fault_kind} (R² = {fault_r2:.3f}); no known contact "
                         "point can be tested", *fault_size, fault_r2, ambiguous=True)
        if fault_fits and (not contact_fits
                           or max(ss_contact, floor) > decisive_ratio * max(ss_fault, floor)):
            return fault(f"joint {joint}'s residual fits a {fault_kind} (R² = {fault_r2:.3f}) "
                         + ("and no contact" if not contact_fits else f"far better than a contact at '{name}'"),
                         *fault_size, fault_r2)
        if contact_fits and (not fault_fits
                             or max(ss_fault, floor) > decisive_ratio * max(ss_contact, floor)):
            return collision(f"joint {joint}'s residual fits a contact at '{name}' (R² = {contact_r2:.3f})",
                             name, force, contact_r2, link=contact_link)
        if contact_fits and fault_fits:
            return collision(f"joint {joint}'s residual fits both a contact at '{name}' and a {fault_kind} "
                             "of its actuator", name, force, contact_r2, ambiguous=True)
        return collision(f"only joint {joint} shows a residual and no single hypothesis explains it "
                         f"(best R²: fault {fault_r2:.3f}, contact "
                         f"{'n/a' if contact_r2 is None else format(contact_r2, '.3f')})")
