"""Tests of protocol/device_files.py: the EDS read back by canopen, the DBC read by cantools, the packing JSON."""

from __future__ import annotations

import io
import json

import cantools
import canopen
import pytest

from protocol_support import device

from jointguard.protocol.device_files import dbc_database, dbc_text, eds_text, packing_json

ROBOTS = ("paper-2r", "ur5")


def _import(text: str, node_id: int = 1):
    source = io.StringIO(text)
    source.name = "node.eds"
    return canopen.import_od(source, node_id)


@pytest.mark.parametrize("robot", ROBOTS)
def test_eds_round_trip(robot):
    """Every object of the profile is in the EDS canopen reads, with its type, access, default,
    range and scaling."""
    p = device(robot).profile
    od = _import(eds_text(p))
    for (index, sub), entry in p.objects.items():
        obj = od[index]
        var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[sub]
        assert (var.index, var.subindex) == (index, sub)
        assert var.data_type == entry.data_type and var.access_type == entry.access
        assert var.default == entry.default, (hex(index), sub)
        assert var.pdo_mappable == entry.pdo_mappable
        if entry.writable:
            assert (var.min, var.max) == (entry.low, entry.high)
        if entry.frac_bits:
            assert var.factor == 2.0 ** -entry.frac_bits
        assert var.unit == entry.unit
    assert sorted(od.keys()) == p.indices()
    assert eds_text(p) == eds_text(p)                   # no dates or other run-dependent content


@pytest.mark.parametrize("robot", ROBOTS)
def test_dbc_frames(robot):
    """The DBC has every PDO with its COB-ID and length, SYNC, EMCY, heartbeat, NMT; it loads back
    and decodes a frame to the scaled values."""
    p = device(robot).profile
    db = cantools.database.load_string(dbc_text(p), "dbc")
    for pdo in p.tpdos + p.rpdos:
        message = db.get_message_by_frame_id(pdo.cob_id)
        assert message.length == pdo.dlc and len(message.signals) == len(pdo.entries)
    for frame_id in (0x000, 0x080, 0x080 + p.node_id, 0x700 + p.node_id):
        db.get_message_by_frame_id(frame_id)
    state = p.tpdos[1]                        # joint 1: position (counts), velocity (Q23.8 counts/s)
    data = (-1000).to_bytes(4, "little", signed=True) + (3 * 256 + 128).to_bytes(4, "little", signed=True)
    decoded = db.decode_message(state.cob_id, data)
    assert decoded == {"position_1": -1000, "velocity_1": 3.5}
    assert dbc_database(p).get_message_by_name("EMCY").length == 8


def test_packing_json():
    p = device("paper-2r").profile
    data = json.loads(packing_json(p))
    assert data["format"] == "jointguard-pdo-packing" and len(data["tpdos"]) == len(p.tpdos)
    event = data["tpdos"][0]
    assert event["cob_id"] == 0x181 and [e["offset"] for e in event["entries"]] == [0, 2, 3, 4]
