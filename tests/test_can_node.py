# amaranth: UnusedElaboratable=no
"""Tests of hdl/can_node.py: the gateware node against its bit-exact model (host_tools/bitexact_node.py).

Recorded frame streams (configuration by SDO, NMT, SYNC with dividers and the TPDOs, segment and
CSP RPDOs, the CiA 402 state machine, heartbeat producer and consumer with its loss, collision
events from the top's updates) run through the gateware in the Amaranth simulator and through
the model (``host_tools.node_sim``), the top being the bit-exact top in both: 0 mismatching
frames.  A few hypothesis examples of random frames on the gateware too, and the event latency.
"""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol_support import device, make_top, sdo_download, sdo_upload

from jointguard.hdl.can_node import CanNode
from jointguard.host_tools.node_sim import Script, run_hdl, run_model
from jointguard.protocol.messages import COB_ID_INVALID
from jointguard.protocol.registers import object_of

CLOCK_HZ = 200_000            # 200 clocks per millisecond: a short simulation
_MS = CLOCK_HZ // 1000


def _compare(robot, script, tail_cycles=2000):
    dev = device(robot)
    hdl = run_hdl(dev.profile, lambda: make_top(dev), CLOCK_HZ, script, tail_cycles=tail_cycles)
    model = run_model(dev.profile, lambda: make_top(dev), CLOCK_HZ, script, tail_cycles=tail_cycles)
    event = dev.profile.event_tpdo.cob_id

    def comparable(frames):               # the event's timestamp is the top's clock, not modelled
        return [(i, d[:4] if i == event else d) for i, d in frames]
    mismatches = sum(a != b for a, b in zip(comparable(hdl.frames), comparable(model.frames)))
    mismatches += abs(len(hdl.frames) - len(model.frames))
    return hdl, model, mismatches


def _at(ms: int, offset: int = 20) -> int:
    """A clock cycle after millisecond tick ``ms`` (the ticks are at cycles k·200 - 1); the
    gateware handles a frame in well under the 200 - ``offset`` cycles left, so a frame and a
    heartbeat are sent in the same order as by the model."""
    return ms * _MS + offset


def _slots(step: int = 30):
    """Cycles ``step`` apart, none in the last 60 or first 10 cycles of a millisecond."""
    cycle = 100
    while True:
        if 10 <= cycle % _MS <= _MS - 60:
            yield cycle
            cycle += step
        else:
            cycle += 1


def _sync_script() -> Script:
    """NMT, SYNCs at dividers 1 and 2, heartbeats, CiA 402 bring-up, segments, CSP, NMT stop/pre-op/reset."""
    dev = device("paper-2r")
    p = dev.profile
    rmap = dev.register_map
    s = Script()
    ms = 1
    def frame(can_id, data=b""):
        nonlocal ms
        s.frame(_at(ms), can_id, data)
        ms += 1
    frame(0x601, sdo_download(0x1017, 0, 2, 2))
    frame(0x601, sdo_download(0x1803, 2, 2, 1))                     # TPDO4 every 2nd SYNC
    frame(0x000, bytes([1, 0]))
    for k in range(3):
        s.update(_at(ms, 150), [10 * k, -5], [1000 + k, -2000], [256 * k, 0], [0, 0])
        frame(0x080)
    for command in (0x06, 0x07, 0x0F):
        frame(0x601, sdo_download(0x6040, 0, command, 2))
    frame(0x601, sdo_upload(0x6041, 0))
    for j in range(p.n_joints):
        rpdo = p.segment_rpdo(j)
        frame(rpdo.cob_id, (500 * (j + 1)).to_bytes(4, "little", signed=True) + (300).to_bytes(2, "little"))
        frame(0x601, sdo_upload(*object_of(rmap["segment_status"])))
    frame(0x601, sdo_download(0x6060, 0, 8, 1))
    for k in range(3):
        for rpdo in p.csp_rpdos:
            frame(rpdo.cob_id, b"".join((100 * k + j).to_bytes(4, "little", signed=True) for j in range(len(rpdo.entries))))
        frame(0x080)
        s.update(_at(ms, 150), [0, 0], [1000, -2000], [0, 0], [0, 0])
    frame(0x601, sdo_upload(*object_of(rmap["segment_status"])))
    frame(0x000, bytes([2, 1]))
    frame(0x080)
    frame(0x601, sdo_upload(0x1000, 0))
    frame(0x000, bytes([0x80, 0]))
    frame(0x601, sdo_upload(0x1000, 0))
    frame(0x000, bytes([0x81, 1]))
    ms += 3
    return s


