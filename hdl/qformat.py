"""Fixed-point formats: the one definition of every Q format used by the gateware and its models.

A :class:`QFormat` ``Qm.f`` (signed) is an integer ``x`` of ``width = 1 + m + f`` bits standing
for ``x / 2**f``; unsigned formats have ``width = m + f``.  The HDL declares its signals with
``fmt.shape()``, the bit-exact models convert with ``fmt.to_int``/``fmt.to_float``, and the tests
read the bounds from here.  Formats that are fixed by the front end (not by a robot's range
analysis) are named at the bottom of this module.  It must not hold any robot-specific format:
those come from the model compiler (``jointguard.host_tools``).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

from amaranth.hdl import signed, unsigned

__all__ = ["QFormat", "FixedPointRangeError", "CURRENT_A", "GAIN_Q", "OFFSET_A", "ADC_CODE",
           "VELOCITY_CPS", "POSITION_COUNTS"]


class FixedPointRangeError(ValueError):
    """A value does not fit its fixed-point format; the message names the value and the range."""


@dataclass(frozen=True)
class QFormat:
    """``Q<int_bits>.<frac_bits>``, two's complement when ``is_signed``.

    Parameters
    ----------
    int_bits : integer bits, sign bit not counted.
    frac_bits : fraction bits; may be negative (a coarse format whose LSB is 2**-frac_bits).
    is_signed : two's complement (True) or unsigned.
    """

    int_bits: int
    frac_bits: int
    is_signed: bool = True
    # (width, lsb, min_int, max_int are computed once per format: cached properties, as the
    # models convert with them every update)

    def __post_init__(self):
        if self.width < 1:
            raise FixedPointRangeError(f"Q{self.int_bits}.{self.frac_bits}: width {self.width} < 1")

    @functools.cached_property
    def width(self) -> int:
        return self.int_bits + self.frac_bits + (1 if self.is_signed else 0)

    @functools.cached_property
    def lsb(self) -> float:
        """The value of one LSB (physical units of the quantity)."""
        return math.ldexp(1.0, -self.frac_bits)

    @functools.cached_property
    def min_int(self) -> int:
        return -(1 << (self.width - 1)) if self.is_signed else 0

    @functools.cached_property
    def max_int(self) -> int:
        return (1 << (self.width - 1)) - 1 if self.is_signed else (1 << self.width) - 1

    @property
    def min_value(self) -> float:
        return self.min_int * self.lsb

    @property
    def max_value(self) -> float:
        return self.max_int * self.lsb

    def shape(self):
        """The Amaranth shape of a signal holding this format."""
        return signed(self.width) if self.is_signed else unsigned(self.width)

    def to_int(self, value: float, *, saturate: bool = False, what: str = "value") -> int:
        """Round ``value`` to the nearest code (ties away from zero).

        Out of range raises :class:`FixedPointRangeError` unless ``saturate``.
        """
        if not math.isfinite(value):
            raise FixedPointRangeError(f"{what} = {value} is not finite; expected a number in {self}")
        scaled = value / self.lsb
        code = int(math.floor(abs(scaled) + 0.5)) * (1 if scaled >= 0 else -1)
        if code < self.min_int or code > self.max_int:
            if saturate:
                return max(self.min_int, min(self.max_int, code))
            raise FixedPointRangeError(
                f"{what} = {value:g} outside {self} range [{self.min_value:g}, {self.max_value:g}]")
        return code

    def to_float(self, code: int) -> float:
        return code * self.lsb

    def wrap(self, code: int) -> int:
        """Two's complement wrap of an integer to this width (what the hardware register does)."""
        mask = (1 << self.width) - 1
        code &= mask
        if self.is_signed and code >> (self.width - 1):
            code -= 1 << self.width
        return code

    def contains(self, low: float, high: float) -> bool:
        return self.min_value <= low and high <= self.max_value

    def __str__(self) -> str:
        return f"{'' if self.is_signed else 'U'}Q{self.int_bits}.{self.frac_bits}"


# ----------------------------------------------------------------------------- front end
# Owned by the sensor front end (hdl/adc.py, hdl/quadrature.py, hdl/frontend.py).  The observer
# reads CURRENT_A and VELOCITY_CPS; calibration tools write OFFSET_A and GAIN_Q.

#: Averaged ADC code, ADC LSB.  UQ12.4: the mean of 2**k (k <= 4) conversions of a 12-bit ADC
#: kept to 1/16 code, so oversampling adds resolution instead of losing it.
ADC_CODE = QFormat(12, 4, is_signed=False)
#: ADC zero-current offset, ADC codes.  Q12.4 (17 bit): +-4096 codes at 1/16 code, so an offset
#: calibrated by averaging is not rounded to a whole code.  Mid-scale (0 A at V_ref/2) is 2048.0.
OFFSET_A = QFormat(12, 4)
#: ADC-to-current gain, A per ADC code.  Q0.20 (21 bit): +-1 A/code at 9.5e-7 A/code, i.e.
#: 0.014 % of the 6.6 mA/code of a 185 mV/A sensor and 0.005 % of the 18.5 mA/code of a 66 mV/A
#: one.  Signed, so a sensor mounted the other way round is corrected by the gain alone.
GAIN_Q = QFormat(0, 20)
#: Motor current after offset/gain correction, A.  Q6.11 (18 bit, one multiplier operand):
#: +-64 A at 0.49 mA.  Covers the whole input range of every ACS712/724-class sensor on a 5 V
#: 12-bit ADC (66 mV/A: +-37.9 A) and is finer than one ADC code (6.6 mA at 185 mV/A).
#: current = round((code - offset) * gain), saturated to this range.
CURRENT_A = QFormat(6, 11)
#: Encoder velocity, motor-side counts/s (4x decoded counts).  Q23.8 (32 bit): +-8.4e6 counts/s
#: at 1/256 counts/s.  Joint rad/s = value * 2*pi / counts_per_joint_rev (robot-specific, applied
#: by the observer).  The quantization bound of the M/T estimate is documented in
#: hdl/quadrature.py.
VELOCITY_CPS = QFormat(23, 8)

# ----------------------------------------------------------------------------- observer
# Owned by the observer engine (hdl/observer_engine.py); its velocity input is VELOCITY_CPS and
# its current input CURRENT_A.  Robot-specific formats come from host_tools.compiler.
#: Joint position, encoder counts after 4x decoding (signed integer, Q31.0).  The observer takes
#: angles modulo one joint revolution (counts_per_joint_rev counts), so any count is valid.
POSITION_COUNTS = QFormat(31, 0)
