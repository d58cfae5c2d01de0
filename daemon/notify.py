"""systemd's notify protocol: one datagram per message to ``$NOTIFY_SOCKET``.

Owns :class:`Notifier` (``READY=1``, ``WATCHDOG=1``, ``STOPPING=1``, ``STATUS=...``) and
:func:`watchdog_interval_s` (half of ``$WATCHDOG_USEC``, when ``$WATCHDOG_PID`` is unset or ours).
Without ``$NOTIFY_SOCKET`` every call does nothing (the daemon runs outside systemd too).  An
address starting with ``@`` is Linux's abstract namespace.  The ``sdnotify`` package on PyPI is
from 2017; this is the few lines the protocol needs.
"""

from __future__ import annotations

import os
import socket

__all__ = ["Notifier", "watchdog_interval_s"]


def watchdog_interval_s(environ=None) -> float | None:
    """How often to send ``WATCHDOG=1``: half of ``WATCHDOG_USEC`` (None: no watchdog)."""
    environ = os.environ if environ is None else environ
    usec = environ.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = environ.get("WATCHDOG_PID")
    if pid and pid.isdigit() and int(pid) != os.getpid():
        return None
    try:
        value = int(usec)
    except ValueError:
        return None
    return value / 2e6 if value > 0 else None


class Notifier:
    """Sender of notify datagrams (module docstring)."""

    def __init__(self, address: str | None = None):
        address = os.environ.get("NOTIFY_SOCKET") if address is None else address
        self.address = None
        self.sent: list = []
        if address:
            self.address = "\0" + address[1:] if address.startswith("@") else address
            self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def send(self, *fields: str) -> bool:
        """One datagram of ``fields`` (newline-separated); False if it could not be sent."""
        if self.address is None:
            return False
        message = "\n".join(fields)
        try:
            # never block the daemon on its supervisor: a full queue drops the datagram
            self._socket.sendto(message.encode(), socket.MSG_DONTWAIT, self.address)
        except OSError:                  # BlockingIOError (queue full), no listener, ...
            return False
        self.sent.append(message)
        return True

    def ready(self, status: str = "") -> bool:
        return self.send("READY=1", *([f"STATUS={status}"] if status else []))

    def watchdog(self) -> bool:
        return self.send("WATCHDOG=1")

    def stopping(self, status: str = "") -> bool:
        return self.send("STOPPING=1", *([f"STATUS={status}"] if status else []))

    def status(self, text: str) -> bool:
        return self.send(f"STATUS={' '.join(text.split())}")

    def close(self) -> None:
        if self.address is not None:
            self._socket.close()