def _heartbeat_script() -> Script:
    """Heartbeat loss and recovery, fault reset, collision events, sensor EMCYs, clear_flags."""
    dev = device("paper-2r")
    p = dev.profile
    rmap = dev.register_map
    s = Script()
    ms = 1
    def frame(can_id, data=b""):
        nonlocal ms
        s.frame(_at(ms), can_id, data)
        ms += 1
    frame(0x601, sdo_download(0x1016, 1, 0x7F << 16 | 4, 4))
    frame(0x000, bytes([1, 0]))
    frame(0x77F, b"\x05")
    ms += 6                                                         # lost after 4 ms
    s.update(_at(ms, 150), [0, 0], [0, 0], [0, 0], [0, 0])
    frame(0x601, sdo_upload(0x6041, 0))
    frame(0x77F, b"\x05")
    frame(0x601, sdo_download(0x6040, 0, 0x80, 2))
    frame(0x601, sdo_download(0x1016, 1, 0, 4))                     # consumer off
    frame(0x601, sdo_upload(0x6041, 0))
    for j in range(p.n_joints):
        for name in ("contact_threshold_nm", "collision_threshold_nm"):
            frame(0x601, sdo_download(*object_of(rmap[name, j]), rmap[name, j].min_code, 4))
    frame(0x601, sdo_download(*object_of(rmap["home_offset", 0]), 50_000, 4))
    for k in range(3):
        s.update(_at(ms, 150), [0, 0], [0, 0], [0, 0], [1, 2])        # saturated joint 0, stuck joint 1
        frame(0x77F, b"\x05")
    frame(0x601, sdo_download(*object_of(rmap["clear_flags"]), 1, 1))
    s.update(_at(ms, 150), [0, 0], [0, 0], [0, 0], [1, 0])
    frame(0x601, sdo_upload(0x6041, 0))
    return s


def test_configuration_stream():
    """Every object uploaded; downloads inside and outside the ranges, to ro/wo/const objects,
    unknown objects, bad commands, the bus-load refusals: 0 mismatches."""
    dev = device("paper-2r")
    p = dev.profile
    script = Script()
    slots = _slots()
    for (index, sub), entry in p.objects.items():
        script.frame(next(slots), 0x601, sdo_upload(index, sub))
        if entry.writable and entry.key != "controlword":
            for raw in (entry.high, entry.low, entry.high + 1, entry.low - 1, entry.default):
                if entry.key and entry.key.endswith("_cob_id"):
                    raw = entry.default | (COB_ID_INVALID if raw == entry.high else 0)
                script.frame(next(slots), 0x601, sdo_download(index, sub, raw, entry.size))
    for frame in (sdo_upload(0x5555, 0), sdo_upload(0x1018, 7), bytes([0x21, 0x17, 0x10, 0, 1, 0, 0, 0]),
                  sdo_download(0x1017, 0, 3, 4), sdo_download(0x3000, 0, 1, 2), sdo_download(0x1801, 2, 3, 1),
                  sdo_download(0x1801, 2, 4, 1), sdo_download(0x1801, 1, 0x123, 4), bytes([0x80, 0, 0, 0, 0, 0, 0, 0]),
                  sdo_download(0x1017, 0, 9, 2, size_indicated=False), sdo_upload(0x1017, 0), b"\x40\x00\x10"):
        script.frame(next(slots), 0x601, frame)
    hdl, model, mismatches = _compare("paper-2r", script, tail_cycles=200)
    assert len(hdl.frames) > 500 and mismatches == 0


