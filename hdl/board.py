"""A thin board wrapper of the FPGA top for implementation: real pins, the host bus behind a serial shift register.

Owns :class:`BoardTop`: the pins a board would have around :class:`~jointguard.hdl.top.JointGuardTop`
— the ADCs and encoders, ``drive_enable``, the latched flags, the ``fault`` input — plus two
serial ports so that synthesis keeps the whole design without hundreds of pins: the host's
register bus behind a shift register (a request shifted in, the answer shifted out) and the
current commands shifted out after every update (where a board would have its drive
interface).  It holds no logic of the top; ``host_tools.report`` synthesizes it.

Serial host port
----------------
``host_sdi`` is shifted in every clock (LSB first) into a 49-bit request word: bit 0 write (1)
or read (0), bits 1..16 the address, 17..48 the write data.  A rising edge of ``host_load``
issues the request held then.  At the bus's ``ack`` the answer — status (3 bits) then read data
(32), LSB first — is loaded into the response register, which ``host_sdo`` shifts out from the
next clock on, one bit per clock; ``host_ack`` pulses with the load.

Command port
------------
At ``update_done`` the current commands of all joints (CURRENT_A codes, joint 0 first, LSB
first) are loaded into a shift register that ``command_sdo`` shifts out one bit per clock;
``update_done`` is a pin too (the frame strobe).
"""

from __future__ import annotations

from amaranth.hdl import Cat, Module, Signal
from amaranth.lib import wiring
from amaranth.lib.wiring import In, Out

from jointguard.protocol.registers import ADDRESS_BITS, DATA_BITS, STATUS_BITS

from .adc import Ad7476Bus
from .quadrature import EncoderSignature
from .top import JointGuardTop

__all__ = ["BoardTop", "FpgaBoard"]


class BoardTop(wiring.Component):
    """Board-level wrapper of a :class:`JointGuardTop` (module docstring).

    Attributes
    ----------
    adc : Out(Ad7476Bus(n)); encoder : In(EncoderSignature) array of n; fault : In(1)
    drive_enable : Out(1); contact, collision : Out(n); collision_event : Out(1)
    host_sdi, host_load : In(1); host_sdo, host_ack : Out(1)
        The serial register-bus port.
    command_sdo, update_done : Out(1)
        The serial current-command port and its frame strobe.
    """

    def __init__(self, top: JointGuardTop):
        self.top = top
        n = top.program.n_dof
        super().__init__({
            "adc": Out(Ad7476Bus(n)),
            "encoder": In(EncoderSignature).array(n),
            "fault": In(1),
            "drive_enable": Out(1),
            "contact": Out(n),
            "collision": Out(n),
            "collision_event": Out(1),
            "host_sdi": In(1),
            "host_load": In(1),
            "host_sdo": Out(1),
            "host_ack": Out(1),
            "command_sdo": Out(1),
            "update_done": Out(1),
        })

    def elaborate(self, platform):
        m = Module()
        m.submodules.top = top = self.top
        n = top.program.n_dof
        _connect_sensors(m, self, top, n)
        m.d.comb += [
            top.fault.eq(self.fault), self.drive_enable.eq(top.drive_enable), self.contact.eq(top.contact),
            self.collision.eq(top.collision), self.collision_event.eq(top.collision_event),
            self.update_done.eq(top.update_done),
        ]

        # ---------------------------------------------------------------- serial host port
        request = Signal(1 + ADDRESS_BITS + DATA_BITS)
        m.d.sync += request.eq(Cat(request[1:], self.host_sdi))
        load = Signal()
        m.d.sync += [load.eq(self.host_load), top.host.write.eq(0), top.host.read.eq(0)]
        address = Signal(ADDRESS_BITS)
        data = Signal(DATA_BITS)
        with m.If(self.host_load & ~load):
            m.d.sync += [address.eq(request[1:1 + ADDRESS_BITS]), data.eq(request[1 + ADDRESS_BITS:]),
                         top.host.write.eq(request[0]), top.host.read.eq(~request[0])]
        m.d.comb += [top.host.address.eq(address), top.host.write_data.eq(data)]
        response = Signal(STATUS_BITS + DATA_BITS)
        with m.If(top.host.ack):
            m.d.sync += response.eq(Cat(top.host.status, top.host.read_data))
        with m.Else():
            m.d.sync += response.eq(response[1:])
        m.d.comb += [self.host_sdo.eq(response[0]), self.host_ack.eq(top.host.ack)]

        _serial_command_port(m, top, self.command_sdo)
        return m


