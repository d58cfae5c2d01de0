"""The joint control's update as compiled C: the fast path of ``host_tools.bitexact_control``.

Owns the int64 buffer that holds the state of a ``BitExactJointControl`` (and of its
``BitExactTrajectory``), its layout (:func:`layout`), and the C of one update (:func:`c_source`:
the reaction state machine, the trajectory step and the position loop), built once per machine
into a shared library in the kernel cache by ``host_tools.observer_kernel``'s ``_library``.  The C
does not depend on a robot: n, the update rate, the loop's constants (1/(n·Tc), current limits,
the program's shifts, ``TORQUE_NM.max_int``, ``POSITION_ERROR_LIMIT``) are words of the buffer,
so one library serves every configuration.  It must compute exactly what
``BitExactJointControl.update``'s Python code computes (that code is the reference;
``tests/test_control_kernel.py`` compares them word for word) and holds no format or constant
of its own: the reaction and level codes come from ``hdl.joint_control``, the trajectory's
fraction bits from ``hdl.trajectory``.

Buffer (int64 words; :class:`Layout` gives the offsets, also written into the buffer's header,
which the C reads, so the layout is defined here only)::

    header      SCALARS (config, reaction state, trajectory status) + one offset word per region
    inv_kt, current_limit, kp, kd, kr          n words each
    joints      n records of JOINT_FIELDS (the trajectory state of a joint)
    position, velocity                         n words each (the trajectory's last setpoints)
    --- end of the state (state_words) ---
    inputs      position, velocity, gravity, residual (n each), contact, collision, fault
    outputs     current commands (n)
    image       state_words: the C runs the update on a copy of the state and copies it back
                only if every value stayed exact (else it returns -1 and nothing changed)

How the C reproduces Python's integers: state and inputs are int64; intermediate values are
``__int128``.  Products whose operands are not provably bounded (``Kd·ė``, ``rnd(Δ·inv)·f``) use
GCC's overflow-checked multiplication; the trajectory's s = k·inv must be within ±2^34 (every
legal segment has 0 <= s <= 2^32), which bounds its polynomials (s·s < 2^68 ...).  Every value
stored must fit int64; right shifts of signed values are arithmetic (Python's floor), rounding
half up is ``((x >> (f - 1)) + 1) >> 1``.  A case outside these bounds (or a shift count Python
would refuse, a zero segment length) is refused, and the caller runs the Python code, which
gives the unbounded-integer result (or raises as it does).
"""

from __future__ import annotations

import ctypes
import struct
from dataclasses import dataclass

import numpy as np

from jointguard.hdl.joint_control import (LEVEL_COLLISION, LEVEL_CONTACT, LEVEL_FAULT, POSITION_ERROR_LIMIT,
                                          REACTION_CUT_TORQUE, REACTION_NONE, REACTION_REFLEX, REACTION_ZERO_G,
                                          TORQUE_NM)
from jointguard.hdl.trajectory import _FRAC

from .observer_kernel import _PRELUDE, KernelUnavailable, _library

__all__ = ["ControlKernel", "Layout", "layout", "allocate", "c_source", "check_config", "write_config", "loop_shifts",
           "SCALARS", "JOINT_FIELDS"]

#: Words of a joint's trajectory state (``bitexact_control._Joint``'s attributes, in this order).
JOINT_FIELDS = ("hold", "start", "delta", "inv", "rate", "length", "k", "active", "queued", "q_target", "q_length")
#: Header words, by index.  ``n`` .. ``gravity_shift``: the configuration (written once);
#: ``contact_reaction`` .. ``status``: the state the Python attributes read and write.
SCALARS = ("n", "update_hz", "torque_max", "error_limit", "residual_shift", "gravity_shift", "state_words",
           "contact_reaction", "collision_reaction", "fault_reaction", "reaction", "reaction_level",
           "prev_contact", "prev_collision", "prev_fault", "resume", "updates", "status")
#: Regions after the header: (name, words per joint, extra words).
_REGIONS = (("inv_kt", 1, 0), ("current_limit", 1, 0), ("kp", 1, 0), ("kd", 1, 0), ("kr", 1, 0),
            ("joints", len(JOINT_FIELDS), 0), ("position", 1, 0), ("velocity", 1, 0),
            ("inputs", 4, 3), ("outputs", 1, 0), ("image", 0, 0))
