"""The FPGA sensor front end: every joint's motor current and encoder, one sample per update tick.

Owns the update tick generator, the composition of :class:`~jointguard.hdl.adc.Ad7476Sampler`,
one :class:`~jointguard.hdl.quadrature.QuadratureDecoder` per joint and the one
:class:`~jointguard.hdl.quadrature.MtVelocityEstimator` that computes their velocities, the run-time register
file of both (written through the ``config`` stream) and the layout of the sample that the
observer consumes.  It does not sample, decode or filter anything itself, and it must not hold
observer logic: the observer connects to ``samples`` and ``update``.

Timing
------
``update`` is high for one clock every ``P = clock_hz / update_hz`` clocks.  The ADC conversions
of a period are scheduled so that the last one's CS falling edge (the ADC's sampling instant)
comes ``schedule.lead_cycles`` clocks before the tick; the encoder positions are captured in that
same clock (``Ad7476Sampler.acquire``), and the velocity measurement, started there, is finished
before the tick: the lead is at least the estimator's ``velocity_latency_cycles`` (``2 + 29 n``
clocks at 50 MHz and 1 kHz for n joints, one joint after the other).  At the clock edge ending
the ``update`` cycle all fields of ``samples.payload`` take the values of this period together,
and ``samples.valid`` is high in the next clock.  The payload then holds until the next tick.
Latency from the sampling instant to ``samples.valid``: ``lead_cycles + 1`` clocks
(:attr:`SensorFrontEnd.sample_latency_s`; at 50 MHz 1.44 us for paper-2r, where the ADC frame
and correction set the lead, and 3.56 us for the UR5, where its six velocities do; 1.52 us when
each decoder had its own velocity unit).  The
captured position is the encoder state ``filter_length + 3`` clocks before the sampling instant
(synchronizer and glitch filter), and the current is the mean of the period's ``R`` conversions
(``schedule.mean_age_s`` old at the tick).

Register map (``config`` stream: one write per cycle with ``valid``)
-------------------------------------------------------------------
======================  =========  ==========================================================
register                 per joint  value
======================  =========  ==========================================================
``ADC_OFFSET``  (0)      yes        zero-current code, :data:`OFFSET_A` (Q12.4 codes)
``ADC_GAIN``    (1)      yes        :data:`GAIN_Q` (Q0.20 A/code)
``STUCK_LIMIT`` (2)      no         conversions (0 disables the stuck flag), 16 bit
``FILTER_LENGTH`` (3)    yes        glitch filter length (clocks), up to ``max_filter_length``
``INDEX_MODE``  (4)      yes        :class:`IndexMode`; every write also re-arms the index
======================  =========  ==========================================================

Values are truncated to the register's width; a write to a joint index >= n_joints is ignored.
New ADC offsets and gains apply from the next period's correction.  ``read_register`` /
``read_joint`` select a register whose value ``read_value`` shows in the same clock (sign-
extended for the offset and gain): the register bus of the top (``hdl.top``) reads them back.
"""

from __future__ import annotations

import math
from typing import Sequence

from amaranth.hdl import Module, Signal, signed, unsigned
from amaranth.lib import data, enum, stream, wiring
from amaranth.lib.wiring import In, Out

from jointguard.board import FPGA_CLOCK_HZ, VELOCITY_TIMEOUT_S
from jointguard.hdl.adc import Ad7476Bus, Ad7476Sampler, OVERSAMPLING_RATIOS, sensor_calibration
from jointguard.hdl.qformat import ADC_CODE, CURRENT_A, GAIN_Q, OFFSET_A, VELOCITY_CPS
from jointguard.hdl.quadrature import (ILLEGAL_COUNT_BITS, EncoderSignature, IndexMode, MtVelocityEstimator,
                                       QuadratureDecoder, position_width_for)

__all__ = ["FrontEndRegister", "ConfigWrite", "SampleFlags", "joint_sample_layout",
           "joint_status_layout", "SensorFrontEnd", "DEFAULT_UPDATE_HZ"]

