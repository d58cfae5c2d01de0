"""Model compiler: any robot description -> the fixed-point program the observer engine runs.

Owns the translation of the traced dynamics (``sim.dynamics``: the momentum p = M q̇ and the
observer bias β = Cᵀq̇ − g as a scalar expression DAG) plus the observer update of
``sim.observer`` (counts form) into a straight-line program of integer operations, with a Q
format for every intermediate value from an interval range analysis, and a propagated absolute
error bound.  The result, :class:`ObserverProgram`, is plain data read by three consumers that
must agree: the bit-exact model (``host_tools.bitexact``), the gateware
(``hdl.observer_engine``) and the tests.  It must not hold HDL, and must not modify the
dynamics or the float observer.

This module keeps :func:`compile_observer` (check the options, size the per-joint ranges, then
emit and assemble) and the documentation below: the update, the instruction semantics, the
formats and the bounds.  The pieces: ``host_tools.program`` (the program as data,
:data:`PARAM_KINDS`, :class:`ObserverCompileError`), ``host_tools.range_analysis`` (values,
formats, intervals and error propagation), ``host_tools.emit_observer`` (the update from the
dynamics DAG, :func:`stribeck_decay_plan`) and ``host_tools.assembly`` (register allocation).
The names every consumer imports stay importable from here.

The update (joint i, sample k; the same equations as ``sim.observer.MomentumObserver.update``
with ``friction=FrictionModel.from_robot(robot, friction_kind)`` and ``rest_friction``)
--------------------------------------------------------------------------------------------------
::

    v   = clamp(velocity_i, ±v_range_i)              counts/s; v_range = velocity_margin · limit
    q̇  = v · 2π/cpr_i                                rad/s (cpr = counts per joint revolution)
    i_m = clamp(current_i, ±i_range_i)               i_range = current_margin · current limit
    sin q_j, cos q_j = SINCOS(counts_j)              one CORDIC per joint that the model uses
    p, β = the dynamics DAG                          (N·m·s, N·m)
    τ_m = n·T_c · i_m
    a   = τ_m + β                                    what the observer knows acts on the joint
    L   = τ_c                                        friction_kind = "paper"
        = τ_c + (τ_s − τ_c)·EXPNEG(x²),              friction_kind = "stribeck",
          x = clamp(q̇ · (1/v_s), ±x_cut)            (1/v_s: the inverse Stribeck velocity register)
    τ̂_f = L·sgn(v) + viscous·q̇                      moving: |v| > band (counts/s)
        = 0                                          at rest, rest_friction = "model" (sim.friction)
        = clamp(a, ±max(τ_s, τ_c))                   at rest, rest_friction = "stiction" (eq. 16)
    τ̂_f = sgn(z)·A·(SIGMA(|z|) − 1/2)               friction_kind = "sigmoid" (Gaz et al. 2019),
          + A·(1/2 − σ(αφ)) + viscous·q̇               at rest too (no band, no stick branch),
          z = clamp(α·q̇ + αφ, ±Y)                    A, α, φ: compile-time constants
    u   = a − τ̂_f                                    ("integrand"; "comparison" and "none": u = a)
    d   = clamp((p − p_prev) · (1/T) − u, ±τ_clamp)  the disturbance estimate (N·m)
    r   = clamp(r + w · (d − r), ±τ_clamp)           = (1 − w) r + w d
    p_prev = p
    x   = r  ("integrand")  or  r + τ̂_f ("comparison")
    collision_i |= |x| > θ_collision;  contact_i |= |x| > θ_contact
    θ   = threshold register (c0) [+ c1·|q̇| + c2·|τ_m|]  per level; c1, c2 (N·m·s/rad, N·m/N·m):
                                                 constants of ``ObserverConfig``'s
                                                 ``*_threshold_motion`` (computed before d, so
                                                 the tests still follow r at once); c1 = c2 = 0
                                                 emits nothing: the fixed-threshold program

with ``w = K·T`` ("euler") or ``w = 1 − e^{−KT}`` ("exact"; a Horner polynomial evaluated in the
program from the run-time register K, truncation error included in the bound).  After reset (and
after the engine's ``restart``) the state reads as p_prev = 0, r = 0 — the float observer's
``reset(q0_counts)`` at rest.  The clamps make overflow impossible for *any* input, so the
engine needs no saturation logic (τ_clamp is ``torque_clamp_factor`` times the drive's torque
limit).  They are part of the update, not only a guard: a loop that chatters at the current
limit gives d = Δp/T − u far beyond any torque the drives make (the Franka Panda of
example-robot-data under the default PD loop: up to 310 N·m against τ_clamp = 100 N·m), and
the engine then follows the clamped d.

The Stribeck decay ``EXPNEG(y) ≈ e^{−y}`` for ``y = x² ∈ [0, Y]``, ``Y = x_cut²``: a polynomial
of degree D in y (the Taylor coefficients of ``e^{−y/2^S}``, generated data) raised to the power
2^S by S squarings.  For y > Y (|q̇| > x_cut·v_s) the program keeps e^{−Y} instead of e^{−y}.
Bound on |EXPNEG − e^{−y}|, folded into the reported error bound by the range analysis below:
the Taylor remainder ``(Y/2^S)^{D+1}/(D+1)!`` (plus the coefficients' double rounding) at the
polynomial, amplified by at most 2^S by the squarings like every rounding of the chain, plus
the cut-off ``e^{−Y}``.  The compiler picks Y, S and D for the fewest instructions at a bound of
2^−(W−10) (W = 36: S = 8, D = 6, Y = 19.4, bound below 1.5e-8); ``ObserverProgram.stribeck``
records them.

The sigmoid's logistic ``SIGMA(y) ≈ σ(y) = 1/(1 + e^{−y})`` for ``y = |z| ∈ [0, Y]``
(:func:`sigmoid_plan`; σ(z) − 1/2 is odd, so σ(z) = 1/2 + sgn(z)·(σ(|z|) − 1/2)): e = EXPNEG(y)
(the same plan, y = |z| instead of x²; for |z| > Y it keeps e^{−Y}: at most e^{−Y} = 3.7e-9 off),
then d = 1 + e ∈ [1, 2] and its reciprocal by N Newton steps ``r ← r + r·(1 − d·r)`` from the
minimax linear seed ``r0 = 16/17 − (8/17)·e`` (|1 − d·r0| <= 1/17).  The engine has no divider;
these are MUL/ADD/SUB.  Bound, folded into the reported error bound by the range analysis: with
ε_k = 1 − d·r_k, ``|ε_{k+1}| <= ε_k² + (1 + |ε_k|)(ρ_t + ρ_u) + d·(ρ_v + ρ_r)`` (one LSB ρ for
each of the step's four roundings; the seed's ε_0 from the quadratic 1 − (1 + e)(c0 + c1·e) at
the fixed constants, plus its roundings), and ``|r_N − σ(|z|)| <= |ε_N| + err(d)`` (1/d is
1-Lipschitz for d >= 1; d = rnd(1 + e) >= 1 because e is a square); the sign of an inexact z adds
A·err(z)/2 (where it can be wrong, |z| <= err(z) and σ' <= 1/4).  W = 36: N = 3, |ε_3| <=
5.5e-10 with the real roundings; measured |SIGMA − σ| at exact inputs 3.7e-9 (EXPNEG's share
dominates), and the bound with the velocity input's rounding (α = 60 s/rad: 1.8e-6 on z) 1.9e-6.
``ObserverProgram.sigmoid`` records the plan and ``logistic_error_bound`` per joint.  A, α and φ
are constants of the program (the register map is the same for every friction kind): changing
them is a recompile; the viscous term stays the run-time register.

Instruction set (``hdl.isa``; one ALU; A, B are W-bit operands; ``rnd(X, s)`` = round half up of X/2^s)
-------------------------------------------------------------------------------------------
=========  ================================================================================
MUL        d = rnd(A·B, s)
ADD, SUB   d = rnd((A << la) ± (B << lb), s)
CLAMP      d = rnd(min(max(A << la, −(B << lb)), B << lb), s)
SGNSEL     d = rnd(sgn(A)·(B << lb), s)
CMP        flag[f] |= |A << la| > (B << lb)         (no write)
SINCOS     φ = rnd(A·B, s) mod 2^P;  d ← sin 2πφ, d+1 ← cos 2πφ  (``hdl.sincos``)
TEST       c = |A << la| > (B << lb)                (no write; c, one condition bit, is 0 at
                                                     the start of every update)
CSEL       d = rnd(A << la if c else B << lb, s)
=========  ================================================================================

``gate`` on an instruction: its B operand (always a state register) reads as 0 in the first
update after a reset.  ``export = i + 1``: the result is also the residual output of joint i;
``export = n + 1 + i``: the gravity output of joint i.

Gravity (``gravity=True``, the default): after the observer's instructions the program
evaluates ``g(q) = ∂V/∂q`` (``Dynamics.gravity_nodes``, sharing the observer's sin/cos and any
common subexpression) with the same range analysis, and writes each g_i once more into one
common format, ``ObserverProgram.gravity_format`` (exported; valid with the engine's ``done``).
``gravity_error_bound_nm`` bounds |g_fixed − g(q)| per joint, q = counts·2π/cpr exactly, for
positions inside the joints' limits (where the phase scaling's error is bounded; the sin/cos
error and every rounding are included).  The
observer's own instructions, formats and bounds are the same as without it.

Run-time registers (per joint, :data:`PARAM_KINDS`; writable range ``[0, max]``)
-------------------------------------------------------------------------------
Every writable code fits a signed 32-bit word (:data:`REGISTER_CODE_MAX`: the host's register
bus and a CANopen expedited SDO carry 32 bits); a register's format drops fraction bits where its
range needs it (a threshold of a 600 N·m clamp keeps 21, 4.8e-7 N·m).
K, the two thresholds (c0 of the motion-dependent ones), and the friction model: Coulomb τ_c,
viscous b, the zero-velocity band
(counts/s), the static (break-away) torque τ_s and the inverse Stribeck velocity 1/v_s (s/rad;
0 means no decay, so L = τ_s).  The engine has no divider, hence the inverse;
``ObserverProgram.param_code("stribeck_velocity_rad_s", j, v_s)`` writes it from v_s, whose
writable range is ``[stribeck_velocity_min_rad_s, ∞)``.  Every program has all of them, so the
register map does not depend on the compile options ("paper" ignores 1/v_s; "paper"/"model"
also τ_s; "sigmoid" all but b).

Formats and bounds
------------------
Every value has an interval of its exact value (inputs: the clamp ranges; sin/cos in [−1, 1];
parameters: their writable ranges), from which its format is sized, so no register value and
no input can overflow it.  Its format ``Qm.f`` takes the fewest integer bits m such that
interval + error + rounding fit, and the remaining ``f = W − 1 − m`` fraction bits (capped
where more cannot add precision).  A value that needs all W bits for its integer part is
refused (:class:`ObserverCompileError`, naming the value, its range and its unit).

Each value also has an error bound (|fixed − exact|), propagated with a second interval in
which the parameters take their programmed values: the bound holds for every input and for the
registers as compiled.  "Exact" is ``sim.observer`` in real arithmetic on the *physical* inputs:
exact sin/cos and e^{−y}, the nominal parameters, and the current and velocity that the input
codes round (half an LSB of ``CURRENT_A`` and ``VELOCITY_CPS``; the front end's own calibration
errors are not included).  One event is outside any such bound and excluded: a velocity within
half an LSB (1/512 counts/s) of ±band, where the float and the fixed observer may disagree on
"at rest" (and then on the friction by up to the break-away torque).  Branches that cannot
matter are fine: TEST τ_s > τ_c only picks max(τ_s, τ_c), which is continuous.
The motion-dependent thresholds have their own bound (``threshold_error_bound_nm``: |θ_fixed −
θ_exact| with the same input roundings): the flags agree with the float observer's wherever |x|
is further from θ than the two bounds together.
The residual bound uses the contraction of the lag (rounding in the state accumulates at most
1/w times; momentum errors telescope: 2·w·e_p/T) and is evaluated at the programmed gain K; it
holds for every input against the update as written, clamps included (``host_tools.bitexact.
ProgramFloatObserver``); against an observer without the clamps (``sim.observer``) it holds while
the exact disturbance stays inside ±τ_clamp, and beyond that with the allowance of
``host_tools.bitexact.ClampAllowance`` added (what the clamp took, forgotten at the lag's rate).
"""