_STATE_END = "inputs"              # the regions before it are the state (copied to the image)

#: Bounds the C takes (module docstring); beyond them the Python code runs.
_S_MAX = 1 << 34
#: Configuration words must be below this in magnitude (so that −x and |x| stay int64).
_CONFIG_MAX = 1 << 62


@dataclass(frozen=True)
class Layout:
    """Word offsets of the regions (``at``: name -> offset) and the buffer's size."""

    n: int
    at: dict
    state_words: int
    size: int


def layout(n: int) -> Layout:
    """The buffer layout for ``n`` joints (module docstring)."""
    at, offset = {}, len(SCALARS) + len(_REGIONS)
    for name, per_joint, extra in _REGIONS:
        at[name] = offset
        offset += per_joint * n + extra
    state_words = at[_STATE_END]
    return Layout(n, at, state_words, offset + state_words)


def allocate(n: int) -> tuple[np.ndarray, Layout]:
    """A zeroed buffer for ``n`` joints, its header's layout words written."""
    lay = layout(n)
    buffer = np.zeros(lay.size, dtype=np.int64)
    buffer[SCALARS.index("n")] = n
    buffer[SCALARS.index("state_words")] = lay.state_words
    for k, (name, _, _) in enumerate(_REGIONS):
        buffer[len(SCALARS) + k] = lay.at[name]
    return buffer, lay


def _defines() -> str:
    lines = [f"#define JG_{name.upper()} {k}" for k, name in enumerate(SCALARS)]
    lines += [f"#define JG_AT_{name.upper()} {len(SCALARS) + k}" for k, (name, _, _) in enumerate(_REGIONS)]
    lines += [f"#define JG_J_{name.upper()} {k}" for k, name in enumerate(JOINT_FIELDS)]
    lines += [f"#define JG_JOINT_WORDS {len(JOINT_FIELDS)}", f"#define JG_FRAC {_FRAC}",
              f"#define JG_S_MAX INT64_C({_S_MAX})"]
    codes = {"REACTION_NONE": REACTION_NONE, "REACTION_ZERO_G": REACTION_ZERO_G, "REACTION_REFLEX": REACTION_REFLEX,
             "REACTION_CUT_TORQUE": REACTION_CUT_TORQUE, "LEVEL_CONTACT": LEVEL_CONTACT,
             "LEVEL_COLLISION": LEVEL_COLLISION, "LEVEL_FAULT": LEVEL_FAULT}
    lines += [f"#define JG_{name} {code}" for name, code in codes.items()]
    return "\n".join(lines)


