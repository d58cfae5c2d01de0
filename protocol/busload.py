"""Bus load of the node's message set: worst-case frame lengths, per message and total, classical CAN and CAN FD.

Owns the frame-length formulas, :func:`bus_load` (the report the ``jointguard bus load``
command prints), :func:`cyclic_load_fits` (the 70 % rule the node's configuration check
applies, in integers, as the gateware computes it) and the default SYNC period of a profile.
It imports only ``protocol``.

Frame lengths (worst-case bit stuffing, 11-bit identifiers)
-----------------------------------------------------------
Classical CAN, ``n`` data bytes: 47 + 8n bits of frame (SOF, 11-bit ID, RTR, IDE, r0, DLC,
data, 15-bit CRC, CRC delimiter, ACK slot and delimiter, 7-bit EOF, 3-bit intermission), of
which the 34 + 8n bits from SOF to the end of the CRC are stuffed: at worst one stuff bit per 4
after the first, ``(34 + 8n - 1) // 4``.  So ``8n + 47 + (8n + 33) // 4`` bits: 135 for 8
bytes, 55 for 0 (SYNC), 65 for 1 (heartbeat).

CAN FD (ISO 11898-1:2015), arbitration at 1 Mbit/s, data phase at 5 Mbit/s (bit-rate switch):
at the nominal rate SOF, ID, RRS, IDE, FDF, res, BRS (17 bits, + 4 stuff bits worst case) and
CRC delimiter, ACK, ACK delimiter, EOF, intermission (12 bits); at the data rate ESI, DLC,
data (5 + 8n bits, + ``(5 + 8n) // 4`` dynamic stuff bits), the stuff count (4 bits + 1 fixed
stuff bit) and the CRC (17 bits for n <= 16, else 21; one fixed stuff bit per 4: 5 or 6).  A
64-byte frame: 33 µs + 678 bits / 5 Mbit/s = 168.6 µs.  The node's gateware speaks classical
CAN; the FD figures are for the same signals packed into FD frames (``fd_packing``: each SYNC's
TPDOs, and each SYNC's RPDOs, concatenated into frames of at most 64 bytes) — what an FD node
would need.

Load: ``bits per second / bit rate``.  What counts: every SYNC period the SYNC frame, each
valid SYNC TPDO every ``transmission type`` SYNCs, each valid CSP RPDO (synchronous: one per
SYNC); the node's and the master's heartbeats at the producer period.  The node's check
(:func:`cyclic_load_fits`) has the same cyclic part and leaves out the heartbeats (their
period is not the SYNC's; at 100 ms they add 0.13 %).  Event frames (collision event, EMCY),
SDO and segment RPDOs are bursts, listed with rate 0; the 70 % ceiling leaves room for them.
"""

from __future__ import annotations

import math

__all__ = ["classical_frame_bits", "fd_frame_bits_us", "fd_dlc_bytes", "bus_load", "cyclic_load_fits",
           "default_sync_period", "LOAD_LIMIT_PERCENT", "CLASSICAL_BIT_RATE", "FD_NOMINAL_BIT_RATE",
           "FD_DATA_BIT_RATE", "BusLoadError"]

LOAD_LIMIT_PERCENT = 70
CLASSICAL_BIT_RATE = 1_000_000
FD_NOMINAL_BIT_RATE = 1_000_000
FD_DATA_BIT_RATE = 5_000_000
_FD_SIZES = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


class BusLoadError(ValueError):
    """A configuration above the load limit."""


def classical_frame_bits(n_bytes: int) -> int:
    """Worst-case bits of a classical CAN frame with an 11-bit ID and ``n_bytes`` (0..8)."""
    if not (isinstance(n_bytes, int) and 0 <= n_bytes <= 8):
        raise ValueError(f"{n_bytes!r} data bytes; expected 0 .. 8 for classical CAN")
    return 8 * n_bytes + 47 + (8 * n_bytes + 33) // 4


