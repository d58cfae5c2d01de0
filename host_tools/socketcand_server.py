"""A CAN bus shared by processes on 127.0.0.1, spoken in the socketcand protocol: one process, one thread.

Owns the server behind ``jointguard bus serve --protocol socketcand`` (the default;
``host_tools.bus_server.BusServer`` starts it as ``python -m jointguard.host_tools.socketcand_server
--port P``).  Its clients are python-can's built-in ``socketcand`` interface (``interface =
"socketcand"``, ``channel``, ``host = "127.0.0.1"``, ``port``; ``jointguard.can_bus.socketcand_config``)
or anything else that speaks socketcand's raw mode.  It listens on 127.0.0.1 only.  It must not
interpret a frame beyond its ID, length and bytes.

The protocol (socketcand's ASCII commands, the subset python-can's client uses)
-------------------------------------------------------------------------------
- On connect the server says ``< hi >``; the client answers ``< open CHANNEL >`` (any name of
  letters, digits, ``_ . -``: one bus per name) → ``< ok >``; then ``< rawmode >`` → ``< ok >``.
- In raw mode the client sends ``< send ID DLC B0 .. Bn >`` (ID hex: 3 digits for an 11-bit
  ID, more for a 29-bit one; DLC 0 .. 8; each byte 1-2 hex digits) and receives every other
  client's frames on its channel as ``< frame ID SECS.USECS HEX >`` (the server's receive time,
  Unix time; HEX the bytes without spaces; an empty frame has two spaces before ``>``, which
  python-can's parser needs).
- A client does not receive its own frames.  Frames are relayed in the order the server reads
  them, to every other client of the channel, through an unbounded buffer per client (ordered,
  lossless); a client that lets more than :data:`MAX_BACKLOG_BYTES` pile up is disconnected
  (logged), so that it cannot take the server's memory.
- Malformed input is refused with one line ``< error ... >`` naming what was wrong and what was
  expected (also logged on stderr); the connection stays open.  When the server stops
  (SIGTERM/SIGINT) every client gets :data:`STOPPING`, then the connection closes.  Text without any ``>`` beyond
  :data:`MAX_COMMAND_BYTES` closes the connection.
- python-can's client reads each handshake answer with one ``recv(256)`` and compares it
  exactly, so nothing may reach a client in the same read as its last ``< ok >``: frames for a
  client are held (buffered, not dropped) for :data:`JOIN_GRACE_S` after that ``< ok >``.
"""

from __future__ import annotations

import argparse
import gc
import re
import selectors
import signal
import socket
import sys
import time

__all__ = ["SocketcandServer", "JOIN_GRACE_S", "MAX_BACKLOG_BYTES", "MAX_COMMAND_BYTES", "STOPPING", "main"]

#: How long frames for a client that just entered raw mode are held, s (see the module docstring).
JOIN_GRACE_S = 0.2
#: Bytes waiting for one client beyond which it is disconnected (about 1.5 million frames).
MAX_BACKLOG_BYTES = 64 * 1024 * 1024
#: Longest text accepted without a closing ``>`` (the longest valid command is 46 characters).
MAX_COMMAND_BYTES = 1024
_CHANNEL_NAME = re.compile(rb"^[A-Za-z0-9_.\-]{1,64}$")
_HEX_DIGITS = frozenset(b"0123456789abcdefABCDEF")
_GREETING, _OK = b"< hi >", b"< ok >"
#: The server's last line to every client when it stops.  python-can's client raises CanError on
#: it ("Failed to receive": not a frame), which is how its users learn that the bus is gone — at
#: the end of the stream alone it would return nothing, forever.
STOPPING = b"< error bus server stopping >"
_READ_BYTES = 65536


def _printable(text: bytes) -> str:
    """The client's command for an error line: without its ``<``/``>`` (they delimit lines), at most 60 chars."""
    shown = text.decode("ascii", "replace").strip("<> ").replace("<", "?").replace(">", "?")
    return shown if len(shown) <= 60 else shown[:57] + "..."


class _Client:
    __slots__ = ("sock", "address", "inbox", "outbox", "state", "channel", "held_until", "writing")

    def __init__(self, sock: socket.socket, address):
        self.sock, self.address = sock, address
        self.inbox = bytearray()
        self.outbox = bytearray()
        self.state = "hello"                 # hello → open → raw
        self.channel: bytes | None = None
        self.held_until = 0.0                # raw mode: frames wait until then (JOIN_GRACE_S)
        self.writing = False                 # registered for EVENT_WRITE