#: Update rate when none is given (Hz): the 1 kHz of Franka's FCI.
DEFAULT_UPDATE_HZ = 1000.0
#: The decoder must follow this multiple of the fastest count rate of the robot.
_ENCODER_RATE_MARGIN = 2.0
#: Default glitch filter length cap (clocks), as hostmot2's default (about 0.3 us at 50 MHz).
_DEFAULT_FILTER_CAP = 15


class FrontEndRegister(enum.Enum, shape=3):
    """Addresses of the run-time registers (see the module docstring)."""
    ADC_OFFSET = 0
    ADC_GAIN = 1
    STUCK_LIMIT = 2
    FILTER_LENGTH = 3
    INDEX_MODE = 4


#: One register write: which register, which joint, the value (two's complement, truncated).
ConfigWrite = data.StructLayout({
    "register": FrontEndRegister,
    "joint": unsigned(8),
    "value": signed(32),
})

#: Per-joint sensor flags of one sample.
SampleFlags = data.StructLayout({
    "saturated": 1,     # an ADC code of the period was 0 or 4095
    "stuck": 1,         # the ADC code has not changed for STUCK_LIMIT conversions while driven
    "missing": 1,       # no complete set of valid ADC frames by the tick (current held)
    "index_seen": 1,    # the encoder index was seen since it was armed
})


def joint_sample_layout(position_width: int) -> data.StructLayout:
    """One joint's sample: ``current`` (CURRENT_A, Q6.11 A), ``position`` (signed counts,
    Q(w-1).0), ``velocity`` (VELOCITY_CPS, Q23.8 counts/s), ``flags`` (:data:`SampleFlags`)."""
    return data.StructLayout({
        "current": CURRENT_A.shape(),
        "position": signed(position_width),
        "velocity": VELOCITY_CPS.shape(),
        "flags": SampleFlags,
    })


def joint_status_layout(position_width: int) -> data.StructLayout:
    """Per-joint diagnostics: ``adc_code`` (ADC_CODE, UQ12.4 codes, the mean code of the last
    tick, for calibration), and live ``position`` (counts, not aligned to the tick),
    ``illegal_count`` (saturating), ``index_position`` (counts), ``index_seen``."""
    return data.StructLayout({
        "adc_code": ADC_CODE.shape(),
        "position": signed(position_width),
        "illegal_count": unsigned(ILLEGAL_COUNT_BITS),
        "index_position": signed(position_width),
        "index_seen": 1,
    })


def _per_joint(value, n: int, what: str) -> list:
    if isinstance(value, (list, tuple)):
        if len(value) != n:
            raise ValueError(f"{what}: {len(value)} values for {n} joints")
        return list(value)
    return [value] * n