def test_sync_segments_csp_and_power_states():
    """NMT start, SYNCs at dividers 1 and 2, heartbeats every 2 ms, the CiA 402 bring-up, segment
    RPDOs in mode 7, CSP setpoints in mode 8, NMT stop and pre-operational."""
    s = _sync_script()
    p = device("paper-2r").profile
    hdl, model, mismatches = _compare("paper-2r", s)
    assert mismatches == 0
    ids = [i for i, _ in hdl.frames]
    assert ids.count(0x701) >= 8 and p.tpdos[3].cob_id in ids
    assert ids.count(p.tpdos[1].cob_id) == ids.count(p.tpdos[3].cob_id) + 3   # divider 2 vs 1 (4 SYNCs vs 7)


def test_heartbeat_loss_and_collision_events():
    """The consumer starts at the master's first heartbeat, loses it (EMCY 0x8130, fault), recovers
    (EMCY 0x0000), fault reset; thresholds at their lowest give the event frames of the updates; a
    sensor flag gives its EMCY once until clear_flags."""
    s = _heartbeat_script()
    p = device("paper-2r").profile
    hdl, model, mismatches = _compare("paper-2r", s)
    assert mismatches == 0
    emcy = [d[:2] for i, d in hdl.frames if i == 0x81]
    assert emcy[:2] == [bytes([0x30, 0x81]), bytes([0, 0])]
    assert emcy.count(bytes([0x03, 0xFF])) == 2 and emcy.count(bytes([0x02, 0xFF])) == 1
    assert hdl.faults[0] and not hdl.faults[-1]
    events = [d for i, d in hdl.frames if i == p.event_tpdo.cob_id]
    assert len(events) >= 2 and max(hdl.event_latency) <= 2


@pytest.mark.slow
def test_ur5_sync_stream():
    """The six-joint node: SYNC TPDOs, CSP of six joints (about 30 register transactions a SYNC)."""
    dev = device("ur5")
    p = dev.profile
    s = Script()
    s.frame(_at(1), 0x000, bytes([1, 0]))
    for command, ms in ((0x06, 2), (0x07, 3), (0x0F, 4)):
        s.frame(_at(ms), 0x601, sdo_download(0x6040, 0, command, 2))
    s.frame(_at(5), 0x601, sdo_download(0x6060, 0, 8, 1))
    for k in range(4):                          # a SYNC of six joints takes about 200 cycles: 1 ms to itself
        for rpdo in p.csp_rpdos:
            s.frame(_at(6 + 3 * k, 10 + 20 * rpdo.number), rpdo.cob_id, bytes(8))
        s.frame(_at(7 + 3 * k), 0x080)
        s.update(_at(8 + 3 * k, 100), [k] * 6, [100 * k] * 6, [0] * 6, [0] * 6)
    hdl, model, mismatches = _compare("ur5", s)
    assert mismatches == 0 and len(hdl.frames) > 4 * 14