from __future__ import annotations

import math

import numpy as np

from jointguard.hdl.isa import Opcode, Space
from jointguard.hdl.qformat import CURRENT_A, VELOCITY_CPS
from jointguard.sim.observer_config import INTEGRATIONS, FRICTION_COMPENSATIONS, REST_FRICTIONS, ObserverConfig

from .assembly import assemble
from .emit_observer import JointLimits, ObserverEmitter, sigmoid_plan, stribeck_decay_plan
from .program import (FRICTION_KINDS, PARAM_KINDS, REGISTER_CODE_MAX, InputSpec, Instruction, ObserverCompileError,
                      ObserverProgram, ParamSpec, ValueInfo)
from .range_analysis import ProgramBuilder

__all__ = [
    "ObserverCompileError", "Opcode", "Space", "Instruction", "ParamSpec", "InputSpec",
    "ValueInfo", "ObserverProgram", "compile_observer", "PARAM_KINDS", "INTEGRATIONS",
    "FRICTION_COMPENSATIONS", "FRICTION_KINDS", "REST_FRICTIONS", "REGISTER_CODE_MAX", "stribeck_decay_plan",
    "sigmoid_plan",
]


def compile_observer(robot, config: ObserverConfig, *, stribeck_velocity_min_rad_s=None,
                     velocity_margin: float = 1.25, current_margin: float = 1.25, torque_clamp_factor: float = 4.0,
                     gain_max_per_s: float | None = None, dynamics=None, gravity: bool = True) -> ObserverProgram:
    """Compile the observer of ``robot`` (module docstring) into an :class:`ObserverProgram`.

    Parameters
    ----------
    robot : jointguard.sim.robot.Robot (revolute joints).
    config : the observer configuration (``sim.observer_config.ObserverConfig``): the sample
        period T = 1/update_hz, the initial K and thresholds (per joint), the integration
        ("exact": w = 1 − e^{−KT}, "euler": w = K·T), the friction kind ("paper": Coulomb +
        viscous, "stribeck"; :data:`FRICTION_KINDS`) and its per-joint parameters (the initial
        friction registers), the rest rule ("model": 0 at rest, "stiction": eq. 16), the friction
        compensation ("integrand", "comparison", "none": friction registers start at 0) and W.
    stribeck_velocity_min_rad_s : smallest writable Stribeck velocity (rad/s), scalar or per
        joint; default a quarter of the configured value.  It sizes the inverse register
        (1/v_s <= 1/min) and with it the precision of q̇/v_s.
    velocity_margin, current_margin : the input clamps, times the robot's limits.
    torque_clamp_factor : τ_clamp = factor × torque limit (disturbance and residual clamp).
    gain_max_per_s : largest writable K (default min(1000, 1/T)); K·T <= 1 is required.
    dynamics : a ``Dynamics(robot)`` already built (optional).
    gravity : also compute g(q) per joint (``dyn.gravity_nodes``) after the observer and export
        it in ``gravity_format`` (the engine's ``gravity`` outputs; what the joint controller's
        feed-forward and zero-g reaction use).  False gives the observer-only program.

    Raises
    ------
    ObserverCompileError
        A value of the model cannot be represented, or an option is out of range; the message
        names it, its range and unit.
    """
    from jointguard.sim.dynamics import Dynamics

    if not isinstance(config, ObserverConfig):
        raise ObserverCompileError(f"config: {type(config).__name__}; expected an ObserverConfig "
                                   "(ObserverConfig.for_robot(robot, ...))")
    if config.n_dof != robot.n_dof:
        raise ObserverCompileError(f"observer config for {config.n_dof} joints; robot '{robot.name}' has {robot.n_dof}")
    if config.friction_kind not in FRICTION_KINDS:
        raise ObserverCompileError(f"friction kind {config.friction_kind!r}: the engine runs "
                                   f"{', '.join(FRICTION_KINDS)}")
    dyn = dynamics if dynamics is not None else Dynamics(robot)
    for j in robot.joints:
        if j.kind != "revolute":
            raise ObserverCompileError(f"joint '{j.name}' is {j.kind}; the engine supports revolute joints")
    limits = _joint_limits(robot, config, stribeck_velocity_min_rad_s=stribeck_velocity_min_rad_s,
                           velocity_margin=velocity_margin, current_margin=current_margin,
                           torque_clamp_factor=torque_clamp_factor, gain_max_per_s=gain_max_per_s)
    builder = ProgramBuilder(int(config.word_width))
    emitted = ObserverEmitter(builder, robot, dyn, config, limits).emit(gravity=gravity)
    return assemble(robot, config, builder, emitted)


