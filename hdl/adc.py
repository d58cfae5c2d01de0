"""Hall-sensor current sampling through AD7476-class 12-bit SPI ADCs, one per joint.

Owns the SPI frame engine, the conversion schedule relative to the observer's update tick,
oversampling, the offset/gain correction of codes to motor current (:data:`CURRENT_A`), the
per-joint sensor flags (saturated, stuck, missing) and the bit-exact Python twin of the
correction (:func:`adc_current`).  It does not generate the update tick or hold the run-time
registers (``hdl/frontend.py``) and does not model the ADC (``sim/ad7476.py``).

Bus topology
------------
One AD7476 per joint; all share CS and SCLK, each has its own SDATA line (``2 + n`` pins).  All
joints are therefore sampled at the same instant (the CS falling edge: no skew between joints,
which the observer's ``C^T(q, q_dot) q_dot`` coupling would otherwise see), and the frame time
does not grow with the number of joints.  Per-joint chip selects would cost ``n`` frames and
``n`` pins for no gain.

Frame (AD7476 datasheet)
------------------------
SCLK idles high.  CS falls; after ``setup_cycles`` (>= max(t2, t3) and >= 2 clocks, so the first
leading zero, driven up to t3 = 22 ns after CS falls, is valid) SCLK falls 16 times, one SCLK
period ``2 * sclk_divider`` clocks apart; SDATA is read at each falling edge (the bit the ADC
shifted out on the previous falling edge, or on CS for the first one).  ``sclk_divider`` clocks
after the 16th falling edge, CS and SCLK rise together; CS then stays high for at least
``quiet_cycles`` (t_quiet = 50 ns).  A frame is *valid* when its four leading bits are zero (a
missing ADC leaves SDATA at its pull-up level: all ones).

Schedule and latency
--------------------
The update period is ``P = clock_hz / update_hz`` clocks; ``update`` is high for one cycle at its
end.  ``R = sample_hz / update_hz`` (1, 2, 4, 8 or 16) conversions are made per period, evenly
spaced ``Ts = P / R`` clocks apart, the last one starting ``lead_cycles`` before the tick: long
enough for the frame, the per-joint correction (one shared multiplier, one joint per clock,
three register stages) and ``min_lead_cycles`` (the quadrature velocity pipeline, captured on
``acquire``).  At the clock edge that ends the ``update`` cycle the outputs take the new
values and ``valid`` is high for the following cycle.  Latency: the current presented at tick
``k`` is the mean of the ``R`` conversions of period ``k``, sampled at CS falling edges
``lead_cycles + j * Ts`` clocks (``j = 0 .. R - 1``) before the tick; the mean's age is
``lead_cycles + (R - 1) * Ts / 2`` clocks.

Correction (bit-exact, see :func:`adc_current`)
-----------------------------------------------
``code`` (:data:`ADC_CODE`, UQ12.4) is the mean of the ``R`` codes.  ``current`` (:data:`CURRENT_A`)
= ``round((code - offset) * gain)``, ``offset`` in :data:`OFFSET_A` (ADC codes), ``gain`` in
:data:`GAIN_Q` (A/code), rounding half up, saturated to the range of :data:`CURRENT_A`.

Flags (per joint, presented with each tick)
-------------------------------------------
``saturated``: a valid conversion of the period read 0 or 4095.  ``stuck``: the last
``stuck_limit`` valid conversions were equal while ``driven`` was high at each of them (0 disables).
``missing``: fewer than ``R`` valid frames (or an unfinished correction) by the tick; ``current``
and ``code`` then keep their previous values.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from amaranth.hdl import Array, Cat, Const, Module, Mux, Signal, signed
from amaranth.lib import data, wiring
from amaranth.lib.wiring import In, Out

from jointguard.hdl.qformat import ADC_CODE, CURRENT_A, GAIN_Q, OFFSET_A
from jointguard.board import AD7476_LIMITS

__all__ = ["Ad7476Bus", "AdcSchedule", "Ad7476Sampler", "adc_current", "sensor_calibration",
           "OVERSAMPLING_RATIOS"]

#: Allowed conversions per update period (powers of two, so the mean is a shift).
OVERSAMPLING_RATIOS = (1, 2, 4, 8, 16)

_CODE_BITS = AD7476_LIMITS.resolution_bits
_FRAME_BITS = AD7476_LIMITS.bits_per_frame
_CODE_MAX = (1 << _CODE_BITS) - 1
#: Right shift from the product Q(ADC_CODE.frac + GAIN_Q.frac) to CURRENT_A.
_PRODUCT_SHIFT = ADC_CODE.frac_bits + GAIN_Q.frac_bits - CURRENT_A.frac_bits

assert ADC_CODE.frac_bits == OFFSET_A.frac_bits, "code and offset must share their LSB"
assert _PRODUCT_SHIFT >= 1
assert (1 << ADC_CODE.frac_bits) >= OVERSAMPLING_RATIOS[-1], "the mean of R codes must fit ADC_CODE"


def adc_current(code: int, offset: int, gain: int) -> int:
    """Bit-exact twin of the hardware correction.

    Parameters
    ----------
    code : mean ADC code, :data:`ADC_CODE` (UQ12.4) integer.
    offset : zero-current code, :data:`OFFSET_A` (Q12.4) integer.
    gain : :data:`GAIN_Q` (Q0.20, A/code) integer.

    Returns
    -------
    int : current, :data:`CURRENT_A` (Q6.11, A) integer: ``round_half_up((code - offset) *
    gain)``, saturated.
    """
    product = (code - offset) * gain
    rounded = (product + (1 << (_PRODUCT_SHIFT - 1))) >> _PRODUCT_SHIFT
    return max(CURRENT_A.min_int, min(CURRENT_A.max_int, rounded))


def sensor_calibration(sensor) -> tuple[int, int]:
    """Nominal ``(offset, gain)`` register values for a ``jointguard.sim.robot.CurrentSensor``.

    ``offset`` = zero-current voltage in codes minus 1/2 code (the ADC floors, so a code stands
    for the middle of its interval), :data:`OFFSET_A` integer; ``gain`` = A per code,
    :data:`GAIN_Q` integer.  Raises ValueError if the sensor's ADC is not 12 bit.
    """
    if int(sensor.adc_bits) != _CODE_BITS:
        raise ValueError(f"current sensor ADC has {sensor.adc_bits} bits; the AD7476 front end "
                         f"needs {_CODE_BITS}")
    zero_codes = sensor.zero_current_v / sensor.adc_reference_v * (1 << _CODE_BITS) - 0.5
    offset = OFFSET_A.to_int(zero_codes, what="ADC offset (codes)")
    gain = GAIN_Q.to_int(sensor.amps_per_code, what="ADC gain (A/code)")
    return offset, gain


class Ad7476Bus(wiring.Signature):
    """Pins of ``n_adcs`` AD7476s sharing CS and SCLK, seen from the controller.

    Members
    -------
    cs_n : Out(1), chip select, active low, idles high.
    sclk : Out(1), serial clock, idles high.
    sdata : In(n_adcs), one data line per ADC (bit ``j`` is joint ``j``); reset value all ones
        (the pull-up level of an undriven line).
    """

    def __init__(self, n_adcs: int):
        self.n_adcs = n_adcs
        super().__init__({
            "cs_n": Out(1, init=1),
            "sclk": Out(1, init=1),
            "sdata": In(n_adcs, init=(1 << n_adcs) - 1),
        })


@dataclass(frozen=True)
class AdcSchedule:
    """Checked timing of the sampler, all in clock cycles unless named otherwise.

    Attributes
    ----------
    clock_hz : system clock (Hz).
    sclk_divider : SCLK half period (clocks); SCLK = clock_hz / (2 * sclk_divider).
    setup_cycles : CS falling to the first SCLK falling edge.
    quiet_cycles : minimum CS high time after a frame.
    frame_cycles : minimum start-to-start distance of two frames.
    update_period_cycles : P, clocks per update tick.
    oversampling : R, conversions per update period.
    sample_period_cycles : Ts = P / R.
    lead_cycles : CS falling edge of the last conversion to the ``update`` cycle.
    start_phases : cycles after a tick at which the R conversions start.
    """

    clock_hz: int
    sclk_divider: int
    setup_cycles: int
    quiet_cycles: int
    frame_cycles: int
    update_period_cycles: int
    oversampling: int
    sample_period_cycles: int
    lead_cycles: int
    start_phases: tuple[int, ...]

    @property
    def sclk_hz(self) -> float:
        return self.clock_hz / (2 * self.sclk_divider)

    @property
    def update_hz(self) -> float:
        return self.clock_hz / self.update_period_cycles

    @property
    def sample_hz(self) -> float:
        return self.clock_hz / self.sample_period_cycles

    @property
    def lead_s(self) -> float:
        """Time from the last acquisition (CS falling edge) to the update tick (s)."""
        return self.lead_cycles / self.clock_hz

    @property
    def mean_age_s(self) -> float:
        """Age of the averaged sample at the tick (s): lead + (R - 1) * Ts / 2."""
        return (self.lead_cycles + (self.oversampling - 1) * self.sample_period_cycles / 2) / self.clock_hz


def _whole(value, what: str, minimum: int = 1) -> int:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{what} = {value!r}; expected a number") from None
    if not math.isfinite(number) or number != round(number) or round(number) < minimum:
        raise ValueError(f"{what} = {value!r}; expected a whole number >= {minimum}")
    return int(round(number))


def _cycles_at_least(seconds: float, clock_hz: int) -> int:
    # ceil with a tolerance, so that 50 ns at 100 MHz is 5 clocks and not 6
    return max(1, math.ceil(seconds * clock_hz - 1e-9))


class Ad7476Sampler(wiring.Component):
    """Current sampling for ``n_joints`` joints through AD7476s (see the module docstring).

    Parameters
    ----------
    n_joints : number of joints (= ADCs = SDATA lines), >= 1.
    clock_hz : system clock (Hz), a whole number.
    update_hz : nominal rate of the ``update`` tick (Hz); ``clock_hz / update_hz`` must be whole.
    sample_hz : conversion rate (Hz), ``R * update_hz`` with R in :data:`OVERSAMPLING_RATIOS`;
        default ``update_hz``.
    sclk_divider : SCLK half period in clocks; default the smallest giving SCLK <= 20 MHz.
    min_lead_cycles : the conversions are scheduled so that at least this many clocks separate
        ``acquire`` from the tick (the front end passes its quadrature velocity latency).

    Attributes
    ----------
    adc : :class:`Ad7476Bus` (out), the pins.
    update : In(1), the update tick (one cycle per period; see module docstring).
    driven : In(n_joints), bit j: motor j is driven (enables stuck detection).
    offset : In(ArrayLayout(OFFSET_A, n)), zero-current code per joint, Q12.4 codes.
    gain : In(ArrayLayout(GAIN_Q, n)), gain per joint, Q0.20 A/code.
    stuck_limit : In(16), conversions, 0 disables the stuck flag.
    current : Out(ArrayLayout(CURRENT_A, n)), motor current per joint, Q6.11 A.
    code : Out(ArrayLayout(ADC_CODE, n)), mean ADC code per joint, UQ12.4 codes.
    saturated, stuck, missing : Out(n_joints), flags per joint (module docstring).
    valid : Out(1), high for one cycle after each tick: the outputs above are new.
    acquire : Out(1), high during the cycle at whose end CS falls for the last conversion of a
        period: the sampling instant (the front end captures the encoder position here).
    schedule : :class:`AdcSchedule`, the checked timing (not a port).
    """

    @staticmethod
    def check_parameters(n_joints, clock_hz, update_hz, sample_hz=None, sclk_divider=None,
                         min_lead_cycles=0) -> AdcSchedule:
        """Validate the parameters and compute the schedule; ValueError names the culprit."""
        lim = AD7476_LIMITS
        n_joints = _whole(n_joints, "n_joints")
        clock = _whole(clock_hz, "clock_hz")
        if not (isinstance(update_hz, (int, float)) and update_hz > 0):
            raise ValueError(f"update_hz = {update_hz!r}; expected a rate > 0 Hz")
        period = clock / update_hz
        if abs(period - round(period)) > 1e-6 * period or round(period) < 2:
            raise ValueError(f"update_hz = {update_hz:g}: clock_hz / update_hz = {period:g} clocks; "
                             f"expected a whole number >= 2 (e.g. update_hz = {clock / max(2, round(period)):g})")
        period = int(round(period))
        sample_hz = update_hz if sample_hz is None else sample_hz
        ratio = sample_hz / update_hz if update_hz else 0
        if not any(abs(ratio - r) < 1e-9 for r in OVERSAMPLING_RATIOS):
            raise ValueError(f"sample_hz = {sample_hz:g}: sample_hz / update_hz = {ratio:g}; expected "
                             f"one of {OVERSAMPLING_RATIOS} (conversions averaged per update)")
        ratio = int(round(ratio))
        if period % ratio:
            raise ValueError(f"sample_hz = {sample_hz:g}: {period} clocks per update are not a multiple "
                             f"of {ratio} conversions")
        sample_period = period // ratio
        min_divider = math.ceil(clock / (2 * lim.sclk_max_hz) - 1e-9)
        if sclk_divider is None:
            sclk_divider = max(1, min_divider)
        divider = _whole(sclk_divider, "sclk_divider")
        if clock / (2 * divider) > lim.sclk_max_hz * (1 + 1e-12):
            raise ValueError(f"sclk_divider = {divider} gives SCLK = {clock / (2 * divider) / 1e6:g} MHz at "
                             f"clock_hz = {clock / 1e6:g} MHz; the AD7476 allows at most "
                             f"{lim.sclk_max_hz / 1e6:g} MHz: use sclk_divider >= {min_divider}")
        setup = max(2, _cycles_at_least(max(lim.t2_cs_setup_s, lim.t3_sdata_enable_s), clock))
        quiet = max(_cycles_at_least(lim.t_quiet_s, clock), _cycles_at_least(lim.t1_cs_high_s, clock))
        # start strobe, CS low for setup + 16 low + 15 high SCLK phases, CS high for quiet, idle
        cs_low = setup + (2 * _FRAME_BITS - 1) * divider
        frame = 1 + cs_low + quiet
        if frame > sample_period:
            raise ValueError(
                f"sample_hz = {sample_hz:g}: a conversion takes {frame} clocks "
                f"({frame / clock * 1e6:.3g} us at SCLK {clock / (2 * divider) / 1e6:g} MHz), more than the "
                f"{sample_period} clocks between conversions; at most {clock / frame:.6g} S/s")
        min_lead = _whole(min_lead_cycles, "min_lead_cycles", minimum=0)
        # frame done + correction pipeline (n joints through 3 stages) + one cycle to the tick
        lead = max(cs_low + n_joints + 4, min_lead) + 1
        last = period - 1 - lead
        first = last - (ratio - 1) * sample_period
        if first < 0:
            raise ValueError(
                f"update_hz = {update_hz:g}, sample_hz = {sample_hz:g}: {ratio} conversions {sample_period} "
                f"clocks apart plus a lead of {lead} clocks (frame, correction of {n_joints} joints, "
                f"min_lead_cycles = {min_lead}) do not fit in {period} clocks; lower sample_hz or update_hz")
        starts = tuple(first + j * sample_period for j in range(ratio))
        return AdcSchedule(clock, divider, setup, quiet, frame, period, ratio, sample_period, lead, starts)

    def __init__(self, n_joints: int, *, clock_hz: float, update_hz: float, sample_hz: float | None = None,
                 sclk_divider: int | None = None, min_lead_cycles: int = 0):
        self.schedule = self.check_parameters(n_joints, clock_hz, update_hz, sample_hz, sclk_divider,
                                              min_lead_cycles)
        self.n_joints = n = int(n_joints)
        super().__init__({
            "adc": Out(Ad7476Bus(n)),
            "update": In(1),
            "driven": In(n),
            "offset": In(data.ArrayLayout(OFFSET_A.shape(), n)),
            "gain": In(data.ArrayLayout(GAIN_Q.shape(), n)),
            "stuck_limit": In(16),
            "current": Out(data.ArrayLayout(CURRENT_A.shape(), n)),
            "code": Out(data.ArrayLayout(ADC_CODE.shape(), n)),
            "saturated": Out(n),
            "stuck": Out(n),
            "missing": Out(n, init=(1 << n) - 1),
            "valid": Out(1),
            "acquire": Out(1),
        })

    def elaborate(self, platform):
        m = Module()
        sch = self.schedule
        n = self.n_joints
        ratio_log2 = sch.oversampling.bit_length() - 1

        # ------------------------------------------------------------------ schedule
        # `start` and `acquire` are registered from the next phase, so that the phase counter,
        # which changes every clock, drives no combinational logic.
        phase = Signal(range(sch.update_period_cycles + 1))
        last_phase = sch.update_period_cycles
        phase_next = Mux(self.update, 0, Mux(phase == last_phase, last_phase, phase + 1))
        with m.If(self.update):
            m.d.sync += phase.eq(0)
        with m.Elif(phase != last_phase):
            m.d.sync += phase.eq(phase + 1)
        start = Signal()
        acquire = Signal()
        m.d.sync += [
            start.eq(Cat(phase_next == s for s in sch.start_phases).any()),
            acquire.eq(phase_next == sch.start_phases[-1]),
        ]
        m.d.comb += self.acquire.eq(acquire)

        # ------------------------------------------------------------------ frame engine
        timer = Signal(range(max(sch.setup_cycles, sch.sclk_divider, sch.quiet_cycles) + 1))
        falls = Signal(range(_FRAME_BITS + 1))
        shifts = [Signal(_FRAME_BITS, name=f"shift{j}") for j in range(n)]
        frame_done = Signal()
        discard = Signal()          # the frame in flight started before the last tick
        idle = Signal()
        cs_n = Signal(init=1)
        sclk = Signal(init=1)
        m.d.comb += [self.adc.cs_n.eq(cs_n), self.adc.sclk.eq(sclk)]

        def read_bit():
            return [shifts[j].eq(Cat(self.adc.sdata[j], shifts[j][:-1])) for j in range(n)]

        with m.FSM(name="spi"):
            with m.State("IDLE"):
                m.d.comb += idle.eq(1)
                with m.If(start & ~self.update):
                    m.d.sync += [cs_n.eq(0), timer.eq(sch.setup_cycles - 1), falls.eq(0), discard.eq(0)]
                    m.next = "SETUP"
            with m.State("SETUP"):
                m.d.sync += timer.eq(timer - 1)
                with m.If(timer == 0):
                    m.d.sync += [sclk.eq(0), falls.eq(1), timer.eq(sch.sclk_divider - 1), *read_bit()]
                    m.next = "LOW"
            with m.State("LOW"):
                m.d.sync += timer.eq(timer - 1)
                with m.If(timer == 0):
                    m.d.sync += [sclk.eq(1), timer.eq(sch.sclk_divider - 1)]
                    with m.If(falls == _FRAME_BITS):
                        m.d.comb += frame_done.eq(1)
                        m.d.sync += [cs_n.eq(1), timer.eq(sch.quiet_cycles - 1)]
                        m.next = "QUIET"
                    with m.Else():
                        m.next = "HIGH"
            with m.State("HIGH"):
                m.d.sync += timer.eq(timer - 1)
                with m.If(timer == 0):
                    m.d.sync += [sclk.eq(0), falls.eq(falls + 1), timer.eq(sch.sclk_divider - 1), *read_bit()]
                    m.next = "LOW"
            with m.State("QUIET"):
                m.d.sync += timer.eq(timer - 1)
                with m.If(timer == 0):
                    m.next = "IDLE"
        with m.If(self.update & ~idle):
            m.d.sync += discard.eq(1)

        # ------------------------------------------------------------------ per-joint accumulation
        accept = Signal()
        m.d.comb += accept.eq(frame_done & ~discard & ~self.update)
        conversions = Signal(range(sch.oversampling + 1))
        seq_start = Signal()
        m.d.comb += seq_start.eq(accept & (conversions == sch.oversampling - 1))
        with m.If(self.update):
            m.d.sync += conversions.eq(0)
        with m.Elif(accept):
            m.d.sync += conversions.eq(conversions + 1)

        sums, counts, sat_window, stuck_flag = [], [], [], []
        for j in range(n):
            word = shifts[j]
            code = word[:_CODE_BITS]
            frame_ok = word[_CODE_BITS:] == 0
            total = Signal(_CODE_BITS + ratio_log2, name=f"sum{j}")
            good = Signal(range(sch.oversampling + 1), name=f"good{j}")
            sat = Signal(name=f"sat{j}")
            last = Signal(_CODE_BITS, name=f"last_code{j}")
            have_last = Signal(name=f"have_last{j}")
            run = Signal(16, name=f"same_run{j}")
            flag = Signal(name=f"stuck_flag{j}")
            with m.If(self.update):
                m.d.sync += [total.eq(0), good.eq(0), sat.eq(0)]
            with m.Elif(accept & frame_ok):
                m.d.sync += [total.eq(total + code), good.eq(good + 1),
                             sat.eq(sat | (code == 0) | (code == _CODE_MAX))]
            with m.If(accept & frame_ok):
                m.d.sync += [last.eq(code), have_last.eq(1)]
                with m.If(~self.driven[j]):
                    m.d.sync += run.eq(0)
                with m.Elif(have_last & (code == last)):
                    with m.If(run != 0xFFFF):
                        m.d.sync += run.eq(run + 1)
                with m.Else():
                    m.d.sync += run.eq(1)
            m.d.comb += flag.eq((self.stuck_limit != 0) & (run >= self.stuck_limit))
            sums.append(total)
            counts.append(good)
            sat_window.append(sat)
            stuck_flag.append(flag)

        def mean_code(j):
            return Cat(Const(0, ADC_CODE.frac_bits - ratio_log2), sums[j]) if ratio_log2 < ADC_CODE.frac_bits \
                else sums[j]

        # ------------------------------------------------------------------ correction, one joint per clock
        seq_busy = Signal()
        seq_index = Signal(range(n))
        seq_done = Signal()
        diff = Signal(signed(OFFSET_A.width + 1))   # Q13.4: UQ12.4 - Q12.4
        gain_r = Signal(GAIN_Q.shape())
        stage_b = Signal()
        stage_b_index = Signal(range(n))
        stage_c = Signal()
        stage_c_index = Signal(range(n))
        pending = [Signal(CURRENT_A.shape(), name=f"pending_current{j}") for j in range(n)]
        means = [Signal(ADC_CODE.shape(), name=f"mean_code{j}") for j in range(n)]
        for j in range(n):
            m.d.comb += means[j].eq(mean_code(j))
        mean_array = Array(means)

        with m.If(self.update):
            m.d.sync += [seq_busy.eq(0), stage_b.eq(0), stage_c.eq(0), seq_done.eq(0)]
        with m.Else():
            with m.If(seq_start):
                m.d.sync += [seq_busy.eq(1), seq_index.eq(0)]
            with m.If(seq_busy):
                m.d.sync += [
                    diff.eq(mean_array[seq_index] - self.offset[seq_index]),
                    gain_r.eq(self.gain[seq_index]),
                    stage_b.eq(1),
                    stage_b_index.eq(seq_index),
                    seq_index.eq(seq_index + 1),
                ]
                with m.If(seq_index == n - 1):
                    m.d.sync += seq_busy.eq(0)
            with m.Else():
                m.d.sync += stage_b.eq(0)
            # stage b: the product, registered (the multiplier alone in its clock)
            product = Signal(signed(diff.shape().width + GAIN_Q.width))
            m.d.sync += [product.eq(diff * gain_r), stage_c.eq(stage_b), stage_c_index.eq(stage_b_index)]
            # stage c: round, saturate, hold for the tick
            rounded = Signal(signed(product.shape().width - _PRODUCT_SHIFT + 1))
            m.d.comb += rounded.eq((product + (1 << (_PRODUCT_SHIFT - 1))) >> _PRODUCT_SHIFT)
            saturated_current = Mux(rounded > CURRENT_A.max_int, CURRENT_A.max_int,
                                    Mux(rounded < CURRENT_A.min_int, CURRENT_A.min_int, rounded))
            with m.If(stage_c):
                for j in range(n):
                    with m.If(stage_c_index == j):
                        m.d.sync += pending[j].eq(saturated_current)
                with m.If(stage_c_index == n - 1):
                    m.d.sync += seq_done.eq(1)

        # ------------------------------------------------------------------ presentation at the tick
        m.d.sync += self.valid.eq(self.update)
        with m.If(self.update):
            for j in range(n):
                ready = seq_done & (counts[j] == sch.oversampling)
                with m.If(ready):
                    m.d.sync += [self.current[j].eq(pending[j]), self.code[j].eq(means[j])]
                m.d.sync += [
                    self.missing[j].eq(~ready),
                    self.saturated[j].eq(sat_window[j]),
                    self.stuck[j].eq(stuck_flag[j]),
                ]
        return m
