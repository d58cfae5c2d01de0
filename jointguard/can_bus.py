"""Which CAN bus a process attaches to: python-can configuration only, never a particular interface.

Owns :func:`bus_config` (``--interface I --channel C [--port P]`` or ``--bus-config FILE``,
python-can's own config-file format, resolved by ``can.util.load_config``), :func:`open_bus`,
:func:`bus_arguments` (a configuration back as those options) and the loopback bus server's
client configurations: :func:`socketcand_config` (the default: ``interface = "socketcand"``,
``channel = "jointguard"``, ``host = "127.0.0.1"``, ``port = P``, ``tcp_tune = True``) and
:func:`remote_config` (``interface = "remote"``, ``channel = "ws://127.0.0.1:P/"``, the server
``jointguard bus serve --protocol remote`` runs).  The emulator, the daemon and the tools read
it; it imports nothing of the project, so that ``daemon/`` may use it too.

The same code runs on any python-can interface: ``socketcan`` / ``vcan0`` (or ``can0``) on a
Linux box that has them, ``socketcand`` or ``remote`` on the bus server here, ``virtual``
inside one process.
``udp_multicast`` is refused: its traffic leaves the loopback interface.
"""

from __future__ import annotations

import gc
import logging
import pathlib
import socket

import can

__all__ = ["DEFAULT_PORT", "LOOPBACK", "BUS_CHANNEL", "remote_channel", "remote_config", "socketcand_config",
           "bus_config", "bus_arguments", "check_server", "open_bus", "describe", "SWITCH_INTERVAL_S", "respond_quickly",
           "set_realtime_priority"]

#: The bus server's port (python-can-remote's default, ``can_remote.DEFAULT_PORT``, kept for both protocols).
DEFAULT_PORT = 54701
#: The channel (socketcand: the bus's name) the bus server's clients open.
BUS_CHANNEL = "jointguard"
#: The only address the bus server binds to.
LOOPBACK = "127.0.0.1"
_REFUSED = {"udp_multicast": "its traffic leaves the loopback interface"}
# python-can's socketcand client warns on every read that ends inside a frame line — normal on a
# TCP stream, the rest comes with the next read — which under load is most reads: a log line
# (and its cost) per read in the emulator and the daemon.  Its errors still show.
logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)


def remote_channel(port: int = DEFAULT_PORT, host: str = LOOPBACK) -> str:
    """The ``remote`` interface's channel for the bus server on ``host:port``."""
    if not (isinstance(port, int) and 1 <= port <= 65535):
        raise ValueError(f"port {port!r}; expected an integer 1 .. 65535")
    return f"ws://{host}:{port}/"


def remote_config(port: int = DEFAULT_PORT) -> dict:
    """python-can configuration of the python-can-remote bus server on the loopback port ``port``."""
    return {"interface": "remote", "channel": remote_channel(port)}


def socketcand_config(port: int = DEFAULT_PORT, channel: str = BUS_CHANNEL) -> dict:
    """python-can configuration of the socketcand bus server on the loopback port ``port``
    (``tcp_tune``: TCP_NODELAY, without which a small frame can wait for the previous one's ACK)."""
    if not (isinstance(port, int) and 1 <= port <= 65535):
        raise ValueError(f"port {port!r}; expected an integer 1 .. 65535")
    return {"interface": "socketcand", "channel": channel, "host": LOOPBACK, "port": port, "tcp_tune": True}


def bus_config(interface: str | None = None, channel: str | None = None, config_file=None,
               context: str | None = None, port: int | None = None) -> dict:
    """The python-can configuration (``can.Bus(**config)``) of the command-line choice.

    ``interface`` + ``channel`` (+ ``port`` for ``socketcand``: the bus server's port on
    127.0.0.1, default :data:`DEFAULT_PORT`; a socketcand channel defaults to
    :data:`BUS_CHANNEL`), or ``config_file`` (python-can's INI format: a ``[default]`` section,
    or ``context``, with ``interface = ...`` and ``channel = ...``, and ``host``/``port`` for
    socketcand); neither: the bus server on the default port (:func:`socketcand_config`).
    Raises ValueError (one line) for both given, a missing file, an unknown or refused
    interface, a port for another interface.
    """
    if config_file is not None and (interface is not None or channel is not None or port is not None):
        raise ValueError("--bus-config with --interface/--channel/--port; expected one or the other")
    if port is not None and interface not in (None, "socketcand"):
        raise ValueError(f"--port {port} with --interface {interface}; expected --port with socketcand only")
    if config_file is not None:
        path = pathlib.Path(config_file)
        if not path.is_file():
            raise ValueError(f"--bus-config {config_file}: no such file; expected a python-can config file "
                             "([default] interface = ..., channel = ...)")
        config = dict(can.util.load_config(path=str(path), context=context))
        if not config.get("interface"):
            raise ValueError(f"--bus-config {config_file}: no 'interface' in section [{context or 'default'}]")
    elif interface is None and channel is None:
        config = socketcand_config(DEFAULT_PORT if port is None else port)
    elif interface == "socketcand":
        config = socketcand_config(DEFAULT_PORT if port is None else port, channel or BUS_CHANNEL)
    else:
        if interface is None:
            raise ValueError(f"--channel {channel} without --interface; expected both (e.g. --interface "
                             "socketcan --channel vcan0)")
        config = {"interface": interface}
        if channel is not None:
            config["channel"] = channel
    name = config["interface"]
    if name in _REFUSED:
        raise ValueError(f"interface {name!r} refused: {_REFUSED[name]}; expected e.g. remote (jointguard bus "
                         "serve), socketcan or virtual")
    if name not in can.VALID_INTERFACES:
        raise ValueError(f"interface {name!r}; expected one of {', '.join(sorted(can.VALID_INTERFACES))}")
    return config


