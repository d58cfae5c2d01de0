"""The FPGA's register map: every configurable value, command and telemetry word, defined once as data.

Owns the address space of the FPGA's one register bus (``hdl.regbus``), the bus's status codes,
the reaction codes, and the description of every register: name, bus address, width and
signedness of its code, access, unit and scaling, writable range and reset value.  The gateware
top (``hdl.top``), the bit-exact model of the top (``host_tools.bitexact_top``), the exported
JSON map and, next, the CAN node's object dictionary and the daemon are all derived from a
:class:`RegisterMap`.  It imports nothing else of the project (standard library only): scaling
is ``frac_bits`` (physical value = code · 2^-frac_bits, in ``unit``), not a Q-format object.

Address layout
--------------
A bus address is 16 bits: ``block << 4 | joint``.  A block is one kind of register (one row of
:data:`BLOCKS`); a per-joint block has one register per joint (joint field 0..15), a global
block one register (joint field 0).  The CAN node maps a CANopen object to an address with no
table: object index ``0x2000 + block``, subindex ``joint + 1`` for a per-joint block (an ARRAY,
whose subindex 0 holds the joint count) and subindex 0 for a global one (a VAR)
(:func:`object_of`, :func:`address_of_object`).  Blocks are grouped by sixteens: front end
0x00, observer 0x10, control 0x20, trajectory queue 0x30, commands 0x40, telemetry 0x50,
status 0x60.

Access: ``rw`` (read back what was written), ``ro`` (telemetry, status, constants: a write is
refused with READ_ONLY), ``wo`` (a command strobe, or a value that acts when written; reads as
0).  A write is checked against ``[min_code, max_code]`` (the code as a two's-complement number
for a signed register, unsigned otherwise); a refused write changes nothing.

The static part of every register (which blocks exist, per joint or global, access, unit, the
fixed formats) is :data:`BLOCKS`; the per-robot part (ranges, resets, the observer's and the
telemetry's robot-specific ``frac_bits``) is plain data given to :func:`build_register_map`
(``host_tools.register_map.register_map_for`` computes it from a robot, its compiled program,
its controller constants and its front end).
"""

from __future__ import annotations

import enum
import json
from dataclasses import asdict, dataclass, fields
from typing import Iterator

__all__ = ["Register", "RegisterMap", "Status", "BlockSpec", "BLOCKS", "build_register_map", "object_of",
           "address_of_object", "REACTION_NAMES", "REACTION_LEVELS", "SENSOR_FLAG_NAMES", "ADDRESS_BITS",
           "DATA_BITS", "STATUS_BITS", "MAX_JOINTS", "DEVICE_ID", "OBJECT_INDEX_BASE", "ACCESSES",
           "REFUSE_NONE", "REFUSE_JOINT", "REFUSE_INHIBITED", "REFUSE_QUEUE_FULL", "REFUSE_DURATION",
           "REFUSE_POSITION", "REFUSE_VELOCITY", "REFUSE_ACCELERATION", "REFUSAL_NAMES", "refusal_name"]

#: Bus widths (bits): address, read/write data, status.
ADDRESS_BITS, DATA_BITS, STATUS_BITS = 16, 32, 3
#: The joint field of an address is 4 bits.
MAX_JOINTS = 16
#: CANopen manufacturer-specific object range: object index = OBJECT_INDEX_BASE + block.
OBJECT_INDEX_BASE = 0x2000
#: The ``device_id`` register's value: "JG" and layout version 1.
DEVICE_ID = 0x4A47_0001
ACCESSES = ("rw", "ro", "wo")

#: Reaction codes of the ``*_reaction`` registers (3 bits) and of the ``reaction`` status:
#: 0 none (tracking), 1 stop (hold the position where it happened), 2 zero-g (gravity
#: compensation only), 3 reflex (g(q) + K_R·r), 4 cut-torque (drive_enable low, commands 0).
REACTION_NAMES = ("none", "stop", "zero-g", "reflex", "cut-torque")
#: ``reaction_level`` codes: what started the active reaction.
REACTION_LEVELS = ("tracking", "contact", "collision", "fault")
#: Bits of the ``sensor_flags`` telemetry, LSB first (the front end's sample flags).
SENSOR_FLAG_NAMES = ("saturated", "stuck", "missing", "index_seen")
#: ``segment_status``: why the trajectory refused the last segment offered (0: accepted), the
#: gateware's reason code (``hdl.trajectory``) and what a master reports.
REFUSE_NONE, REFUSE_JOINT, REFUSE_INHIBITED, REFUSE_QUEUE_FULL, REFUSE_DURATION, REFUSE_POSITION, \
    REFUSE_VELOCITY, REFUSE_ACCELERATION = range(8)
