"""Range analysis of the observer program: values with formats, intervals and error bounds.

Owns :class:`ProgramBuilder`, which creates the program's values (constants, inputs, parameters,
state) and appends one instruction per operation, in program order, choosing each result's Q
format from the interval of its exact value (:meth:`ProgramBuilder.fit`) and propagating the
bound on |fixed − exact| (``host_tools.compiler``'s module docstring: "Formats and bounds"), and
:class:`RangedValue`, one such value.  The interval helpers (:func:`product_interval`,
:func:`square_interval`, :func:`abs_interval`) are here too.  It knows nothing of robots or of
the observer's equations (``host_tools.emit_observer``) and allocates no registers
(``host_tools.assembly``).
"""

from __future__ import annotations

import math

from jointguard.hdl.isa import Opcode
from jointguard.hdl.qformat import QFormat

from .program import ObserverCompileError

__all__ = ["ProgramBuilder", "RangedValue", "product_interval", "square_interval", "abs_interval"]


class RangedValue:
    """One value of the program: its format, the interval of its exact value (``low``/``high``
    with the parameters anywhere in their writable ranges, which sizes the format;
    ``elow``/``ehigh`` at their programmed values, which the error propagation uses), the bound
    ``error`` on |fixed − exact| and ``mag`` on |fixed|.  ``kind`` is const, input, param, state,
    trig or temp; ``loc`` (space, address) is set by the assembly; ``code`` holds a constant's
    code or a parameter's (init, max, nominal)."""

    __slots__ = ("fmt", "low", "high", "error", "mag", "name", "unit", "kind", "loc", "code", "uses", "vid",
                 "elow", "ehigh")

    def __init__(self, kind, fmt, low, high, error, mag, name, unit, elow=None, ehigh=None):
        self.kind, self.fmt, self.low, self.high = kind, fmt, low, high
        self.error, self.mag, self.name, self.unit = error, mag, name, unit
        # the interval of the exact value with the parameters at their programmed values: what
        # the error propagation uses (low/high, with the writable ranges, size the format)
        self.elow = low if elow is None else elow
        self.ehigh = high if ehigh is None else ehigh
        self.loc = None
        self.code = None
        self.uses = []
        self.vid = None

    @property
    def emax(self) -> float:
        return max(abs(self.elow), abs(self.ehigh))


def product_interval(a_low, a_high, b_low, b_high):
    """Interval of x·y for x in [a_low, a_high], y in [b_low, b_high]."""
    ends = [a_low * b_low, a_low * b_high, a_high * b_low, a_high * b_high]
    return min(ends), max(ends)


def square_interval(low, high):
    """Interval of x² for x in [low, high] (not the product of two independent values)."""
    if low >= 0:
        return low * low, high * high
    if high <= 0:
        return high * high, low * low
    return 0.0, max(low * low, high * high)


def abs_interval(low, high):
    """Interval of |x| for x in [low, high]."""
    if low >= 0:
        return low, high
    if high <= 0:
        return -high, -low
    return 0.0, max(-low, high)


