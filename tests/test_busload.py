"""Tests of protocol/busload.py: frame lengths, the per-message and total load, the node's 70 % check."""

from __future__ import annotations

import pytest

from protocol_support import device

from jointguard.protocol.busload import (bus_load, classical_frame_bits, cyclic_load_fits, fd_dlc_bytes,
                                         fd_frame_bits_us)


def _stuffed_bits(n: int) -> int:
    """Independent count: fields of a base frame, worst case one stuff bit per 4 bits after the first
    of the stuffed region (SOF .. CRC)."""
    fields = {"sof": 1, "id": 11, "rtr": 1, "ide": 1, "r0": 1, "dlc": 4, "data": 8 * n, "crc": 15}
    stuffed = sum(fields.values())
    tail = 1 + 1 + 1 + 7 + 3                 # CRC delimiter, ACK slot, ACK delimiter, EOF, intermission
    return stuffed + tail + (stuffed - 1) // 4


def test_classical_frame_lengths():
    assert classical_frame_bits(8) == 135 and classical_frame_bits(0) == 55 and classical_frame_bits(1) == 65
    assert [classical_frame_bits(n) for n in range(9)] == [_stuffed_bits(n) for n in range(9)]
    with pytest.raises(ValueError, match="9 data bytes"):
        classical_frame_bits(9)


def test_fd_frame_lengths():
    """64 bytes at 1/5 Mbit/s: 168.6 µs (design notes: 140-170 µs); DLC steps."""
    assert fd_frame_bits_us(64) == pytest.approx(168.6, abs=0.05)
    assert [fd_dlc_bytes(n) for n in (0, 8, 9, 13, 17, 33, 49)] == [0, 8, 12, 16, 20, 48, 64]
    assert fd_frame_bits_us(8) < fd_frame_bits_us(12) < fd_frame_bits_us(64)


@pytest.mark.parametrize("robot, sync_hz", [("paper-2r", 500.0), ("ur5", 250.0)])
def test_default_configurations_fit(robot, sync_hz):
    """The default SYNC rates (500 Hz for paper-2r, 250 Hz for ur5) stay under 60 % cyclic, 70 % total."""
    p = device(robot).profile
    report = bus_load(p)
    assert report["sync_hz"] == sync_hz and report["fits"]
    assert report["cyclic_percent"] <= 60 and report["total_percent"] <= 70
    # the sum of the messages is the total; one SYNC and every SYNC TPDO per period
    assert sum(m["percent"] for m in report["messages"]) == pytest.approx(report["total_percent"], abs=0.02)
    sync_tpdos = [t for t in p.tpdos if t.synchronous]
    expected = (55 + sum(classical_frame_bits(t.dlc) for t in sync_tpdos + p.csp_rpdos)) * sync_hz / 1e4
    assert report["cyclic_percent"] == pytest.approx(expected, abs=1e-3)
    # one period shorter does not fit the 60 % default
    assert bus_load(p, sync_period_updates=p.sync_period_updates - 1, heartbeats=False)["total_percent"] > 60


def test_six_joints_at_1khz_do_not_fit_classical_can():
    report = bus_load(device("ur5").profile, sync_hz=1000.0)
    assert not report["fits"] and report["total_percent"] > 200
    fd = bus_load(device("ur5").profile, sync_hz=1000.0, fd=True)
    assert fd["fits"] and fd["total_percent"] < 50


@pytest.mark.parametrize("robot", ["paper-2r", "ur5"])
def test_node_check_agrees_with_the_report(robot):
    """The node's integer check is the report's cyclic part <= 70 %, for periods, dividers and valid bits."""
    p = device(robot).profile
    sync_tpdos = [t.number for t in p.tpdos if t.synchronous]
    for updates in range(1, 12):
        for dividers in ({}, {sync_tpdos[0]: 2}, {k: 4 for k in sync_tpdos}):
            for valid in ({}, {("t", sync_tpdos[-1]): False}):
                report = bus_load(p, sync_period_updates=updates, dividers=dividers, valid=valid, heartbeats=False)
                assert cyclic_load_fits(p, updates, dividers, valid) == (report["cyclic_percent"] <= 70 + 1e-9), \
                    (updates, dividers, valid, report["cyclic_percent"])
