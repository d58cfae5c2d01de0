"""The observer program's update step as compiled C: the fast path of the bit-exact model.

Owns :class:`ObserverKernel`: the program's instructions, and its sin/cos unit, generated as C
(compiled as C++ by the project's C++ compiler, ``host_tools.cxxrtl.find_compiler``), built once
per program into a shared library in the kernel cache (``sim.kernels.cache_dir``; the file name
hashes the source, the compiler's identity and its flags, so a program is compiled once per
machine; deleting the files is safe), loaded with ctypes (``PyDLL``: calls keep the GIL), and
the int64 buffer it works on in place (registers, run-time parameters, inputs, outputs).  When to build is
``host_tools.bitexact``'s choice (``BitExactObserver(compiled=...)``).  It must compute exactly
what ``host_tools.bitexact``'s generated Python step computes (that step is the reference;
``tests/test_observer_kernel.py`` compares them bit for bit) and holds no arithmetic of its own
beyond the instruction set's and ``hdl.sincos.cordic_sincos``'s.

How the C reproduces Python's integers.  Registers, parameters and inputs are int64 (words are
at most 63 bits); every ALU value is ``__int128``: a product of two int64 values or a sum of two
int64 values shifted left by at most 62 bits cannot overflow it.  Left shifts are
multiplications by a power of two (no shift of a negative value); right shifts of signed
integers are arithmetic in GCC and Clang (and in C++20), i.e. Python's floor shift, so rounding
half up is ``((x >> (s - 1)) + 1) >> 1`` as in Python.  Every value written to a register is
checked to fit int64; if one does not (a program whose formats are broken, or out-of-range
inputs), the kernel reports it and changes nothing, and the caller runs the Python step for
that update instead (so results stay those of unbounded integers).  Inputs out of their formats
are reported the same way (the caller's check then raises its usual error).

The sin/cos unit (:func:`cordic_c_source`) is ``cordic_sincos``'s loop written in C with the
program's own ``CordicParameters`` (P, Fz, the guard bits, ``start_code`` and ``atan_table``
read from the parameters object): the same quadrant split, micro-rotations with floor shifts
and final round half up.  x and y stay within the bound ``K_N·√2·(start_code + N)`` (the
vector starts at length √2·start_code; each micro-rotation lengthens it by √(1 + 4^−i) and its
two truncations move it by less than √2 LSB) and z within ``2^(Fz−3) + Σ atan_table``: the
generator picks int64 where both bounds are below 2^62 (every program the compiler emits:
P = 32, Fz = 37, FI = 37: x, y below 2^37.0, z below 2^35.7), ``__int128`` where they are
below 2^126, and refuses the program otherwise (or where the atan table leaves int64).  So one
C call runs the whole update, sin/cos included: its result is this update's flag word (negative: refused), and it also writes the exports' codes and the
same in N·m (``code * lsb`` in double, what Python's ``int * float`` gives).
"""

from __future__ import annotations

import ctypes
import hashlib
import math
import os
import re
import struct
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jointguard.hdl.isa import NO_WRITE, Opcode, Space
from jointguard.hdl.qformat import CURRENT_A, POSITION_COUNTS, VELOCITY_CPS
from jointguard.hdl.sincos import CordicParameters
from jointguard.sim.kernels import cache_dir

from .program import ObserverProgram

__all__ = ["ObserverKernel", "KernelUnavailable", "KernelNotBuilt", "Int64Registers", "KERNEL_FLAGS", "c_source",
           "cordic_c_source", "cordic_codes"]

#: Flags of every kernel compiled (part of the cache key).  -O2: on the UR5's step (1083
#: instructions; g++ 12, shared machine) 2.1 us per call for 2.7 s of compiler CPU, against
#: 2.8 us / 1.9 s at -Og and 8.5 us / 1.0 s at -O0.
KERNEL_FLAGS = ("-x", "c++", "-std=gnu++17", "-O2", "-shared", "-fPIC", "-fno-strict-aliasing")

#: Buffer words before the register file (spare: the flags come back as the call's result).
_HEADER = 1
#: The int64 words a program's values must fit in the C (else the Python step runs).
_WORD_MAX = 63
_ALU_MAX = 126
_SHIFT_MAX = 62