def test_load_check_over_periods_and_pdo_settings():
    """Bus-load checked writes (0x3000, TPDO valid bits and transmission types, a CSP RPDO's valid
    bit) around the shortest SYNC periods: the gateware's incremental sum and its table of short
    periods refuse and accept exactly as the model (protocol.busload.cyclic_load_fits), and 0x1006
    follows 0x3000."""
    p = device("paper-2r").profile
    where = {e.key: (i, sub) for (i, sub), e in p.objects.items() if e.key}
    script = Script()
    slots = _slots(step=40)

    def write(key, raw, size):
        script.frame(next(slots), 0x601, sdo_download(*where[key], raw, size))
        script.frame(next(slots), 0x601, sdo_upload(0x1006, 0))

    def cob(key, valid):
        return p.objects[where[key]].default & ~COB_ID_INVALID | (0 if valid else COB_ID_INVALID)
    t2, t3, t4 = (f"tpdo{t.number}" for t in p.tpdos[1:4])
    rpdo = f"rpdo{p.csp_rpdos[0].number}_cob_id"
    for period in (1, 2, 3):
        write("sync_period_updates", period, 2)
    write(f"{t2}_cob_id", cob(f"{t2}_cob_id", False), 4)
    write(f"{t3}_cob_id", cob(f"{t3}_cob_id", False), 4)
    write("sync_period_updates", 1, 2)
    write(f"{t4}_transmission", 4, 1)
    write(rpdo, cob(rpdo, False), 4)
    write("sync_period_updates", 1, 2)
    write(f"{t2}_cob_id", cob(f"{t2}_cob_id", True), 4)
    write(f"{t4}_transmission", 1, 1)
    write(rpdo, cob(rpdo, True), 4)
    write("sync_period_updates", 3, 2)
    write(f"{t2}_cob_id", cob(f"{t2}_cob_id", True), 4)
    write(f"{t4}_transmission", 1, 1)
    hdl, model, mismatches = _compare("paper-2r", script, tail_cycles=200)
    assert mismatches == 0
    answers = [d for i, d in hdl.frames if i == 0x581 and d[0] in (0x60, 0x80)]
    refused = [d for d in answers if d[0] == 0x80]
    assert refused and all(d[4:] == (0x06090030).to_bytes(4, "little") for d in refused)
    assert len(answers) - len(refused) >= 6


@settings(max_examples=4, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([0x000, 0x080, 0x601, 0x77F, 0x201, 0x202, 0x203, 0x301, 0x123]),
                          st.binary(min_size=0, max_size=8)), min_size=5, max_size=25))
def test_random_frames_gateware_equals_model(stream):
    """Random frames (mostly to the node's own IDs) through both: the same answers, no hang."""
    s = Script()
    for k, (can_id, data) in enumerate(stream):
        if can_id == 0x601 and len(data) < 8:
            data = data.ljust(8, b"\0")
        s.frame(_at(k + 1), can_id, data)
    hdl, model, mismatches = _compare("paper-2r", s, tail_cycles=500)
    assert mismatches == 0


def test_parameters_checked():
    p = device("paper-2r").profile
    with pytest.raises(ValueError, match="clock_hz"):
        CanNode(p, 1_500)
    with pytest.raises(ValueError, match="rx_depth"):
        CanNode(p, CLOCK_HZ, rx_depth=1)


@pytest.mark.slow
@pytest.mark.parametrize("builder", [_sync_script, _heartbeat_script], ids=["sync", "heartbeat"])
def test_icarus_equals_model(builder, tmp_path):
    """The same streams on the node's Verilog in Icarus (cocotb, ``tests/cocotb_node.py``): 0 mismatches."""
    import json

    from cocotb_support import icarus_available, run_cocotb

    from jointguard.host_tools.export import write_verilog

    if not icarus_available():
        pytest.skip("Icarus Verilog (iverilog, vvp) is not installed")
    dev = device("paper-2r")
    script = builder()
    tail = 2000
    path = write_verilog(CanNode(dev.profile, CLOCK_HZ), tmp_path / "can_node.v", "can_node")
    items = [[cycle, kind, [payload[0], payload[1].hex()] if kind == "frame" else payload]
             for cycle, kind, payload in script.items]
    results, _ = run_cocotb(path, "can_node", "cocotb_node",
                            {"robot": "paper-2r", "clock_hz": CLOCK_HZ, "tail_cycles": tail,
                             "script": json.dumps(items)}, tmp_path / "run")
    got = [(int(i), int(d).to_bytes(8, "little")[:int(n)]) for i, n, d in
           zip(results["ids"], results["dlc"], results["data"])]
    model = run_model(dev.profile, lambda: make_top(dev), CLOCK_HZ, script, tail_cycles=tail)
    event = dev.profile.event_tpdo.cob_id

    def comparable(frames):
        return [(i, d[:4] if i == event else d) for i, d in frames]
    assert comparable(got) == comparable(model.frames)
