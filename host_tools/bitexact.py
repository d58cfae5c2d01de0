"""Bit-exact model of the observer engine, and a float evaluation of the same equations.

Owns two executable readings of an :class:`~jointguard.host_tools.compiler.ObserverProgram`:

* :class:`BitExactObserver` performs exactly the integer operations of the gateware
  (``hdl.observer_engine``): same program, same rounding, same register-write checks, same
  latching.  Its hot path is a step generated from the program (one line per instruction,
  constants inlined): Python source (:func:`_generate`, the reference), and, where a C++
  compiler is found (``host_tools.cxxrtl.find_compiler``), the same program as C compiled once
  per machine, its sin/cos unit included (``host_tools.observer_kernel``: one C call per update;
  about 10x / 20x less CPU per update than the Python step for paper-2r / the UR5, 3 to 6 us,
  ``benchmarks/bench_bitexact.py``), with the same results bit for bit (where no compiler is
  found the Python step runs); ``JOINTGUARD_NO_JIT=1`` (as for ``sim.kernels``) or
  ``compiled=False`` keeps the Python step.
  :meth:`BitExactObserver.update_checked` interprets the program instead and checks every
  written value against the format the compiler gave it (the overflow test).
* :class:`ProgramFloatObserver` evaluates the compiler's update equations (the module docstring
  of ``host_tools.compiler``; the counts form of ``sim.observer``, friction model, stick branch
  and motion-dependent thresholds included) in floating point with exact sin/cos, e^{−y} and
  logistic and the nominal parameters,
  from the same input codes: a reference that isolates the arithmetic from the input rounding
  (``tests/test_fixed_vs_float.py`` compares with ``sim.observer`` itself).  Its disturbance
  and residual are clamped at ±τ_clamp as the program's are, so the compiler's error bound holds
  against it for any input.
* :class:`ClampAllowance` bounds what those clamps can take from the residual of a float
  observer that has none (``sim.observer.MomentumObserver``): where the float observer's
  disturbance leaves ±τ_clamp (a loop that chatters at the current limit can do that), the
  fixed-point residual may differ from it by the compiler's bound plus this allowance.

It must not change the program, and it holds no format of its own.
"""

from __future__ import annotations

import functools
import math
import os
import threading
import warnings
from dataclasses import dataclass

import numpy as np

from jointguard.hdl.qformat import CURRENT_A, POSITION_COUNTS, VELOCITY_CPS, FixedPointRangeError
from jointguard.hdl.sincos import cordic_sincos

from jointguard.hdl.isa import NO_WRITE, Opcode, Space
# the engine's register-write status codes (``reg_status``: the register bus's)
from jointguard.hdl.observer_engine import REG_BAD_ADDRESS, REG_OK, REG_OUT_OF_RANGE
from jointguard.sim.friction import FrictionModel
from jointguard.sim.observer import lag_weights, motion_threshold_nm

from .program import PARAM_KINDS, ObserverProgram

__all__ = ["ObserverOutputs", "BitExactObserver", "ProgramFloatObserver", "ClampAllowance", "round_shift",
           "REG_OK", "REG_BAD_ADDRESS", "REG_OUT_OF_RANGE"]



def round_shift(value: int, shift: int) -> int:
    """Round half up of value / 2**shift, shift >= 0 (the engine's rounding)."""
    if shift == 0:
        return value
    return ((value >> (shift - 1)) + 1) >> 1


@dataclass(frozen=True)
class ObserverOutputs:
    """One update's outputs (codes as the engine's ports; floats for convenience).

    Attributes
    ----------
    residual_codes : per joint, the residual r in ``program.residual_format``.
    residual_nm : the same in N·m.
    contact_now, collision_now : per joint, the threshold test of this update.
    contact, collision : per joint, latched flags.
    torque_enable : False once any collision flag is latched (the hardware stop).
    gravity_codes : per joint, g(q) in ``program.gravity_format`` (the engine's ``gravity``
        outputs; zeros for a program without gravity, empty where not modelled).
    gravity_nm : the same in N·m.
    """

    residual_codes: tuple[int, ...]
    residual_nm: tuple[float, ...]
    contact_now: tuple[bool, ...]
    collision_now: tuple[bool, ...]
    contact: tuple[bool, ...]
    collision: tuple[bool, ...]
    torque_enable: bool
    gravity_codes: tuple[int, ...] = ()
    gravity_nm: tuple[float, ...] = ()


