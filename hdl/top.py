"""The whole FPGA: sensor front end → observer engine → joint control, behind one register bus.

Owns the composition of :class:`~jointguard.hdl.frontend.SensorFrontEnd`,
:class:`~jointguard.hdl.observer_engine.ObserverEngine` and
:class:`~jointguard.hdl.joint_control.JointControl` (with its trajectory queue), the homing
offsets, the segment staging registers, the telemetry latches, the event outputs and the one
host port, :data:`~jointguard.hdl.regbus.RegisterBus`, whose address decode is generated from a
``protocol.registers.RegisterMap``: names, addresses, writable ranges, access and constants are
read from the map object, not from constants of this module.  It must not hold sensor, observer
or control arithmetic (the sub-blocks do), nor speak CAN (the CAN node, next, is a host of the
bus).  ``host_tools.bitexact_top.BitExactTop`` is its bit-exact model.

Update path
-----------
Every front-end sample (``samples.valid``, the clock after its ``update`` tick) is registered —
positions plus the joint's ``home_offset`` (mod 2^32), currents, velocities, sensor flags — and
starts an engine update in the same clock; the engine's ``done`` starts the joint control on the
same sample, the engine's g(q), residuals and latched flags, and the ``fault`` input; the
control's ``done`` is ``update_done``: the current commands are valid.  From the sample to
``update_done``: ``program.cycles_per_update()`` + the control's cycles (at most
``ControlConfig.cycles_bound``), checked at construction to fit the update period.

``drive_enable`` is the control's: low for the "cut-torque" reaction only (2 cycles after the
crossing residual when the collision reaction is cut-torque), the other reactions keep the
drives enabled.  The front end's ``driven`` (ADC stuck detection) follows it.

Register bus (``hdl.regbus`` handshake)
---------------------------------------
A request is decoded in the clock after its strobe: an unknown address answers BAD_ADDRESS, a
write to an ``ro`` register READ_ONLY, a code outside ``[min_code, max_code]`` OUT_OF_RANGE —
each without changing anything; otherwise the write is applied in that clock (front-end,
observer and control registers in their blocks, the rest here) and ``ack`` follows one clock
later (``ack`` in the second clock after the strobe's, ``read_data`` = 0).  A read answers the register's code
(sign-extended), a ``wo`` register 0, with the same timing.  The registers held in flip-flops
by this top and the joint control (the control's gains, reactions and limits, the homing offsets,
the segment targets) are read from a copy in block RAM written with every accepted write (one
multiplexer fewer over hundreds of flip-flops; the observer's parameters are read from the
engine's RAM): these registers, like that RAM, keep their contents over a reset of the ``sync``
domain (reset-less), so that the copy and the registers never differ.  A ``segment_duration`` write
offers the segment (``segment_target``, duration) to the trajectory as soon as it takes one
(it does not while an update runs, at most ``ControlConfig.cycles_bound`` clocks); its refusal
(:data:`REFUSAL_STATUS`) is the status, the ``REFUSE_*`` reason is ``segment_status``.
Observer parameters written during an update take effect in it from the instruction that reads
them next (the bit-exact model applies writes between updates).
"""

from __future__ import annotations

from amaranth.hdl import Cat, Const, Module, Mux, Signal, signed, unsigned
from amaranth.lib import wiring
from amaranth.lib.memory import Memory
from amaranth.lib.wiring import In, Out

from jointguard.protocol.registers import DATA_BITS, MAX_JOINTS, RegisterMap, Status

from .adc import Ad7476Bus
from .frontend import FrontEndRegister, SensorFrontEnd
from .joint_control import ControlConfig, JointControl
from .observer_engine import ObserverEngine
from .qformat import CURRENT_A, POSITION_COUNTS, VELOCITY_CPS
from .quadrature import EncoderSignature
from .regbus import RegisterBus
from .trajectory import (REFUSE_ACCELERATION, REFUSE_DURATION, REFUSE_INHIBITED, REFUSE_JOINT, REFUSE_NONE,
                         REFUSE_POSITION, REFUSE_QUEUE_FULL, REFUSE_VELOCITY)

__all__ = ["JointGuardTop", "REFUSAL_STATUS", "TELEMETRY_BITS", "telemetry_shift"]