def _connect_sensors(m, board, inner, n: int) -> None:
    """The ADC and encoder pins of ``board`` to ``inner`` (the top or the whole FPGA)."""
    wiring.connect(m, wiring.flipped(board.adc), inner.adc)
    for j in range(n):
        wiring.connect(m, wiring.flipped(board.encoder[j]), inner.encoder[j])


def _serial_command_port(m, top, sdo) -> None:
    """At ``update_done`` the current commands of all joints (CURRENT_A codes, joint 0 first,
    LSB first) are loaded into a shift register that ``sdo`` shifts out one bit per clock."""
    commands = Cat(*(top.current_command[j] for j in range(top.program.n_dof)))
    frame = Signal(len(commands))
    with m.If(top.update_done):
        m.d.sync += frame.eq(commands)
    with m.Else():
        m.d.sync += frame.eq(frame[1:])
    m.d.comb += sdo.eq(frame[0])


class FpgaBoard(wiring.Component):
    """Board-level wrapper of the whole FPGA, :class:`~jointguard.hdl.fpga.JointGuardFpga` (top +
    CAN node), for implementation.

    The CAN node's frame streams are where a bit-level CAN controller (an SJA1000-compatible core
    and its transceiver on two pins) would attach; here they go through two serial shift
    registers, so that synthesis keeps the node whole without 80-bit ports on pins.  An RX frame
    (``CanFrame``: id 11, dlc 4, data 64 bits, LSB first) is shifted in on ``can_sdi`` and offered
    to the node at a rising edge of ``can_load`` (``can_busy`` while the node has not taken it);
    a TX frame the node offers is loaded into the response register (``can_tx_valid`` pulses) and
    shifted out on ``can_sdo``.  The current commands leave as in :class:`BoardTop`.

    Attributes
    ----------
    adc : Out(Ad7476Bus(n)); encoder : In(EncoderSignature) array of n; drive_enable : Out(1)
    can_sdi, can_load : In(1); can_busy, can_sdo, can_tx_valid : Out(1)
    command_sdo : Out(1)
    """

    def __init__(self, fpga):
        self.fpga = fpga
        n = fpga.top.program.n_dof
        super().__init__({
            "adc": Out(Ad7476Bus(n)),
            "encoder": In(EncoderSignature).array(n),
            "drive_enable": Out(1),
            "can_sdi": In(1),
            "can_load": In(1),
            "can_busy": Out(1),
            "can_sdo": Out(1),
            "can_tx_valid": Out(1),
            "command_sdo": Out(1),
        })

    def elaborate(self, platform):
        m = Module()
        m.submodules.fpga = fpga = self.fpga
        n = fpga.top.program.n_dof
        _connect_sensors(m, self, fpga, n)
        m.d.comb += self.drive_enable.eq(fpga.drive_enable)

        rx = fpga.can_rx
        width = len(rx.payload.as_value())
        shift_in = Signal(width)
        m.d.sync += shift_in.eq(Cat(shift_in[1:], self.can_sdi))
        load = Signal()
        m.d.sync += load.eq(self.can_load)
        with m.If(self.can_load & ~load):
            m.d.sync += [rx.payload.eq(shift_in), rx.valid.eq(1)]
        with m.Elif(rx.ready):
            m.d.sync += rx.valid.eq(0)
        m.d.comb += self.can_busy.eq(rx.valid)

        tx = fpga.can_tx
        shift_out = Signal(width)
        m.d.comb += tx.ready.eq(1)
        with m.If(tx.valid):
            m.d.sync += shift_out.eq(tx.payload)
        with m.Else():
            m.d.sync += shift_out.eq(shift_out[1:])
        m.d.comb += [self.can_sdo.eq(shift_out[0]), self.can_tx_valid.eq(tx.valid)]

        _serial_command_port(m, fpga.top, self.command_sdo)
        return m