#: what BitExactObserver._commit builds ObserverOutputs with (not its frozen __init__)
_new_outputs, _set_dict = object.__new__, object.__setattr__


def _generate(program: ObserverProgram):
    """Python source of one update: ``step(R, P, I, fresh) -> (exports, flags_now)``."""
    init = program.register_init
    consts = {}
    state_regs = set(program.state_registers["residual"]) | set(program.state_registers["momentum_prev"])
    for addr, code in enumerate(init):
        if addr not in state_regs and code != 0:
            consts[addr] = code
    written = set()
    lines = ["def step(R, P, I, fresh, sincos):"]
    for addr in sorted(state_regs):
        lines.append(f"    r{addr} = R[{addr}]")
    n = program.n_dof
    lines.append(f"    out = [0] * {2 * n}")
    lines.append("    flags = 0")
    lines.append("    cond = False")
    mask = (1 << program.cordic.phase_bits) - 1

    def src(operand, gated=False):
        space, index = operand
        if space == Space.PARAM:
            return f"P[{index}]"
        if space == Space.INPUT:
            return f"I[{index}]"
        if index in written or index in state_regs:
            name = f"r{index}"
        else:
            name = str(init[index])   # a constant (or a zero register never written)
        return f"(0 if fresh else {name})" if gated else name

    def rounded(expr, s):
        return expr if s == 0 else f"((({expr}) >> {s - 1}) + 1) >> 1"

    def sh(expr, k):
        return expr if k == 0 else f"({expr} << {k})"

    for ins in program.instructions:
        a = src(ins.a)
        b = src(ins.b, ins.gate)
        d = f"r{ins.dst}"
        op = ins.op
        if op == Opcode.MUL:
            lines.append(f"    {d} = {rounded(f'{a} * {b}', ins.shift)}")
        elif op in (Opcode.ADD, Opcode.SUB):
            sign = "+" if op == Opcode.ADD else "-"
            lines.append(f"    {d} = {rounded(f'{sh(a, ins.la)} {sign} {sh(b, ins.lb)}', ins.shift)}")
        elif op == Opcode.CLAMP:
            lines.append(f"    _x = {sh(a, ins.la)}; _b = {sh(b, ins.lb)}")
            lines.append("    _x = _b if _x > _b else (-_b if _x < -_b else _x)")
            lines.append(f"    {d} = {rounded('_x', ins.shift)}")
        elif op == Opcode.SGNSEL:
            lines.append(f"    _b = {sh(b, ins.lb)}")
            lines.append(f"    _x = _b if {a} > 0 else (-_b if {a} < 0 else 0)")
            lines.append(f"    {d} = {rounded('_x', ins.shift)}")
        elif op == Opcode.CMP:
            lines.append(f"    if abs({sh(a, ins.la)}) > {sh(b, ins.lb)}: flags |= {1 << ins.flag}")
        elif op == Opcode.TEST:
            lines.append(f"    cond = abs({sh(a, ins.la)}) > {sh(b, ins.lb)}")
        elif op == Opcode.CSEL:
            lines.append(f"    {d} = {rounded(f'{sh(a, ins.la)} if cond else {sh(b, ins.lb)}', ins.shift)}")
        elif op == Opcode.SINCOS:
            lines.append(f"    {d}, r{ins.dst + 1} = sincos(({rounded(f'{a} * {b}', ins.shift)}) & {mask})")
            written.add(ins.dst + 1)
        else:  # pragma: no cover - the opcode set is closed
            raise ValueError(f"unknown opcode {op}")
        if op not in NO_WRITE:
            written.add(ins.dst)
        if ins.export:
            lines.append(f"    out[{ins.export - 1}] = {d}")
    for addr in sorted(state_regs):
        lines.append(f"    R[{addr}] = r{addr}")
    lines.append("    return out, flags")
    namespace: dict = {}
    exec(compile("\n".join(lines), f"<observer program {program.robot_name}>", "exec"), namespace)  # noqa: S102
    return namespace["step"], "\n".join(lines)