class SocketcandServer:
    """``SocketcandServer(port).serve_forever()`` (module docstring); ``port`` 0: a free one
    (:attr:`port` then tells which).  ``log`` gets one line per connection and per refusal."""

    def __init__(self, port: int, host: str = "127.0.0.1", log=sys.stderr):
        if host != "127.0.0.1":
            raise ValueError(f"host {host!r}; expected 127.0.0.1 (the bus server serves the loopback interface only)")
        if not (isinstance(port, int) and 0 <= port <= 65535):
            raise ValueError(f"port {port!r}; expected an integer 0 .. 65535")
        self.log = log
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind((host, port))
        self.listener.listen(64)
        self.listener.setblocking(False)
        self.port = self.listener.getsockname()[1]
        self.selector = selectors.DefaultSelector()
        self.selector.register(self.listener, selectors.EVENT_READ, None)
        self.channels: dict[bytes, list[_Client]] = {}
        self.frames_relayed = 0
        self._dirty: set[_Client] = set()
        self._held: set[_Client] = set()

    # ------------------------------------------------------------------ the loop
    def serve_forever(self) -> None:
        """Until the process is signalled (or :meth:`close` from a handler)."""
        while True:
            self.serve_once(None)

    def serve_once(self, timeout_s: float | None) -> None:
        """One round: wait for sockets (at most ``timeout_s``; None: until one is ready or a held
        client's grace ends), handle every ready one, then write what each client has waiting."""
        if self._held:
            wait = max(0.0, min(c.held_until for c in self._held) - time.monotonic())
            timeout_s = wait if timeout_s is None else min(timeout_s, wait)
        for key, events in self.selector.select(timeout_s):
            client = key.data
            if client is None:
                self._accept()
                continue
            if events & selectors.EVENT_READ and client.sock.fileno() >= 0:
                self._read(client)
            if events & selectors.EVENT_WRITE and client.sock.fileno() >= 0:
                self._dirty.add(client)
        if self._held:
            now = time.monotonic()
            for client in [c for c in self._held if c.held_until <= now]:
                self._held.discard(client)
                if client.outbox:
                    self._dirty.add(client)
        self._flush()

    def close(self) -> None:
        """Every client gets :data:`STOPPING` (what it has waiting first, for at most 0.5 s), then
        the sockets close."""
        clients = [key.data for key in self.selector.get_map().values() if key.data is not None]
        for client in clients:
            try:
                client.sock.settimeout(0.5)
                client.sock.sendall(bytes(client.outbox) + STOPPING)
            except OSError:
                pass
            client.sock.close()
        self.channels.clear()
        self.selector.close()
        self.listener.close()

    # ------------------------------------------------------------------ connections
    def _say(self, line: str) -> None:
        print(f"socketcand server: {line}", file=self.log, flush=True)

    def _accept(self) -> None:
        try:
            sock, address = self.listener.accept()
        except BlockingIOError:
            return
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        client = _Client(sock, address)
        self.selector.register(sock, selectors.EVENT_READ, client)
        client.outbox += _GREETING
        self._dirty.add(client)
        self._say(f"client {address[0]}:{address[1]} connected")

    def _drop(self, client: _Client, why: str) -> None:
        if client.sock.fileno() < 0:
            return
        self._say(f"client {client.address[0]}:{client.address[1]} {why}")
        self.selector.unregister(client.sock)
        client.sock.close()
        if client.channel is not None and client in self.channels.get(client.channel, ()):
            self.channels[client.channel].remove(client)
        self._dirty.discard(client)
        self._held.discard(client)

    def _read(self, client: _Client) -> None:
        try:
            data = client.sock.recv(_READ_BYTES)
        except ConnectionResetError:
            self._drop(client, "disconnected (reset)")
            return
        except OSError as exc:
            self._drop(client, f"lost ({exc})")
            return
        if not data:
            self._drop(client, "disconnected")
            return
        inbox = client.inbox
        inbox += data
        start = 0
        now = None
        while True:
            end = inbox.find(b">", start)
            if end < 0:
                break
            command = bytes(inbox[start:end + 1]).strip()
            start = end + 1
            if client.state == "raw" and command.startswith(b"< send "):
                if now is None:
                    now = time.time()
                self._relay(client, command, now)
            else:
                self._command(client, command)
            if client.sock.fileno() < 0:
                return
        del inbox[:start]
        if len(inbox) > MAX_COMMAND_BYTES:
            self._refuse(client, f"{len(inbox)} bytes and no closing angle bracket; expected commands in angle brackets")
            self._held.discard(client)          # it is closed: what it has waiting goes now
            self._flush_one(client)
            self._drop(client, "sent text without '>' (closed)")

    def _refuse(self, client: _Client, why: str) -> None:
        self._say(f"client {client.address[0]}:{client.address[1]}: refused: {why}")
        client.outbox += f"< error {why.replace('<', '?').replace('>', '?')} >".encode("ascii", "replace")
        self._dirty.add(client)

    def _command(self, client: _Client, command: bytes) -> None:
        if not (command.startswith(b"<") and command.endswith(b">")):
            self._refuse(client, f"'{_printable(command)}' is not a command; expected one in angle brackets")
            return
        words = command[1:-1].split()
        if client.state == "hello":
            if len(words) == 2 and words[0] == b"open" and _CHANNEL_NAME.match(words[1]):
                client.channel = words[1]
                client.state = "open"
                client.outbox += _OK
                self._dirty.add(client)
            else:
                self._refuse(client, f"'{_printable(command)}'; expected 'open CHANNEL' (CHANNEL: letters, digits, "
                                     "_ . -)")
        elif client.state == "open":
            if words == [b"rawmode"]:
                client.state = "raw"
                client.outbox += _OK
                self._flush_one(client)          # the "< ok >" alone, before any frame is queued
                client.held_until = time.monotonic() + JOIN_GRACE_S
                self._held.add(client)
                self.channels.setdefault(client.channel, []).append(client)
            else:
                self._refuse(client, f"'{_printable(command)}'; expected 'rawmode'")
        else:
            self._refuse(client, f"'{_printable(command)}'; expected 'send ID DLC B0 .. B7'")

    def _relay(self, sender: _Client, command: bytes, now: float) -> None:
        """``< send ID DLC B.. >`` → ``< frame ID SECS.USECS HEX >`` to every other client."""
        words = command[2:-1].split()          # b"send", ID, DLC, bytes...
        line = self._frame_line(words, now)
        if isinstance(line, str):
            self._refuse(sender, f"'{_printable(command)}': {line}")
            return
        self.frames_relayed += 1
        for client in tuple(self.channels[sender.channel]):
            if client is not sender:
                client.outbox += line
                if len(client.outbox) > MAX_BACKLOG_BYTES:
                    self._drop(client, f"disconnected: more than {MAX_BACKLOG_BYTES} bytes waiting (not reading)")
                else:
                    self._dirty.add(client)

    @staticmethod
    def _frame_line(words: list, now: float) -> bytes | str:
        """The frame line of a ``send`` command's words, or what is wrong with them (str)."""
        if len(words) < 3:
            return "expected 'send ID DLC B0 .. B7'"
        can_id, dlc, data = words[1], words[2], words[3:]
        if not (0 < len(can_id) <= 8 and _HEX_DIGITS.issuperset(can_id)):
            return f"CAN ID {_printable(can_id)} is not hex; expected 1-8 hex digits"
        value = int(can_id, 16)
        extended = len(can_id) > 3
        if value > (0x1FFFFFFF if extended else 0x7FF):
            return (f"CAN ID 0x{value:X} out of range; expected at most 0x{0x1FFFFFFF if extended else 0x7FF:X} "
                    f"with {len(can_id)} digits")
        if not (dlc.isdigit() and int(dlc) <= 8):
            return f"DLC {_printable(dlc)}; expected 0 .. 8"
        if len(data) != int(dlc):
            return f"{len(data)} data bytes for DLC {int(dlc)}; expected as many as the DLC"
        if not all(len(b) <= 2 and _HEX_DIGITS.issuperset(b) for b in data):
            return "a data byte is not 1-2 hex digits"
        hex_data = "".join(f"{int(b, 16):02X}" for b in data)
        ident = f"{value:08X}" if extended else f"{value:03X}"
        return f"< frame {ident} {now:.6f} {hex_data} >".encode("ascii")

    # ------------------------------------------------------------------ writing
    def _flush(self) -> None:
        dirty, self._dirty = self._dirty, set()
        for client in dirty:
            self._flush_one(client)

    def _flush_one(self, client: _Client) -> None:
        if client.sock.fileno() < 0 or client in self._held:
            return
        if client.outbox:
            try:
                sent = client.sock.send(client.outbox)
            except BlockingIOError:
                sent = 0
            except (ConnectionError, OSError) as exc:
                self._drop(client, f"lost ({exc})")
                return
            del client.outbox[:sent]
        wants_write = bool(client.outbox)
        if wants_write != client.writing:
            client.writing = wants_write
            events = selectors.EVENT_READ | (selectors.EVENT_WRITE if wants_write else 0)
            self.selector.modify(client.sock, events, client)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, required=True, help="TCP port on 127.0.0.1")
    parser.add_argument("--rt-priority", type=int, default=None, metavar="N", help="SCHED_FIFO priority N (1 .. 99)")
    args = parser.parse_args(argv)
    if args.rt_priority is not None:
        from jointguard.can_bus import set_realtime_priority
        print(f"socketcand server: {set_realtime_priority(args.rt_priority)}", file=sys.stderr, flush=True)
    try:
        server = SocketcandServer(args.port)
    except (ValueError, OSError) as exc:
        print(f"socketcand server: error: cannot listen on 127.0.0.1:{args.port}: {exc}", file=sys.stderr)
        return 1

    def _stop(*_):
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    print(f"socketcand server: listening on 127.0.0.1:{server.port}", file=sys.stderr, flush=True)
    gc.collect()
    gc.freeze()             # the start-up's objects out of full collections: no relay pauses for them
    try:
        server.serve_forever()
    finally:
        print(f"socketcand server: stopped ({server.frames_relayed} frames relayed)", file=sys.stderr, flush=True)
        server.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