_REFUSALS = {REFUSE_NONE: Status.OK, REFUSE_JOINT: Status.BAD_ADDRESS, REFUSE_INHIBITED: Status.BUSY,
             REFUSE_QUEUE_FULL: Status.BUSY, REFUSE_DURATION: Status.OUT_OF_RANGE,
             REFUSE_POSITION: Status.OUT_OF_RANGE, REFUSE_VELOCITY: Status.OUT_OF_RANGE,
             REFUSE_ACCELERATION: Status.OUT_OF_RANGE}
#: Bus status of each trajectory refusal code (``REFUSE_*``, index = code).
REFUSAL_STATUS = tuple(_REFUSALS[code] for code in range(len(_REFUSALS)))

#: Low address bits holding the joint field (``protocol.registers``: ``block << 4 | joint``).
_JOINT_BITS = (MAX_JOINTS - 1).bit_length()
#: Telemetry words of the engine's W-bit outputs (residual, gravity) are this wide.
TELEMETRY_BITS = 32

_FRONTEND_REGISTERS = {"adc_offset": FrontEndRegister.ADC_OFFSET, "adc_gain": FrontEndRegister.ADC_GAIN,
                       "filter_length": FrontEndRegister.FILTER_LENGTH, "index_mode": FrontEndRegister.INDEX_MODE,
                       "stuck_limit": FrontEndRegister.STUCK_LIMIT}
_COMMANDS = ("clear_flags", "reaction_reset", "observer_restart")
_CONSTANTS = ("program_hash", "n_joints", "device_id")


def telemetry_shift(word_width: int) -> int:
    """Low bits dropped (arithmetic shift) from a W-bit engine output to its 32-bit telemetry
    word: its ``frac_bits`` are the program format's minus this."""
    return max(0, word_width - TELEMETRY_BITS)


