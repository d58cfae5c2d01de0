"""Tests of host_tools/bus_server.py: the bus server (socketcand: ours; remote: python-can-remote) on 127.0.0.1, by PID.

With either protocol: frames between processes arrive in order and all of them, at every other
client; the server listens on 127.0.0.1 only; ``jointguard bus serve`` runs it until SIGTERM;
nothing is left."""

from __future__ import annotations

import json
import re
import signal
import sys

import can
import pytest

from emulator_support import alive, listen_addresses, start, stop, wait_for_line

from jointguard.can_bus import bus_config
from jointguard.host_tools.bus_server import PROTOCOLS, BusServer, free_port

N_FRAMES = 3000
_SENDER = """
import json, sys, can
bus = can.Bus(**json.loads(sys.argv[1]))
for i in range(int(sys.argv[2])):
    bus.send(can.Message(arbitration_id=0x100 + i % 0x600, data=i.to_bytes(4, "little"), is_extended_id=False))
bus.shutdown()
"""


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_frames_between_processes_ordered_and_lossless(protocol):
    with BusServer(0, protocol=protocol) as server:
        pid = server.pid
        assert listen_addresses(server.port) == {"0100007F"}          # 127.0.0.1, not 0.0.0.0
        receivers = [can.Bus(**server.config) for _ in range(2)]
        sender = start([sys.executable, "-c", _SENDER, json.dumps(server.config), str(N_FRAMES)])
        got = [[], []]
        for bus, frames in zip(receivers, got):
            while len(frames) < N_FRAMES and (msg := bus.recv(10.0)) is not None:
                frames.append(int.from_bytes(msg.data, "little"))
        assert sender.wait(30) == 0
        for bus in receivers:
            assert bus.recv(0.2) is None
            bus.shutdown()
    assert got[0] == got[1] == list(range(N_FRAMES))
    assert not alive(pid) and not alive(sender.pid)


def test_a_busy_port_is_refused():
    with BusServer(0) as server:
        with pytest.raises(ValueError, match=f"port {server.port} .* already in use"):
            BusServer(server.port).start()
    with pytest.raises(ValueError, match="--port"):
        BusServer(-1)
    with pytest.raises(ValueError, match="--protocol 'udp'"):
        BusServer(0, protocol="udp")


@pytest.mark.parametrize("protocol, interface, channel", [("socketcand", "socketcand", "jointguard"),
                                                          ("remote", "remote", "ws://127.0.0.1:{port}/")])
def test_bus_serve_command_until_sigterm(protocol, interface, channel):
    port = free_port()
    channel = channel.format(port=port)
    serve = start([sys.executable, "-m", "jointguard", "bus", "serve", "--port", str(port), "--protocol", protocol])
    line = wait_for_line(serve, "bus server")
    child = int(re.search(r"pid (\d+)", line).group(1))
    assert f"interface={interface} channel={channel}" in line
    config = bus_config(interface, channel, port=port if interface == "socketcand" else None)
    a, b = (can.Bus(**config) for _ in range(2))
    a.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
    assert b.recv(5.0).arbitration_id == 0x80
    a.shutdown()
    b.shutdown()
    assert stop(serve, signal.SIGTERM) == 0
    assert not alive(child) and not alive(serve.pid)
