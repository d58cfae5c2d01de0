"""Bit-exact model of the FPGA's CAN node (``hdl.can_node.CanNode``): frames in, frames out, over the top's model.

Owns :class:`BitExactNode`, the frame-level reading of the gateware node, interpreting the
same ``protocol.dictionary.DeviceProfile``: NMT, heartbeat producer and consumer (in
milliseconds of the FPGA clock), the expedited SDO server over the register bus of a
:class:`~jointguard.host_tools.bitexact_top.BitExactTop`, SYNC-triggered TPDOs, the
collision event TPDO, EMCY, segment and CSP RPDOs and the CiA 402 power state machine.  It
must not define an object, a code or a layout (``protocol`` does) nor a register semantic (the
top's model does).  Timing: a received frame is handled at once (the gateware takes some ten to
some hundred clocks, always before the next frame can arrive at 1 Mbit/s); the millisecond
timers tick at the gateware's cycles ``k · clock_hz/1000 - 1``; the events of an update are
sent in the order the observer program's CMP instructions set the flags, as the gateware does.
Frames are ``(can_id, bytes)``.

Semantics (also the gateware's, see ``hdl.can_node``)
-----------------------------------------------------
- NMT: boot-up heartbeat (0x00) at reset, then pre-operational; START / STOP /
  ENTER_PRE_OPERATIONAL; both resets restore the node's own objects and send the boot-up again.
  SDO works in pre-operational and operational, PDOs in operational only; stopped answers
  only NMT (heartbeats continue; EMCY waits).
- Heartbeat consumer (0x1016 sub 1 = master << 16 | ms): monitoring starts at the first
  heartbeat seen from that node-ID; ``timeout`` ms without one: lost → the ``fault`` output,
  EMCY 0x8130, CiA 402 fault reaction active (fault at the next update).  A heartbeat again:
  EMCY 0x0000 (the state stays fault until a fault reset).
- SDO: see ``protocol.messages.SdoAbort`` for the refusals; writes are range-checked against
  the object before the bus, then the bus's status is mapped by ``abort_of_status``.
- SYNC TPDOs of transmission type n go every n-th SYNC since START (n a power of two); a write
  of 0x3000, of a transmission type or of a PDO's valid bit that would take the cyclic load
  above 70 % is refused (``protocol.busload.cyclic_load_fits``).
- CiA 402: ``fault`` = heartbeat lost or quick stop active, fault reaction active or fault.
  A fault reset (rising bit 7, from fault, heartbeat present) writes ``reaction_reset``.
- Sensor EMCYs (ADC saturated 0xFF03, stuck 0xFF02, missing 0xFF04): once per joint until an
  accepted SDO write of ``clear_flags`` re-arms them; vendor bytes 0-1 = the joints flagged.
"""

from __future__ import annotations

import struct

from jointguard.hdl.isa import Opcode
from jointguard.protocol.busload import cyclic_load_fits
from jointguard.protocol.dictionary import COMPUTED_KEYS, CONSTANT, LOCAL, REGISTER, DeviceProfile
from jointguard.protocol.messages import (COB_ID_INVALID, EMCY_BASE, EMCY_ORDER, HEARTBEAT_BASE, MODE_CSP,
                                          MODE_SEGMENTS, NMT_COB_ID, SDO_RX_BASE, SDO_TX_BASE, SENSOR_EMCY,
                                          SYNC_COB_ID, Cia402State, EmcyCode,
                                          NmtCommand, NmtState, SdoAbort, abort_of_status, cia402_transition,
                                          decode_controlword, statusword_of)
from jointguard.protocol.registers import DATA_BITS, Status

from .bitexact_top import BitExactTop, TopOutputs

__all__ = ["BitExactNode"]

_FAULT_STATES = (Cia402State.QUICK_STOP_ACTIVE, Cia402State.FAULT_REACTION_ACTIVE, Cia402State.FAULT)


