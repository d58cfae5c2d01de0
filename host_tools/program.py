"""The compiled observer as data: what the model compiler produces and its consumers read.

Owns :class:`ObserverProgram` (instructions, register-file and parameter initial contents,
input slots, formats, error bounds, and the program hash) and its parts (:class:`Instruction`,
:class:`ParamSpec`, :class:`InputSpec`, :class:`ValueInfo`), the run-time register set
(:data:`PARAM_KINDS`, :data:`PARAM_UNITS`, :data:`REGISTER_CODE_MAX`), the friction kinds the
engine runs, and the compiler's error (:class:`ObserverCompileError`).  The bit-exact model
(``host_tools.bitexact``), the gateware (``hdl.observer_engine``), the register map and the tests
read these; ``host_tools.compiler`` documents the update, the instruction semantics and the
bounds.  This module holds no compilation: no range analysis, no emission, no register
allocation, and no HDL (the hash borrows the engine's ROM encoding at call time).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from jointguard.hdl.isa import Opcode, Space
from jointguard.hdl.qformat import CURRENT_A, POSITION_COUNTS, VELOCITY_CPS, FixedPointRangeError, QFormat
from jointguard.hdl.sincos import CordicParameters
from jointguard.sim.observer_config import FRICTION_KINDS, ObserverConfig

__all__ = [
    "ObserverCompileError", "Instruction", "ParamSpec", "InputSpec", "ValueInfo", "ObserverProgram",
    "PARAM_KINDS", "PARAM_UNITS", "REGISTER_CODE_MAX", "FRICTION_KINDS",
]

# FRICTION_KINDS (re-exported): the engine runs every friction model of sim.observer_config.
#: Run-time registers per joint, in address order (address = joint · len + index).
PARAM_KINDS = ("gain_per_s", "contact_threshold_nm", "collision_threshold_nm", "coulomb_nm",
               "viscous_nm_s_rad", "zero_velocity_band_cps", "static_nm", "inverse_stribeck_velocity_s_rad")
#: The unit of each run-time register (error messages, ``ParamSpec.unit``).
PARAM_UNITS = {"gain_per_s": "1/s", "contact_threshold_nm": "N·m", "collision_threshold_nm": "N·m",
               "coulomb_nm": "N·m", "viscous_nm_s_rad": "N·m·s/rad", "zero_velocity_band_cps": "counts/s",
               "static_nm": "N·m", "inverse_stribeck_velocity_s_rad": "s/rad"}


#: Largest code of a run-time register: the host reaches every register through a 32-bit
#: register bus (one CANopen expedited SDO), so a register's writable range must fit INTEGER32.
REGISTER_CODE_MAX = (1 << 31) - 1


class ObserverCompileError(ValueError):
    """The robot or the options cannot be compiled; the message names the value and the range."""


@dataclass(frozen=True)
class Instruction:
    """One engine instruction (``host_tools.compiler``'s module docstring for the semantics).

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
            return f"{Space(o[0]).name.lower()}[{o[1]}]"
        extra = " gate" if self.gate else ""
        extra += f" export={self.export - 1}" if self.export else ""
        extra += f" flag={self.flag}" if self.op == Opcode.CMP else ""
        return (f"{Opcode(self.op).mnemonic:8s} r{self.dst:<4d} {operand(self.a):12s} {operand(self.b):12s} "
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
    friction_kind : "paper", "stribeck" or "sigmoid"; rest_friction : "model" or "stiction"
        (the sigmoid has no rest branch: it is continuous and 0 at rest).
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
    stribeck : the EXPNEG plan (:func:`~jointguard.host_tools.compiler.stribeck_decay_plan`: ``x_cut``, ``cutoff`` Y,
        ``squarings`` S, ``degree`` D, ``coefficients``, ``taylor_error``, ``cutoff_error``,
        ``error_estimate``) and, per joint, ``decay_error_bound``: the range analysis's bound on
        |EXPNEG − e^{−(q̇/v_s)²}| with the input errors; empty for "paper".
    stribeck_velocity_min_rad_s : per joint, the smallest writable Stribeck velocity.
    sigmoid : the logistic plan (:func:`~jointguard.host_tools.compiler.sigmoid_plan`: the
        EXPNEG entries, ``seed``, ``seed_error``, ``newton_iterations``, ``newton_error``) and, per
        joint, ``logistic_error_bound``: the range analysis's bound on |σ̃ − σ| for |x| with the
        input errors; empty unless "sigmoid".
    threshold_error_bound_nm : per joint, bound on |threshold_fixed − threshold_exact| (N·m) of
        the motion-dependent thresholds (the larger of the two levels); 0 for fixed levels (the
        comparison is with the register itself).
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
    config: ObserverConfig | None = None
    sigmoid: dict = field(default_factory=dict)
    threshold_error_bound_nm: tuple = ()

    @property
    def sha256(self) -> str:
        """Hash of what the engine runs: the program ROM words (``hdl.observer_engine``'s
        encoding), the register file's and the parameter RAM's initial contents, and the word
        width.  Equal hashes: the same detector, whichever command built it."""
        from jointguard.hdl.observer_engine import encode_program

        digest = hashlib.sha256()
        digest.update(f"W={self.word_width};n={self.n_dof};".encode())
        for words, tag in ((encode_program(self), "rom"), (self.register_init, "regs"),
                           (self.initial_params(), "params")):
            digest.update(f"{tag}:{len(words)}:".encode())
            digest.update(",".join(str(int(x)) for x in words).encode())
        return digest.hexdigest()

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
        ``cycles`` output reports).  Counted once per program (the top's model asks every update)."""
        cache = self.__dict__.setdefault("_cycles_per_update", {})
        if cycles_per_instruction not in cache:
            cache[cycles_per_instruction] = self._count_cycles(cycles_per_instruction)
        return cache[cycles_per_instruction]

    def _count_cycles(self, cycles_per_instruction: int) -> int:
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
            "stribeck": dict(self.stribeck), "sigmoid": dict(self.sigmoid),
            "motion_thresholds": self.config.motion_thresholds is not None if self.config is not None else False,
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
            "threshold_error_bound_nm": list(self.threshold_error_bound_nm),
            "torque_clamp_nm": list(self.torque_clamp_nm),
            "sincos_error_bound": self.cordic.error_bound(),
            "gravity_format": str(self.gravity_format) if self.gravity_format is not None else None,
            "gravity_error_bound_nm": list(self.gravity_error_bound_nm),
            "program_sha256": self.sha256,
            "config": self.config.describe() if self.config is not None else None,
        }
