"""Model compiler: any robot description -> the fixed-point program the observer engine runs.

Owns the translation of the traced dynamics (``sim.dynamics``: the momentum p = M q̇ and the
observer bias β = Cᵀq̇ − g as a scalar expression DAG) plus the observer update of
``sim.observer`` (counts form) into a straight-line program of integer operations, with a Q
format for every intermediate value from an interval range analysis, and a propagated absolute
error bound.  The result, :class:`ObserverProgram`, is plain data read by three consumers that
must agree: the bit-exact model (``host_tools.bitexact``), the gateware
(``hdl.observer_engine``) and the tests.  It must not hold HDL, and must not modify the
dynamics or the float observer.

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
    u   = a − τ̂_f                                    ("integrand"; "comparison" and "none": u = a)
    d   = clamp((p − p_prev) · (1/T) − u, ±τ_clamp)  the disturbance estimate (N·m)
    r   = clamp(r + w · (d − r), ±τ_clamp)           = (1 − w) r + w d
    p_prev = p
    x   = r  ("integrand")  or  r + τ̂_f ("comparison")
    collision_i |= |x| > collision threshold;  contact_i |= |x| > contact threshold

with ``w = K·T`` ("euler") or ``w = 1 − e^{−KT}`` ("exact"; a Horner polynomial evaluated in the
program from the run-time register K, truncation error included in the bound).  After reset (and
after the engine's ``restart``) the state reads as p_prev = 0, r = 0 — the float observer's
``reset(q0_counts)`` at rest.  The clamps are never active for physical data (τ_clamp is
``torque_clamp_factor`` times the drive's torque limit); they make overflow impossible for *any*
input, so the engine needs no saturation logic.

The Stribeck decay ``EXPNEG(y) ≈ e^{−y}`` for ``y = x² ∈ [0, Y]``, ``Y = x_cut²``: a polynomial
of degree D in y (the Taylor coefficients of ``e^{−y/2^S}``, generated data) raised to the power
2^S by S squarings.  For y > Y (|q̇| > x_cut·v_s) the program keeps e^{−Y} instead of e^{−y}.
Bound on |EXPNEG − e^{−y}|, folded into the reported error bound by the range analysis below:
the Taylor remainder ``(Y/2^S)^{D+1}/(D+1)!`` (plus the coefficients' double rounding) at the
polynomial, amplified by at most 2^S by the squarings like every rounding of the chain, plus
the cut-off ``e^{−Y}``.  The compiler picks Y, S and D for the fewest instructions at a bound of
2^−(W−10) (W = 36: S = 8, D = 6, Y = 19.4, bound below 1.5e-8); ``ObserverProgram.stribeck``
records them.

Instruction set (one ALU; A, B are W-bit operands; ``rnd(X, s)`` = round half up of X/2^s)
-------------------------------------------------------------------------------------------
=========  ================================================================================
MUL        d = rnd(A·B, s)
ADD, SUB   d = rnd((A << la) ± (B << lb), s)
CLAMP      d = rnd(min(max(A << la, −(B << lb)), B << lb), s)
DEADZONE   d = rnd(A << la if |A << la| > B << lb else 0, s)   (kept in the ISA; TEST/CSEL replaced it)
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
K, the two thresholds, and the friction model: Coulomb τ_c, viscous b, the zero-velocity band
(counts/s), the static (break-away) torque τ_s and the inverse Stribeck velocity 1/v_s (s/rad;
0 means no decay, so L = τ_s).  The engine has no divider, hence the inverse;
``ObserverProgram.param_code("stribeck_velocity_rad_s", j, v_s)`` writes it from v_s, whose
writable range is ``[stribeck_velocity_min_rad_s, ∞)``.  Every program has all of them, so the
register map does not depend on the compile options ("paper" ignores 1/v_s; "paper"/"model"
also τ_s).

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
The residual bound uses the contraction of the lag (rounding in the state accumulates at most
1/w times; momentum errors telescope: 2·w·e_p/T) and is evaluated at the programmed gain K; it
holds while the exact disturbance stays inside ±τ_clamp.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from jointguard.hdl.qformat import (CURRENT_A, POSITION_COUNTS, VELOCITY_CPS, FixedPointRangeError,
                                    QFormat)
from jointguard.hdl.sincos import CordicParameters

__all__ = [
    "ObserverCompileError", "Opcode", "Space", "Instruction", "ParamSpec", "InputSpec",
    "ValueInfo", "ObserverProgram", "compile_observer", "PARAM_KINDS", "INTEGRATIONS",
    "FRICTION_COMPENSATIONS", "FRICTION_KINDS", "REST_FRICTIONS", "stribeck_decay_plan",
]

INTEGRATIONS = ("euler", "exact")
FRICTION_COMPENSATIONS = ("integrand", "comparison", "none")
#: The friction models the engine runs (``sim.friction`` kinds).
FRICTION_KINDS = ("paper", "stribeck")
#: Friction of a joint at rest (``sim.observer.REST_FRICTION``).
REST_FRICTIONS = ("model", "stiction")
#: Run-time registers per joint, in address order (address = joint · len + index).
PARAM_KINDS = ("gain_per_s", "contact_threshold_nm", "collision_threshold_nm", "coulomb_nm",
               "viscous_nm_s_rad", "zero_velocity_band_cps", "static_nm", "inverse_stribeck_velocity_s_rad")
_PARAM_UNITS = {"gain_per_s": "1/s", "contact_threshold_nm": "N·m", "collision_threshold_nm": "N·m",
                "coulomb_nm": "N·m", "viscous_nm_s_rad": "N·m·s/rad", "zero_velocity_band_cps": "counts/s",
                "static_nm": "N·m", "inverse_stribeck_velocity_s_rad": "s/rad"}


class ObserverCompileError(ValueError):
    """The robot or the options cannot be compiled; the message names the value and the range."""


class Opcode:
    """Operation codes of the engine (also the encoding in the program ROM)."""

    MUL, ADD, SUB, CLAMP, DEADZONE, SGNSEL, CMP, SINCOS, TEST, CSEL = range(10)
    NAMES = ("mul", "add", "sub", "clamp", "deadzone", "sgnsel", "cmp", "sincos", "test", "csel")
    #: Instructions that write no register.
    NO_WRITE = (CMP, TEST)


class Space:
    """Operand address spaces: register file (constants, state, temporaries), run-time
    parameters (host-writable), inputs latched at ``update``."""

    REG, PARAM, INPUT = range(3)
    NAMES = ("reg", "param", "input")


@dataclass(frozen=True)
class Instruction:
    """One engine instruction (module docstring for the semantics).

    ``dst`` is a register address (CMP: unused, 0); ``a`` and ``b`` are ``(space, index)``.
    """

    op: int
    dst: int
    a: tuple[int, int]
    b: tuple[int, int]
    la: int = 0
    lb: int = 0
    shift: int = 0
    gate: bool = False
    export: int = 0
    flag: int = 0
    note: str = ""

    def __str__(self) -> str:
        def operand(o):
            return f"{Space.NAMES[o[0]]}[{o[1]}]"
        extra = " gate" if self.gate else ""
        extra += f" export={self.export - 1}" if self.export else ""
        extra += f" flag={self.flag}" if self.op == Opcode.CMP else ""
        return (f"{Opcode.NAMES[self.op]:8s} r{self.dst:<4d} {operand(self.a):12s} {operand(self.b):12s} "
                f"la={self.la} lb={self.lb} s={self.shift}{extra}  ; {self.note}")


@dataclass(frozen=True)
class ParamSpec:
    """A run-time register: ``address`` in the PARAM space, format, writable code range."""

    name: str
    joint: int
    address: int
    fmt: QFormat
    unit: str
    min_code: int
    max_code: int
    init_code: int
    nominal: float = 0.0          # the value asked for at compile time (physical unit)

    @property
    def min_value(self) -> float:
        return self.fmt.to_float(self.min_code)

    @property
    def max_value(self) -> float:
        return self.fmt.to_float(self.max_code)


@dataclass(frozen=True)
class InputSpec:
    """One input latched at ``update``: ``kind`` in current/position/velocity, joint, format."""

    kind: str
    joint: int
    address: int
    fmt: QFormat
    unit: str


@dataclass(frozen=True)
class ValueInfo:
    """Range-analysis result of one written value (one per instruction destination)."""

    name: str
    fmt: QFormat
    low: float
    high: float
    magnitude: float      # bound on |fixed value| (interval + error + rounding)
    error: float          # bound on |fixed − exact| (NaN where the state recursion defines it)
    unit: str


@dataclass(frozen=True)
class ObserverProgram:
    """The compiled observer of one robot: data for the bit-exact model and the engine.

    Attributes
    ----------
    robot_name, n_dof, sample_period_s, integration, friction_compensation
    friction_kind : "paper" or "stribeck"; rest_friction : "model" or "stiction".
    word_width : W, bits of every register and operand.
    alu_width : bits of the ALU's intermediate (shifted operands, products).
    instructions : the straight-line program, executed in order each update.
    register_init : initial register-file contents (constants; zeros elsewhere).
    params : run-time registers (address order).
    inputs : input slots (address order): currents, positions, velocities.
    state_registers : {"residual": [...], "momentum_prev": [...]} register addresses per joint.
    residual_format : format of the residual outputs (N·m).
    detection_format : format of the thresholded quantity and the thresholds (N·m).
    values : per instruction, the :class:`ValueInfo` of what it writes (None for CMP; SINCOS:
        the sine, cosine in ``sincos_values``).
    cordic : the sin/cos unit's parameters.
    error_bound_nm : per joint, bound on |x_fixed − x_float| for the thresholded quantity x,
        at the programmed parameters.
    residual_error_bound_nm, momentum_error_bound_nms, bias_error_bound_nm : per joint.
    torque_clamp_nm, velocity_range_rad_s, current_range_a : per joint, the clamps.
    stribeck : the EXPNEG plan (:func:`stribeck_decay_plan`: ``x_cut``, ``cutoff`` Y,
        ``squarings`` S, ``degree`` D, ``coefficients``, ``taylor_error``, ``cutoff_error``,
        ``error_estimate``) and, per joint, ``decay_error_bound``: the range analysis's bound on
        |EXPNEG − e^{−(q̇/v_s)²}| with the input errors; empty for "paper".
    stribeck_velocity_min_rad_s : per joint, the smallest writable Stribeck velocity.
    """

    robot_name: str
    n_dof: int
    sample_period_s: float
    integration: str
    friction_compensation: str
    word_width: int
    alu_width: int
    instructions: tuple[Instruction, ...]
    register_init: tuple[int, ...]
    params: tuple[ParamSpec, ...]
    inputs: tuple[InputSpec, ...]
    state_registers: dict
    residual_format: QFormat
    detection_format: QFormat
    values: tuple
    sincos_values: dict
    cordic: CordicParameters
    error_bound_nm: tuple[float, ...]
    residual_error_bound_nm: tuple[float, ...]
    momentum_error_bound_nms: tuple[float, ...]
    bias_error_bound_nm: tuple[float, ...]
    torque_clamp_nm: tuple[float, ...]
    velocity_range_rad_s: tuple[float, ...]
    current_range_a: tuple[float, ...]
    polynomial_degree: int = 0
    op_counts: dict = field(default_factory=dict)
    _counts_per_rev: tuple = ()
    friction_kind: str = "paper"
    rest_friction: str = "model"
    stribeck: dict = field(default_factory=dict)
    stribeck_velocity_min_rad_s: tuple = ()
    gravity_format: QFormat | None = None
    gravity_error_bound_nm: tuple = ()

    @property
    def has_gravity(self) -> bool:
        """The program also exports g(q) (``compile_observer(gravity=True)``)."""
        return self.gravity_format is not None

    # ----------------------------------------------------------------- sizes
    @property
    def register_count(self) -> int:
        return len(self.register_init)

    @property
    def n_flags(self) -> int:
        return 2 * self.n_dof

    def cycles_per_update(self, cycles_per_instruction: int = 3) -> int:
        """Engine clock cycles of one update, ``update`` to ``done`` (``hdl.observer_engine``
        timing: 3 per instruction, a MUL 1 more (the product's sum), a SINCOS ``cordic.cycles + 3``
        more, 3 to start (the first instruction's operand read) and finish; what the engine's
        ``cycles`` output reports)."""
        n_mul = sum(1 for ins in self.instructions if ins.op == Opcode.MUL)
        n_sincos = sum(1 for ins in self.instructions if ins.op == Opcode.SINCOS)
        return (cycles_per_instruction * len(self.instructions) + n_mul + n_sincos * (self.cordic.cycles + 3)
                + 3)

    # ----------------------------------------------------------------- parameters
    def param(self, name: str, joint: int) -> ParamSpec:
        if name not in PARAM_KINDS:
            raise KeyError(f"parameter {name!r}; expected one of {PARAM_KINDS}")
        if not 0 <= joint < self.n_dof:
            raise KeyError(f"joint {joint}; expected 0..{self.n_dof - 1}")
        return self.params[joint * len(PARAM_KINDS) + PARAM_KINDS.index(name)]

    def param_code(self, name: str, joint: int, value: float) -> tuple[int, int]:
        """``(address, code)`` to write ``value`` (physical unit) into a run-time register.

        ``name`` is one of :data:`PARAM_KINDS`, or ``"stribeck_velocity_rad_s"``: v_s (rad/s),
        written as its inverse into ``inverse_stribeck_velocity_s_rad`` (``math.inf`` writes 0).

        Raises FixedPointRangeError if the value is outside the register's writable range
        (the engine would refuse the write).
        """
        if name == "stribeck_velocity_rad_s":
            v_min = self.stribeck_velocity_min_rad_s[joint] if 0 <= joint < self.n_dof else 0.0
            if not (value >= v_min and value > 0):          # also refuses NaN
                raise FixedPointRangeError(
                    f"stribeck_velocity_rad_s of joint {joint} = {value:g} rad/s outside the writable range "
                    f"[{v_min:g}, inf] rad/s")
            return self.param_code("inverse_stribeck_velocity_s_rad", joint, 1.0 / value)
        spec = self.param(name, joint)
        code = spec.fmt.to_int(value, saturate=True, what=f"{name} of joint {joint}")
        if not spec.min_code <= code <= spec.max_code:
            raise FixedPointRangeError(
                f"{name} of joint {joint} = {value:g} {spec.unit} outside the writable range "
                f"[{spec.min_value:g}, {spec.max_value:g}] {spec.unit}")
        return spec.address, code

    def initial_params(self) -> list[int]:
        return [p.init_code for p in self.params]

    # ----------------------------------------------------------------- inputs
    def input_codes(self, current_a, position_counts, velocity_counts_s) -> list[int]:
        """Input slot codes from physical values (currents A, counts, velocities counts/s)."""
        n = self.n_dof
        cur = [CURRENT_A.to_int(float(x), saturate=True) for x in np.broadcast_to(current_a, (n,))]
        pos = [POSITION_COUNTS.wrap(int(x)) for x in np.broadcast_to(position_counts, (n,))]
        vel = [VELOCITY_CPS.to_int(float(x), saturate=True) for x in np.broadcast_to(velocity_counts_s, (n,))]
        return cur + pos + vel

    @property
    def counts_per_rev(self) -> tuple[int, ...]:
        return self._counts_per_rev

    def describe(self) -> dict:
        """JSON-friendly summary: sizes, formats, bounds (for reports and ``jointguard`` CLIs)."""
        return {
            "robot": self.robot_name, "n_dof": self.n_dof, "sample_period_s": self.sample_period_s,
            "integration": self.integration, "friction_compensation": self.friction_compensation,
            "friction_kind": self.friction_kind, "rest_friction": self.rest_friction,
            "stribeck": dict(self.stribeck),
            "word_width": self.word_width, "alu_width": self.alu_width,
            "instructions": len(self.instructions), "registers": self.register_count,
            "op_counts": dict(self.op_counts), "cycles_per_update": self.cycles_per_update(),
            "residual_format": str(self.residual_format), "detection_format": str(self.detection_format),
            "inputs": {"current": f"{CURRENT_A} A", "position": f"{POSITION_COUNTS} counts",
                       "velocity": f"{VELOCITY_CPS} counts/s"},
            "params": [{"name": p.name, "joint": p.joint, "address": p.address, "format": str(p.fmt),
                        "unit": p.unit, "range": [p.min_value, p.max_value],
                        "init": p.fmt.to_float(p.init_code)} for p in self.params],
            "error_bound_nm": list(self.error_bound_nm),
            "momentum_error_bound_nms": list(self.momentum_error_bound_nms),
            "bias_error_bound_nm": list(self.bias_error_bound_nm),
            "torque_clamp_nm": list(self.torque_clamp_nm),
            "sincos_error_bound": self.cordic.error_bound(),
            "gravity_format": str(self.gravity_format) if self.gravity_format is not None else None,
            "gravity_error_bound_nm": list(self.gravity_error_bound_nm),
        }


# ============================================================================== builder

class _Value:
    __slots__ = ("fmt", "low", "high", "error", "mag", "name", "unit", "kind", "loc", "code", "uses", "vid",
                 "elow", "ehigh")

    def __init__(self, kind, fmt, low, high, error, mag, name, unit, elow=None, ehigh=None):
        self.kind, self.fmt, self.low, self.high = kind, fmt, low, high
        self.error, self.mag, self.name, self.unit = error, mag, name, unit
        # the interval of the exact value with the parameters at their programmed values: what
        # the error propagation uses (low/high, with the writable ranges, size the format)
        self.elow = low if elow is None else elow
        self.ehigh = high if ehigh is None else ehigh
        self.loc = None
        self.code = None
        self.uses = []
        self.vid = None

    @property
    def emax(self) -> float:
        return max(abs(self.elow), abs(self.ehigh))


def _per_joint(value, n: int, what: str, *, minimum: float | None = None) -> list[float]:
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.ndim != 1 or arr.shape[0] not in (1, n):
        raise ObserverCompileError(f"{what}: shape {np.shape(value)}; expected a scalar or ({n},)")
    arr = np.broadcast_to(arr, (n,))
    if not np.all(np.isfinite(arr)) or (minimum is not None and np.any(arr < minimum)):
        raise ObserverCompileError(f"{what} = {arr.tolist()}; expected finite values >= {minimum}")
    return [float(x) for x in arr]


def _products(a_low, a_high, b_low, b_high):
    ends = [a_low * b_low, a_low * b_high, a_high * b_low, a_high * b_high]
    return min(ends), max(ends)


def _squares(low, high):
    if low >= 0:
        return low * low, high * high
    if high <= 0:
        return high * high, low * low
    return 0.0, max(low * low, high * high)


class _Builder:
    """Builds values and instructions, with formats, intervals and errors, in program order."""

    RESCALE_GUARD = 4

    def __init__(self, word_width: int):
        self.W = word_width
        self.XW = 2 * word_width + 4
        self.frac_cap = 2 * word_width
        self.code: list[dict] = []
        self.values: list[_Value] = []

    # ---------------------------------------------------------------- formats
    def fit(self, name, unit, low, high, error, frac_cap=None, exact_at_cap=True):
        """Format for a value whose exact interval is [low, high] and error ``error`` before
        this operation's rounding; returns (fmt, total error, magnitude bound)."""
        if not (math.isfinite(low) and math.isfinite(high) and math.isfinite(error)):
            raise ObserverCompileError(
                f"value '{name}' has a non-finite range [{low:g}, {high:g}] {unit} (error {error:g})")
        cap = self.frac_cap if frac_cap is None else min(frac_cap, self.frac_cap)
        peak = max(abs(low), abs(high))
        m = math.ceil(math.log2(peak)) if peak > 0 else self.W - 1 - cap
        m = max(m, self.W - 1 - cap)
        while True:
            if m > self.W - 2:
                raise ObserverCompileError(
                    f"value '{name}' ranges over [{low:.4g}, {high:.4g}] {unit}: it needs {m + 1} integer "
                    f"bits but the {self.W}-bit word keeps at most {self.W - 2} (plus sign) and one fraction "
                    f"bit; reduce the robot's limits or masses, or compile with a wider word_width")
            f = min(self.W - 1 - m, cap)
            rounding = 0.0 if (f >= cap and exact_at_cap) else math.ldexp(1.0, -(f + 1))
            mag = peak + error + rounding
            if mag <= math.ldexp(1.0, m) - math.ldexp(1.0, -f):
                return QFormat(m, f), error + rounding, mag
            m += 1

    def _new(self, kind, fmt, low, high, error, mag, name, unit, elow=None, ehigh=None):
        v = _Value(kind, fmt, low, high, error, mag, name, unit, elow, ehigh)
        v.vid = len(self.values)
        self.values.append(v)
        return v

    # ---------------------------------------------------------------- leaves
    def const(self, value: float, name: str, unit: str, fmt: QFormat | None = None) -> _Value:
        value = float(value)
        if fmt is None:
            peak = abs(value)
            m = max(math.ceil(math.log2(peak)) if peak > 0 else -self.W, self.W - 1 - self.frac_cap)
            while True:
                if m > self.W - 2:
                    raise ObserverCompileError(
                        f"constant '{name}' = {value:.4g} {unit} does not fit the {self.W}-bit word")
                fmt = QFormat(m, min(self.W - 1 - m, self.frac_cap))
                code = int(round(value / fmt.lsb))
                if fmt.min_int <= code <= fmt.max_int:
                    break
                m += 1
        code = int(round(value / fmt.lsb))
        if not fmt.min_int <= code <= fmt.max_int:
            raise ObserverCompileError(f"constant '{name}' = {value:g} {unit} outside {fmt}")
        v = self._new("const", fmt, value, value, abs(code * fmt.lsb - value), abs(code * fmt.lsb), name, unit)
        v.code = code
        return v

    def raw_const(self, code: int, name: str) -> _Value:
        fmt = QFormat(self.W - 1, 0)
        v = self._new("const", fmt, code, code, 0.0, abs(code), name, "")
        v.code = int(code)
        return v

    def leaf(self, kind, fmt, low, high, error, name, unit, mag=None, elow=None, ehigh=None) -> _Value:
        return self._new(kind, fmt, low, high, error,
                         max(abs(low), abs(high)) + error if mag is None else mag, name, unit, elow, ehigh)

    # ---------------------------------------------------------------- emission
    def _emit(self, op, dst, a, b, la=0, lb=0, shift=0, gate=False, export=0, flag=0, note=""):
        for src in (a, b):
            src.uses.append(len(self.code))
        self._check_alu(op, a, b, la, lb)
        self.code.append(dict(op=op, dst=dst, a=a, b=b, la=la, lb=lb, shift=shift, gate=gate,
                              export=export, flag=flag, note=note))

    def _check_alu(self, op, a, b, la, lb):
        if op in (Opcode.MUL, Opcode.SINCOS):
            bits = a.fmt.width + b.fmt.width
        else:
            bits = max(a.fmt.width + la, b.fmt.width + lb) + 1
        if bits > self.XW - 1 or max(la, lb) > 127:
            raise ObserverCompileError(
                f"operands '{a.name}' ({a.fmt}) and '{b.name}' ({b.fmt}) of {Opcode.NAMES[op]} need a "
                f"{bits}-bit intermediate; the ALU has {self.XW}: their scales differ too much")

    def _result(self, name, unit, low, high, error, frac_cap, exact_at_cap=True, fmt=None, dst=None,
                elow=None, ehigh=None):
        if dst is not None:
            fmt = dst.fmt
        if fmt is None:
            fmt, error, mag = self.fit(name, unit, low, high, error, frac_cap, exact_at_cap)
        else:
            rounding = math.ldexp(1.0, -(fmt.frac_bits + 1)) if fmt.frac_bits < frac_cap else 0.0
            error += rounding
            mag = max(abs(low), abs(high)) + error
        if dst is not None:
            return dst
        return self._new("temp", fmt, low, high, error, mag, name, unit, elow, ehigh)

    def _aligned(self, a: _Value, b: _Value, fd: int):
        """Operands aligned for an add-like op, rescaling an operand much finer than the result."""
        limit = fd + self.RESCALE_GUARD
        if a.fmt.frac_bits > limit and a.kind == "temp":
            a = self.rescale(a, limit)
        if b.fmt.frac_bits > limit and b.kind == "temp":
            b = self.rescale(b, limit)
        top = max(a.fmt.frac_bits, b.fmt.frac_bits, fd)
        return a, b, top - a.fmt.frac_bits, top - b.fmt.frac_bits, top - fd

    def rescale(self, a: _Value, frac: int) -> _Value:
        zero = self.const(0.0, "zero", a.unit, fmt=a.fmt)
        fmt, error, mag = self.fit(f"{a.name} (rescaled)", a.unit, a.low, a.high, a.error, frac, exact_at_cap=False)
        d = self._new("temp", fmt, a.low, a.high, error, mag, f"{a.name} (rescaled)", a.unit, a.elow, a.ehigh)
        self._emit(Opcode.ADD, d, a, zero, 0, 0, a.fmt.frac_bits - fmt.frac_bits, note=d.name)
        return d

    # ---------------------------------------------------------------- operations
    def mul(self, a, b, name, unit, fmt=None, dst=None, error=None, gate=False, export=0, square=False,
            frac_cap=None):
        """a·b; ``frac_cap`` limits the fraction bits of the result (e.g. to what a following
        sum can use, so that it needs no rescaling instruction)."""
        if square:          # a·a: the interval of a square, not of a product of two values
            low, high = _squares(a.low, a.high)
            elow, ehigh = _squares(a.elow, a.ehigh)
        else:
            low, high = _products(a.low, a.high, b.low, b.high)
            elow, ehigh = _products(a.elow, a.ehigh, b.elow, b.ehigh)
        cap = a.fmt.frac_bits + b.fmt.frac_bits
        if error is None:
            err = a.emax * b.error + b.emax * a.error + a.error * b.error
        else:               # the error is defined elsewhere; size the format by |fixed| <= mag_a·mag_b
            err = max(0.0, a.mag * b.mag - max(abs(low), abs(high)))
        if frac_cap is not None and frac_cap < cap and fmt is None and dst is None:
            fmt, _, _ = self.fit(name, unit, low, high, err, frac_cap, exact_at_cap=False)
        d = self._result(name, unit, low, high, err, cap, fmt=fmt, dst=dst, elow=elow, ehigh=ehigh)
        if error is not None and dst is None:
            d.error = error
        self._emit(Opcode.MUL, d, a, b, shift=cap - d.fmt.frac_bits, gate=gate, export=export, note=name)
        if d.fmt.frac_bits > cap:
            raise ObserverCompileError(f"internal: product '{name}' finer than its operands")
        return d

    def square(self, a, name, unit):
        return self.mul(a, a, name, unit, square=True)

    def addsub(self, op, a, b, name, unit, fmt=None, dst=None, error=None, gate=False, export=0):
        if op == Opcode.ADD:
            low, high = a.low + b.low, a.high + b.high
            elow, ehigh = a.elow + b.elow, a.ehigh + b.ehigh
        else:
            low, high = a.low - b.high, a.high - b.low
            elow, ehigh = a.elow - b.ehigh, a.ehigh - b.elow
        cap = max(a.fmt.frac_bits, b.fmt.frac_bits)
        if error is None:
            err = a.error + b.error
        else:
            err = max(0.0, a.mag + b.mag - max(abs(low), abs(high)))
        d = self._result(name, unit, low, high, err, cap, fmt=fmt, dst=dst, elow=elow, ehigh=ehigh)
        if error is not None and dst is None:
            d.error = error
        a, b, la, lb, s = self._aligned(a, b, d.fmt.frac_bits)
        self._emit(op, d, a, b, la, lb, s, gate=gate, export=export, note=name)
        return d

    def add(self, a, b, name, unit, **kw):
        return self.addsub(Opcode.ADD, a, b, name, unit, **kw)

    def sub(self, a, b, name, unit, **kw):
        return self.addsub(Opcode.SUB, a, b, name, unit, **kw)

    def clamp(self, a, bound, name, unit, fmt=None, dst=None, error=None, export=0):
        """|result| <= bound (bound >= 0 a constant or parameter)."""
        bmax = max(abs(bound.low), abs(bound.high))
        low = min(0.0, max(a.low, -bmax))
        high = max(0.0, min(a.high, bmax))
        ebmax = bound.emax
        elow, ehigh = min(0.0, max(a.elow, -ebmax)), max(0.0, min(a.ehigh, ebmax))
        # clamp(·, ±b) is 1-Lipschitz in the value and in the bound
        err = a.error + bound.error if error is None else error
        fmt = fmt or (dst.fmt if dst is not None else None)
        if fmt is None:
            fmt, _, _ = self.fit(name, unit, low, high, err if math.isfinite(err) else a.mag,
                                 max(a.fmt.frac_bits, bound.fmt.frac_bits))
        top = max(a.fmt.frac_bits, bound.fmt.frac_bits, fmt.frac_bits)
        rounding = math.ldexp(1.0, -(fmt.frac_bits + 1)) if top > fmt.frac_bits else 0.0
        mag = min(max(abs(low), abs(high)) + (err if math.isfinite(err) else math.inf) + rounding,
                  bound.mag + rounding)
        d = dst or self._new("temp", fmt, low, high, err + rounding, mag, name, unit, elow, ehigh)
        if dst is not None and not mag <= fmt.max_value:
            raise ObserverCompileError(f"internal: clamp '{name}' does not fit {fmt}")
        self._emit(Opcode.CLAMP, d, a, bound, top - a.fmt.frac_bits, top - bound.fmt.frac_bits,
                   top - fmt.frac_bits, export=export, note=name)
        return d

    def sgnsel(self, a, b, name, unit):
        """sgn(a)·b in b's format (a exact)."""
        if a.error != 0.0:
            raise ObserverCompileError(f"internal: sign of an inexact value in '{name}'")
        bmax = max(abs(b.low), abs(b.high))
        d = self._new("temp", b.fmt, -bmax, bmax, b.error, b.mag, name, unit, -b.emax, b.emax)
        self._emit(Opcode.SGNSEL, d, a, b, 0, 0, 0, note=name)
        return d

    def cmp(self, a, threshold, flag, name):
        top = max(a.fmt.frac_bits, threshold.fmt.frac_bits)
        self._emit(Opcode.CMP, None, a, threshold, top - a.fmt.frac_bits, top - threshold.fmt.frac_bits,
                   0, flag=flag, note=name)

    def test(self, a, b, name):
        """Set the condition bit: |a| > b.  The error analysis assumes the exact observer takes
        the same branch (a and b exact, or a choice that does not matter: max())."""
        top = max(a.fmt.frac_bits, b.fmt.frac_bits)
        self._emit(Opcode.TEST, None, a, b, top - a.fmt.frac_bits, top - b.fmt.frac_bits, 0, note=name)

    def csel(self, a, b, name, unit):
        """a if the condition bit is set else b (the branch of the last :meth:`test`)."""
        low, high = min(a.low, b.low), max(a.high, b.high)
        elow, ehigh = min(a.elow, b.elow), max(a.ehigh, b.ehigh)
        cap = max(a.fmt.frac_bits, b.fmt.frac_bits)
        d = self._result(name, unit, low, high, max(a.error, b.error), cap, elow=elow, ehigh=ehigh)
        a, b, la, lb, s = self._aligned(a, b, d.fmt.frac_bits)
        self._emit(Opcode.CSEL, d, a, b, la, lb, s, note=name)
        return d

    def tighten(self, v: _Value, low: float, high: float, error: float) -> None:
        """Replace the interval-arithmetic range of ``v`` (already emitted) by a known one, with
        ``error`` against the exact value it now stands for (e.g. a polynomial for a function)."""
        v.low, v.high, v.elow, v.ehigh, v.error = low, high, low, high, error
        v.mag = min(v.mag, max(abs(low), abs(high)) + error)
        if max(abs(low), abs(high)) + error > v.fmt.max_value:
            raise ObserverCompileError(f"internal: '{v.name}' does not fit {v.fmt}")


# ============================================================================== compiler

def _sin_cos_nodes(nodes, q_names):
    """{joint: needs sin/cos} and a check that q appears only inside sin/cos."""
    used = set()
    for node in nodes:
        if node.op in ("sin", "cos"):
            arg = node.args[0]
            if arg.op != "var" or arg.name not in q_names:
                raise ObserverCompileError(
                    f"the dynamics take {node.op} of {arg!r}; the engine's sin/cos unit takes joint angles only")
            used.add(q_names[arg.name])
        elif node.op not in ("const", "var"):
            for arg in node.args:
                if arg.op == "var" and arg.name in q_names:
                    raise ObserverCompileError(
                        f"joint angle {arg.name} enters the dynamics outside sin/cos (a prismatic joint?); "
                        "the engine supports revolute chains")
    return used


def _output_owner(graph, outputs, names):
    owner = {}
    for node, name in zip(outputs, names):
        for anc in graph.ancestors([node]):
            owner.setdefault(anc.index, name)
    return owner


def stribeck_decay_plan(word_width: int) -> dict:
    """How the program evaluates the Stribeck decay ``e^{−y}``, y = (q̇/v_s)² (module docstring).

    Returns ``{"x_cut", "cutoff", "squarings", "degree", "coefficients", "taylor_error",
    "cutoff_error", "error_estimate"}``: the clamp of |q̇/v_s| (x_cut, representable in 16
    fraction bits) and Y = x_cut²; S squarings of a degree-D polynomial
    ``Σ_j coefficients[j]·y^j`` (the Taylor series of e^{−y/2^S}); the Taylor remainder
    ``(Y/2^S)^{D+1}/(D+1)!`` plus the coefficients' rounding to double (each within 2^−53
    relative: 1/j! and powers of two), the cut-off e^{−Y}, and the plan's estimate of the whole
    (2^S times the remainder and one rounding of the squared word, plus the cut-off).  The
    compiler's range analysis propagates the real errors; this only chooses S and D: the fewest
    instructions (S + 2D) with the estimate at most 2^−(W−10).
    """
    w = int(word_width)
    target = math.ldexp(1.0, -(w - 10))
    x_cut = math.ceil(math.sqrt(math.log(4.0 / target)) * 65536.0) / 65536.0
    y_cut = x_cut * x_cut
    cutoff_error = math.exp(-y_cut)
    rounding = math.ldexp(1.0, -(w - 1))
    best = None
    for s in range(0, 24):
        z = math.ldexp(y_cut, -s)
        for d in range(1, 24):
            taylor = z ** (d + 1) / math.factorial(d + 1) + math.ldexp(math.exp(z), -52)
            estimate = math.ldexp(taylor + rounding, s) + cutoff_error
            if estimate <= target:
                key = (s + 2 * d, estimate)
                if best is None or key < best[0]:
                    best = (key, s, d, taylor, estimate)
                break
    if best is None:        # pragma: no cover - W >= 32 always has a plan
        raise ObserverCompileError(f"no polynomial plan for e^-y at word_width = {w}")
    _, s, d, taylor, estimate = best
    coefficients = [(-1.0) ** j / math.factorial(j) * math.ldexp(1.0, -s * j) for j in range(d + 1)]
    return {"x_cut": x_cut, "cutoff": y_cut, "squarings": s, "degree": d, "coefficients": coefficients,
            "taylor_error": taylor, "cutoff_error": cutoff_error, "error_estimate": estimate}


def compile_observer(robot, sample_period_s: float, *, gain_per_s=10.0, contact_threshold_nm=None,
                     collision_threshold_nm=None, integration: str = "exact",
                     friction_compensation: str = "integrand", friction: bool = True,
                     friction_kind: str = "paper", rest_friction: str = "model",
                     stribeck_velocity_min_rad_s=None,
                     word_width: int = 36, velocity_margin: float = 1.25, current_margin: float = 1.25,
                     torque_clamp_factor: float = 4.0, gain_max_per_s: float | None = None,
                     dynamics=None, gravity: bool = True) -> ObserverProgram:
    """Compile the observer of ``robot`` (module docstring) into an :class:`ObserverProgram`.

    Parameters
    ----------
    robot : jointguard.sim.robot.Robot (revolute joints).
    sample_period_s : observer period T (s).
    gain_per_s : K (1/s), scalar or per joint: the initial value of the K registers.
    contact_threshold_nm, collision_threshold_nm : initial thresholds (N·m), scalar or per
        joint; default ``max(2, 5 % of the torque limit)`` and twice that.
    integration : "exact" (w = 1 − e^{−KT}) or "euler" (w = K·T), as ``sim.observer``.
    friction_compensation : "integrand", "comparison" (as ``sim.observer``) or "none".
    friction : initialise the friction registers from ``robot.joints[i].friction`` (else 0).
    friction_kind : "paper" (Coulomb + viscous) or "stribeck", as ``sim.friction``.
    rest_friction : "model" (0 at rest) or "stiction" (eq. 16 stick branch), as ``sim.observer``.
    stribeck_velocity_min_rad_s : smallest writable Stribeck velocity (rad/s), scalar or per
        joint; default a quarter of the robot's value.  It sizes the inverse register
        (1/v_s <= 1/min) and with it the precision of q̇/v_s.
    word_width : W, bits of the engine's registers (32..48; the ALU has 2W + 4).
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

    period = float(sample_period_s)
    if not (math.isfinite(period) and period > 0):
        raise ObserverCompileError(f"sample_period_s = {sample_period_s!r}; expected a finite value > 0 (s)")
    if integration not in INTEGRATIONS:
        raise ObserverCompileError(f"integration {integration!r}; expected one of {INTEGRATIONS}")
    if friction_compensation not in FRICTION_COMPENSATIONS:
        raise ObserverCompileError(
            f"friction_compensation {friction_compensation!r}; expected one of {FRICTION_COMPENSATIONS}")
    if friction_kind not in FRICTION_KINDS:
        raise ObserverCompileError(f"friction_kind {friction_kind!r}; expected one of {FRICTION_KINDS}")
    if rest_friction not in REST_FRICTIONS:
        raise ObserverCompileError(f"rest_friction {rest_friction!r}; expected one of {REST_FRICTIONS}")
    if not 32 <= int(word_width) <= 48:
        raise ObserverCompileError(f"word_width = {word_width}; expected 32..48 bits")
    W = int(word_width)
    n = robot.n_dof
    dyn = dynamics if dynamics is not None else Dynamics(robot)
    for j in robot.joints:
        if j.kind != "revolute":
            raise ObserverCompileError(f"joint '{j.name}' is {j.kind}; the engine supports revolute joints")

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
            f"gain_max_per_s = {k_max:g} 1/s with T = {period:g} s gives K·T = {k_max * period:g}; expected 0 < K·T <= 1")
    gains = _per_joint(gain_per_s, n, "gain_per_s", minimum=0.0)
    if contact_threshold_nm is None:
        contact_threshold_nm = [max(2.0, 0.05 * t) for t in torque_limit]
    contacts = _per_joint(contact_threshold_nm, n, "contact_threshold_nm", minimum=0.0)
    if collision_threshold_nm is None:
        collision_threshold_nm = [2.0 * c for c in contacts]
    collisions = _per_joint(collision_threshold_nm, n, "collision_threshold_nm", minimum=0.0)
    v_s_nominal = [float(j.friction.stribeck_velocity_rad_s) for j in robot.joints]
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

    b = _Builder(W)
    cordic = CordicParameters.for_word(W)
    nodes = dyn.graph.ancestors(dyn.momentum_nodes + dyn.observer_bias_nodes)
    q_names = {v.name: i for i, v in enumerate(dyn.q_vars)}
    qd_names = {v.name: i for i, v in enumerate(dyn.qd_vars)}
    trig_joints = _sin_cos_nodes(dyn.graph.ancestors(dyn.momentum_nodes + dyn.observer_bias_nodes
                                                     + dyn.gravity_nodes), q_names)
    out_names = [f"momentum p{i}" for i in range(n)] + [f"bias β{i}" for i in range(n)]
    owner = _output_owner(dyn.graph, dyn.momentum_nodes + dyn.observer_bias_nodes + dyn.gravity_nodes,
                          out_names + [f"gravity g{i}" for i in range(n)])

    # ---- inputs (address order: currents, positions, velocities)
    inputs = []
    cur_in, pos_in, vel_in = [], [], []
    for i in range(n):
        inputs.append(InputSpec("current", i, i, CURRENT_A, "A"))
        cur_in.append(b.leaf("input", CURRENT_A, CURRENT_A.min_value, CURRENT_A.max_value, 0.0, f"current{i}", "A"))
    for i in range(n):
        inputs.append(InputSpec("position", i, n + i, POSITION_COUNTS, "counts"))
        pos_in.append(b.leaf("input", POSITION_COUNTS, POSITION_COUNTS.min_value, POSITION_COUNTS.max_value, 0.0,
                             f"position{i}", "counts"))
    for i in range(n):
        inputs.append(InputSpec("velocity", i, 2 * n + i, VELOCITY_CPS, "rad/s"))
        vel_in.append(b.leaf("input", VELOCITY_CPS, VELOCITY_CPS.min_value, VELOCITY_CPS.max_value, 0.0,
                             f"velocity{i}", "rad/s"))
    for k, v in enumerate(cur_in + pos_in + vel_in):
        v.loc = (Space.INPUT, k)

    # ---- run-time parameters
    params: dict[tuple[str, int], _Value] = {}
    residual_fmt, _, _ = b.fit("residual", "N·m", -2 * max(tau_clamp), 2 * max(tau_clamp), 0.0)
    gain_fmt, _, _ = b.fit("gain K", "1/s", 0.0, k_max, 0.0)

    def make_param(kind, i, fmt, high, init):
        code = fmt.to_int(init, saturate=True)
        hi_code = int(math.floor(high / fmt.lsb + 1e-9))
        if not 0 <= code <= hi_code:
            raise ObserverCompileError(
                f"{kind} of joint '{robot.joints[i].name}' = {init:g} {_PARAM_UNITS[kind]} outside its "
                f"writable range [0, {high:g}] {_PARAM_UNITS[kind]}")
        # format interval: the writable range; error interval: the programmed (nominal) value
        v = b.leaf("param", fmt, 0.0, hi_code * fmt.lsb, abs(code * fmt.lsb - init), f"{kind}[{i}]",
                   _PARAM_UNITS[kind], mag=hi_code * fmt.lsb, elow=init, ehigh=init)
        v.code = (code, hi_code, init)
        params[(kind, i)] = v
        return v

    # ---- clamped inputs, sin/cos
    # The inputs are codes that round the physical current and velocity the float observer sees:
    # half an LSB of error each.  The velocity code itself stays exact (error 0): it decides
    # signs and "at rest" like the float observer does (module docstring: the band edge).
    velocity, velocity_cps, current, trig = [], [], [], {}
    for i, joint in enumerate(robot.joints):
        cpr = joint.counts_per_joint_rev
        vbound = b.const(math.floor(v_range_cps[i] / VELOCITY_CPS.lsb) * VELOCITY_CPS.lsb, f"velocity clamp{i}",
                         "counts/s", fmt=VELOCITY_CPS)
        vc = b.clamp(vel_in[i], vbound, f"velocity{i} (counts/s)", "counts/s", fmt=VELOCITY_CPS)
        vc.error = 0.5 * VELOCITY_CPS.lsb
        velocity.append(b.mul(vc, b.const(2 * math.pi / cpr, f"2π/cpr[{i}]", "rad/count"),
                              f"velocity q̇{i}", "rad/s"))
        vc.error = 0.0
        velocity_cps.append(vc)
        ibound = b.const(math.floor(i_range[i] / CURRENT_A.lsb) * CURRENT_A.lsb, f"current clamp{i}", "A",
                         fmt=CURRENT_A)
        c = b.clamp(cur_in[i], ibound, f"current i_m{i}", "A", fmt=CURRENT_A)
        c.error = 0.5 * CURRENT_A.lsb
        current.append(c)
    sincos_err = {}
    for i in sorted(trig_joints):
        cpr = robot.joints[i].counts_per_joint_rev
        p_bits = cordic.phase_bits
        shift = int(math.floor(W - 3 - p_bits + math.log2(cpr)))
        scale = round(math.ldexp(1.0, p_bits + shift) / cpr)
        while scale >= 1 << (W - 2):
            shift -= 1
            scale = round(math.ldexp(1.0, p_bits + shift) / cpr)
        lo, hi = robot.joints[i].position_limits
        counts_max = max(abs(lo), abs(hi)) / (2 * math.pi) * cpr + 1
        phase_err_turns = counts_max * abs(scale - math.ldexp(1.0, p_bits + shift) / cpr) / math.ldexp(1.0, p_bits + shift) \
            + math.ldexp(1.0, -(p_bits + 1))
        err = cordic.error_bound() + 2 * math.pi * phase_err_turns
        sincos_err[i] = err
        fmt = cordic.output_format
        sin_v = b.leaf("trig", fmt, -1.0, 1.0, err, f"sin q{i}", "")
        cos_v = b.leaf("trig", fmt, -1.0, 1.0, err, f"cos q{i}", "")
        if 1.0 + err > fmt.max_value:
            raise ObserverCompileError("internal: sin/cos format")
        const = b.raw_const(scale, f"phase scale{i} (2^{p_bits + shift}/{cpr})")
        b._emit(Opcode.SINCOS, (sin_v, cos_v), pos_in[i], const, shift=shift, note=f"sin/cos q{i}")
        trig[("sin", i)], trig[("cos", i)] = sin_v, cos_v

    # ---- observer weight w per joint (from the K register)
    period_c = b.const(period, "T", "s")
    weights, poly_degree, w_trunc = [], 0, 0.0
    x_max = k_max * period
    if integration == "exact":
        target = math.ldexp(1.0, -(W - 2))
        poly_degree = 1
        while x_max ** (poly_degree + 1) / math.factorial(poly_degree + 1) > target:
            poly_degree += 1
        w_trunc = x_max ** (poly_degree + 1) / math.factorial(poly_degree + 1)
    for i in range(n):
        k_param = make_param("gain_per_s", i, gain_fmt, k_max, gains[i])
        x = b.mul(k_param, period_c, f"K·T[{i}]", "")
        if integration == "euler":
            weights.append(x)
            continue
        # w = 1 − e^{−x} = x·(c_1 + x·(c_2 + … + x·c_D)),  c_j = (−1)^{j+1}/j!  (Horner)
        h = b.const((-1.0) ** (poly_degree + 1) / math.factorial(poly_degree), f"c{poly_degree}", "")
        for k in range(poly_degree - 1, 0, -1):
            prod = b.mul(x, h, f"K·T·h{k + 1}[{i}]", "")
            h = b.add(b.const((-1.0) ** (k + 1) / math.factorial(k), f"c{k}", ""), prod, f"h{k}[{i}]", "")
        w = b.mul(x, h, f"w[{i}]", "")
        w.error += w_trunc
        weights.append(w)

    stribeck_plan = stribeck_decay_plan(W) if friction_kind == "stribeck" else {}
    decay_errors = []

    def stribeck_level(i, coulomb, static, inverse_vs, qd):
        """L = τ_c + (τ_s − τ_c)·e^{−(q̇/v_s)²} (module docstring: EXPNEG)."""
        plan = stribeck_plan
        x = b.mul(qd, inverse_vs, f"q̇/v_s[{i}]", "")
        x_cut = b.const(plan["x_cut"], "Stribeck cut-off x_cut", "")
        x = b.clamp(x, x_cut, f"clamped q̇/v_s[{i}]", "")
        y = b.square(x, f"(q̇/v_s)²[{i}]", "")
        coefficients = plan["coefficients"]
        degree, squarings = plan["degree"], plan["squarings"]
        h = b.const(coefficients[degree], f"EXPNEG c{degree}", "")
        for j in range(degree - 1, -1, -1):
            c_j = b.const(coefficients[j], f"EXPNEG c{j}", "")
            # the sum's format, from the product's range: the product needs no finer fraction
            low, high = _products(y.low, y.high, h.low, h.high)
            total_fmt, _, _ = b.fit("", "", c_j.low + low, c_j.high + high, y.mag * h.mag)
            prod = b.mul(y, h, f"y·e{j + 1}[{i}]", "", frac_cap=total_fmt.frac_bits + b.RESCALE_GUARD)
            h = b.add(c_j, prod, f"e{j}[{i}]", "")
        # h stands for e^{−y/2^S} now: its exact range, and the polynomial's error added
        b.tighten(h, math.exp(-plan["cutoff"] * math.ldexp(1.0, -squarings)), 1.0, h.error + plan["taylor_error"])
        for j in range(squarings):
            h = b.square(h, f"e^(−y/2^{squarings - 1 - j})[{i}]", "")
        # ... and e^{−y} of the unclamped y: the cut-off error
        b.tighten(h, 0.0, 1.0, h.error + plan["cutoff_error"])
        decay_errors.append(h.error)
        amplitude = b.sub(static, coulomb, f"τ_s − τ_c [{i}]", "N·m")
        excess = b.mul(amplitude, h, f"Stribeck excess[{i}]", "N·m")
        return b.add(coulomb, excess, f"Stribeck level[{i}]", "N·m")

    # ---- dynamics DAG and the per-joint observer tails
    mapped: dict[int, _Value] = {}
    consts: dict[int, _Value] = {}
    p_index = {node.index: i for i, node in enumerate(dyn.momentum_nodes)}
    b_index = {node.index: i for i, node in enumerate(dyn.observer_bias_nodes)}
    g_index = {node.index: i for i, node in enumerate(dyn.gravity_nodes)}
    done_p, done_b, finished = set(), set(), set()
    state = {"residual": [None] * n, "momentum_prev": [None] * n}
    tails = {}

    def operand(node):
        if node.op == "const":
            if node.index not in consts:
                consts[node.index] = b.const(node.value, f"constant {node.value:.6g} (in {owner[node.index]})", "")
            return consts[node.index]
        if node.op == "var":
            if node.name in qd_names:
                return velocity[qd_names[node.name]]
            raise ObserverCompileError(f"internal: variable {node.name} outside sin/cos")
        return mapped[node.index]

    def name_of(node):
        if node.index in p_index:
            return f"momentum p{p_index[node.index]}", "N·m·s"
        if node.index in b_index:
            return f"bias β{b_index[node.index]}", "N·m"
        if node.index in g_index:
            return f"gravity g{g_index[node.index]} (before rescaling)", "N·m"
        return f"t{node.index} (in {owner[node.index]})", ""

    def rho(v):
        return math.ldexp(1.0, -(v.fmt.frac_bits + 1))

    def tail(i, p_val, beta_val):
        jname = robot.joints[i].name
        kt = b.const(robot.joints[i].torque_per_amp_nm_a, f"n·Tc[{i}]", "N·m/A")
        tau_m = b.mul(kt, current[i], f"motor torque τ_m{i}", "N·m")
        fr = robot.joints[i].friction
        use_friction = friction_compensation != "none"
        nominal = (lambda value: value) if (friction and use_friction) else (lambda value: 0.0)
        c_init, vis_init, s_init = nominal(fr.coulomb_nm), nominal(fr.viscous_nm_s_rad), nominal(fr.static_nm)
        c_high = max(float(torque_limit[i]), 2 * c_init)
        s_high = max(float(torque_limit[i]), 2 * s_init)
        vis_high = max(float(torque_limit[i]) / v_limit[i], 2 * vis_init)
        inv_high = 1.0 / v_s_min[i]
        c_fmt, _, _ = b.fit(f"coulomb_nm[{i}]", "N·m", 0.0, c_high, 0.0)
        s_fmt, _, _ = b.fit(f"static_nm[{i}]", "N·m", 0.0, s_high, 0.0)
        vis_fmt, _, _ = b.fit(f"viscous_nm_s_rad[{i}]", "N·m·s/rad", 0.0, vis_high, 0.0)
        inv_fmt, _, _ = b.fit(f"inverse_stribeck_velocity_s_rad[{i}]", "s/rad", 0.0, inv_high, 0.0)
        coulomb = make_param("coulomb_nm", i, c_fmt, c_high, c_init)
        viscous = make_param("viscous_nm_s_rad", i, vis_fmt, vis_high, vis_init)
        to_cps = robot.joints[i].counts_per_joint_rev / (2 * math.pi)
        band = make_param("zero_velocity_band_cps", i, VELOCITY_CPS, v_range_cps[i],
                          min(fr.zero_velocity_band_rad_s * to_cps, v_range_cps[i]))
        static = make_param("static_nm", i, s_fmt, s_high, s_init)
        inverse_vs = make_param("inverse_stribeck_velocity_s_rad", i, inv_fmt, inv_high,
                                nominal(1.0 / v_s_nominal[i]))
        applied = b.add(tau_m, beta_val, f"τ_m + β [{i}]", "N·m")
        tau_f = None
        u = applied
        if use_friction:
            if friction_kind == "stribeck":
                level = stribeck_level(i, coulomb, static, inverse_vs, velocity[i])
            else:
                level = coulomb
            sliding = b.sgnsel(velocity_cps[i], level, f"Coulomb friction[{i}]", "N·m")
            t_v = b.mul(viscous, velocity[i], f"viscous friction[{i}]", "N·m")
            moving = b.add(sliding, t_v, f"sliding friction[{i}]", "N·m")
            if rest_friction == "stiction":
                b.test(static, coulomb, f"τ_s > τ_c [{i}]")
                break_away = b.csel(static, coulomb, f"break-away max(τ_s, τ_c) [{i}]", "N·m")
                at_rest = b.clamp(applied, break_away, f"stick friction[{i}]", "N·m")
                rest_error = break_away.error + rho(at_rest)
            else:
                at_rest = b.const(0.0, "zero", "N·m", fmt=moving.fmt)
                rest_error = 0.0
            b.test(velocity_cps[i], band, f"moving: |v| > band [{i}]")
            tau_f = b.csel(moving, at_rest, f"friction τ_f{i}", "N·m")
            if friction_compensation == "integrand":
                u = b.sub(applied, tau_f, f"known torque u{i}", "N·m")
                # u − u_exact: at rest a − clip(a, ±b) is 1-Lipschitz in a and in b, so the error
                # of a enters once (the generic rule counts it in a and in τ_f)
                u.error = min(u.error, applied.error + max(moving.error, rest_error) + rho(tau_f) + rho(u))
        p_prev = b.leaf("state", p_val.fmt, p_val.low, p_val.high, p_val.error, f"p_prev{i}", "N·m·s")
        r_state = b.leaf("state", residual_fmt, -tau_clamp[i], tau_clamp[i], 0.0, f"residual r{i}", "N·m",
                         mag=tau_clamp[i])
        dp = b.sub(p_val, p_prev, f"Δp{i}", "N·m·s", gate=True)
        b.add(p_val, b.const(0.0, "zero", "N·m·s", fmt=p_val.fmt), f"p_prev{i} ← p{i}", "N·m·s", dst=p_prev)
        inv_t = b.const(1.0 / period, "1/T", "1/s")
        rate = b.mul(dp, inv_t, f"Δp/T[{i}]", "N·m")
        dist = b.sub(rate, u, f"disturbance d{i}", "N·m")
        tc = b.const(math.floor(tau_clamp[i] / residual_fmt.lsb) * residual_fmt.lsb, f"τ_clamp{i}", "N·m",
                     fmt=residual_fmt)
        dist_c = b.clamp(dist, tc, f"clamped disturbance d{i}", "N·m", fmt=residual_fmt)
        nan = math.nan      # errors of the state recursion: computed below, not per node
        diff = b.sub(dist_c, r_state, f"d − r [{i}]", "N·m", gate=True, error=nan)
        incr = b.mul(weights[i], diff, f"w·(d − r) [{i}]", "N·m", error=nan)
        total = b.add(incr, r_state, f"r + w·(d − r) [{i}]", "N·m", gate=True, error=nan)
        b.clamp(total, tc, f"residual r{i}", "N·m", dst=r_state, export=i + 1)
        state["residual"][i], state["momentum_prev"][i] = r_state, p_prev
        # error of r (module docstring): contraction of the lag, telescoping momentum errors
        w0 = -math.expm1(-gains[i] * period) if integration == "exact" else gains[i] * period
        e_p = p_val.error
        eta = (dp.mag * inv_t.error + 2 * e_p * inv_t.error + rho(rate) + u.error + rho(dist) + rho(dist_c))
        if w0 > 0:
            e_r = (2 * w0 * e_p / period + eta + rho(diff)
                   + (weights[i].error * 2 * tau_clamp[i] + rho(incr) + rho(total) + rho(r_state)) / w0)
        else:
            e_r = 0.0
        detect = r_state
        e_x = e_r
        if friction_compensation == "comparison":
            detect = b.add(r_state, tau_f, f"r + τ_f [{i}]", "N·m", error=e_r + tau_f.error,
                           fmt=detection_fmt)
            e_x = e_r + tau_f.error + rho(detect)
        th_hi = tau_clamp[i]
        for kind, init in (("collision_threshold_nm", collisions[i]), ("contact_threshold_nm", contacts[i])):
            make_param(kind, i, detection_fmt, th_hi, min(init, th_hi))
        b.cmp(detect, params[("collision_threshold_nm", i)], 2 * i + 1, f"collision test joint {i}")
        b.cmp(detect, params[("contact_threshold_nm", i)], 2 * i, f"contact test joint {i}")
        tails[i] = dict(residual_error=e_r, error=e_x, momentum_error=e_p, bias_error=beta_val.error, jname=jname)

    if friction_compensation == "comparison":
        detection_fmt, _, _ = b.fit("detection r + τ_f", "N·m", -3 * max(tau_clamp), 3 * max(tau_clamp), 1e-6)
    else:
        detection_fmt = residual_fmt

    def emit_node(node):
        name, unit = name_of(node)
        if node.op in ("sin", "cos"):
            mapped[node.index] = trig[(node.op, q_names[node.args[0].name])]
        elif node.op == "neg":
            a = operand(node.args[0])
            mapped[node.index] = b.sub(b.const(0.0, "zero", unit, fmt=a.fmt), a, name, unit)
        else:
            a, c = operand(node.args[0]), operand(node.args[1])
            if node.op == "mul":
                mapped[node.index] = b.mul(a, c, name, unit)
            elif node.op == "add":
                mapped[node.index] = b.add(a, c, name, unit)
            else:
                mapped[node.index] = b.sub(a, c, name, unit)

    for node in nodes:
        if node.op in ("const", "var"):
            continue
        emit_node(node)
        if node.index in p_index:
            done_p.add(p_index[node.index])
        if node.index in b_index:
            done_b.add(b_index[node.index])
        for i in sorted((done_p & done_b) - finished):
            finished.add(i)
            tail(i, mapped[dyn.momentum_nodes[i].index], mapped[dyn.observer_bias_nodes[i].index])
    # outputs that are leaves of the DAG (a constant or a velocity) never pass the loop above
    for i in range(n):
        if i not in finished:
            for nodes_list, done in ((dyn.momentum_nodes, done_p), (dyn.observer_bias_nodes, done_b)):
                node = nodes_list[i]
                if node.index not in mapped:
                    src = operand(node) if node.op in ("const", "var") else mapped[node.index]
                    zero = b.const(0.0, "zero", "", fmt=src.fmt)
                    mapped[node.index] = b.add(src, zero, name_of(node)[0], name_of(node)[1])
            finished.add(i)
            tail(i, mapped[dyn.momentum_nodes[i].index], mapped[dyn.observer_bias_nodes[i].index])

    # ---- gravity torque g(q) per joint (after the observer: its instructions and formats are
    # those of a program without it), exported in one common format
    gravity_fmt, gravity_errors = None, ()
    if gravity:
        for node in dyn.graph.ancestors(dyn.gravity_nodes):
            if node.op not in ("const", "var") and node.index not in mapped:
                emit_node(node)
        sources = []
        for i, node in enumerate(dyn.gravity_nodes):
            sources.append(operand(node) if node.op in ("const", "var") else mapped[node.index])
        peak = max(max(abs(v.low), abs(v.high)) + v.error for v in sources)
        gravity_fmt, _, _ = b.fit("gravity g(q)", "N·m", -peak, peak, 0.0)
        errors = []
        for i, src in enumerate(sources):
            zero = b.const(0.0, "zero", "N·m", fmt=src.fmt)
            out = b.add(src, zero, f"gravity g{i}", "N·m", fmt=gravity_fmt, export=n + 1 + i)
            errors.append(out.error)
        gravity_errors = tuple(errors)

    if stribeck_plan:
        stribeck_plan = {k: v for k, v in stribeck_plan.items() if k != "coefficients"} | {
            "coefficients": tuple(stribeck_plan["coefficients"]), "decay_error_bound": tuple(decay_errors)}
    program = _assemble(robot, b, period, integration, friction_compensation, cordic, inputs, params, state, tails,
                        residual_fmt, detection_fmt, tau_clamp, v_range, i_range, poly_degree)
    return replace(program, friction_kind=friction_kind, rest_friction=rest_friction, stribeck=stribeck_plan,
                   stribeck_velocity_min_rad_s=tuple(v_s_min), gravity_format=gravity_fmt,
                   gravity_error_bound_nm=gravity_errors)


def _assemble(robot, b: _Builder, period, integration, friction_compensation, cordic, inputs, params, state,
              tails, residual_fmt, detection_fmt, tau_clamp, v_range, i_range, poly_degree) -> ObserverProgram:
    n = robot.n_dof
    # parameters in address order
    param_specs = []
    for i in range(n):
        for kind in PARAM_KINDS:
            v = params[(kind, i)]
            v.loc = (Space.PARAM, len(param_specs))
            init, hi, nominal = v.code
            param_specs.append(ParamSpec(kind, i, len(param_specs), v.fmt, _PARAM_UNITS[kind], 0, hi, init,
                                         nominal))
    # registers: constants (dedup by code), state, sin/cos pairs, then temporaries (linear scan)
    init: list[int] = []
    by_code: dict[int, int] = {}
    for v in b.values:
        if v.kind == "const":
            if v.code not in by_code:
                by_code[v.code] = len(init)
                init.append(v.code)
            v.loc = (Space.REG, by_code[v.code])
    for i in range(n):
        for key in ("residual", "momentum_prev"):
            state[key][i].loc = (Space.REG, len(init))
            init.append(0)
    for ins in b.code:
        if ins["op"] == Opcode.SINCOS:
            sin_v, cos_v = ins["dst"]
            sin_v.loc, cos_v.loc = (Space.REG, len(init)), (Space.REG, len(init) + 1)
            init.extend([0, 0])
    base = len(init)
    free: list[int] = []
    top = base
    last_use = {}
    for k, ins in enumerate(b.code):
        for src in (ins["a"], ins["b"]):
            last_use[src.vid] = k
    for k, ins in enumerate(b.code):
        for src in (ins["a"], ins["b"]):
            if src.kind == "temp" and last_use.get(src.vid) == k and src.loc is not None:
                if src.loc[1] not in free:
                    free.append(src.loc[1])
        dst = ins["dst"]
        if isinstance(dst, _Value) and dst.kind == "temp" and dst.loc is None:
            if free:
                free.sort(reverse=True)
                dst.loc = (Space.REG, free.pop())
            else:
                dst.loc = (Space.REG, top)
                top += 1
            if dst.vid not in last_use:            # never read: free at once
                free.append(dst.loc[1])
    init.extend([0] * (top - base))

    instructions, infos, sincos_values = [], [], {}
    counts: dict[str, int] = {}
    for ins in b.code:
        op = ins["op"]
        counts[Opcode.NAMES[op]] = counts.get(Opcode.NAMES[op], 0) + 1
        dst = ins["dst"]
        if op == Opcode.SINCOS:
            address = dst[0].loc[1]
            sincos_values[address] = tuple(_info(v) for v in dst)
            info = _info(dst[0])
        elif op in Opcode.NO_WRITE:
            address, info = 0, None
        else:
            address, info = dst.loc[1], _info(dst)
        instructions.append(Instruction(op, address, ins["a"].loc, ins["b"].loc, ins["la"], ins["lb"], ins["shift"],
                                        ins["gate"], ins["export"], ins["flag"], ins["note"]))
        infos.append(info)
    order = sorted(tails)
    return ObserverProgram(
        robot_name=robot.name, n_dof=n, sample_period_s=period, integration=integration,
        friction_compensation=friction_compensation, word_width=b.W, alu_width=b.XW,
        instructions=tuple(instructions), register_init=tuple(init), params=tuple(param_specs),
        inputs=tuple(inputs),
        state_registers={k: [v.loc[1] for v in vals] for k, vals in state.items()},
        residual_format=residual_fmt, detection_format=detection_fmt, values=tuple(infos),
        sincos_values=sincos_values, cordic=cordic,
        error_bound_nm=tuple(tails[i]["error"] for i in order),
        residual_error_bound_nm=tuple(tails[i]["residual_error"] for i in order),
        momentum_error_bound_nms=tuple(tails[i]["momentum_error"] for i in order),
        bias_error_bound_nm=tuple(tails[i]["bias_error"] for i in order),
        torque_clamp_nm=tuple(tau_clamp), velocity_range_rad_s=tuple(v_range), current_range_a=tuple(i_range),
        polynomial_degree=poly_degree, op_counts=counts,
        _counts_per_rev=tuple(j.counts_per_joint_rev for j in robot.joints))


def _info(v: _Value) -> ValueInfo:
    return ValueInfo(v.name, v.fmt, v.low, v.high, v.mag, v.error, v.unit)