def fd_dlc_bytes(n_bytes: int) -> int:
    """The CAN FD payload size that carries ``n_bytes`` (0..64): the next DLC step."""
    for size in _FD_SIZES:
        if size >= n_bytes:
            return size
    raise ValueError(f"{n_bytes} bytes; expected at most 64 for CAN FD")


def fd_frame_bits_us(n_bytes: int, nominal_bps: int = FD_NOMINAL_BIT_RATE, data_bps: int = FD_DATA_BIT_RATE) -> float:
    """Worst-case duration (µs) of a CAN FD frame (11-bit ID, bit-rate switch) carrying ``n_bytes``."""
    size = fd_dlc_bytes(n_bytes)
    nominal = 17 + 4 + 12
    crc = 17 if size <= 16 else 21
    data_bits = 5 + 8 * size
    data = data_bits + data_bits // 4 + 4 + 1 + crc + math.ceil(crc / 4)
    return 1e6 * (nominal / nominal_bps + data / data_bps)


def _cyclic_messages(profile, sync_period_updates, dividers, valid):
    """``(name, cob_id, n_bytes, sends per SYNC as (1, divider))`` of the cyclic part."""
    out = [("SYNC", 0x080, 0, 1)]
    for p in profile.tpdos:
        if p.synchronous and valid.get(("t", p.number), True):
            out.append((f"TPDO{p.number} {p.name}", p.cob_id, p.dlc, dividers.get(p.number, p.transmission)))
    for p in profile.csp_rpdos:
        if valid.get(("r", p.number), True):
            out.append((f"RPDO{p.number} {p.name}", p.cob_id, p.dlc, 1))
    return out


