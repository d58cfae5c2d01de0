"""The momentum-observer engine: one gateware for every robot, programmed by the model compiler.

Owns the time-multiplexed datapath that runs an :class:`~jointguard.host_tools.compiler.ObserverProgram`
once per ``update``: a program ROM, a register file in block RAM (constants, observer state,
temporaries), a run-time parameter RAM behind a checked register-write port, the input latches,
one ALU with one W×W multiplier, the CORDIC sin/cos unit (``hdl.sincos``), one condition bit
(set by TEST, read by CSEL: the friction model's branches), the latched contact/collision flags
and the hardware stop.  The robot-specific part is data (ROM and RAM
contents); nothing here is written for a particular arm.  It must not decode sensors (the front
end, ``hdl.frontend``) nor talk to the CPU beyond the register port.

Timing
------
Every instruction takes 3 cycles: operand (the register-file / parameter / input reads
arrive, are selected, shifted and registered), execute (shift-add / select, registered; CMP
and TEST write a flag or the condition bit here) and write-back (round, write, export); a MUL
takes one more, MULSUM, between execute (four 18×18 partial products, registered) and
write-back (their sum).  The next instruction's operand reads are issued in the write-back
cycle (the register file is transparent, so it reads what was just written), the first
instruction's in one READ cycle.  A SINCOS takes ``cordic.cycles + 3`` more than 3; an update
is ``program.cycles_per_update()`` cycles from ``update`` to ``done`` (the ``cycles`` output
counts them).  These register stages keep every path short enough for 50 MHz on the ECP5
(``jointguard hdl report``).
A joint's threshold tests are the instructions right after its residual is written (collision
first): ``torque_enable`` falls 2 cycles after the crossing residual reaches the ``residual``
output (the CMP's operand and execute cycles; measured in ``tests/test_observer_engine.py``,
the requirement is 100).
The instruction semantics and the error bounds are documented in ``host_tools.compiler``;
``host_tools.bitexact`` is the bit-exact model.

Resources: one signed W×W multiplier (W = 36: four ECP5 18×18 blocks), the operand stage's
two left shifters and the write-back's rounding shifter (ALU width), the register file and
parameter RAM as block RAM (two read ports each), the ROM in block RAM.  The whole pipeline's
utilization and Fmax per robot come from ``jointguard hdl report`` (figures in the README).
"""

from __future__ import annotations

from amaranth.hdl import Array, Cat, Const, Module, Mux, Signal, signed, unsigned
from amaranth.lib import data, wiring
from amaranth.lib.memory import Memory
from amaranth.lib.wiring import In, Out

from jointguard.protocol.registers import Status

from .isa import Opcode, Space
from .qformat import CURRENT_A, POSITION_COUNTS, VELOCITY_CPS
from .sincos import SinCos

__all__ = ["ObserverEngine", "instruction_layout", "encode_program", "REG_OK", "REG_BAD_ADDRESS",
           "REG_OUT_OF_RANGE"]

#: Register-write status codes: the register bus's (``protocol.registers.Status``).
REG_OK, REG_BAD_ADDRESS, REG_OUT_OF_RANGE = Status.OK, Status.BAD_ADDRESS, Status.OUT_OF_RANGE


def _bits(count: int) -> int:
    return max(1, (max(count, 1) - 1).bit_length())


def instruction_layout(program) -> data.StructLayout:
    """The ROM word of one instruction for ``program`` (field widths follow its sizes)."""
    n = program.n_dof
    index_bits = _bits(max(program.register_count, len(program.params), len(program.inputs)))
    return data.StructLayout({
        "op": Opcode,
        "dst": unsigned(_bits(program.register_count)),
        "a_space": Space,
        "a_index": unsigned(index_bits),
        "b_space": Space,
        "b_index": unsigned(index_bits),
        "la": unsigned(7),
        "lb": unsigned(7),
        "shift": unsigned(8),
        "gate": unsigned(1),
        "export": unsigned(_bits(2 * n + 1)),
        "flag": unsigned(_bits(2 * n)),
    })


