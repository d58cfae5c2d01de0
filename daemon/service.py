"""The daemon: the node brought up, watched, moved and logged; its reactions; its supervision.

Owns :class:`JointGuardDaemon` (``jointguard daemon --config FILE.toml``) and :data:`STATES`.
It composes ``daemon.master`` (bring-up, heartbeats, SYNC), ``daemon.telemetry`` (TPDOs),
``daemon.logs``, ``daemon.motion``, ``daemon.notify`` and ``daemon.control`` (the socket).
It talks to the node only through the bus (``canopen``) and the EDS.

Reactions (per level, ``[reactions]`` of the config)
----------------------------------------------------
The FPGA performs its reaction (``stop``, ``zero-g``, ``reflex``, ``cut-torque``) at once, in
hardware; the event TPDO reaches the daemon, which stops streaming motion and then runs its
own part, in a worker thread (the notifier thread queues the event and, if the worker was idle,
yields to it until its first reaction frame is out, at most 5 ms):

- ``none``: the event is reported (event log, MCAP, status), nothing is sent.
- ``hold``: the FPGA's reaction stays; moves are refused until ``ctl reset``.
- ``backoff``: ``reaction_reset`` (the FPGA leaves its reaction and holds the measured
  position), then one segment to the point ``backoff_rad`` back along the path the arm came
  (the daemon records the measured path of every move); then hold until ``ctl reset``.
- ``admittance``: ``reaction_reset``, mode 8 (CSP), then every SYNC a setpoint
  q_d ← q_d + T·K_A·r̂ (rate limited to ``admittance_speed_limit_rad_s``) until ``ctl reset``.

Reaction latency: from the event frame's timestamp to the daemon's first reaction frame (both
on the bus's clock, the bus log has both) — kept in ``latencies_s``.

Lockstep (``[telemetry] lockstep = true``, for an emulator run with ``--lockstep``): SYNCs
follow the node, not the wall clock (``daemon.lockstep``): every wait for simulated time (a
segment's duration, the FPGA leaving its reaction) counts SYNC periods, and what the daemon
sends in reply to period k acts in period k + 1; the node's heartbeat timeout counts simulated
time.  A move given at start (``start(waypoints)``) begins before the first SYNC.

Supervision: a node heartbeat older than ``heartbeat.node_timeout_ms`` → state ``fault``
(a line on stderr, an event, ``STATUS=``); a failed send or a dead notifier (bus server gone) →
``disconnected``, reconnection every second, then the bring-up again (which resynchronizes
with a running node: nothing that moves the arm is sent).  ``ctl reset`` leaves ``fault``.
"""

from __future__ import annotations

import collections
import logging
import math
import queue
import statistics
import sys
import threading
import time

import can
import canopen

from jointguard.can_bus import check_server, describe
from jointguard.protocol.messages import MODE_CSP, MODE_SEGMENTS, Cia402Command, Cia402State, EmcyCode
from jointguard.protocol.registers import REACTION_NAMES, REFUSE_INHIBITED, refusal_name

from .config import DaemonConfig
from .logs import RunLogs
from .lockstep import REALTIME_GATE, LockstepGate
from .master import (BringUpError, CyclicProducer, HeartbeatConsumer, bring_up, enable_operation, object_by_name,
                     read_by_name, serialize_sdo, state_of_statusword, write_by_name)
from .motion import MotionError, Segment, backoff_target, plan_move, read_waypoints
from .notify import Notifier, watchdog_interval_s
from .telemetry import CollisionEvent, JointSample, Telemetry

__all__ = ["JointGuardDaemon", "STATES", "DaemonError"]

log = logging.getLogger("jointguard.daemon")

#: The daemon's states.
STATES = ("starting", "ready", "moving", "reacting", "holding", "admittance", "fault", "disconnected", "stopping")
_PATH_POINTS = 20_000
#: How many times a back-off segment is offered when the node refuses it as "reaction active".
BACKOFF_ATTEMPTS = 5
_HANDOFF_S = 0.005                  # the longest the notifier thread yields to the reaction worker (_on_event)
_LOCKSTEP_SDO_TIMEOUT_S = 3.0       # lockstep: how long an SDO answer may take (the node runs its period first)


def _summary(values_s) -> dict:
    values = sorted(values_s)
    if not values:
        return {"count": 0}
    p99 = values[min(len(values) - 1, math.ceil(0.99 * len(values)) - 1)]
    return {"count": len(values), "median_ms": statistics.median(values) * 1e3, "p99_ms": p99 * 1e3,
            "max_ms": values[-1] * 1e3}