REFUSAL_NAMES = ("accepted", "no such joint", "reaction active", "queue full", "zero duration",
                 "target beyond the position limits", "peak velocity above the limit",
                 "peak acceleration above the limit")


def refusal_name(code: int) -> str:
    """The meaning of a ``segment_status`` code (an unknown code says so)."""
    return REFUSAL_NAMES[code] if 0 <= code < len(REFUSAL_NAMES) else f"unknown reason {code}"


class Status(enum.IntEnum):
    """The bus's status codes (3 bits), one set for every register."""

    OK = 0
    BAD_ADDRESS = 1     #: no register at this address
    OUT_OF_RANGE = 2    #: the code is outside [min_code, max_code], or a segment the joint cannot follow
    READ_ONLY = 3       #: a write to an ``ro`` register
    BUSY = 4            #: the device cannot take it now (segment queue full, reaction active)


@dataclass(frozen=True)
class Register:
    """One register (module docstring).

    ``address`` = ``block << 4 | joint`` (joint None: a global register, joint field 0);
    the code is ``width`` bits (<= 32), two's complement if ``signed``; physical value = code ·
    2^-``frac_bits`` in ``unit``; ``min_code``..``max_code`` the writable range; ``reset_code``
    the value after reset (for a constant ``ro`` register, its value); ``volatile``: the value
    changes by itself (a free-running counter), so a read-back cannot be compared.
    """

    name: str
    group: str
    block: int
    joint: int | None
    address: int
    width: int
    signed: bool
    access: str
    unit: str
    frac_bits: int
    min_code: int
    max_code: int
    reset_code: int
    description: str
    volatile: bool = False

    @property
    def readable(self) -> bool:
        return self.access in ("rw", "ro")

    @property
    def writable(self) -> bool:
        return self.access in ("rw", "wo")

    def code_of(self, word: int) -> int:
        """The register's code of a 32-bit bus word (sign-extended for a signed register)."""
        word = int(word) & ((1 << DATA_BITS) - 1)
        if self.signed and word >> (DATA_BITS - 1):
            return word - (1 << DATA_BITS)
        return word

    def word_of(self, code: int) -> int:
        """The 32-bit bus word carrying ``code``."""
        return int(code) & ((1 << DATA_BITS) - 1)

    def to_physical(self, code: int) -> float:
        return code * 2.0 ** -self.frac_bits


@dataclass(frozen=True)
class BlockSpec:
    """The static part of a block: ``frac_bits``/``unit`` None = given per robot; ``min_code``
    / ``max_code`` None = the width's full range unless given per robot."""

    name: str
    block: int
    group: str
    per_joint: bool
    access: str
    width: int
    signed: bool
    unit: str | None
    frac_bits: int | None
    description: str
    min_code: int | None = None
    max_code: int | None = None
    volatile: bool = False


_PARAM_DOC = "observer run-time parameter (format from the compiled program)"

