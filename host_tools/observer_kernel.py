"""The observer program's update step as compiled C: the fast path of the bit-exact model.

Owns :class:`ObserverKernel`: the program's instructions generated as C (compiled as C++ by
the project's C++ compiler, ``host_tools.cxxrtl.find_compiler``), built once per program into a
shared library in the kernel cache (``sim.kernels.cache_dir``; the file name hashes the source,
the compiler's identity and its flags, so a program is compiled once per machine; deleting the
files is safe), loaded with ctypes, and the int64 buffer it works on in place (registers,
run-time parameters, inputs, outputs, sin/cos phases and values).  When to build is
``host_tools.bitexact``'s choice (``BitExactObserver(compiled=...)``).  It must compute exactly what ``host_tools.bitexact``'s generated Python step
computes (that step is the reference; ``tests/test_observer_kernel.py`` compares them bit for
bit) and holds no arithmetic of its own beyond the instruction set's: the sin/cos unit stays
``hdl.sincos.cordic_sincos``, called from Python between C segments.

How the C reproduces Python's integers.  Registers, parameters and inputs are int64 (words are
at most 63 bits); every ALU value is ``__int128``: a product of two int64 values or a sum of two
int64 values shifted left by at most 62 bits cannot overflow it.  Left shifts are
multiplications by a power of two (no shift of a negative value); right shifts of ``__int128``
are arithmetic in GCC and Clang, i.e. Python's floor shift, so rounding half up is
``((x >> (s - 1)) + 1) >> 1`` as in Python.  Every value written to a register is checked to fit
int64; if one does not (a program whose formats are broken, or out-of-range inputs), the kernel
reports it and changes nothing, and the caller runs the Python step for that update instead
(so results stay those of unbounded integers).  Inputs out of their formats are reported the
same way (the caller's check then raises its usual error).

The program is split in segments at the sin/cos unit: the program is written in SSA form (one
C value per instruction), a "phase" function evaluates only what the SINCOS phases depend on
and stores the phases; Python looks each sin/cos up (``cordic_sincos``, through the caller's
cache) and stores them; the "update" function then runs the whole program with those values.
Phases that depend on other sin/cos values would take one phase function per depth; every
program the compiler emits today has one (its phases are joint positions times a constant): two
C calls per update, whatever the number of joints.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import re
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jointguard.hdl.isa import NO_WRITE, Opcode, Space
from jointguard.hdl.qformat import CURRENT_A, POSITION_COUNTS, VELOCITY_CPS
from jointguard.sim.kernels import cache_dir

from .program import ObserverProgram

__all__ = ["ObserverKernel", "KernelUnavailable", "KernelNotBuilt", "Int64Registers", "KERNEL_FLAGS", "c_source"]

#: Flags of every kernel compiled (part of the cache key).  -O2: on the UR5's step (1083
#: instructions; g++ 12, shared machine) 2.1 us per call for 2.7 s of compiler CPU, against
#: 2.8 us / 1.9 s at -Og and 8.5 us / 1.0 s at -O0.
KERNEL_FLAGS = ("-x", "c++", "-std=gnu++17", "-O2", "-shared", "-fPIC", "-fno-strict-aliasing")

#: Buffer words before the register file: fresh (in), this update's flags (out), two spare.
_HEADER = 4
_FRESH, _FLAGS = 0, 1
#: The int64 words a program's values must fit in the C (else the Python step runs).
_WORD_MAX = 63
_ALU_MAX = 126
_SHIFT_MAX = 62

_PRELUDE = """\
#include <stdint.h>
typedef __int128 jg_wide;
/* Python's a << k (k <= 62, |a| < 2**63): a multiplication, no shift of a negative value */
static inline jg_wide jg_shl(int64_t a, int k) { return (jg_wide)a * ((jg_wide)1 << k); }
/* round half up of x / 2**s: GCC's >> of a signed __int128 is arithmetic (Python's floor) */
static inline jg_wide jg_round(jg_wide x, int s) { return s ? ((x >> (s - 1)) + 1) >> 1 : x; }
static inline jg_wide jg_abs(jg_wide x) { return x < 0 ? -x : x; }
static inline jg_wide jg_clamp(jg_wide x, jg_wide b) { return x > b ? b : (x < -b ? -b : x); }
static inline jg_wide jg_sgnsel(int64_t a, jg_wide b) { return a > 0 ? b : (a < 0 ? -b : 0); }
/* a register value: the int64 it is, and a note if it is not one */
static inline int64_t jg_fit(jg_wide x, int *bad) { int64_t y = (int64_t)x; *bad |= (jg_wide)y != x; return y; }
"""


class KernelUnavailable(RuntimeError):
    """The compiled step cannot run this program here (the message says why)."""


class KernelNotBuilt(KernelUnavailable):
    """The program's library is not in the cache, and building it was not asked for."""