#: Updates a :class:`BitExactObserver` runs with the Python step before it starts building the
#: compiled one when the kernel cache does not hold it (``compiled=None``): the UR5's kernel
#: takes about 3 s of compiler CPU, which a run of test length (hundreds to a few thousand
#: updates) would not repay; a run of 5 s at 1 kHz and more builds it once per machine.
COMPILE_AFTER_UPDATES = 5_000


def _compiled_step_wanted() -> bool:
    """False when ``JOINTGUARD_NO_JIT`` is set (not empty, not 0): the Python step everywhere."""
    return os.environ.get("JOINTGUARD_NO_JIT", "") in ("", "0")


def _codes_property(attribute: str, doc: str) -> property:
    """A list-like attribute that stays the same object: assigning it copies the codes in
    (the compiled step works on its buffer in place)."""
    def assign(self, codes) -> None:
        getattr(self, attribute)[:] = codes
    return property(lambda self: getattr(self, attribute), assign, doc=doc)


class BitExactObserver:
    """The engine's integer model (module docstring).

    Parameters
    ----------
    program : ObserverProgram
    compiled : the step to run.  True: the compiled C step, built now if the cache does not
        hold it (raises ``observer_kernel.KernelUnavailable`` if it cannot be).  False: the
        Python step.  None (default): the C step where a compiler is found and
        ``JOINTGUARD_NO_JIT`` is not set — at once if the kernel cache holds it, else the Python
        step until it has been built: the build starts after :data:`COMPILE_AFTER_UPDATES`
        updates, in a thread (the compiler is a subprocess: updates go on meanwhile), and the
        C step takes over at the first update after it is done (a short run never starts a
        compiler, a long one never waits for it; a build that fails warns and keeps the Python
        step).  The results are the same in every case.

    Attributes
    ----------
    registers, params : the register file and the run-time parameters, integer codes by
        address (lists, or the compiled step's buffer read and written as a list of ints).
    kernel : the ``observer_kernel.ObserverKernel`` in use, or None (the Python step).  Read
        ``registers`` and ``params`` through the observer: when the compiled step takes over,
        they become its buffer (the values carried over).

    The run-time registers start at the program's initial values; the state reads as zero
    in the first update (as after the engine's reset).
    """

    def __init__(self, program: ObserverProgram, compiled: bool | None = None):
        self.program = program
        self.n = program.n_dof
        self._step, self.source = _generate(program)
        cordic = program.cordic
        # a pure function of the phase code: kept for the phases seen last (a joint at rest
        # repeats its phase every update)
        self._sincos = functools.lru_cache(maxsize=4096)(lambda phase: cordic_sincos(phase, cordic))
        self._registers, self._params = list(program.register_init), program.initial_params()
        self.kernel = None
        #: update count at which the Python step builds the compiled one (None: never)
        self._build_at = None
        self._builder = None          # (thread, its result) while a build runs
        self.flags = 0
        self.fresh = True
        self.residual_codes = [0] * self.n
        self.gravity_codes = [0] * self.n
        self.reg_error = False
        self.reg_status = REG_OK
        self.updates = 0
        # the input formats' ranges
        self._input_ranges = tuple((what, fmt, fmt.min_int, fmt.max_int) for what, fmt in
                                   (("current", CURRENT_A), ("position", POSITION_COUNTS), ("velocity", VELOCITY_CPS)))
        #: (flags of this update, latched flags) -> ObserverOutputs' five flag fields (they
        #: repeat: looked up, not rebuilt)
        self._outputs_flags: dict = {}
        self._lsb = (program.residual_format.lsb,
                     program.gravity_format.lsb if program.gravity_format is not None else 0.0)
        if compiled or (compiled is None and _compiled_step_wanted()):
            self._take_kernel(build=bool(compiled), strict=bool(compiled))

    def _take_kernel(self, build: bool, strict: bool) -> None:
        """Switch to the compiled step (from the cache, or built if ``build``), carrying the
        register file and the parameters over; ``strict``: raise when it cannot be had."""
        from .observer_kernel import KernelNotBuilt, ObserverKernel
        self._build_at = None
        try:
            kernel = ObserverKernel(self.program, build=build)
        except KernelNotBuilt:
            self._build_at = self.updates + COMPILE_AFTER_UPDATES
            return
        except (OSError, RuntimeError) as error:      # KernelUnavailable among them
            if strict:
                raise
            self._kernel_failed(error)
            return
        self._adopt(kernel)

    def _adopt(self, kernel) -> None:
        kernel.registers[:] = self._registers
        kernel.params[:] = self._params
        self.kernel, self._registers, self._params = kernel, kernel.registers, kernel.params

    @staticmethod
    def _kernel_failed(error: Exception) -> None:
        """No compiled step: silently where none can be had here (no compiler, a program too
        wide), with a warning where a build failed."""
        from .observer_kernel import KernelUnavailable
        if not isinstance(error, KernelUnavailable):
            warnings.warn(f"compiled observer step unavailable, running the Python step: {error}", RuntimeWarning,
                          stacklevel=4)

    def _advance_build(self) -> None:
        """Start the background build when it is due; adopt its kernel once it is done."""
        if self._builder is None:
            if self.updates < self._build_at:
                return
            from .observer_kernel import ObserverKernel
            self._build_at = None
            result: dict = {}

            def build() -> None:
                try:
                    result["kernel"] = ObserverKernel(self.program, build=True)
                except Exception as error:  # noqa: BLE001 - reported by the updating thread
                    result["error"] = error
            thread = threading.Thread(target=build, name=f"observer kernel {self.program.robot_name}", daemon=True)
            self._builder = (thread, result)
            thread.start()
            return
        thread, result = self._builder
        if thread.is_alive():
            return
        self._builder = None
        if "kernel" in result:
            self._adopt(result["kernel"])
        else:
            self._kernel_failed(result["error"])

    def compile(self) -> bool:
        """Use the compiled step from now on, building it now if needed (waits for a build that
        runs); False where it cannot be had or ``JOINTGUARD_NO_JIT`` is set (then the Python
        step stays, with a warning if a build failed)."""
        if self.kernel is None and not _compiled_step_wanted():
            return False
        if self.kernel is None and self._builder is not None:
            self._builder[0].join()
            self._advance_build()
        if self.kernel is None:
            self._take_kernel(build=True, strict=False)
        return self.kernel is not None

    registers = _codes_property("_registers", "The register file's codes by address (assigning copies in).")
    params = _codes_property("_params", "The run-time parameters' codes by address (assigning copies in).")

    # ----------------------------------------------------------------- control
    def restart(self) -> None:
        """The next update starts the observer afresh (p_prev = 0, r = 0)."""
        self.fresh = True

    def clear(self) -> None:
        """Release the latched flags (and the stop) and the register-write error."""
        self.flags = 0
        self.reg_error = False
        self.reg_status = REG_OK

    def write_register(self, address: int, code: int) -> bool:
        """Run-time register write, as the engine's port: refused (False, error set, nothing
        changed) for an unknown address or a code outside the register's writable range."""
        if not 0 <= address < len(self.program.params):
            self.reg_error, self.reg_status = True, REG_BAD_ADDRESS
            return False
        spec = self.program.params[address]
        word = self.program.word_width
        code = int(code)
        if code >= 1 << (word - 1) or code < -(1 << (word - 1)) or not spec.min_code <= code <= spec.max_code:
            self.reg_error, self.reg_status = True, REG_OUT_OF_RANGE
            return False
        self.params[address] = code
        self.reg_status = REG_OK
        return True

    def set_param(self, name: str, joint: int, value: float) -> None:
        """Write a run-time register by name and physical value (raises if out of range)."""
        address, code = self.program.param_code(name, joint, value)
        if not self.write_register(address, code):
            raise FixedPointRangeError(f"{name} of joint {joint} = {value:g} refused")

    # ----------------------------------------------------------------- update
    def _inputs(self, current_codes, position_counts, velocity_codes) -> list[int]:
        n = self.n
        cur = [int(c) for c in current_codes]
        pos = [int(c) for c in position_counts]
        vel = [int(c) for c in velocity_codes]
        if len(cur) != n or len(pos) != n or len(vel) != n:
            raise ValueError(f"expected {n} currents, positions and velocities; got {len(cur)}, {len(pos)}, {len(vel)}")
        for (what, fmt, low, high), codes in zip(self._input_ranges, (cur, pos, vel)):
            for c in codes:
                if not low <= c <= high:
                    raise FixedPointRangeError(f"{what} code {c} outside {fmt} [{low}, {high}]")
        return cur + pos + vel

    def update(self, current_codes, position_counts, velocity_codes) -> ObserverOutputs:
        """One update from input codes: currents (CURRENT_A), positions (counts), velocities
        (VELOCITY_CPS)."""
        kernel = self.kernel
        if kernel is not None:
            result = kernel.run(current_codes, position_counts, velocity_codes, self.fresh)
            if result is not None:
                return self._commit(*result)
            # not int codes in range, or a value beyond int64: the reference step decides
        elif self._build_at is not None or self._builder is not None:
            self._advance_build()
            if self.kernel is not None:
                return self.update(current_codes, position_counts, velocity_codes)
        inputs = self._inputs(current_codes, position_counts, velocity_codes)
        out, now = self._step(self._registers, self._params, inputs, self.fresh, self._sincos)
        return self._commit_codes(out, now)

    def commit_kernel_update(self, now: int) -> tuple:
        """An update that the kernel ran on its buffer from C, given this model's :attr:`fresh`
        (``host_tools.top_kernel``), with its flags ``now``: committed as :meth:`update` commits
        it; returns its ``(residual codes, gravity codes)`` (tuples), not an ``ObserverOutputs``
        (its caller reads no more)."""
        residual, gravity, _, _ = self.kernel.outputs()
        self._latch(residual, gravity, now)
        return residual, gravity

    def update_physical(self, current_a, position_counts, velocity_counts_s) -> ObserverOutputs:
        """:meth:`update` from physical values (A, counts, counts/s), rounded to the input formats."""
        codes = self.program.input_codes(current_a, position_counts, velocity_counts_s)
        n = self.n
        return self.update(codes[:n], codes[n:2 * n], codes[2 * n:])

    def _commit_codes(self, out, now) -> ObserverOutputs:
        """:meth:`_commit` of the exports' codes (a list: residuals, then gravity)."""
        n = self.n
        residual, gravity = tuple(out[:n]), tuple(out[n:2 * n])
        lsb, g_lsb = self._lsb
        return self._commit(residual, gravity, tuple([c * lsb for c in residual]), tuple([c * g_lsb for c in gravity]),
                            now)

    def _latch(self, residual, gravity, now: int) -> int:
        """The update's export codes and flags ``now`` into the model's state; the latched flags."""
        self.fresh = False
        flags = self.flags = self.flags | now
        self.residual_codes, self.gravity_codes = list(residual), list(gravity)
        self.updates += 1
        return flags

    def _commit(self, residual, gravity, residual_nm, gravity_nm, now) -> ObserverOutputs:
        """The update's outputs (tuples; the kernel's ``run`` gives them so) and flags ``now``
        latched."""
        flags = self._latch(residual, gravity, now)
        bits = self._outputs_flags.get((now, flags))
        if bits is None:
            bits = self._outputs_flags[now, flags] = self._flag_bits(now)[:2] + self._flag_bits(flags)
        contact_now, collision_now, contact, collision, torque_enable = bits
        # ObserverOutputs(...) with one write of its attribute dict instead of the frozen
        # dataclass's nine object.__setattr__ (a third of the compiled update's cost)
        out = _new_outputs(ObserverOutputs)
        _set_dict(out, "__dict__", {"residual_codes": residual, "residual_nm": residual_nm, "contact_now": contact_now,
                                    "collision_now": collision_now, "contact": contact, "collision": collision,
                                    "torque_enable": torque_enable, "gravity_codes": gravity, "gravity_nm": gravity_nm})
        return out

    def _flag_bits(self, flags: int) -> tuple:
        """(contact bits, collision bits, no collision bit) of a flag word (bit 2i contact, 2i + 1
        collision of joint i)."""
        n = self.n
        return (tuple(bool(flags >> (2 * i) & 1) for i in range(n)),
                tuple(bool(flags >> (2 * i + 1) & 1) for i in range(n)), not any(flags >> (2 * i + 1) & 1 for i in range(n)))

    def update_checked(self, current_codes, position_counts, velocity_codes, trace: list | None = None
                       ) -> ObserverOutputs:
        """:meth:`update` by interpreting the program, checking that every written value fits
        its format (raises FixedPointRangeError naming the value).  ``trace`` collects
        ``(instruction index, value code)``."""
        prog = self.program
        inputs = self._inputs(current_codes, position_counts, velocity_codes)
        regs = self.registers
        mask = (1 << prog.cordic.phase_bits) - 1
        alu_limit = 1 << (prog.alu_width - 1)
        out = list(self.residual_codes) + list(self.gravity_codes)
        now = 0
        cond = False

        def read(operand, gated):
            space, index = operand
            if space == Space.PARAM:
                return self.params[index]
            if space == Space.INPUT:
                return inputs[index]
            return 0 if (gated and self.fresh) else regs[index]

        def fits(k, info, code):
            if not info.fmt.min_int <= code <= info.fmt.max_int:
                raise FixedPointRangeError(
                    f"instruction {k} ({prog.instructions[k].note}): value {code} outside {info.fmt} of "
                    f"'{info.name}' (range [{info.low:.4g}, {info.high:.4g}] {info.unit})")

        for k, ins in enumerate(prog.instructions):
            a, b = read(ins.a, False), read(ins.b, ins.gate)
            op = ins.op
            if op in (Opcode.MUL, Opcode.SINCOS):
                x = a * b
            else:
                xa, xb = a << ins.la, b << ins.lb
                if op == Opcode.ADD:
                    x = xa + xb
                elif op == Opcode.SUB:
                    x = xa - xb
                elif op == Opcode.CLAMP:
                    x = max(-xb, min(xb, xa))
                elif op == Opcode.SGNSEL:
                    x = xb if a > 0 else (-xb if a < 0 else 0)
                elif op == Opcode.CSEL:
                    x = xa if cond else xb
                elif op == Opcode.TEST:
                    x = 0
                    cond = abs(xa) > xb
                else:
                    x = 0
                    if abs(xa) > xb:
                        now |= 1 << ins.flag
                for v in (xa, xb):
                    if not -alu_limit <= v < alu_limit:
                        raise FixedPointRangeError(f"instruction {k}: ALU operand {v} exceeds {prog.alu_width} bits")
            if not -alu_limit <= x < alu_limit:
                raise FixedPointRangeError(f"instruction {k}: ALU value {x} exceeds {prog.alu_width} bits")
            if op in NO_WRITE:
                continue
            d = round_shift(x, ins.shift)
            if op == Opcode.SINCOS:
                s, c = cordic_sincos(d & mask, prog.cordic)
                info_s, info_c = prog.sincos_values[ins.dst]
                fits(k, info_s, s)
                fits(k, info_c, c)
                regs[ins.dst], regs[ins.dst + 1] = s, c
                if trace is not None:
                    trace.append((k, s))
                continue
            fits(k, prog.values[k], d)
            regs[ins.dst] = d
            if ins.export:
                out[ins.export - 1] = d
            if trace is not None:
                trace.append((k, d))
        return self._commit_codes(out, now)