#: Every block, in address order (module docstring).  Fixed formats: ADC offset Q12.4 (17 bits),
#: gain Q0.20 A/code (21 bits), Kp UQ4.28, Kd UQ0.32, K_R UQ4.16, velocities Q23.8 counts/s,
#: currents Q6.11 A (18 bits), positions counts.
BLOCKS: tuple[BlockSpec, ...] = (
    # ------------------------------------------------------------ front end
    BlockSpec("adc_offset", 0x00, "frontend", True, "rw", 17, True, "ADC code", 4,
              "zero-current ADC code (Q12.4)"),
    BlockSpec("adc_gain", 0x01, "frontend", True, "rw", 21, True, "A/ADC code", 20,
              "current per ADC code (Q0.20)"),
    BlockSpec("filter_length", 0x02, "frontend", True, "rw", 8, False, "clock cycles", 0,
              "encoder glitch filter length", min_code=0),
    BlockSpec("index_mode", 0x03, "frontend", True, "rw", 2, False, "", 0,
              "encoder index: 0 off, 1 latch, 2 zero at the first index; a write re-arms the index",
              min_code=0, max_code=2),
    BlockSpec("home_offset", 0x04, "frontend", True, "rw", 32, True, "counts", 0,
              "added to the encoder count: the absolute joint position at power-up (homing)"),
    BlockSpec("stuck_limit", 0x05, "frontend", False, "rw", 16, False, "ADC conversions", 0,
              "unchanged conversions while driven that flag a stuck ADC (0: off)"),
    # ------------------------------------------------------------ observer (hdl.observer_engine params)
    BlockSpec("gain_per_s", 0x10, "observer", True, "rw", 32, True, None, None, "observer gain K; " + _PARAM_DOC),
    BlockSpec("contact_threshold_nm", 0x11, "observer", True, "rw", 32, True, None, None,
              "contact level |r − τ_f| threshold; " + _PARAM_DOC),
    BlockSpec("collision_threshold_nm", 0x12, "observer", True, "rw", 32, True, None, None,
              "collision level threshold; " + _PARAM_DOC),
    BlockSpec("coulomb_nm", 0x13, "observer", True, "rw", 32, True, None, None, "Coulomb friction; " + _PARAM_DOC),
    BlockSpec("viscous_nm_s_rad", 0x14, "observer", True, "rw", 32, True, None, None,
              "viscous friction; " + _PARAM_DOC),
    BlockSpec("zero_velocity_band_cps", 0x15, "observer", True, "rw", 32, True, None, None,
              "at-rest velocity band; " + _PARAM_DOC),
    BlockSpec("static_nm", 0x16, "observer", True, "rw", 32, True, None, None,
              "static (break-away) friction; " + _PARAM_DOC),
    BlockSpec("inverse_stribeck_velocity_s_rad", 0x17, "observer", True, "rw", 32, True, None, None,
              "1/v_s of the Stribeck decay (0: none); " + _PARAM_DOC),
    # ------------------------------------------------------------ control (hdl.joint_control)
    BlockSpec("kp", 0x20, "control", True, "rw", 32, False, "N·m/count", 28, "position gain (UQ4.28)"),
    BlockSpec("kd", 0x21, "control", True, "rw", 32, False, "N·m·s/count", 32, "velocity gain (UQ0.32)"),
    BlockSpec("kr", 0x22, "control", True, "rw", 20, False, "N·m/N·m", 16, "reflex gain K_R (UQ4.16)"),
    BlockSpec("acceleration_limit", 0x23, "control", True, "rw", 31, False, "counts/s²", 0,
              "largest peak acceleration of a segment", min_code=1),
    BlockSpec("position_min", 0x24, "control", True, "rw", 32, True, "counts", 0, "lowest segment target"),
    BlockSpec("position_max", 0x25, "control", True, "rw", 32, True, "counts", 0, "highest segment target"),
    BlockSpec("velocity_max", 0x26, "control", True, "rw", 32, True, "counts/s", 8,
              "largest peak velocity of a segment (Q23.8)", min_code=1),
    BlockSpec("contact_reaction", 0x28, "control", False, "rw", 3, False, "", 0,
              "reaction to a contact (REACTION_NAMES)", min_code=0, max_code=len(REACTION_NAMES) - 1),
    BlockSpec("collision_reaction", 0x29, "control", False, "rw", 3, False, "", 0,
              "reaction to a collision (REACTION_NAMES)", min_code=0, max_code=len(REACTION_NAMES) - 1),
    BlockSpec("fault_reaction", 0x2A, "control", False, "rw", 3, False, "", 0,
              "reaction to the fault input, e.g. the CAN heartbeat lost (REACTION_NAMES)",
              min_code=0, max_code=len(REACTION_NAMES) - 1),
    # ------------------------------------------------------------ trajectory queue (hdl.trajectory)
    BlockSpec("segment_target", 0x30, "trajectory", True, "rw", 32, True, "counts", 0,
              "staged end position of the next segment"),
    BlockSpec("segment_duration", 0x31, "trajectory", True, "wo", 16, False, "updates", 0,
              "writing it offers the segment (segment_target, duration): OUT_OF_RANGE for a zero duration or "
              "a target, velocity or acceleration beyond the limits, BUSY for a full queue or an active "
              "reaction; the reason in segment_status", min_code=0),
    BlockSpec("segment_status", 0x32, "trajectory", False, "ro", 3, False, "", 0,
              "REFUSE_* code of the last segment offered (0 accepted)"),
    # ------------------------------------------------------------ commands
    BlockSpec("clear_flags", 0x40, "command", False, "wo", 1, False, "", 0,
              "write 1: release the latched contact/collision flags", min_code=1, max_code=1),
    BlockSpec("reaction_reset", 0x41, "command", False, "wo", 1, False, "", 0,
              "write 1: leave the reaction at the next update (hold the position measured then)",
              min_code=1, max_code=1),
    BlockSpec("observer_restart", 0x42, "command", False, "wo", 1, False, "", 0,
              "write 1: the next update starts the observer afresh (r = 0)", min_code=1, max_code=1),
    # ------------------------------------------------------------ telemetry (per joint, last update)
    BlockSpec("position", 0x50, "telemetry", True, "ro", 32, True, "counts", 0, "homed joint position"),
    BlockSpec("velocity", 0x51, "telemetry", True, "ro", 32, True, "counts/s", 8, "joint velocity (Q23.8)"),
    BlockSpec("current", 0x52, "telemetry", True, "ro", 18, True, "A", 11, "measured motor current (Q6.11)"),
    BlockSpec("residual", 0x53, "telemetry", True, "ro", 32, True, "N·m", None,
              "observer residual r (the program's format, low bits dropped to 32)"),
    BlockSpec("gravity", 0x54, "telemetry", True, "ro", 32, True, "N·m", None,
              "gravity torque g(q) (the program's format, low bits dropped to 32)"),
    BlockSpec("current_command", 0x55, "telemetry", True, "ro", 18, True, "A", 11, "motor current command (Q6.11)"),
    BlockSpec("sensor_flags", 0x56, "telemetry", True, "ro", 4, False, "", 0,
              "bits " + ", ".join(f"{k} {name}" for k, name in enumerate(SENSOR_FLAG_NAMES))),
    # ------------------------------------------------------------ status and identity (global)
    BlockSpec("contact_mask", 0x60, "status", False, "ro", 16, False, "", 0, "latched contact flags, bit j = joint j"),
    BlockSpec("collision_mask", 0x61, "status", False, "ro", 16, False, "", 0,
              "latched collision flags, bit j = joint j"),
    BlockSpec("reaction", 0x62, "status", False, "ro", 3, False, "", 0, "active reaction (REACTION_NAMES)"),
    BlockSpec("reaction_level", 0x63, "status", False, "ro", 2, False, "", 0,
              "what started it (REACTION_LEVELS)"),
    BlockSpec("drive_enable", 0x64, "status", False, "ro", 1, False, "", 0, "the drives are enabled"),
    BlockSpec("cycles_per_update", 0x65, "status", False, "ro", 16, False, "clock cycles", 0,
              "length of the last observer update"),
    BlockSpec("timestamp", 0x66, "status", False, "ro", 32, False, "clock cycles", 0,
              "free-running cycle counter (the CAN node's event time base)", volatile=True),
    BlockSpec("program_hash", 0x67, "status", False, "ro", 32, False, "", 0,
              "first 32 bits of the observer program's SHA-256 (constant)"),
    BlockSpec("n_joints", 0x68, "status", False, "ro", 5, False, "", 0, "number of joints (constant)"),
    BlockSpec("device_id", 0x69, "status", False, "ro", 32, False, "", 0, "register-map identity (constant)"),
)

