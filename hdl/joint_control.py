"""Joint control on the FPGA: trajectory → PD position loop with gravity feed-forward → current commands,
and the immediate reactions to the observer's flags.

Owns the per-joint position loop, the reaction state machine and the gain registers; the
setpoints come from :class:`~jointguard.hdl.trajectory.TrajectoryInterpolator` (a submodule),
g(q) and the residual from the observer engine (``hdl.observer_engine``: ``gravity`` and
``residual``, valid at its ``done``, which is this component's ``start``).  It must not sample
sensors nor compute dynamics.  ``host_tools.bitexact_control.BitExactJointControl`` is its
bit-exact model.

Control law (joint j, one update; ``rnd(x, f)`` = round half up of x/2^f)
--------------------------------------------------------------------------
::

    e   = clamp(q_d − (q << 16), ±2^39)          counts Q23.16 (q_d: SETPOINT_COUNTS)
    ė   = q̇_d − v                                counts/s Q24.8 (VELOCITY_CPS)
    τ_p = rnd(Kp·e, 24) + rnd(Kd·ė, 20)           TORQUE_NM (Q12.20); Kp UQ4.28 N·m/count,
                                                 Kd UQ0.32 N·m/(count/s)
    τ_g = g aligned to Q.20                      (program.gravity_format)
    τ_r = rnd(K_R·r, 16 + f_r − 20)              K_R UQ4.16, r in program.residual_format
    τ   = τ_g + τ_p        tracking and "stop"
        = τ_g              "zero-g"
        = τ_g + τ_r        "reflex"
    τ   = clamp(τ, ±(2^32 − 1)·2^−20)
    i   = clamp(rnd(τ·inv_kt, 37), ±i_limit)     CURRENT_A; inv_kt = 1/(n·Tc) UQ4.28 A/(N·m)

    τ   = 0                "cut-torque" (and ``drive_enable`` low)

The four products per joint (Kp·e, Kd·ė, K_R·r, τ·inv_kt) run on the trajectory's multiplier
(``TrajectoryInterpolator.mul_*``, 42 × 42 bit signed, exact, ``MULTIPLY_CYCLES`` clocks a
product, rounded by ``mul_bias``: the rnd of each product needs no adder), which is idle after its ``done``; ``segment_hold`` keeps a segment check from starting
while the loop runs.

Reactions (registers ``contact_reaction``, ``collision_reaction``, ``fault_reaction``: :data:`REACTION_NAMES`)
--------------------------------------------------------------------------------------------------------------
At ``start`` the flags that rose since the last update (``contact``/``collision``, any joint,
and the ``fault`` input) are examined; a fault enters ``fault_reaction`` (unless it is "none")
from any level but a fault reaction; a collision enters ``collision_reaction`` from tracking or
from a contact reaction; a contact enters ``contact_reaction`` from tracking.  The reaction
applies to every joint from the command of *this* update on: the first command computed after
the engine latched the flag (no CPU or CAN in the path).  Entering a reaction drops the
trajectory queue and holds the position measured at this update; "stop" is then the position
loop on that hold (q̇_d = 0): the arm is held where the collision was detected.  While a
reaction is active new segments are refused (``REFUSE_INHIBITED``).  Only ``reaction_reset``
leaves it: at the next update the trajectory holds the position measured then and tracking
resumes (no jump).

``drive_enable`` is low while the active reaction is "cut-torque", and already from the clock
in which a flag (or ``fault``) rises whose reaction will be "cut-torque": the hardware stop, 2
cycles after the crossing residual (the engine's CMP), with no CPU or CAN in the path.  Every
other reaction keeps the drives enabled (zero-g must hold the arm up).

Registers (``reg_address``/``reg_data``/``reg_write``; refused writes set ``reg_error``)
----------------------------------------------------------------------------------------
The component's local port (the host reaches it through the top's register bus, whose map is
``protocol.registers``; :meth:`ControlConfig.register_address` translates): address ``3·j + 0``
Kp, ``3·j + 1`` Kd, ``3·j + 2`` K_R of joint j (unsigned codes, 32/32/20 bits); ``3·n``
contact_reaction, ``3·n + 1`` collision_reaction, ``3·n + 2`` fault_reaction (0..4);
``3·n + 3 + 4·j + k``: joint j's acceleration_limit (counts/s², 1..2^31−1), position_min,
position_max (counts, signed), velocity_max (VELOCITY_CPS code, 1..2^31−1), k = 0..3: the
trajectory's limits.  ``reg_status`` is the last write's ``protocol.registers.Status``;
``reg_read_address`` → ``reg_read_data`` reads a register back, valid the clock after the address
(``hdl.top`` reads its own copy instead).  The reactions are reset-less flip-flops; the gains
(one block RAM each, read at the loop's joint) and the limits (the trajectory's block RAM) are
RAM: a reset of the ``sync`` domain keeps the configuration (as the observer's parameter RAM
does).

The loop walks the joints as the trajectory does: joint j's gains and setpoints (the
trajectory's RAM copy, ``setpoint_*``) are read from block RAM, addressed in the clock before
ERROR; one multiplexer over the measured positions serves the loop and the trajectory's hold
(``TrajectoryInterpolator.joint``).  With the trajectory's state in RAM, this took the UR5's
control (trajectory included) from 6,055 to 4,771 LUT4 slots by synthesis
(``benchmarks/bench_area.py``).  A gain written during an update takes effect one clock later
than a flip-flop's would (the bit-exact model applies writes between updates).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from amaranth.hdl import Array, Const, Module, Mux, Signal, signed, unsigned
from amaranth.lib import stream, wiring
from amaranth.lib.memory import Memory
from amaranth.lib.wiring import In, Out

from jointguard.protocol.registers import REACTION_NAMES, Status

from .qformat import CURRENT_A, POSITION_COUNTS, VELOCITY_CPS, QFormat
from .trajectory import (BLOCK_RAM, CHECK_CYCLES, LIMIT_FIELDS, MULTIPLY_CYCLES, SETPOINT_COUNTS, JointLimits,
                         TrajectoryInterpolator, multiply_step, round_bias, segment_layout)

__all__ = ["JointControl", "ControlConfig", "KP_FORMAT", "KD_FORMAT", "KR_FORMAT", "INV_KT_FORMAT", "TORQUE_NM",
           "REACTION_NONE", "REACTION_STOP", "REACTION_ZERO_G", "REACTION_REFLEX", "REACTION_CUT_TORQUE",
           "REACTION_NAMES", "LEVEL_CONTACT", "LEVEL_COLLISION", "LEVEL_FAULT",
           "POSITION_ERROR_LIMIT"]

#: Position gain, N·m per count, UQ4.28.
KP_FORMAT = QFormat(4, 28, is_signed=False)
#: Velocity gain, N·m per (count/s), UQ0.32.
KD_FORMAT = QFormat(0, 32, is_signed=False)
#: Reflex gain K_R (N·m per N·m of residual), UQ4.16.
KR_FORMAT = QFormat(4, 16, is_signed=False)
#: 1/(n·Tc), A per N·m, UQ4.28.
INV_KT_FORMAT = QFormat(4, 28, is_signed=False)
#: Joint torque inside the loop, N·m, Q12.20.
TORQUE_NM = QFormat(12, 20)
#: |e| clamp, SETPOINT_COUNTS code (2^23 counts).
POSITION_ERROR_LIMIT = (1 << 39) - 1

REACTION_NONE, REACTION_STOP, REACTION_ZERO_G, REACTION_REFLEX, REACTION_CUT_TORQUE = range(len(REACTION_NAMES))
#: ``reaction_level`` codes (``protocol.registers.REACTION_LEVELS``).
LEVEL_CONTACT, LEVEL_COLLISION, LEVEL_FAULT = 1, 2, 3
#: Local register slots of a joint's trajectory limits (after the three reactions), in the
#: order of ``trajectory.LIMIT_FIELDS`` (the trajectory's ``limit_field``).
LIMIT_REGISTERS = ("acceleration_limit", "position_min", "position_max", "velocity_max")
_GAIN_REGISTERS = ("kp", "kd", "kr")
_REACTION_REGISTERS = ("contact_reaction", "collision_reaction", "fault_reaction")


@dataclass(frozen=True)
class ControlConfig:
    """Everything the controller holds as constants or register initial values (integers).

    Attributes
    ----------
    n : joints.  update_hz : update rate (Hz, integer).
    limits : per joint :class:`~jointguard.hdl.trajectory.JointLimits`.
    inv_kt : per joint 1/(n·Tc) in ``INV_KT_FORMAT``.  current_limit : per joint CURRENT_A code.
    gravity_frac, residual_frac, word_width : the observer program's formats.
    kp_init, kd_init, kr_init : per joint register initial codes; reaction_init : (contact, collision).
    """

    n: int
    update_hz: int
    limits: tuple
    inv_kt: tuple
    current_limit: tuple
    gravity_frac: int
    residual_frac: int
    word_width: int
    kp_init: tuple
    kd_init: tuple
    kr_init: tuple
    reaction_init: tuple = (REACTION_NONE, REACTION_ZERO_G)
    fault_reaction_init: int = REACTION_STOP

    @classmethod
    def from_robot(cls, robot, program, update_hz: int, *, kp_nm_rad=None, kd_nm_s_rad=None, reflex_gain=1.0,
                   contact_reaction="none", collision_reaction="zero-g", fault_reaction="stop",
                   acceleration_limit_rad_s2=20.0):
        """Constants from ``robot`` and its compiled observer ``program`` (``gravity=True``);
        gains in physical units (per joint or scalar), converted to the register codes."""
        if program.gravity_format is None:
            raise ValueError("the observer program has no gravity outputs; compile it with gravity=True")
        n = robot.n_dof
        to_counts = [j.counts_per_joint_rev / (2 * math.pi) for j in robot.joints]

        def per_joint(v):
            return [float(x) for x in (v if hasattr(v, "__len__") else [v] * n)]

        kp = per_joint(0.0 if kp_nm_rad is None else kp_nm_rad)
        kd = per_joint(0.0 if kd_nm_s_rad is None else kd_nm_s_rad)
        kr = per_joint(reflex_gain)
        return cls(
            n=n, update_hz=int(update_hz),
            limits=JointLimits.from_robot(robot, acceleration_limit_rad_s2),
            inv_kt=tuple(INV_KT_FORMAT.to_int(1.0 / j.torque_per_amp_nm_a) for j in robot.joints),
            current_limit=tuple(CURRENT_A.to_int(min(j.current_limit_a, CURRENT_A.max_value)) for j in robot.joints),
            gravity_frac=program.gravity_format.frac_bits, residual_frac=program.residual_format.frac_bits,
            word_width=program.word_width,
            kp_init=tuple(KP_FORMAT.to_int(k / c, what="Kp (N·m/count)") for k, c in zip(kp, to_counts)),
            kd_init=tuple(KD_FORMAT.to_int(k / c, what="Kd (N·m·s/count)") for k, c in zip(kd, to_counts)),
            kr_init=tuple(KR_FORMAT.to_int(k, what="K_R") for k in kr),
            reaction_init=(_reaction_code(contact_reaction), _reaction_code(collision_reaction)),
            fault_reaction_init=_reaction_code(fault_reaction))

    @property
    def register_count(self) -> int:
        """Local register addresses 0 .. register_count − 1 (module docstring)."""
        return 3 * self.n + 3 + len(LIMIT_REGISTERS) * self.n

    def register_address(self, name: str, joint: int | None = None) -> int:
        """Local address of register ``name`` (of ``joint`` for the per-joint ones)."""
        if name in _REACTION_REGISTERS:
            return 3 * self.n + _REACTION_REGISTERS.index(name)
        if not (isinstance(joint, int) and 0 <= joint < self.n):
            raise ValueError(f"control register {name} needs a joint 0..{self.n - 1}, got {joint!r}")
        if name in _GAIN_REGISTERS:
            return 3 * joint + _GAIN_REGISTERS.index(name)
        if name in LIMIT_REGISTERS:
            return 3 * self.n + 3 + len(LIMIT_REGISTERS) * joint + LIMIT_REGISTERS.index(name)
        raise ValueError(f"control register {name!r}; expected one of "
                         f"{', '.join(_GAIN_REGISTERS + _REACTION_REGISTERS + LIMIT_REGISTERS)}")

    def register_kind(self, address: int) -> tuple[str, int | None]:
        """``(name, joint)`` of a local address (ValueError for an unknown address)."""
        n = self.n
        if 0 <= address < 3 * n:
            return _GAIN_REGISTERS[address % 3], address // 3
        if 3 * n <= address < 3 * n + 3:
            return _REACTION_REGISTERS[address - 3 * n], None
        if 3 * n + 3 <= address < self.register_count:
            k = address - 3 * n - 3
            return LIMIT_REGISTERS[k % len(LIMIT_REGISTERS)], k // len(LIMIT_REGISTERS)
        raise ValueError(f"control register address {address}; expected 0..{self.register_count - 1}")

    @staticmethod
    def register_range(name: str) -> tuple[int, int]:
        """Writable code range of register ``name`` (signed for the position limits)."""
        if name in _GAIN_REGISTERS:
            return 0, (KP_FORMAT, KD_FORMAT, KR_FORMAT)[_GAIN_REGISTERS.index(name)].max_int
        if name in _REACTION_REGISTERS:
            return 0, len(REACTION_NAMES) - 1
        if name in ("position_min", "position_max"):
            return POSITION_COUNTS.min_int, POSITION_COUNTS.max_int
        if name in ("acceleration_limit", "velocity_max"):
            return 1, (1 << 31) - 1
        raise ValueError(f"control register {name!r}")

    def register_max(self, address: int) -> int:
        """Largest writable code at ``address`` (ValueError for an unknown address)."""
        return self.register_range(self.register_kind(address)[0])[1]

    def register_init(self, name: str, joint: int | None = None) -> int:
        """Reset code of register ``name``."""
        if name in _GAIN_REGISTERS:
            return (self.kp_init, self.kd_init, self.kr_init)[_GAIN_REGISTERS.index(name)][joint]
        if name in _REACTION_REGISTERS:
            return (*self.reaction_init, self.fault_reaction_init)[_REACTION_REGISTERS.index(name)]
        self.register_address(name, joint)          # checks name and joint
        return getattr(self.limits[joint], LIMIT_FIELDS[LIMIT_REGISTERS.index(name)])

    @property
    def cycles_bound(self) -> int:
        """Upper bound of ``start`` → ``done`` (clocks): a segment check still running
        (``trajectory.CHECK_CYCLES``), the trajectory (per joint at most 37 clocks and 11 products
        of ``trajectory.MULTIPLY_CYCLES``, a starting segment's division included; 36 before its
        state was in block RAM: the bound's per-joint constant 39 → 40) and the loop (2 clocks
        and 4 products per joint), plus the hand-overs and a clock per joint of margin."""
        return (40 + 15 * MULTIPLY_CYCLES) * self.n + 8 + CHECK_CYCLES


def _reaction_code(name: str) -> int:
    if name not in REACTION_NAMES:
        raise ValueError(f"reaction {name!r}; expected one of {', '.join(REACTION_NAMES)}")
    return REACTION_NAMES.index(name)


def _rnd(x, f):
    return x if f == 0 else ((x >> (f - 1)) + 1) >> 1


def align(x, frm: int, to: int):
    """x with ``frm`` fraction bits → ``to`` fraction bits (rounded half up when coarser)."""
    return _rnd(x, frm - to) if frm >= to else x << (to - frm)


class JointControl(wiring.Component):
    """Trajectory, PD + gravity loops and reactions of ``config.n`` joints (module docstring).

    Parameters
    ----------
    config : :class:`ControlConfig`.

    Interface attributes
    --------------------
    segment : In(stream.Signature(segment_layout)); segment_status : Out(3);
    segment_refused, segment_accepted : Out(1)
        The trajectory's segment port and its refusal reason (``hdl.trajectory``).
    start : In(1)
        The engine's ``done``: ``position``, ``velocity``, ``gravity``, ``residual`` and the
        flags are valid; runs one update.
    position : In(POSITION_COUNTS).array(n), velocity : In(VELOCITY_CPS).array(n)
        The sample the engine just processed (counts, counts/s).
    gravity, residual : In(signed(W)).array(n)
        The engine's outputs (``program.gravity_format``, ``program.residual_format``; N·m).
    contact, collision : In(n)
        The engine's latched flags.
    reaction_reset : In(1)
        Leave the reaction (applied at the next update).
    fault : In(1)
        External fault (e.g. the CAN heartbeat lost); its rising edge enters ``fault_reaction``.
    reg_address : In(8), reg_data : In(32), reg_write : In(1); reg_error : Out(1), reg_status : Out(3)
    reg_read_address : In(8), reg_read_data : Out(32)
        Local register port (module docstring).
    drive_enable : Out(1)
        Low for the "cut-torque" reaction (module docstring).
    current_command : Out(CURRENT_A).array(n)
        Motor current commands (A), valid at ``done``.
    position_setpoint : Out(SETPOINT_COUNTS).array(n), velocity_setpoint : Out(VELOCITY_CPS).array(n)
    reaction : Out(3), reaction_level : Out(2)
        Active reaction (:data:`REACTION_NAMES`, 0 = tracking) and what caused it (1 contact,
        2 collision, 3 fault).
    busy : Out(1), done : Out(1)
    """

    def __init__(self, config: ControlConfig):
        if config.gravity_frac > 60 or config.residual_frac + 16 < 20:
            raise ValueError(f"formats: gravity fraction bits {config.gravity_frac}, residual {config.residual_frac}: "
                             "expected <= 60 and >= 4")
        if len(config.limits) != config.n or len(config.inv_kt) != config.n:
            raise ValueError(f"config for {config.n} joints has {len(config.limits)} limits, {len(config.inv_kt)} gains")
        if config.register_count > 256:
            raise ValueError(f"{config.n} joints need {config.register_count} local registers; the port has 256")
        for code in (*config.reaction_init, config.fault_reaction_init):
            if not 0 <= code < len(REACTION_NAMES):
                raise ValueError(f"reaction code {code}; expected 0..{len(REACTION_NAMES) - 1} ({REACTION_NAMES})")
        self.config = config
        n, w = config.n, config.word_width
        self.trajectory = TrajectoryInterpolator(config.limits, config.update_hz)
        super().__init__({
            "segment": In(stream.Signature(segment_layout)),
            "segment_status": Out(3),
            "segment_refused": Out(1),
            "segment_accepted": Out(1),
            "start": In(1),
            "position": In(POSITION_COUNTS.shape()).array(n),
            "velocity": In(VELOCITY_CPS.shape()).array(n),
            "gravity": In(signed(w)).array(n),
            "residual": In(signed(w)).array(n),
            "contact": In(n),
            "collision": In(n),
            "reaction_reset": In(1),
            "fault": In(1),
            "reg_address": In(8),
            "reg_data": In(32),
            "reg_write": In(1),
            "reg_error": Out(1),
            "reg_status": Out(3),
            "reg_read_address": In(8),
            "reg_read_data": Out(32),
            "drive_enable": Out(1),
            "current_command": Out(CURRENT_A.shape()).array(n),
            "position_setpoint": Out(SETPOINT_COUNTS.shape()).array(n),
            "velocity_setpoint": Out(VELOCITY_CPS.shape()).array(n),
            "reaction": Out(3),
            "reaction_level": Out(2),
            "busy": Out(1),
            "done": Out(1),
        })

    def elaborate(self, platform):
        m = Module()
        cfg = self.config
        n = cfg.n
        m.submodules.trajectory = traj = self.trajectory
        wiring.connect(m, wiring.flipped(self.segment), traj.segment)
        m.d.comb += [self.segment_status.eq(traj.status), self.segment_refused.eq(traj.refused),
                     self.segment_accepted.eq(traj.accepted)]
        for j in range(n):
            m.d.comb += [self.position_setpoint[j].eq(traj.position[j]), self.velocity_setpoint[j].eq(traj.velocity[j])]

        # ---------------------------------------------------------------- registers
        # The reactions in flip-flops; the gains in block RAM, one memory per gain, read at the
        # loop's joint (and at ``reg_read_address``); the limits in the trajectory's block RAM
        # (its ``limit_*`` ports).  A check or the loop reads its joint's row: no multiplexer
        # over the joints.  RAM, like these flip-flops, keeps its contents over a reset.
        storage = {}
        gains = {}
        for name in _GAIN_REGISTERS:
            memory = Memory(shape=unsigned(cfg.register_range(name)[1].bit_length()), depth=n,
                            init=[cfg.register_init(name, j) for j in range(n)], attrs=BLOCK_RAM)
            m.submodules[f"gain_{name}"] = memory
            gains[name] = (memory.read_port(), memory.write_port(), memory.read_port())
        for address in range(cfg.register_count):
            name, joint = cfg.register_kind(address)
            if name in LIMIT_REGISTERS or name in _GAIN_REGISTERS:
                continue
            low, high = cfg.register_range(name)
            shape = signed(32) if low < 0 else unsigned(max(1, high.bit_length()))
            # reset-less: a reset keeps the configuration, as the observer's parameter RAM and
            # the top's read-back copy of these registers do
            storage[address] = Signal(shape, name=name if joint is None else f"{name}{joint}", reset_less=True,
                                      init=cfg.register_init(name, joint))
        kp, kd, kr = (gains[name][0].data for name in _GAIN_REGISTERS)
        contact_reaction = storage[cfg.register_address("contact_reaction")]
        collision_reaction = storage[cfg.register_address("collision_reaction")]
        fault_reaction = storage[cfg.register_address("fault_reaction")]
        m.d.comb += [traj.limit_value.eq(self.reg_data)] + [gains[name][1].data.eq(self.reg_data) for name in gains]
        with m.If(self.reg_write):
            with m.Switch(self.reg_address):
                for address in range(cfg.register_count):
                    low, high = cfg.register_range(cfg.register_kind(address)[0])
                    with m.Case(address):
                        data = self.reg_data.as_signed() if low < 0 else self.reg_data
                        with m.If((data >= low) & (data <= high)):
                            m.d.sync += self.reg_status.eq(Status.OK)
                            name, joint = cfg.register_kind(address)
                            if address in storage:
                                m.d.sync += storage[address].eq(data)
                            elif name in gains:
                                m.d.comb += [gains[name][1].en.eq(1), gains[name][1].addr.eq(joint)]
                            else:
                                m.d.comb += [traj.limit_write.eq(1), traj.limit_joint.eq(joint),
                                             traj.limit_field.eq(LIMIT_REGISTERS.index(name))]
                        with m.Else():
                            m.d.sync += [self.reg_error.eq(1), self.reg_status.eq(Status.OUT_OF_RANGE)]
                with m.Default():
                    m.d.sync += [self.reg_error.eq(1), self.reg_status.eq(Status.BAD_ADDRESS)]
        # the read-back: a flip-flop register's code registered, or a RAM's read port (its row
        # addressed now, its data the next clock), chosen by the registered ``read_from``
        read_from = Signal(range(len(gains) + 2))       # 0 read_reaction, 1.. a gain, last a limit
        read_reaction = Signal(32)
        m.d.sync += [read_from.eq(0), read_reaction.eq(0)]
        m.d.comb += traj.limit_read_joint.eq(0)
        with m.Switch(self.reg_read_address):
            for address in range(cfg.register_count):
                name, joint = cfg.register_kind(address)
                with m.Case(address):
                    if address in storage:
                        m.d.sync += read_reaction.eq(storage[address])
                    elif name in gains:
                        m.d.comb += gains[name][2].addr.eq(joint)
                        m.d.sync += read_from.eq(1 + _GAIN_REGISTERS.index(name))
                    else:
                        m.d.comb += [traj.limit_read_joint.eq(joint),
                                     traj.limit_read_field.eq(LIMIT_REGISTERS.index(name))]
                        m.d.sync += read_from.eq(len(gains) + 1)
        with m.Switch(read_from):
            with m.Case(0):
                m.d.comb += self.reg_read_data.eq(read_reaction)
            for index, name in enumerate(_GAIN_REGISTERS):
                with m.Case(1 + index):
                    m.d.comb += self.reg_read_data.eq(gains[name][2].data)
            with m.Default():
                m.d.comb += self.reg_read_data.eq(traj.limit_read_value)

        # ---------------------------------------------------------------- reactions
        prev_contact = Signal(n)
        prev_collision = Signal(n)
        prev_fault = Signal()
        resume = Signal()
        with m.If(self.reaction_reset):
            m.d.sync += resume.eq(1)
        rose_contact = (self.contact & ~prev_contact).any()
        rose_collision = (self.collision & ~prev_collision).any()
        rose_fault = self.fault & ~prev_fault
        enter = Signal()
        enter_code = Signal(3)
        enter_level = Signal(2)
        with m.If(rose_fault & (fault_reaction != REACTION_NONE) & (self.reaction_level != LEVEL_FAULT)):
            m.d.comb += [enter.eq(1), enter_code.eq(fault_reaction), enter_level.eq(LEVEL_FAULT)]
        with m.Elif(rose_collision & (collision_reaction != REACTION_NONE) & (self.reaction_level < LEVEL_COLLISION)):
            m.d.comb += [enter.eq(1), enter_code.eq(collision_reaction), enter_level.eq(LEVEL_COLLISION)]
        with m.Elif(rose_contact & (contact_reaction != REACTION_NONE) & (self.reaction_level == 0)):
            m.d.comb += [enter.eq(1), enter_code.eq(contact_reaction), enter_level.eq(LEVEL_CONTACT)]
        m.d.comb += traj.inhibit.eq(self.reaction != REACTION_NONE)
        m.d.comb += self.drive_enable.eq(~((self.reaction == REACTION_CUT_TORQUE) |
                                           (enter & (enter_code == REACTION_CUT_TORQUE))))

        # ---------------------------------------------------------------- loop datapath
        # on the trajectory's multiplier, idle then; no segment check starts while busy
        j = Signal(range(n + 1))
        m.d.comb += [gains[name][0].addr.eq(j) for name in gains]     # read in ERROR, used from KP on
        ma, mb, prod = traj.mul_a, traj.mul_b, traj.mul_product
        waiting = Signal()
        m.d.comb += traj.segment_hold.eq(self.busy)
        err = Signal(signed(41))
        derr = Signal(signed(34))
        # wide enough for any register codes, as the model's integers: |Kp·e|/2^24 < 2^47,
        # |Kd·ė|/2^20 < 2^45, |K_R·r| < 2^(W + 19)
        tau_p = Signal(signed(49))
        tau_r = Signal(signed(cfg.word_width + 21))
        tau = Signal(signed(TORQUE_NM.width))
        inv_kt = Array(Const(c, unsigned(32)) for c in cfg.inv_kt)
        i_lim = Array(Const(c, signed(CURRENT_A.width)) for c in cfg.current_limit)
        positions = Array(self.position)
        velocities = Array(self.velocity)
        gravities = Array(self.gravity)
        residuals = Array(self.residual)
        # one multiplexer over the joints' positions: the trajectory's joint while it runs (its
        # hold on an abort), then the loop's
        joint_position = Signal(POSITION_COUNTS.shape())
        in_trajectory = Signal()
        m.d.comb += [joint_position.eq(positions[Mux(in_trajectory, traj.joint, j)]),
                     traj.hold_position.eq(joint_position)]
        e_raw = Signal(signed(50))
        # joint j's setpoints from the trajectory's RAM copy: addressed in the clock before ERROR
        # (CURRENT's last clock increments j; TRAJECTORY has j = 0)
        m.d.comb += [e_raw.eq(traj.setpoint_position - (joint_position << 16)), traj.setpoint_joint.eq(j)]
        # g(q) of joint j aligned to Q.20, registered in ERROR as e and ė are: the TAU sum then
        # starts from a register, not from the joint multiplexer
        g20 = Signal(signed(len(ma) + 24))
        tmax = TORQUE_NM.max_int
        m.d.sync += [self.done.eq(0), traj.start.eq(0), traj.abort.eq(0)]

        with m.FSM():
            with m.State("IDLE"):
                with m.If(self.start):
                    m.d.sync += [prev_contact.eq(self.contact), prev_collision.eq(self.collision),
                                 prev_fault.eq(self.fault), traj.start.eq(1), j.eq(0)]
                    with m.If(enter):
                        m.d.sync += [self.reaction.eq(enter_code), self.reaction_level.eq(enter_level),
                                     traj.abort.eq(1), resume.eq(0)]
                    with m.Elif(resume):
                        m.d.sync += [self.reaction.eq(REACTION_NONE), self.reaction_level.eq(0), traj.abort.eq(1),
                                     resume.eq(self.reaction_reset)]
                    m.next = "TRAJECTORY"
            with m.State("TRAJECTORY"):
                m.d.comb += [self.busy.eq(1), in_trajectory.eq(1)]
                with m.If(traj.done):
                    m.next = "ERROR"
            with m.State("ERROR"):
                m.d.comb += self.busy.eq(1)
                with m.If(j == n):
                    m.d.sync += self.done.eq(1)
                    m.next = "IDLE"
                with m.Else():
                    m.d.sync += [err.eq(Mux(e_raw > POSITION_ERROR_LIMIT, POSITION_ERROR_LIMIT,
                                            Mux(e_raw < -POSITION_ERROR_LIMIT, -POSITION_ERROR_LIMIT, e_raw))),
                                 derr.eq(traj.setpoint_velocity - velocities[j]),
                                 g20.eq(align(gravities[j], cfg.gravity_frac, 20))]
                    m.next = "KP"
            with m.State("KP"):
                m.d.comb += [self.busy.eq(1), ma.eq(kp), mb.eq(err), traj.mul_bias.eq(round_bias(24))]
                with multiply_step(m, waiting, traj.mul_start, traj.mul_done):
                    m.d.sync += tau_p.eq(prod >> 24)
                    m.next = "KD"
            with m.State("KD"):
                m.d.comb += [self.busy.eq(1), ma.eq(kd), mb.eq(derr), traj.mul_bias.eq(round_bias(20))]
                with multiply_step(m, waiting, traj.mul_start, traj.mul_done):
                    m.d.sync += tau_p.eq(tau_p + (prod >> 20))
                    m.next = "KR"
            with m.State("KR"):
                reflex_round = 16 + cfg.residual_frac - 20
                m.d.comb += [self.busy.eq(1), ma.eq(kr), mb.eq(residuals[j]),
                             traj.mul_bias.eq(round_bias(reflex_round))]
                with multiply_step(m, waiting, traj.mul_start, traj.mul_done):
                    m.d.sync += tau_r.eq(prod >> reflex_round)
                    m.next = "TAU"
            with m.State("TAU"):
                m.d.comb += self.busy.eq(1)
                # one adder: g(q) plus the reaction's term (tau_p, tau_r or 0)
                total = Signal(signed(max(len(g20), len(tau_p), len(tau_r)) + 1))
                term = Signal(signed(max(len(tau_p), len(tau_r))))
                with m.Switch(self.reaction):
                    with m.Case(REACTION_ZERO_G, REACTION_CUT_TORQUE):
                        m.d.comb += term.eq(0)
                    with m.Case(REACTION_REFLEX):
                        m.d.comb += term.eq(tau_r)
                    with m.Default():
                        m.d.comb += term.eq(tau_p)
                m.d.comb += total.eq(Mux(self.reaction == REACTION_CUT_TORQUE, 0, g20 + term))
                m.d.sync += tau.eq(Mux(total > tmax, tmax, Mux(total < -tmax, -tmax, total)))
                m.next = "CURRENT"
            with m.State("CURRENT"):
                m.d.comb += [self.busy.eq(1), ma.eq(tau), mb.eq(inv_kt[j]), traj.mul_bias.eq(round_bias(37)),
                             traj.setpoint_joint.eq(j + 1)]
                with multiply_step(m, waiting, traj.mul_start, traj.mul_done):
                    amps = Signal(signed(len(ma) + 4))
                    limit = Signal(signed(CURRENT_A.width))
                    m.d.comb += [amps.eq(prod >> 37), limit.eq(i_lim[j])]
                    clamped = Mux(amps > limit, limit, Mux(amps < -limit, -limit, amps))   # one clamp for all joints
                    for jj in range(n):
                        with m.If(j == jj):
                            m.d.sync += self.current_command[jj].eq(clamped)
                    m.d.sync += j.eq(j + 1)
                    m.next = "ERROR"
        return m
