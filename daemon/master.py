"""The CANopen master side of the daemon: bring-up of the node, its heartbeat consumer, the cyclic frames.

Owns :class:`HeartbeatConsumer` (the ``canopen`` package has none: monitoring starts at the
first heartbeat seen; no heartbeat for ``timeout`` → one ``on_lost`` call, a heartbeat again →
``on_back``), :class:`CyclicProducer` (the daemon's SYNC — ``canopen``'s ``SyncProducer`` — and
its own heartbeat, from one timer thread: python-can-remote's periodic tasks cannot be
modified and die with a bus server restart), :func:`bring_up` and :class:`BringUpError`.
It talks to the node only through ``canopen`` (SDO, NMT, PDO) and the EDS; it must not know a
register address (the EDS names the objects).

Bring-up (:func:`bring_up`)
---------------------------
1. The node answers an SDO upload of 0x1000 within ``control.bringup_timeout_s`` (else: "node N
   does not answer").
2. Its NMT state (last heartbeat) decides: a node already operational (started by a master
   before: a restarted daemon) is *resynchronized* — nothing that moves the arm or changes its
   state is sent (no NMT command, no controlword, no reaction reset, no segment), only the
   configured values that differ are written; a fault or an active reaction stays until
   ``ctl reset``.  Otherwise (pre-operational: power-on or NMT reset) a fresh bring-up.
3. Heartbeats (0x1017 the node's period; 0x1016 the node's consumer of the daemon: master
   node-ID << 16 | timeout ms), SYNC period (0x3000), telemetry divider (transmission type of
   every SYNC TPDO), then every configured value, each read back and compared.  A refusal
   (SDO abort) or a different read-back raises :class:`BringUpError` naming the object, the
   value and the abort code; nothing after it is written.
4. The PDO mappings are read from the node (``node.tpdo.read()``, ``node.rpdo.read()``).
5. Fresh: the latched flags and reaction of before the configuration cleared, NMT start, mode 7
   (segments), CiA 402 shutdown → switch on → enable operation (fault reset first if the node
   is in fault), each transition checked on the statusword.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from dataclasses import dataclass

import canopen
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from jointguard.protocol.messages import (HEARTBEAT_BASE, MODE_SEGMENTS, STATE_STATUS_BITS, Cia402Command,
                                          Cia402State, NmtCommand, NmtState, SdoAbort)

__all__ = ["object_by_name", "BringUpError", "HeartbeatConsumer", "CyclicProducer", "BringUpResult", "bring_up", "state_of_statusword",
           "abort_text", "sdo_write_checked", "serialize_sdo"]

log = logging.getLogger("jointguard.daemon")

#: CiA 402 statusword masks: states 0, 1, 6, 7 are told apart by bits 0-3 and 6, the others by 0-3, 5, 6.
_MASK_SHORT, _MASK_LONG = 0x4F, 0x6F


class BringUpError(RuntimeError):
    """Bring-up (or a configuration write) stopped: one line naming the object, value and abort."""


def abort_text(code: int) -> str:
    try:
        return f"0x{code:08X} ({SdoAbort(code).name.lower()})"
    except ValueError:
        return f"0x{code:08X}"


def state_of_statusword(word: int) -> Cia402State:
    """The CiA 402 power state a statusword shows (``protocol.messages.STATE_STATUS_BITS``)."""
    for state in Cia402State:
        bits = STATE_STATUS_BITS[state]
        mask = _MASK_SHORT if state in (Cia402State.NOT_READY_TO_SWITCH_ON, Cia402State.SWITCH_ON_DISABLED,
                                        Cia402State.FAULT_REACTION_ACTIVE, Cia402State.FAULT) else _MASK_LONG
        if word & mask == bits & mask:
            return state
    raise ValueError(f"statusword 0x{word:04X}: no CiA 402 state")


class HeartbeatConsumer:
    """Consumer of the node's heartbeat (module docstring).  ``check()`` is called by the
    daemon's supervision loop (every few ms); callbacks run in that thread.  ``clock`` (s) is
    the time the timeout counts in: the wall clock, or in lockstep the simulated time of the
    SYNCs sent (the emulated node's heartbeats come per simulated time)."""

    def __init__(self, network: canopen.Network, node_id: int, timeout_s: float, on_lost, on_back,
                 clock=time.monotonic):
        self.node_id, self.timeout_s = node_id, timeout_s
        self.clock = clock
        self.on_lost, self.on_back = on_lost, on_back
        self.last_seen: float | None = None
        self.state: NmtState | None = None
        self.lost = False
        self.boot_ups = 0
        self._back_pending = False
        self._lock = threading.Lock()
        network.subscribe(HEARTBEAT_BASE + node_id, self._on_heartbeat)

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if not data:
            return
        with self._lock:
            self.last_seen = self.clock()
            try:
                self.state = NmtState(data[0] & 0x7F)
            except ValueError:
                self.state = None
            if data[0] == NmtState.BOOT_UP:
                self.boot_ups += 1
            if self.lost:
                self.lost = False
                self._back_pending = True

    def wait_first(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while self.last_seen is None and time.monotonic() < deadline:
            time.sleep(0.005)
        return self.last_seen is not None

    def check(self) -> None:
        with self._lock:
            back, self._back_pending = self._back_pending, False
            now = self.clock()
            expired = (self.last_seen is not None and not self.lost and now - self.last_seen > self.timeout_s)
            if expired:
                self.lost = True
            silent_s = None if self.last_seen is None else now - self.last_seen
        if back:
            self.on_back()
        if expired:
            self.on_lost(silent_s)


class CyclicProducer:
    """SYNC every ``sync_period_s`` and the daemon's heartbeat (NMT state operational) every
    ``heartbeat_s``, on absolute deadlines from one thread; ``sync_count`` SYNCs sent.
    A send that fails (bus gone) is counted in ``send_errors`` and retried at the next period.

    With a ``gate`` (``daemon.lockstep.LockstepGate``) and a ``barrier`` (a callable that
    returns once the node has handled every frame sent before it: an SDO upload) the SYNCs
    follow the node instead of the wall clock (``daemon.lockstep``): SYNC, barrier, the gate
    advanced and idle, then the next SYNC; the heartbeat goes every ``heartbeat_every`` SYNCs
    (before the SYNC), and :attr:`sim_time_s` is the simulated time the SYNCs have run.  A
    barrier without answer is repeated until the node answers (``stalls`` counts the silences)."""

    def __init__(self, network: canopen.Network, master_id: int, sync_period_s: float, heartbeat_s: float,
                 gate=None, barrier=None):
        self.network, self.master_id = network, master_id
        self.sync_period_s, self.heartbeat_s = sync_period_s, heartbeat_s
        self.gate, self.barrier = gate, barrier
        self.sync_enabled = False
        self.sync_count = 0
        self.send_errors = 0
        self.stalls = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="jointguard-cyclic", daemon=True)

    @property
    def lockstep(self) -> bool:
        return self.gate is not None and self.gate.active

    @property
    def heartbeat_every(self) -> int:
        """Lockstep: SYNCs per daemon heartbeat (at least one heartbeat per ``heartbeat_s`` of
        simulated time)."""
        return max(1, math.floor(self.heartbeat_s / self.sync_period_s + 1e-9))

    @property
    def sim_time_s(self) -> float:
        """Lockstep: the simulated time the SYNCs sent have run, s."""
        return self.sync_count * self.sync_period_s

    def start(self) -> "CyclicProducer":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self.gate is not None:
            self.gate.close()
        if self._thread.is_alive():
            self._thread.join(2.0)

    def _send(self, fn) -> bool:
        try:
            fn()
            return True
        except Exception:                          # the bus is gone: supervision reconnects
            self.send_errors += 1
            return False

    def _beat(self) -> None:
        self._send(lambda: self.network.send_message(HEARTBEAT_BASE + self.master_id, bytes([NmtState.OPERATIONAL])))

    def _run(self) -> None:
        if self.lockstep:
            self._run_lockstep()
        else:
            self._run_wall_clock()

    def _run_lockstep(self) -> None:
        held_s = 0.0
        while not self._stop.is_set():
            if not self.sync_enabled:
                self._stop.wait(0.005)
                continue
            if not self.gate.wait_idle(self._stop, 1.0):        # the daemon's own work of this period first
                held_s += 1.0
                if not self._stop.is_set():
                    log.warning("lockstep: SYNC %d held for %.0f s by the daemon's own work (%d holders)",
                                self.sync_count + 1, held_s, self.gate.busy)
                continue
            held_s = 0.0
            if self.sync_count % self.heartbeat_every == 0:
                self._beat()
            if not self._send(self.network.sync.transmit):
                self._stop.wait(0.1)              # the bus is gone: supervision sees send_errors
                continue
            self.sync_count += 1
            self._wait_for_node()
            self.gate.advance()

    def _wait_for_node(self) -> None:
        """Lockstep: the barrier, repeated until the node answers (it may take its time: a slow
        emulator) or the producer stops; each silence is logged and counted in ``stalls``."""
        silent_s = 0.0
        while not self._stop.is_set():
            start = time.monotonic()
            try:
                self.barrier()
                return
            except Exception as exc:              # no SDO answer yet; a bus failure shows in the supervision
                self.stalls += 1
                silent_s += time.monotonic() - start
                log.warning("lockstep: no answer from the node %.0f s after SYNC %d (%s); waiting",
                            silent_s, self.sync_count, " ".join(str(exc).split()))
                if self._stop.wait(0.05):
                    return

    def _run_wall_clock(self) -> None:
        now = time.monotonic()
        next_sync, next_beat = now + self.sync_period_s, now
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_beat:
                self._beat()
                next_beat += self.heartbeat_s
                if next_beat < now:
                    next_beat = now + self.heartbeat_s
            if now >= next_sync:
                if self.sync_enabled:
                    self._send(self.network.sync.transmit)
                    self.sync_count += 1
                next_sync += self.sync_period_s
                if next_sync < now - 10 * self.sync_period_s:   # far behind (suspended): do not burst
                    next_sync = now + self.sync_period_s
            wait = min(next_sync, next_beat) - time.monotonic()
            if wait > 0:
                self._stop.wait(wait)


def serialize_sdo(node: canopen.RemoteNode) -> threading.RLock:
    """One SDO transfer at a time on ``node`` (the ``canopen`` client has one response queue and
    no lock: two threads' transfers would take each other's answers).  Every expedited
    transfer is one ``request_response``; it runs under the returned lock."""
    lock = threading.RLock()
    client = node.sdo
    unlocked = client.request_response

    def request_response(request):
        with lock:
            return unlocked(request)

    client.request_response = request_response
    return lock


def object_by_name(od, name: str, joint: int | None = None):
    """The EDS variable ``name`` (a VAR), or sub-index ``joint + 1`` of the ARRAY ``name``."""
    for obj in od.values():
        if obj.name == name:
            if isinstance(obj, canopen.objectdictionary.ODVariable):
                return obj
            return obj[joint + 1]
    raise KeyError(f"object {name!r} is not in the EDS")


def write_by_name(node, name: str, raw: int, joint: int | None = None, verify: bool = True) -> None:
    """An SDO download of object ``name``; read back and compared if ``verify`` and readable."""
    var = object_by_name(node.object_dictionary, name, joint)
    if verify and var.readable:
        sdo_write_checked(node, var.index, var.subindex, raw, name)
        return
    try:
        _sdo_var(node, var.index, var.subindex).raw = raw
    except SdoAbortedError as exc:
        raise BringUpError(f"{_label(var)} = {raw} refused by the node: abort {abort_text(exc.code)}") from None


def read_by_name(node, name: str, joint: int | None = None) -> int:
    var = object_by_name(node.object_dictionary, name, joint)
    return _read(node, var.index, var.subindex)


def _label(var) -> str:
    return f"{var.name} (0x{var.index:04X} sub {var.subindex})"


def sdo_write_checked(node: canopen.RemoteNode, index: int, subindex: int, raw: int, what: str = "") -> None:
    """Write ``raw`` and read it back; :class:`BringUpError` on an abort or a different value."""
    var = _sdo_var(node, index, subindex)
    name = _label(var.od)
    try:
        var.raw = raw
    except SdoAbortedError as exc:
        raise BringUpError(f"{what + ': ' if what else ''}{name} = {raw} refused by the node: abort "
                           f"{abort_text(exc.code)}") from None
    except SdoCommunicationError as exc:
        raise BringUpError(f"{what + ': ' if what else ''}{name} = {raw}: no SDO answer ({exc})") from None
    try:
        back = var.raw
    except (SdoAbortedError, SdoCommunicationError) as exc:
        raise BringUpError(f"{what + ': ' if what else ''}{name}: read-back failed ({exc})") from None
    if back != raw:
        raise BringUpError(f"{what + ': ' if what else ''}{name} = {raw} written, {back} read back")


def _sdo_var(node, index: int, subindex: int = 0):
    obj = node.sdo[index]
    return obj if isinstance(obj, canopen.sdo.base.SdoVariable) else obj[subindex]


def _read(node, index, subindex=0):
    var = _sdo_var(node, index, subindex)
    try:
        return var.raw
    except SdoAbortedError as exc:
        raise BringUpError(f"read {_label(var.od)}: abort {abort_text(exc.code)}") from None
    except SdoCommunicationError as exc:
        raise BringUpError(f"read {_label(var.od)}: no SDO answer ({exc})") from None


@dataclass
class BringUpResult:
    """What bring-up found and did: ``resynchronized`` (the node was running), the statusword,
    the values written (``key → raw``) and skipped as already equal, the SYNC period (µs, 0x1006)."""

    resynchronized: bool
    statusword: int
    written: dict
    unchanged: dict
    sync_period_us: int
    mode: int
    nmt_state: str = ""


def _planned_writes(config):
    """(what, index, sub, raw) in bring-up order."""
    out = [("heartbeat.node_period_ms", 0x1017, 0, config.node_heartbeat_ms),
           ("heartbeat.daemon_timeout_ms", 0x1016, 1, config.master_id << 16 | config.daemon_heartbeat_timeout_ms),
           ("telemetry.sync_period_updates", 0x3000, 0, config.sync_period_updates)]
    for index in sorted(i for i in config.od.indices if 0x1800 <= i < 0x1A00):
        obj = config.od[index]
        sub = obj[2] if 2 in obj.subindices else None
        if sub is not None and sub.writable:
            out.append(("telemetry.divider", index, 2, config.telemetry_divider))
    out += [(v.key, v.index, v.subindex, v.raw) for v in config.node_values]
    return out


def _transition(node, command: int, expected: Cia402State, timeout_s: float = 1.0) -> int:
    node.sdo[0x6040].raw = command
    deadline = time.monotonic() + timeout_s
    while True:
        word = _read(node, 0x6041)
        if state_of_statusword(word) == expected:
            return word
        if time.monotonic() > deadline:
            raise BringUpError(f"controlword 0x{command:02X}: the node stays in "
                               f"{state_of_statusword(word).name.lower()} (statusword 0x{word:04X}); expected "
                               f"{expected.name.lower()}")
        time.sleep(0.01)


def enable_operation(node) -> int:
    """CiA 402 to operation enabled from wherever the node is; the final statusword."""
    word = _read(node, 0x6041)
    state = state_of_statusword(word)
    if state in (Cia402State.FAULT, Cia402State.FAULT_REACTION_ACTIVE, Cia402State.QUICK_STOP_ACTIVE):
        if state == Cia402State.QUICK_STOP_ACTIVE:
            node.sdo[0x6040].raw = Cia402Command.DISABLE_VOLTAGE
        else:
            node.sdo[0x6040].raw = 0x00                     # fault reset acts on a rising bit 7
            _transition(node, Cia402Command.FAULT_RESET, Cia402State.SWITCH_ON_DISABLED)
    if state_of_statusword(_read(node, 0x6041)) != Cia402State.OPERATION_ENABLED:
        _transition(node, Cia402Command.SHUTDOWN, Cia402State.READY_TO_SWITCH_ON)
        _transition(node, Cia402Command.SWITCH_ON, Cia402State.SWITCHED_ON)
        word = _transition(node, Cia402Command.ENABLE_OPERATION, Cia402State.OPERATION_ENABLED)
    return _read(node, 0x6041)


def _drain_late_answers(node: canopen.RemoteNode, quiet_s: float = 0.3) -> None:
    """Drop the answers a node that came up late still gives to the probes it received while
    booting (it answers them all, in order): left in the SDO client's queue they would be
    taken as the answers of the next transfers."""
    responses = node.sdo.responses
    while True:
        try:
            responses.get(timeout=quiet_s)
        except queue.Empty:
            return


def bring_up(network: canopen.Network, node: canopen.RemoteNode, config, heartbeat: HeartbeatConsumer,
             on_write=None) -> BringUpResult:
    """Bring the node up or resynchronize with it (module docstring).  ``on_write(key, raw)``
    is called after each verified write (the event log)."""
    deadline = time.monotonic() + config.bringup_timeout_s
    unanswered = 0
    while True:                                   # a node still booting answers a little later
        try:
            node.sdo[0x1000].raw
            break
        except SdoCommunicationError:
            unanswered += 1
            if time.monotonic() > deadline:
                raise BringUpError(f"node {config.node_id} does not answer SDO (0x1000 device type) within "
                                   f"{config.bringup_timeout_s:g} s on {config.bus.get('interface')} "
                                   f"{config.bus.get('channel')}") from None
    if unanswered:
        _drain_late_answers(node)
    seen = heartbeat.wait_first(max(0.5, 3 * config.node_heartbeat_ms / 1000))
    word = _read(node, 0x6041)
    if seen:
        running = heartbeat.state == NmtState.OPERATIONAL
    else:                        # heartbeats off: a node past switch-on disabled was enabled by a master
        running = state_of_statusword(word) not in (Cia402State.SWITCH_ON_DISABLED, Cia402State.NOT_READY_TO_SWITCH_ON)
    written, unchanged = {}, {}
    for what, index, sub, raw in _planned_writes(config):
        if running and _read(node, index, sub) == raw:
            unchanged[what] = raw
            continue
        sdo_write_checked(node, index, sub, raw, what)
        written[what if what not in written else f"{what}@0x{index:04X}"] = raw
        if on_write:
            on_write(what, index, sub, raw)
    node.tpdo.read(from_od=False)
    node.rpdo.read(from_od=False)
    sync_us = _read(node, 0x1006)
    mode = _read(node, 0x6060)
    if not running:
        # a node that was not operating: its latched flags and reaction come from before this
        # configuration (power-on, default thresholds); clear them before enabling (no motion:
        # the FPGA holds the position it measures)
        write_by_name(node, "clear_flags", 1, verify=False)
        write_by_name(node, "reaction_reset", 1, verify=False)
        node.nmt.send_command(NmtCommand.START)
        if mode != MODE_SEGMENTS:
            sdo_write_checked(node, 0x6060, 0, MODE_SEGMENTS, "mode of operation")
            mode = MODE_SEGMENTS
        word = enable_operation(node)
    return BringUpResult(running, word, written, unchanged, sync_us, mode,
                         "none seen" if heartbeat.state is None else heartbeat.state.name.lower())
