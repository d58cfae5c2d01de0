"""Tests of host_tools/bitexact_node.py: the node's model with the ``canopen`` package as the master.

On a python-can ``virtual`` bus (``host_tools.node_bus.NodeOnBus`` pumps frames to the model) a
``canopen.RemoteNode`` built from the generated EDS reads every object, writes every writable one
and reads it back, gets every refusal's abort code, reads the TPDO mappings and receives the
TPDOs of a SYNC; the bus is recorded in candump format by python-can and decoded with the DBC by
cantools.  Without a bus: heartbeat loss → the fault reaction within the timeout plus one update;
collision event frames; fuzzing (hypothesis) with random frames.
"""

from __future__ import annotations

import itertools
import threading

import can
import canopen
import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol_support import device, make_top, sdo_download, sdo_upload

from jointguard.hdl.isa import Opcode
from jointguard.host_tools.bitexact_node import BitExactNode
from jointguard.host_tools.node_bus import NodeOnBus
from jointguard.protocol.device_files import dbc_text, eds_text
from jointguard.protocol.dictionary import COMPUTED_KEYS, REGISTER
from jointguard.protocol.messages import COB_ID_INVALID, Cia402State, NmtState, SdoAbort
from jointguard.protocol.registers import REACTION_LEVELS, REACTION_NAMES, object_of

CLOCK_HZ = 1_000_000          # 1000 clocks per millisecond
_channels = itertools.count()


@pytest.fixture
def master(tmp_path):
    """``(remote node, network, node model, adapter, log path, stop recording)`` on a fresh virtual
    channel; the bus is recorded (candump format) into the log path until ``stop recording()``."""
    dev = device("paper-2r")
    model = BitExactNode(dev.profile, make_top(dev), CLOCK_HZ)
    channel = f"test-node-{next(_channels)}"
    eds = tmp_path / "paper_2r.eds"
    eds.write_text(eds_text(dev.profile))
    log = tmp_path / "bus.log"
    node_bus = can.Bus(interface="virtual", channel=channel)
    record_bus = can.Bus(interface="virtual", channel=channel)
    writer = can.Logger(str(log))
    recorder = can.Notifier(record_bus, [writer], timeout=0.01)
    stopped = []

    def stop_recording():
        if not stopped:
            recorder.stop()
            writer.stop()
            stopped.append(True)
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    with NodeOnBus(model, node_bus) as adapter:
        remote = canopen.RemoteNode(1, str(eds))
        network.add_node(remote)
        yield remote, network, model, adapter, log, stop_recording
        assert adapter.errors == []
    network.disconnect()
    stop_recording()
    node_bus.shutdown()
    record_bus.shutdown()


def _sdo(remote, entry):
    obj = remote.sdo[entry.index]
    return obj if entry.parent is None else obj[entry.subindex]


def _expected(model, entry):
    if entry.where == REGISTER:
        return model.profile.register_map.at(entry.address).code_of(model.top.read(entry.address)[1])
    return entry.default


