"""The model FPGA's update from one sensor sample as one compiled call.

Owns :class:`TopKernel`: C glue, compiled once per machine into the kernel cache by
``host_tools.observer_kernel``'s ``_library`` (it does not depend on a robot: n, the calibration
and the buffers' offsets are words of its buffer), that runs for one sample (ADC codes, encoder
counts, joint velocities in rad/s) what ``BitExactTop.update_sample`` runs in Python:

1. the front end's conversions (``host_tools.loop_observers.FrontEndCodes``, nominal
   registers): ``hdl.adc.adc_current(code << ADC_CODE.frac_bits, offset, gain)`` and
   ``VELOCITY_CPS.to_int(counts/rad · rad/s, saturate=True)``;
2. the top's homing offset and ``POSITION_COUNTS`` wrap (``BitExactTop.update``);
3. the engine's compiled step (``observer_kernel``'s ``jg_update`` on its buffer), the flags
   latched and their masks (bit j of contact / collision = flag 2j / 2j + 1);
4. the joint control's compiled step (``control_kernel``'s ``jg_control_update`` on its buffer).

Steps 3 and 4 are called through their addresses; each step's inputs are written from the last
one's outputs in C, so an update costs one ctypes call.  The glue holds no arithmetic of its own:
steps 1 and 2 transcribe the Python expressions (``tests/test_top_kernel.py`` compares the
compiled and the Python updates), 3 and 4 are the kernels'.  Where it cannot give Python's
result it says how far it went (:meth:`TopKernel.run`) and the caller does the rest in Python:
nothing done (an ADC code or a count beyond the glue's bounds, a velocity that is not finite —
Python raises —, an engine update its kernel refuses), or the engine done and the control left
(the control kernel refused it; it changed nothing).

Velocity rounding, as ``QFormat.to_int``: ``x = c·v`` (one double product), ``s = x / lsb`` (a
power of two: exact), the code ``floor(|s| + 0.5)`` with the sign of ``s >= 0``, saturated;
in C the saturation is taken on the double before the conversion to int64 (the bounds are
integers a double holds exactly, so the comparisons are exact).
"""

from __future__ import annotations

import ctypes
import struct

import numpy as np

from jointguard.hdl.adc import _PRODUCT_SHIFT
from jointguard.hdl.qformat import ADC_CODE, CURRENT_A, POSITION_COUNTS, VELOCITY_CPS

from .observer_kernel import KernelUnavailable, _library

__all__ = ["TopKernel", "HEADER", "NOTHING_DONE", "ENGINE_DONE", "ALL_DONE"]

#: :meth:`TopKernel.run`'s results.
NOTHING_DONE, ENGINE_DONE, ALL_DONE = -1, 1, 2

#: Header words, by index: the configuration, the two steps' addresses and buffers, the input
#: and output regions' offsets (words from the buffer's start).
HEADER = ("n", "engine_step", "engine_buffer", "engine_inputs", "engine_outputs", "control_step",
          "control_buffer", "control_inputs", "adc_shift", "product_shift", "current_min", "current_max",
          "velocity_min", "velocity_max", "velocity_lsb", "wrap_half", "wrap_mask",
          "at_offset", "at_gain", "at_cpr", "at_inputs", "at_outputs")
#: Bounds of the glue's integer inputs (beyond them: nothing done, the Python path): ADC codes
#: in [0, 2^24), counts and home offsets within ±2^60, calibration words within ±2^30.
ADC_LIMIT, COUNT_LIMIT, CALIBRATION_LIMIT = 1 << 24, 1 << 60, 1 << 30