_PER_ROBOT_KEYS = ("min", "max", "reset", "frac_bits", "unit")


def _full_range(width: int, is_signed: bool) -> tuple[int, int]:
    return (-(1 << (width - 1)), (1 << (width - 1)) - 1) if is_signed else (0, (1 << width) - 1)


def object_of(register: Register) -> tuple[int, int]:
    """CANopen ``(index, subindex)`` of a register (module docstring)."""
    return OBJECT_INDEX_BASE + register.block, 0 if register.joint is None else register.joint + 1


def address_of_object(index: int, subindex: int, per_joint: bool) -> int:
    """Bus address of CANopen object ``index``/``subindex`` (the node's mapping, no table)."""
    block = index - OBJECT_INDEX_BASE
    if not 0 <= block < 1 << (ADDRESS_BITS - 4):
        raise ValueError(f"object index 0x{index:04X}; expected 0x{OBJECT_INDEX_BASE:04X} .. "
                         f"0x{OBJECT_INDEX_BASE + (1 << (ADDRESS_BITS - 4)) - 1:04X}")
    if per_joint:
        if not 1 <= subindex <= MAX_JOINTS:
            raise ValueError(f"subindex {subindex} of an array object; expected 1 .. {MAX_JOINTS}")
        return block << 4 | (subindex - 1)
    if subindex != 0:
        raise ValueError(f"subindex {subindex} of a variable object; expected 0")
    return block << 4