@dataclass(frozen=True)
class _Layout:
    """Word offsets in the kernel's int64 buffer."""

    registers: int
    params: int
    inputs: int
    outputs: int
    phases: int
    sincos: int
    size: int


def _layout(program: ObserverProgram) -> _Layout:
    n = program.n_dof
    n_sincos = sum(ins.op == Opcode.SINCOS for ins in program.instructions)
    registers = _HEADER
    params = registers + program.register_count
    inputs = params + len(program.params)
    outputs = inputs + 3 * n
    phases = outputs + 2 * n
    sincos = phases + n_sincos
    return _Layout(registers, params, inputs, outputs, phases, sincos, sincos + 2 * n_sincos)


def _check_program(program: ObserverProgram) -> None:
    """Raise :class:`KernelUnavailable` where the int64/__int128 arithmetic would not be exact."""
    if program.alu_width > _ALU_MAX or program.word_width > _WORD_MAX:
        raise KernelUnavailable(f"ALU {program.alu_width} bits / words {program.word_width} bits: the compiled "
                                f"step holds ALU values in __int128 (at most {_ALU_MAX}) and words in int64 "
                                f"(at most {_WORD_MAX})")
    if program.cordic.phase_bits > 62:
        raise KernelUnavailable(f"phase_bits = {program.cordic.phase_bits}; the compiled step takes at most 62")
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
        self.deps: list[set[int]] = []    # instructions whose values each instruction reads
        self.export_value: list[str] = []
        writer: dict[str, int] = {}       # C name -> instruction
        self.sincos_index: dict[int, int] = {}
        last_test = None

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
            deps = {writer[name] for name in (read(ins.a), read(ins.b)) if name in writer}
            if ins.op == Opcode.CSEL and last_test is not None:
                deps.add(last_test)
            self.deps.append(deps)
            if ins.op == Opcode.TEST:
                last_test = k
            if ins.op == Opcode.SINCOS:
                self.sincos_index[k] = len(self.sincos_index)
                last[ins.dst], last[ins.dst + 1] = f"s{k}", f"c{k}"
                writer[f"s{k}"] = writer[f"c{k}"] = k
            elif ins.op not in NO_WRITE:
                last[ins.dst] = f"v{k}"
                writer[f"v{k}"] = k
            self.export_value.append(read((Space.REG, ins.dst)) if ins.export else "")
        self.final = {addr: last.get(addr, f"q{addr}") for addr in self.state}
        # sin/cos depth: 0 when the phase needs no sin/cos value
        self.depth: dict[int, int] = {}
        for k in self.sincos_index:
            closure = self.closure([k])
            inner = [self.depth[j] for j in closure if j in self.sincos_index and j != k]
            self.depth[k] = 1 + max(inner) if inner else 0

    def closure(self, targets) -> list[int]:
        """The instructions ``targets``' operands depend on, and the targets, in program order."""
        seen, stack = set(), list(targets)
        while stack:
            k = stack.pop()
            if k in seen:
                continue
            seen.add(k)
            if self.program.instructions[k].op == Opcode.SINCOS and k not in targets:
                continue                  # its value is read from the buffer
            stack.extend(self.deps[k])
        return sorted(seen)


#: The ALU value of each writing operation (before the rounding shift), as the Python step's:
#: a, b the operands, xa, xb the operands shifted left by la, lb.
_ALU_VALUE = {Opcode.MUL: "(jg_wide){a} * {b}", Opcode.ADD: "{xa} + {xb}", Opcode.SUB: "{xa} - {xb}",
              Opcode.CLAMP: "jg_clamp({xa}, {xb})", Opcode.SGNSEL: "jg_sgnsel({a}, {xb})",
              Opcode.CSEL: "cond ? {xa} : {xb}"}


