"""Incremental quadrature encoder decoding for one joint: position, index and M/T velocity.

Owns the input synchronizers, the glitch filter, 4x decoding, the signed position counter, the
illegal-transition counter, index handling, and the velocity estimate with its quantization
bound; also the width rule of the position counter (:func:`position_width_for`).  It does not
decide when positions are captured (``hdl/frontend.py`` drives ``capture`` at the ADC sampling
instant) and knows nothing about joint units: positions are motor-side 4x counts, velocities
counts/s (:data:`VELOCITY_CPS`); rad = counts * 2*pi / counts_per_joint_rev.

Pipeline (as LinuxCNC hostmot2 ``qcountersf``)
---------------------------------------------
1. A, B and Z each pass a 2-FF synchronizer.
2. Glitch filter per input: a counter saturating at ``filter_length`` L counts up while the
   input is 1 and down while it is 0; the filtered output becomes 1 when the counter reaches L
   and 0 when it reaches 0.  A pulse shorter than L clocks (from a settled counter) is removed;
   a level that lasts L clocks or more passes, delayed by exactly L clocks, so the spacing of
   clean edges is preserved.  ``filter_length`` is a run-time input (0 acts as 1).
3. 4x decoding of the filtered (A, B): state ``s = 2*B + (A xor B)`` steps 0, 1, 2, 3 for
   forward motion (A leads B); +1 or -1 per step.  A and B changing in the same filtered sample
   (a jump of 2) is an *illegal transition*: the position is left unchanged and
   ``illegal_count`` (saturating) counts it.
4. Latency: a pin change reaches ``position`` after ``filter_length + 3`` clocks
   (:meth:`QuadratureDecoder.latency_cycles`).  For ``max_filter_length + 4`` clocks after reset
   the decoder adopts the encoder's state without counting.

Maximum edge rate: every level of A and of B must last at least L clocks (including the short
level between the two edges of a reversal), and A and B must not change in the same clock, so
the decoder follows up to ``clock_hz / L`` counts/s at any pattern of reversals.

Index
-----
``index_mode`` (:class:`IndexMode`): ``OFF`` ignores Z; ``LATCH`` copies the position into
``index_position`` at every rising edge of the filtered Z and sets ``index_seen``; ``ZERO`` does
the same but, at the first index after ``index_arm`` (or reset), also zeroes the counter (the
latched value is then the count that was removed).  ``index_arm`` clears ``index_seen``.  The
encoder model puts Z in the quadrature state of counts ``0 mod 4*lines``, so the count at the
rising edge of Z is the same in both directions.

Velocity: M/T method and its quantization bound
-----------------------------------------------
A free-running clock counter time-stamps the count changes.  At each ``capture`` strobe the
decoder measures over the interval from the *reference edge* (the last count change before the
previous capture) to the last count change before this capture: ``dn`` counts in ``dt`` clocks,
and ``velocity = trunc(dn * clock_hz * 2**8 / dt)`` in :data:`VELOCITY_CPS` (Q23.8 counts/s),
saturated.  Consecutive intervals join end to end, so no count is lost or used twice.
If no count changed since the previous capture, the speed is at most one count per time since
the reference edge: ``velocity`` keeps its sign and becomes ``min(|previous|, clock_hz * 2**8 /
elapsed)`` (``elapsed``: clocks from the reference edge to the capture).  Once a capture finds
more than ``velocity_timeout_cycles`` since the reference edge (and after reset) the reference
is stale and ``velocity`` is 0; the first capture with count changes after that measures from
the first to the last change since the previous capture (0 if only one).  Captures must come at
least every ``capture_period_cycles`` (time stamps are compared modulo ``2**stamp_bits``, more
than ``velocity_timeout_cycles + 2 * capture_period_cycles``).  The result appears
:attr:`QuadratureDecoder.velocity_latency_cycles` clocks after ``capture`` (a shift-add
multiplier and a restoring divider, one bit per clock, after two set-up stages: the capture
registers the differences and the timeout test, the next clock selects and scales them), with a
``velocity_valid`` strobe.

Bound: both edge time stamps are quantized to the clock in the same way (the synchronizer and
filter delay is constant and cancels), so the measured ``dt`` differs from the true interval by
less than one clock, and the truncation of the division loses less than one LSB.  For a motion
whose mean velocity over the interval is ``v`` (counts/s), with ``dt`` the measured interval in
clocks (``dt >= 2``)::

    |velocity - v| <= |v| / (dt - 1) + 2**-8 counts/s          (velocity_error_bound)

With at least one count per update period, ``dt`` is about ``clock_hz / update_hz``: at 50 MHz
and 1 kHz the relative error is below 2e-5.  Under acceleration ``v`` is the mean over the
interval (at most one update period plus one count interval long), which lags the instantaneous
velocity by about half of it.
"""