class ProgramFloatObserver:
    """The compiler's update equations in floating point (module docstring of
    ``host_tools.compiler``), fed with the same input codes as :class:`BitExactObserver`.

    Parameters
    ----------
    program : ObserverProgram
    dynamics : jointguard.sim.dynamics.Dynamics of the same robot.
    """

    def __init__(self, program: ObserverProgram, dynamics):
        self.program = program
        self.dynamics = dynamics
        self.n = n = program.n_dof
        robot = dynamics.robot
        self.counts_per_rev = np.array([j.counts_per_joint_rev for j in robot.joints], dtype=float)
        self.torque_per_amp = robot.torque_per_amp()
        nominal = {(p.name, p.joint): p.nominal for p in program.params}
        self.values = {kind: np.array([nominal[(kind, i)] for i in range(n)]) for kind in PARAM_KINDS}
        # the band decides "at rest" by comparing codes: use the register's exact value
        self.band_code = np.array([program.param("zero_velocity_band_cps", i).init_code for i in range(n)])
        self.v_clamp = np.array(program.velocity_range_rad_s) * self.counts_per_rev / (2 * math.pi)
        self.i_clamp = np.array(program.current_range_a)
        self.sigmoid = (FrictionModel.from_params(program.config.friction, "sigmoid")
                        if program.friction_kind == "sigmoid" else None)
        _, self.weight = lag_weights(self.values["gain_per_s"], program.sample_period_s, program.integration)
        self.torque_clamp = _torque_clamp_nm(program)
        self.residual = np.zeros(n)
        self.momentum_prev = np.zeros(n)

    def update(self, current_codes, position_counts, velocity_codes) -> dict:
        prog = self.program
        cur = np.clip(np.asarray(current_codes, dtype=float) * CURRENT_A.lsb, -self.i_clamp, self.i_clamp)
        vel_codes = np.asarray(velocity_codes, dtype=float)
        v_cps = np.clip(vel_codes * VELOCITY_CPS.lsb, -self.v_clamp, self.v_clamp)
        v_codes = np.round(v_cps / VELOCITY_CPS.lsb)
        qd = v_cps * 2 * math.pi / self.counts_per_rev
        q = np.asarray(position_counts, dtype=float) * 2 * math.pi / self.counts_per_rev
        p, beta = self.dynamics.observer_terms(q, qd)
        tau_m = self.torque_per_amp * cur
        applied = tau_m + beta
        if prog.friction_compensation == "none":
            friction = np.zeros(self.n)
        elif prog.friction_kind == "sigmoid":
            # the curve and the viscous term everywhere (sim.friction), the configured A, α, φ
            friction = self.sigmoid.torque(qd)
        else:
            val = self.values
            level = val["coulomb_nm"]
            if prog.friction_kind == "stribeck":
                decay = np.exp(-(qd * val["inverse_stribeck_velocity_s_rad"]) ** 2)
                level = level + (val["static_nm"] - val["coulomb_nm"]) * decay
            sliding = level * np.sign(v_codes) + val["viscous_nm_s_rad"] * qd
            if prog.rest_friction == "stiction":
                limit = np.maximum(val["static_nm"], val["coulomb_nm"])
                at_rest = np.clip(applied, -limit, limit)
            else:
                at_rest = np.zeros(self.n)
            friction = np.where(np.abs(v_codes) > self.band_code, sliding, at_rest)
        known = applied - friction if prog.friction_compensation == "integrand" else applied
        disturbance = (p - self.momentum_prev) / prog.sample_period_s - known
        clamp = self.torque_clamp
        self.residual = np.clip((1.0 - self.weight) * self.residual
                                + self.weight * np.clip(disturbance, -clamp, clamp), -clamp, clamp)
        self.momentum_prev = p
        detect = self.residual + friction if prog.friction_compensation == "comparison" else self.residual
        motion = prog.config.motion_thresholds if prog.config is not None else None
        levels = {}
        for k, level in enumerate(("contact", "collision")):
            fixed = self.values[f"{level}_threshold_nm"]
            levels[f"{level}_threshold_nm"] = fixed if motion is None else motion_threshold_nm(
                np.column_stack([fixed, motion[k][:, 1:]]), qd, tau_m)
        return {"residual_nm": self.residual.copy(), "detection_nm": detect, "momentum_nms": p, "bias_nm": beta,
                "friction_nm": friction, "disturbance_nm": disturbance,
                "disturbance_clamped": np.abs(disturbance) > clamp, **levels}


