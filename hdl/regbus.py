"""The FPGA's register bus: one request/acknowledge port through which a host reaches every register.

Owns the bus's :class:`RegisterBus` signature and its handshake; the address space, the status
codes and what each register means are ``protocol.registers`` (one map for the whole top).  It
must not decode addresses (``hdl.top`` does, from the map).

Handshake (one request outstanding)
-----------------------------------
Seen from the host (``Out`` members are driven by the host):

==============  =====  =========================================================================
``address``     out 16  bus address (``block << 4 | joint``), held with the strobe
``write_data``  out 32  the code to write (two's complement for a signed register)
``write``       out 1   one-clock strobe: write ``write_data`` to ``address``
``read``        out 1   one-clock strobe: read ``address``
``ack``         in 1    one-clock pulse: the request is done; ``status`` and ``read_data`` valid
``read_data``   in 32   the register's code (a read), sign-extended; 0 for a write or a refusal
``status``      in 3    ``protocol.registers.Status`` of the request
==============  =====  =========================================================================

After a strobe the host waits for ``ack`` before the next strobe; a strobe while a request is
outstanding is ignored.  ``ack`` comes at least 2 clocks after the strobe (a segment write waits
for the trajectory's update to finish; see ``hdl.top``).  A host of the bus is the CAN node
(SDO server, RPDOs), the board's serial shift register (``hdl.board``) or a testbench.
"""

from __future__ import annotations

from amaranth.lib import wiring
from amaranth.lib.wiring import In, Out

from jointguard.protocol.registers import ADDRESS_BITS, DATA_BITS, STATUS_BITS

__all__ = ["RegisterBus"]

#: The register bus, from the host's side (module docstring); a device takes ``In(RegisterBus)``.
RegisterBus = wiring.Signature({
    "address": Out(ADDRESS_BITS),
    "write_data": Out(DATA_BITS),
    "write": Out(1),
    "read": Out(1),
    "ack": In(1),
    "read_data": In(DATA_BITS),
    "status": In(STATUS_BITS),
})