from __future__ import annotations

import math

from amaranth.hdl import Cat, Module, Mux, Signal, signed
from amaranth.lib import enum, wiring
from amaranth.lib.cdc import FFSynchronizer
from amaranth.lib.wiring import In, Out

from jointguard.hdl.qformat import VELOCITY_CPS

__all__ = ["EncoderSignature", "IndexMode", "QuadratureDecoder", "position_width_for",
           "mt_velocity", "velocity_error_bound", "ILLEGAL_COUNT_BITS"]

#: Width of the saturating illegal-transition counter.
ILLEGAL_COUNT_BITS = 16


class IndexMode(enum.Enum, shape=2):
    """What the decoder does at the index pulse (register value in brackets)."""
    OFF = 0     #: ignore Z
    LATCH = 1   #: latch the position at every index, set ``index_seen``
    ZERO = 2    #: zero the counter at the first index after arming; latch at every index


#: The encoder's pins, seen from the encoder (the decoder takes ``In(EncoderSignature)``).
EncoderSignature = wiring.Signature({"a": Out(1), "b": Out(1), "z": Out(1)})


def position_width_for(joint) -> int:
    """Bits of the signed position counter for a ``jointguard.sim.robot.Joint``.

    The counter must hold +-(the whole joint range in counts), because the zero (set by the
    index) may lie anywhere in the range: ``span = ceil((upper - lower) / (2*pi) *
    counts_per_joint_rev)`` (``counts_per_joint_rev`` = 4 * lines_per_rev * gear_ratio), width =
    ``span.bit_length() + 1``.  Prismatic joints use ``counts_per_joint_rev`` per metre.
    """
    lower, upper = joint.position_limits
    scale = 2 * math.pi if joint.kind == "revolute" else 1.0
    span = math.ceil((upper - lower) / scale * joint.counts_per_joint_rev)
    return span.bit_length() + 1