def _shl(operand: str, k: int) -> str:
    return f"jg_shl({operand}, {k})" if k else f"(jg_wide){operand}"


def _round(value: str, s: int) -> str:
    return f"jg_round({value}, {s})" if s else f"({value})"


def _statement(flow: _Dataflow, k: int, phases: frozenset) -> list[str]:
    """C lines of instruction ``k``; a SINCOS in ``phases`` stores its phase, any other reads
    its sin/cos from the buffer."""
    ins = flow.program.instructions[k]
    a, b = flow.reads[k]
    op, s = ins.op, ins.shift
    xa, xb = _shl(a, ins.la), _shl(b, ins.lb)
    if op == Opcode.SINCOS:
        j = flow.sincos_index[k]
        if k in phases:
            mask = (1 << flow.program.cordic.phase_bits) - 1
            return [f"PH[{j}] = (int64_t)({_round(f'(jg_wide){a} * {b}', s)} & (jg_wide)INT64_C({mask}));"]
        return [f"const int64_t s{k} = SC[{2 * j}], c{k} = SC[{2 * j + 1}];"]
    if op == Opcode.CMP:
        return [f"if (jg_abs({xa}) > {xb}) flags |= INT64_C({1 << ins.flag});"]
    if op == Opcode.TEST:
        return [f"cond = jg_abs({xa}) > {xb};"]
    x = _ALU_VALUE[op].format(a=a, b=b, xa=xa, xb=xb)
    return [f"const int64_t v{k} = jg_fit({_round(x, s)}, &bad);"]


def _function(flow: _Dataflow, name: str, body: list[int], phases: frozenset, check_inputs: bool,
              tail: list[str]) -> str:
    """One exported C function: the instructions ``body`` in order, then ``tail``; 0 when done,
    -1 when a value left int64, -2 when an input is outside its format (then nothing is stored)."""
    lay = _layout(flow.program)
    lines = [f"extern \"C\" int64_t {name}(int64_t *ctx) {{",
             f"    const int64_t *P = ctx + {lay.params}, *I = ctx + {lay.inputs};",
             f"    int64_t *R = ctx + {lay.registers}, *OUT = ctx + {lay.outputs};",
             f"    int64_t *PH = ctx + {lay.phases}; const int64_t *SC = ctx + {lay.sincos};",
             f"    const int fresh = ctx[{_FRESH}] != 0;",
             "    int64_t flags = 0; int cond = 0; int bad = 0;",
             "    (void)P; (void)I; (void)R; (void)OUT; (void)PH; (void)SC; (void)fresh; (void)flags; (void)cond;"]
    if check_inputs:
        n3 = 3 * flow.program.n_dof
        lines.append(f"    for (int i = 0; i < {n3}; i++) if (I[i] < JG_LOW[i] || I[i] > JG_HIGH[i]) return -2;")
    used = " ".join(" ".join(flow.reads[k]) + " " + flow.export_value[k] for k in body) + " " + " ".join(tail)
    for addr in sorted({int(x) for x in re.findall(r"\bq(\d+)\b", used)}):
        lines.append(f"    const int64_t q{addr} = R[{addr}];")
    for k in body:
        ins = flow.program.instructions[k]
        lines.append(f"    /* {k}: {ins.note.replace('*/', '* /')} */")
        lines += ["    " + line for line in _statement(flow, k, phases)]
        if not phases and ins.export:
            lines.append(f"    const int64_t e{k} = {flow.export_value[k]};")
    lines.append("    if (bad) return -1;")
    lines += ["    " + line for line in tail]
    lines += ["    return 0;", "}"]
    return "\n".join(lines)