_BODY = r"""
#include <stdint.h>
#include <string.h>
#include <math.h>
typedef int64_t (*jg_engine_step)(int64_t *, int);
typedef int64_t (*jg_control_step)(int64_t *);

static inline double jg_double(const int64_t *word) { double d; memcpy(&d, word, sizeof d); return d; }

/* One update (module docstring): -1 nothing done, 1 the engine done, 2 both done */
extern "C" int64_t jg_top_update(int64_t *t) {
    const int64_t n = t[JG_N];
    const int64_t *offset = t + t[JG_AT_OFFSET], *gain = t + t[JG_AT_GAIN];
    const int64_t *in = t + t[JG_AT_INPUTS];
    const int64_t *adc = in, *counts = in + n;
    const int64_t *home = in + 3 * n;
    const int64_t fresh = in[4 * n], fault = in[4 * n + 1], flags = in[4 * n + 2];
    int64_t *out = t + t[JG_AT_OUTPUTS];               /* now, contact, collision, then the sample */
    int64_t *current = out + 3, *homed = current + n, *vcode = homed + n;
    const int64_t ps = t[JG_PRODUCT_SHIFT], half = t[JG_WRAP_HALF], mask = t[JG_WRAP_MASK];
    const double lsb = jg_double(t + JG_VELOCITY_LSB);
    const double vmin = (double)t[JG_VELOCITY_MIN], vmax = (double)t[JG_VELOCITY_MAX];
    for (int64_t j = 0; j < n; j++) {
        /* hdl.adc.adc_current(code << ADC_CODE.frac_bits, offset, gain) */
        const int64_t a = adc[j];
        if (a < 0 || a >= JG_ADC_LIMIT) return -1;
        const int64_t product = ((a << t[JG_ADC_SHIFT]) - offset[j]) * gain[j];
        const int64_t rounded = (product + ((int64_t)1 << (ps - 1))) >> ps;
        current[j] = rounded < t[JG_CURRENT_MIN] ? t[JG_CURRENT_MIN]
                   : (rounded > t[JG_CURRENT_MAX] ? t[JG_CURRENT_MAX] : rounded);
        /* VELOCITY_CPS.to_int(counts_per_rad * v, saturate=True) */
        const double x = jg_double(t + t[JG_AT_CPR] + j) * jg_double(in + 2 * n + j);
        if (!isfinite(x)) return -1;
        const double s = x / lsb;
        const double r = floor(fabs(s) + 0.5);
        if (s >= 0) vcode[j] = r > vmax ? t[JG_VELOCITY_MAX] : (int64_t)r;
        else vcode[j] = -r < vmin ? t[JG_VELOCITY_MIN] : -(int64_t)r;
        /* the homing offset, POSITION_COUNTS.wrap */
        const int64_t c = counts[j], h = home[j];
        if (c <= -JG_COUNT_LIMIT || c >= JG_COUNT_LIMIT || h <= -JG_COUNT_LIMIT || h >= JG_COUNT_LIMIT) return -1;
        homed[j] = ((c + h + half) & mask) - half;
    }
    /* the engine: its inputs (currents, positions, velocities), its step */
    int64_t *engine = (int64_t *)t[JG_ENGINE_BUFFER];
    memcpy(engine + t[JG_ENGINE_INPUTS], current, (size_t)(3 * n) * sizeof(int64_t));
    const int64_t now = ((jg_engine_step)t[JG_ENGINE_STEP])(engine, (int)fresh);
    if (now < 0) return -1;
    const int64_t latched = flags | now;
    int64_t contact = 0, collision = 0;
    for (int64_t i = 0; i < n; i++) {
        contact |= ((latched >> (2 * i)) & 1) << i;
        collision |= ((latched >> (2 * i + 1)) & 1) << i;
    }
    out[0] = now; out[1] = contact; out[2] = collision;
    /* the control: position, velocity, gravity, residual, contact, collision, fault */
    const int64_t *residual = engine + t[JG_ENGINE_OUTPUTS], *gravity = residual + n;
    int64_t *control = (int64_t *)t[JG_CONTROL_BUFFER];
    int64_t *c_in = control + t[JG_CONTROL_INPUTS];
    memcpy(c_in, homed, (size_t)n * sizeof(int64_t));
    memcpy(c_in + n, vcode, (size_t)n * sizeof(int64_t));
    memcpy(c_in + 2 * n, gravity, (size_t)n * sizeof(int64_t));
    memcpy(c_in + 3 * n, residual, (size_t)n * sizeof(int64_t));
    c_in[4 * n] = contact; c_in[4 * n + 1] = collision; c_in[4 * n + 2] = fault != 0;
    return ((jg_control_step)t[JG_CONTROL_STEP])(control) < 0 ? 1 : 2;
}
"""


def c_source() -> str:
    """The C of ``int64_t jg_top_update(int64_t *buffer)`` (module docstring)."""
    defines = [f"#define JG_{name.upper()} {k}" for k, name in enumerate(HEADER)]
    defines += [f"#define JG_ADC_LIMIT INT64_C({ADC_LIMIT})", f"#define JG_COUNT_LIMIT INT64_C({COUNT_LIMIT})"]
    return "\n".join(["/* the model FPGA's update (host_tools.top_kernel) */", *defines, _BODY])