def cyclic_load_fits(profile, sync_period_updates: int, dividers=None, valid=None) -> bool:
    """The node's check: the cyclic load at 1 Mbit/s is at most 70 %, in integers:
    ``10 · Σ bits_i · 128 / divider_i <= 7 · 128 · period_bits`` with the period in bit
    times (µs at 1 Mbit/s, ``sync_period_updates · 10^6 / update_hz``, exact as the
    gateware's constant product ``updates · (10^6 // update_hz)`` when 10^6 is a multiple of
    the update rate).  ``dividers``: ``{tpdo number: transmission type}`` (powers of two);
    ``valid``: ``{("t"|"r", number): bool}``."""
    dividers, valid = dividers or {}, valid or {}
    scaled = 0
    for _, _, n_bytes, divider in _cyclic_messages(profile, sync_period_updates, dividers, valid):
        scaled += classical_frame_bits(n_bytes) * 128 // divider
    period_bits = sync_period_updates * (CLASSICAL_BIT_RATE // profile.update_hz)
    return 10 * scaled <= LOAD_LIMIT_PERCENT // 10 * 128 * period_bits


def default_sync_period(profile, max_percent: float) -> int:
    """The shortest SYNC period (updates) whose cyclic classical load is at most ``max_percent``."""
    if CLASSICAL_BIT_RATE % profile.update_hz:
        raise ValueError(f"update rate {profile.update_hz} Hz; expected a divisor of {CLASSICAL_BIT_RATE} "
                         "(the node's SYNC period is an integer number of bit times)")
    for updates in range(1, 0x10000):
        report = bus_load(profile, sync_period_updates=updates, heartbeats=False)
        if report["total_percent"] <= max_percent:
            return updates
    raise ValueError(f"no SYNC period up to 65535 updates keeps the load under {max_percent} %")


def fd_packing(profile, dividers=None, valid=None) -> list:
    """The FD frames of one SYNC: ``(name, n_bytes, sends per SYNC as 1/divider)``: the TPDOs
    of each divider concatenated (in order) into frames of <= 64 bytes, the CSP RPDOs too."""
    dividers, valid = dividers or {}, valid or {}
    groups: dict = {}
    for p in profile.tpdos:
        if p.synchronous and valid.get(("t", p.number), True):
            groups.setdefault(("telemetry", dividers.get(p.number, p.transmission)), []).append(p.dlc)
    for p in profile.csp_rpdos:
        if valid.get(("r", p.number), True):
            groups.setdefault(("setpoints", 1), []).append(p.dlc)
    frames = []
    for (kind, divider), sizes in groups.items():
        current, k = 0, 1
        for size in sizes:
            if current + size > 64:
                frames.append((f"FD {kind} {k}", current, divider))
                current, k = 0, k + 1
            current += size
        if current:
            frames.append((f"FD {kind} {k}", current, divider))
    return frames


def bus_load(profile, *, fd: bool = False, sync_hz: float | None = None, sync_period_updates: int | None = None,
             dividers=None, valid=None, heartbeats: bool = True, heartbeat_ms: int | None = None) -> dict:
    """The load of ``profile``'s message set (module docstring): ``{"bus", "sync_hz",
    "messages": [{name, cob_id, bytes, frames_per_s, bits_per_frame | us_per_frame,
    percent}], "cyclic_percent", "total_percent", "limit_percent", "fits"}``.

    ``sync_hz`` (or ``sync_period_updates``; default the profile's) is the SYNC rate.
    """
    if sync_hz is not None:
        if not (isinstance(sync_hz, (int, float)) and math.isfinite(sync_hz) and sync_hz > 0):
            raise ValueError(f"SYNC rate {sync_hz!r}; expected a rate > 0 Hz")
        rate = float(sync_hz)
    else:
        updates = profile.sync_period_updates if sync_period_updates is None else sync_period_updates
        rate = profile.update_hz / updates
    dividers, valid = dividers or {}, valid or {}
    messages = []

    def add(name, cob_id, n_bytes, per_s):
        if fd:
            us = fd_frame_bits_us(n_bytes)
            entry = {"name": name, "cob_id": cob_id, "bytes": fd_dlc_bytes(n_bytes), "frames_per_s": per_s,
                     "us_per_frame": round(us, 2), "percent": per_s * us * 1e-4}
        else:
            bits = classical_frame_bits(n_bytes)
            entry = {"name": name, "cob_id": cob_id, "bytes": n_bytes, "frames_per_s": per_s,
                     "bits_per_frame": bits, "percent": 100.0 * per_s * bits / CLASSICAL_BIT_RATE}
        messages.append(entry)

    if fd:
        add("SYNC", 0x080, 0, rate)
        for name, n_bytes, divider in fd_packing(profile, dividers, valid):
            add(name, None, n_bytes, rate / divider)
    else:
        for name, cob_id, n_bytes, divider in _cyclic_messages(profile, None, dividers, valid):
            add(name, cob_id, n_bytes, rate / divider)
    cyclic = sum(m["percent"] for m in messages)
    node = profile.node_id
    if heartbeats:
        period_ms = heartbeat_ms if heartbeat_ms is not None else profile.entry(0x1017).default
        if period_ms:
            add("heartbeat (node)", 0x700 + node, 1, 1000.0 / period_ms)
            add("heartbeat (master)", None, 1, 1000.0 / period_ms)
    for name, cob_id, n_bytes in (("TPDO1 collision_event", profile.event_tpdo.cob_id, profile.event_tpdo.dlc),
                                  ("EMCY", 0x080 + node, 8), ("SDO request / response", 0x600 + node, 8)):
        add(name, cob_id, n_bytes, 0.0)
    for p in profile.rpdos[:profile.n_joints]:
        add(f"RPDO{p.number} {p.name}", p.cob_id, p.dlc, 0.0)
    total = sum(m["percent"] for m in messages)
    for m in messages:
        m["percent"] = round(m["percent"], 3)
    return {"robot": profile.robot_name, "bus": ("CAN FD 1/5 Mbit/s" if fd else "classical CAN 1 Mbit/s"),
            "sync_hz": round(rate, 3), "messages": messages, "cyclic_percent": round(cyclic, 3),
            "total_percent": round(total, 3), "limit_percent": LOAD_LIMIT_PERCENT,
            "fits": total <= LOAD_LIMIT_PERCENT}
