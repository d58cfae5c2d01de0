"""Tests of host_tools/node_bus.py: the node's model answering on a python-can virtual bus."""

from __future__ import annotations

import can

from protocol_support import device, make_top, sdo_upload

from jointguard.host_tools.bitexact_node import BitExactNode
from jointguard.host_tools.node_bus import NodeOnBus


def test_boot_up_sdo_and_heartbeat_on_a_virtual_bus():
    dev = device("paper-2r")
    node = BitExactNode(dev.profile, make_top(dev), 1_000_000)
    with can.Bus(interface="virtual", channel="test-node-bus") as node_side, \
            can.Bus(interface="virtual", channel="test-node-bus") as client:
        with NodeOnBus(node, node_side) as adapter:
            boot = client.recv(timeout=1.0)
            assert (boot.arbitration_id, bytes(boot.data)) == (0x701, b"\x00")
            client.send(can.Message(arbitration_id=0x601, data=sdo_upload(0x1000, 0), is_extended_id=False))
            answer = client.recv(timeout=1.0)
            assert answer.arbitration_id == 0x581 and bytes(answer.data[4:]) == (0x00020192).to_bytes(4, "little")
            adapter.advance(100 * 1000)                   # 100 ms: one heartbeat (0x1017 = 100 ms)
            beat = client.recv(timeout=1.0)
            assert (beat.arbitration_id, bytes(beat.data)) == (0x701, b"\x7f")
            client.send(can.Message(arbitration_id=0x601, data=b"\x40", is_extended_id=False))  # short: ignored
            assert client.recv(timeout=0.2) is None
        assert adapter.errors == []