# The C transcribes BitExactTrajectory.step and BitExactJointControl.update line for line (the
# comments name the Python they stand for); s is the update's state image, ctx the buffer.
_BODY = r"""
#include <string.h>
/* Python's _rnd(x, f) for f >= 0; a negative f (Python raises) or f > 127 is refused */
static inline jg_wide jg_rnd(jg_wide x, int64_t f, int *bad) {
    if (f < 0 || f > 127) { *bad = 1; return 0; }
    return jg_round<jg_wide>(x, (int)f);
}
static inline jg_wide jg_mul(jg_wide a, jg_wide b, int *bad) {
    jg_wide r;
    if (__builtin_mul_overflow(a, b, &r)) { *bad = 1; return 0; }
    return r;
}
/* Python's  -b if x < -b else (b if x > b else x)  (that order) */
static inline jg_wide jg_limit(jg_wide x, jg_wide b) { return x < -b ? -b : (x > b ? b : x); }

/* BitExactTrajectory.step(abort, hold) on the image s: positions, velocities into s */
static void jg_trajectory(int64_t *s, int abort, const int64_t *hold, int *bad) {
    const int64_t n = s[JG_N];
    int64_t *J = s + s[JG_AT_JOINTS], *P = s + s[JG_AT_POSITION], *V = s + s[JG_AT_VELOCITY];
    const jg_wide one = (jg_wide)1 << JG_FRAC;
    const int half = JG_FRAC - 1;
    for (int64_t j = 0; j < n; j++) {
        int64_t *st = J + j * JG_JOINT_WORDS;
        if (abort) { st[JG_J_ACTIVE] = st[JG_J_QUEUED] = 0; st[JG_J_HOLD] = hold[j]; }
        if (!st[JG_J_ACTIVE] && st[JG_J_QUEUED]) {
            const int64_t hold_prev = st[JG_J_HOLD];
            st[JG_J_START] = hold_prev;
            st[JG_J_DELTA] = jg_fit((jg_wide)st[JG_J_Q_TARGET] - hold_prev, bad);
            st[JG_J_HOLD] = st[JG_J_Q_TARGET];
            st[JG_J_LENGTH] = st[JG_J_Q_LENGTH]; st[JG_J_K] = 0; st[JG_J_ACTIVE] = 1; st[JG_J_QUEUED] = 0;
            if (st[JG_J_LENGTH] <= 0) { *bad = 1; return; }          /* Python: // by 0 or a negative */
            st[JG_J_INV] = (int64_t)(((jg_wide)1 << 32) / st[JG_J_LENGTH]);
            /* rate = _rnd(_rnd(delta * inv, 16) * update_hz, 8) */
            const jg_wide r = jg_mul(jg_rnd((jg_wide)st[JG_J_DELTA] * st[JG_J_INV], 16, bad), s[JG_UPDATE_HZ], bad);
            st[JG_J_RATE] = jg_fit(jg_rnd(r, 8, bad), bad);
        }
        if (st[JG_J_ACTIVE] && (jg_wide)st[JG_J_K] + 1 >= st[JG_J_LENGTH]) {
            st[JG_J_ACTIVE] = 0; st[JG_J_K] = st[JG_J_LENGTH];
            P[j] = jg_fit(jg_shl(st[JG_J_HOLD], 16), bad); V[j] = 0;
        } else if (st[JG_J_ACTIVE]) {
            st[JG_J_K] = st[JG_J_K] + 1;
            const jg_wide sv = (jg_wide)st[JG_J_K] * st[JG_J_INV];
            if (sv > JG_S_MAX || sv < -JG_S_MAX) { *bad = 1; return; }
            const jg_wide s3 = ((((((sv * sv >> half) + 1) >> 1) * sv) >> half) + 1) >> 1;
            const jg_wide h = ((((6 * sv - 15 * one) * sv >> half) + 1) >> 1) + 10 * one;
            const jg_wide blend = ((h * s3 >> half) + 1) >> 1;
            const jg_wide u = ((sv * (one - sv) >> half) + 1) >> 1;
            const jg_wide sq = ((u * u >> half) + 1) >> 1;
            const jg_wide vel = sq * 32 - sq * 2;                     /* (sq << 5) - (sq << 1) */
            P[j] = jg_fit(jg_shl(st[JG_J_START], 16) + ((((jg_wide)st[JG_J_DELTA] * blend >> 15) + 1) >> 1), bad);
            V[j] = jg_fit(((((jg_wide)st[JG_J_RATE] * vel) >> half) + 1) >> 1, bad);
        } else {
            P[j] = jg_fit(jg_shl(st[JG_J_HOLD], 16), bad); V[j] = 0;
        }
    }
}

/* BitExactJointControl.update on the image s, inputs and outputs in ctx */
static int jg_control(int64_t *s, int64_t *ctx) {
    int bad = 0;
    const int64_t n = s[JG_N];
    const int64_t *in = ctx + ctx[JG_AT_INPUTS];
    const int64_t *q = in, *v = in + n, *grav = in + 2 * n, *res = in + 3 * n;
    const int64_t contact = in[4 * n], collision = in[4 * n + 1], fault = in[4 * n + 2];
    int64_t *out = ctx + ctx[JG_AT_OUTPUTS];
    /* entering(contact, collision, fault) */
    const int rose_contact = (contact & ~s[JG_PREV_CONTACT]) != 0;
    const int rose_collision = (collision & ~s[JG_PREV_COLLISION]) != 0;
    const int rose_fault = fault && !s[JG_PREV_FAULT];
    const int64_t level = s[JG_REACTION_LEVEL];
    int64_t enter = -1, enter_level = 0;
    if (rose_fault && s[JG_FAULT_REACTION] != JG_REACTION_NONE && level != JG_LEVEL_FAULT) {
        enter = s[JG_FAULT_REACTION]; enter_level = JG_LEVEL_FAULT;
    } else if (rose_collision && s[JG_COLLISION_REACTION] != JG_REACTION_NONE && level < JG_LEVEL_COLLISION) {
        enter = s[JG_COLLISION_REACTION]; enter_level = JG_LEVEL_COLLISION;
    } else if (rose_contact && s[JG_CONTACT_REACTION] != JG_REACTION_NONE && level == 0) {
        enter = s[JG_CONTACT_REACTION]; enter_level = JG_LEVEL_CONTACT;
    }
    s[JG_PREV_CONTACT] = contact; s[JG_PREV_COLLISION] = collision; s[JG_PREV_FAULT] = fault != 0;
    int abort = 0;
    if (enter >= 0) {
        s[JG_REACTION] = enter; s[JG_REACTION_LEVEL] = enter_level; abort = 1; s[JG_RESUME] = 0;
    } else if (s[JG_RESUME]) {
        s[JG_REACTION] = JG_REACTION_NONE; s[JG_REACTION_LEVEL] = 0; abort = 1; s[JG_RESUME] = 0;
    }
    jg_trajectory(s, abort, q, &bad);
    if (bad) return -1;
    const int64_t *sp_pos = s + s[JG_AT_POSITION], *sp_vel = s + s[JG_AT_VELOCITY];
    const int64_t *kp = s + s[JG_AT_KP], *kd = s + s[JG_AT_KD], *kr = s + s[JG_AT_KR];
    const int64_t *inv_kt = s + s[JG_AT_INV_KT], *current_limit = s + s[JG_AT_CURRENT_LIMIT];
    const int64_t reaction = s[JG_REACTION], tmax = s[JG_TORQUE_MAX], elim = s[JG_ERROR_LIMIT];
    const int64_t gravity_shift = s[JG_GRAVITY_SHIFT], residual_shift = s[JG_RESIDUAL_SHIFT];
    for (int64_t j = 0; j < n; j++) {
        jg_wide g;                                                /* align(g, gravity_frac, 20) */
        if (gravity_shift > 0) g = jg_rnd(grav[j], gravity_shift, &bad);
        else if (gravity_shift >= -62) g = jg_shl(grav[j], (int)-gravity_shift);
        else return -1;
        jg_wide total;
        if (reaction == JG_REACTION_ZERO_G) total = g;
        else if (reaction == JG_REACTION_REFLEX) total = g + jg_rnd((jg_wide)kr[j] * res[j], residual_shift, &bad);
        else if (reaction == JG_REACTION_CUT_TORQUE) total = 0;
        else {
            const jg_wide e = jg_limit((jg_wide)sp_pos[j] - jg_shl(q[j], 16), elim);
            total = g + (((e * kp[j] >> 23) + 1) >> 1)
                      + (((jg_mul(kd[j], (jg_wide)sp_vel[j] - v[j], &bad) >> 19) + 1) >> 1);
        }
        const jg_wide tau = jg_limit(total, tmax);
        const jg_wide amps = ((tau * inv_kt[j] >> 36) + 1) >> 1;     /* _rnd(tau * inv_kt, 37) */
        out[j] = jg_fit(jg_limit(amps, current_limit[j]), &bad);
    }
    s[JG_UPDATES] = jg_fit((jg_wide)s[JG_UPDATES] + 1, &bad);
    return bad ? -1 : 0;
}

/* One update: 0, or -1 when the C cannot give Python's result (then nothing changed) */
extern "C" int64_t jg_control_update(int64_t *ctx) {
    int64_t *image = ctx + ctx[JG_AT_IMAGE];
    const size_t bytes = (size_t)ctx[JG_STATE_WORDS] * sizeof(int64_t);
    memcpy(image, ctx, bytes);
    if (jg_control(image, ctx) < 0) return -1;
    memcpy(ctx, image, bytes);
    return 0;
}
"""