class ProgramBuilder:
    """Builds values and instructions, with formats, intervals and errors, in program order.

    Attributes
    ----------
    W : the word width (bits of every register and operand).
    XW : the ALU's intermediate width, 2W + 4 bits.
    frac_cap : the most fraction bits a value may take (2W).
    code : the emitted instructions, in order, as dicts whose operands are :class:`RangedValue`
        (the assembly gives them addresses).
    values : every value created, in order (``RangedValue.vid`` indexes it).
    """

    RESCALE_GUARD = 4

    def __init__(self, word_width: int):
        self.W = word_width
        self.XW = 2 * word_width + 4
        self.frac_cap = 2 * word_width
        self.code: list[dict] = []
        self.values: list[RangedValue] = []

    # ---------------------------------------------------------------- formats
    def fit(self, name, unit, low, high, error, frac_cap=None, exact_at_cap=True):
        """Format for a value whose exact interval is [low, high] and error ``error`` before
        this operation's rounding; returns (fmt, total error, magnitude bound)."""
        if not (math.isfinite(low) and math.isfinite(high) and math.isfinite(error)):
            raise ObserverCompileError(
                f"value '{name}' has a non-finite range [{low:g}, {high:g}] {unit} (error {error:g})")
        cap = self.frac_cap if frac_cap is None else min(frac_cap, self.frac_cap)
        peak = max(abs(low), abs(high))
        m = math.ceil(math.log2(peak)) if peak > 0 else self.W - 1 - cap
        m = max(m, self.W - 1 - cap)
        while True:
            if m > self.W - 2:
                raise ObserverCompileError(
                    f"value '{name}' ranges over [{low:.4g}, {high:.4g}] {unit}: it needs {m + 1} integer "
                    f"bits but the {self.W}-bit word keeps at most {self.W - 2} (plus sign) and one fraction "
                    f"bit; reduce the robot's limits or masses, or compile with a wider word_width")
            f = min(self.W - 1 - m, cap)
            rounding = 0.0 if (f >= cap and exact_at_cap) else math.ldexp(1.0, -(f + 1))
            mag = peak + error + rounding
            if mag <= math.ldexp(1.0, m) - math.ldexp(1.0, -f):
                return QFormat(m, f), error + rounding, mag
            m += 1

    def _new(self, kind, fmt, low, high, error, mag, name, unit, elow=None, ehigh=None):
        v = RangedValue(kind, fmt, low, high, error, mag, name, unit, elow, ehigh)
        v.vid = len(self.values)
        self.values.append(v)
        return v

    # ---------------------------------------------------------------- leaves
    def const(self, value: float, name: str, unit: str, fmt: QFormat | None = None) -> RangedValue:
        value = float(value)
        if fmt is None:
            peak = abs(value)
            m = max(math.ceil(math.log2(peak)) if peak > 0 else -self.W, self.W - 1 - self.frac_cap)
            while True:
                if m > self.W - 2:
                    raise ObserverCompileError(
                        f"constant '{name}' = {value:.4g} {unit} does not fit the {self.W}-bit word")
                fmt = QFormat(m, min(self.W - 1 - m, self.frac_cap))
                code = int(round(value / fmt.lsb))
                if fmt.min_int <= code <= fmt.max_int:
                    break
                m += 1
        code = int(round(value / fmt.lsb))
        if not fmt.min_int <= code <= fmt.max_int:
            raise ObserverCompileError(f"constant '{name}' = {value:g} {unit} outside {fmt}")
        v = self._new("const", fmt, value, value, abs(code * fmt.lsb - value), abs(code * fmt.lsb), name, unit)
        v.code = code
        return v

    def raw_const(self, code: int, name: str) -> RangedValue:
        fmt = QFormat(self.W - 1, 0)
        v = self._new("const", fmt, code, code, 0.0, abs(code), name, "")
        v.code = int(code)
        return v

    def leaf(self, kind, fmt, low, high, error, name, unit, mag=None, elow=None, ehigh=None) -> RangedValue:
        return self._new(kind, fmt, low, high, error,
                         max(abs(low), abs(high)) + error if mag is None else mag, name, unit, elow, ehigh)

    # ---------------------------------------------------------------- emission
    def _emit(self, op, dst, a, b, la=0, lb=0, shift=0, gate=False, export=0, flag=0, note=""):
        for src in (a, b):
            src.uses.append(len(self.code))
        self._check_alu(op, a, b, la, lb)
        self.code.append(dict(op=op, dst=dst, a=a, b=b, la=la, lb=lb, shift=shift, gate=gate,
                              export=export, flag=flag, note=note))

    def sincos(self, sin_v: RangedValue, cos_v: RangedValue, position: RangedValue, scale: RangedValue,
               shift: int, name: str) -> None:
        """SINCOS: ``sin_v``, ``cos_v`` (trig leaves, sized by the caller) of the phase
        rnd(position·scale, shift); they take two adjacent registers."""
        self._emit(Opcode.SINCOS, (sin_v, cos_v), position, scale, shift=shift, note=name)

    def _check_alu(self, op, a, b, la, lb):
        if op in (Opcode.MUL, Opcode.SINCOS):
            bits = a.fmt.width + b.fmt.width
        else:
            bits = max(a.fmt.width + la, b.fmt.width + lb) + 1
        if bits > self.XW - 1 or max(la, lb) > 127:
            raise ObserverCompileError(
                f"operands '{a.name}' ({a.fmt}) and '{b.name}' ({b.fmt}) of {Opcode(op).mnemonic} need a "
                f"{bits}-bit intermediate; the ALU has {self.XW}: their scales differ too much")

    def _result(self, name, unit, low, high, error, frac_cap, exact_at_cap=True, fmt=None, dst=None,
                elow=None, ehigh=None):
        if dst is not None:
            fmt = dst.fmt
        if fmt is None:
            fmt, error, mag = self.fit(name, unit, low, high, error, frac_cap, exact_at_cap)
        else:
            rounding = math.ldexp(1.0, -(fmt.frac_bits + 1)) if fmt.frac_bits < frac_cap else 0.0
            error += rounding
            mag = max(abs(low), abs(high)) + error
        if dst is not None:
            return dst
        return self._new("temp", fmt, low, high, error, mag, name, unit, elow, ehigh)

    def _aligned(self, a: RangedValue, b: RangedValue, fd: int):
        """Operands aligned for an add-like op, rescaling an operand much finer than the result."""
        limit = fd + self.RESCALE_GUARD
        if a.fmt.frac_bits > limit and a.kind == "temp":
            a = self.rescale(a, limit)
        if b.fmt.frac_bits > limit and b.kind == "temp":
            b = self.rescale(b, limit)
        top = max(a.fmt.frac_bits, b.fmt.frac_bits, fd)
        return a, b, top - a.fmt.frac_bits, top - b.fmt.frac_bits, top - fd

    def rescale(self, a: RangedValue, frac: int) -> RangedValue:
        zero = self.const(0.0, "zero", a.unit, fmt=a.fmt)
        fmt, error, mag = self.fit(f"{a.name} (rescaled)", a.unit, a.low, a.high, a.error, frac, exact_at_cap=False)
        d = self._new("temp", fmt, a.low, a.high, error, mag, f"{a.name} (rescaled)", a.unit, a.elow, a.ehigh)
        self._emit(Opcode.ADD, d, a, zero, 0, 0, a.fmt.frac_bits - fmt.frac_bits, note=d.name)
        return d

    # ---------------------------------------------------------------- operations
    def mul(self, a, b, name, unit, fmt=None, dst=None, error=None, gate=False, export=0, square=False,
            frac_cap=None):
        """a·b; ``frac_cap`` limits the fraction bits of the result (e.g. to what a following
        sum can use, so that it needs no rescaling instruction)."""
        if square:          # a·a: the interval of a square, not of a product of two values
            low, high = square_interval(a.low, a.high)
            elow, ehigh = square_interval(a.elow, a.ehigh)
        else:
            low, high = product_interval(a.low, a.high, b.low, b.high)
            elow, ehigh = product_interval(a.elow, a.ehigh, b.elow, b.ehigh)
        cap = a.fmt.frac_bits + b.fmt.frac_bits
        if error is None:
            err = a.emax * b.error + b.emax * a.error + a.error * b.error
        else:               # the error is defined elsewhere; size the format by |fixed| <= mag_a·mag_b
            err = max(0.0, a.mag * b.mag - max(abs(low), abs(high)))
        if frac_cap is not None and frac_cap < cap and fmt is None and dst is None:
            fmt, _, _ = self.fit(name, unit, low, high, err, frac_cap, exact_at_cap=False)
        d = self._result(name, unit, low, high, err, cap, fmt=fmt, dst=dst, elow=elow, ehigh=ehigh)
        if error is not None and dst is None:
            d.error = error
        self._emit(Opcode.MUL, d, a, b, shift=cap - d.fmt.frac_bits, gate=gate, export=export, note=name)
        if d.fmt.frac_bits > cap:
            raise ObserverCompileError(f"internal: product '{name}' finer than its operands")
        return d

    def square(self, a, name, unit):
        return self.mul(a, a, name, unit, square=True)

    def addsub(self, op, a, b, name, unit, fmt=None, dst=None, error=None, gate=False, export=0):
        if op == Opcode.ADD:
            low, high = a.low + b.low, a.high + b.high
            elow, ehigh = a.elow + b.elow, a.ehigh + b.ehigh
        else:
            low, high = a.low - b.high, a.high - b.low
            elow, ehigh = a.elow - b.ehigh, a.ehigh - b.elow
        cap = max(a.fmt.frac_bits, b.fmt.frac_bits)
        if error is None:
            err = a.error + b.error
        else:
            err = max(0.0, a.mag + b.mag - max(abs(low), abs(high)))
        d = self._result(name, unit, low, high, err, cap, fmt=fmt, dst=dst, elow=elow, ehigh=ehigh)
        if error is not None and dst is None:
            d.error = error
        a, b, la, lb, s = self._aligned(a, b, d.fmt.frac_bits)
        self._emit(op, d, a, b, la, lb, s, gate=gate, export=export, note=name)
        return d

    def add(self, a, b, name, unit, **kw):
        return self.addsub(Opcode.ADD, a, b, name, unit, **kw)

    def sub(self, a, b, name, unit, **kw):
        return self.addsub(Opcode.SUB, a, b, name, unit, **kw)

    def clamp(self, a, bound, name, unit, fmt=None, dst=None, error=None, export=0):
        """|result| <= bound (bound >= 0 a constant or parameter)."""
        bmax = max(abs(bound.low), abs(bound.high))
        low = min(0.0, max(a.low, -bmax))
        high = max(0.0, min(a.high, bmax))
        ebmax = bound.emax
        elow, ehigh = min(0.0, max(a.elow, -ebmax)), max(0.0, min(a.ehigh, ebmax))
        # clamp(·, ±b) is 1-Lipschitz in the value and in the bound
        err = a.error + bound.error if error is None else error
        fmt = fmt or (dst.fmt if dst is not None else None)
        if fmt is None:
            fmt, _, _ = self.fit(name, unit, low, high, err if math.isfinite(err) else a.mag,
                                 max(a.fmt.frac_bits, bound.fmt.frac_bits))
        top = max(a.fmt.frac_bits, bound.fmt.frac_bits, fmt.frac_bits)
        rounding = math.ldexp(1.0, -(fmt.frac_bits + 1)) if top > fmt.frac_bits else 0.0
        mag = min(max(abs(low), abs(high)) + (err if math.isfinite(err) else math.inf) + rounding,
                  bound.mag + rounding)
        d = dst or self._new("temp", fmt, low, high, err + rounding, mag, name, unit, elow, ehigh)
        if dst is not None and not mag <= fmt.max_value:
            raise ObserverCompileError(f"internal: clamp '{name}' does not fit {fmt}")
        self._emit(Opcode.CLAMP, d, a, bound, top - a.fmt.frac_bits, top - bound.fmt.frac_bits,
                   top - fmt.frac_bits, export=export, note=name)
        return d

    def sgnsel(self, a, b, name, unit, error=None):
        """sgn(a)·b in b's format: a exact, or ``error`` the caller's bound on the result (an odd
        function of an inexact a whose value vanishes where the sign can be wrong)."""
        if a.error != 0.0 and error is None:
            raise ObserverCompileError(f"internal: sign of an inexact value in '{name}'")
        bmax = max(abs(b.low), abs(b.high))
        d = self._new("temp", b.fmt, -bmax, bmax, b.error if error is None else error, b.mag, name, unit,
                      -b.emax, b.emax)
        self._emit(Opcode.SGNSEL, d, a, b, 0, 0, 0, note=name)
        return d

    def absolute(self, a, name, unit):
        """|a| = sgn(a)·a (one SGNSEL) in a's format; its error is a's (|·| is 1-Lipschitz)."""
        low, high = abs_interval(a.low, a.high)
        elow, ehigh = abs_interval(a.elow, a.ehigh)
        d = self._new("temp", a.fmt, low, high, a.error, a.mag, name, unit, elow, ehigh)
        self._emit(Opcode.SGNSEL, d, a, a, 0, 0, 0, note=name)
        return d

    def cmp(self, a, threshold, flag, name):
        top = max(a.fmt.frac_bits, threshold.fmt.frac_bits)
        self._emit(Opcode.CMP, None, a, threshold, top - a.fmt.frac_bits, top - threshold.fmt.frac_bits,
                   0, flag=flag, note=name)

    def test(self, a, b, name):
        """Set the condition bit: |a| > b.  The error analysis assumes the exact observer takes
        the same branch (a and b exact, or a choice that does not matter: max())."""
        top = max(a.fmt.frac_bits, b.fmt.frac_bits)
        self._emit(Opcode.TEST, None, a, b, top - a.fmt.frac_bits, top - b.fmt.frac_bits, 0, note=name)

    def csel(self, a, b, name, unit):
        """a if the condition bit is set else b (the branch of the last :meth:`test`)."""
        low, high = min(a.low, b.low), max(a.high, b.high)
        elow, ehigh = min(a.elow, b.elow), max(a.ehigh, b.ehigh)
        cap = max(a.fmt.frac_bits, b.fmt.frac_bits)
        d = self._result(name, unit, low, high, max(a.error, b.error), cap, elow=elow, ehigh=ehigh)
        a, b, la, lb, s = self._aligned(a, b, d.fmt.frac_bits)
        self._emit(Opcode.CSEL, d, a, b, la, lb, s, note=name)
        return d

    def tighten(self, v: RangedValue, low: float, high: float, error: float) -> None:
        """Replace the interval-arithmetic range of ``v`` (already emitted) by a known one, with
        ``error`` against the exact value it now stands for (e.g. a polynomial for a function)."""
        v.low, v.high, v.elow, v.ehigh, v.error = low, high, low, high, error
        v.mag = min(v.mag, max(abs(low), abs(high)) + error)
        if max(abs(low), abs(high)) + error > v.fmt.max_value:
            raise ObserverCompileError(f"internal: '{v.name}' does not fit {v.fmt}")