class RegisterMap:
    """The registers of one device (module docstring): iteration in address order, lookups."""

    def __init__(self, n_joints: int, registers):
        registers = tuple(sorted(registers, key=lambda r: r.address))
        by_address = {}
        for r in registers:
            if r.address in by_address:
                raise ValueError(f"register {r.name} (joint {r.joint}): address 0x{r.address:04X} is also "
                                 f"{by_address[r.address].name}")
            _check_register(r)
            by_address[r.address] = r
        self.n_joints = int(n_joints)
        self.registers = registers
        self._by_address = by_address
        self._by_name = {(r.name, r.joint): r for r in registers}

    def __iter__(self) -> Iterator[Register]:
        return iter(self.registers)

    def __len__(self) -> int:
        return len(self.registers)

    @property
    def size(self) -> int:
        """Number of registers."""
        return len(self.registers)

    def __getitem__(self, key) -> Register:
        """``map[name]`` (a global register) or ``map[name, joint]``."""
        name, joint = (key, None) if isinstance(key, str) else key
        return self.lookup(name, joint)

    def lookup(self, name: str, joint: int | None = None) -> Register:
        try:
            return self._by_name[(name, joint)]
        except KeyError:
            names = sorted({r.name for r in self.registers})
            if name not in names:
                raise KeyError(f"register {name!r}; expected one of {', '.join(names)}") from None
            raise KeyError(f"register {name!r} has no joint {joint!r} (n_joints = {self.n_joints}; "
                           "None for a global register)") from None

    def at(self, address: int) -> Register | None:
        """The register at a bus address, or None."""
        return self._by_address.get(int(address))

    def group(self, group: str) -> list[Register]:
        return [r for r in self.registers if r.group == group]

    def to_json(self) -> str:
        return json.dumps({"format": "jointguard-register-map", "version": 1, "n_joints": self.n_joints,
                           "address_bits": ADDRESS_BITS, "data_bits": DATA_BITS,
                           "status": {s.name: s.value for s in Status},
                           "registers": [asdict(r) for r in self.registers]}, indent=1, ensure_ascii=False)

    @classmethod
    def from_json(cls, text: str) -> "RegisterMap":
        data = json.loads(text)
        if data.get("format") != "jointguard-register-map" or data.get("version") != 1:
            raise ValueError(f"not a version-1 jointguard register map: format {data.get('format')!r}, "
                             f"version {data.get('version')!r}")
        names = {f.name for f in fields(Register)}
        regs = []
        for item in data["registers"]:
            if set(item) - names or not {f.name for f in fields(Register) if f.name != "volatile"} <= set(item):
                raise ValueError(f"register entry with fields {sorted(item)}; expected {sorted(names)}")
            regs.append(Register(**item))
        return cls(data["n_joints"], regs)

    def __eq__(self, other) -> bool:
        return isinstance(other, RegisterMap) and (self.n_joints, self.registers) == (other.n_joints, other.registers)

    def __repr__(self) -> str:
        return f"RegisterMap({self.n_joints} joints, {self.size} registers)"