def encode_program(program) -> list[int]:
    """ROM contents: each instruction packed into :func:`instruction_layout` (LSB first)."""
    layout = instruction_layout(program)
    words = []
    for ins in program.instructions:
        fields = {"op": ins.op, "dst": ins.dst, "a_space": ins.a[0], "a_index": ins.a[1],
                  "b_space": ins.b[0], "b_index": ins.b[1], "la": ins.la, "lb": ins.lb,
                  "shift": ins.shift, "gate": int(ins.gate), "export": ins.export, "flag": ins.flag}
        word = 0
        for name, value in fields.items():
            member = layout[name]
            if not 0 <= value < (1 << member.width):
                raise ValueError(f"instruction field {name} = {value} does not fit {member.width} bits: {ins}")
            word |= value << member.offset
        words.append(word)
    return words


class ObserverEngine(wiring.Component):
    """Fixed-point momentum observer running a compiled program (module docstring).

    Parameters
    ----------
    program : jointguard.host_tools.compiler.ObserverProgram

    Interface attributes
    --------------------
    current : In(CURRENT_A).array(n)
        Motor currents, ``CURRENT_A`` (A); latched on ``update``.
    position : In(POSITION_COUNTS).array(n)
        Joint positions, encoder counts after 4x decoding (signed); latched on ``update``.
    velocity : In(VELOCITY_CPS).array(n)
        Velocity estimates, ``VELOCITY_CPS`` (counts/s, the front end's format); latched on ``update``.
    update : In(1)
        Start an update (ignored while ``busy``).
    restart : In(1)
        The next update starts the observer afresh (p_prev = 0, r = 0).
    clear : In(1)
        Release the latched flags, the stop and the register-write error.
    reg_address : In(range(2**k)), reg_data : In(signed(W)), reg_write : In(1)
        Run-time register write (K, thresholds, friction: ``program.params``).  A write to an
        unknown address or of a code outside the register's range is refused: the register keeps
        its value, ``reg_error`` latches and ``reg_status`` says why (1 address, 2 range).
    reg_error : Out(1), reg_status : Out(2)
    reg_read_address : In(range(2**k)), reg_read_data : Out(signed(W))
        Run-time register read (a third read port of the parameter RAM): ``reg_read_data`` is
        the register at ``reg_read_address`` of the previous clock.
    residual : Out(signed(W)).array(n)
        Residual r per joint, ``program.residual_format`` (N·m), updated as each is computed.
    contact, collision : Out(n)
        Latched per-joint flags (bit i = joint i).
    torque_enable : Out(1)
        Low while any collision flag is latched: the hardware stop.
    busy : Out(1), done : Out(1)
        An update is running; one-cycle pulse at its end.
    cycles : Out(16)
        Length of the last update in clock cycles.
    gravity : Out(signed(W)).array(n)
        Gravity torque g(q) per joint, ``program.gravity_format`` (N·m), of the positions latched
        by the last update; valid with ``done`` (written during the update, after the
        residuals).  Stays 0 for a program compiled with ``gravity=False``.
    """

    def __init__(self, program):
        self.program = program
        n, w = program.n_dof, program.word_width
        self._layout = instruction_layout(program)
        super().__init__({
            "current": In(CURRENT_A.shape()).array(n),
            "position": In(POSITION_COUNTS.shape()).array(n),
            "velocity": In(VELOCITY_CPS.shape()).array(n),
            "update": In(1),
            "restart": In(1),
            "clear": In(1),
            "reg_address": In(unsigned(_bits(len(program.params)) + 1)),
            "reg_data": In(signed(w)),
            "reg_write": In(1),
            "reg_error": Out(1),
            "reg_status": Out(2),
            "reg_read_address": In(unsigned(_bits(len(program.params)) + 1)),
            "reg_read_data": Out(signed(w)),
            "residual": Out(signed(w)).array(n),
            "contact": Out(n),
            "collision": Out(n),
            "torque_enable": Out(1),
            "busy": Out(1),
            "done": Out(1),
            "cycles": Out(16),
            "gravity": Out(signed(w)).array(n),
        })

    @classmethod
    def from_program(cls, program) -> "ObserverEngine":
        return cls(program)

    def elaborate(self, platform):
        m = Module()
        prog = self.program
        n, w, xw = prog.n_dof, prog.word_width, prog.alu_width
        n_ins = len(prog.instructions)
        layout = self._layout

        # ---------------------------------------------------------------- storage
        m.submodules.rom = rom = Memory(shape=unsigned(layout.size), depth=n_ins, init=encode_program(prog))
        rom_rd = rom.read_port()
        m.submodules.regfile = regfile = Memory(shape=signed(w), depth=prog.register_count,
                                                init=list(prog.register_init))
        reg_wr = regfile.write_port()
        reg_a = regfile.read_port(transparent_for=(reg_wr,))
        reg_b = regfile.read_port(transparent_for=(reg_wr,))
        m.submodules.params = params = Memory(shape=signed(w), depth=len(prog.params), init=prog.initial_params())
        par_a, par_b, par_wr = params.read_port(), params.read_port(), params.write_port()
        par_host = params.read_port()
        m.d.comb += [par_host.addr.eq(self.reg_read_address), self.reg_read_data.eq(par_host.data)]
        m.submodules.sincos = sincos = SinCos(prog.cordic)

        inputs = [Signal(signed(w), name=f"in{k}") for k in range(3 * n)]
        inputs_array = Array(inputs)
        in_a = Signal(signed(w))
        in_b = Signal(signed(w))

        # ---------------------------------------------------------------- control state
        pc = Signal(range(max(n_ins, 2)))   # index of the instruction held in ``ir``
        ir = Signal(layout)
        fresh = Signal(init=1)
        flags = Signal(2 * n)
        condition = Signal()                # TEST sets it, CSEL reads it; 0 at each update's start
        x = Signal(signed(xw))
        cycle_count = Signal(16)
        space_a = Signal(2)
        space_b = Signal(2)
        last = pc == n_ins - 1
        rom_addr = Signal.like(pc)
        rom_data = layout(rom_rd.data)
        m.d.comb += rom_rd.addr.eq(rom_addr)

        m.d.comb += [
            self.contact.eq(_level_bits(flags, 0, n)),
            self.collision.eq(_level_bits(flags, 1, n)),
            self.torque_enable.eq(~_level_bits(flags, 1, n).any()),
        ]

        # Operand reads are addressed by the ROM word of the next instruction (comb) in its read
        # cycle, which is the previous instruction's write-back (READ for the first one); the
        # register file is transparent, so an instruction reads what the one before just wrote.
        m.d.comb += [
            reg_a.addr.eq(rom_data.a_index), reg_b.addr.eq(rom_data.b_index),
            par_a.addr.eq(rom_data.a_index), par_b.addr.eq(rom_data.b_index),
        ]
        m.d.sync += [
            in_a.eq(inputs_array[rom_data.a_index]),
            in_b.eq(inputs_array[rom_data.b_index]),
            space_a.eq(rom_data.a_space), space_b.eq(rom_data.b_space),
        ]

        def select(space, reg, par, inp):
            return Mux(space == Space.REG, reg, Mux(space == Space.PARAM, par, inp))

        # operand stage: the selected operands and their left shifts, registered (cuts the
        # block-RAM read off the multiplier and the adders)
        a = Signal(signed(w))
        b = Signal(signed(w))
        a_sh = Signal(signed(xw))
        b_sh = Signal(signed(xw))
        a_next = Signal(signed(w))
        b_next = Signal(signed(w))
        m.d.comb += [
            a_next.eq(select(space_a, reg_a.data, par_a.data, in_a)),
            b_next.eq(Mux(ir.gate & fresh, 0, select(space_b, reg_b.data, par_b.data, in_b))),
        ]

        # ---------------------------------------------------------------- ALU (execute stage)
        # The W×W product as four partial products of 18-bit digits (a = a_hi·2^h + a_lo, a_lo
        # unsigned), one ECP5 MULT18X18D each, registered in execute and summed in the next
        # cycle (MULSUM): the multiply is then two short paths instead of one long one.
        h = w // 2
        pp_hh = Signal(signed(2 * (w - h)))
        pp_hl = Signal(signed(w + 1))
        pp_lh = Signal(signed(w + 1))
        pp_ll = Signal(unsigned(2 * h))
        a_hi, a_lo, b_hi, b_lo = a[h:].as_signed(), a[:h], b[h:].as_signed(), b[:h]
        product = Signal(signed(2 * w))
        m.d.comb += product.eq((pp_hh << (2 * h)) + ((pp_hl + pp_lh) << h) + pp_ll)
        a_mag = Signal(unsigned(xw))
        m.d.comb += a_mag.eq(Mux(a_sh < 0, -a_sh, a_sh))
        other = Signal(signed(xw))                              # every result but the product
        with m.Switch(ir.op):
            with m.Case(Opcode.ADD):
                m.d.comb += other.eq(a_sh + b_sh)
            with m.Case(Opcode.SUB):
                m.d.comb += other.eq(a_sh - b_sh)
            with m.Case(Opcode.CLAMP):
                m.d.comb += other.eq(Mux(a_sh > b_sh, b_sh, Mux(a_sh < -b_sh, -b_sh, a_sh)))
            with m.Case(Opcode.SGNSEL):
                m.d.comb += other.eq(Mux(a > 0, b_sh, Mux(a < 0, -b_sh, 0)))
            with m.Case(Opcode.CSEL):
                m.d.comb += other.eq(Mux(condition, a_sh, b_sh))
            with m.Default():                                   # CMP, TEST: no value
                m.d.comb += other.eq(0)

        # write-back stage: round half up by ``shift``
        # (shift - 1 and shift == 0 are registered in the operand stage, off the shifter's path)
        round_shift = Signal(8)
        round_none = Signal()
        rounded = Signal(signed(xw))
        m.d.comb += rounded.eq(Mux(round_none, x, ((x >> round_shift) + 1) >> 1))
        m.d.comb += sincos.phase.eq(rounded[:prog.cordic.phase_bits])

        # ---------------------------------------------------------------- register port
        n_par = len(prog.params)
        low = Array(Const(p.min_code, signed(w)) for p in prog.params)
        high = Array(Const(p.max_code, signed(w)) for p in prog.params)
        m.d.comb += [par_wr.addr.eq(self.reg_address), par_wr.data.eq(self.reg_data)]
        with m.If(self.reg_write):
            with m.If(self.reg_address >= n_par):
                m.d.sync += [self.reg_error.eq(1), self.reg_status.eq(REG_BAD_ADDRESS)]
            with m.Elif((self.reg_data < low[self.reg_address]) | (self.reg_data > high[self.reg_address])):
                m.d.sync += [self.reg_error.eq(1), self.reg_status.eq(REG_OUT_OF_RANGE)]
            with m.Else():
                m.d.comb += par_wr.en.eq(1)
                m.d.sync += self.reg_status.eq(REG_OK)

        with m.If(self.clear):
            m.d.sync += [flags.eq(0), self.reg_error.eq(0), self.reg_status.eq(REG_OK)]
        with m.If(self.restart):
            m.d.sync += fresh.eq(1)

        # ---------------------------------------------------------------- sequencer
        m.d.sync += self.done.eq(0)
        with m.If(self.busy):
            m.d.sync += cycle_count.eq(cycle_count + 1)
        # the ROM is read one instruction ahead: ``rom_data`` holds instruction pc + 1 from the
        # second cycle of instruction pc on (IDLE: instruction 0)
        m.d.comb += rom_addr.eq(Mux(last, pc, pc + 1))
        dst = Signal.like(reg_wr.addr)
        m.d.comb += [reg_wr.addr.eq(dst), dst.eq(ir.dst)]

        def advance():
            """End of an instruction: this cycle also reads the next one's operands."""
            with m.If(last):
                m.next = "FINISH"
            with m.Else():
                m.d.sync += [pc.eq(pc + 1), ir.eq(rom_data)]
                m.next = "OPERAND"

        with m.FSM():
            with m.State("IDLE"):
                m.d.comb += rom_addr.eq(0)
                with m.If(self.update):
                    for k in range(n):
                        m.d.sync += [inputs[k].eq(self.current[k]), inputs[n + k].eq(self.position[k]),
                                     inputs[2 * n + k].eq(self.velocity[k])]
                    m.d.sync += [pc.eq(0), cycle_count.eq(1), condition.eq(0)]
                    m.next = "READ"
            with m.State("READ"):                               # the first instruction's operands
                m.d.comb += self.busy.eq(1)
                m.d.sync += ir.eq(rom_data)
                m.next = "OPERAND"
            with m.State("OPERAND"):
                m.d.comb += self.busy.eq(1)
                m.d.sync += [a.eq(a_next), b.eq(b_next), a_sh.eq(a_next << ir.la), b_sh.eq(b_next << ir.lb),
                             round_shift.eq((ir.shift - 1)[:8]), round_none.eq(ir.shift == 0)]
                m.next = "EXECUTE"
            with m.State("EXECUTE"):
                m.d.comb += self.busy.eq(1)
                m.d.sync += [x.eq(other), pp_hh.eq(a_hi * b_hi), pp_hl.eq(a_hi * b_lo), pp_lh.eq(a_lo * b_hi),
                             pp_ll.eq(a_lo * b_lo)]
                with m.If((ir.op == Opcode.MUL) | (ir.op == Opcode.SINCOS)):   # sum the product first
                    m.next = "MULSUM"
                with m.Elif(ir.op == Opcode.CMP):                              # the flag, at once
                    with m.If(a_mag > b_sh):
                        m.d.sync += flags.eq(flags | (Const(1, 2 * n) << ir.flag))
                    m.next = "SKIP"
                with m.Elif(ir.op == Opcode.TEST):                             # the condition bit
                    m.d.sync += condition.eq(a_mag > b_sh)
                    m.next = "SKIP"
                with m.Else():
                    m.next = "WRITE"
            with m.State("MULSUM"):
                m.d.comb += self.busy.eq(1)
                m.d.sync += x.eq(product)
                with m.If(ir.op == Opcode.SINCOS):
                    m.next = "SINCOS_START"
                with m.Else():
                    m.next = "WRITE"
            with m.State("WRITE"):
                m.d.comb += [self.busy.eq(1), reg_wr.data.eq(rounded[:w]), reg_wr.en.eq(1)]
                with m.Switch(ir.export):
                    for k in range(n):
                        with m.Case(k + 1):
                            m.d.sync += self.residual[k].eq(rounded[:w])
                    for k in range(n):
                        with m.Case(n + 1 + k):
                            m.d.sync += self.gravity[k].eq(rounded[:w])
                advance()
            with m.State("SKIP"):
                m.d.comb += self.busy.eq(1)
                advance()
            with m.State("SINCOS_START"):
                m.d.comb += [self.busy.eq(1), sincos.start.eq(1)]
                m.next = "SINCOS_WAIT"
            with m.State("SINCOS_WAIT"):
                m.d.comb += self.busy.eq(1)
                with m.If(sincos.done):
                    m.next = "SINCOS_WRITE"
            with m.State("SINCOS_WRITE"):
                m.d.comb += [self.busy.eq(1), reg_wr.data.eq(sincos.sin), reg_wr.en.eq(1)]
                m.next = "COSINE_WRITE"
            with m.State("COSINE_WRITE"):
                m.d.comb += [self.busy.eq(1), dst.eq(ir.dst + 1), reg_wr.data.eq(sincos.cos), reg_wr.en.eq(1)]
                advance()
            with m.State("FINISH"):
                m.d.comb += self.busy.eq(1)
                m.d.sync += [self.done.eq(1), fresh.eq(0), self.cycles.eq(cycle_count + 1)]
                with m.If(self.restart):
                    m.d.sync += fresh.eq(1)
                m.next = "IDLE"
        return m


def _level_bits(value, start: int, count: int):
    """Bits start, start + 2, ... (count of them) of ``value``: the per-level flag vectors."""
    return Cat(*(value[start + 2 * k] for k in range(count)))
