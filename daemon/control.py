"""The daemon's control socket and ``jointguard ctl``: one JSON request and one JSON answer per connection.

Owns :class:`ControlServer` (a Unix stream socket, mode 0600, created with umask 077 so that it
is never more open; a stale socket file is replaced, a live one refused), :func:`request`
(the client) and :class:`NoDaemon`.  Requests: ``{"command": "status"}``, ``"move"``
(``target_rad`` or ``waypoints``: a file path), ``"stop"``, ``"reset"``, ``"reaction"``
(``level``, ``fpga``, ``daemon``).  Answers: ``{"ok": true, ...}`` or ``{"ok": false,
"error": "..."}``.  It must not touch the bus (the daemon does).
"""

from __future__ import annotations

import json
import os
import pathlib
import socket
import stat
import threading

__all__ = ["ControlServer", "request", "NoDaemon", "COMMANDS"]

COMMANDS = ("status", "move", "stop", "reset", "reaction")
_MAX_REQUEST = 1 << 16


class NoDaemon(RuntimeError):
    """No daemon answers on the socket (one line)."""


class ControlServer:
    """Serves ``daemon`` (a :class:`~jointguard.daemon.service.JointGuardDaemon`) on ``path``."""

    def __init__(self, path, daemon):
        self.path = pathlib.Path(path)
        self.daemon = daemon
        self._stop = threading.Event()
        self._socket: socket.socket | None = None
        self._thread = threading.Thread(target=self._serve, name="jointguard-control", daemon=True)

    def start(self) -> "ControlServer":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() or self.path.is_symlink():
            if not stat.S_ISSOCK(os.lstat(self.path).st_mode):
                raise RuntimeError(f"control socket {self.path} exists and is not a socket")
            try:
                request(self.path, {"command": "status"}, timeout_s=0.5)
            except NoDaemon:
                self.path.unlink()                 # stale: a daemon that was killed
            else:
                raise RuntimeError(f"control socket {self.path}: another daemon answers there")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o177)
        try:
            sock.bind(str(self.path))
        finally:
            os.umask(old)
        os.chmod(self.path, 0o600)
        sock.listen(8)
        sock.settimeout(0.2)
        self._socket = sock
        self._thread.start()
        return self

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._socket.accept()
            except (socket.timeout, OSError):
                continue
            threading.Thread(target=self._handle, args=(conn,), daemon=True).start()

    def _handle(self, conn: socket.socket) -> None:
        with conn:
            conn.settimeout(5.0)
            try:
                data = b""
                while not data.endswith(b"\n") and len(data) < _MAX_REQUEST:
                    chunk = conn.recv(4096)
                    if not chunk:
                        break
                    data += chunk
                answer = self._answer(json.loads(data.decode() or "{}"))
            except (ValueError, OSError) as exc:
                answer = {"ok": False, "error": f"bad request: {exc}"}
            try:
                conn.sendall((json.dumps(answer, default=str) + "\n").encode())
            except OSError:
                pass

    def _answer(self, req: dict) -> dict:
        d = self.daemon
        command = req.get("command")
        try:
            if command == "status":
                return {"ok": True, **d.status()}
            if command == "move":
                return {"ok": True, **d.move(req.get("target_rad"), req.get("waypoints"))}
            if command == "stop":
                return {"ok": True, **d.stop_motion()}
            if command == "reset":
                return {"ok": True, **d.reset()}
            if command == "reaction":
                return {"ok": True, **d.set_reaction(req.get("level"), req.get("fpga"), req.get("daemon"))}
        except Exception as exc:                   # refused or failed: the client prints it
            return {"ok": False, "error": " ".join(str(exc).split())}
        return {"ok": False, "error": f"command {command!r}; expected one of {', '.join(COMMANDS)}"}

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(1.0)
        if self._socket is not None:
            self._socket.close()
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass


def request(path, req: dict, timeout_s: float = 10.0) -> dict:
    """Send one request to the daemon on ``path``; its answer.  :class:`NoDaemon` if none."""
    path = pathlib.Path(path)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout_s)
    try:
        try:
            sock.connect(str(path))
        except FileNotFoundError:
            raise NoDaemon(f"no daemon running: control socket {path} does not exist") from None
        except (ConnectionRefusedError, socket.timeout):
            raise NoDaemon(f"no daemon running: nothing answers on control socket {path}") from None
        except PermissionError:
            raise NoDaemon(f"control socket {path}: permission denied (it belongs to another user)") from None
        sock.sendall((json.dumps(req) + "\n").encode())
        data = b""
        while not data.endswith(b"\n"):
            chunk = sock.recv(65536)
            if not chunk:
                break
            data += chunk
    finally:
        sock.close()
    if not data:
        raise NoDaemon(f"the daemon on {path} closed the connection without an answer")
    return json.loads(data.decode())