def c_source() -> str:
    """The C of ``int64_t jg_control_update(int64_t *buffer)`` (module docstring)."""
    return "\n".join(["/* joint control update (host_tools.control_kernel) */", _PRELUDE, _defines(), _BODY])


def check_config(config) -> None:
    """Raise :class:`KernelUnavailable` for a configuration whose words the C does not take."""
    words = [config.update_hz, TORQUE_NM.max_int, POSITION_ERROR_LIMIT, config.residual_frac, config.gravity_frac,
             *config.inv_kt, *config.current_limit]
    for word in words:
        if not isinstance(word, int) or not -_CONFIG_MAX < word < _CONFIG_MAX:
            raise KernelUnavailable(f"control configuration word {word!r}: the compiled update takes integers "
                                    f"within ±2^62")


def loop_shifts(config) -> tuple[int, int]:
    """``(residual_shift, gravity_shift)``: the rounding shift of K_R·r (UQ4.16 times the
    program's residual format) and of g (its gravity format) to the loop's Q.20."""
    return 16 + config.residual_frac - 20, config.gravity_frac - 20


def write_config(buffer: np.ndarray, lay: Layout, config) -> None:
    """The loop's constants into ``buffer`` (the update rate is the trajectory's word)."""
    n, at = lay.n, lay.at
    residual_shift, gravity_shift = loop_shifts(config)
    for name, value in (("torque_max", TORQUE_NM.max_int), ("error_limit", POSITION_ERROR_LIMIT),
                        ("residual_shift", residual_shift), ("gravity_shift", gravity_shift)):
        buffer[SCALARS.index(name)] = value
    buffer[at["inv_kt"]:at["inv_kt"] + n] = config.inv_kt
    buffer[at["current_limit"]:at["current_limit"] + n] = config.current_limit


