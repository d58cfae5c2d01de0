"""Incremental quadrature encoder decoding: position, index and M/T velocity.

Owns the input synchronizers, the glitch filter, 4x decoding, the signed position counter, the
illegal-transition counter and index handling of one joint (:class:`QuadratureDecoder`), the
velocity estimate with its quantization bound, computed for several joints by one shared unit
(:class:`MtVelocityEstimator`), and the width rule of the position counter
(:func:`position_width_for`).  It does not decide when positions are captured
(``hdl/frontend.py`` drives ``capture`` at the ADC sampling instant) and knows nothing about joint units: positions are motor-side 4x counts, velocities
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
A free-running clock counter (:attr:`MtVelocityEstimator.timestamp`, shared by the decoders)
time-stamps the count changes.  At each ``capture`` strobe the velocity is measured over the
interval from the *reference edge* (the last count change before the previous capture) to the
last count change before this capture: ``dn`` counts in ``dt`` clocks, and ``velocity =
trunc(dn * clock_hz * 2**8 / dt)`` in :data:`VELOCITY_CPS` (Q23.8 counts/s), saturated
(:func:`mt_velocity`).  Consecutive intervals join end to end, so no count is lost or used twice.
If no count changed since the previous capture, the speed is at most one count per time since
the reference edge: ``velocity`` keeps its sign and becomes ``min(|previous|, clock_hz * 2**8 /
elapsed)`` (``elapsed``: clocks from the reference edge to the capture).  Once a capture finds
more than ``velocity_timeout_cycles`` since the reference edge (and after reset) the reference
is stale and ``velocity`` is 0; the first capture with count changes after that measures from
the first to the last change since the previous capture (0 if only one).  Captures must come at
least every ``capture_period_cycles`` (time stamps are compared modulo ``2**stamp_bits``, more
than ``velocity_timeout_cycles + 2 * capture_period_cycles``).

Who does what: the decoder (:class:`QuadratureDecoder`) only copies, at the capture, its edge
time stamps, its counts since the reference and since the first change, and whether a count
changed, into ``interval``.  The arithmetic is one :class:`MtVelocityEstimator` for all the
decoders of the front end (the velocity values are those of one unit per decoder, bit for bit;
only when they are ready changes).  It works through the channels one after the other, each in
``channel_cycles = 5 + ceil(dn_bits / 2) + ceil(31 / 2)`` clocks: the channel's interval
registered (an OR of per-channel copies that are held at 0 unless it is that channel's turn:
smaller than a multiplexer of the n intervals), the differences and the timeout test
registered, the choice of interval, ``|dn|`` and the divisor registered, a multiplier by the
constant ``clock_hz * 2**8`` (its odd part; the power of two enters the division as zeros) and
a restoring divider, both two bits per clock, the division's set-up, the result.  One clock
after the capture gathers channel 0's copy, so channel ``k``'s velocity changes ``2 + (k + 1) *
channel_cycles`` clocks after the capture, with its ``velocity_valid`` bit
(:meth:`MtVelocityEstimator.latency_for`).  At 50 MHz and 1 kHz (``dn_bits`` 16) that is 29
clocks per joint: 176 clocks (3.5 us) for the UR5's six joints, 60 for paper-2r's two (one unit
per decoder, one bit per clock, took 51).  The front end's ADC schedule puts the capture at
least that long before the tick (``hdl/frontend.py``).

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

from amaranth.hdl import Cat, Module, Mux, Signal, signed, unsigned
from amaranth.lib import data, enum, wiring
from amaranth.lib.cdc import FFSynchronizer
from amaranth.lib.wiring import In, Out

from jointguard.hdl.qformat import VELOCITY_CPS

__all__ = ["EncoderSignature", "IndexMode", "QuadratureDecoder", "MtVelocityEstimator", "mt_interval_layout",
           "position_width_for", "mt_velocity", "velocity_error_bound", "ILLEGAL_COUNT_BITS"]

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


def _check_whole(name, value, low):
    if not (isinstance(value, (int, float)) and float(value) == int(value) and int(value) >= low):
        raise ValueError(f"{name} = {value!r}; expected a whole number >= {low}")


def _dn_bits(capture_period_cycles: int) -> int:
    """Bits of the magnitude of a count difference: one capture period can move ``period + 1``
    counts (more saturates)."""
    return _bits(int(capture_period_cycles) + 1)


def _velocity_widths(capture_period_cycles: int, velocity_timeout_cycles: int) -> tuple[int, int, int]:
    """(dn_bits, dt_bits, stamp_bits): a count difference (:func:`_dn_bits`), an interval
    (clocks), and an edge time stamp (differences modulo ``2**stamp_bits`` stay exact up to the
    timeout plus two capture periods)."""
    period, timeout = int(capture_period_cycles), int(velocity_timeout_cycles)
    return _dn_bits(period), _bits(max(timeout, period + 1)), _bits(timeout + 2 * period) + 1


def mt_interval_layout(count_bits: int, stamp_bits: int) -> data.StructLayout:
    """What a capture saw of one joint's count changes (held until the next capture): ``edges``
    (a count changed since the previous capture), the edge time stamps ``t_ref`` (the reference
    edge), ``t_first`` and ``t_last`` (the first and last change since the previous capture),
    clocks of :attr:`MtVelocityEstimator.timestamp`, and the counts since the reference edge
    ``dn_ref`` and since the first change ``dn_first`` (signed counts)."""
    return data.StructLayout({
        "edges": 1,
        "t_ref": unsigned(stamp_bits),
        "t_first": unsigned(stamp_bits),
        "t_last": unsigned(stamp_bits),
        "dn_ref": signed(count_bits),
        "dn_first": signed(count_bits),
    })


class QuadratureDecoder(wiring.Component):
    """One joint's quadrature decoder (see the module docstring for behaviour and bounds).

    The velocity arithmetic is not here: the decoder time-stamps its count changes with the
    shared ``timestamp`` and holds what each ``capture`` saw in ``interval``;
    :class:`MtVelocityEstimator` turns the intervals of one or more decoders into velocities
    (:meth:`MtVelocityEstimator.attach` connects them).

    Parameters
    ----------
    position_width : bits of the signed position counter (:func:`position_width_for`).
    capture_period_cycles : nominal clocks between ``capture`` strobes (the update period);
        sizes the time stamps and the count differences.
    velocity_timeout_cycles : clocks without a count change after which the velocity is 0.
    max_filter_length : largest ``filter_length`` (clocks), >= 1.

    Attributes
    ----------
    encoder : In(:data:`EncoderSignature`), pins A, B and Z (asynchronous).
    filter_length : In(range(max_filter_length + 1)), glitch filter length L (clocks).
    index_mode : In(:class:`IndexMode`).
    index_arm : In(1), strobe: clear ``index_seen`` (re-arms ``ZERO``).
    capture : In(1), strobe: capture the position and the velocity interval.
    timestamp : In(stamp_bits), the free-running clock counter (:attr:`MtVelocityEstimator.timestamp`).
    position : Out(signed(position_width)), live position, motor-side counts (Q(w-1).0).
    captured_position : Out(signed(position_width)), position at the last ``capture``, counts.
    interval : Out(:func:`mt_interval_layout` (position_width, stamp_bits)), the last capture's
        interval, for the estimator.
    illegal_count : Out(16), illegal transitions since reset (saturating).
    index_position : Out(signed(position_width)), position latched at the index, counts.
    index_seen : Out(1), an index was seen since ``index_arm`` (or reset).
    stamp_bits : int, width of the time stamps (not a port).
    """

    @staticmethod
    def check_parameters(position_width, capture_period_cycles, velocity_timeout_cycles, max_filter_length):
        for name, value, low in (("position_width", position_width, 2),
                                 ("capture_period_cycles", capture_period_cycles, 2),
                                 ("velocity_timeout_cycles", velocity_timeout_cycles, 2),
                                 ("max_filter_length", max_filter_length, 1)):
            _check_whole(name, value, low)
        dn_bits = _dn_bits(capture_period_cycles)
        if int(position_width) < dn_bits + 2:
            raise ValueError(f"position_width = {position_width}: a capture period of {capture_period_cycles} "
                             f"clocks can move {capture_period_cycles + 1} counts; expected position_width >= "
                             f"{dn_bits + 2}")
        if int(position_width) > 64:
            raise ValueError(f"position_width = {position_width}; expected at most 64 bits")
        if int(max_filter_length) > 65535:
            raise ValueError(f"max_filter_length = {max_filter_length}; expected 1 .. 65535 clocks")

    def __init__(self, *, position_width: int, capture_period_cycles: int, velocity_timeout_cycles: int,
                 max_filter_length: int = 63):
        self.check_parameters(position_width, capture_period_cycles, velocity_timeout_cycles, max_filter_length)
        self.position_width = int(position_width)
        self.capture_period_cycles = int(capture_period_cycles)
        self.velocity_timeout_cycles = int(velocity_timeout_cycles)
        self.max_filter_length = int(max_filter_length)
        *_, self.stamp_bits = _velocity_widths(self.capture_period_cycles, self.velocity_timeout_cycles)
        shape = signed(self.position_width)
        super().__init__({
            "encoder": In(EncoderSignature),
            "filter_length": In(range(self.max_filter_length + 1)),
            "index_mode": In(IndexMode),
            "index_arm": In(1),
            "capture": In(1),
            "timestamp": In(self.stamp_bits),
            "position": Out(shape),
            "captured_position": Out(shape),
            "interval": Out(mt_interval_layout(self.position_width, self.stamp_bits)),
            "illegal_count": Out(ILLEGAL_COUNT_BITS),
            "index_position": Out(shape),
            "index_seen": Out(1),
        })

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
        # The shared clock counter stamps the count changes; the stamps only change at edges.
        now = self.timestamp
        t_ref = Signal(self.stamp_bits)      # the reference edge
        t_last = Signal(self.stamp_bits)     # the last count change
        t_first = Signal(self.stamp_bits)    # the first count change after the last capture
        edges_seen = Signal()                # a count change since the last capture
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

        # ------------------------------------------------------------------ capture
        # Plain copies (no arithmetic here): the estimator takes the differences when it reaches
        # this joint, before the next capture.
        with m.If(self.capture):
            m.d.sync += [
                self.captured_position.eq(count),
                self.interval.edges.eq(edges_seen),
                self.interval.t_ref.eq(t_ref), self.interval.t_first.eq(t_first),
                self.interval.t_last.eq(t_last),
                self.interval.dn_ref.eq(since_ref), self.interval.dn_first.eq(since_first),
            ]
            with m.If(edges_seen):
                m.d.sync += t_ref.eq(t_last)
        return m


class MtVelocityEstimator(wiring.Component):
    """The M/T velocity of ``n_channels`` decoders, one arithmetic unit worked through the
    channels one after the other (see the module docstring, "Velocity").

    Owns the time base that stamps the decoders' count changes (``timestamp``), each channel's
    reference state (stale or not, the previous ``|velocity|`` and sign) and the arithmetic:
    a multiplier by the constant ``clock_hz * 2**8`` and a restoring divider, both two bits per
    clock.  After ``capture`` the channels are done in order 0 .. n - 1, ``channel_cycles`` each;
    the velocity of channel ``k`` changes ``2 + (k + 1) * channel_cycles`` clocks after the
    capture (:meth:`latency_for`), with its ``velocity_valid`` bit.  An early capture (one
    before the last channel is done) first brings the state file back to channel 0 (one clock
    per channel not done), then starts over; the channels not done keep their velocity and
    reference state, as if that capture had not been made for them.

    Parameters
    ----------
    n_channels : number of decoders served, >= 1.
    clock_hz : system clock (Hz), a whole number; scales the velocity to counts/s.
    capture_period_cycles, velocity_timeout_cycles : as the decoders' (the same for all).
    count_bits : width of the count differences of ``interval`` (the widest decoder's
        ``position_width``).

    Attributes
    ----------
    capture : In(1), strobe: the decoders capture (:meth:`attach` drives their ``capture``
        from here) and the channels' work starts.  Captures should be at least
        ``velocity_latency_cycles`` apart; an earlier one abandons the channels not yet done.
    timestamp : Out(stamp_bits), the free-running clock counter (modulo ``2**stamp_bits``).
    interval : In(ArrayLayout(:func:`mt_interval_layout` (count_bits, stamp_bits), n_channels)).
    velocity : Out(ArrayLayout(VELOCITY_CPS, n_channels)), Q23.8 counts/s per channel.
    velocity_valid : Out(n_channels), bit k strobes when ``velocity[k]`` has just been updated.
    velocity_latency_cycles : int, clocks from ``capture`` to the last channel's velocity.
    channel_cycles : int, clocks per channel (not a port).
    """

    #: bits of the product and of the quotient per clock
    BITS_PER_CLOCK = 2

    @staticmethod
    def check_parameters(n_channels, clock_hz, capture_period_cycles, velocity_timeout_cycles, count_bits):
        for name, value, low in (("n_channels", n_channels, 1), ("clock_hz", clock_hz, 1),
                                 ("capture_period_cycles", capture_period_cycles, 2),
                                 ("velocity_timeout_cycles", velocity_timeout_cycles, 2),
                                 ("count_bits", count_bits, 2)):
            _check_whole(name, value, low)
        dn_bits = _dn_bits(capture_period_cycles)
        if not dn_bits + 2 <= int(count_bits) <= 64:
            raise ValueError(f"count_bits = {count_bits}; expected {dn_bits + 2} .. 64 (a capture period of "
                             f"{capture_period_cycles} clocks can move {capture_period_cycles + 1} counts)")

    @classmethod
    def channel_cycles_for(cls, capture_period_cycles: int) -> int:
        """Clocks per channel: select, differences, set-up, the product's and the quotient's
        steps (``ceil(bits / 2)`` each), the division's set-up and the result."""
        step = cls.BITS_PER_CLOCK
        dn_bits = _dn_bits(capture_period_cycles)
        return 5 + -(-dn_bits // step) + -(-(VELOCITY_CPS.width - 1) // step)

    @classmethod
    def latency_for(cls, n_channels: int, capture_period_cycles: int) -> int:
        """Clocks from ``capture`` to the velocity of the last of ``n_channels`` channels (one
        clock to gather channel 0's interval, then ``channel_cycles`` per channel, then the
        register)."""
        return 2 + int(n_channels) * cls.channel_cycles_for(capture_period_cycles)

    def __init__(self, n_channels: int, *, clock_hz: float, capture_period_cycles: int,
                 velocity_timeout_cycles: int, count_bits: int):
        self.check_parameters(n_channels, clock_hz, capture_period_cycles, velocity_timeout_cycles, count_bits)
        self.n_channels = int(n_channels)
        self.clock_hz = int(clock_hz)
        self.capture_period_cycles = int(capture_period_cycles)
        self.velocity_timeout_cycles = int(velocity_timeout_cycles)
        self.count_bits = int(count_bits)
        self._dn_bits, self._dt_bits, self.stamp_bits = _velocity_widths(self.capture_period_cycles,
                                                                        self.velocity_timeout_cycles)
        self.channel_cycles = self.channel_cycles_for(self.capture_period_cycles)
        self.velocity_latency_cycles = self.latency_for(self.n_channels, self.capture_period_cycles)
        n = self.n_channels
        super().__init__({
            "capture": In(1),
            "timestamp": Out(self.stamp_bits),
            "interval": In(data.ArrayLayout(mt_interval_layout(self.count_bits, self.stamp_bits), n)),
            "velocity": Out(data.ArrayLayout(VELOCITY_CPS.shape(), n)),
            "velocity_valid": Out(n),
        })

    def attach(self, m: Module, channel: int, decoder: QuadratureDecoder):
        """Connect ``decoder`` as ``channel`` in ``m``: its time base, its ``capture`` (this
        estimator's) and its ``interval`` (count differences sign-extended to ``count_bits``)."""
        if not 0 <= channel < self.n_channels:
            raise ValueError(f"channel = {channel}; expected 0 .. {self.n_channels - 1}")
        if decoder.stamp_bits != self.stamp_bits or decoder.position_width > self.count_bits:
            raise ValueError(f"decoder: {decoder.stamp_bits}-bit stamps, {decoder.position_width}-bit counts; "
                             f"expected {self.stamp_bits}-bit stamps and at most {self.count_bits}-bit counts "
                             "(the same capture period and timeout)")
        mine, theirs = self.interval[channel], decoder.interval
        m.d.comb += [
            decoder.timestamp.eq(self.timestamp), decoder.capture.eq(self.capture),
            mine.edges.eq(theirs.edges), mine.t_ref.eq(theirs.t_ref), mine.t_first.eq(theirs.t_first),
            mine.t_last.eq(theirs.t_last), mine.dn_ref.eq(theirs.dn_ref), mine.dn_first.eq(theirs.dn_first),
        ]

    def elaborate(self, platform):
        m = Module()
        n = self.n_channels
        step = self.BITS_PER_CLOCK
        stamp_bits, dn_bits, dt_bits = self.stamp_bits, self._dn_bits, self._dt_bits
        q_bits = VELOCITY_CPS.width - 1
        q_steps = -(-q_bits // step)
        q_width = q_steps * step             # quotient bits computed (the top ones 0 unless overflow)
        m_steps = -(-dn_bits // step)
        # dn * clock_hz * 2**8 = (dn * odd) << shift: the multiplier adds only the odd part's
        # bits, and the shift's zeros enter the division as it shifts the dividend
        scale = self.clock_hz << VELOCITY_CPS.frac_bits
        shift = min((scale & -scale).bit_length() - 1, q_width - step)
        odd = scale >> shift
        acc_bits = max(dn_bits + odd.bit_length(), q_width - shift + 1)
        timeout = self.velocity_timeout_cycles

        def modular(value):
            return value[:stamp_bits]

        now = Signal(stamp_bits)
        m.d.sync += now.eq(now + 1)
        m.d.comb += self.timestamp.eq(now)
        now_at_capture = Signal(stamp_bits)

        # per channel: a rotating file, entry 0 the channel being worked on (FINISH shifts it by
        # one, so after the n channels every entry is back in its place)
        state = data.StructLayout({"stale": 1, "speed": q_bits, "negative": 1})
        entries = [Signal(state, init={"stale": 1}, name=f"state{k}") for k in range(n)]
        head = entries[0]
        rotate = Signal()
        written = Signal(state)
        with m.If(rotate):
            m.d.sync += [entries[k].eq(entries[k + 1]) for k in range(n - 1)]
            m.d.sync += entries[n - 1].eq(written)

        channel = Signal(range(n))
        IDLE, GATHER, ALIGN, SELECT, PREPARE, SETUP, MULTIPLY, DIVIDE_INIT, DIVIDE, FINISH = range(10)
        job = Signal(range(10))
        # The channel's interval: a copy of each decoder's, held at 0 (the flip-flops' synchronous
        # reset) unless its `gate` bit is set, so that the selection is an OR of the copies,
        # registered in SELECT (a multiplexer of the n intervals would be larger).  The gate moves
        # to the next channel in SETUP, so its copy is ready by that channel's SELECT.
        layout = mt_interval_layout(self.count_bits, stamp_bits)
        gate = Signal(n)
        copies = [Signal(layout, name=f"interval_copy{k}") for k in range(n)]
        for k in range(n):
            m.d.sync += copies[k].eq(Mux(gate[k], self.interval[k].as_value(), 0))
        picked = Signal(layout)
        # PREPARE: the differences and the timeout test, registered
        elapsed = Signal(dt_bits)
        timed_out = Signal()
        dt_first = Signal(dt_bits)
        dt_ref = Signal(dt_bits)
        MEASURE, BOUND, ZERO = 0, 1, 2
        mode = Signal(2)
        negative = Signal()
        stale_next = Signal()
        multiplier = Signal(m_steps * step)
        divisor = Signal(dt_bits)
        acc = Signal(acc_bits)               # the product, then the dividend's bits still to use
        remainder = Signal(dt_bits)
        quotient = Signal(q_width)
        overflow = Signal()
        steps = Signal(range(max(m_steps, q_steps) + 1))

        m.d.sync += self.velocity_valid.eq(0)
        m.d.comb += written.eq(head)
        with m.Switch(job):
            with m.Case(ALIGN):
                # an early capture: bring entry 0 back to channel 0 before starting again
                m.d.comb += rotate.eq(1)
                m.d.sync += channel.eq(Mux(channel == n - 1, 0, channel + 1))
                with m.If(channel == n - 1):
                    m.d.sync += job.eq(SELECT)
            with m.Case(GATHER):
                m.d.sync += job.eq(SELECT)          # the first channel's copy is being loaded
            with m.Case(SELECT):
                gathered = 0
                for copy in copies:
                    gathered = gathered | copy.as_value()
                m.d.sync += [picked.eq(gathered), job.eq(PREPARE)]
            with m.Case(PREPARE):
                since = modular(now_at_capture - picked.t_ref)
                m.d.sync += [
                    elapsed.eq(since), timed_out.eq(since > timeout),
                    dt_first.eq(modular(picked.t_last - picked.t_first)),
                    dt_ref.eq(modular(picked.t_last - picked.t_ref)),
                    job.eq(SETUP),
                ]
            with m.Case(SETUP):
                stale_now = head.stale | timed_out
                with m.If(picked.edges):
                    dn = Mux(stale_now, picked.dn_first, picked.dn_ref)
                    dn_abs = Mux(dn < 0, -dn, dn)
                    m.d.sync += [
                        mode.eq(Mux(dn == 0, ZERO, MEASURE)),
                        negative.eq(dn < 0),
                        multiplier.eq(Mux(dn_abs > (1 << dn_bits) - 1, (1 << dn_bits) - 1, dn_abs)),
                        divisor.eq(Mux(stale_now, dt_first, dt_ref)),
                        stale_next.eq(0),
                    ]
                with m.Else():
                    m.d.sync += [mode.eq(Mux(stale_now, ZERO, BOUND)), negative.eq(0), multiplier.eq(1),
                                 divisor.eq(elapsed), stale_next.eq(stale_now)]
                m.d.sync += [acc.eq(0), steps.eq(m_steps), gate.eq(gate << 1), job.eq(MULTIPLY)]
            with m.Case(MULTIPLY):
                # radix 2**step: acc * 2**step + digit * odd, the digit's multiple a constant
                digit = multiplier[-step:]
                addend = Signal(acc_bits)
                with m.Switch(digit):
                    for d in range(1 << step):
                        with m.Case(d):
                            m.d.comb += addend.eq(d * odd)
                m.d.sync += [
                    acc.eq((acc << step) + addend),
                    multiplier.eq(multiplier << step),
                    steps.eq(steps - 1),
                ]
                with m.If(steps == 1):
                    m.d.sync += job.eq(DIVIDE_INIT)
            with m.Case(DIVIDE_INIT):
                # dividend = acc << shift: its bits from q_width up are the first remainder, from
                # q_bits up they decide the overflow (a quotient >= 2**q_bits)
                m.d.sync += [overflow.eq(acc[q_bits - shift:] >= divisor), remainder.eq(acc[q_width - shift:]),
                             quotient.eq(0), steps.eq(q_steps), job.eq(DIVIDE)]
            with m.Case(DIVIDE):
                partial = remainder
                fits_bits = []
                for i in range(step):
                    trial = Cat(acc[q_width - shift - 1 - i], partial)
                    difference = Signal(signed(dt_bits + 2), name=f"difference{i}")
                    m.d.comb += difference.eq(trial - divisor)
                    fits = ~difference[-1]
                    chosen = Signal(dt_bits, name=f"partial{i}")
                    m.d.comb += chosen.eq(Mux(fits, difference[:dt_bits], trial[:dt_bits]))
                    fits_bits.append(fits)
                    partial = chosen
                m.d.sync += [
                    remainder.eq(partial),
                    quotient.eq(Cat(*reversed(fits_bits), quotient)),
                    acc.eq(acc << step),
                    steps.eq(steps - 1),
                ]
                with m.If(steps == 1):
                    m.d.sync += job.eq(FINISH)
            with m.Case(FINISH):
                # one magnitude and one negation: |velocity| is kept in the file, not recomputed
                magnitude = Mux(overflow, (1 << q_bits) - 1, quotient[:q_bits])
                bounded = Mux(magnitude < head.speed, magnitude, head.speed)
                value = Signal(q_bits)
                sign = Signal()
                with m.Switch(mode):
                    with m.Case(MEASURE):
                        m.d.comb += [value.eq(magnitude), sign.eq(negative)]
                    with m.Case(BOUND):
                        m.d.comb += [value.eq(bounded), sign.eq(head.negative)]
                result = Signal(VELOCITY_CPS.shape())
                m.d.comb += [result.eq(Mux(sign, -value, value)), rotate.eq(1),
                             written.stale.eq(stale_next), written.speed.eq(value), written.negative.eq(sign)]
                with m.Switch(channel):
                    for k in range(n):
                        with m.Case(k):
                            m.d.sync += [self.velocity[k].eq(result), self.velocity_valid[k].eq(1)]
                m.d.sync += [channel.eq(Mux(channel == n - 1, 0, channel + 1)),
                             job.eq(Mux(channel == n - 1, IDLE, SELECT))]
        # The capture's clock: the decoders copy their intervals at its end, so SELECT is the
        # clock after.  Channels not yet done when a capture comes are abandoned (ALIGN).
        with m.If(self.capture):
            m.d.sync += [now_at_capture.eq(now), gate.eq(1)]
            with m.If(job == IDLE):
                m.d.sync += [channel.eq(0), job.eq(GATHER)]
            with m.Else():
                m.d.sync += job.eq(ALIGN)
        return m
