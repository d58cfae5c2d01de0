"""Which CAN bus a process attaches to: python-can configuration only, never a particular interface.

Owns :func:`bus_config` (``--interface I --channel C`` or ``--bus-config FILE``, python-can's own
config-file format, resolved by ``can.util.load_config``), :func:`open_bus` and the loopback
bus server's client configuration (:func:`remote_config`: ``interface = "remote"``, ``channel =
"ws://127.0.0.1:P/"``, what ``jointguard bus serve`` serves).  The emulator, the daemon and the
tools read it; it imports nothing of the project, so that ``daemon/`` may use it too.

The same code runs on any python-can interface: ``socketcan`` / ``vcan0`` (or ``can0``) on a
Linux box that has them, ``remote`` on the bus server here, ``virtual`` inside one process.
``udp_multicast`` is refused: its traffic leaves the loopback interface.
"""

from __future__ import annotations

import gc
import pathlib

import can

__all__ = ["DEFAULT_PORT", "LOOPBACK", "remote_channel", "remote_config", "bus_config", "open_bus", "describe",
           "SWITCH_INTERVAL_S", "respond_quickly"]

#: python-can-remote's default port (``can_remote.DEFAULT_PORT``); ``jointguard bus serve`` uses it.
DEFAULT_PORT = 54701
#: The only address the bus server binds to.
LOOPBACK = "127.0.0.1"
_REFUSED = {"udp_multicast": "its traffic leaves the loopback interface"}


def remote_channel(port: int = DEFAULT_PORT, host: str = LOOPBACK) -> str:
    """The ``remote`` interface's channel for the bus server on ``host:port``."""
    if not (isinstance(port, int) and 1 <= port <= 65535):
        raise ValueError(f"port {port!r}; expected an integer 1 .. 65535")
    return f"ws://{host}:{port}/"


def remote_config(port: int = DEFAULT_PORT) -> dict:
    """python-can configuration of the bus server on the loopback port ``port``."""
    return {"interface": "remote", "channel": remote_channel(port)}


def bus_config(interface: str | None = None, channel: str | None = None, config_file=None,
               context: str | None = None) -> dict:
    """The python-can configuration (``can.Bus(**config)``) of the command-line choice.

    ``interface`` + ``channel``, or ``config_file`` (python-can's INI format: a ``[default]``
    section, or ``context``, with ``interface = ...`` and ``channel = ...``); neither: the bus
    server on the default port (:func:`remote_config`).  Raises ValueError (one line) for both
    given, a missing file, an unknown or refused interface.
    """
    if config_file is not None and (interface is not None or channel is not None):
        raise ValueError("--bus-config with --interface/--channel; expected one or the other")
    if config_file is not None:
        path = pathlib.Path(config_file)
        if not path.is_file():
            raise ValueError(f"--bus-config {config_file}: no such file; expected a python-can config file "
                             "([default] interface = ..., channel = ...)")
        config = dict(can.util.load_config(path=str(path), context=context))
        if not config.get("interface"):
            raise ValueError(f"--bus-config {config_file}: no 'interface' in section [{context or 'default'}]")
    elif interface is None and channel is None:
        config = remote_config()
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
    """``interface=… channel=…`` of a configuration, for log lines."""
    return f"interface={config.get('interface')} channel={config.get('channel')}"


def open_bus(config: dict, **extra) -> can.BusABC:
    """``can.Bus(**config, **extra)``; a bus that cannot be opened raises ValueError naming it."""
    try:
        return can.Bus(**config, **extra)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        message = " ".join(str(exc).split())
        gc.collect()           # python-can-remote's half-built bus raises in __del__: now, not at a random later point
        hint = " (is 'jointguard bus serve' running?)" if config.get("interface") == "remote" else ""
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