def c_source(program: ObserverProgram) -> tuple[str, list[tuple[str, list[int]]]]:
    """The C source of ``program``'s step, and its phase functions in call order: ``(name, the
    sin/cos indices whose phases it stores)``; the step itself is ``jg_update``.  Raises
    :class:`KernelUnavailable` for a program the C cannot run exactly."""
    _check_program(program)
    flow = _Dataflow(program)
    n3 = 3 * program.n_dof
    low = [fmt.min_int for fmt in (CURRENT_A, POSITION_COUNTS, VELOCITY_CPS) for _ in range(program.n_dof)]
    high = [fmt.max_int for fmt in (CURRENT_A, POSITION_COUNTS, VELOCITY_CPS) for _ in range(program.n_dof)]
    parts = [f"/* observer step of {program.robot_name}: {len(program.instructions)} instructions "
             f"(host_tools.observer_kernel) */", _PRELUDE,
             f"static const int64_t JG_LOW[{n3}] = {{{', '.join(map(_literal, low))}}};",
             f"static const int64_t JG_HIGH[{n3}] = {{{', '.join(map(_literal, high))}}};"]
    depths = sorted(set(flow.depth.values()))
    segments = []
    for level in depths:
        targets = [k for k, d in flow.depth.items() if d == level]
        segments.append((f"jg_phase{level}", [flow.sincos_index[k] for k in targets]))
        parts.append(_function(flow, f"jg_phase{level}", flow.closure(targets), frozenset(targets), level == depths[0],
                               []))
    tail = [f"R[{addr}] = {value};" for addr, value in flow.final.items()]
    tail += [f"OUT[{ins.export - 1}] = e{k};" for k, ins in enumerate(program.instructions) if ins.export]
    tail.append(f"ctx[{_FLAGS}] = flags;")
    parts.append(_function(flow, "jg_update", list(range(len(program.instructions))), frozenset(), not depths, tail))
    return "\n\n".join(parts) + "\n", segments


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


def _library(source: str, build: bool) -> tuple[ctypes.CDLL, float]:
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
    library = ctypes.CDLL(str(path))
    _libraries[key] = library
    return library, build_s


class ObserverKernel:
    """One program's compiled step and the buffer it runs on (module docstring).

    Parameters
    ----------
    program : ObserverProgram
    sincos : the sin/cos of a phase code, ``(sin, cos)`` codes (the caller's
        ``hdl.sincos.cordic_sincos``, cached).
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

    def __init__(self, program: ObserverProgram, sincos, build: bool = True):
        self.program = program
        self.source, segments = c_source(program)
        library, self.build_s = _library(self.source, build)
        self.library_path = Path(library._name)
        lay = self.layout = _layout(program)
        self.buffer = np.zeros(lay.size, dtype=np.int64)
        self._words = (ctypes.c_int64 * lay.size).from_buffer(self.buffer)
        self._address = self.buffer.ctypes.data
        self.registers = Int64Registers(self.buffer, lay.registers, program.register_count)
        self.params = Int64Registers(self.buffer, lay.params, len(program.params))
        self.registers[:] = program.register_init
        self.params[:] = program.initial_params()
        n = self.n = program.n_dof
        self._inputs = self.buffer[lay.inputs:lay.inputs + 3 * n]
        self._out = slice(lay.outputs, lay.outputs + 2 * n)

        def function(name):
            f = getattr(library, name)
            f.argtypes, f.restype = (ctypes.c_void_p,), ctypes.c_int64
            return f

        self._phases = [(function(name), [(lay.phases + j, lay.sincos + 2 * j) for j in indices])
                        for name, indices in segments]
        self._update = function("jg_update")
        self._sincos = sincos
        self.refused = 0

    def run(self, current_codes, position_counts, velocity_codes, fresh: bool):
        """One update: ``(outputs, flags of this update)`` as the Python step returns them, or
        None when an input is not an in-range integer code or a value left int64 (nothing
        changed: the caller decides, with the Python step)."""
        self.refused += 1             # undone below when the kernel ran
        n = self.n
        if len(current_codes) != n or len(position_counts) != n or len(velocity_codes) != n:
            return None
        try:
            # numpy refuses an int beyond int64 (ctypes would wrap it); floats truncate as int() does
            self._inputs[:] = (*current_codes, *position_counts, *velocity_codes)
        except (TypeError, ValueError, OverflowError):
            return None
        words = self._words
        words[_FRESH] = fresh
        address = self._address
        sincos = self._sincos
        for function, slots in self._phases:
            if function(address):
                return None
            for phase, result in slots:
                words[result], words[result + 1] = sincos(words[phase])
        if self._update(address):
            return None
        self.refused -= 1
        return words[self._out], words[_FLAGS]
