"""Shared set-up of the CAN protocol and node tests: one device (profile, register map, compiled
observer) per robot, built once per test session (``host_tools.protocol_export.robot_device``)."""

from __future__ import annotations

import functools

from jointguard.host_tools.bitexact_top import BitExactTop
from jointguard.host_tools.protocol_export import robot_device


@functools.lru_cache(maxsize=None)
def device(robot_name: str, clock_hz: int = 50_000_000):
    """The robot's :class:`RobotDevice` (cached: treat it as read-only)."""
    return robot_device(robot_name, clock_hz=clock_hz)


def make_top(dev):
    """A fresh bit-exact top of ``dev``."""
    return BitExactTop(dev.program, dev.control, dev.register_map)


def sdo_upload(index: int, sub: int) -> bytes:
    return bytes([0x40, index & 0xFF, index >> 8, sub, 0, 0, 0, 0])


def sdo_download(index: int, sub: int, raw: int, size: int, size_indicated: bool = True) -> bytes:
    command = 0x23 | (4 - size) << 2 if size_indicated else 0x22
    return bytes([command, index & 0xFF, index >> 8, sub]) + (raw & ((1 << 8 * size) - 1)).to_bytes(size, "little") \
        + bytes(4 - size)
