"""Tests of host_tools/socketcand_server.py: our socketcand-protocol bus server, in its own process.

The handshake python-can's client expects, frames relayed ordered and lossless under a burst to
every other client and never back to the sender, the frame line format (11/29-bit IDs, empty
frames), malformed commands refused with a one-line error while the connection stays usable,
127.0.0.1 only, stopped by PID."""

from __future__ import annotations

import json
import socket
import sys
import time

import can
import pytest

from emulator_support import alive, listen_addresses, start

from jointguard.host_tools.bus_server import BusServer
from jointguard.host_tools.socketcand_server import JOIN_GRACE_S, MAX_COMMAND_BYTES, SocketcandServer

N_BURST = 20000
_BURST = """
import json, sys, can
import jointguard.can_bus
bus = can.Bus(**json.loads(sys.argv[1]))
for i in range(int(sys.argv[2])):
    bus.send(can.Message(arbitration_id=0x181 + i % 4, data=i.to_bytes(8, "little"), is_extended_id=False))
echoed = bus.recv(1.0)
bus.shutdown()
sys.exit(3 if echoed is not None else 0)
"""


class _Raw:
    """A client on a bare TCP socket: what a socketcand client writes and reads, byte for byte."""

    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5.0)
        self.pending = b""

    def send(self, text: str) -> None:
        self.sock.sendall(text.encode("ascii"))

    def line(self) -> str:
        """The next ``< ... >`` from the server."""
        while b">" not in self.pending:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise AssertionError(f"connection closed; had {self.pending!r}")
            self.pending += chunk
        end = self.pending.index(b">") + 1
        line, self.pending = self.pending[:end].decode("ascii"), self.pending[end:]
        return line.strip()

    def join(self, channel: str = "jointguard") -> None:
        assert self.line() == "< hi >"
        self.send(f"< open {channel} >")
        assert self.line() == "< ok >"
        self.send("< rawmode >")
        assert self.line() == "< ok >"

    def close(self) -> None:
        self.sock.close()


@pytest.fixture(scope="module")
def server():
    with BusServer(0, protocol="socketcand") as running:
        yield running


def test_handshake_and_frame_lines(server):
    a, b = _Raw(server.port), _Raw(server.port)
    a.join()
    b.join()
    a.send("< send 181 3 1 a2 FF >< send 80 0 >< send 12345 1 7 >")
    lines = [b.line() for _ in range(3)]
    parts = [line.split(" ") for line in lines]
    assert [p[2] for p in parts] == ["181", "080", "00012345"]       # 3 digits: 11-bit; 8: 29-bit
    assert lines[0].endswith(" 01A2FF >") and lines[1].endswith("  >") and lines[2].endswith(" 07 >")
    assert all(abs(float(p[3]) - time.time()) < 60 for p in parts)   # the server's receive time, Unix seconds
    a.close()
    b.close()


def test_a_new_client_gets_its_last_ok_alone(server):
    """python-can's client compares each handshake answer (one recv) exactly: frames sent while
    it joins wait for it (JOIN_GRACE_S), they are not lost and not glued to its ``< ok >``."""
    sender = _Raw(server.port)
    sender.join()
    joining = _Raw(server.port)
    assert joining.line() == "< hi >"
    joining.send("< open jointguard >")
    assert joining.line() == "< ok >"
    joining.send("< rawmode >")
    time.sleep(JOIN_GRACE_S / 4)                           # the server has it: the client joined, its ok is sent
    for i in range(5):
        sender.send(f"< send 100 1 {i:x} >")
    time.sleep(JOIN_GRACE_S / 4)                           # the frames reached the server; the client reads only now
    assert joining.sock.recv(256) == b"< ok >"             # alone in its read: the frames were held
    assert [joining.line().split(" ")[-2] for _ in range(5)] == [f"{i:02X}" for i in range(5)]   # then all, in order
    sender.close()
    joining.close()


def test_python_can_clients_burst_ordered_lossless_no_echo(server):
    receivers = [can.Bus(**server.config) for _ in range(2)]
    sender = start([sys.executable, "-c", _BURST, json.dumps(server.config), str(N_BURST)])
    got = [[], []]
    for bus, frames in zip(receivers, got):
        while len(frames) < N_BURST and (msg := bus.recv(20.0)) is not None:
            frames.append((msg.arbitration_id, int.from_bytes(msg.data, "little")))
    assert sender.wait(60) == 0, sender.stderr.read().decode()[-2000:]      # 3: it received its own frames
    for bus in receivers:
        assert bus.recv(0.2) is None
        bus.shutdown()
    expected = [(0x181 + i % 4, i) for i in range(N_BURST)]
    assert got[0] == expected and got[1] == expected


@pytest.mark.parametrize("command, message", [
    ("< send 1G 1 00 >", "CAN ID 1G is not hex"),
    ("< send 800 1 00 >", "CAN ID 0x800 out of range; expected at most 0x7FF"),
    ("< send 181 9 0 0 0 0 0 0 0 0 0 >", "DLC 9; expected 0 .. 8"),
    ("< send 181 2 01 >", "1 data bytes for DLC 2"),
    ("< send 181 1 100 >", "not 1-2 hex digits"),
    ("< send 181 >", "expected 'send ID DLC B0 .. B7'"),
    ("< bcmmode >", "expected 'send ID DLC B0 .. B7'"),
])
def test_malformed_commands_are_refused_and_the_connection_stays(server, command, message):
    a, b = _Raw(server.port), _Raw(server.port)
    a.join()
    b.join()
    a.send(command)
    error = a.line()
    assert error.startswith("< error ") and message in error and "\n" not in error
    a.send("< send 181 1 5 >")                              # still relaying; the bad one was not relayed
    assert b.line().endswith(" 05 >")
    a.close()
    b.close()


def test_handshake_errors_and_text_without_end(server):
    a = _Raw(server.port)
    assert a.line() == "< hi >"
    a.send("< open no/such >")
    assert "'open no/such'; expected 'open CHANNEL'" in a.line()
    a.send("< open jointguard >")
    assert a.line() == "< ok >"
    a.send("< frame 1 2 >")
    assert "'frame 1 2'; expected 'rawmode'" in a.line()
    a.close()
    b = _Raw(server.port)
    b.join()
    b.send("x" * (MAX_COMMAND_BYTES + 10))
    assert "no closing angle bracket" in b.line()
    assert b.sock.recv(100) == b""                          # closed by the server
    b.close()


def test_channels_are_separate_buses(server):
    a, b, c = _Raw(server.port), _Raw(server.port), _Raw(server.port)
    a.join("one")
    b.join("two")
    c.join("one")
    a.send("< send 123 1 1 >")
    assert c.line().endswith(" 01 >")
    b.sock.settimeout(JOIN_GRACE_S + 0.3)
    with pytest.raises(socket.timeout):
        b.sock.recv(100)
    for client in (a, b, c):
        client.close()


def test_loopback_only_and_stopped_by_pid():
    with pytest.raises(ValueError, match="expected 127.0.0.1"):
        SocketcandServer(0, host="0.0.0.0")
    server = BusServer(0, protocol="socketcand").start()
    pid = server.pid
    assert listen_addresses(server.port) == {"0100007F"}
    client = can.Bus(**server.config)
    server.stop()
    assert not alive(pid) and server.pid is None
    with pytest.raises(can.CanError):          # the server's last line (at a bare end of stream python-can
        client.recv(5.0)                       # returns nothing, forever): its clients learn the bus is gone
    client.shutdown()
