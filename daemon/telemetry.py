"""Decoding of the node's TPDOs into joint states and collision events, generic over the mapping read from the node.

Owns :class:`Telemetry`: after bring-up it takes the TPDO mappings ``canopen`` read from the
node (``node.tpdo``) and builds, once, a decoding table per COB-ID (byte offset, size, sign,
EDS factor, object name, joint).  Objects are recognized by their EDS names (``position``,
``velocity``, ``current``, ``residual``, ``sensor_flags`` per joint; ``statusword``,
``contact_mask``, ``collision_mask``, ``reaction``, ``reaction_level``; the event record's
``event_mask``, ``event_level``, ``event_joint``, ``event_timestamp``), so no layout is
written here.  A SYNC telemetry set is complete when the last synchronous TPDO of the mapping
arrives: ``on_sample(JointSample)`` is called then; a collision event TPDO calls
``on_event(CollisionEvent)`` at once.  Both run in the notifier thread: keep them short.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

from jointguard.protocol.registers import REACTION_LEVELS, REACTION_NAMES

__all__ = ["Telemetry", "JointSample", "CollisionEvent"]

_SIGNED = {0x0002, 0x0003, 0x0004}
_PER_JOINT = ("position", "velocity", "current", "residual", "sensor_flags")
_GLOBAL = ("statusword", "contact_mask", "collision_mask", "reaction", "reaction_level")
_EVENT = ("event_mask", "event_level", "event_joint", "event_timestamp")


@dataclass
class JointSample:
    """One SYNC telemetry set: physical values (EDS factors applied; positions and velocities
    in counts and counts/s as the node sends them, and in rad, rad/s with ``counts_per_rad``)."""

    time: float
    sync: int
    position_counts: list
    velocity_counts_s: list
    current_a: list
    residual_nm: list
    sensor_flags: list
    statusword: int = 0
    contact_mask: int = 0
    collision_mask: int = 0
    reaction: int = 0
    reaction_level: int = 0
    position_rad: list = field(default_factory=list)
    velocity_rad_s: list = field(default_factory=list)

    @property
    def reaction_name(self) -> str:
        return REACTION_NAMES[self.reaction] if self.reaction < len(REACTION_NAMES) else str(self.reaction)

    @property
    def reaction_level_name(self) -> str:
        return REACTION_LEVELS[self.reaction_level] if self.reaction_level < len(REACTION_LEVELS) else str(self.reaction_level)


@dataclass(frozen=True)
class CollisionEvent:
    """The event TPDO: ``mask`` (bit j = joint j), ``level`` (1 contact, 2 collision), the
    joint of the largest |residual| (0-based), the FPGA timestamp (clock cycles) and the
    frame's receive time (s, the bus's clock) and monotonic receive time."""

    mask: int
    level: int
    joint: int
    fpga_timestamp: int
    frame_time: float
    received_monotonic: float

    @property
    def level_name(self) -> str:
        return REACTION_LEVELS[self.level] if self.level < len(REACTION_LEVELS) else str(self.level)

    def joints(self) -> list:
        return [j for j in range(16) if self.mask >> j & 1]


class Telemetry:
    """Decoder of the node's TPDOs (module docstring)."""

    def __init__(self, n_joints: int, counts_per_rad, on_sample=None, on_event=None):
        self.n = n_joints
        self.counts_per_rad = list(counts_per_rad)
        self.on_sample, self.on_event = on_sample, on_event
        self.tables: dict = {}
        self.event_cob_id: int | None = None
        self.last_cob_id: int | None = None
        self.sample_count = 0
        self.latest: JointSample | None = None
        self._partial: dict = {}
        self._lock = threading.Lock()

    def configure(self, tpdo_maps) -> list:
        """Decoding tables from ``canopen`` PDO maps (``node.tpdo.map.values()``); returns the
        COB-IDs to subscribe to."""
        self.tables.clear()
        cob_ids = []
        for pdo in tpdo_maps:
            if not pdo.enabled or not pdo.map:
                continue
            rows = []
            for var in pdo.map:
                od = var.od
                parent = var.name.split(".")[0]
                if parent not in _PER_JOINT:             # a VAR, or a member of the event RECORD
                    parent = var.name.split(".")[-1]
                joint = od.subindex - 1 if parent in _PER_JOINT else None
                if parent not in _PER_JOINT + _GLOBAL + _EVENT:
                    continue
                rows.append((var.offset // 8, var.length // 8, od.data_type in _SIGNED, od.factor or 1, parent, joint))
            if not rows:
                continue
            cob = pdo.cob_id & 0x7FF
            self.tables[cob] = rows
            cob_ids.append(cob)
            if rows[0][4] in _EVENT:
                self.event_cob_id = cob
            elif pdo.trans_type is not None and pdo.trans_type <= 240:
                self.last_cob_id = cob
        return cob_ids

    def on_frame(self, can_id: int, data, timestamp: float) -> None:
        """A TPDO frame (``canopen.Network.subscribe`` callback)."""
        rows = self.tables.get(can_id)
        if rows is None:
            return
        data = bytes(data)
        values = {}
        for offset, size, signed, factor, name, joint in rows:
            if offset + size > len(data):
                return
            raw = int.from_bytes(data[offset:offset + size], "little", signed=signed)
            values[(name, joint)] = raw * factor if name in ("velocity", "current", "residual") else raw
        if can_id == self.event_cob_id:
            event = CollisionEvent(int(values[("event_mask", None)]), int(values[("event_level", None)]),
                                   int(values[("event_joint", None)]), int(values[("event_timestamp", None)]),
                                   timestamp, time.monotonic())
            if self.on_event:
                self.on_event(event)
            return
        with self._lock:
            self._partial.update(values)
            if can_id != self.last_cob_id:
                return
            got, self._partial = self._partial, {}
            self.sample_count += 1
        n = self.n

        def per_joint(name, default=0):
            return [got.get((name, j), default) for j in range(n)]

        position = per_joint("position")
        velocity = per_joint("velocity")
        sample = JointSample(
            time=timestamp, sync=self.sample_count, position_counts=position, velocity_counts_s=velocity,
            current_a=per_joint("current"), residual_nm=per_joint("residual"), sensor_flags=per_joint("sensor_flags"),
            statusword=int(got.get(("statusword", None), 0)), contact_mask=int(got.get(("contact_mask", None), 0)),
            collision_mask=int(got.get(("collision_mask", None), 0)), reaction=int(got.get(("reaction", None), 0)),
            reaction_level=int(got.get(("reaction_level", None), 0)),
            position_rad=[p / c for p, c in zip(position, self.counts_per_rad)],
            velocity_rad_s=[v / c for v, c in zip(velocity, self.counts_per_rad)])
        self.latest = sample
        if self.on_sample:
            self.on_sample(sample)