def _check_register(r: Register) -> None:
    where = f"register {r.name}" + ("" if r.joint is None else f" joint {r.joint}")
    if r.access not in ACCESSES:
        raise ValueError(f"{where}: access {r.access!r}; expected one of {ACCESSES}")
    if not 1 <= r.width <= DATA_BITS:
        raise ValueError(f"{where}: width {r.width}; expected 1 .. {DATA_BITS} bits")
    if not 0 <= r.address < 1 << ADDRESS_BITS or r.address != (r.block << 4 | (r.joint or 0)):
        raise ValueError(f"{where}: address 0x{r.address:04X} is not block 0x{r.block:X} << 4 | joint")
    low, high = _full_range(r.width, r.signed)
    if not low <= r.min_code <= r.max_code <= high:
        raise ValueError(f"{where}: writable range [{r.min_code}, {r.max_code}] not inside the {r.width}-bit "
                         f"{'signed' if r.signed else 'unsigned'} range [{low}, {high}]")
    if r.access != "wo" and not (r.min_code <= r.reset_code <= r.max_code or (r.access == "ro" and low <= r.reset_code <= high)):
        raise ValueError(f"{where}: reset code {r.reset_code} outside [{r.min_code}, {r.max_code}]")


def build_register_map(n_joints: int, per_robot: dict) -> RegisterMap:
    """The register map of a device with ``n_joints`` joints.

    ``per_robot``: ``{block name: {key: value}}`` with keys ``min``, ``max``, ``reset``,
    ``frac_bits``, ``unit``; a value is one number for every joint or a list of ``n_joints``.
    ``frac_bits`` and ``unit`` are required where :data:`BLOCKS` leaves them None (the
    observer parameters, residual and gravity).  Raises ValueError naming the block, the joint
    and the expected range for anything missing, unknown or out of range.
    """
    if not (isinstance(n_joints, int) and 1 <= n_joints <= MAX_JOINTS):
        raise ValueError(f"n_joints = {n_joints!r}; expected an integer 1 .. {MAX_JOINTS}")
    known = {b.name for b in BLOCKS}
    for name, entry in per_robot.items():
        if name not in known:
            raise ValueError(f"per-robot data for unknown register {name!r}; expected one of {', '.join(sorted(known))}")
        bad = set(entry) - set(_PER_ROBOT_KEYS)
        if bad:
            raise ValueError(f"per-robot data of {name}: keys {sorted(bad)}; expected some of {_PER_ROBOT_KEYS}")
    registers = []
    for spec in BLOCKS:
        entry = per_robot.get(spec.name, {})
        joints = list(range(n_joints)) if spec.per_joint else [None]

        def value(key, k, default):
            v = entry.get(key, default)
            if isinstance(v, (list, tuple)):
                if not spec.per_joint or len(v) != n_joints:
                    raise ValueError(f"per-robot {key} of {spec.name}: {len(v)} values; expected "
                                     + (f"one or {n_joints}" if spec.per_joint else "one (a global register)"))
                return v[k]
            return v

        full_low, full_high = _full_range(spec.width, spec.signed)
        for k, joint in enumerate(joints):
            frac = value("frac_bits", k, spec.frac_bits)
            unit = value("unit", k, spec.unit)
            if frac is None or unit is None:
                raise ValueError(f"register {spec.name}: frac_bits and unit are per robot; per_robot[{spec.name!r}] "
                                 f"gives frac_bits {frac!r}, unit {unit!r}")
            low = value("min", k, full_low if spec.min_code is None else spec.min_code)
            high = value("max", k, full_high if spec.max_code is None else spec.max_code)
            reset = value("reset", k, max(low, min(0, high)) if spec.access == "rw" else 0)
            registers.append(Register(
                name=spec.name, group=spec.group, block=spec.block, joint=joint,
                address=spec.block << 4 | (joint or 0), width=spec.width, signed=spec.signed, access=spec.access,
                unit=unit, frac_bits=int(frac), min_code=int(low), max_code=int(high), reset_code=int(reset),
                description=spec.description, volatile=spec.volatile))
    return RegisterMap(n_joints, registers)