class TopKernel:
    """The glue bound to one engine kernel, one control kernel and one front end's constants.

    Parameters
    ----------
    engine : ``observer_kernel.ObserverKernel`` (the top's engine model's).
    control : ``control_kernel.ControlKernel`` (the top's joint control model's).
    front_end : ``loop_observers.FrontEndCodes`` (its calibration and counts per radian).
    build : compile the library if the kernel cache does not hold it.

    Attributes
    ----------
    refused : :meth:`run` calls that did not do the whole update (the caller did the rest).

    Raises :class:`~jointguard.host_tools.observer_kernel.KernelUnavailable` where no compiler
    is found or a calibration word is beyond the glue's bounds.
    """

    def __init__(self, engine, control, front_end, build: bool = True):
        n = self.n = engine.n
        if control.n != n or len(front_end.calibration) != n:
            raise ValueError(f"joints: engine {n}, control {control.n}, front end {len(front_end.calibration)}")
        for offset, gain in front_end.calibration:
            if not (abs(offset) < CALIBRATION_LIMIT and abs(gain) < CALIBRATION_LIMIT):
                raise KernelUnavailable(f"calibration (offset {offset}, gain {gain}): the compiled update takes "
                                        f"words within ±2^30")
        self.engine, self.control, self.front_end = engine, control, front_end
        self.source = c_source()
        self.library, self.build_s = _library(self.source, build)
        function = self.library.jg_top_update
        function.argtypes, function.restype = (ctypes.c_void_p,), ctypes.c_int64
        self._function = function
        regions, size = {}, len(HEADER)
        for name, words in (("offset", n), ("gain", n), ("cpr", n), ("inputs", 4 * n + 3), ("outputs", 3 + 3 * n)):
            regions[name], size = size, size + words
        buffer = self.buffer = np.zeros(size, dtype=np.int64)
        self._address = buffer.ctypes.data
        half = 1 << (POSITION_COUNTS.width - 1)
        words = {"n": n, "engine_step": ctypes.cast(engine.library.jg_update, ctypes.c_void_p).value,
                 "engine_buffer": engine.buffer.ctypes.data, "engine_inputs": engine.layout.inputs,
                 "engine_outputs": engine.layout.outputs,
                 "control_step": ctypes.cast(control.library.jg_control_update, ctypes.c_void_p).value,
                 "control_buffer": control.buffer.ctypes.data, "control_inputs": control.inputs_at,
                 "adc_shift": ADC_CODE.frac_bits, "product_shift": _PRODUCT_SHIFT, "current_min": CURRENT_A.min_int,
                 "current_max": CURRENT_A.max_int, "velocity_min": VELOCITY_CPS.min_int,
                 "velocity_max": VELOCITY_CPS.max_int, "wrap_half": half, "wrap_mask": (half << 1) - 1,
                 **{f"at_{name}": at for name, at in regions.items()}}
        for name, value in words.items():
            buffer[HEADER.index(name)] = value
        buffer[HEADER.index("velocity_lsb")] = np.float64(VELOCITY_CPS.lsb).view(np.int64)
        buffer[regions["offset"]:regions["offset"] + n] = [offset for offset, _ in front_end.calibration]
        buffer[regions["gain"]:regions["gain"] + n] = [gain for _, gain in front_end.calibration]
        buffer[regions["cpr"]:regions["cpr"] + n] = np.asarray(front_end.counts_per_rad, dtype=np.float64).view(np.int64)
        # struct refuses (does not wrap) an int beyond int64 and takes numpy's scalars
        self._pack = struct.Struct(f"<{2 * n}q{n}d{n}q3q").pack_into
        self._inputs_at = 8 * regions["inputs"]
        self._outputs = struct.Struct(f"<{3 + 3 * n}q").unpack_from
        self._outputs_at = 8 * regions["outputs"]
        self.refused = 0

    def run(self, adc_codes, position_counts, velocity_rad_s, home_offsets, fresh: bool, fault: bool,
            flags: int) -> int:
        """One update: ``NOTHING_DONE`` (no step changed; the inputs not n numbers each, a value
        beyond the bounds, a velocity not finite, the engine kernel refused), ``ENGINE_DONE``
        (the engine stepped; the control kernel refused and changed nothing) or ``ALL_DONE``.
        ``home_offsets`` (POSITION_COUNTS codes), ``fresh`` (the engine starts afresh),
        ``fault`` (the top's fault input), ``flags``: the engine's latched flags before."""
        try:
            self._pack(self.buffer, self._inputs_at, *adc_codes, *position_counts, *velocity_rad_s, *home_offsets,
                       1 if fresh else 0, 1 if fault else 0, flags)
        except (struct.error, TypeError):
            self.refused += 1
            return NOTHING_DONE
        done = self._function(self._address)
        if done != ALL_DONE:
            self.refused += 1
        return done

    def outputs(self) -> tuple:
        """``(flags of this update, contact mask, collision mask, current codes..., homed
        counts..., velocity codes...)`` of the last :meth:`run` that did the engine."""
        return self._outputs(self.buffer, self._outputs_at)
