"""Simulation model of an AD7476-class 12-bit SPI ADC, with a timing checker.

Owns the behaviour of one ADC as seen on its three pins (CS, SCLK, SDATA) in an Amaranth
simulation, checked against the datasheet limits (``jointguard.board.AD7476_LIMITS``, which
``jointguard.hdl.adc`` also reads to check its parameters).  It does not model the Hall sensor in
front of the ADC (the testbench supplies the input voltage) and it must not touch any gateware.

Behaviour (AD7476/AD7477/AD7478 datasheet, serial interface section):

* the falling edge of CS puts the track-and-hold into hold (the input voltage is sampled at
  that instant) and starts the conversion; it also enables SDATA, which shows the first of the
  four leading zeros;
* each following SCLK falling edge clocks out the next bit: three more leading zeros, then the
  12-bit result MSB first (bit 0 appears after the 15th falling edge);
* the 16th SCLK falling edge returns SDATA to three-state (modelled as the pull-up level 1);
* code = floor(V / V_ref * 4096), clamped to 0..4095.

The controller under test is expected to read SDATA on the SCLK falling edges (the datasheet's
recommended way: with t4 <= 40 ns and SCLK <= 20 MHz the data of the previous falling edge is
valid there).

Timing checks, each recorded as a violation string (and raised as :class:`Ad7476TimingError` when
the model is ``strict``): quiet time ``t_quiet`` from the end of a frame (the later of CS rising
and the 16th SCLK falling edge) to the next CS falling edge; CS high time ``t1``; CS-to-SCLK setup
``t2`` (CS falling to the first SCLK falling edge); SCLK period (20 MHz maximum) and SCLK low and
high times ``t5``/``t6`` (>= 0.4 of the SCLK period); CS rising before the 16th SCLK falling edge
(an aborted conversion).

The model samples the pins at every edge of the simulator's ``sync`` clock, so times are
measured with a resolution of one clock period.  A controller whose pins are registered outputs
in that clock domain (as ``hdl/adc.py``'s) is observed exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

from jointguard.board import AD7476_LIMITS, Ad7476Limits

__all__ = ["Ad7476Limits", "AD7476_LIMITS", "Ad7476TimingError", "Ad7476Model", "ClockEdgeCounter",
           "voltage_to_code"]




class Ad7476TimingError(AssertionError):
    """The controller violated an AD7476 timing requirement; the message names it and the values."""


def voltage_to_code(volts: float, vref_v: float, bits: int = 12) -> int:
    """ADC transfer function: ``floor(V / V_ref * 2**bits)`` clamped to ``0 .. 2**bits - 1``."""
    full = 1 << bits
    if not math.isfinite(volts):
        raise ValueError(f"ADC input voltage {volts!r} is not finite")
    return max(0, min(full - 1, math.floor(volts / vref_v * full)))


class ClockEdgeCounter:
    """Counts the edges of the simulator's ``sync`` clock, for device models that sleep between
    events (add ``counter.process`` once; give the counter to every model).

    Attributes
    ----------
    clock_hz : the clock frequency (Hz).
    edges : clock edges so far.
    """

    def __init__(self, clock_hz: float):
        if not clock_hz > 0:
            raise ValueError(f"clock_hz = {clock_hz}; expected > 0")
        self.clock_hz = float(clock_hz)
        self.edges = 0

    async def process(self, ctx) -> None:
        async for _ in ctx.tick():
            self.edges += 1


@dataclass
class _FrameState:
    prev_cs: int = 1
    prev_sclk: int = 1
    frame_end_t: float = -math.inf      # end of the previous frame (bus relinquished)
    cs_rise_t: float = -math.inf
    cs_fall_t: float | None = None      # None: no conversion in progress
    falls: int = 0                      # SCLK falling edges in this frame
    last_fall_t: float | None = None
    last_rise_t: float | None = None
    word: int = 0


class Ad7476Model:
    """One AD7476 on three simulator signals.

    Parameters
    ----------
    cs_n, sclk : Amaranth signals (1 bit) driven by the controller; CS is active low.
    sdata : Amaranth signal (1 bit) driven by this model.
    clock_hz : frequency of the simulator's ``sync`` clock (Hz); converts clock edges to time.
    voltage : input voltage (V): a float, or a callable ``f(t_s) -> V`` of the simulation time in
        seconds (sampled at each CS falling edge).  :meth:`set_voltage` replaces it at run time.
    vref_v : reference voltage (V), the full-scale input.  AD7476: V_ref = V_DD.
    strict : raise :class:`Ad7476TimingError` at the first violation (fails the simulation, and
        so the test); otherwise violations are only recorded in :attr:`violations`.
    responding : ``False`` models a missing or dead ADC: SDATA stays at the pull-up level (1).
    limits : datasheet limits (default :data:`AD7476_LIMITS`).
    name : label of the violation messages.
    timebase : a :class:`ClockEdgeCounter` shared by the models of one simulation.  Without it
        the model wakes at every clock edge; with it, only while CS is low (much faster when
        conversions are sparse), with identical behaviour.

    Attributes
    ----------
    violations : list of str, every timing violation seen, with its time.
    conversions : list of (t_s, code), every conversion started (CS falling edge).
    frames_completed : number of frames that received all 16 SCLK falling edges.
    """

    def __init__(self, cs_n, sclk, sdata, *, clock_hz: float, voltage: float | Callable[[float], float] = 0.0,
                 vref_v: float = 5.0, strict: bool = True, responding: bool = True,
                 limits: Ad7476Limits = AD7476_LIMITS, name: str = "ad7476",
                 timebase: "ClockEdgeCounter | None" = None):
        if not clock_hz > 0:
            raise ValueError(f"clock_hz = {clock_hz}; expected > 0")
        if not vref_v > 0:
            raise ValueError(f"vref_v = {vref_v}; expected > 0")
        self.cs_n, self.sclk, self.sdata = cs_n, sclk, sdata
        self.clock_hz = float(clock_hz)
        self.vref_v = float(vref_v)
        self.strict = strict
        self.responding = responding
        self.limits = limits
        self.name = name
        self._voltage = voltage
        self.timebase = timebase
        if timebase is not None and timebase.clock_hz != self.clock_hz:
            raise ValueError(f"timebase counts a {timebase.clock_hz:g} Hz clock; the model was given "
                             f"clock_hz = {self.clock_hz:g}")
        self._state = _FrameState()
        self.violations: list[str] = []
        self.conversions: list[tuple[float, int]] = []
        self.frames_completed = 0

    def set_voltage(self, voltage: float | Callable[[float], float]) -> None:
        """Replace the input: a voltage (V) or a callable of time (s)."""
        self._voltage = voltage

    def voltage_at(self, t_s: float) -> float:
        return float(self._voltage(t_s)) if callable(self._voltage) else float(self._voltage)

    def _violation(self, t_s: float, text: str) -> None:
        message = f"{self.name} at t = {t_s * 1e9:.1f} ns: {text}"
        self.violations.append(message)
        if self.strict:
            raise Ad7476TimingError(message)

    def check(self) -> None:
        """Raise :class:`Ad7476TimingError` listing every recorded violation (for non-strict use)."""
        if self.violations:
            raise Ad7476TimingError(f"{len(self.violations)} AD7476 timing violation(s):\n  "
                                    + "\n  ".join(self.violations))

    async def process(self, ctx) -> None:
        """The model, to be added with ``sim.add_process(model.process)``."""
        period = 1.0 / self.clock_hz
        ctx.set(self.sdata, 1)
        if self.timebase is None:
            edge = 0
            async for _, _, cs, sclk in ctx.tick().sample(self.cs_n, self.sclk):
                # Sampled values are those held during the previous cycle: a change seen now was
                # made by the previous clock edge, edge number `edge - 1`.
                self.observe(ctx, (edge - 1) * period, cs, sclk)
                edge += 1
        else:
            # Asleep while CS is high; woken by CS falling, then clock by clock until CS rises.
            # Times and SDATA updates are those of the clock-by-clock mode above.
            while True:
                cs_fell, sclk = await ctx.negedge(self.cs_n).changed(self.sclk)
                if not cs_fell:
                    self._state.prev_sclk = sclk      # SCLK moving while CS is high: ignored
                    continue
                edge = self.timebase.edges - 1        # the edge that made CS fall
                while True:
                    _, _, cs, sclk = await ctx.tick().sample(self.cs_n, self.sclk)
                    self.observe(ctx, edge * period, cs, sclk)
                    edge += 1
                    if cs:
                        break

    def observe(self, ctx, t: float, cs: int, sclk: int) -> None:
        """Pins ``cs``, ``sclk`` as changed by the clock edge at time ``t`` (s): what
        :meth:`process` does at every clock edge (``ctx.set`` drives SDATA).  Public for a driver
        that runs the pins elsewhere and replays their changes through the model
        (``host_tools.top_sim``'s compiled devices); calls with unchanged pins do nothing."""
        lim = self.limits
        st = self._state
        eps = 1e-3 / self.clock_hz          # tolerance for float comparisons of whole periods
        if cs != st.prev_cs:
            if cs == 0:
                if t - st.cs_rise_t < lim.t1_cs_high_s - eps:
                    self._violation(t, f"CS high for {(t - st.cs_rise_t) * 1e9:.1f} ns; "
                                       f"t1 >= {lim.t1_cs_high_s * 1e9:.0f} ns")
                if t - st.frame_end_t < lim.t_quiet_s - eps:
                    self._violation(t, f"quiet time {(t - st.frame_end_t) * 1e9:.1f} ns before CS fell; "
                                       f"t_quiet >= {lim.t_quiet_s * 1e9:.0f} ns")
                st.cs_fall_t = t
                st.falls = 0
                st.last_fall_t = st.last_rise_t = None
                volts = self.voltage_at(t)
                code = voltage_to_code(volts, self.vref_v, lim.resolution_bits)
                self.conversions.append((t, code))
                st.word = code      # 16-bit frame: 4 zeros then 12 bits, MSB first
                if self.responding:
                    ctx.set(self.sdata, (st.word >> 15) & 1)
            else:
                st.cs_rise_t = t
                if st.cs_fall_t is not None and st.falls < lim.bits_per_frame:
                    self._violation(t, f"CS rose after {st.falls} SCLK falling edges; a conversion "
                                       f"needs {lim.bits_per_frame} (aborted, AD7476 powers down "
                                       "if fewer than 10)")
                if st.cs_fall_t is not None:
                    st.frame_end_t = t     # CS rises after the 16th falling edge: the later one
                st.cs_fall_t = None
                ctx.set(self.sdata, 1)
        if cs == 0 and st.cs_fall_t is not None and sclk != st.prev_sclk:
            if sclk == 0:
                if st.falls == 0:
                    if t - st.cs_fall_t < lim.t2_cs_setup_s - eps:
                        self._violation(t, f"CS to first SCLK falling edge {(t - st.cs_fall_t) * 1e9:.1f} ns; "
                                           f"t2 >= {lim.t2_cs_setup_s * 1e9:.0f} ns")
                elif st.falls < lim.bits_per_frame:
                    sclk_period = t - st.last_fall_t
                    if sclk_period < 1.0 / lim.sclk_max_hz - eps:
                        self._violation(t, f"SCLK period {sclk_period * 1e9:.1f} ns "
                                           f"({1e-6 / sclk_period:.2f} MHz); at most "
                                           f"{lim.sclk_max_hz / 1e6:.0f} MHz")
                    low = st.last_rise_t - st.last_fall_t
                    high = t - st.last_rise_t
                    floor_s = lim.sclk_min_phase * max(sclk_period, 1.0 / lim.sclk_max_hz)
                    if low < floor_s - eps or high < floor_s - eps:
                        self._violation(t, f"SCLK low {low * 1e9:.1f} ns / high {high * 1e9:.1f} ns; "
                                           f"each >= {lim.sclk_min_phase:g} x period = {floor_s * 1e9:.1f} ns")
                st.falls += 1
                st.last_fall_t = t
                if st.falls < lim.bits_per_frame:
                    if self.responding:
                        ctx.set(self.sdata, (st.word >> (15 - st.falls)) & 1)
                elif st.falls == lim.bits_per_frame:
                    self.frames_completed += 1
                    st.frame_end_t = t
                    ctx.set(self.sdata, 1)      # three-state: the pull-up wins
            else:
                st.last_rise_t = t
        st.prev_cs, st.prev_sclk = cs, sclk