_PRELUDE = """\
#include <stdint.h>
typedef __int128 jg_wide;
/* Python's a << k (k <= 62, |a| < 2**63): a multiplication, no shift of a negative value */
static inline jg_wide jg_shl(int64_t a, int k) { return (jg_wide)a * ((jg_wide)1 << k); }
/* round half up of x / 2**s (hdl.sincos._round_shift, s >= 0): >> of a signed integer is
   arithmetic in GCC and Clang (Python's floor) */
template <typename T> static inline T jg_round(T x, int s) { return s ? ((x >> (s - 1)) + 1) >> 1 : x; }
static inline jg_wide jg_abs(jg_wide x) { return x < 0 ? -x : x; }
static inline jg_wide jg_clamp(jg_wide x, jg_wide b) { return x > b ? b : (x < -b ? -b : x); }
static inline jg_wide jg_sgnsel(int64_t a, jg_wide b) { return a > 0 ? b : (a < 0 ? -b : 0); }
/* a register value: the int64 it is, and a note if it is not one */
static inline int64_t jg_fit(jg_wide x, int *bad) { int64_t y = (int64_t)x; *bad |= (jg_wide)y != x; return y; }
"""

#: Exported by every library: (sin, cos) codes of ``count`` phase codes (tests, benchmarks).
_SINCOS_MANY = """\
extern "C" void jg_sincos_many(const int64_t *phase, int64_t *out, int64_t count) {
    for (int64_t i = 0; i < count; i++) jg_sincos(phase[i], &out[2 * i], &out[2 * i + 1]);
}
"""


class KernelUnavailable(RuntimeError):
    """The compiled step cannot run this program here (the message says why)."""


class KernelNotBuilt(KernelUnavailable):
    """The program's library is not in the cache, and building it was not asked for."""


@dataclass(frozen=True)
class _Layout:
    """Word offsets in the kernel's int64 buffer: the exports' codes (2n int64) are followed by
    the same in N·m (2n doubles)."""

    registers: int
    params: int
    inputs: int
    outputs: int
    size: int


def _layout(program: ObserverProgram) -> _Layout:
    n = program.n_dof
    registers = _HEADER
    params = registers + program.register_count
    inputs = params + len(program.params)
    outputs = inputs + 3 * n
    return _Layout(registers, params, inputs, outputs, outputs + 4 * n)


def _cordic_types(params: CordicParameters) -> tuple[str, str]:
    """C types of x, y and of z in :func:`cordic_c_source` (module docstring: the bounds)."""
    vector = params.gain * math.sqrt(2.0) * (params.start_code + params.iterations) * (1 + 1e-9) + 1
    angle = (1 << (params.angle_frac_bits - 3)) + sum(params.atan_table)
    if params.phase_bits > 62 or params.guard_bits > 62 or params.atan_table[0] >= 1 << 62:
        raise KernelUnavailable(f"phase_bits = {params.phase_bits}, guard_bits = {params.guard_bits}, angle_frac_bits "
                                f"= {params.angle_frac_bits}; the compiled step takes at most 62, 62 and 64")
    types = []
    for what, bound in (("x, y", vector), ("z", angle)):
        if bound < 2.0 ** 62:
            types.append("int64_t")
        elif bound < 2.0 ** 126 and vector / 2.0 ** params.guard_bits < 2.0 ** 62:
            types.append("jg_wide")
        else:
            raise KernelUnavailable(f"CORDIC {what} up to {bound:.3g}: the compiled step holds them in __int128 "
                                    f"(below 2^126) and sin/cos in int64")
    return types[0], types[1]