def _other_value(entry, current):
    for value in (entry.high, entry.low, (entry.low + entry.high) // 2):
        if value != current:
            return value
    return current


def test_canopen_reads_and_writes_every_object(master):
    """Every readable object reads its value; every writable one takes a new value inside its
    range, reads it back, and takes the old one again (the node's own protocol objects with the
    values they accept)."""
    remote, network, model, adapter, log, stop_recording = master
    p = model.profile
    special = {}
    for entry in p.objects.values():
        if not entry.readable or entry.volatile or entry.key in COMPUTED_KEYS:
            continue
        assert _sdo(remote, entry).raw == _expected(model, entry), (hex(entry.index), entry.subindex, entry.name)
    written = 0
    for entry in p.objects.values():
        if not entry.writable:
            continue
        var = _sdo(remote, entry)
        key = entry.key or ""
        if key.endswith("_cob_id"):
            values = (entry.default | COB_ID_INVALID, entry.default)
        elif key.endswith("_transmission"):
            values = (2, 1)
        elif key == "sync_period_updates":
            values = (entry.default + 1, entry.default)
        elif key == "controlword" or entry.name.startswith("segment_duration"):
            special[key or entry.name] = entry
            continue
        else:
            before = var.raw if entry.readable else None
            values = (_other_value(entry, before if before is not None else entry.default),)
            values += (before,) if before is not None else ()
        for value in values:
            var.raw = value
            if entry.readable:
                assert var.raw == value, (hex(entry.index), entry.subindex, entry.name, value)
            written += 1
    assert written > 100
    # the power state machine through the controlword
    statusword = remote.sdo[0x6041]
    for command, pattern in ((0x06, 0x21), (0x07, 0x23), (0x0F, 0x27)):
        remote.sdo[0x6040].raw = command
        assert statusword.raw & 0x6F == pattern
    assert model.cia402 == Cia402State.OPERATION_ENABLED


def _abort(call) -> int:
    with pytest.raises(canopen.SdoAbortedError) as info:
        call()
    return info.value.code


def test_every_refusal_answers_its_abort_code(master):
    """Refusals leave the value unchanged and answer the CiA 301 code."""
    remote, network, model, adapter, log, stop_recording = master
    rmap = model.profile.register_map
    sdo = remote.sdo

    def write(index, sub, value):
        def go():
            (sdo[index] if sub is None else sdo[index][sub]).raw = value
        return go

    kp = sdo[0x2020][1]
    before = kp.raw
    assert _abort(write(0x2050, 1, 5)) == SdoAbort.READ_ONLY                       # telemetry is ro
    assert _abort(write(0x1000, None, 5)) == SdoAbort.READ_ONLY                    # a constant
    assert _abort(lambda: sdo[0x2040].raw) == SdoAbort.WRITE_ONLY                   # a command
    reaction = rmap["contact_reaction"]
    assert _abort(write(*object_of(reaction)[:1], None, reaction.max_code + 1)) == SdoAbort.VALUE_TOO_HIGH
    limit = rmap["acceleration_limit", 0]
    assert _abort(write(object_of(limit)[0], 1, limit.min_code - 1)) == SdoAbort.VALUE_TOO_LOW
    assert _abort(lambda: sdo.upload(0x5555, 0)) == SdoAbort.NO_OBJECT
    assert _abort(lambda: sdo.upload(0x1018, 9)) == SdoAbort.NO_SUBINDEX
    duration = rmap["segment_duration", 0]
    assert _abort(write(object_of(duration)[0], 1, 0)) == SdoAbort.VALUE_RANGE     # the trajectory refuses
    assert _abort(write(0x3000, None, 1)) == SdoAbort.VALUE_RANGE                  # 94 % bus load
    assert _abort(write(0x1801, 2, 3)) == SdoAbort.VALUE_RANGE                     # not a power of two
    assert _abort(write(0x1801, 1, 0x123)) == SdoAbort.VALUE_RANGE                 # not its COB-ID
    assert sdo[0x3000].raw == model.profile.sync_period_updates and sdo[0x1801][2].raw == 1
    assert kp.raw == before
    # a full segment queue: the device cannot take it now
    target = object_of(rmap["segment_target", 0])[0]
    sdo[target][1].raw = 0
    codes = set()
    for _ in range(40):
        try:
            sdo[object_of(duration)[0]][1].raw = 2000
        except canopen.SdoAbortedError as exc:
            codes.add(exc.code)
            break
    assert codes == {SdoAbort.DEVICE_STATE}
    # raw frames: a segmented download, a block upload (not supported), a size that is not the
    # object's; a client's abort is not answered
    answers = []
    network.subscribe(0x581, lambda can_id, data, timestamp: answers.append(bytes(data)))
    for frame in (bytes([0x21, 0x17, 0x10, 0, 4, 0, 0, 0]), bytes([0xA0, 0x17, 0x10, 0, 0, 0, 0, 0]),
                  sdo_download(0x1017, 0, 5, 4), bytes([0x80, 0x17, 0x10, 0, 0, 0, 0, 0])):
        network.send_message(0x601, frame)
    _wait(lambda: len(answers) >= 3, "3 SDO answers")
    assert [int.from_bytes(a[4:], "little") for a in answers] == [SdoAbort.BAD_COMMAND, SdoAbort.BAD_COMMAND,
                                                                  SdoAbort.LENGTH_MISMATCH]
    assert all(a[0] == 0x80 for a in answers)


def _wait(condition, what: str, timeout_s: float = 2.0) -> None:
    """Until ``condition()`` holds (frames cross the bus in the notifiers' threads)."""
    pause = threading.Event()
    for _ in range(int(timeout_s / 0.01)):
        if condition():
            return
        pause.wait(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def test_tpdos_mapped_received_and_decoded_from_the_log(master):
    """canopen reads the TPDO mappings, the node sends them at a SYNC with the registers' values,
    and cantools decodes the recorded candump log with the DBC to the same values."""
    remote, network, model, adapter, log, stop_recording = master
    p = model.profile
    remote.tpdo.read()
    remote.rpdo.read()
    assert [m.cob_id for m in remote.tpdo.map.values()] == [t.cob_id for t in p.tpdos]
    assert [m.trans_type for m in remote.tpdo.map.values()] == [t.transmission for t in p.tpdos]
    adapter.update([100, -200], [1234, -5678], [512, -256], [0, 0])
    remote.nmt.state = "OPERATIONAL"
    _wait(lambda: model.nmt == NmtState.OPERATIONAL, "operational")
    received = {}
    for number, pdo_map in remote.tpdo.map.items():
        pdo_map.add_callback(lambda m: received.setdefault(m.cob_id, {v.od.name: v.raw for v in m.map}))
    network.sync.transmit()
    sync_tpdos = [t for t in p.tpdos if t.synchronous]
    _wait(lambda: len(received) >= len(sync_tpdos), "the SYNC TPDOs")
    for t in sync_tpdos:
        for index, sub in t.entries:
            entry = p.entry(index, sub)
            want = model._read(entry)
            assert received[t.cob_id][entry.name] == want, (t.name, entry.name)
    assert received[p.tpdos[1].cob_id]["position_1"] == 1234
    stop_recording()
    db = cantools.database.load_string(dbc_text(p), "dbc")
    parser = cantools.logreader.Parser()
    decoded = {}
    for line in log.read_text().splitlines():
        frame = parser.parse(line)
        if frame is not None and frame.frame_id in {t.cob_id for t in sync_tpdos}:
            decoded[frame.frame_id] = db.decode_message(frame.frame_id, frame.data, decode_choices=False)
    assert set(decoded) == {t.cob_id for t in sync_tpdos}
    for t in sync_tpdos:
        for index, sub in t.entries:
            entry = p.entry(index, sub)
            assert decoded[t.cob_id][entry.name] == pytest.approx(received[t.cob_id][entry.name] * 2.0 ** -entry.frac_bits)


# ----------------------------------------------------------------------------- without a bus
def _node(robot="paper-2r"):
    dev = device(robot)
    node = BitExactNode(dev.profile, make_top(dev), CLOCK_HZ)
    assert node.take() == [(0x701, b"\x00")]
    return node


def _write(node, entry, raw):
    node.receive(0x601, sdo_download(entry.index, entry.subindex, raw, entry.size))
    answer = node.take()[-1]
    assert answer[0] == 0x581
    return answer[1]


def test_heartbeat_loss_enters_the_fault_reaction_within_timeout_plus_one_update():
    """Consumer 0x1016 = master 0x7F, 5 ms; monitoring starts at the first heartbeat; more than 5 ms later:
    EMCY 0x8130, ``fault``; the top's fault reaction at the next update; a heartbeat again: EMCY
    0x0000; fault reset → switch-on disabled and reaction reset."""
    node = _node()
    p = node.profile
    assert _write(node, p.entry(0x1016, 1), 0x7F << 16 | 5)[0] == 0x60
    node.advance(20 * 1000)                               # not monitoring yet
    assert not node.fault and not [f for f in node.take() if f[0] == 0x81]
    node.receive(0x77F, b"\x05")
    node.advance(5000)
    assert not node.fault
    node.advance(1000)
    assert node.fault and node.cia402 == Cia402State.FAULT_REACTION_ACTIVE
    emcy = [f for f in node.take() if f[0] == 0x81]
    assert emcy == [(0x81, bytes([0x30, 0x81, 0x11, 0x7F, 0, 0, 0, 0]))]
    out = node.update([0, 0], [0, 0], [0, 0])             # the next update: at most 1 ms later
    fault_reaction = p.register_map["fault_reaction"].reset_code
    assert (out.reaction, REACTION_LEVELS[out.reaction_level]) == (fault_reaction, "fault")
    assert REACTION_NAMES[fault_reaction] == "stop" and node.cia402 == Cia402State.FAULT
    node.receive(0x77F, b"\x05")
    assert node.take() == [(0x81, bytes([0, 0, 0, 0, 0, 0, 0, 0]))]
    assert node.cia402 == Cia402State.FAULT and node.fault
    assert _write(node, p.entry(0x6040), 0x80)[0] == 0x60
    assert node.cia402 == Cia402State.SWITCH_ON_DISABLED and not node.fault
    out = node.update([0, 0], [0, 0], [0, 0])
    assert out.reaction == 0


def test_collision_event_frames():
    """Thresholds at their lowest: one event frame per flag in the order the program sets them
    (contact then collision), mask, level and joint; the statusword shows the reaction."""
    node = _node()
    p = node.profile
    rmap = p.register_map
    for j in range(p.n_joints):
        for name in ("contact_threshold_nm", "collision_threshold_nm"):
            assert _write(node, p.entry(*object_of(rmap[name, j])), rmap[name, j].min_code)[0] == 0x60
    assert _write(node, p.entry(*object_of(rmap["home_offset", 0])), 50_000)[0] == 0x60
    node.receive(0x000, bytes([1, 1]))
    order = [ins.flag for ins in node.top.program.instructions if ins.op == Opcode.CMP]
    expected, flags = [], 0
    for _ in range(3):
        before = node.top.observer.flags
        node.advance(1000)
        node.update([0, 0], [0, 0], [0, 0])
        risen = node.top.observer.flags & ~before
        for f in order:
            if risen >> f & 1:
                flags |= 1 << f
                level = 1 + (f & 1)
                mask = sum((flags >> (2 * j + level - 1) & 1) << j for j in range(p.n_joints))
                expected.append((mask, level, f // 2))
    events = [d for can_id, d in node.take() if can_id == p.event_tpdo.cob_id]
    decoded = [(int.from_bytes(d[0:2], "little"), d[2], d[3]) for d in events]
    assert len(decoded) >= 2 and {level for _, level, _ in decoded} == {1, 2}
    assert decoded == expected
    assert [int.from_bytes(d[4:8], "little") for d in events] == sorted(int.from_bytes(d[4:8], "little") for d in events)
    statusword = node._read(p.entry(0x6041))
    assert statusword >> 8 & 1 and statusword >> 14 == 2


# ----------------------------------------------------------------------------- fuzz
_CONFIG_KEYS_EXCLUDED = ("event_", "error_code", "csp_target")


def _configuration(node):
    store = {k: v for k, v in node.store.items() if not k.startswith(_CONFIG_KEYS_EXCLUDED)}
    registers = {r.address: node.top.read(r.address) for r in node.profile.register_map
                 if r.access == "rw"}
    return store, registers


frames = st.tuples(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(frames, min_size=1, max_size=30))
def test_random_frames_never_crash_nor_change_the_configuration(stream):
    """Random IDs, lengths and payloads (SDO downloads to the node and NMT resets left out): no
    exception, the configuration (the node's objects, every rw register) unchanged."""
    node = _node()
    before = _configuration(node)
    for can_id, data in stream:
        if can_id == 0x601 and data and data[0] >> 5 == 1:
            continue
        if can_id == 0 and data[:1] in (b"\x81", b"\x82"):
            continue
        node.receive(can_id, data)
        node.advance(137)
    assert _configuration(node) == before


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_only_valid_sdo_writes_change_the_configuration(data):
    """An SDO download to one object: accepted → that object reads the value and nothing else
    changed; refused → nothing changed."""
    node = _node()
    p = node.profile
    writable = [e for e in p.objects.values() if e.writable and e.key != "controlword"
                and not e.name.startswith("segment_duration")]
    entry = data.draw(st.sampled_from(writable))
    low, high = (-(1 << (entry.bits - 1)), (1 << (entry.bits - 1)) - 1) if entry.signed else (0, (1 << entry.bits) - 1)
    raw = data.draw(st.integers(low, high))
    before = _configuration(node)
    answer = _write(node, entry, raw)
    after = _configuration(node)
    if answer[0] == 0x80:
        assert after == before
        return
    changed = {k for k in before[0] if before[0][k] != after[0][k]} | \
              {a for a in before[1] if before[1][a] != after[1][a]}
    assert changed <= {entry.key, entry.address}
    if entry.readable:
        node.receive(0x601, sdo_upload(entry.index, entry.subindex))
        back = node.take()[-1][1]
        assert entry.raw_of(back[4:]) == raw


def test_pdo_packing_is_bytes_of_and_refuses_an_odd_size():
    """Each TPDO's payload is its entries' ``bytes_of`` of the values the node reads, in frame
    order; an entry that is not 1, 2, 4 or 8 whole bytes is refused at construction, naming it."""
    from types import SimpleNamespace
    dev = device("paper-2r")
    node = BitExactNode(dev.profile, make_top(dev), CLOCK_HZ)
    for k in range(5):            # non-zero, signed values in the mapped registers
        node.update([300 - 200 * k, -150 * k], [1000 * k - 2500, 40_000 - 700 * k], [9000 * k - 20_000, -3000 * k])
    values = [node._read(dev.profile.entry(i, s)) for pdo in dev.profile.tpdos for i, s in pdo.entries]
    assert any(v < 0 for v in values) and sum(v != 0 for v in values) >= 8
    for pdo in (*dev.profile.tpdos, dev.profile.event_tpdo):
        entries = [dev.profile.entry(i, s) for i, s in pdo.entries]
        expected = b"".join(e.bytes_of(node._read(e)) for e in entries)
        assert node._pdo_payload(pdo) == expected and len(expected) == pdo.dlc
    odd = SimpleNamespace(index=0x2050, subindex=1, bits=12, size=1, where=REGISTER, address=0)
    with pytest.raises(ValueError, match=r"object 0x2050\.1: 12 bits in 1 bytes; expected a PDO entry of 1, 2, 4 or 8"):
        node._packer([odd])
