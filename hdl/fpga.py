"""The whole FPGA: the top (``hdl.top.JointGuardTop``) with its CAN node (``hdl.can_node.CanNode``) as the bus host.

Owns :class:`JointGuardFpga`, the wiring of the two: the node drives the top's register bus
and its ``fault`` input; the top's flags, event pulses, reaction status, cycle counter and
sample flags feed the node.  Outside it are the sensor pins, the drive outputs and the CAN
controller's frame streams (``can_rx``/``can_tx``, :data:`~jointguard.hdl.can_node.CanFrame`).
It is what Verilog export, the implementation report and the HDL emulation elaborate.  It must
not hold logic of its own.
"""

from __future__ import annotations

from amaranth.hdl import Module
from amaranth.lib import stream, wiring
from amaranth.lib.wiring import In, Out

from jointguard.protocol.dictionary import DeviceProfile

from .adc import Ad7476Bus
from .can_node import CanFrame, CanNode
from .qformat import CURRENT_A
from .quadrature import EncoderSignature
from .top import JointGuardTop

__all__ = ["JointGuardFpga"]


class JointGuardFpga(wiring.Component):
    """One robot's FPGA (module docstring).

    Parameters
    ----------
    frontend, program, control, register_map : as :class:`JointGuardTop`.
    profile : the node's :class:`DeviceProfile`, built from the same register map.
    clock_hz : the clock (the front end's; a multiple of 1000 Hz).

    Interface attributes
    --------------------
    adc, encoder : the sensor pins (the top's).
    can_rx : In(stream.Signature(CanFrame)); can_tx : Out(stream.Signature(CanFrame))
        To the bit-level CAN controller.
    drive_enable : Out(1); current_command : Out(CURRENT_A).array(n)
        The drive outputs.
    top, node : the two submodules (simulation taps: ``top.collision``, ``node.fault`` ...).
    """

    def __init__(self, frontend, program, control, register_map, profile: DeviceProfile, clock_hz: int):
        if profile.register_map != register_map:
            raise ValueError("the node's profile was built from another register map")
        if round(frontend.clock_hz) != clock_hz:
            raise ValueError(f"clock_hz = {clock_hz}; the front end runs at {frontend.clock_hz:g} Hz")
        self.top = JointGuardTop(frontend, program, control, register_map)
        self.node = CanNode(profile, clock_hz)
        n = program.n_dof
        super().__init__({
            "adc": Out(Ad7476Bus(n)),
            "encoder": In(EncoderSignature).array(n),
            "can_rx": In(stream.Signature(CanFrame)),
            "can_tx": Out(stream.Signature(CanFrame)),
            "drive_enable": Out(1),
            "current_command": Out(CURRENT_A.shape()).array(n),
        })

    def elaborate(self, platform):
        m = Module()
        m.submodules.top = top = self.top
        m.submodules.node = node = self.node
        n = top.program.n_dof
        wiring.connect(m, wiring.flipped(self.adc), top.adc)
        for j in range(n):
            wiring.connect(m, wiring.flipped(self.encoder[j]), top.encoder[j])
            m.d.comb += [self.current_command[j].eq(top.current_command[j]),
                         node.sensor_flags[j].eq(top.sample_flags[j])]
        wiring.connect(m, wiring.flipped(self.can_rx), node.rx)
        wiring.connect(m, wiring.flipped(self.can_tx), node.tx)
        wiring.connect(m, node.bus, top.host)
        m.d.comb += [
            top.fault.eq(node.fault), self.drive_enable.eq(top.drive_enable),
            node.contact.eq(top.contact), node.collision.eq(top.collision),
            node.contact_event.eq(top.contact_event), node.collision_event.eq(top.collision_event),
            node.update_done.eq(top.update_done), node.reaction.eq(top.reaction),
            node.reaction_level.eq(top.reaction_level), node.timestamp.eq(top.timestamp),
        ]
        return m