def _torque_clamp_nm(program: ObserverProgram) -> np.ndarray:
    """τ_clamp per joint as the program holds it: the constant of the residual format at or
    below ``program.torque_clamp_nm`` (the compiler's ``τ_clamp{i}``)."""
    lsb = program.residual_format.lsb
    return np.floor(np.asarray(program.torque_clamp_nm, dtype=float) / lsb) * lsb


class ClampAllowance:
    """Bound on |r_clamped − r| per joint (N·m): how far the program's clamps (disturbance and
    residual at ±τ_clamp) can take its residual from that of a float observer without them
    (``sim.observer.MomentumObserver``, same gain and discretization).

    The clamped recursion r̃_k = (1 − w)·r̃_{k−1} + w·clamp(d_k) never reaches its own residual
    clamp (a convex combination of values within ±τ_clamp), so the difference follows
    e_k = (1 − w)·e_{k−1} + w·max(0, |d_k| − τ_clamp), e_0 = 0: zero while the disturbance stays
    inside the clamp, then forgotten at the observer's own rate.  |r_fixed − r| is within
    ``program.error_bound_nm`` + e_k (the residual; "comparison" adds the same to r + τ̂_f).

    Parameters
    ----------
    program : ObserverProgram (its initial K and integration, as the float observer is configured).

    Attributes
    ----------
    allowance_nm : e_k of the last update; peak_nm : its largest value so far, per joint.
    outside_updates : updates in which some joint's |d_k| exceeded τ_clamp.
    """

    def __init__(self, program: ObserverProgram):
        gains = [program.param("gain_per_s", i).nominal for i in range(program.n_dof)]
        self._old, self._new = lag_weights(np.array(gains), program.sample_period_s, program.integration)
        self.torque_clamp = _torque_clamp_nm(program)
        self.allowance_nm = np.zeros(program.n_dof)
        self.peak_nm = np.zeros(program.n_dof)
        self.outside_updates = 0
        self._residual = np.zeros(program.n_dof)

    def update(self, residual_nm) -> np.ndarray:
        """The float observer's residual of this update (N·m; it starts from 0 like the
        program's): its disturbance follows from r_k = (1 − w)·r_{k−1} + w·d_k.  Returns e_k."""
        residual = np.asarray(residual_nm, dtype=float)
        with np.errstate(divide="ignore", invalid="ignore"):
            disturbance = np.where(self._new > 0, (residual - self._old * self._residual) / self._new, 0.0)
        excess = np.maximum(np.abs(disturbance) - self.torque_clamp, 0.0)
        self.outside_updates += bool(np.any(excess > 0))
        self.allowance_nm = self._old * self.allowance_nm + self._new * excess
        self.peak_nm = np.maximum(self.peak_nm, self.allowance_nm)
        self._residual = residual
        return self.allowance_nm
