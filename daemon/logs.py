"""The daemon's three logs: the raw bus, the decoded signals (MCAP) and the events (JSON lines).

Owns :class:`RunLogs` (all three, a context manager: ``close()`` — on SIGTERM/SIGINT too —
finishes every file so that it is complete), :class:`EventLog`, :class:`SignalLog` and the
bus log (python-can's ``SizedRotatingLogger``: rotates by size, format by suffix).

- ``bus.blf`` (default), ``bus.asc`` or ``bus.log``: every frame on the bus, rotated at
  ``logs.bus_max_bytes`` (``bus_<timestamp>_#NN.<suffix>`` for the rolled-over files, as
  python-can names them).  BLF compresses 128 KiB blocks in memory and writes a block when it
  is full or at ``stop()``: a SIGKILL loses everything since the last full block (measured by
  ``benchmarks/bench_daemon_logs.py``); ``.asc``/``.log`` are text, written through python's
  file buffer (8 KiB), so a SIGKILL loses at most that.  Open them with ``can.LogReader``,
  ``can_logger``'s readers or ``cantools decode`` (``.log``).
- ``signals.mcap``: JSON-schema channels (Foxglove and PlotJuggler open them): ``/joints``
  one message per SYNC telemetry set (per joint position, velocity, current, residual,
  thresholds, sensor flags; the statusword, masks, reaction) and ``/events``.
- ``events.jsonl``: one JSON object a line (``time`` Unix s, ``kind``, ...): configuration,
  state changes, collisions, faults; flushed at every line.

The bus log and the signals are written by one background thread (:class:`BackgroundWriter`):
python-can's notifier thread, which also delivers the collision event to the daemon, only
queues them, so it never waits for a file or for a BLF block's or an MCAP chunk's compression
(those took milliseconds, the tail of the reaction latency).  ``close()`` writes what is queued
first; a SIGKILL also loses what was queued (a few ms of frames).  ``events.jsonl`` is written
at once (rare, and flushed line by line).

It must not decode a frame (``daemon.telemetry`` does).
"""

from __future__ import annotations

import json
import logging
import pathlib
import queue
import threading
import time

import can

__all__ = ["RunLogs", "EventLog", "SignalLog", "BackgroundWriter", "JOINTS_SCHEMA", "EVENT_SCHEMA"]

log = logging.getLogger("jointguard.daemon")

_NUMBERS = {"type": "array", "items": {"type": "number"}}
#: JSON schema of the ``/joints`` channel.
JOINTS_SCHEMA = {
    "type": "object", "title": "jointguard.Joints",
    "properties": {"time": {"type": "number"}, "sync": {"type": "integer"},
                   "position_rad": _NUMBERS, "position_counts": _NUMBERS, "velocity_rad_s": _NUMBERS,
                   "current_a": _NUMBERS, "residual_nm": _NUMBERS, "contact_threshold_nm": _NUMBERS,
                   "collision_threshold_nm": _NUMBERS, "sensor_flags": _NUMBERS,
                   "statusword": {"type": "integer"}, "contact_mask": {"type": "integer"},
                   "collision_mask": {"type": "integer"}, "reaction": {"type": "string"},
                   "reaction_level": {"type": "string"}}}
#: JSON schema of the ``/events`` channel (and of an events.jsonl line).
EVENT_SCHEMA = {"type": "object", "title": "jointguard.Event",
                "properties": {"time": {"type": "number"}, "kind": {"type": "string"}}}


class BackgroundWriter:
    """One thread that runs the writes handed to :meth:`put`, in order (module docstring).
    :meth:`close` runs what is queued, then stops the thread."""

    def __init__(self):
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="jointguard-logs", daemon=True)
        self._thread.start()

    def put(self, write, *args) -> None:
        if not self._closed:
            self._queue.put((write, args))

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            write, args = item
            try:
                write(*args)
            except Exception as exc:                # a full disk must not stop the daemon: logged
                log.error("log write failed: %s", exc)

    def close(self, timeout_s: float = 10.0) -> None:
        if self._closed:
            return
        self._closed = True
        self._queue.put(None)
        self._thread.join(timeout_s)