def mt_velocity(dn: int, dt_cycles: int, clock_hz: int) -> int:
    """Bit-exact twin of the velocity arithmetic: ``dn`` counts in ``dt_cycles`` clocks as a
    :data:`VELOCITY_CPS` integer, ``sign(dn) * min(trunc(|dn| * clock_hz * 2**8 / dt), max)``
    (saturated; 0 counts gives 0)."""
    if dn == 0:
        return 0
    if dt_cycles <= 0:
        magnitude = VELOCITY_CPS.max_int
    else:
        magnitude = min(abs(dn) * (int(clock_hz) << VELOCITY_CPS.frac_bits) // dt_cycles, VELOCITY_CPS.max_int)
    return magnitude if dn > 0 else -magnitude


def velocity_error_bound(velocity_cps: float, dt_cycles: int) -> float:
    """The documented bound (counts/s) on |estimate - mean velocity| for a measured interval."""
    if dt_cycles < 2:
        return math.inf
    return abs(velocity_cps) / (dt_cycles - 1) + VELOCITY_CPS.lsb


def _bits(value: int) -> int:
    return max(1, int(value).bit_length())


class QuadratureDecoder(wiring.Component):
    """One joint's quadrature decoder (see the module docstring for behaviour and bounds).

    Parameters
    ----------
    position_width : bits of the signed position counter (:func:`position_width_for`).
    clock_hz : system clock (Hz), a whole number; scales the velocity to counts/s.
    capture_period_cycles : nominal clocks between ``capture`` strobes (the update period);
        sizes the count difference of a velocity measurement (``dn`` saturates beyond it).
    velocity_timeout_cycles : clocks without a count change after which the velocity is 0.
    max_filter_length : largest ``filter_length`` (clocks), >= 1.

    Attributes
    ----------
    encoder : In(:data:`EncoderSignature`), pins A, B and Z (asynchronous).
    filter_length : In(range(max_filter_length + 1)), glitch filter length L (clocks).
    index_mode : In(:class:`IndexMode`).
    index_arm : In(1), strobe: clear ``index_seen`` (re-arms ``ZERO``).
    capture : In(1), strobe: capture the position and start a velocity measurement.
    position : Out(signed(position_width)), live position, motor-side counts (Q(w-1).0).
    captured_position : Out(signed(position_width)), position at the last ``capture``, counts.
    velocity : Out(VELOCITY_CPS), Q23.8 counts/s, updated ``velocity_latency_cycles`` after a
        capture.
    velocity_valid : Out(1), strobe: ``velocity`` has just been updated.
    illegal_count : Out(16), illegal transitions since reset (saturating).
    index_position : Out(signed(position_width)), position latched at the index, counts.
    index_seen : Out(1), an index was seen since ``index_arm`` (or reset).
    velocity_latency_cycles : int, clocks from ``capture`` to the new ``velocity`` (not a port).
    """

    @staticmethod
    def check_parameters(position_width, clock_hz, capture_period_cycles, velocity_timeout_cycles,
                         max_filter_length):
        for name, value, low in (("position_width", position_width, 2), ("clock_hz", clock_hz, 1),
                                 ("capture_period_cycles", capture_period_cycles, 2),
                                 ("velocity_timeout_cycles", velocity_timeout_cycles, 2),
                                 ("max_filter_length", max_filter_length, 1)):
            if not (isinstance(value, (int, float)) and float(value) == int(value) and int(value) >= low):
                raise ValueError(f"{name} = {value!r}; expected a whole number >= {low}")
        dn_bits = _bits(int(capture_period_cycles) + 1)
        if int(position_width) < dn_bits + 2:
            raise ValueError(f"position_width = {position_width}: a capture period of {capture_period_cycles} "
                             f"clocks can move {capture_period_cycles + 1} counts; expected position_width >= "
                             f"{dn_bits + 2}")
        if int(position_width) > 64:
            raise ValueError(f"position_width = {position_width}; expected at most 64 bits")
        if int(max_filter_length) > 65535:
            raise ValueError(f"max_filter_length = {max_filter_length}; expected 1 .. 65535 clocks")

    def __init__(self, *, position_width: int, clock_hz: float, capture_period_cycles: int,
                 velocity_timeout_cycles: int, max_filter_length: int = 63):
        self.check_parameters(position_width, clock_hz, capture_period_cycles, velocity_timeout_cycles,
                              max_filter_length)
        self.position_width = int(position_width)
        self.clock_hz = int(clock_hz)
        self.capture_period_cycles = int(capture_period_cycles)
        self.velocity_timeout_cycles = int(velocity_timeout_cycles)
        self.max_filter_length = int(max_filter_length)
        #: clock_hz * 2**frac: counts per clock -> VELOCITY_CPS
        self._scale = self.clock_hz << VELOCITY_CPS.frac_bits
        self._dn_bits = _bits(self.capture_period_cycles + 1)
        self._dt_bits = _bits(max(self.velocity_timeout_cycles, self.capture_period_cycles + 1))
        self._stamp_bits = _bits(self.velocity_timeout_cycles + 2 * self.capture_period_cycles) + 1
        self._quotient_bits = VELOCITY_CPS.width - 1
        self.velocity_latency_cycles = self.velocity_latency_for(self.capture_period_cycles)
        assert self.velocity_latency_cycles == self._dn_bits + self._quotient_bits + 4
        shape = signed(self.position_width)
        super().__init__({
            "encoder": In(EncoderSignature),
            "filter_length": In(range(self.max_filter_length + 1)),
            "index_mode": In(IndexMode),
            "index_arm": In(1),
            "capture": In(1),
            "position": Out(shape),
            "captured_position": Out(shape),
            "velocity": Out(VELOCITY_CPS.shape()),
            "velocity_valid": Out(1),
            "illegal_count": Out(ILLEGAL_COUNT_BITS),
            "index_position": Out(shape),
            "index_seen": Out(1),
        })

    @staticmethod
    def velocity_latency_for(capture_period_cycles: int) -> int:
        """Clocks from ``capture`` to the new ``velocity``: one per bit of the count difference
        (shift-add multiply) and of the quotient (restoring division), plus 4 (the capture's two
        set-up stages, the division's set-up and the result)."""
        return _bits(int(capture_period_cycles) + 1) + (VELOCITY_CPS.width - 1) + 4

    @staticmethod
    def latency_cycles(filter_length: int) -> int:
        """Clocks from a pin change to the new ``position`` (filter_length 0 acts as 1)."""
        return max(1, int(filter_length)) + 3

    def elaborate(self, platform):
        m = Module()
        width = self.position_width
        limit = self.max_filter_length

        # ------------------------------------------------------------------ synchronize, filter
        def filtered(name, pin):
            synced = Signal(name=f"{name}_sync")
            m.submodules[f"{name}_ff"] = FFSynchronizer(pin, synced, stages=2)
            level = Signal(range(limit + 1), name=f"{name}_filter")
            out = Signal(name=f"{name}_filtered")
            with m.If(synced & (level < self.filter_length)):
                m.d.sync += level.eq(level + 1)
            with m.Elif(~synced & (level != 0)):
                m.d.sync += level.eq(level - 1)
            with m.If(synced & (level + 1 >= self.filter_length)):
                m.d.sync += out.eq(1)
            with m.Elif(~synced & (level <= 1)):
                m.d.sync += out.eq(0)
            return out

        a = filtered("a", self.encoder.a)
        b = filtered("b", self.encoder.b)
        z = filtered("z", self.encoder.z)
        prev_a, prev_b, prev_z = Signal(), Signal(), Signal()
        m.d.sync += [prev_a.eq(a), prev_b.eq(b), prev_z.eq(z)]

        settle = Signal(range(limit + 5), init=limit + 4)
        settled = Signal()
        m.d.comb += settled.eq(settle == 0)
        with m.If(~settled):
            m.d.sync += settle.eq(settle - 1)

        # ------------------------------------------------------------------ 4x decode
        state_new = Cat(a ^ b, b)
        state_old = Cat(prev_a ^ prev_b, prev_b)
        step = Signal(2)
        m.d.comb += step.eq(state_new - state_old)
        up = Signal()
        down = Signal()
        illegal = Signal()
        m.d.comb += [
            up.eq(settled & (step == 1)),
            down.eq(settled & (step == 3)),
            illegal.eq(settled & (step == 2)),
        ]
        count = Signal(signed(width))
        count_next = Signal(signed(width))
        delta = Signal(signed(2))               # +1, -1 or 0: one adder per counter
        m.d.comb += [delta.eq(Mux(up, 1, Mux(down, -1, 0))), count_next.eq(count + delta)]
        moved = Signal()
        m.d.comb += moved.eq(up | down)
        with m.If(illegal & (self.illegal_count != (1 << ILLEGAL_COUNT_BITS) - 1)):
            m.d.sync += self.illegal_count.eq(self.illegal_count + 1)

        # ------------------------------------------------------------------ index
        index_edge = Signal()
        zero_now = Signal()
        m.d.comb += [
            index_edge.eq(settled & z & ~prev_z & (self.index_mode != IndexMode.OFF)),
            zero_now.eq(index_edge & (self.index_mode == IndexMode.ZERO) & ~self.index_seen),
        ]
        with m.If(index_edge):
            m.d.sync += [self.index_position.eq(count_next), self.index_seen.eq(1)]
        with m.If(self.index_arm):
            m.d.sync += self.index_seen.eq(0)
        m.d.sync += count.eq(Mux(zero_now, 0, count_next))      # the index zeroes it: all counts removed
        m.d.comb += self.position.eq(count)

        # ------------------------------------------------------------------ edge time stamps
        # A free-running clock counter stamps the count changes; the stamps only change at edges,
        # so nothing but `now` toggles every clock.  Differences are taken modulo 2**stamp_bits,
        # exact while they stay below it: at most timeout + one capture period (checked below).
        timeout = self.velocity_timeout_cycles
        now = Signal(self._stamp_bits)
        m.d.sync += now.eq(now + 1)
        t_ref = Signal(self._stamp_bits)     # the reference edge
        t_last = Signal(self._stamp_bits)    # the last count change
        t_first = Signal(self._stamp_bits)   # the first count change after the last capture
        edges_seen = Signal()                # a count change since the last capture
        stale = Signal(init=1)               # no usable reference edge (none since reset/timeout)
        # counts since the reference edge / since the first change after the last capture:
        # count − ref_count and count − first_count, kept as counters (the index's zeroing
        # removes the same counts from both sides, so it does not change them)
        since_ref = Signal(signed(width))
        since_first = Signal(signed(width))
        new_first = Signal()
        m.d.comb += new_first.eq(moved & (~edges_seen | self.capture))
        with m.If(moved):
            m.d.sync += [t_last.eq(now), edges_seen.eq(1)]
        with m.Elif(self.capture):
            m.d.sync += edges_seen.eq(0)
        with m.If(new_first):
            m.d.sync += t_first.eq(now)
        m.d.sync += [since_ref.eq(Mux(self.capture & edges_seen, 0, since_ref) + delta),
                     since_first.eq(Mux(new_first, 0, since_first + delta))]

        # ------------------------------------------------------------------ velocity job
        dn_bits, dt_bits, q_bits = self._dn_bits, self._dt_bits, self._quotient_bits
        scale = self._scale
        product_bits = dn_bits + scale.bit_length()

        def modular(value, bits):
            return value[:bits]

        MEASURE, BOUND, ZERO = 0, 1, 2
        mode = Signal(2)
        negative = Signal()
        multiplier = Signal(dn_bits)
        divisor = Signal(dt_bits)
        product = Signal(product_bits)
        remainder = Signal(dt_bits + 1)
        quotient = Signal(q_bits)
        overflow = Signal()
        speed = Signal(q_bits)              # |velocity| (the BOUND mode's previous speed)
        steps = Signal(range(max(dn_bits, q_bits) + 1))
        IDLE, SETUP, MULTIPLY, DIVIDE_INIT, DIVIDE, FINISH = range(6)
        job = Signal(range(6))
        # what the capture saw, registered (the set-up is split over two clocks for timing)
        cap_edges = Signal()
        cap_stale = Signal()
        cap_timed_out = Signal()
        cap_elapsed = Signal(dt_bits)
        cap_dn_first = Signal(signed(width))
        cap_dn_ref = Signal(signed(width))
        cap_dt_first = Signal(dt_bits)
        cap_dt_ref = Signal(dt_bits)
        m.d.sync += self.velocity_valid.eq(0)
        with m.Switch(job):
            with m.Case(SETUP):
                stale_now = cap_stale | cap_timed_out
                with m.If(cap_edges):
                    dn = Mux(stale_now, cap_dn_first, cap_dn_ref)
                    dn_abs = Mux(dn < 0, -dn, dn)
                    m.d.sync += [
                        mode.eq(Mux(dn == 0, ZERO, MEASURE)),
                        negative.eq(dn < 0),
                        multiplier.eq(Mux(dn_abs > (1 << dn_bits) - 1, (1 << dn_bits) - 1, dn_abs)),
                        divisor.eq(Mux(stale_now, cap_dt_first, cap_dt_ref)),
                        stale.eq(0),
                    ]
                with m.Else():
                    m.d.sync += [mode.eq(Mux(stale_now, ZERO, BOUND)), negative.eq(0), multiplier.eq(1),
                                 divisor.eq(cap_elapsed), stale.eq(stale_now)]
                m.d.sync += job.eq(MULTIPLY)
            with m.Case(MULTIPLY):
                m.d.sync += [
                    product.eq((product << 1) + Mux(multiplier[-1], scale, 0)),
                    multiplier.eq(multiplier << 1),
                    steps.eq(steps - 1),
                ]
                with m.If(steps == 1):
                    m.d.sync += job.eq(DIVIDE_INIT)
            with m.Case(DIVIDE_INIT):
                high = product[q_bits:]
                m.d.sync += [overflow.eq(high >= divisor), remainder.eq(high), quotient.eq(0),
                             steps.eq(q_bits), job.eq(DIVIDE)]
            with m.Case(DIVIDE):
                trial = Cat(product[q_bits - 1], remainder)
                fits = trial >= divisor
                m.d.sync += [
                    remainder.eq(Mux(fits, trial - divisor, trial)),
                    quotient.eq(Cat(fits, quotient)),
                    product.eq(product << 1),
                    steps.eq(steps - 1),
                ]
                with m.If(steps == 1):
                    m.d.sync += job.eq(FINISH)
            with m.Case(FINISH):
                # one magnitude and one negation: |velocity| is kept in ``speed``, not recomputed
                magnitude = Mux(overflow, (1 << q_bits) - 1, quotient)
                bounded = Mux(magnitude < speed, magnitude, speed)
                value = Signal(q_bits)
                sign = Signal()
                with m.Switch(mode):
                    with m.Case(MEASURE):
                        m.d.comb += [value.eq(magnitude), sign.eq(negative)]
                    with m.Case(BOUND):
                        m.d.comb += [value.eq(bounded), sign.eq(self.velocity < 0)]
                m.d.sync += [self.velocity.eq(Mux(sign, -value, value)), speed.eq(value),
                             self.velocity_valid.eq(1), job.eq(IDLE)]
        # A capture (re)starts the job whatever its state: captures are a period apart, far
        # longer than the job, so this only matters for an irregular capture (one in the clock
        # right after another would also see the stale flag from before SETUP updated it).
        with m.If(self.capture):
            # evaluated only here, at the capture: the free-running `now` feeds no other logic
            elapsed = modular(now - t_ref, self._stamp_bits)
            m.d.sync += [
                cap_edges.eq(edges_seen), cap_stale.eq(stale), cap_elapsed.eq(elapsed),
                cap_timed_out.eq(elapsed > timeout),
                cap_dn_first.eq(since_first),
                cap_dn_ref.eq(since_ref),
                cap_dt_first.eq(modular(t_last - t_first, self._stamp_bits)),
                cap_dt_ref.eq(modular(t_last - t_ref, self._stamp_bits)),
                self.captured_position.eq(count), product.eq(0), steps.eq(dn_bits), job.eq(SETUP),
            ]
            with m.If(edges_seen):
                m.d.sync += t_ref.eq(t_last)
        return m