def describe(config: dict) -> str:
    """``interface=… channel=…`` (``host=… port=…`` if it has them) of a configuration, for log lines."""
    text = f"interface={config.get('interface')} channel={config.get('channel')}"
    if "port" in config:
        text += f" host={config.get('host')} port={config['port']}"
    return text


def bus_arguments(config: dict) -> list:
    """The ``--interface I --channel C [--port P]`` options of ``jointguard emulate`` that give
    ``config`` back through :func:`bus_config` (ValueError for a configuration they cannot say:
    another host, or settings beyond these; use ``--bus-config`` for those)."""
    args = ["--interface", config["interface"]]
    if config.get("channel") is not None:
        args += ["--channel", str(config["channel"])]
    if "port" in config:
        args += ["--port", str(config["port"])]
    if bus_config(config["interface"], config.get("channel"), port=config.get("port")) != config:
        raise ValueError(f"bus configuration {config}; expected one that --interface/--channel/--port give")
    return args


def check_server(config: dict, timeout_s: float = 1.0) -> None:
    """For a ``socketcand`` configuration: ValueError ("nothing listens on HOST:PORT (why)") at once if nothing listens on
    its host and port — python-can's socketcand client would retry its connection for 10 s in a
    busy loop.  Other interfaces (they fail fast by themselves): nothing is checked."""
    if config.get("interface") != "socketcand":
        return
    address = (config.get("host"), int(config.get("port")))
    try:
        socket.create_connection(address, timeout_s).close()
    except OSError as exc:
        raise ValueError(f"nothing listens on {address[0]}:{address[1]} ({exc.strerror or exc})") from None


class _SplitFrameFilter(logging.Filter):
    """python-can's socketcand client warns "Got incomplete message" whenever a frame is split
    between two TCP reads — normal on a busy stream, and it then reads the rest: not a warning."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith("Got incomplete message")


def open_bus(config: dict, **extra) -> can.BusABC:
    """``can.Bus(**config, **extra)``; a bus that cannot be opened raises ValueError naming it."""
    if config.get("interface") == "socketcand":
        socketcand_log = logging.getLogger("can.interfaces.socketcand.socketcand")
        if not any(isinstance(f, _SplitFrameFilter) for f in socketcand_log.filters):
            socketcand_log.addFilter(_SplitFrameFilter())
    try:
        check_server(config)
        return can.Bus(**config, **extra)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        message = " ".join(str(exc).split())
        gc.collect()           # python-can-remote's half-built bus raises in __del__: now, not at a random later point
        hint = " (is 'jointguard bus serve' running?)" if config.get("interface") in ("remote", "socketcand") else ""
        raise ValueError(f"cannot open the CAN bus ({describe(config)}): {message}{hint}") from None


#: The interpreter's thread switch interval of a process on the bus, s (CPython's default: 5 ms).
SWITCH_INTERVAL_S = 0.0005


def respond_quickly() -> None:
    """Shorten the interpreter's thread switch interval to :data:`SWITCH_INTERVAL_S`: a thread
    woken by a frame that python-can's notifier thread queued (the daemon's reaction worker,
    the emulator's loop) could otherwise wait up to CPython's default 5 ms for the interpreter
    while the notifier goes on decoding frames — the tail of a reaction latency, or an update
    late by more than a UR5 SYNC period (4 ms)."""
    import sys
    sys.setswitchinterval(SWITCH_INTERVAL_S)


def set_realtime_priority(priority: int | None) -> str:
    """SCHED_FIFO at ``priority`` (1 .. 99) for this process and the threads it starts from now on
    (Linux: a new thread inherits its creator's policy), what a real-time loop on a shared Linux
    box needs so that other processes' time slices do not make it late; None: nothing.
    Returns a line for the log.  Not permitted (no CAP_SYS_NICE, RLIMIT_RTPRIO): the line says
    so and the process runs on at normal priority.  The kernel's RT throttling
    (``sched_rt_runtime_us``, 95 % by default) keeps a spinning thread from starving the box."""
    import os
    if priority is None:
        return "normal scheduling priority"
    if not (isinstance(priority, int) and 1 <= priority <= 99):
        raise ValueError(f"--rt-priority {priority!r}; expected an integer 1 .. 99 (SCHED_FIFO)")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        return f"SCHED_FIFO {priority} not permitted ({exc}); normal scheduling priority"
    return f"SCHED_FIFO priority {priority}"