class SensorFrontEnd(wiring.Component):
    """Sensor front end of ``n_joints`` joints (see the module docstring).

    Parameters
    ----------
    n_joints : number of joints, 1 .. 255.
    clock_hz : system clock (Hz), a whole number; 50 MHz on the target.
    update_hz : observer update rate (Hz); ``clock_hz / update_hz`` must be a whole number.
    sample_hz : ADC conversion rate (Hz), ``R * update_hz`` with R in 1, 2, 4, 8, 16; default the
        largest R that fits.
    sclk_divider : ADC SCLK half period (clocks); default the fastest SCLK <= 20 MHz.
    position_widths : bits of each joint's position counter (int or one per joint).
    max_filter_length : largest glitch filter length (clocks).
    filter_length : reset value of FILTER_LENGTH (clocks; int or one per joint).
    velocity_timeout_s : time without a count change after which the velocity is 0 (s).
    offsets, gains : reset values of ADC_OFFSET (OFFSET_A integers) and ADC_GAIN (GAIN_Q
        integers), int or one per joint; default mid-scale and 5 V / 4096 / 100 mV/A.
    stuck_limit : reset value of STUCK_LIMIT (conversions).
    index_mode : reset value of INDEX_MODE (:class:`IndexMode`, or one per joint).
    src_loc_at : stack frames between the caller and this constructor (Amaranth convention).

    Attributes
    ----------
    adc : :class:`Ad7476Bus` (out), CS, SCLK and one SDATA per joint.
    encoder : In(:data:`EncoderSignature`) array of n_joints, pins A, B, Z of each encoder.
    driven : In(n_joints), bit j: motor j is being driven (enables stuck detection).
    config : In(stream.Signature(:data:`ConfigWrite`, always_ready)), register writes.
    update : Out(1), the update tick (one clock per period) for the observer.
    samples : Out(stream.Signature(ArrayLayout(joint_sample_layout(w), n), always_ready)),
        one sample of every joint per tick, valid in the clock after ``update``.
    status : Out(ArrayLayout(joint_status_layout(w), n)), live diagnostics.
    schedule : :class:`~jointguard.hdl.adc.AdcSchedule` (not a port).
    position_width : int, width of ``position`` in the sample layouts (the widest joint).
    """

    @staticmethod
    def check_parameters(n_joints, *, clock_hz, update_hz=DEFAULT_UPDATE_HZ, sample_hz=None, sclk_divider=None,
                         position_widths=32, max_filter_length=63, filter_length=8, velocity_timeout_s=VELOCITY_TIMEOUT_S,
                         offsets=None, gains=None, stuck_limit=0, index_mode=IndexMode.OFF) -> dict:
        """Validate the constructor arguments (ValueError names the value and the allowed range)
        and return the derived settings, without creating a component."""
        if not (isinstance(n_joints, int) and 1 <= n_joints <= 255):
            raise ValueError(f"n_joints = {n_joints!r}; expected an integer 1 .. 255")
        n = n_joints
        if not (isinstance(clock_hz, (int, float)) and clock_hz > 0 and float(clock_hz) == int(clock_hz)):
            raise ValueError(f"clock_hz = {clock_hz!r}; expected a whole number of Hz > 0")
        clock = int(clock_hz)
        if not (isinstance(update_hz, (int, float)) and update_hz > 0):
            raise ValueError(f"update_hz = {update_hz!r}; expected a rate > 0 Hz")
        period = clock / update_hz
        if abs(period - round(period)) > 1e-6 * period or round(period) < 2:
            raise ValueError(f"update_hz = {update_hz:g}: clock_hz / update_hz = {period:g} clocks; "
                             "expected a whole number >= 2")
        period = int(round(period))
        if not (isinstance(velocity_timeout_s, (int, float)) and velocity_timeout_s > 0):
            raise ValueError(f"velocity_timeout_s = {velocity_timeout_s!r}; expected > 0 s")
        timeout = max(2, int(round(velocity_timeout_s * clock)))
        widths = [int(w) for w in _per_joint(position_widths, n, "position_widths")]
        for w in widths:
            QuadratureDecoder.check_parameters(w, period, timeout, max_filter_length)
        MtVelocityEstimator.check_parameters(n, clock, period, timeout, max(widths))
        velocity_latency = MtVelocityEstimator.latency_for(n, period)
        if sample_hz is None:
            sample_hz = update_hz
            for ratio in reversed(OVERSAMPLING_RATIOS):
                try:
                    Ad7476Sampler.check_parameters(n, clock, update_hz, update_hz * ratio, sclk_divider,
                                                   velocity_latency)
                except ValueError:
                    continue
                sample_hz = update_hz * ratio
                break
        schedule = Ad7476Sampler.check_parameters(n, clock, update_hz, sample_hz, sclk_divider, velocity_latency)
        filters = [int(x) for x in _per_joint(filter_length, n, "filter_length")]
        for x in filters:
            if not 0 <= x <= int(max_filter_length):
                raise ValueError(f"filter_length = {x}; expected 0 .. max_filter_length = {max_filter_length}")
        default_offset = OFFSET_A.to_int(2048 - 0.5)
        default_gain = GAIN_Q.to_int(5.0 / 4096 / 0.100)
        offsets = [int(x) for x in _per_joint(default_offset if offsets is None else offsets, n, "offsets")]
        gains = [int(x) for x in _per_joint(default_gain if gains is None else gains, n, "gains")]
        for what, values, fmt in (("offsets", offsets, OFFSET_A), ("gains", gains, GAIN_Q)):
            for x in values:
                if not fmt.min_int <= x <= fmt.max_int:
                    raise ValueError(f"{what}: {x} outside {fmt} integer range [{fmt.min_int}, {fmt.max_int}]")
        if not 0 <= int(stuck_limit) <= 0xFFFF:
            raise ValueError(f"stuck_limit = {stuck_limit}; expected 0 .. 65535 conversions")
        modes = [IndexMode(x) for x in _per_joint(index_mode, n, "index_mode")]
        return dict(
            n_joints=n, clock_hz=clock, update_period_cycles=period, schedule=schedule,
            position_widths=widths, position_width=max(widths), max_filter_length=int(max_filter_length),
            velocity_timeout_cycles=timeout, velocity_latency_cycles=velocity_latency,
            filter_length_init=filters, offsets_init=offsets, gains_init=gains,
            stuck_limit_init=int(stuck_limit), index_mode_init=modes,
        )

    def __init__(self, n_joints: int, *, clock_hz: float, update_hz: float = DEFAULT_UPDATE_HZ,
                 sample_hz: float | None = None, sclk_divider: int | None = None,
                 position_widths: int | Sequence[int] = 32, max_filter_length: int = 63,
                 filter_length: int | Sequence[int] = 8, velocity_timeout_s: float = VELOCITY_TIMEOUT_S,
                 offsets: int | Sequence[int] | None = None, gains: int | Sequence[int] | None = None,
                 stuck_limit: int = 0, index_mode: IndexMode | Sequence[IndexMode] = IndexMode.OFF,
                 src_loc_at: int = 0):
        settings = self.check_parameters(
            n_joints, clock_hz=clock_hz, update_hz=update_hz, sample_hz=sample_hz, sclk_divider=sclk_divider,
            position_widths=position_widths, max_filter_length=max_filter_length, filter_length=filter_length,
            velocity_timeout_s=velocity_timeout_s, offsets=offsets, gains=gains, stuck_limit=stuck_limit,
            index_mode=index_mode)
        self.n_joints = n = settings["n_joints"]
        self.clock_hz = settings["clock_hz"]
        self.update_period_cycles = settings["update_period_cycles"]
        self.schedule = settings["schedule"]
        self.position_widths = settings["position_widths"]
        self.position_width = w = settings["position_width"]
        self.max_filter_length = settings["max_filter_length"]
        self.velocity_timeout_cycles = settings["velocity_timeout_cycles"]
        self.velocity_latency_cycles = settings["velocity_latency_cycles"]
        self.filter_length_init = settings["filter_length_init"]
        self.offsets_init = settings["offsets_init"]
        self.gains_init = settings["gains_init"]
        self.stuck_limit_init = settings["stuck_limit_init"]
        self.index_mode_init = settings["index_mode_init"]
        super().__init__({
            "adc": Out(Ad7476Bus(n)),
            "encoder": In(EncoderSignature).array(n),
            "driven": In(n),
            "config": In(stream.Signature(ConfigWrite, always_ready=True)),
            "read_register": In(FrontEndRegister),
            "read_joint": In(unsigned(8)),
            "read_value": Out(signed(32)),
            "update": Out(1),
            "samples": Out(stream.Signature(data.ArrayLayout(joint_sample_layout(w), n), always_ready=True)),
            "status": Out(data.ArrayLayout(joint_status_layout(w), n)),
        }, src_loc_at=1 + src_loc_at)

    @classmethod
    def from_robot(cls, robot, clock_hz: float = FPGA_CLOCK_HZ, update_hz: float | None = None, **overrides):
        """The front end for a ``jointguard.sim.robot.Robot``.

        Position counter widths from :func:`position_width_for`; ADC offsets and gains from each
        joint's current sensor (:func:`~jointguard.hdl.adc.sensor_calibration`); the glitch
        filter as long as possible (up to 15 clocks) while still following twice the fastest
        count rate (velocity limit x counts per joint revolution).  ``overrides`` replace any
        constructor argument.  Raises ValueError if the clock cannot follow the encoders.
        """
        joints = robot.joints
        update_hz = DEFAULT_UPDATE_HZ if update_hz is None else update_hz
        rates = [j.velocity_limit / (2 * math.pi if j.kind == "revolute" else 1.0) * j.counts_per_joint_rev
                 for j in joints]
        fastest = max(rates)
        if fastest > VELOCITY_CPS.max_value:
            raise ValueError(f"robot '{robot.name}': {fastest:.4g} counts/s at the velocity limit exceeds the "
                             f"velocity format {VELOCITY_CPS} (max {VELOCITY_CPS.max_value:.4g} counts/s)")
        longest = math.floor(clock_hz / (_ENCODER_RATE_MARGIN * fastest))
        if longest < 1:
            raise ValueError(f"robot '{robot.name}': clock_hz = {clock_hz:g} cannot follow "
                             f"{_ENCODER_RATE_MARGIN:g} x {fastest:.4g} counts/s (velocity limit x counts per "
                             f"revolution); expected clock_hz >= {_ENCODER_RATE_MARGIN * fastest:.4g}")
        calibration = [sensor_calibration(j.current_sensor) for j in joints]
        kwargs = dict(
            clock_hz=clock_hz, update_hz=update_hz,
            position_widths=[position_width_for(j) for j in joints],
            filter_length=min(_DEFAULT_FILTER_CAP, longest),
            offsets=[c[0] for c in calibration], gains=[c[1] for c in calibration],
        )
        kwargs.update(overrides)
        cls.check_parameters(robot.n_dof, **kwargs)     # fail before a component exists
        # src_loc_at: an unused-elaboratable warning names the caller, not this line
        return cls(robot.n_dof, src_loc_at=1, **kwargs)

    @property
    def sample_latency_s(self) -> float:
        """Sampling instant to ``samples.valid`` (s)."""
        return (self.schedule.lead_cycles + 1) / self.clock_hz

    def elaborate(self, platform):
        m = Module()
        n = self.n_joints
        sch = self.schedule

        # ------------------------------------------------------------------ tick
        # `update` is a register (high when `tick` is P - 1), so the counter that changes every
        # clock drives no combinational logic.
        tick = Signal(range(self.update_period_cycles))
        update = Signal()
        m.d.comb += self.update.eq(update)
        with m.If(update):
            m.d.sync += tick.eq(0)
        with m.Else():
            m.d.sync += tick.eq(tick + 1)
        m.d.sync += update.eq(~update & (tick == self.update_period_cycles - 2))

        # ------------------------------------------------------------------ registers
        offsets = [Signal(OFFSET_A.shape(), init=self.offsets_init[j], name=f"adc_offset{j}") for j in range(n)]
        gains = [Signal(GAIN_Q.shape(), init=self.gains_init[j], name=f"adc_gain{j}") for j in range(n)]
        stuck_limit = Signal(16, init=self.stuck_limit_init)
        filters = [Signal(range(self.max_filter_length + 1), init=self.filter_length_init[j],
                          name=f"filter_length{j}") for j in range(n)]
        modes = [Signal(IndexMode, init=self.index_mode_init[j], name=f"index_mode{j}") for j in range(n)]
        arms = [Signal(name=f"index_arm{j}") for j in range(n)]
        write = self.config.payload
        value = write.value
        with m.If(self.config.valid & (write.register == FrontEndRegister.STUCK_LIMIT)):
            m.d.sync += stuck_limit.eq(value[:16])
        for j in range(n):
            mine = self.config.valid & (write.joint == j)
            m.d.comb += arms[j].eq(mine & (write.register == FrontEndRegister.INDEX_MODE))
            with m.If(mine):
                with m.Switch(write.register):
                    with m.Case(FrontEndRegister.ADC_OFFSET):
                        m.d.sync += offsets[j].eq(value[:OFFSET_A.width])
                    with m.Case(FrontEndRegister.ADC_GAIN):
                        m.d.sync += gains[j].eq(value[:GAIN_Q.width])
                    with m.Case(FrontEndRegister.FILTER_LENGTH):
                        clipped = value[:len(filters[j])]
                        m.d.sync += filters[j].eq(clipped)
                    with m.Case(FrontEndRegister.INDEX_MODE):
                        m.d.sync += modes[j].as_value().eq(value[:2])

        with m.Switch(self.read_register):
            with m.Case(FrontEndRegister.STUCK_LIMIT):
                m.d.comb += self.read_value.eq(stuck_limit)
            for reg, values in ((FrontEndRegister.ADC_OFFSET, offsets), (FrontEndRegister.ADC_GAIN, gains),
                                (FrontEndRegister.FILTER_LENGTH, filters), (FrontEndRegister.INDEX_MODE, modes)):
                with m.Case(reg):
                    with m.Switch(self.read_joint):
                        for j in range(n):
                            with m.Case(j):
                                value_j = values[j].as_value() if reg == FrontEndRegister.INDEX_MODE else values[j]
                                m.d.comb += self.read_value.eq(value_j)

        # ------------------------------------------------------------------ ADC
        m.submodules.adc = adc = Ad7476Sampler(
            n, clock_hz=self.clock_hz, update_hz=sch.update_hz, sample_hz=sch.sample_hz,
            sclk_divider=sch.sclk_divider, min_lead_cycles=self.velocity_latency_cycles)
        wiring.connect(m, wiring.flipped(self.adc), adc.adc)
        m.d.comb += [adc.update.eq(self.update), adc.driven.eq(self.driven), adc.stuck_limit.eq(stuck_limit)]
        for j in range(n):
            m.d.comb += [adc.offset[j].eq(offsets[j]), adc.gain[j].eq(gains[j])]

        # ------------------------------------------------------------------ encoders
        # one velocity unit for all the decoders, done by the tick (the schedule's lead)
        m.submodules.velocity_unit = estimator = MtVelocityEstimator(
            n, clock_hz=self.clock_hz, capture_period_cycles=self.update_period_cycles,
            velocity_timeout_cycles=self.velocity_timeout_cycles, count_bits=self.position_width)
        assert estimator.velocity_latency_cycles <= sch.lead_cycles
        m.d.comb += estimator.capture.eq(adc.acquire)
        payload = self.samples.payload
        m.d.comb += self.samples.valid.eq(adc.valid)
        for j in range(n):
            dec = QuadratureDecoder(position_width=self.position_widths[j],
                                    capture_period_cycles=self.update_period_cycles,
                                    velocity_timeout_cycles=self.velocity_timeout_cycles,
                                    max_filter_length=self.max_filter_length)
            m.submodules[f"quadrature{j}"] = dec
            estimator.attach(m, j, dec)
            wiring.connect(m, wiring.flipped(self.encoder[j]), dec.encoder)
            m.d.comb += [
                dec.filter_length.eq(filters[j]),
                dec.index_mode.eq(modes[j]),
                dec.index_arm.eq(arms[j]),
                payload[j].current.eq(adc.current[j]),
                payload[j].flags.saturated.eq(adc.saturated[j]),
                payload[j].flags.stuck.eq(adc.stuck[j]),
                payload[j].flags.missing.eq(adc.missing[j]),
                self.status[j].adc_code.eq(adc.code[j]),
                self.status[j].position.eq(dec.position),
                self.status[j].illegal_count.eq(dec.illegal_count),
                self.status[j].index_position.eq(dec.index_position),
                self.status[j].index_seen.eq(dec.index_seen),
            ]
            position = Signal(signed(self.position_width), name=f"sample_position{j}")
            velocity = Signal(VELOCITY_CPS.shape(), name=f"sample_velocity{j}")
            index_seen = Signal(name=f"sample_index_seen{j}")
            with m.If(self.update):
                m.d.sync += [position.eq(dec.captured_position), velocity.eq(estimator.velocity[j]),
                             index_seen.eq(dec.index_seen)]
            m.d.comb += [
                payload[j].position.eq(position),
                payload[j].velocity.eq(velocity),
                payload[j].flags.index_seen.eq(index_seen),
            ]
        return m