def _per_joint(value, n: int, what: str, *, minimum: float | None = None) -> list[float]:
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.ndim != 1 or arr.shape[0] not in (1, n):
        raise ObserverCompileError(f"{what}: shape {np.shape(value)}; expected a scalar or ({n},)")
    arr = np.broadcast_to(arr, (n,))
    if not np.all(np.isfinite(arr)) or (minimum is not None and np.any(arr < minimum)):
        raise ObserverCompileError(f"{what} = {arr.tolist()}; expected finite values >= {minimum}")
    return [float(x) for x in arr]


def _joint_limits(robot, config: ObserverConfig, *, stribeck_velocity_min_rad_s, velocity_margin: float,
                  current_margin: float, torque_clamp_factor: float, gain_max_per_s: float | None) -> JointLimits:
    """The input clamps, τ_clamp, the largest K and the initial registers, checked against the
    input formats and their ranges (``compile_observer``'s parameters)."""
    n = robot.n_dof
    period = config.sample_period_s
    torque_limit = robot.torque_limits()
    v_limit = robot.velocity_limits()
    v_range = [float(v) * velocity_margin for v in v_limit]
    v_range_cps = [v * j.counts_per_joint_rev / (2 * math.pi) for v, j in zip(v_range, robot.joints)]
    for j, v, vc in zip(robot.joints, v_range, v_range_cps):
        if not (math.isfinite(vc) and vc < VELOCITY_CPS.max_value):
            raise ObserverCompileError(
                f"velocity limit of joint '{j.name}' = {j.velocity_limit:g} rad/s (x{velocity_margin} margin = "
                f"{v:g} rad/s = {vc:.4g} counts/s) exceeds the velocity input format {VELOCITY_CPS} "
                f"(max {VELOCITY_CPS.max_value:.4g} counts/s = "
                f"{VELOCITY_CPS.max_value * 2 * math.pi / j.counts_per_joint_rev:.4g} rad/s for this joint)")
    i_range = [min(j.current_limit_a * current_margin, CURRENT_A.max_value) for j in robot.joints]
    tau_clamp = [float(t) * torque_clamp_factor for t in torque_limit]
    k_max = float(gain_max_per_s) if gain_max_per_s is not None else min(1000.0, 1.0 / period)
    if not 0 < k_max * period <= 1.0 + 1e-12:
        raise ObserverCompileError(
            f"gain_max_per_s = {k_max:g} 1/s with T = {period:g} s gives K·T = {k_max * period:g}; "
            "expected 0 < K·T <= 1")
    gains = _per_joint(list(config.gain_per_s), n, "gain_per_s", minimum=0.0)
    contacts = _per_joint(list(config.contact_threshold_nm), n, "contact_threshold_nm", minimum=0.0)
    collisions = _per_joint(list(config.collision_threshold_nm), n, "collision_threshold_nm", minimum=0.0)
    v_s_nominal = [float(f.stribeck_velocity_rad_s) for f in config.friction]
    for j, v_s in zip(robot.joints, v_s_nominal):
        if not (math.isfinite(v_s) and v_s > 0):
            raise ObserverCompileError(
                f"stribeck_velocity_rad_s of joint '{j.name}' = {v_s:g} rad/s; expected a finite value > 0")
    if stribeck_velocity_min_rad_s is None:
        stribeck_velocity_min_rad_s = [0.25 * v for v in v_s_nominal]
    v_s_min = _per_joint(stribeck_velocity_min_rad_s, n, "stribeck_velocity_min_rad_s", minimum=0.0)
    for j, v_min, v_s in zip(robot.joints, v_s_min, v_s_nominal):
        if not 0 < v_min <= v_s:
            raise ObserverCompileError(
                f"stribeck_velocity_min_rad_s of joint '{j.name}' = {v_min:g} rad/s; expected "
                f"0 < min <= the robot's stribeck_velocity_rad_s = {v_s:g} rad/s")
    return JointLimits(
        period_s=period, gain_max_per_s=k_max, gain_per_s=gains, contact_threshold_nm=contacts,
        collision_threshold_nm=collisions, torque_limit_nm=torque_limit, velocity_limit_rad_s=v_limit,
        velocity_range_rad_s=v_range, velocity_range_cps=v_range_cps, current_range_a=i_range,
        torque_clamp_nm=tau_clamp, stribeck_velocity_rad_s=v_s_nominal, stribeck_velocity_min_rad_s=v_s_min)