def cordic_c_source(params: CordicParameters) -> str:
    """C of ``jg_sincos(phase, &sin, &cos)``: ``hdl.sincos.cordic_sincos`` for ``params``
    (module docstring), its constants read from ``params``.  Needs :data:`_PRELUDE`.  Raises
    :class:`KernelUnavailable` where the values would not fit."""
    vector, angle = _cordic_types(params)
    p, fz = params.phase_bits, params.angle_frac_bits
    table = ", ".join(_literal(code) for code in params.atan_table)
    return f"""\
/* hdl.sincos.cordic_sincos: {params} */
static const int64_t JG_ATAN[{params.iterations}] = {{{table}}};
static inline void jg_sincos(int64_t phase, int64_t *sin_out, int64_t *cos_out) {{
    phase &= INT64_C({(1 << p) - 1});
    const int quadrant = (int)(phase >> {p - 2});
    {angle} z = (({angle})(phase & INT64_C({(1 << (p - 2)) - 1})) << {fz - p}) - (({angle})1 << {fz - 3});
    {vector} x = {_literal(params.start_code)}, y = x;
    for (int i = 0; i < {params.iterations}; i++) {{
        const {vector} xs = x >> i, ys = y >> i;
        if (z >= 0) {{ x -= ys; y += xs; z -= JG_ATAN[i]; }}
        else {{ x += ys; y -= xs; z += JG_ATAN[i]; }}
    }}
    const int64_t c = (int64_t)jg_round(x, {params.guard_bits}), s = (int64_t)jg_round(y, {params.guard_bits});
    switch (quadrant) {{
        case 0: *sin_out = s; *cos_out = c; break;
        case 1: *sin_out = c; *cos_out = -s; break;
        case 2: *sin_out = -s; *cos_out = -c; break;
        default: *sin_out = -c; *cos_out = s; break;
    }}
}}
"""


def _check_program(program: ObserverProgram) -> None:
    """Raise :class:`KernelUnavailable` where the int64/__int128 arithmetic would not be exact (the
    CORDIC's own limits: :func:`_cordic_types`)."""
    if program.alu_width > _ALU_MAX or program.word_width > _WORD_MAX:
        raise KernelUnavailable(f"ALU {program.alu_width} bits / words {program.word_width} bits: the compiled "
                                f"step holds ALU values in __int128 (at most {_ALU_MAX}) and words in int64 "
                                f"(at most {_WORD_MAX})")
    word = 1 << _WORD_MAX
    for what, codes in (("register init", program.register_init), ("parameter init", program.initial_params())):
        for code in codes:
            if not -word <= code < word:
                raise KernelUnavailable(f"{what} code {code} does not fit int64")
    for k, ins in enumerate(program.instructions):
        if ins.la > _SHIFT_MAX or ins.lb > _SHIFT_MAX or ins.shift > 127 or ins.flag > 62:
            raise KernelUnavailable(f"instruction {k} ({ins}): shifts la, lb at most {_SHIFT_MAX}, s at most 127, "
                                    "flag at most 62 in the compiled step")


def _literal(code: int) -> str:
    return f"INT64_C({code})" if code >= 0 else f"(-INT64_C({-code - 1}) - 1)"


class _Dataflow:
    """The program in SSA form: which C value each operand reads (the same resolution as the
    Python generator's: a register not yet written in this update and not state reads its
    initial code, a constant)."""

    def __init__(self, program: ObserverProgram):
        self.program = program
        init = program.register_init
        self.state = sorted(set(program.state_registers["residual"]) | set(program.state_registers["momentum_prev"]))
        state = set(self.state)
        last: dict[int, str] = {}         # register -> C name of its current value
        self.reads: list[tuple[str, str]] = []
        self.export_value: list[str] = []

        def read(operand):
            space, index = operand
            if space == Space.PARAM:
                return f"P[{index}]"
            if space == Space.INPUT:
                return f"I[{index}]"
            if index in last:
                return last[index]
            if index in state:
                return f"q{index}"
            return _literal(init[index])

        for k, ins in enumerate(program.instructions):
            a, b = read(ins.a), read(ins.b)
            if ins.gate:
                b = f"(fresh ? INT64_C(0) : {b})"
            self.reads.append((a, b))
            if ins.op == Opcode.SINCOS:
                last[ins.dst], last[ins.dst + 1] = f"s{k}", f"c{k}"
            elif ins.op not in NO_WRITE:
                last[ins.dst] = f"v{k}"
            self.export_value.append(read((Space.REG, ins.dst)) if ins.export else "")
        self.final = {addr: last.get(addr, f"q{addr}") for addr in self.state}


#: The ALU value of each writing operation (before the rounding shift), as the Python step's:
#: a, b the operands, xa, xb the operands shifted left by la, lb.
_ALU_VALUE = {Opcode.MUL: "(jg_wide){a} * {b}", Opcode.ADD: "{xa} + {xb}", Opcode.SUB: "{xa} - {xb}",
              Opcode.CLAMP: "jg_clamp({xa}, {xb})", Opcode.SGNSEL: "jg_sgnsel({a}, {xb})",
              Opcode.CSEL: "cond ? {xa} : {xb}"}


def _shl(operand: str, k: int) -> str:
    return f"jg_shl({operand}, {k})" if k else f"(jg_wide){operand}"