class JointGuardTop(wiring.Component):
    """The FPGA top of one robot (module docstring).

    Parameters
    ----------
    frontend : :class:`SensorFrontEnd` (``SensorFrontEnd.from_robot``).
    program : the compiled ``ObserverProgram`` (``gravity=True``).
    control : :class:`ControlConfig` built from the same program.
    register_map : the :class:`~jointguard.protocol.registers.RegisterMap` of these three
        (``host_tools.register_map.register_map_for``); checked against them.

    Interface attributes
    --------------------
    adc : Out(Ad7476Bus(n)); encoder : In(EncoderSignature) array of n
        The sensor pins (``hdl.frontend``).
    host : In(:data:`RegisterBus`)
        The host port (the CAN node's slot).
    fault : In(1)
        External fault (the CAN node's heartbeat consumer): its rising edge enters
        ``fault_reaction`` at the next update.
    drive_enable : Out(1)
        The drives may apply torque.
    current_command : Out(CURRENT_A).array(n)
        Motor current commands (A), valid from ``update_done``.
    update_done : Out(1)
        One-clock pulse: an update finished (commands, telemetry and flags are new).
    contact_event, collision_event : Out(1)
        One-clock pulses: a contact / collision flag of some joint rose (latched by the engine).
    contact, collision : Out(n)
        The latched flags (bit j = joint j).
    reaction : Out(3), reaction_level : Out(2)
        Active reaction (``protocol.registers.REACTION_NAMES``) and its cause.
    timestamp : Out(32)
        Free-running clock-cycle counter (the ``timestamp`` register).
    samples_valid, engine_done : Out(1)
        Simulation taps: a sample entered the engine; the engine finished.
    engine_current, engine_position, engine_velocity : Out arrays of n; sample_flags : Out(4) array
        Simulation taps: the sample of the running update (CURRENT_A, homed counts,
        VELOCITY_CPS, ``SampleFlags``) — what the bit-exact model must be fed.
    residual, gravity : Out(signed(W)).array(n)
        Simulation taps: the engine's outputs (program formats).
    """

    def __init__(self, frontend: SensorFrontEnd, program, control: ControlConfig, register_map: RegisterMap):
        self.check_parameters(frontend, program, control, register_map)
        self.frontend, self.program, self.control_config, self.register_map = frontend, program, control, register_map
        self.engine = ObserverEngine.from_program(program)
        self.control = JointControl(control)
        n, w = program.n_dof, program.word_width
        super().__init__({
            "adc": Out(Ad7476Bus(n)),
            "encoder": In(EncoderSignature).array(n),
            "host": In(RegisterBus),
            "fault": In(1),
            "drive_enable": Out(1),
            "current_command": Out(CURRENT_A.shape()).array(n),
            "update_done": Out(1),
            "contact_event": Out(1),
            "collision_event": Out(1),
            "contact": Out(n),
            "collision": Out(n),
            "reaction": Out(3),
            "reaction_level": Out(2),
            "timestamp": Out(32),
            "samples_valid": Out(1),
            "engine_done": Out(1),
            "engine_current": Out(CURRENT_A.shape()).array(n),
            "engine_position": Out(POSITION_COUNTS.shape()).array(n),
            "engine_velocity": Out(VELOCITY_CPS.shape()).array(n),
            "sample_flags": Out(4).array(n),
            "residual": Out(signed(w)).array(n),
            "gravity": Out(signed(w)).array(n),
        })

    @staticmethod
    def check_parameters(frontend, program, control, register_map) -> None:
        """ValueError (naming the value and what was expected) unless the four agree and the
        update path fits the update period."""
        n = program.n_dof
        if frontend.n_joints != n or control.n != n or register_map.n_joints != n:
            raise ValueError(f"joints: front end {frontend.n_joints}, program {n}, control {control.n}, register map "
                             f"{register_map.n_joints}; expected all equal")
        if program.gravity_format is None:
            raise ValueError("the observer program has no gravity outputs; compile it with gravity=True")
        if not TELEMETRY_BITS <= program.word_width <= 64 or control.word_width != program.word_width:
            raise ValueError(f"word width: program {program.word_width}, control {control.word_width}; expected equal "
                             f"and >= {TELEMETRY_BITS}")
        if round(frontend.clock_hz / frontend.update_period_cycles) != control.update_hz:
            raise ValueError(f"update rate: front end {frontend.clock_hz / frontend.update_period_cycles:g} Hz, "
                             f"control {control.update_hz} Hz; expected equal")
        need = program.cycles_per_update() + control.cycles_bound + 4
        if need >= frontend.update_period_cycles:
            raise ValueError(f"the update path needs up to {need} cycles (observer {program.cycles_per_update()}, control "
                             f"{control.cycles_bound}); the update period is {frontend.update_period_cycles} cycles "
                             "(raise the clock or lower the update rate)")
        params = {(p.name, p.joint): p for p in program.params}
        known = set(_FRONTEND_REGISTERS) | {"home_offset", "segment_target", "segment_duration", "segment_status",
                                             *_COMMANDS, *_CONSTANTS, "position", "velocity", "current", "residual",
                                             "gravity", "current_command", "sensor_flags", "contact_mask",
                                             "collision_mask", "reaction", "reaction_level", "drive_enable",
                                             "cycles_per_update", "timestamp"}
        seen = set()
        for reg in register_map:
            where = f"register map: {reg.name}" + ("" if reg.joint is None else f" joint {reg.joint}")
            if reg.group == "observer":
                spec = params.get((reg.name, reg.joint))
                if spec is None:
                    raise ValueError(f"{where}: not a run-time parameter of the program")
                if (reg.min_code, reg.max_code, reg.frac_bits) != (spec.min_code, spec.max_code, spec.fmt.frac_bits):
                    raise ValueError(f"{where}: range [{reg.min_code}, {reg.max_code}] frac {reg.frac_bits}; the program "
                                     f"has [{spec.min_code}, {spec.max_code}] frac {spec.fmt.frac_bits}")
            elif reg.group == "control":
                control.register_address(reg.name, reg.joint)
                low, high = control.register_range(reg.name)
                if not low <= reg.min_code <= reg.max_code <= high:
                    raise ValueError(f"{where}: range [{reg.min_code}, {reg.max_code}] outside the controller's "
                                     f"[{low}, {high}]")
            elif reg.name not in known:
                raise ValueError(f"{where}: the top has no such register")
            elif reg.name == "filter_length" and reg.max_code > frontend.max_filter_length:
                raise ValueError(f"{where}: max {reg.max_code} above the front end's {frontend.max_filter_length}")
            seen.add(reg.name)
        missing = ({"home_offset", "segment_target", "segment_duration", *_COMMANDS} | {p.name for p in program.params}) - seen
        if missing:
            raise ValueError(f"register map lacks {', '.join(sorted(missing))}")

    def elaborate(self, platform):
        m = Module()
        m.submodules.frontend = fe = self.frontend
        m.submodules.engine = eng = self.engine
        m.submodules.control = ctl = self.control
        prog, rmap = self.program, self.register_map
        n, w = prog.n_dof, prog.word_width
        shift = telemetry_shift(w)

        # ---------------------------------------------------------------- sensors → engine → control
        wiring.connect(m, wiring.flipped(self.adc), fe.adc)
        for j in range(n):
            wiring.connect(m, wiring.flipped(self.encoder[j]), fe.encoder[j])
        m.d.comb += fe.driven.eq(Mux(ctl.drive_enable, (1 << n) - 1, 0))
        # reset-less, as their read-back copy (``shadow``) and the observer's parameter RAM
        homes = [Signal(POSITION_COUNTS.shape(), name=f"home_offset{j}", reset_less=True,
                        init=rmap["home_offset", j].reset_code) for j in range(n)]
        targets = [Signal(signed(32), name=f"segment_target{j}", reset_less=True,
                          init=rmap["segment_target", j].reset_code) for j in range(n)]
        payload = fe.samples.payload
        flags = [Signal(4, name=f"sample_flags{j}") for j in range(n)]
        with m.If(fe.samples.valid):
            for j in range(n):
                m.d.sync += [
                    eng.current[j].eq(payload[j].current),
                    # sign-extended to POSITION_COUNTS; wraps like the engine's angle (mod 2^32)
                    eng.position[j].eq(payload[j].position + homes[j]),
                    eng.velocity[j].eq(payload[j].velocity),
                    flags[j].eq(payload[j].flags.as_value()),
                ]
        m.d.sync += eng.update.eq(fe.samples.valid)
        m.d.comb += [
            ctl.start.eq(eng.done), ctl.contact.eq(eng.contact), ctl.collision.eq(eng.collision),
            ctl.fault.eq(self.fault),
            self.drive_enable.eq(ctl.drive_enable), self.update_done.eq(ctl.done),
            self.contact.eq(eng.contact), self.collision.eq(eng.collision),
            self.reaction.eq(ctl.reaction), self.reaction_level.eq(ctl.reaction_level),
            self.samples_valid.eq(fe.samples.valid), self.engine_done.eq(eng.done),
        ]
        for j in range(n):
            m.d.comb += [
                ctl.position[j].eq(eng.position[j]), ctl.velocity[j].eq(eng.velocity[j]),
                ctl.gravity[j].eq(eng.gravity[j]), ctl.residual[j].eq(eng.residual[j]),
                self.current_command[j].eq(ctl.current_command[j]),
                self.engine_current[j].eq(eng.current[j]), self.engine_position[j].eq(eng.position[j]),
                self.engine_velocity[j].eq(eng.velocity[j]), self.sample_flags[j].eq(flags[j]),
                self.residual[j].eq(eng.residual[j]), self.gravity[j].eq(eng.gravity[j]),
            ]

        # ---------------------------------------------------------------- events
        timestamp = Signal(32)
        m.d.sync += timestamp.eq(timestamp + 1)
        prev_contact, prev_collision = Signal(n), Signal(n)
        m.d.sync += [prev_contact.eq(eng.contact), prev_collision.eq(eng.collision)]
        m.d.comb += [self.timestamp.eq(timestamp),
                     self.contact_event.eq((eng.contact & ~prev_contact).any()),
                     self.collision_event.eq((eng.collision & ~prev_collision).any())]

        # ---------------------------------------------------------------- register bus
        params = {(p.name, p.joint): p.address for p in prog.params}
        sources = {
            "position": lambda j: eng.position[j], "velocity": lambda j: eng.velocity[j],
            "current": lambda j: eng.current[j], "residual": lambda j: eng.residual[j] >> shift,
            "gravity": lambda j: eng.gravity[j] >> shift, "current_command": lambda j: ctl.current_command[j],
            "sensor_flags": lambda j: flags[j], "home_offset": lambda j: homes[j],
            "segment_target": lambda j: targets[j],
            "contact_mask": lambda j: eng.contact, "collision_mask": lambda j: eng.collision,
            "reaction": lambda j: ctl.reaction, "reaction_level": lambda j: ctl.reaction_level,
            "drive_enable": lambda j: ctl.drive_enable, "cycles_per_update": lambda j: eng.cycles,
            "timestamp": lambda j: timestamp, "segment_status": lambda j: ctl.segment_status,
        }
        commands = {"clear_flags": eng.clear, "reaction_reset": ctl.reaction_reset, "observer_restart": eng.restart}
        bus = self.host
        address = Signal(16)
        data = Signal(DATA_BITS)
        is_write = Signal()
        status = Signal(3)
        read_data = Signal(DATA_BITS)
        from_engine = Signal()
        # The read-back copy of the registers this top and the joint control hold in flip-flops
        # (the control's, the homing offsets, the segment targets): written with every accepted
        # write, read in the clock after DECODE like the engine's parameter RAM, so that their
        # reads need no multiplexer over the flip-flops.  Row ``slot << 4 | joint``, one slot per
        # block (``_shadow_slots``).
        slots = _shadow_slots(rmap)
        shadow_init = [0] * (len(slots) << _JOINT_BITS)
        for reg in rmap:
            if reg.block in slots:
                shadow_init[slots[reg.block] << _JOINT_BITS | (reg.joint or 0)] = reg.reset_code & ((1 << DATA_BITS) - 1)
        m.submodules.shadow = shadow = Memory(shape=unsigned(DATA_BITS), depth=len(shadow_init), init=shadow_init)
        shadow_write = shadow.write_port()
        shadow_read = shadow.read_port()
        shadow_row = Signal(range(len(shadow_init)))
        from_shadow = Signal()
        block_slot = Signal(range(len(slots)))
        with m.Switch(bus.address[_JOINT_BITS:]):
            for block, slot in slots.items():
                with m.Case(block):
                    m.d.comb += block_slot.eq(slot)
        m.d.comb += [shadow_read.addr.eq(shadow_row), shadow_write.addr.eq(shadow_row), shadow_write.data.eq(data)]
        seg_joint = Signal(range(max(n, 2)))
        seg_duration = Signal(16)
        m.d.comb += [ctl.segment.payload.joint.eq(seg_joint), ctl.segment.payload.duration.eq(seg_duration),
                     ctl.segment.payload.target.eq(_select(targets, seg_joint))]
        refusal_status = Signal(3)
        with m.Switch(ctl.segment_status):
            for code, st in enumerate(REFUSAL_STATUS):
                with m.Case(code):
                    m.d.comb += refusal_status.eq(st)

        with m.FSM(name="host_bus"):
            with m.State("IDLE"):
                with m.If(bus.write | bus.read):
                    m.d.sync += [address.eq(bus.address), data.eq(bus.write_data), is_write.eq(bus.write),
                                 read_data.eq(0), from_engine.eq(0), from_shadow.eq(0),
                                 shadow_row.eq(Cat(bus.address[:_JOINT_BITS], block_slot))]
                    m.next = "DECODE"
            with m.State("DECODE"):
                m.next = "ACK"
                # decoded by block, then by joint field: 4 + 12 address bits compared per case,
                # not 16 per register
                blocks = {}
                for reg in rmap:
                    blocks.setdefault(reg.address >> _JOINT_BITS, []).append(reg)
                with m.Switch(address[_JOINT_BITS:]):
                    for block, regs in blocks.items():
                        with m.Case(block):
                            with m.Switch(address[:_JOINT_BITS]):
                                for reg in regs:
                                    with m.Case(reg.address & ((1 << _JOINT_BITS) - 1)):
                                        self._decode(m, reg, is_write, data, status, read_data, from_engine, params,
                                                     sources, commands, homes, targets, seg_joint, seg_duration,
                                                     slots, shadow_write, from_shadow)
                                with m.Default():
                                    m.d.sync += status.eq(Status.BAD_ADDRESS)
                    with m.Default():
                        m.d.sync += status.eq(Status.BAD_ADDRESS)
            with m.State("SEGMENT"):
                m.d.comb += ctl.segment.valid.eq(1)
                with m.If(ctl.segment.ready):
                    m.next = "SEGMENT_STATUS"
            with m.State("SEGMENT_STATUS"):
                m.d.sync += status.eq(refusal_status)
                m.next = "ACK"
            with m.State("ACK"):
                m.d.comb += [bus.ack.eq(1), bus.status.eq(status),
                             bus.read_data.eq(Mux(from_shadow, shadow_read.data,
                                                  Mux(from_engine, eng.reg_read_data[:DATA_BITS], read_data)))]
                m.next = "IDLE"
        return m

    def _decode(self, m, reg, is_write, data, status, read_data, from_engine, params, sources, commands, homes,
                targets, seg_joint, seg_duration, slots, shadow_write, from_shadow):
        """The DECODE clock of a request to ``reg`` (inside its ``Case``)."""
        j = reg.joint if reg.joint is not None else 0
        code = data.as_signed() if reg.signed else data
        with m.If(is_write):
            if not reg.writable:
                m.d.sync += status.eq(Status.READ_ONLY)
            else:
                with m.If((code < reg.min_code) | (code > reg.max_code)):
                    m.d.sync += status.eq(Status.OUT_OF_RANGE)
                with m.Else():
                    m.d.sync += status.eq(Status.OK)
                    self._write(m, reg, j, code, data, params, commands, homes, targets, seg_joint, seg_duration)
                    if reg.block in slots:
                        m.d.comb += shadow_write.en.eq(1)
        with m.Else():
            m.d.sync += status.eq(Status.OK)
            if reg.block in slots:
                m.d.sync += from_shadow.eq(1)
            elif reg.readable:                          # a wo register reads as 0
                self._read(m, reg, j, read_data, from_engine, params, sources)

    def _write(self, m, reg, j, code, data, params, commands, homes, targets, seg_joint, seg_duration):
        """An accepted write to ``reg``: applied in its block (or here) in this clock."""
        fe, eng, ctl, cfg = self.frontend, self.engine, self.control, self.control_config
        if reg.name in _FRONTEND_REGISTERS:
            m.d.comb += [fe.config.valid.eq(1), fe.config.payload.register.eq(_FRONTEND_REGISTERS[reg.name]),
                         fe.config.payload.joint.eq(j), fe.config.payload.value.eq(code)]
        elif reg.group == "observer":
            m.d.comb += [eng.reg_write.eq(1), eng.reg_address.eq(params[reg.name, reg.joint]), eng.reg_data.eq(code)]
        elif reg.group == "control":
            m.d.comb += [ctl.reg_write.eq(1), ctl.reg_address.eq(cfg.register_address(reg.name, reg.joint)),
                         ctl.reg_data.eq(data)]
        elif reg.name in commands:
            m.d.comb += commands[reg.name].eq(1)
        elif reg.name == "home_offset":
            m.d.sync += homes[j].eq(code)
        elif reg.name == "segment_target":
            m.d.sync += targets[j].eq(code)
        elif reg.name == "segment_duration":
            m.d.sync += [seg_joint.eq(j), seg_duration.eq(code)]
            m.next = "SEGMENT"
        else:
            raise AssertionError(f"register {reg.name}: no write route")

    def _read(self, m, reg, j, read_data, from_engine, params, sources):
        """A read of ``reg``: its code into ``read_data`` (or the engine's read port, next clock)."""
        fe, eng, ctl, cfg = self.frontend, self.engine, self.control, self.control_config
        if reg.name in _FRONTEND_REGISTERS:
            m.d.comb += [fe.read_register.eq(_FRONTEND_REGISTERS[reg.name]), fe.read_joint.eq(j)]
            m.d.sync += read_data.eq(fe.read_value)
        elif reg.group == "observer":
            m.d.comb += eng.reg_read_address.eq(params[reg.name, reg.joint])
            m.d.sync += from_engine.eq(1)
        elif reg.group == "control":
            m.d.comb += ctl.reg_read_address.eq(cfg.register_address(reg.name, reg.joint))
            m.d.sync += read_data.eq(ctl.reg_read_data)
        elif reg.name in _CONSTANTS:
            m.d.sync += read_data.eq(Const(reg.reset_code, unsigned(DATA_BITS)))
        elif reg.name in sources:
            m.d.sync += read_data.eq(sources[reg.name](j))
        else:
            raise AssertionError(f"register {reg.name}: no read route")


def _shadow_slots(rmap) -> dict:
    """``{block: slot}`` of the blocks whose reads come from the top's read-back copy: the
    joint control's registers, the homing offsets and the segment targets (all ``rw``)."""
    slots = {}
    for reg in rmap:
        if reg.group == "control" or reg.name in ("home_offset", "segment_target"):
            if not reg.readable or not reg.writable:
                raise ValueError(f"register map: {reg.name} is {reg.access}; the top holds it read-write")
            slots.setdefault(reg.block, len(slots))
    return slots


def _select(values, index):
    """``values[index]`` (a list of signals of one shape) as a multiplexer."""
    out = values[0]
    for k in range(1, len(values)):
        out = Mux(index == k, values[k], out)
    return out