class DaemonError(RuntimeError):
    """A request the daemon refuses now (one line)."""


def _check_accepted(segment: "Segment", status: int) -> None:
    """DaemonError naming the segment and the node's reason, unless ``segment_status`` is 0."""
    if status:
        raise DaemonError(f"the node refused the segment to {list(segment.targets_counts)} counts in "
                          f"{segment.duration_updates} updates (segment_status {status}: {refusal_name(status)})")


class _LoggedNetwork(canopen.Network):
    """A ``canopen.Network`` whose sent frames also go to the bus log (python-can interfaces
    do not receive their own frames by default) and mark the first reaction frame."""

    def __init__(self, owner: "JointGuardDaemon"):
        super().__init__()
        self.owner = owner

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        super().send_message(can_id, data, remote)
        now = time.time()
        self.owner._sent(can.Message(timestamp=now, arbitration_id=can_id, data=bytes(data), is_extended_id=can_id > 0x7FF,
                                     is_remote_frame=remote, is_rx=False))


class _LockedListener(can.Listener):
    """Frames from the notifier thread and from the senders into one writer, serialized."""

    def __init__(self, writer: can.Listener):
        self.writer = writer
        self.lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        with self.lock:
            self.writer.on_message_received(msg)

    def stop(self) -> None:
        """Nothing: ``can.Notifier.stop()`` (``network.disconnect()``, a reconnection) calls it,
        but the writer belongs to :class:`RunLogs`, which closes it once, at the end."""