def _round(value: str, s: int) -> str:
    return f"jg_round<jg_wide>({value}, {s})" if s else f"({value})"


def _statement(flow: _Dataflow, k: int) -> list[str]:
    """C lines of instruction ``k``."""
    ins = flow.program.instructions[k]
    a, b = flow.reads[k]
    op, s = ins.op, ins.shift
    xa, xb = _shl(a, ins.la), _shl(b, ins.lb)
    if op == Opcode.SINCOS:
        mask = (1 << flow.program.cordic.phase_bits) - 1
        phase = f"(int64_t)({_round(f'(jg_wide){a} * {b}', s)} & (jg_wide)INT64_C({mask}))"
        return [f"int64_t s{k}, c{k}; jg_sincos({phase}, &s{k}, &c{k});"]
    if op == Opcode.CMP:
        return [f"if (jg_abs({xa}) > {xb}) flags |= INT64_C({1 << ins.flag});"]
    if op == Opcode.TEST:
        return [f"cond = jg_abs({xa}) > {xb};"]
    x = _ALU_VALUE[op].format(a=a, b=b, xa=xa, xb=xb)
    return [f"const int64_t v{k} = jg_fit({_round(x, s)}, &bad);"]


def c_source(program: ObserverProgram) -> str:
    """The C source of ``program``'s step: ``int64_t jg_update(int64_t *buffer, int fresh)``,
    this update's flag word, or -1 when a value left int64, -2 when an input is outside its
    format (then nothing is stored); and ``jg_sincos_many``.  Raises :class:`KernelUnavailable`
    for a program the C cannot run exactly."""
    _check_program(program)
    flow = _Dataflow(program)
    n = program.n_dof
    lay = _layout(program)
    low = [fmt.min_int for fmt in (CURRENT_A, POSITION_COUNTS, VELOCITY_CPS) for _ in range(n)]
    high = [fmt.max_int for fmt in (CURRENT_A, POSITION_COUNTS, VELOCITY_CPS) for _ in range(n)]
    # code * lsb as Python's int * float: the int rounded to a double, one IEEE multiplication
    lsb = [program.residual_format.lsb] * n + [program.gravity_format.lsb if program.gravity_format is not None
                                               else 0.0] * n
    lines = [f"extern \"C\" int64_t jg_update(int64_t *ctx, int fresh) {{",
             f"    const int64_t *P = ctx + {lay.params}, *I = ctx + {lay.inputs};",
             f"    int64_t *R = ctx + {lay.registers}, *OUT = ctx + {lay.outputs};",
             f"    double *OUT_NM = (double *)(ctx + {lay.outputs + 2 * n});",
             "    int64_t flags = 0; int cond = 0; int bad = 0;",
             "    (void)P; (void)I; (void)fresh; (void)cond;",
             f"    for (int i = 0; i < {3 * n}; i++) if (I[i] < JG_LOW[i] || I[i] > JG_HIGH[i]) return -2;"]
    used = " ".join(" ".join(flow.reads[k]) + " " + flow.export_value[k] for k in range(len(program.instructions)))
    used += " " + " ".join(flow.final.values())
    for addr in sorted({int(x) for x in re.findall(r"\bq(\d+)\b", used)}):
        lines.append(f"    const int64_t q{addr} = R[{addr}];")
    for k, ins in enumerate(program.instructions):
        lines.append(f"    /* {k}: {ins.note.replace('*/', '* /')} */")
        lines += ["    " + line for line in _statement(flow, k)]
        if ins.export:
            lines.append(f"    const int64_t e{k} = {flow.export_value[k]};")
    lines.append("    if (bad) return -1;")
    lines += [f"    R[{addr}] = {value};" for addr, value in flow.final.items()]
    lines += [f"    OUT[{ins.export - 1}] = e{k};" for k, ins in enumerate(program.instructions) if ins.export]
    lines.append(f"    static const double LSB[{2 * n}] = {{{', '.join(x.hex() for x in lsb)}}};")
    lines.append(f"    for (int i = 0; i < {2 * n}; i++) OUT_NM[i] = (double)OUT[i] * LSB[i];")
    lines += ["    return flags;", "}"]
    parts = [f"/* observer step of {program.robot_name}: {len(program.instructions)} instructions "
             f"(host_tools.observer_kernel) */", _PRELUDE, cordic_c_source(program.cordic),
             f"static const int64_t JG_LOW[{3 * n}] = {{{', '.join(map(_literal, low))}}};",
             f"static const int64_t JG_HIGH[{3 * n}] = {{{', '.join(map(_literal, high))}}};",
             "\n".join(lines), _SINCOS_MANY]
    return "\n\n".join(parts)