class BitExactNode:
    """The node's model (module docstring).

    Parameters
    ----------
    profile : the node's :class:`DeviceProfile` (``host_tools.protocol_export.robot_device``).
    top : the :class:`BitExactTop` of the same register map (the node is its bus host).
    clock_hz : the FPGA clock (the millisecond timers count ``clock_hz // 1000`` cycles).

    Attributes
    ----------
    outbox : frames sent, in order (``take()`` empties it).
    cycle : clock cycles since reset (the FPGA timestamp).
    """

    def __init__(self, profile: DeviceProfile, top: BitExactTop, clock_hz: int):
        if top.map is not profile.register_map and top.map != profile.register_map:
            raise ValueError("the top's register map is not the profile's")
        if clock_hz % 1000 or clock_hz < 1000:
            raise ValueError(f"clock_hz = {clock_hz}; expected a positive multiple of 1000 Hz (millisecond timers)")
        self.profile, self.top = profile, top
        self.node_id = profile.node_id
        self.cycles_per_ms = clock_hz // 1000
        self._locals = {e.key: e for e in profile.objects.values() if e.where == LOCAL}
        self._by_index = {}
        for (index, sub), entry in profile.objects.items():
            self._by_index.setdefault(index, {})[sub] = entry
        self._rx = {p.cob_id: p for p in profile.rpdos}
        self._flag_order = [ins.flag for ins in top.program.instructions if ins.op == Opcode.CMP]
        # the statusword's registers, by their code readers (:meth:`_statusword`)
        self._status_readers = tuple(top.code_reader(profile.register_map[name].address)
                                     for name in ("reaction", "reaction_level", "contact_mask"))
        # per PDO, its payload as a function of no argument (:meth:`_packer`): the objects a PDO
        # maps are fixed, so is where each value comes from (:meth:`_value_of`)
        self._packers = {pdo.number: self._packer([profile.entry(i, s) for i, s in pdo.entries])
                         for pdo in (*profile.tpdos, profile.event_tpdo)}
        # the SYNC's PDOs: (COB-ID, payload, the store's keys of its COB-ID and transmission type)
        self._sync_tpdos = tuple((pdo.cob_id, self._packers[pdo.number], f"tpdo{pdo.number}_cob_id",
                                  f"tpdo{pdo.number}_transmission") for pdo in profile.tpdos if pdo.synchronous)
        self.outbox: list = []
        self.cycle = 0
        self._reset()

    # ----------------------------------------------------------------- state
    def _reset(self) -> None:
        """Power-on, NMT reset node / reset communication: the node's objects to their defaults."""
        self.store = {key: e.default for key, e in self._locals.items() if key not in COMPUTED_KEYS}
        self.nmt = NmtState.PRE_OPERATIONAL
        self.cia402 = Cia402State.SWITCH_ON_DISABLED
        self.hb_count = 0
        self.consumer_count = 0
        self.monitoring = False
        self.lost = False
        self.sync_count = 0
        self.pending = dict.fromkeys(EMCY_ORDER, False)
        self.reported = [0, 0, 0]
        self.outbox.append((HEARTBEAT_BASE + self.node_id, bytes([NmtState.BOOT_UP])))

    def take(self) -> list:
        """The frames sent since the last call."""
        out, self.outbox = self.outbox, []
        return out

    @property
    def fault(self) -> bool:
        """The top's ``fault`` input."""
        return self.lost or self.cia402 in _FAULT_STATES

    @property
    def master_id(self) -> int:
        return (self.store["consumer_heartbeat"] >> 16) & 0x7F

    @property
    def consumer_timeout_ms(self) -> int:
        return self.store["consumer_heartbeat"] & 0xFFFF

    def _send(self, can_id: int, data: bytes) -> None:
        self.outbox.append((can_id, bytes(data)))

    # ----------------------------------------------------------------- time
    def advance(self, cycles: int) -> None:
        """``cycles`` clocks pass: the millisecond timers tick at cycles ``k·P - 1``."""
        for _ in range((self.cycle + cycles + 1) // self.cycles_per_ms - (self.cycle + 1) // self.cycles_per_ms):
            self._tick_ms()
        self.cycle += cycles

    def _tick_ms(self) -> None:
        period = self.store["producer_heartbeat"]
        if period == 0:
            self.hb_count = 0
        elif self.hb_count + 1 >= period:
            self.hb_count = 0
            self._send(HEARTBEAT_BASE + self.node_id, bytes([self.nmt]))
        else:
            self.hb_count += 1
        timeout = self.consumer_timeout_ms
        if timeout and self.monitoring and not self.lost:
            if self.consumer_count >= timeout:         # no heartbeat for more than ``timeout`` ms
                self.lost = True
                self.pending["lost"] = True
                self._enter_fault()
            else:
                self.consumer_count += 1
        self._flush_emcy()

    def _enter_fault(self) -> None:
        if self.cia402 not in (Cia402State.FAULT, Cia402State.FAULT_REACTION_ACTIVE):
            self.cia402 = Cia402State.FAULT_REACTION_ACTIVE

    # ----------------------------------------------------------------- EMCY
    @property
    def error_register(self) -> int:
        comm = int(self.lost) << 4
        manufacturer = int(any(self.reported)) << 7
        bits = comm | manufacturer
        return bits | int(bits != 0)

    def _flush_emcy(self) -> None:
        if self.nmt == NmtState.STOPPED or not any(self.pending.values()):
            return
        for name in EMCY_ORDER:
            if not self.pending[name]:
                continue
            self.pending[name] = False
            vendor = bytes(5)
            if name == "lost":
                code, vendor = EmcyCode.HEARTBEAT_LOST, bytes([self.master_id, 0, 0, 0, 0])
            elif name == "recovered":
                code = EmcyCode.ERROR_RESET
            elif name == "overrun":
                code = EmcyCode.CAN_OVERRUN
            else:
                k = int(name[-1])
                code = SENSOR_EMCY[k]
                vendor = self.reported[k].to_bytes(2, "little") + bytes(3)
            self.store["error_code"] = int(code)
            self._send(EMCY_BASE + self.node_id, int(code).to_bytes(2, "little") + bytes([self.error_register]) + vendor)

    # ----------------------------------------------------------------- the top's update
    def update(self, current_codes, position_counts, velocity_codes, sensor_flags=None) -> TopOutputs:
        """One update of the top (``BitExactTop.update`` with the node's ``fault``), then the
        node's reaction to it: event frames, sensor EMCYs, fault reaction active → fault."""
        top = self.top
        top.fault = self.fault
        before = top.observer.flags
        return self._updated(top.update(current_codes, position_counts, velocity_codes, sensor_flags), before)

    def update_sample(self, adc_codes, position_counts, velocity_rad_s, front_end) -> TopOutputs:
        """:meth:`update` of a sensor sample through ``front_end`` (``BitExactTop.update_sample``:
        ADC codes, encoder counts, joint velocities in rad/s; no sensor flags)."""
        top = self.top
        top.fault = self.fault
        before = top.observer.flags
        return self._updated(top.update_sample(adc_codes, position_counts, velocity_rad_s, front_end), before)

    def _updated(self, out: TopOutputs, before: int) -> TopOutputs:
        """The node's reaction to the top's update ``out`` (the engine's flags were ``before``)."""
        top = self.top
        risen = top.observer.flags & ~before
        if risen:
            flags = before
            for f in self._flag_order:
                if risen >> f & 1 and not flags >> f & 1:
                    flags |= 1 << f
                    self._event(f, flags)
        if self.cia402 == Cia402State.FAULT_REACTION_ACTIVE:
            self.cia402 = Cia402State.FAULT
        sample = top.sample["sensor_flags"]
        if any(sample):
            n = self.profile.n_joints
            for k in range(len(SENSOR_EMCY)):
                mask = sum(((sample[j] >> k) & 1) << j for j in range(n))
                if mask & ~self.reported[k]:
                    self.reported[k] |= mask
                    self.pending[f"sensor{k}"] = True
        self._flush_emcy()
        return out

    def _event(self, flag: int, flags: int) -> None:
        level = 1 + (flag & 1)
        n = self.profile.n_joints
        mask = sum(((flags >> (2 * j + level - 1)) & 1) << j for j in range(n))
        self.store.update(event_mask=mask, event_level=level, event_joint=flag // 2, event_timestamp=self.cycle & 0xFFFFFFFF)
        event = self.profile.event_tpdo
        if self.nmt == NmtState.OPERATIONAL and not self.store[f"tpdo{event.number}_cob_id"] & COB_ID_INVALID:
            self._send(event.cob_id, self._pdo_payload(event))

    # ----------------------------------------------------------------- frames in
    def receive(self, can_id: int, data: bytes) -> None:
        """A frame from the bus (11-bit ID, 0..8 bytes)."""
        data = bytes(data)
        if not (0 <= can_id < 0x800 and len(data) <= 8):
            raise ValueError(f"frame id 0x{can_id:X} with {len(data)} bytes; expected an 11-bit ID and 0 .. 8 bytes")
        node = self.node_id
        if can_id == NMT_COB_ID:
            if len(data) >= 2 and data[1] in (0, node):
                self._nmt(data[0])
        elif can_id == HEARTBEAT_BASE + self.master_id and self.master_id and len(data) >= 1:
            self.monitoring = True
            self.consumer_count = 0
            if self.lost:
                self.lost = False
                self.pending["recovered"] = True
        elif self.nmt == NmtState.STOPPED:
            pass
        elif can_id == SDO_RX_BASE + node:
            if len(data) == 8:
                self._sdo(data)
        elif self.nmt != NmtState.OPERATIONAL:
            pass
        elif can_id == SYNC_COB_ID:
            self._sync()
        elif can_id in self._rx:
            self._rpdo(self._rx[can_id], data)
        self._flush_emcy()

    def _nmt(self, command: int) -> None:
        if command == NmtCommand.START:
            if self.nmt != NmtState.OPERATIONAL:
                self.sync_count = 0
            self.nmt = NmtState.OPERATIONAL
        elif command == NmtCommand.STOP:
            self.nmt = NmtState.STOPPED
        elif command == NmtCommand.ENTER_PRE_OPERATIONAL:
            self.nmt = NmtState.PRE_OPERATIONAL
        elif command in (NmtCommand.RESET_NODE, NmtCommand.RESET_COMMUNICATION):
            self._reset()

    # ----------------------------------------------------------------- SYNC, PDOs
    def _sync(self) -> None:
        self.sync_count = (self.sync_count + 1) & 0x7F
        rmap = self.profile.register_map
        if self.store["mode"] == MODE_CSP and self.cia402 == Cia402State.OPERATION_ENABLED:
            for j in range(self.profile.n_joints):
                self.top.write(rmap["segment_target", j].address, self.store[f"csp_target{j}"] & 0xFFFFFFFF)
                self.top.write(rmap["segment_duration", j].address, self.store["sync_period_updates"])
        store, count, send = self.store, self.sync_count, self.outbox.append
        for cob_id, payload, cob_key, divider_key in self._sync_tpdos:
            if not store[cob_key] & COB_ID_INVALID and count & (store[divider_key] - 1) == 0:
                send((cob_id, payload()))                  # (:meth:`_send`; the payload is bytes)

    def _pdo_payload(self, pdo) -> bytes:
        """The PDO's mapped objects as :meth:`_read` gives them, packed as ``entry.bytes_of``
        (each value's low ``entry.bits`` bits, little-endian, ``entry.size`` bytes)."""
        return self._packers[pdo.number]()

    def _packer(self, entries):
        """The payload of a PDO mapping ``entries``, as a function of no argument: one expression
        ``pack(v0() & m0, v1() & m1, ...)`` of the entries' values (:meth:`_value_of`) and bit
        masks, ``pack`` the little-endian unsigned ``struct`` layout of their sizes."""
        codes = {1: "B", 2: "H", 4: "I", 8: "Q"}
        for entry in entries:
            if entry.size not in codes or entry.bits > 8 * entry.size:
                raise ValueError(f"object 0x{entry.index:04X}.{entry.subindex}: {entry.bits} bits in "
                                 f"{entry.size} bytes; expected a PDO entry of 1, 2, 4 or 8 bytes")
        names = {"pack": struct.Struct("<" + "".join(codes[e.size] for e in entries)).pack}
        terms = []
        for k, entry in enumerate(entries):
            names[f"v{k}"] = self._value_of(entry)
            terms.append(f"v{k}() & {(1 << entry.bits) - 1}")
        return eval(f"lambda: pack({', '.join(terms)})", names)      # noqa: S307 - our own expression

    def _statusword(self) -> int:
        """Object 0x6041: the CiA 402 state and the reaction status, from the registers' bus
        words (a register's word is its code's low ``DATA_BITS`` bits)."""
        word = (1 << DATA_BITS) - 1
        reaction, level, contact = (read() & word for read in self._status_readers)
        return statusword_of(self.cia402, reaction, level, contact)

    def _value_of(self, entry):
        """A function of no argument giving :meth:`_read`'s value of ``entry`` (low ``entry.bits``
        bits: a register's code through the top's reader, as its bus word carries it)."""
        if entry.where == CONSTANT:
            value = entry.default
            return lambda: value
        if entry.where == LOCAL and entry.key == "statusword":
            return self._statusword
        if entry.where == REGISTER and entry.bits <= DATA_BITS:
            # the bus word is the code's low 32 bits and ``code_of`` only sign-extends it back:
            # the low ``entry.bits`` bits are the code's own
            return self.top.code_reader(entry.address)
        return lambda: self._read(entry)

    def _rpdo(self, pdo, data: bytes) -> None:
        if self.store[f"rpdo{pdo.number}_cob_id"] & COB_ID_INVALID or len(data) < pdo.dlc:
            return
        values = [self.profile.entry(i, s).raw_of(data[o:]) for (i, s), o in zip(pdo.entries, pdo.offsets())]
        if pdo.synchronous:                                   # CSP setpoints: staged for the next SYNC
            for (index, sub), value in zip(pdo.entries, values):
                self.store[self.profile.entry(index, sub).key] = value
        elif self.cia402 == Cia402State.OPERATION_ENABLED and self.store["mode"] == MODE_SEGMENTS:
            for (index, sub), value in zip(pdo.entries, values):
                entry = self.profile.entry(index, sub)
                self.top.write(entry.address, value & 0xFFFFFFFF)

    # ----------------------------------------------------------------- object access
    def _read(self, entry) -> int:
        if entry.where == CONSTANT:
            return entry.default
        if entry.where == REGISTER:
            _, word = self.top.read(entry.address)
            code = self.profile.register_map.at(entry.address).code_of(word)
            return code
        key = entry.key
        if key == "error_register":
            return self.error_register
        if key == "cycle_period_us":
            return self.profile.sync_period_us(self.store["sync_period_updates"])
        if key == "statusword":
            return self._statusword()
        if key == "mode_display":
            return self.store["mode"]
        return self.store[key]

    def _load_fits(self, key: str, value: int) -> bool:
        """The 70 % check with ``key`` set to ``value``."""
        store = dict(self.store)
        store[key] = value
        p = self.profile
        dividers = {t.number: store[f"tpdo{t.number}_transmission"] for t in p.tpdos if t.synchronous}
        valid = {("t", t.number): not store[f"tpdo{t.number}_cob_id"] & COB_ID_INVALID for t in p.tpdos}
        valid.update({("r", r.number): not store[f"rpdo{r.number}_cob_id"] & COB_ID_INVALID for r in p.rpdos})
        return cyclic_load_fits(p, store["sync_period_updates"], dividers, valid)

    def _write_local(self, entry, raw: int) -> SdoAbort | None:
        key = entry.key
        if key.endswith("_cob_id"):
            fixed = entry.default & ~COB_ID_INVALID
            if raw & ~COB_ID_INVALID != fixed:
                return SdoAbort.VALUE_RANGE
            if not self._load_fits(key, raw):
                return SdoAbort.VALUE_RANGE
        elif key.endswith("_transmission"):
            if raw & (raw - 1):
                return SdoAbort.VALUE_RANGE
            if not self._load_fits(key, raw):
                return SdoAbort.VALUE_RANGE
        elif key == "sync_period_updates":
            if not self._load_fits(key, raw):
                return SdoAbort.VALUE_RANGE
        elif key == "controlword":
            previous = self.store["controlword"]
            state = cia402_transition(self.cia402, decode_controlword(raw), previous, raw)
            if self.cia402 == Cia402State.FAULT and state == Cia402State.SWITCH_ON_DISABLED:
                if self.lost:
                    state = Cia402State.FAULT
                else:
                    self.top.write(self.profile.register_map["reaction_reset"].address, 1)
            self.cia402 = Cia402State(state)
        self.store[key] = raw
        if key == "producer_heartbeat":
            self.hb_count = 0
        elif key == "consumer_heartbeat":
            self.monitoring = False
            self.consumer_count = 0
        return None

    def _sdo(self, data: bytes) -> None:
        command, index, sub = data[0], data[1] | data[2] << 8, data[3]
        ccs = command >> 5
        if ccs == 4:                                           # the client aborts: nothing to answer
            return
        abort = None
        entry = self._by_index.get(index, {}).get(sub)
        if ccs not in (1, 2) or (ccs == 1 and not command & 0x02):
            abort = SdoAbort.BAD_COMMAND
        elif entry is None:
            abort = SdoAbort.NO_SUBINDEX if index in self._by_index else SdoAbort.NO_OBJECT
        elif ccs == 2:
            if not entry.readable:
                abort = SdoAbort.WRITE_ONLY
            else:
                value = self._read(entry)
                self._answer(bytes([0x43 | (4 - entry.size) << 2, data[1], data[2], sub])
                             + entry.bytes_of(value) + bytes(4 - entry.size))
                return
        elif not entry.writable:
            abort = SdoAbort.READ_ONLY
        elif command & 0x01 and 4 - (command >> 2 & 3) != entry.size:
            abort = SdoAbort.LENGTH_MISMATCH
        else:
            raw = entry.raw_of(data[4:])
            if raw > entry.high:
                abort = SdoAbort.VALUE_TOO_HIGH
            elif raw < entry.low:
                abort = SdoAbort.VALUE_TOO_LOW
            elif entry.where == REGISTER:
                status = self.top.write(entry.address, raw & 0xFFFFFFFF)
                abort = abort_of_status(status)
                if status == Status.OK and entry.address == self.profile.register_map["clear_flags"].address:
                    self.reported = [0, 0, 0]
            else:
                abort = self._write_local(entry, raw)
            if abort is None:
                self._answer(bytes([0x60, data[1], data[2], sub, 0, 0, 0, 0]))
                return
        self._answer(bytes([0x80, data[1], data[2], sub]) + int(abort).to_bytes(4, "little"))

    def _answer(self, data: bytes) -> None:
        self._send(SDO_TX_BASE + self.node_id, data)
