"""A CAN bus shared by processes on 127.0.0.1: a bus server child process, started and stopped by PID.

Owns :class:`BusServer` (``jointguard bus serve`` and the multi-process tests) and
:data:`PROTOCOLS`.  The server listens on 127.0.0.1 only, never 0.0.0.0; its clients attach
with a python-can configuration, as they would to ``vcan0``:

- ``socketcand`` (the default): ``python -m jointguard.host_tools.socketcand_server --port P``,
  our single-threaded relay in socketcand's ASCII protocol; clients use python-can's built-in
  ``socketcand`` interface (``interface = "socketcand"``, ``channel = "jointguard"``, ``host =
  "127.0.0.1"``, ``port = P``, ``tcp_tune = True``: ``jointguard.can_bus.socketcand_config``).
  Ordered, lossless, no echo to the sender (``host_tools.socketcand_server``).  About 2-3 times
  the frame rate of ``remote`` (README, ``benchmarks/bench_bus_server.py``).
- ``remote``: python-can-remote's server, ``python -m can_remote -i virtual -c jointguard -H
  127.0.0.1 -p P``; clients ``interface = "remote"``, ``channel = "ws://127.0.0.1:P/"``
  (``jointguard.can_bus.remote_config``).  Behind it every client has its own ``virtual`` bus
  on one channel: frames in the order the server receives them, to every other client,
  through unbounded queues (a client receives its own frames only with
  ``receive_own_messages=True``).  Known defect of python-can-remote 0.3.0: a periodic task's
  ``modify_data`` fails on the server (design notes §8); send changing periodic frames from a
  timer of your own.

Neither interprets frames.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

from jointguard.can_bus import BUS_CHANNEL, DEFAULT_PORT, LOOPBACK, remote_config, socketcand_config

__all__ = ["BusServer", "free_port", "CHANNEL", "PROTOCOLS"]

#: The channel behind the server (one per server; all its clients share it).
CHANNEL = BUS_CHANNEL
#: ``jointguard bus serve --protocol``: the first is the default.
PROTOCOLS = ("socketcand", "remote")


def free_port() -> int:
    """A TCP port free on the loopback interface now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


class BusServer:
    """``with BusServer(port) as server: can.Bus(**server.config)``.

    Parameters
    ----------
    port : TCP port on 127.0.0.1 (0: a free one; default python-can-remote's 54701).
    protocol : one of :data:`PROTOCOLS` (default socketcand).
    rt_priority : socketcand only: the server runs with SCHED_FIFO at this priority (None: normal;
        ``jointguard.can_bus.set_realtime_priority``).
    log_path : file for the server's own log (default: discarded).
    start_timeout_s : how long :meth:`start` waits for the port to accept connections.

    Attributes
    ----------
    pid : the server process's PID while it runs (None otherwise).
    config : the clients' python-can configuration.
    """

    def __init__(self, port: int = DEFAULT_PORT, *, protocol: str = PROTOCOLS[0], log_path=None,
                 start_timeout_s: float = 15.0, rt_priority: int | None = None):
        if not (isinstance(port, int) and 0 <= port <= 65535):
            raise ValueError(f"--port {port!r}; expected an integer 0 .. 65535 (0: any free port)")
        if protocol not in PROTOCOLS:
            raise ValueError(f"--protocol {protocol!r}; expected one of {', '.join(PROTOCOLS)}")
        if rt_priority is not None and protocol != "socketcand":
            raise ValueError(f"--rt-priority with --protocol {protocol}; expected it with socketcand only")
        self.protocol = protocol
        self.rt_priority = rt_priority
        self.port = port or free_port()
        self.log_path = log_path
        self.start_timeout_s = start_timeout_s
        self._process: subprocess.Popen | None = None
        self._log = None

    @property
    def config(self) -> dict:
        return socketcand_config(self.port) if self.protocol == "socketcand" else remote_config(self.port)

    @property
    def pid(self) -> int | None:
        return self._process.pid if self._process is not None else None

    @property
    def command(self) -> list[str]:
        if self.protocol == "socketcand":
            priority = [] if self.rt_priority is None else ["--rt-priority", str(self.rt_priority)]
            return [sys.executable, "-m", "jointguard.host_tools.socketcand_server", "--port", str(self.port), *priority]
        return [sys.executable, "-m", "can_remote", "-i", "virtual", "-c", CHANNEL, "-H", LOOPBACK,
                "-p", str(self.port)]

    def start(self) -> "BusServer":
        """Start the server and wait until its port accepts connections (RuntimeError if it
        exits or does not listen within ``start_timeout_s``)."""
        if self._process is not None:
            raise RuntimeError(f"bus server already running (pid {self.pid})")
        if _listening(self.port):
            raise ValueError(f"port {self.port} on {LOOPBACK} is already in use; expected a free port "
                             "(another bus server? use it, or choose --port)")
        self._log = open(self.log_path, "ab") if self.log_path else subprocess.DEVNULL
        self._process = subprocess.Popen(self.command, stdin=subprocess.DEVNULL, stdout=self._log,
                                         stderr=subprocess.STDOUT)
        deadline = time.monotonic() + self.start_timeout_s
        while not _listening(self.port):
            if self._process.poll() is not None:
                code = self._process.returncode
                self._close()
                raise RuntimeError(f"bus server exited with code {code} before listening on {LOOPBACK}:{self.port}")
            if time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"bus server did not listen on {LOOPBACK}:{self.port} within "
                                   f"{self.start_timeout_s:g} s")
            time.sleep(0.05)
        return self

    @property
    def running(self) -> bool:
        return self._process is not None and self._process.poll() is None

    @property
    def exit_code(self) -> int | None:
        """The server's exit code once it has exited by itself (None while it runs)."""
        return self._process.poll() if self._process is not None else None

    def stop(self, timeout_s: float = 5.0) -> None:
        """SIGTERM to the server's PID, SIGKILL after ``timeout_s``; reaped."""
        process = self._process
        if process is None:
            return
        if process.poll() is None:
            os.kill(process.pid, signal.SIGTERM)
            try:
                process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                os.kill(process.pid, signal.SIGKILL)
                process.wait()
        self._close()

    def _close(self) -> None:
        if self._log not in (None, subprocess.DEVNULL):
            self._log.close()
        self._log = None
        self._process = None

    def __enter__(self) -> "BusServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def _listening(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex((LOOPBACK, port)) == 0