class ControlKernel:
    """The compiled update bound to one buffer.

    Parameters
    ----------
    buffer, lay : from :func:`allocate` (configuration written by :func:`write_config`).
    build : compile the library if the kernel cache does not hold it.

    Attributes
    ----------
    source : the C.  library : the loaded library (``observer_kernel._library``).
    build_s : compile time of this construction (s; 0 when cached).
    refused : updates left to the Python code (inputs not n int64 integers each, or the C
        could not give Python's result).
    inputs_at : word offset of the inputs in the buffer (:func:`layout`'s ``inputs``).

    Raises :class:`KernelUnavailable` where no compiler is found.
    """

    def __init__(self, buffer: np.ndarray, lay: Layout, build: bool = True):
        self.source = c_source()
        self.library, self.build_s = _library(self.source, build)
        self.buffer, self.n = buffer, lay.n
        function = self.library.jg_control_update
        function.argtypes, function.restype = (ctypes.c_void_p,), ctypes.c_int64
        self._function = function
        self._inputs_at = 8 * lay.at["inputs"]
        self.inputs_at = lay.at["inputs"]
        # struct packs ints (numpy's too) and refuses, not wraps, one beyond int64 or a float;
        # a ctypes slice reads the outputs back as a list of ints in one step
        self._pack = struct.Struct(f"<{4 * lay.n + 3}q").pack_into
        self._outputs = (ctypes.c_int64 * lay.n).from_buffer(buffer, 8 * lay.at["outputs"])
        self.refused = 0

    def outputs(self) -> list:
        """The last update's current commands (CURRENT_A codes)."""
        return self._outputs[:]

    def update_function(self, model):
        """``model.update`` through the C: a closure over the buffer, the packer and the call
        (the update's Python overhead is most of its cost).  It stores the commands in
        ``model.current_command``; where the C does not take an update it counts it in
        :attr:`refused` and returns ``model.update_python(...)``."""
        pack, function, outputs, buffer, at, n = (self._pack, self._function, self._outputs, self.buffer,
                                                  self._inputs_at, self.n)
        address, python, kernel = buffer.ctypes.data, model.update_python, self

        def update(position, velocity, gravity, residual, contact, collision, fault=False):
            try:
                if len(position) == n and len(velocity) == n and len(gravity) == n and len(residual) == n:
                    pack(buffer, at, *position, *velocity, *gravity, *residual, contact, collision, 1 if fault else 0)
                    if function(address) >= 0:
                        out = model.current_command = outputs[:]
                        return out
            except (TypeError, struct.error):
                pass
            kernel.refused += 1
            return python(position, velocity, gravity, residual, contact, collision, fault)
        update.__doc__ = type(model).update.__doc__
        return update