class Int64Registers:
    """A run of the kernel's int64 buffer read and written as a list of Python ints (``==``
    against a list or tuple compares the values; writes outside int64 raise)."""

    def __init__(self, words, start: int, count: int):
        self._view = (ctypes.c_int64 * count).from_buffer(words, start * 8)
        self._count = count

    def __len__(self) -> int:
        return self._count

    def __getitem__(self, index):
        return self._view[index]

    def __setitem__(self, index, value) -> None:
        if isinstance(index, slice):
            values = [int(v) for v in value]
            if len(range(*index.indices(self._count))) != len(values):
                raise ValueError(f"cannot resize the register file: {len(values)} values for slice {index}")
            for v in values:
                self._fits(v)
            self._view[index] = values
            return
        self._view[index] = self._fits(int(value))

    @staticmethod
    def _fits(value: int) -> int:
        if not -(1 << 63) <= value < 1 << 63:
            raise OverflowError(f"register code {value} does not fit int64 (the compiled step's word)")
        return value

    def __iter__(self):
        return iter(self._view[:])

    def __eq__(self, other) -> bool:
        if isinstance(other, (Int64Registers, list, tuple)):
            return self._view[:] == list(other)
        return NotImplemented

    def __repr__(self) -> str:
        return repr(self._view[:])


_libraries: dict = {}


def _library(source: str, build: bool) -> tuple[ctypes.PyDLL, float]:
    """The compiled library of ``source`` (from the cache, or built if ``build``) and the build
    time (s, 0 when cached).  Raises :class:`KernelUnavailable` without a compiler,
    :class:`KernelNotBuilt` when it is not cached and ``build`` is False."""
    from .cxxrtl import CompilerNotFound, _compiler_id, find_compiler

    try:
        compiler = find_compiler()
    except CompilerNotFound as error:
        raise KernelUnavailable(str(error)) from None
    digest = hashlib.sha256()
    for part in (source, _compiler_id(compiler), " ".join(KERNEL_FLAGS)):
        digest.update(part.encode())
        digest.update(b"\0")
    key = digest.hexdigest()[:20]
    if key in _libraries:
        return _libraries[key], 0.0
    path = cache_dir() / f"jg_observer_{key}.so"
    build_s = 0.0
    if not path.exists():
        if not build:
            raise KernelNotBuilt(f"{path.name} is not in the kernel cache {path.parent}")
        start = time.perf_counter()
        source_path = path.with_suffix(".cc")
        fd, tmp_source = tempfile.mkstemp(dir=path.parent, suffix=".cc")
        with os.fdopen(fd, "w") as handle:
            handle.write(source)
        os.replace(tmp_source, source_path)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".so")
        os.close(fd)
        result = subprocess.run([compiler, *KERNEL_FLAGS, "-o", tmp, str(source_path)], capture_output=True, text=True)
        if result.returncode != 0:
            Path(tmp).unlink(missing_ok=True)
            tail = "\n  ".join((result.stderr or result.stdout).splitlines()[-10:])
            raise RuntimeError(f"{compiler} failed on the observer kernel {source_path} (exit {result.returncode}):\n  {tail}")
        os.replace(tmp, path)     # atomic: a concurrent run never loads a half-written library
        build_s = time.perf_counter() - start
    # PyDLL, not CDLL: a call keeps the GIL.  A kernel runs for a few microseconds; releasing the
    # GIL and taking it back around it costs more than that while another thread is alive (the
    # emulator's CAN notifier, blocked in its receive): an engine update in the emulator took
    # 12-15 µs through CDLL, 7 µs through CDLL with the notifier stopped and 7 µs through PyDLL
    library = ctypes.PyDLL(str(path))
    _libraries[key] = library
    return library, build_s


