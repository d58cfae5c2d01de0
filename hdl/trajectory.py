"""Per-joint trajectory interpolator: rest-to-rest quintic segments → position and velocity setpoints.

Owns the segment queue of every joint (one running segment, one pending; in block RAM), the
joints' limits, the refusal of a
segment that the joint cannot follow, and the setpoints each update.  It must not hold the
position loop (``hdl.joint_control``) nor talk to the CPU beyond the segment stream.
``host_tools.bitexact_control.BitExactTrajectory`` is its bit-exact model.

Segment (:data:`segment_layout`, 7 bytes: one classical CAN frame)
--------------------------------------------------------------------
=========  ========  ==========================================================================
joint      u8        joint index
target     s32       end position, encoder counts (``POSITION_COUNTS``, homed/absolute)
duration   u16       N, updates (>= 1)
=========  ========  ==========================================================================

The segment moves rest to rest from the end of the previous one (the running or pending
segment's target, or the hold position) to ``target`` along ``q(s) = q0 + Δ·(10s³ − 15s⁴ +
6s⁵)``, ``s = k/N``, k = 1..N (the update where it starts has k = 1; at k = N the setpoint is
``target`` exactly).  Peak speed ``1.875·|Δ|/T`` and peak acceleration ``(10/√3)·|Δ|/T²``
(T = N / update rate).

Refusal (``status``: a reason code, latched until the next segment; ``refused`` pulses): a
segment is checked over at most :data:`CHECK_CYCLES` clocks through the multiplier (``ready``
stays low while the check runs; ``inhibit`` is taken in its first clock) and, if refused,
changes nothing — the running motion and the queue are untouched.  In order:
:data:`REFUSE_JOINT` (no such joint), :data:`REFUSE_INHIBITED` (``inhibit`` high: a reaction is active), :data:`REFUSE_QUEUE_FULL` (a segment is pending),
:data:`REFUSE_DURATION` (N = 0), :data:`REFUSE_POSITION` (target outside the joint's limits),
:data:`REFUSE_VELOCITY` (``15·|Δ|·rate·2^8 > 8·v_max·N``, v_max in ``VELOCITY_CPS``),
:data:`REFUSE_ACCELERATION` (``|Δ|·C_A·rate² > a_max·N²·2^16``, ``C_A = ⌈(10/√3)·2^16⌉``, a_max
in counts/s²).  Integer inequalities: the same in the HDL and the model, no division.  The
products, one after the other: ``v_max·N`` (< 2^47), ``|Δ|·15·rate·2^8`` (< 2^64), ``N²`` (< 2^32),
``a_max·N²`` (< 2^63), ``|Δ|·C_A·rate²`` (in two 41-bit pieces of the constant when it needs
more than 41 bits: one product more); every operand fits the multiplier's 42 signed bits.

Arithmetic each update (per joint; ``rnd(x, f)`` = round half up of x/2^f)
----------------------------------------------------------------------------
One multiplier (42 × 42 bit signed, exact), shared with the checks and lent to the outside: the
sum of 3 × 3 limb products, one 18 × 18 product (one MULT18X18D) per clock, accumulated in a
register (the limb product registered before its accumulation); a product takes
``MULTIPLY_CYCLES`` clocks of the state that needs it.  A product that is rounded, rnd(x, f),
starts its accumulator at 2^(f−1) (:func:`round_bias`) and is then shifted: no rounding adder.
At the start of a segment: ``inv = ⌊2^32/N⌋`` (restoring divider, 33 clocks, UQ1.32) and the
speed scale ``rate = rnd(rnd(Δ·inv, 16)·update_hz, 8)`` (counts/s, Q.8; |Δ|/N is bounded by the
velocity check, so it fits 41 bits).  Then, with 32 fraction bits (UQ0.32 / Q4.32):
``s = k·inv``, ``s2 = rnd(s·s)``, ``s3 = rnd(s2·s)``, ``h = rnd((6s − 15)·s) + 10``,
``b = rnd(h·s3)`` (the blend), ``u = rnd(s·(1 − s))``, ``v = 30·rnd(u·u)`` (the blend's
derivative, 30s²(1−s)²);
``position = (q0 << 16) + rnd(Δ·b, 16)`` (:data:`SETPOINT_COUNTS`, counts Q31.16) and
``velocity = rnd(rate·v, 32)`` (``VELOCITY_CPS``, counts/s).  Outside a segment: the hold
position (the last target, or the ``hold_position`` taken at ``abort``) and velocity 0.

``abort`` (sampled with ``start``): drop the running and the pending segment and hold
``hold_position`` (counts: the position of joint ``joint``, taken when its row is loaded) from
this update on.  ``busy`` while an update runs; ``done`` pulses when the setpoints of all joints
are valid: 3 clocks per joint at rest, ``3 + 9·MULTIPLY_CYCLES`` per moving one (2 and ``2 +
9·MULTIPLY_CYCLES`` before the state was in block RAM: LOAD is the clock more), ``34 +
2·MULTIPLY_CYCLES`` more per starting segment (the division's 33 clocks, the two products of its
rate, the second JOINT), and 2 for the update (paper-2r at rest: 8 clocks, measured).
A ``start`` that comes while a segment is being checked (with its ``abort``) is kept and runs
when the check is done (at most :data:`CHECK_CYCLES` clocks later).

Storage
-------
Per joint, in block RAM (DP16KD; one row a joint, read one clock after its address): the
running segment's state (hold, q0, Δ, inv, rate, N, k: 205 bits), the pending segment (target,
N), the four limits (one memory each, written through ``limit_*`` one at a time, read by the
check at its joint and by ``limit_read_*``) and a copy of the setpoints (``setpoint_*``).  The
update walks the joints: LOAD takes joint j's row into one set of working registers, the states
above compute on them, STORE writes them back while joint j + 1's row is read.  A check reads
its joint's hold and limits, VERDICT writes its pending segment.  In flip-flops: ``moving`` and
``pending`` (``abort`` clears them at once) and the setpoints.  Before, the state of all joints
was a ring of flip-flops that the update rotated, with multiplexers over the joints for the
check: UR5, by synthesis of the block alone (``benchmarks/bench_area.py``), 3,980 LUT4 slots
then, 3,062 now (about 190 of them the limits' read-back port, which the top does not use).
RAM keeps its contents over a reset of ``sync``: until the first update after a reset stored
them, the holds read as 0 (``fresh``), so that a reset behaves as before.  A limit written
while a check runs takes effect one clock later than in flip-flops (the top never writes during
a check).

The multiplier (``MULTIPLIER_BITS`` × ``MULTIPLIER_BITS`` signed, full product) computes
``mul_a·mul_b`` → ``mul_product`` (combinational) for the outside whenever the trajectory is
neither updating nor checking a segment: ``hdl.joint_control`` runs its loop on it after the
trajectory's ``done``, with ``segment_hold`` high so that no check starts meanwhile.
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass

from amaranth.hdl import Array, Module, Mux, Signal, signed, unsigned
from amaranth.lib import data, stream, wiring
from amaranth.lib.memory import Memory
from amaranth.lib.wiring import In, Out

from jointguard.protocol.registers import (REFUSAL_NAMES, REFUSE_ACCELERATION, REFUSE_DURATION, REFUSE_INHIBITED,
                                         REFUSE_JOINT, REFUSE_NONE, REFUSE_POSITION, REFUSE_QUEUE_FULL,
                                         REFUSE_VELOCITY)
from .qformat import POSITION_COUNTS, VELOCITY_CPS, QFormat

__all__ = ["TrajectoryInterpolator", "JointLimits", "LIMIT_FIELDS", "BLOCK_RAM", "segment_layout", "SETPOINT_COUNTS",
           "ACCEL_PEAK_Q16",
           "MULTIPLIER_BITS", "MULTIPLY_CYCLES", "CHECK_CYCLES", "multiply_step", "round_bias",
           "REFUSE_NONE", "REFUSE_JOINT", "REFUSE_INHIBITED", "REFUSE_QUEUE_FULL", "REFUSE_DURATION",
           "REFUSE_POSITION", "REFUSE_VELOCITY", "REFUSE_ACCELERATION", "REFUSAL_NAMES"]

#: Position setpoint, encoder counts, Q31.16 (48 bit).
SETPOINT_COUNTS = QFormat(31, 16)
#: ⌈(10/√3)·2^16⌉: peak |s''| of the quintic blend, UQ3.16 (rounded up: the check is conservative).
ACCEL_PEAK_Q16 = math.ceil(10 / math.sqrt(3) * 65536)


#: One segment: 7 bytes (module docstring).
segment_layout = data.StructLayout({"joint": unsigned(8), "target": signed(32), "duration": unsigned(16)})

_FRAC = 32
_ONE = 1 << _FRAC
#: Operand width (signed) of the one multiplier.
MULTIPLIER_BITS = 42
#: Limbs of an operand in the multiplier: 17-bit unsigned ones and a signed top one.
_LIMB_BITS = 17
_LIMBS = -(-(MULTIPLIER_BITS - 1) // _LIMB_BITS)
#: Clocks an FSM state that multiplies lasts (:func:`multiply_step`): the start, one limb
#: product per clock, the last product's accumulation, the product's use.
MULTIPLY_CYCLES = _LIMBS ** 2 + 3
#: Clocks from a segment's ``valid`` to its transfer (``ready``), at most: the check.
CHECK_CYCLES = 3 + 6 * MULTIPLY_CYCLES
#: The :class:`JointLimits` fields in the order of ``limit_field`` (the limits' write port).
LIMIT_FIELDS = ("acceleration_max", "position_min", "position_max", "velocity_max")

#: A joint's row of the update's state (module docstring, "Storage").
_STATE_LAYOUT = data.StructLayout({"hold": signed(32), "start": signed(32), "delta": signed(34),
                                   "inv": unsigned(33), "rate": signed(MULTIPLIER_BITS), "length": unsigned(16),
                                   "k": unsigned(16)})
#: A joint's pending segment (its ``queued`` bit is a flip-flop).
_QUEUE_LAYOUT = data.StructLayout({"target": signed(32), "length": unsigned(16)})
#: Yosys's memory_libmap: DP16KD, not LUT RAM (which takes logic slots) nor flip-flops.
BLOCK_RAM = {"ram_style": "block"}


@dataclass(frozen=True)
class JointLimits:
    """Limits one joint's segments are checked against (integers, as the hardware holds them).

    position_min, position_max : counts; velocity_max : ``VELOCITY_CPS`` code (counts/s · 2^8);
    acceleration_max : counts/s² (integer).
    """

    position_min: int
    position_max: int
    velocity_max: int
    acceleration_max: int

    @classmethod
    def from_robot(cls, robot, acceleration_limit_rad_s2=20.0) -> tuple["JointLimits", ...]:
        accel = [float(a) for a in (acceleration_limit_rad_s2 if hasattr(acceleration_limit_rad_s2, "__len__")
                                    else [acceleration_limit_rad_s2] * robot.n_dof)]
        out = []
        for joint, a in zip(robot.joints, accel):
            to_counts = joint.counts_per_joint_rev / (2 * math.pi)
            lo, hi = joint.position_limits
            out.append(cls(math.ceil(lo * to_counts), math.floor(hi * to_counts),
                           min(VELOCITY_CPS.to_int(joint.velocity_limit * to_counts, saturate=True),
                               VELOCITY_CPS.max_int),
                           min(int(a * to_counts), (1 << 31) - 1)))
        return tuple(out)


def round_bias(f: int) -> int:
    """What the multiplier adds to a product that is rounded half up by ``f`` bits: ``(x +
    2^(f−1)) >> f`` is round half up of x / 2^f, so the rounding costs no adder (0 for f = 0)."""
    return 0 if f == 0 else 1 << (f - 1)



def _sequential_multiplier(m, a, b, bias, start, done):
    """The product of the signed ``a`` and ``b`` (``MULTIPLIER_BITS`` each, taken at ``start``)
    plus ``bias`` (taken at ``start``: the accumulator's initial value, so that a rounding
    product needs no adder of its own) as a register of 2·MULTIPLIER_BITS bits, exact: the
    sum of ``bias`` and the _LIMBS² limb products (one
    18 × 18 bit product per clock, registered, then shifted and accumulated in the next clock:
    the limb select and the MULT18X18D in one clock, the wide sum in the other); ``done`` pulses
    when it is final (``_LIMBS² + 2`` clocks after ``start``) and it holds until the next
    ``start``."""
    a_r, b_r = Signal.like(a), Signal.like(b)
    acc = Signal(signed(2 * MULTIPLIER_BITS))
    ia, kb = Signal(range(_LIMBS)), Signal(range(_LIMBS))
    running = Signal()

    def limbs(x):
        return [x[_LIMB_BITS * i:_LIMB_BITS * (i + 1)] for i in range(_LIMBS - 1)] + \
               [x[_LIMB_BITS * (_LIMBS - 1):].as_signed()]

    la, lb = Signal(signed(_LIMB_BITS + 1)), Signal(signed(_LIMB_BITS + 1))
    m.d.comb += [la.eq(Array(limbs(a_r))[ia]), lb.eq(Array(limbs(b_r))[kb])]
    partial = Signal(signed(2 * _LIMB_BITS + 2))        # the limb product of the previous clock
    weight = Signal(range(2 * _LIMBS - 1))             # its ia + kb
    partial_valid = Signal()
    partial_last = Signal()
    m.d.sync += [partial.eq(la * lb), weight.eq(ia + kb), partial_valid.eq(running),
                 partial_last.eq(running & (ia == _LIMBS - 1) & (kb == _LIMBS - 1))]
    shifted = Signal(signed(2 * MULTIPLIER_BITS))
    with m.Switch(weight):
        for w in range(2 * _LIMBS - 1):
            with m.Case(w):
                m.d.comb += shifted.eq(partial << (_LIMB_BITS * w))
    m.d.sync += done.eq(0)
    with m.If(start):
        m.d.sync += [a_r.eq(a), b_r.eq(b), acc.eq(bias), ia.eq(0), kb.eq(0), running.eq(1), partial_valid.eq(0),
                     partial_last.eq(0)]
    with m.Else():
        with m.If(partial_valid):
            m.d.sync += acc.eq(acc + shifted)
            with m.If(partial_last):
                m.d.sync += done.eq(1)
        with m.If(running):
            with m.If(kb == _LIMBS - 1):
                m.d.sync += [kb.eq(0), ia.eq(ia + 1)]
                with m.If(ia == _LIMBS - 1):
                    m.d.sync += running.eq(0)
            with m.Else():
                m.d.sync += kb.eq(kb + 1)
    return acc


@contextmanager
def multiply_step(m, waiting, start, done):
    """Inside an FSM state whose operands are driven: start the multiplier on entry, then run
    the body (the product's use and ``m.next``) in the clock its ``done`` pulses."""
    with m.If(~waiting):
        m.d.comb += start.eq(1)
        m.d.sync += waiting.eq(1)
    with m.Elif(done):
        m.d.sync += waiting.eq(0)
        yield


class TrajectoryInterpolator(wiring.Component):
    """Quintic segment interpolator for ``n`` joints (module docstring).

    Parameters
    ----------
    limits : sequence of :class:`JointLimits`, one per joint.
    update_hz : the update rate (integer Hz): converts counts/update to counts/s.

    Interface attributes
    --------------------
    segment : In(stream.Signature(segment_layout))
        Segment writes; checked while ``valid`` is held (no update running, ``segment_hold``
        low), then ``ready`` for one clock: the transfer, in which it is queued (or refused).
    segment_hold : In(1)
        Start no segment check (the outside is using the multiplier).
    status : Out(3), refused : Out(1), accepted : Out(1)
        Reason code of the last segment (``REFUSE_*``); one-clock pulses.
    inhibit : In(1)
        Refuse every segment (:data:`REFUSE_INHIBITED`): a reaction is active.
    limit_write : In(1), limit_joint : In(range(n)), limit_field : In(range(4)), limit_value : In(32)
        Write limit ``LIMIT_FIELDS[limit_field]`` of ``limit_joint`` (counts, signed, for the
        positions; VELOCITY_CPS code; counts/s²): the limits segments are checked against, in
        block RAM, initially ``limits`` (``hdl.joint_control`` writes them from its register port).
    limit_read_joint : In(range(n)), limit_read_field : In(range(4)); limit_read_value : Out(32)
        A limit's read-back, valid the clock after its address.
    start : In(1), abort : In(1), hold_position : In(POSITION_COUNTS); joint : Out(range(n + 1))
        Compute this update's setpoints; with ``abort`` first drop all segments and hold the
        measured position: ``hold_position`` carries that of joint ``joint`` (the joint the update
        is at; one multiplexer over the joints, outside, shared with the position loop's).
    position : Out(SETPOINT_COUNTS).array(n), velocity : Out(VELOCITY_CPS).array(n)
        Setpoints (counts Q31.16, counts/s); valid at ``done``.
    setpoint_joint : In(range(n)); setpoint_position : Out(SETPOINT_COUNTS), setpoint_velocity : Out(VELOCITY_CPS)
        Joint ``setpoint_joint``'s setpoints from their block-RAM copy (written with
        ``position``/``velocity``), the clock after its address: for a reader that walks the
        joints (``hdl.joint_control``) without a multiplexer over them.
    moving : Out(n), pending : Out(n)
        Joint j runs a segment / has one queued (after the last update; while an update runs
        joint j's change as it is computed, as its setpoints do).
    mul_a, mul_b : In(signed(MULTIPLIER_BITS)); mul_bias : In(unsigned(2·MULTIPLIER_BITS - 1));
    mul_start : In(1); mul_product : Out(signed(2·MULTIPLIER_BITS)); mul_done : Out(1)
        The multiplier, for the outside while the trajectory is idle (module docstring):
        operands and bias taken at ``mul_start``, ``mul_product = mul_a·mul_b + mul_bias``
        valid from the ``mul_done`` pulse (11 clocks later) until the next start
        (:func:`multiply_step`); with ``mul_bias = round_bias(f)``, ``mul_product >> f`` is
        rnd(mul_a·mul_b, f).
    busy : Out(1), done : Out(1)
    """

    def __init__(self, limits, update_hz: int):
        limits = tuple(limits)
        if not limits:
            raise ValueError("limits: expected one JointLimits per joint, got none")
        if int(update_hz) != update_hz or not 1 <= update_hz < 1 << 20:
            raise ValueError(f"update_hz = {update_hz!r}; expected an integer in [1, 2^20)")
        for j, lim in enumerate(limits):
            if not (POSITION_COUNTS.min_int <= lim.position_min <= lim.position_max <= POSITION_COUNTS.max_int):
                raise ValueError(f"joint {j}: position limits [{lim.position_min}, {lim.position_max}] counts "
                                 f"outside {POSITION_COUNTS} or empty")
            if not 0 < lim.velocity_max <= VELOCITY_CPS.max_int or not 0 < lim.acceleration_max < 1 << 31:
                raise ValueError(f"joint {j}: velocity_max {lim.velocity_max} (VELOCITY_CPS code, 1..2^31) or "
                                 f"acceleration_max {lim.acceleration_max} counts/s² (1..2^31) out of range")
        self.limits = limits
        self.update_hz = int(update_hz)
        self.n = n = len(limits)
        super().__init__({
            "segment": In(stream.Signature(segment_layout)),
            "segment_hold": In(1),
            "status": Out(3),
            "refused": Out(1),
            "accepted": Out(1),
            "inhibit": In(1),
            "limit_write": In(1),
            "limit_joint": In(range(max(n, 2))),
            "limit_field": In(range(len(LIMIT_FIELDS))),
            "limit_value": In(32),
            "limit_read_joint": In(range(max(n, 2))),
            "limit_read_field": In(range(len(LIMIT_FIELDS))),
            "limit_read_value": Out(32),
            "start": In(1),
            "abort": In(1),
            "hold_position": In(POSITION_COUNTS.shape()),
            "joint": Out(range(n + 1)),
            "position": Out(SETPOINT_COUNTS.shape()).array(n),
            "velocity": Out(VELOCITY_CPS.shape()).array(n),
            "setpoint_joint": In(range(max(n, 2))),
            "setpoint_position": Out(SETPOINT_COUNTS.shape()),
            "setpoint_velocity": Out(VELOCITY_CPS.shape()),
            "moving": Out(n),
            "pending": Out(n),
            "busy": Out(1),
            "done": Out(1),
            "mul_a": In(signed(MULTIPLIER_BITS)),
            "mul_b": In(signed(MULTIPLIER_BITS)),
            "mul_product": Out(signed(2 * MULTIPLIER_BITS)),
            "mul_bias": In(unsigned(2 * MULTIPLIER_BITS - 1)),
            "mul_start": In(1),
            "mul_done": Out(1),
        })

    def elaborate(self, platform):
        m = Module()
        n, f_hz = self.n, self.update_hz

        # Per-joint state in block RAM (module docstring, "Storage"): the update loads joint j's
        # row into the working registers (LOAD), computes on them and writes them back (STORE);
        # a check reads its joint's hold and limits.  The read address is ``j`` unless a state
        # below sets it: the row a state uses is addressed in the clock before it.
        m.submodules.state = state = Memory(shape=_STATE_LAYOUT, depth=n, init=[], attrs=BLOCK_RAM)
        m.submodules.queue = queue = Memory(shape=_QUEUE_LAYOUT, depth=n, init=[], attrs=BLOCK_RAM)
        state_read, state_write = state.read_port(), state.write_port()
        queue_read, queue_write = queue.read_port(), queue.write_port()
        limit_ports = {}
        limit_back = []
        for index, field in enumerate(LIMIT_FIELDS):
            limit_shape = signed(32) if field.startswith("position") else unsigned(32)
            memory = Memory(shape=limit_shape, depth=n, init=[getattr(limits, field) for limits in self.limits],
                            attrs=BLOCK_RAM)
            m.submodules[f"limit_{field}"] = memory
            read, write, back = memory.read_port(), memory.write_port(), memory.read_port()
            m.d.comb += [write.addr.eq(self.limit_joint), write.data.eq(self.limit_value),
                         write.en.eq(self.limit_write & (self.limit_field == index)),
                         back.addr.eq(self.limit_read_joint)]
            limit_ports[field] = read
            limit_back.append(back.data)
        lim = {field: port.data for field, port in limit_ports.items()}
        back_field = Signal.like(self.limit_read_field)
        m.d.sync += back_field.eq(self.limit_read_field)
        m.d.comb += self.limit_read_value.eq(Array(limit_back)[back_field])

        hold = Signal(signed(32))                   # end of the queue's running part / hold
        start_pos = Signal(signed(32))
        delta = Signal(signed(34))
        inv = Signal(unsigned(33))
        rate = Signal(signed(MULTIPLIER_BITS))
        length = Signal(unsigned(16))
        k = Signal(unsigned(16))
        active = Signal(n)                          # flip-flops: ``abort`` clears them at once
        queued = Signal(n)
        fresh = Signal(init=1)                      # since the reset no update stored the holds: they are 0
        aborting = Signal()                         # this update takes ``hold_position`` as hold
        m.d.comb += [self.moving.eq(active), self.pending.eq(queued)]
        stored = {"hold": hold, "start": start_pos, "delta": delta, "inv": inv, "rate": rate, "length": length, "k": k}
        m.d.comb += [state_write.data[name].eq(value) for name, value in stored.items()]
        out_pos = Signal(SETPOINT_COUNTS.shape())   # joint j's setpoints, written when ``*_write``
        out_vel = Signal(VELOCITY_CPS.shape())
        pos_write = Signal()
        vel_write = Signal()

        # ---------------------------------------------------------------- segment check
        # Registered in stages, never the payload to the queue in one clock: the first clock
        # takes the segment (joint, target, duration, the joint's validity, ``inhibit``); the
        # first multiply's clocks look up the queue (origin, then |Δ|) and the limits; the
        # products give the two verdicts; REASON registers the code that VERDICT applies.
        seg = self.segment.payload
        m.d.sync += [self.refused.eq(0), self.accepted.eq(0)]
        c_joint = Signal(range(max(n, 2)))              # the segment's joint (0 if there is none)
        seg_joint = Mux(seg.joint < n, seg.joint, 0)
        c_target = Signal(signed(32))
        dur = Signal(unsigned(16))
        bad_joint = Signal()
        inhibited = Signal()
        origin = Signal(signed(32))
        d_abs = Signal(unsigned(32))                    # |target − origin| < 2^32 counts
        queue_full = Signal()
        beyond = Signal()                               # target outside the position limits
        bound = Signal(unsigned(64))                    # v_max·N, then N², then a_max·N²
        partial = Signal(unsigned(64))                  # |Δ|·(C_A >> 41), if C_A has more bits
        too_fast = Signal()
        too_sharp = Signal()
        piece = MULTIPLIER_BITS - 1
        accel_const = ACCEL_PEAK_Q16 * f_hz * f_hz
        accel_low, accel_high = accel_const & ((1 << piece) - 1), accel_const >> piece
        reason = Signal(3)
        with m.If(bad_joint):
            m.d.comb += reason.eq(REFUSE_JOINT)
        with m.Elif(inhibited):
            m.d.comb += reason.eq(REFUSE_INHIBITED)
        with m.Elif(queue_full):
            m.d.comb += reason.eq(REFUSE_QUEUE_FULL)
        with m.Elif(dur == 0):
            m.d.comb += reason.eq(REFUSE_DURATION)
        with m.Elif(beyond):
            m.d.comb += reason.eq(REFUSE_POSITION)
        with m.Elif(too_fast):
            m.d.comb += reason.eq(REFUSE_VELOCITY)
        with m.Elif(too_sharp):
            m.d.comb += reason.eq(REFUSE_ACCELERATION)
        verdict = Signal(3)

        # ---------------------------------------------------------------- update sequencer
        j = Signal(range(n + 1))
        row = Signal(range(max(n, 2)))                  # the rows read: j, the segment's joint, j + 1
        m.d.comb += self.joint.eq(j)
        m.d.comb += [row.eq(j), state_read.addr.eq(row), queue_read.addr.eq(row), state_write.addr.eq(j)]
        m.d.comb += [port.addr.eq(row) for port in limit_ports.values()]
        ma = Signal(signed(MULTIPLIER_BITS))
        mb = Signal(signed(MULTIPLIER_BITS))
        mul_start = Signal()
        mul_done = Signal()
        waiting = Signal()
        bias = Signal(signed(2 * MULTIPLIER_BITS))      # rounding of the product (round_bias)
        prod = _sequential_multiplier(m, ma, mb, bias, mul_start, mul_done)
        m.d.comb += [self.mul_product.eq(prod), self.mul_done.eq(mul_done)]
        s = Signal(signed(35))
        s2 = Signal(signed(35))
        s3 = Signal(signed(35))
        h = Signal(signed(40))
        blend = Signal(signed(36))
        u = Signal(signed(35))
        vel = Signal(signed(36))
        acc = Signal(signed(MULTIPLIER_BITS + 2))
        rem = Signal(unsigned(18))
        quo = Signal(unsigned(33))
        bit = Signal(range(34))
        m.d.sync += self.done.eq(0)
        start_pending = Signal()                        # a start (and its abort) during a check
        abort_pending = Signal()
        with m.If(self.start & ~self.busy):
            m.d.sync += [start_pending.eq(1), abort_pending.eq(abort_pending | self.abort)]

        @contextmanager
        def product(state, a, b, busy=True, round_bits=0):
            """FSM state ``state``: the product a·b (plus ``round_bias(round_bits)``: ``prod >>
            round_bits`` is then rnd(a·b, round_bits)) on the shared multiplier; the body (what
            is done with ``prod``, ``m.next``) runs in the clock it is ready."""
            with m.State(state):
                m.d.comb += [ma.eq(a), mb.eq(b), bias.eq(round_bias(round_bits))] + \
                    ([self.busy.eq(1)] if busy else [])
                with multiply_step(m, waiting, mul_start, mul_done):
                    yield

        with m.FSM():
            with m.State("IDLE"):
                m.d.comb += [ma.eq(self.mul_a), mb.eq(self.mul_b), bias.eq(self.mul_bias),
                             mul_start.eq(self.mul_start), row.eq(Mux(self.start | start_pending, 0, seg_joint))]
                with m.If(self.start | start_pending):
                    m.d.sync += [j.eq(0), start_pending.eq(0), abort_pending.eq(0)]
                    with m.If(self.abort | abort_pending):
                        m.d.sync += [active.eq(0), queued.eq(0), aborting.eq(1)]
                    m.next = "LOAD"
                with m.Elif(self.segment.valid & ~self.segment_hold):
                    m.d.sync += [c_joint.eq(seg_joint), bad_joint.eq(seg.joint >= n),
                                 c_target.eq(seg.target), dur.eq(seg.duration), inhibited.eq(self.inhibit)]
                    m.next = "CHECK_V"
            with m.State("CHECK_V"):
                # the queue and limit look-ups, registered each clock of this product (valid
                # from its second clock; the queue does not change while a check runs)
                # (the origin is the hold: a pending segment refuses the check, QUEUE_FULL)
                d_seg = Signal(signed(33))
                m.d.comb += d_seg.eq(c_target - origin)
                m.d.sync += [origin.eq(Mux(fresh, 0, state_read.data.hold)),
                             d_abs.eq(Mux(d_seg < 0, -d_seg, d_seg)), queue_full.eq(queued.bit_select(c_joint, 1)),
                             beyond.eq((c_target < lim["position_min"]) | (c_target > lim["position_max"]))]
                m.d.comb += [ma.eq(lim["velocity_max"]), mb.eq(dur)]
                with multiply_step(m, waiting, mul_start, mul_done):
                    m.d.sync += bound.eq(prod)
                    m.next = "CHECK_VD"
            with product("CHECK_VD", d_abs, 15 * f_hz * 256, busy=False):
                m.d.sync += too_fast.eq(prod[:65] > (bound << 3))
                m.next = "CHECK_NN"
            with product("CHECK_NN", dur, dur, busy=False):
                m.d.sync += bound.eq(prod)
                m.next = "CHECK_A"
            with product("CHECK_A", lim["acceleration_max"], bound[:32], busy=False):
                m.d.sync += bound.eq(prod)
                m.next = "CHECK_AH" if accel_high else "CHECK_AD"
            if accel_high:
                with product("CHECK_AH", d_abs, accel_high, busy=False):
                    m.d.sync += partial.eq(prod)
                    m.next = "CHECK_AD"
            with product("CHECK_AD", d_abs, accel_low, busy=False):
                lhs = (partial << piece) + prod[:32 + piece] if accel_high else prod[:32 + piece]
                m.d.sync += too_sharp.eq(lhs > (bound << 16))
                m.next = "REASON"
            with m.State("REASON"):
                m.d.sync += verdict.eq(reason)
                m.next = "VERDICT"
            with m.State("VERDICT"):
                m.d.comb += self.segment.ready.eq(1)
                with m.If(self.segment.valid):
                    m.d.sync += self.status.eq(verdict)
                    with m.If(verdict == REFUSE_NONE):
                        m.d.sync += [self.accepted.eq(1), queued.bit_select(c_joint, 1).eq(1)]
                        m.d.comb += [queue_write.addr.eq(c_joint), queue_write.en.eq(1),
                                     queue_write.data.target.eq(c_target), queue_write.data.length.eq(dur)]
                    with m.Else():
                        m.d.sync += self.refused.eq(1)
                m.next = "IDLE"
            with m.State("LOAD"):                               # joint j's row: read since the last clock
                m.d.comb += self.busy.eq(1)
                with m.If(j == n):
                    m.d.sync += [self.done.eq(1), fresh.eq(0), aborting.eq(0)]
                    m.next = "IDLE"
                with m.Else():
                    row_data = state_read.data
                    m.d.sync += [hold.eq(Mux(aborting, self.hold_position, Mux(fresh, 0, row_data.hold))),
                                 start_pos.eq(row_data.start), delta.eq(row_data.delta), inv.eq(row_data.inv),
                                 rate.eq(row_data.rate), length.eq(row_data.length), k.eq(row_data.k)]
                    m.next = "JOINT"
            with m.State("JOINT"):
                m.d.comb += self.busy.eq(1)
                is_active, is_queued = active.bit_select(j, 1), queued.bit_select(j, 1)
                pending = queue_read.data
                with m.If(~is_active & is_queued):              # the pending segment starts
                    m.d.sync += [start_pos.eq(hold), delta.eq(pending.target - hold),
                                 hold.eq(pending.target), length.eq(pending.length), k.eq(0),
                                 is_active.eq(1), is_queued.eq(0),
                                 rem.eq(0), quo.eq(0), bit.eq(33)]
                    m.next = "DIVIDE"
                with m.Elif(is_active & (k + 1 >= length)):     # last update: the target exactly
                    m.d.sync += [is_active.eq(0), k.eq(length)]
                    m.d.comb += [pos_write.eq(1), vel_write.eq(1), out_pos.eq(hold << 16), out_vel.eq(0)]
                    m.next = "STORE"
                with m.Elif(is_active):
                    m.d.sync += k.eq(k + 1)
                    m.next = "S"
                with m.Else():
                    m.d.comb += [pos_write.eq(1), vel_write.eq(1), out_pos.eq(hold << 16), out_vel.eq(0)]
                    m.next = "STORE"
            with m.State("DIVIDE"):                             # inv = floor(2^32 / N), one bit per clock
                m.d.comb += self.busy.eq(1)
                trial = Signal(unsigned(19))
                numerator_bit = Signal()
                m.d.comb += [numerator_bit.eq(bit == 33), trial.eq((rem << 1) | numerator_bit)]
                with m.If(trial >= length):
                    m.d.sync += [rem.eq(trial - length), quo.eq((quo << 1) | 1)]
                with m.Else():
                    m.d.sync += [rem.eq(trial), quo.eq(quo << 1)]
                m.d.sync += bit.eq(bit - 1)
                with m.If(bit == 1):
                    m.next = "RATE"
            with product("RATE", delta, quo, round_bits=16):
                m.d.sync += [inv.eq(quo), acc.eq(prod >> 16)]
                m.next = "RATE_HZ"
            with product("RATE_HZ", acc, f_hz, round_bits=8):
                m.d.sync += rate.eq(prod >> 8)
                m.next = "JOINT"                                # now active: evaluates k = 1
            with product("S", k, inv):
                m.d.sync += s.eq(prod)
                m.next = "S2"
            with product("S2", s, s, round_bits=_FRAC):
                m.d.sync += s2.eq(prod >> _FRAC)
                m.next = "S3"
            with product("S3", s2, s, round_bits=_FRAC):
                m.d.sync += s3.eq(prod >> _FRAC)
                m.next = "H"
            with product("H", (s << 2) + (s << 1) - 15 * _ONE, s, round_bits=_FRAC):
                m.d.sync += h.eq((prod >> _FRAC) + 10 * _ONE)
                m.next = "B"
            with product("B", h, s3, round_bits=_FRAC):
                m.d.sync += blend.eq(prod >> _FRAC)
                m.next = "U"
            with product("U", s, _ONE - s, round_bits=_FRAC):
                m.d.sync += u.eq(prod >> _FRAC)
                m.next = "U2"
            with product("U2", u, u, round_bits=_FRAC):
                sq = Signal(signed(36))
                m.d.comb += sq.eq(prod >> _FRAC)
                m.d.sync += vel.eq((sq << 5) - (sq << 1))
                m.next = "POSITION"
            with product("POSITION", delta, blend, round_bits=16):
                m.d.comb += [pos_write.eq(1), out_pos.eq((start_pos << 16) + (prod >> 16))]
                m.next = "VELOCITY"
            with product("VELOCITY", rate, vel, round_bits=_FRAC):
                m.d.comb += [vel_write.eq(1), out_vel.eq(prod >> _FRAC)]
                m.next = "STORE"
            with m.State("STORE"):                              # joint j's row back; joint j + 1's read
                m.d.comb += [self.busy.eq(1), state_write.en.eq(1), row.eq(j + 1)]
                m.d.sync += j.eq(j + 1)
                m.next = "LOAD"
        for name, value, write_en, port in (("position", out_pos, pos_write, self.setpoint_position),
                                            ("velocity", out_vel, vel_write, self.setpoint_velocity)):
            memory = Memory(shape=value.shape(), depth=n, init=[], attrs=BLOCK_RAM)
            m.submodules[f"setpoint_{name}"] = memory
            read, write = memory.read_port(), memory.write_port()
            m.d.comb += [write.addr.eq(j), write.data.eq(value), write.en.eq(write_en),
                         read.addr.eq(self.setpoint_joint), port.eq(read.data)]
        for jj in range(n):
            with m.If(j == jj):
                with m.If(pos_write):
                    m.d.sync += self.position[jj].eq(out_pos)
                with m.If(vel_write):
                    m.d.sync += self.velocity[jj].eq(out_vel)
        return m
