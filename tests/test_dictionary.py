"""Tests of protocol/dictionary.py: the object dictionary and the PDO layouts built from a robot's register map."""

from __future__ import annotations

import pytest

from protocol_support import device

from jointguard.protocol.dictionary import CONSTANT, LOCAL, REGISTER, device_profile
from jointguard.protocol.messages import SDO_RX_BASE, SDO_TX_BASE
from jointguard.protocol.registers import object_of

ROBOTS = ("paper-2r", "ur5")


@pytest.mark.parametrize("robot", ROBOTS)
def test_every_register_is_an_object(robot):
    """Index 0x2000 + block, sub-index joint + 1, type by width and sign, range, default, access, scaling."""
    dev = device(robot)
    p = dev.profile
    for reg in dev.register_map:
        entry = p.entry(*object_of(reg))
        assert entry.where == REGISTER and entry.address == reg.address
        assert entry.bits == (8 if reg.width <= 8 else 16 if reg.width <= 16 else 32) and entry.signed == reg.signed
        assert entry.access == reg.access and entry.default == reg.reset_code and entry.unit == reg.unit
        assert entry.frac_bits == reg.frac_bits
        if reg.writable:
            assert (entry.low, entry.high) == (reg.min_code, reg.max_code)
        if reg.joint is not None:
            assert p.entry(entry.index, 0).default == dev.register_map.n_joints
    registers = sum(1 for e in p.objects.values() if e.where == REGISTER)
    assert registers == dev.register_map.size


@pytest.mark.parametrize("robot", ROBOTS)
def test_pdo_layouts(robot):
    """PDOs fit 8 bytes, map existing mappable objects in order with no gaps, and every COB-ID of the
    node (PDOs, SDO, EMCY, heartbeat) is distinct."""
    p = device(robot).profile
    n = p.n_joints
    assert len(p.tpdos) == 1 + 2 * n + 1 + (n + 7) // 8 and len(p.rpdos) == n + (n + 1) // 2
    ids = [SDO_RX_BASE + p.node_id, SDO_TX_BASE + p.node_id, 0x80 + p.node_id, 0x700 + p.node_id, 0x80, 0]
    for pdo in p.tpdos + p.rpdos:
        assert 1 <= pdo.dlc <= 8
        assert pdo.offsets() == [sum(pdo.sizes[:k]) for k in range(len(pdo.sizes))]
        for k, ((index, sub), size) in enumerate(zip(pdo.entries, pdo.sizes), 1):
            entry = p.entry(index, sub)
            assert entry.pdo_mappable and entry.size == size
            assert p.entry(pdo.mapping_index, k).default == index << 16 | sub << 8 | 8 * size
        assert p.entry(pdo.communication_index, 1).default & 0x7FF == pdo.cob_id
        ids.append(pdo.cob_id)
    assert len(ids) == len(set(ids))
    assert p.event_tpdo.cob_id == 0x180 + p.node_id
    assert min(t.cob_id for t in p.tpdos) == p.event_tpdo.cob_id


def test_local_objects_and_defaults():
    p = device("paper-2r").profile
    assert p.entry(0x1000).default == 0x00020192 and p.entry(0x1000).where == CONSTANT
    assert p.entry(0x1017).where == LOCAL and p.entry(0x1017).writable
    assert p.entry(0x1018, 2).default == 0x4A470001
    assert p.entry(0x1006).default == p.sync_period_updates * 1000
    assert p.entry(0x3000).default == p.sync_period_updates


def test_node_id_and_rate_checks():
    dev = device("ur5")
    with pytest.raises(ValueError, match="node-ID 126"):
        device_profile(dev.register_map, update_hz=1000, node_id=126)
    with pytest.raises(ValueError, match="update_hz"):
        device_profile(dev.register_map, update_hz=0)
    moved = device_profile(dev.register_map, update_hz=1000, node_id=10)
    assert moved.event_tpdo.cob_id == 0x18A and moved.entry(0x1014).default == 0x8A