class ObserverKernel:
    """One program's compiled step and the buffer it runs on (module docstring).

    Parameters
    ----------
    program : ObserverProgram
    build : compile the library if the cache does not hold it (else raise
        :class:`KernelNotBuilt`).

    Attributes
    ----------
    registers, params : :class:`Int64Registers` over the buffer (the register file, the
        run-time parameters), initialized to the program's initial codes.
    source : the generated C.  library_path : the shared library.
    build_s : compile time of this construction (s; 0 when the library came from the cache).
    refused : updates :meth:`run` left to the caller (inputs not in-range integer codes, or a
        value beyond int64).

    Raises :class:`KernelUnavailable` when the program or the machine cannot run it.
    """

    def __init__(self, program: ObserverProgram, build: bool = True):
        self.program = program
        self.source = c_source(program)
        self.library, self.build_s = _library(self.source, build)
        self.library_path = Path(self.library._name)
        lay = self.layout = _layout(program)
        self.buffer = np.zeros(lay.size, dtype=np.int64)
        self._address = self.buffer.ctypes.data
        self.registers = Int64Registers(self.buffer, lay.registers, program.register_count)
        self.params = Int64Registers(self.buffer, lay.params, len(program.params))
        self.registers[:] = program.register_init
        self.params[:] = program.initial_params()
        n = self.n = program.n_dof
        self._update = self.library.jg_update
        self._update.argtypes, self._update.restype = (ctypes.c_void_p, ctypes.c_int), ctypes.c_int64
        # struct, not numpy or ctypes, for the inputs: it refuses (does not wrap) an int beyond
        # int64 and takes any integer (numpy's too); one unpack reads the outputs
        self._pack_inputs = struct.Struct(f"<{3 * n}q").pack_into
        self._inputs_at = 8 * lay.inputs
        self._outputs = struct.Struct(f"<{2 * n}q{2 * n}d").unpack_from
        self._outputs_at = 8 * lay.outputs
        self.refused = 0

    def run(self, current_codes, position_counts, velocity_codes, fresh: bool):
        """One update: ``(residual, gravity, residual_nm, gravity_nm, flags of this update)``
        (tuples: the exports' codes and the same in N·m), or None when an input is not an
        in-range integer code or a value left int64 (nothing changed: the caller decides, with
        the Python step)."""
        n = self.n
        try:
            if len(current_codes) != n or len(position_counts) != n or len(velocity_codes) != n:
                self.refused += 1
                return None
        except TypeError:             # not sized: the Python step takes any iterable
            self.refused += 1
            return None
        buffer = self.buffer
        try:
            self._pack_inputs(buffer, self._inputs_at, *current_codes, *position_counts, *velocity_codes)
        except struct.error:
            try:                      # as int() takes them (floats truncate), as the Python step does
                self._pack_inputs(buffer, self._inputs_at, *[int(c) for c in current_codes],
                                  *[int(c) for c in position_counts], *[int(c) for c in velocity_codes])
            except (TypeError, ValueError, OverflowError, struct.error):
                self.refused += 1
                return None
        flags = self._update(self._address, fresh)
        if flags < 0:
            self.refused += 1
            return None
        return (*self.outputs(), flags)

    def outputs(self) -> tuple:
        """The last update's ``(residual, gravity, residual_nm, gravity_nm)`` as :meth:`run`
        gives them (also after an update run on the buffer from C: ``host_tools.top_kernel``)."""
        n = self.n
        out = self._outputs(self.buffer, self._outputs_at)
        return out[:n], out[n:2 * n], out[2 * n:3 * n], out[3 * n:]

    def sincos_codes(self, phases) -> np.ndarray:
        """(sin, cos) codes, shape (len(phases), 2), of UQ0.P phase codes by this kernel's
        sin/cos unit (tests and benchmarks)."""
        return _sincos_many(self.library, phases)


def cordic_codes(params: CordicParameters, phases, build: bool = True) -> np.ndarray:
    """(sin, cos) codes, shape (len(phases), 2), by :func:`cordic_c_source` for ``params``
    alone (its own small library in the kernel cache): tests and benchmarks."""
    library, _ = _library(f"{_PRELUDE}\n{cordic_c_source(params)}\n{_SINCOS_MANY}", build)
    return _sincos_many(library, phases)


def _sincos_many(library, phases) -> np.ndarray:
    phases = np.ascontiguousarray(phases, dtype=np.int64)
    out = np.empty((len(phases), 2), dtype=np.int64)
    function = library.jg_sincos_many
    function.argtypes, function.restype = (ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64), None
    function(phases.ctypes.data, out.ctypes.data, len(phases))
    return out