class JointGuardDaemon:
    """The daemon (module docstring).  ``start()`` brings the node up (raises
    :class:`BringUpError`); ``run()`` supervises until ``request_stop()``; ``close()`` stops
    everything and finishes every log."""

    def __init__(self, config: DaemonConfig, *, notifier: Notifier | None = None, err=sys.stderr):
        self.config = config
        self.err = err
        self.notifier = notifier or Notifier()
        self.state = "starting"
        self.state_detail = ""
        self.last_event: dict | None = None
        self.latencies_s: list = []            # s, event frame's bus timestamp -> first reaction frame sent
        self.internal_latencies_s: list = []   # s, event frame handed to the daemon -> first reaction frame sent
        self.thresholds: dict = {}
        self.bringup = None
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._closed = False
        self._events: queue.Queue = queue.Queue()
        self._worker_lock = threading.Lock()
        self._worker_active = False            # the reaction worker holds the lockstep gate
        self._first_frame_out = threading.Event()     # the worker sent its first reaction frame (or none is due)
        self._pending_event: CollisionEvent | None = None
        self._reaction_thread: threading.Thread | None = None
        self._motion_thread: threading.Thread | None = None
        self._motion_abort = threading.Event()
        self._path = collections.deque(maxlen=_PATH_POINTS)
        self._recording_path = False
        self._admittance_target: list | None = None
        self._reconnect_at = 0.0
        self._reset_at = None                  # (lockstep period, wall time) of the last reaction_reset
        self.logs = RunLogs(config.log_dir, config.bus_log_format, config.bus_log_max_bytes, config.mcap)
        self.events = self.logs.events
        self._bus_log = _LockedListener(self.logs.bus_listener)
        self.network = _LoggedNetwork(self)
        self.network.listeners.insert(0, self._bus_log)     # logged before dispatch: before any reaction to it
        self.node = canopen.RemoteNode(config.node_id, config.od)
        self.network.add_node(self.node)
        serialize_sdo(self.node)
        self.gate = LockstepGate() if config.lockstep else REALTIME_GATE
        self.telemetry = Telemetry(config.n_joints, config.counts_per_rad, self._on_sample, self._on_event)
        self.cyclic = CyclicProducer(self.network, config.master_id, config.sync_period_s,
                                     config.daemon_heartbeat_ms / 1000, gate=self.gate if config.lockstep else None,
                                     barrier=self._barrier)
        clock = (lambda: self.cyclic.sim_time_s) if config.lockstep else time.monotonic
        self.heartbeat = HeartbeatConsumer(self.network, config.node_id, config.node_heartbeat_timeout_ms / 1000,
                                           self._on_heartbeat_lost, self._on_heartbeat_back, clock=clock)
        if config.lockstep:
            # a SYNC period of an emulated node can take long (a slow model): the barrier waits
            self.node.sdo.RESPONSE_TIMEOUT = _LOCKSTEP_SDO_TIMEOUT_S
        self._send_errors_seen = 0
        self._watchdog_s = watchdog_interval_s()
        self._next_watchdog = 0.0
        self.control = None

    # ------------------------------------------------------------------ events and state
    def _event(self, kind: str, **fields) -> dict:
        record = self.events.write(kind, **fields)
        return record

    def _set_state(self, state: str, detail: str = "") -> None:
        with self._lock:
            if state == self.state and detail == self.state_detail:
                return
            previous, self.state, self.state_detail = self.state, state, detail
        self._event("state", state=state, previous=previous, detail=detail)
        self.notifier.status(f"{state}{': ' + detail if detail else ''}")

    def _say(self, line: str) -> None:
        print(f"jointguard daemon: {line}", file=self.err, flush=True)

    def _sent(self, msg: can.Message) -> None:
        self._bus_log.on_message_received(msg)
        event = self._pending_event
        if event is not None and threading.current_thread() is self._reaction_thread:
            self._pending_event = None
            self.latencies_s.append(msg.timestamp - event.frame_time)
            self.internal_latencies_s.append(time.monotonic() - event.received_monotonic)
            self._first_frame_out.set()

    def _barrier(self) -> None:
        """Lockstep: returns when the node has handled every frame sent before (an SDO upload
        of the error register, 0x1001)."""
        self.node.sdo.upload(0x1001, 0)

    # ------------------------------------------------------------------ start
    def start(self, waypoints=None) -> "JointGuardDaemon":
        """Bring the node up, open the control socket; then ``waypoints`` (joint positions,
        rad: a list of waypoints), if given, are moved to as by ``ctl move`` — in lockstep
        before the first SYNC."""
        self.gate.hold()                       # lockstep: no SYNC before the start is complete
        try:
            self._start(waypoints)
        finally:
            self.gate.release()
        return self

    def _start(self, waypoints) -> None:
        c = self.config
        self._event("configuration", file=str(c.path), bus=describe(c.bus), node_id=c.node_id, eds=str(c.eds_path),
                    values={v.key: {"value": v.value, "raw": v.raw, "unit": v.unit,
                                    "object": f"0x{v.index:04X}:{v.subindex}"} for v in c.node_values},
                    reactions={k: vars(r) for k, r in c.reactions.items()}, sync_period_updates=c.sync_period_updates)
        try:
            check_server(c.bus)               # socketcand: python-can's client would retry for 10 s, busy
            self.network.connect(**c.bus)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise BringUpError(f"cannot open the CAN bus ({describe(c.bus)}): {' '.join(str(exc).split())}") from None
        self.cyclic.start()
        self._bring_up()
        from .control import ControlServer
        self.control = ControlServer(c.socket_path, self).start()
        self._reaction_thread = threading.Thread(target=self._reaction_worker, name="jointguard-reaction", daemon=True)
        self._reaction_thread.start()
        self.notifier.ready(f"{self.state}: node {c.node_id} on {describe(c.bus)}")
        self._say(f"ready: node {c.node_id} {'resynchronized' if self.bringup.resynchronized else 'brought up'} "
                  f"on {describe(c.bus)}{', lockstep' if c.lockstep else ''}; control socket {c.socket_path}")
        if waypoints:
            self.move(waypoints=waypoints)

    def _bring_up(self) -> None:
        c = self.config
        result = bring_up(self.network, self.node, c, self.heartbeat,
                          on_write=lambda key, index, sub, raw: None)
        self.bringup = result
        self._event("bring_up", resynchronized=result.resynchronized, nmt_state=result.nmt_state,
                    statusword=result.statusword,
                    written=result.written, unchanged=result.unchanged, sync_period_us=result.sync_period_us)
        if result.sync_period_us:
            self.cyclic.sync_period_s = result.sync_period_us / 1e6
        for cob in self.telemetry.configure(self.node.tpdo.map.values()):
            self.network.subscribe(cob, self.telemetry.on_frame)
        self.network.subscribe(0x80 + c.node_id, self._on_emcy)
        self._read_thresholds()
        if not result.resynchronized:
            self._mark_reset()                 # bring-up wrote reaction_reset
        self.cyclic.sync_enabled = True
        word = result.statusword
        power = state_of_statusword(word)
        if power != Cia402State.OPERATION_ENABLED:
            self._set_state("holding", f"the node is in {power.name.lower()} (statusword 0x{word:04X}; ctl reset)")
        elif word >> 8 & 1:
            reaction = self._read_object("reaction")
            self._set_state("holding", f"the node's {REACTION_NAMES[reaction] if reaction < len(REACTION_NAMES) else reaction} "
                                       "reaction is active (ctl reset)")
        else:
            self._set_state("ready")

    def _od_var(self, name: str, joint: int | None = None):
        return object_by_name(self.config.od, name, joint)

    def _read_object(self, name: str, joint: int | None = None) -> int:
        return read_by_name(self.node, name, joint)

    def _write_object(self, name: str, raw: int, joint: int | None = None, verify: bool = True) -> None:
        write_by_name(self.node, name, raw, joint, verify)

    def _read_thresholds(self) -> None:
        for name in ("contact_threshold_nm", "collision_threshold_nm"):
            values = []
            for j in range(self.config.n_joints):
                var = self._od_var(name, j)
                values.append(self._read_object(name, j) * (var.factor or 1))
            self.thresholds[name] = values

    # ------------------------------------------------------------------ bus callbacks (notifier thread)
    def _on_sample(self, sample: JointSample) -> None:
        if self._recording_path:
            self._path.append(tuple(sample.position_rad))
        if self.logs.signals is not None:
            self.logs.signals.write("/joints", {
                "time": sample.time, "sync": sample.sync, "position_rad": sample.position_rad,
                "position_counts": sample.position_counts, "velocity_rad_s": sample.velocity_rad_s,
                "current_a": sample.current_a, "residual_nm": sample.residual_nm,
                "contact_threshold_nm": self.thresholds.get("contact_threshold_nm", []),
                "collision_threshold_nm": self.thresholds.get("collision_threshold_nm", []),
                "sensor_flags": sample.sensor_flags, "statusword": sample.statusword,
                "contact_mask": sample.contact_mask, "collision_mask": sample.collision_mask,
                "reaction": sample.reaction_name, "reaction_level": sample.reaction_level_name}, sample.time)
        target = self._admittance_target              # once: ctl reset may clear it meanwhile
        if self.state == "admittance" and target is not None:
            self._admittance_step(sample, target)

    def _on_event(self, event: CollisionEvent) -> None:
        with self._worker_lock:
            idle = not self._worker_active
            if idle:                           # lockstep: the idle worker handles it before the next SYNC
                self._worker_active = True     # (a worker that is busy or parked takes it when it gets there)
                self.gate.hold()
                self._first_frame_out.clear()
            self._events.put(event)
        if idle:
            # hand the interpreter to the worker until its first reaction frame is out: otherwise it
            # waits for this thread to decode the rest of the SYNC's frames, up to a switch interval
            # (README: the reaction latency).  Bounded: the frames wait in the socket meanwhile.
            self._first_frame_out.wait(_HANDOFF_S)

    def _on_emcy(self, can_id: int, data, timestamp: float) -> None:
        data = bytes(data)
        if len(data) < 3:
            return
        code = int.from_bytes(data[:2], "little")
        try:
            name = EmcyCode(code).name.lower()
        except ValueError:
            name = f"0x{code:04X}"
        record = self._event("emcy", code=f"0x{code:04X}", name=name, error_register=data[2], vendor=data[3:].hex())
        self.last_event = record
        if code == EmcyCode.HEARTBEAT_LOST:
            self._say(f"FAULT: the node lost the daemon's heartbeat (EMCY 0x{code:04X}); its fault reaction runs")

    def _on_heartbeat_lost(self, silent_s: float) -> None:
        timeout = self.config.node_heartbeat_timeout_ms
        detail = f"node {self.config.node_id} heartbeat lost: none for {silent_s * 1000:.0f} ms (timeout {timeout} ms)"
        self._motion_abort.set()
        self._set_state("fault", detail)
        self.last_event = self._event("fault", reason="node_heartbeat_lost", silent_ms=round(silent_s * 1000),
                                      timeout_ms=timeout)
        self._say(f"FAULT: {detail}")

    def _on_heartbeat_back(self) -> None:
        self._event("node_heartbeat_back", node_id=self.config.node_id)
        self._say(f"node {self.config.node_id} heartbeat back (state stays fault until ctl reset)")

    # ------------------------------------------------------------------ reactions
    def _reaction_worker(self) -> None:
        while not self._stop.is_set():
            try:
                event = self._events.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                self._react(event)
            except Exception as exc:                 # an SDO refusal or timeout: report, hold, keep the worker
                self._say(f"reaction to the {event.level_name} event failed: {exc}")
                self._event("reaction_failed", level=event.level_name, error=str(exc))
                self._set_state("holding", f"the daemon's reaction failed ({' '.join(str(exc).split())}); "
                                           "the FPGA's stays (ctl reset)")
            finally:
                self._first_frame_out.set()
                with self._worker_lock:
                    if self._events.empty():
                        self._worker_active = False
                        self.gate.release()

    def _react(self, event: CollisionEvent) -> None:
        level = event.level_name
        plan = self.config.reactions.get(level)
        busy = self.state in ("holding", "admittance", "reacting")      # already reacting: report only
        acts = plan is not None and plan.daemon != "none" and self.state not in ("fault", "disconnected") and not busy
        if not (acts and plan.daemon in ("backoff", "admittance")):
            self._first_frame_out.set()          # no reaction frame due: the notifier thread goes on
        if acts:
            with self._lock:
                previous = self.state
                self.state = "reacting"          # before the abort: the motion thread must not go back to ready
            self._motion_abort.set()
            if plan.daemon in ("backoff", "admittance"):
                # first the frame (the latency is measured to it), then the bookkeeping
                self._pending_event = event
                self._write_object("reaction_reset", 1, verify=False)
                self._pending_event = None
        record = self._event("collision" if level == "collision" else "contact", level=level, mask=event.mask,
                             joints=event.joints(), joint=event.joint, fpga_timestamp=event.fpga_timestamp,
                             frame_time=event.frame_time, fpga_reaction=plan.fpga if plan else None,
                             daemon_reaction=plan.daemon if plan and acts else "none")
        self.last_event = record
        if not acts:
            return
        self.state_detail = f"{level} on joints {event.joints()}: {plan.fpga} then {plan.daemon}"
        self._event("state", state="reacting", previous=previous, detail=self.state_detail)
        self.notifier.status(f"reacting: {self.state_detail}")
        if plan.daemon == "hold":
            self._set_state("holding", f"{level}: {plan.fpga} (ctl reset to resume)")
            return
        self._wait_reaction_left()
        if plan.daemon == "backoff":
            self._backoff()
            self._set_state("holding", f"{level}: backed off {self.config.backoff_rad:g} rad (ctl reset to resume)")
        elif plan.daemon == "admittance":
            self._start_admittance()

    def _wait_reaction_left(self, timeout_s: float = 1.0) -> None:
        """Until the statusword shows no reaction.  Another joint's flag rising meanwhile makes
        the FPGA enter its reaction again (a contact spreads over joints): reaction_reset is
        repeated every 50 ms, for at most ``timeout_s`` (in lockstep: of simulated time, the
        statusword read once a SYNC period)."""
        if self.gate.active:
            period = self.config.sync_period_s
            every = max(1, math.ceil(0.05 / period))
            for n in range(math.ceil(timeout_s / period) + 1):
                if not self._read_object("statusword") >> 8 & 1:
                    return
                if n and n % every == 0:
                    self._write_object("reaction_reset", 1, verify=False)
                if not self.gate.wait_periods(1, self._stop):
                    raise DaemonError("stopped while waiting for the node to leave its reaction")
            raise DaemonError(f"the node stays in its reaction {timeout_s:g} s (simulated) after reaction_reset")
        start = time.monotonic()
        last_reset = start
        while time.monotonic() - start < timeout_s:
            if not self._read_object("statusword") >> 8 & 1:
                return
            if time.monotonic() - last_reset > 0.05:
                self._write_object("reaction_reset", 1, verify=False)
                last_reset = time.monotonic()
            time.sleep(0.002)
        raise DaemonError(f"the node stays in its reaction {timeout_s:g} s after reaction_reset")

    def _backoff(self) -> None:
        path = list(self._path)
        target = backoff_target(path, self.config.backoff_rad)
        self._recording_path = False
        if target is None:
            self._event("backoff", skipped="no recorded path")
            return
        segment = self._plan_from_here(target)
        self._event("backoff", target_rad=target, duration_updates=segment.duration_updates)
        attempt = 1
        while (status := self._offer_segment(segment)) == REFUSE_INHIBITED and attempt < BACKOFF_ATTEMPTS:
            # the FPGA entered its reaction again between the statusword read and the segment
            # (another joint's flag rose: the arm still leans on what it hit): leave it again, re-plan
            self._event("backoff", retry=attempt, refused=refusal_name(status))
            self._write_object("reaction_reset", 1, verify=False)
            self._mark_reset()
            self._wait_reaction_left()
            segment = self._plan_from_here(target)
            attempt += 1
        _check_accepted(segment, status)
        self._wait_updates(segment.duration_updates, self._stop)

    def _start_admittance(self) -> None:
        sample = self.telemetry.latest
        self._write_object("modes_of_operation", MODE_CSP)
        self._admittance_target = list(sample.position_counts) if sample else [0] * self.config.n_joints
        self._set_state("admittance", "q̇_d = K_A·r̂ in CSP (ctl reset to leave)")

    def _admittance_step(self, sample: JointSample, target: list) -> None:
        c = self.config
        period = c.sync_period_s * c.telemetry_divider
        targets = []
        for j, (q, r) in enumerate(zip(target, sample.residual_nm)):
            speed = max(-c.admittance_speed_limit_rad_s, min(c.admittance_speed_limit_rad_s, c.admittance_gain[j] * r))
            targets.append(q + round(speed * period * c.counts_per_rad[j]))
        if self._admittance_target is None or self.state != "admittance":
            return                                     # left by ctl reset meanwhile: nothing more to send
        self._admittance_target = targets
        try:
            self._send_csp(targets)
        except Exception as exc:               # the bus went away: supervision reconnects
            log.debug("CSP setpoint not sent: %s", exc)

    def _send_csp(self, targets) -> None:
        for pdo in self.node.rpdo.map.values():
            if not pdo.enabled or pdo.trans_type is None or pdo.trans_type > 240:
                continue
            for var in pdo.map:
                var.raw = targets[var.od.subindex - 1]
            pdo.transmit()

    # ------------------------------------------------------------------ motion
    def _position_counts(self) -> list:
        """The joints' positions (counts): the last telemetry, else (before the first SYNC: a
        move given at start in lockstep) read by SDO."""
        sample = self.telemetry.latest
        if sample is not None:
            return list(sample.position_counts)
        if not self.gate.active:
            raise DaemonError("no telemetry from the node yet; expected SYNC TPDOs")
        return [self._read_object("position", j) for j in range(self.config.n_joints)]

    def _plan_from_here(self, target_rad) -> Segment:
        c = self.config
        return plan_move(self._position_counts(), target_rad, c.counts_per_rad, c.velocity_limit_rad_s,
                         c.acceleration_limit_rad_s2, c.update_hz, self._od_var("segment_duration", 0).max)

    def _mark_reset(self) -> None:
        self._reset_at = (self.gate.period, time.monotonic())

    def _after_reset(self) -> None:
        """A segment must reach the node at least one update after ``reaction_reset``: the
        update that leaves the reaction aborts the trajectory (the FPGA holds the measured
        position) and would drop a segment queued before it.  Lockstep: the next SYNC period;
        else two update periods of wall clock."""
        if self._reset_at is None:
            return
        period, wall = self._reset_at
        self._reset_at = None
        if self.gate.active:
            if self.gate.period == period:
                self.gate.wait_periods(1, self._stop)
            return
        wait = wall + 2.0 / self.config.update_hz - time.monotonic()
        if wait > 0:
            time.sleep(wait)

    def _send_segment(self, segment: Segment) -> None:
        _check_accepted(segment, self._offer_segment(segment))

    def _offer_segment(self, segment: Segment) -> int:
        """Send ``segment`` as the node's segment RPDOs; its ``segment_status`` (``REFUSE_*``, 0: accepted)."""
        self._after_reset()
        segment_pdos = [p for p in self.node.rpdo.map.values() if p.enabled and p.trans_type is not None
                        and p.trans_type > 240]
        for pdo in segment_pdos:
            joint = pdo.map[0].od.subindex - 1
            for var in pdo.map:
                name = var.name.split(".")[0]
                var.raw = segment.targets_counts[joint] if name == "segment_target" else segment.duration_updates
            pdo.transmit()
        return self._read_object("segment_status")

    def _wait_updates(self, updates: int, abort: threading.Event) -> bool:
        """Until the node has run ``updates`` updates (counted in telemetry sets); False if aborted."""
        c = self.config
        if self.gate.active:                  # lockstep: SYNC periods, one more for the last TPDO
            return self.gate.wait_periods(math.ceil(updates / c.sync_period_updates) + 1, abort) \
                and not self._stop.is_set()
        per_sample = c.sync_period_updates * c.telemetry_divider
        start = self.telemetry.sample_count
        needed = math.ceil(updates / per_sample) + 1
        while self.telemetry.sample_count - start < needed:
            if abort.wait(0.005) or self._stop.is_set():
                return False
        return True

    def move(self, targets_rad=None, waypoints_file=None, waypoints=None) -> dict:
        """Start a move (one target or a waypoint file); returns the plan.  Refused while
        reacting, holding, in fault or moving."""
        with self._lock:
            if self.state != "ready":
                raise DaemonError(f"move refused: the daemon is {self.state}"
                                  + (f" ({self.state_detail})" if self.state_detail else "") + "; expected ready")
            n = self.config.n_joints
            if waypoints is None:
                waypoints = read_waypoints(waypoints_file, n) if waypoints_file else [list(targets_rad)]
            waypoints = [list(w) for w in waypoints]
            if any(len(w) != n for w in waypoints):
                raise MotionError(f"move target has {len(waypoints[0])} joint positions; expected {n}")
            first = self._plan_from_here(waypoints[0])
            self._motion_abort.clear()
            self._path.clear()
            self._recording_path = True
            self.state = "moving"
            self.gate.hold()                   # lockstep: the first segment goes before the next SYNC
        self._event("move", waypoints_rad=waypoints, first_duration_updates=first.duration_updates)
        self.notifier.status(f"moving to {waypoints[-1]}")
        self._motion_thread = threading.Thread(target=self._run_motion, args=(waypoints,), name="jointguard-motion",
                                               daemon=True)
        self._motion_thread.start()
        return {"waypoints_rad": waypoints, "first_duration_s": first.duration_s(self.config.update_hz)}

    def _run_motion(self, waypoints) -> None:
        c = self.config
        try:
            start = self._position_counts()
            for waypoint in waypoints:
                segment = plan_move(start, waypoint, c.counts_per_rad, c.velocity_limit_rad_s,
                                    c.acceleration_limit_rad_s2, c.update_hz, self._od_var("segment_duration", 0).max)
                if self._motion_abort.is_set():
                    return
                self._send_segment(segment)
                if not self._wait_updates(segment.duration_updates, self._motion_abort):
                    return
                start = list(segment.targets_counts)
            self._event("move_done", position_rad=self.telemetry.latest.position_rad)
        except Exception as exc:
            self._say(f"move stopped: {exc}")
            self._event("move_failed", error=str(exc))
        finally:
            with self._lock:
                if self.state == "moving":
                    self.state = "ready"
                    self._event("state", state="ready", previous="moving", detail="")
            self.gate.release()

    def stop_motion(self) -> dict:
        """``ctl stop``: abort the daemon's motion and quick-stop the drive (CiA 402)."""
        self._motion_abort.set()
        self.node.sdo[0x6040].raw = Cia402Command.QUICK_STOP
        self._set_state("holding", "quick stop (ctl stop; ctl reset to resume)")
        return {"state": self.state}

    def reset(self) -> dict:
        """``ctl reset``: clear the latched flags, leave the FPGA's reaction and any fault,
        back to segments and operation enabled; the daemon is ready again.  In lockstep all of
        it within one SYNC period (the node's CiA 402 transitions need no update)."""
        self.gate.hold()
        try:
            return self._reset()
        finally:
            self.gate.release()

    def _reset(self) -> dict:
        self._motion_abort.set()
        self._admittance_target = None
        if self.heartbeat.lost:
            raise DaemonError(f"reset refused: node {self.config.node_id} sends no heartbeat")
        self._write_object("clear_flags", 1, verify=False)
        if self._read_object("statusword") >> 8 & 1:
            self._write_object("reaction_reset", 1, verify=False)
        if self._read_object("modes_of_operation") != MODE_SEGMENTS:
            self._write_object("modes_of_operation", MODE_SEGMENTS)
        word = enable_operation(self.node)
        self._mark_reset()
        self._path.clear()
        self._set_state("ready")
        self._event("reset", statusword=word)
        return {"state": self.state, "statusword": word}

    def set_reaction(self, level: str, fpga: str | None = None, daemon: str | None = None) -> dict:
        """``ctl reaction LEVEL --fpga R --daemon D``: written to the node and read back."""
        from .config import DAEMON_REACTIONS, ReactionPlan
        if level not in self.config.reactions:
            raise DaemonError(f"reaction level {level!r}; expected one of {', '.join(self.config.reactions)}")
        plan = self.config.reactions[level]
        if fpga is not None:
            if fpga not in REACTION_NAMES:
                raise DaemonError(f"fpga reaction {fpga!r}; expected one of {', '.join(REACTION_NAMES)}")
            self._write_object(f"{level}_reaction", REACTION_NAMES.index(fpga))
        if daemon is not None:
            if daemon not in DAEMON_REACTIONS:
                raise DaemonError(f"daemon reaction {daemon!r}; expected one of {', '.join(DAEMON_REACTIONS)}")
            if daemon == "admittance" and not self.config.csp_supported:
                raise DaemonError("admittance needs cyclic synchronous position, which the node does not offer")
        new = ReactionPlan(fpga or plan.fpga, daemon or plan.daemon)
        self.config.reactions[level] = new
        self._event("reaction_configured", level=level, fpga=new.fpga, daemon=new.daemon)
        return {"level": level, "fpga": new.fpga, "daemon": new.daemon}

    # ------------------------------------------------------------------ status
    def latency_summary(self) -> dict:
        """The reaction latencies: from the event frame's timestamp (the bus's clock: for the bus
        server, when the server received it), and ``internal``: from python-can handing the frame
        to the daemon (its notifier thread) — the difference is the bus's transit to the daemon."""
        summary = _summary(self.latencies_s)
        if summary["count"]:
            summary["internal"] = _summary(self.internal_latencies_s)
        return summary

    def status(self) -> dict:
        sample = self.telemetry.latest
        joints = []
        if sample is not None:
            for j in range(self.config.n_joints):
                joints.append({"position_rad": sample.position_rad[j], "velocity_rad_s": sample.velocity_rad_s[j],
                               "current_a": sample.current_a[j], "residual_nm": sample.residual_nm[j],
                               "contact_threshold_nm": self.thresholds.get("contact_threshold_nm", [None] * 16)[j],
                               "collision_threshold_nm": self.thresholds.get("collision_threshold_nm", [None] * 16)[j],
                               "sensor_flags": sample.sensor_flags[j]})
        return {
            "state": self.state, "detail": self.state_detail, "node_id": self.config.node_id,
            "bus": describe(self.config.bus),
            "node": None if sample is None else {
                "statusword": sample.statusword, "cia402": state_of_statusword(sample.statusword).name.lower(),
                "reaction": sample.reaction_name, "reaction_level": sample.reaction_level_name,
                "contact_mask": sample.contact_mask, "collision_mask": sample.collision_mask},
            "nmt": None if self.heartbeat.state is None else self.heartbeat.state.name.lower(),
            "joints": joints, "last_event": self.last_event, "syncs_sent": self.cyclic.sync_count,
            "telemetry_sets": self.telemetry.sample_count, "reaction_latency": self.latency_summary(),
            "lockstep": self.config.lockstep,
            "sim_time_s": round(self.cyclic.sim_time_s, 6) if self.config.lockstep else None,
            "reactions": {k: vars(r) for k, r in self.config.reactions.items()},
        }

    # ------------------------------------------------------------------ supervision
    def request_stop(self) -> None:
        self._stop.set()

    def run(self) -> None:
        """Supervise until ``request_stop()`` (heartbeat consumer, watchdog, reconnection)."""
        while not self._stop.wait(0.005):
            self.supervise_once()

    def supervise_once(self) -> None:
        now = time.monotonic()
        if self.state != "disconnected":
            self.heartbeat.check()
        if self._watchdog_s and now >= self._next_watchdog:
            self.notifier.watchdog()
            self._next_watchdog = now + self._watchdog_s
        errors = self.cyclic.send_errors
        if self.state != "disconnected" and (errors != self._send_errors_seen or self.network.notifier.exception):
            self._send_errors_seen = errors
            self._motion_abort.set()
            self._set_state("disconnected", f"the bus ({describe(self.config.bus)}) failed; reconnecting")
            self._say(f"bus lost ({describe(self.config.bus)}); reconnecting every second")
            self._reconnect_at = now
        if self.state == "disconnected" and now >= self._reconnect_at:
            self._reconnect_at = now + 1.0
            self._try_reconnect()

    def _try_reconnect(self) -> None:
        self.cyclic.sync_enabled = False
        try:
            self.network.disconnect()
        except Exception:
            self.network.bus = None
        try:
            check_server(self.config.bus)     # at once, not a 10 s busy retry that would starve the watchdog
            self.network.connect(**self.config.bus)
            self.heartbeat.last_seen = None           # what the node says now, not before the outage
            self.heartbeat.state = None
            self.heartbeat.lost = False
            self._send_errors_seen = self.cyclic.send_errors
            self._bring_up()
        except Exception as exc:              # not yet: try again in a second
            log.debug("reconnect failed: %s", exc)
            self.state = "disconnected"
            return
        self._say(f"reconnected to {describe(self.config.bus)}; node {'resynchronized' if self.bringup.resynchronized else 'brought up'}")
        self._event("reconnected", resynchronized=self.bringup.resynchronized)

    def close(self) -> None:
        """Stop everything; every log closed and complete (SIGTERM / SIGINT path)."""
        if self._closed:
            return
        self._closed = True
        self.notifier.stopping("stopping")
        self._stop.set()
        self._motion_abort.set()
        self.gate.close()
        if self.control is not None:
            self.control.close()
        for thread in (self._motion_thread, self._reaction_thread):
            if thread is not None and thread.is_alive():
                thread.join(2.0)
        self.cyclic.stop()
        try:
            self.network.disconnect()
        except Exception:
            pass
        self._event("stopped", latency=self.latency_summary())
        with self._bus_log.lock:
            self.logs.close()
        self.notifier.close()