class _QueuedListener(can.Listener):
    """A ``can.Listener`` whose frames are written by the background thread."""

    def __init__(self, writer: can.Listener, background: BackgroundWriter):
        self.writer, self.background = writer, background

    def on_message_received(self, msg: can.Message) -> None:
        self.background.put(self.writer.on_message_received, msg)

    def stop(self) -> None:
        self.writer.stop()


class EventLog:
    """``events.jsonl``: ``write(kind, **fields)``; every line flushed at once."""

    def __init__(self, path):
        self.path = pathlib.Path(path)
        self._file = open(self.path, "a", encoding="utf-8")
        self._lock = threading.Lock()
        self.listeners = []

    def write(self, kind: str, **fields) -> dict:
        record = {"time": time.time(), "kind": kind, **fields}
        line = json.dumps(record, default=str)
        with self._lock:
            if not self._file.closed:
                self._file.write(line + "\n")
                self._file.flush()
        for listener in self.listeners:
            listener(record)
        return record

    def close(self) -> None:
        with self._lock:
            self._file.close()


class SignalLog:
    """``signals.mcap`` (module docstring).  Thread-safe; ``close()`` writes the summary.  With a
    ``background`` writer, :meth:`write` only queues the message."""

    def __init__(self, path, background: BackgroundWriter | None = None):
        self.background = background
        from mcap.writer import Writer
        self.path = pathlib.Path(path)
        self._stream = open(self.path, "wb")
        self._writer = Writer(self._stream)
        self._writer.start(profile="", library="jointguard-daemon")
        self._lock = threading.Lock()
        self._closed = False
        self._sequence = 0
        self._channels = {}
        for topic, schema in (("/joints", JOINTS_SCHEMA), ("/events", EVENT_SCHEMA)):
            schema_id = self._writer.register_schema(name=schema["title"], encoding="jsonschema",
                                                     data=json.dumps(schema).encode())
            self._channels[topic] = self._writer.register_channel(topic=topic, message_encoding="json",
                                                                  schema_id=schema_id)

    def write(self, topic: str, record: dict, time_s: float | None = None) -> None:
        stamp = int((time.time() if time_s is None else time_s) * 1e9)
        if self.background is not None:
            self.background.put(self._write, topic, record, stamp)
        else:
            self._write(topic, record, stamp)

    def _write(self, topic: str, record: dict, stamp: int) -> None:
        data = json.dumps(record, default=str).encode()
        with self._lock:
            if self._closed:
                return
            self._sequence += 1
            self._writer.add_message(channel_id=self._channels[topic], log_time=stamp, publish_time=stamp, data=data,
                                     sequence=self._sequence)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.finish()
            self._stream.close()


class RunLogs:
    """The three logs of a run in ``directory`` (module docstring).

    ``bus_listener`` is the ``can.Listener`` to add to the network's notifier (it is re-added
    after a reconnection); ``events`` the :class:`EventLog`; ``signals`` the
    :class:`SignalLog` or None (``mcap = false``)."""

    def __init__(self, directory, bus_format: str = "blf", bus_max_bytes: int = 64 * 1024 * 1024,
                 mcap: bool = True):
        self.directory = pathlib.Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.bus_path = self.directory / f"bus.{bus_format}"
        self.background = BackgroundWriter()
        self.bus_listener = _QueuedListener(
            can.SizedRotatingLogger(base_filename=str(self.bus_path), max_bytes=bus_max_bytes), self.background)
        self.events = EventLog(self.directory / "events.jsonl")
        self.signals = SignalLog(self.directory / "signals.mcap", self.background) if mcap else None
        self.events.listeners.append(self._event_to_mcap)
        self._closed = False

    def _event_to_mcap(self, record: dict) -> None:
        if self.signals is not None:
            self.signals.write("/events", record, record["time"])

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.background.close()                     # what is queued is written first
        self.bus_listener.stop()
        if self.signals is not None:
            self.signals.close()
        self.events.close()

    def __enter__(self) -> "RunLogs":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
