"""The node's object dictionary and PDO layouts, built once from a register map: the data every other side reads.

Owns :class:`ObjectEntry` (one CANopen object: index, sub-index, name, type, unit, scaling,
range, access, default; where its value lives), :class:`PdoLayout` (a PDO: number, COB-ID,
transmission, mapped objects, byte offsets) and :class:`DeviceProfile` (all of them for one
node of one robot, from :func:`device_profile`).  The gateware (``hdl.can_node``) is generated
from a profile, the bit-exact model (``host_tools.bitexact_node``) interprets one, the EDS and
the DBC (``protocol.device_files``) are written from one, the bus load (``protocol.busload``)
is computed from one, and the daemon reads the EDS.  It imports only ``protocol``.

Objects
-------
Every register of the map is a manufacturer object ``0x2000 + block`` (``registers.object_of``:
an ARRAY with one sub-index per joint, whose sub-index 0 is the joint count, or a VAR), typed
by its width: 8/16/32 bits, INTEGER if signed.  Scaling: physical = raw · 2^-frac_bits in the
register's unit.  The node's own objects (CiA 301, CiA 402 and its configuration, 0x3000..)
are listed in :func:`device_profile`; their values live in the node ("local").

PDOs (default, classical CAN, 8-byte frames)
--------------------------------------------
TPDO1 is the collision event (event-driven, transmission type 254), one frame per flag the
observer latches: contact or collision mask u16, level u8 (1 contact, 2 collision), joint u8
(the joint whose flag rose), FPGA timestamp u32 (clock cycles).  Then, SYNC-triggered
(transmission type n = every n-th SYNC, a power of two 1..128): per joint j "joint state"
(position i32 counts, velocity i32 Q23.8 counts/s) and "joint torque" (current i32 Q6.11 A, residual i32 in the
program's format); "status" (statusword u16, contact mask u16, collision mask u16, reaction u8,
reaction level u8); "sensor flags" (one u8 per joint, up to 8 joints a frame).  RPDOs: per
joint a segment (target i32 counts, duration u16 updates; asynchronous: acts on reception),
then CSP setpoints (two joints' i32 targets a frame; synchronous: acts at the next SYNC).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from .messages import (COB_ID_NO_RTR, EMCY_BASE, MODE_CSP, MODE_SEGMENTS, SYNC_COB_ID, check_node_id, pdo_node_ids,
                       rpdo_cob_id, tpdo_cob_id)
from .registers import DEVICE_ID, RegisterMap, object_of

__all__ = ["ObjectEntry", "PdoLayout", "DeviceProfile", "device_profile", "DATA_TYPES", "DEVICE_TYPE",
           "SYNC_PERIOD_INDEX", "CSP_TARGET_INDEX", "EVENT_INDEX", "MAX_SYNC_DIVIDER", "EVENT_TRANSMISSION",
           "LOCAL", "REGISTER", "CONSTANT", "COMPUTED_KEYS"]

#: CANopen data type codes (CiA 301) by (bits, signed).
DATA_TYPES = {(8, False): 0x0005, (16, False): 0x0006, (32, False): 0x0007,
              (8, True): 0x0002, (16, True): 0x0003, (32, True): 0x0004}
_TYPE_NAMES = {0x0002: "INTEGER8", 0x0003: "INTEGER16", 0x0004: "INTEGER32",
               0x0005: "UNSIGNED8", 0x0006: "UNSIGNED16", 0x0007: "UNSIGNED32"}
#: Object 0x1000: CiA 402 (0x0192), servo drive (0x02 in bits 16-23).
DEVICE_TYPE = 0x0002_0192
#: The node's configuration objects.
SYNC_PERIOD_INDEX = 0x3000      #: the SYNC period in observer updates (u16); 0x1006 reads it in µs
CSP_TARGET_INDEX = 0x3001       #: CSP setpoint per joint (i32 counts), written by the CSP RPDOs
EVENT_INDEX = 0x3002            #: the last collision event (a RECORD, mapped by TPDO1)
MAX_SYNC_DIVIDER = 128          #: largest transmission type of a SYNC TPDO (powers of two 1..128)
EVENT_TRANSMISSION = 254        #: TPDO1: event-driven (manufacturer-specific)
_SEGMENT_TRANSMISSION = 255     #: segment RPDOs act on reception
_CSP_TRANSMISSION = 1           #: CSP RPDOs act at the next SYNC

#: Local objects computed from the node's state (never stored): error register, 0x1006,
#: statusword, modes of operation display.
COMPUTED_KEYS = frozenset({"error_register", "cycle_period_us", "statusword", "mode_display"})
#: Where an object's value lives: a register of the top (via the register bus), the node's
#: own storage or live state, or a constant of the profile.
REGISTER, LOCAL, CONSTANT = "register", "local", "constant"


@dataclass(frozen=True)
class ObjectEntry:
    """One object (or sub-index) of the dictionary (module docstring).

    ``bits`` 8/16/32 and ``signed`` give the CANopen type; ``access`` ``rw``/``ro``/``wo``/
    ``const``; ``minimum``/``maximum`` the writable raw range (None: the type's); ``default``
    the value after reset; ``frac_bits``/``unit`` the scaling; ``where`` :data:`REGISTER`
    (then ``address`` is its bus address), :data:`LOCAL` (``key`` names the node's storage)
    or :data:`CONSTANT`; ``parent`` the name of the ARRAY/RECORD it belongs to.
    """

    index: int
    subindex: int
    name: str
    bits: int
    signed: bool
    access: str
    default: int
    where: str
    unit: str = ""
    frac_bits: int = 0
    minimum: int | None = None
    maximum: int | None = None
    address: int | None = None
    key: str | None = None
    parent: str | None = None
    description: str = ""
    pdo_mappable: bool = False
    volatile: bool = False

    @property
    def data_type(self) -> int:
        return DATA_TYPES[self.bits, self.signed]

    @property
    def type_name(self) -> str:
        return _TYPE_NAMES[self.data_type]

    @property
    def size(self) -> int:
        """Bytes on the wire."""
        return self.bits // 8

    @property
    def readable(self) -> bool:
        return self.access in ("rw", "ro", "const")

    @property
    def writable(self) -> bool:
        return self.access in ("rw", "wo")

    @property
    def low(self) -> int:
        """Smallest writable raw value."""
        if self.minimum is not None:
            return self.minimum
        return -(1 << (self.bits - 1)) if self.signed else 0

    @property
    def high(self) -> int:
        if self.maximum is not None:
            return self.maximum
        return (1 << (self.bits - 1)) - 1 if self.signed else (1 << self.bits) - 1

    def raw_of(self, data: bytes) -> int:
        """The raw value of little-endian wire bytes (``size`` of them), sign-extended."""
        return int.from_bytes(data[:self.size], "little", signed=self.signed)

    def bytes_of(self, raw: int) -> bytes:
        return (int(raw) & ((1 << self.bits) - 1)).to_bytes(self.size, "little")


@dataclass(frozen=True)
class PdoLayout:
    """One PDO: ``number`` (1-based), ``transmit`` (TPDO) or not, ``name``, default COB-ID,
    transmission type, and ``entries``: the mapped objects' ``(index, subindex)`` in frame
    order, packed from byte 0 with no gaps, ``sizes`` their bytes; ``dlc`` bytes."""

    number: int
    transmit: bool
    name: str
    cob_id: int
    transmission: int
    entries: tuple
    sizes: tuple

    @property
    def dlc(self) -> int:
        return sum(self.sizes)

    def offsets(self) -> list[int]:
        """Byte offset of each entry."""
        out, at = [], 0
        for k, size in enumerate(self.sizes):
            out.append(at)
            at += size
        return out

    @property
    def communication_index(self) -> int:
        return (0x1800 if self.transmit else 0x1400) + self.number - 1

    @property
    def mapping_index(self) -> int:
        return (0x1A00 if self.transmit else 0x1600) + self.number - 1

    @property
    def synchronous(self) -> bool:
        return self.transmission <= 240


@dataclass
class DeviceProfile:
    """Everything about the node of one robot (module docstring): ``objects`` by
    ``(index, subindex)`` in index order, ``tpdos``/``rpdos``, the node-ID, the robot's
    register map, the update rate, and the default SYNC period (updates)."""

    robot_name: str
    node_id: int
    n_joints: int
    update_hz: int
    register_map: RegisterMap
    objects: dict
    tpdos: list
    rpdos: list
    sync_period_updates: int

    def entry(self, index: int, subindex: int = 0) -> ObjectEntry:
        try:
            return self.objects[index, subindex]
        except KeyError:
            raise KeyError(f"object 0x{index:04X} sub {subindex}: not in the dictionary") from None

    def indices(self) -> list[int]:
        return sorted({i for i, _ in self.objects})

    def sync_period_us(self, updates: int | None = None) -> int:
        """The SYNC period in µs (object 0x1006) of a period in updates."""
        updates = self.sync_period_updates if updates is None else updates
        return updates * 1_000_000 // self.update_hz

    @property
    def event_tpdo(self) -> PdoLayout:
        return self.tpdos[0]

    def segment_rpdo(self, joint: int) -> PdoLayout:
        return self.rpdos[joint]

    @property
    def csp_rpdos(self) -> list:
        return self.rpdos[self.n_joints:]

    @property
    def node_id_span(self) -> int:
        return pdo_node_ids(len(self.tpdos), len(self.rpdos))


def _width_bits(width: int) -> int:
    return 8 if width <= 8 else 16 if width <= 16 else 32


def _register_objects(rmap: RegisterMap) -> dict:
    objects = {}
    for reg in rmap:
        index, sub = object_of(reg)
        access = reg.access
        objects[index, sub] = ObjectEntry(
            index=index, subindex=sub, name=reg.name if reg.joint is None else f"{reg.name}_{reg.joint + 1}",
            bits=_width_bits(reg.width), signed=reg.signed, access=access, default=reg.reset_code,
            where=REGISTER, unit=reg.unit, frac_bits=reg.frac_bits,
            minimum=reg.min_code if reg.writable else None, maximum=reg.max_code if reg.writable else None,
            address=reg.address, parent=reg.name if reg.joint is not None else None,
            description=reg.description, pdo_mappable=reg.group in ("telemetry", "status", "trajectory"),
            volatile=reg.volatile)
        if reg.joint is not None and (index, 0) not in objects:
            objects[index, 0] = ObjectEntry(index, 0, "highest_subindex", 8, False, "const", rmap.n_joints,
                                            CONSTANT, parent=reg.name, description="number of joints")
    return objects


def _var(objects, index, name, bits, signed, access, default, where, sub=0, parent=None, **kw):
    objects[index, sub] = ObjectEntry(index, sub, name, bits, signed, access, default, where, parent=parent, **kw)


def device_profile(register_map: RegisterMap, *, update_hz: int, robot_name: str = "", node_id: int = 1,
                   max_sync_load_percent: float = 60.0) -> DeviceProfile:
    """The node of a device with ``register_map``, whose observer runs at ``update_hz``.

    The default SYNC period (object 0x3000, in updates) is the shortest whose cyclic bus load
    at 1 Mbit/s (``protocol.busload``) is at most ``max_sync_load_percent`` (60 %: 10 % of the
    70 % ceiling stays for events, SDO, heartbeats and EMCY).
    """
    n = register_map.n_joints
    if not (isinstance(update_hz, int) and 1 <= update_hz <= 1_000_000):
        raise ValueError(f"update_hz = {update_hz!r}; expected an integer rate 1 .. 1000000 Hz")
    objects = _register_objects(register_map)
    r = register_map
    # -------------------------------------------------------------- the node's own objects
    _var(objects, 0x1000, "device_type", 32, False, "const", DEVICE_TYPE, CONSTANT,
         description="CiA 402 servo drive")
    _var(objects, 0x1001, "error_register", 8, False, "ro", 0, LOCAL, key="error_register", pdo_mappable=True,
         description="bit 0 generic, bit 4 communication (heartbeat lost / overrun), bit 7 manufacturer (sensors)")
    _var(objects, 0x1005, "cob_id_sync", 32, False, "const", SYNC_COB_ID, CONSTANT)
    _var(objects, 0x1006, "communication_cycle_period", 32, False, "ro", 0, LOCAL, key="cycle_period_us", unit="µs",
         description=f"SYNC period: object 0x{SYNC_PERIOD_INDEX:04X} (updates) × 10^6 / {update_hz} Hz")
    _var(objects, 0x1014, "cob_id_emcy", 32, False, "const", EMCY_BASE + node_id, CONSTANT)
    _var(objects, 0x1016, "highest_subindex", 8, False, "const", 1, CONSTANT, parent="consumer_heartbeat_time")
    _var(objects, 0x1016, "consumer_heartbeat_time_1", 32, False, "rw", 0, LOCAL, sub=1, parent="consumer_heartbeat_time",
         key="consumer_heartbeat", minimum=0, maximum=0x007F_FFFF,
         description="master node-ID << 16 | timeout ms (0: off); a lost heartbeat enters the fault reaction")
    _var(objects, 0x1017, "producer_heartbeat_time", 16, False, "rw", 100, LOCAL, key="producer_heartbeat",
         unit="ms", description="heartbeat period (0: off)")
    identity = [("vendor_id", 0), ("product_code", DEVICE_ID), ("revision_number", r["program_hash"].reset_code),
                ("serial_number", 0)]
    _var(objects, 0x1018, "highest_subindex", 8, False, "const", 4, CONSTANT, parent="identity")
    for k, (name, value) in enumerate(identity, 1):
        _var(objects, 0x1018, name, 32, False, "const", value, CONSTANT, sub=k, parent="identity",
             description="revision = the observer program's hash" if name == "revision_number" else "")
    _var(objects, SYNC_PERIOD_INDEX, "sync_period_updates", 16, False, "rw", 1, LOCAL, key="sync_period_updates",
         unit="updates", minimum=1, maximum=0xFFFF,
         description="SYNC period the master keeps, in observer updates: the node's bus-load check and the CSP "
                     "segment duration; refused (0x06090030) if the cyclic load would exceed 70 %")
    _var(objects, CSP_TARGET_INDEX, "highest_subindex", 8, False, "const", n, CONSTANT, parent="csp_target")
    seg = r["segment_target", 0]
    for j in range(n):
        _var(objects, CSP_TARGET_INDEX, f"csp_target_{j + 1}", 32, True, "rw", r["segment_target", j].reset_code, LOCAL,
             sub=j + 1, parent="csp_target", key=f"csp_target{j}", unit=seg.unit, pdo_mappable=True,
             description="CSP setpoint: at the next SYNC in mode 8, a segment to it of one SYNC period")
    _var(objects, EVENT_INDEX, "highest_subindex", 8, False, "const", 4, CONSTANT, parent="collision_event")
    _var(objects, EVENT_INDEX, "event_mask", 16, False, "ro", 0, LOCAL, sub=1, parent="collision_event",
         key="event_mask", pdo_mappable=True, description="joints of the last event (bit j = joint j)")
    _var(objects, EVENT_INDEX, "event_level", 8, False, "ro", 0, LOCAL, sub=2, parent="collision_event",
         key="event_level", pdo_mappable=True, description="1 contact, 2 collision (REACTION_LEVELS)")
    _var(objects, EVENT_INDEX, "event_joint", 8, False, "ro", 0, LOCAL, sub=3, parent="collision_event",
         key="event_joint", pdo_mappable=True, description="the joint whose flag rose (0-based)")
    _var(objects, EVENT_INDEX, "event_timestamp", 32, False, "ro", 0, LOCAL, sub=4, parent="collision_event",
         key="event_timestamp", unit="clock cycles", pdo_mappable=True, description="FPGA time of the event")
    _var(objects, 0x603F, "error_code", 16, False, "ro", 0, LOCAL, key="error_code",
         description="the last EMCY error code")
    _var(objects, 0x6040, "controlword", 16, False, "rw", 0, LOCAL, key="controlword", pdo_mappable=True)
    _var(objects, 0x6041, "statusword", 16, False, "ro", 0, LOCAL, key="statusword", pdo_mappable=True,
         description="CiA 402 bits; 8 = a reaction is active, 14-15 = its level (contact, collision, fault)")
    _var(objects, 0x6060, "modes_of_operation", 8, True, "rw", MODE_SEGMENTS, LOCAL, key="mode",
         minimum=MODE_SEGMENTS, maximum=MODE_CSP, description="7 segments (interpolated position), 8 CSP")
    _var(objects, 0x6061, "modes_of_operation_display", 8, True, "ro", MODE_SEGMENTS, LOCAL, key="mode_display")
    # -------------------------------------------------------------- PDO layouts
    tpdos: list[PdoLayout] = []
    rpdos: list[PdoLayout] = []

    def sizes(entries):
        return tuple(objects[key].size for key in entries)

    def tpdo(name, entries, transmission):
        k = len(tpdos) + 1
        tpdos.append(PdoLayout(k, True, name, tpdo_cob_id(k, node_id), transmission, tuple(entries), sizes(entries)))

    def rpdo(name, entries, transmission):
        k = len(rpdos) + 1
        rpdos.append(PdoLayout(k, False, name, rpdo_cob_id(k, node_id), transmission, tuple(entries), sizes(entries)))

    def reg_object(name, joint=None):
        return object_of(r[name, joint])

    tpdo("collision_event", [(EVENT_INDEX, k) for k in range(1, 5)], EVENT_TRANSMISSION)
    for j in range(n):
        tpdo(f"joint{j + 1}_state", [reg_object("position", j), reg_object("velocity", j)], 1)
        tpdo(f"joint{j + 1}_torque", [reg_object("current", j), reg_object("residual", j)], 1)
    tpdo("status", [(0x6041, 0), reg_object("contact_mask"), reg_object("collision_mask"), reg_object("reaction"),
                    reg_object("reaction_level")], 1)
    for first in range(0, n, 8):
        tpdo(f"sensor_flags{first // 8 + 1}", [reg_object("sensor_flags", j) for j in range(first, min(n, first + 8))], 1)
    for j in range(n):
        rpdo(f"joint{j + 1}_segment", [reg_object("segment_target", j), reg_object("segment_duration", j)],
             _SEGMENT_TRANSMISSION)
    for first in range(0, n, 2):
        rpdo(f"csp{first // 2 + 1}", [(CSP_TARGET_INDEX, j + 1) for j in range(first, min(n, first + 2))],
             _CSP_TRANSMISSION)
    span = pdo_node_ids(len(tpdos), len(rpdos))
    check_node_id(node_id, span)

    for p in rpdos + tpdos:
        comm = f"{'tpdo' if p.transmit else 'rpdo'}{p.number}_communication"
        _var(objects, p.communication_index, "highest_subindex", 8, False, "const", 2, CONSTANT, parent=comm)
        default_cob = p.cob_id | (COB_ID_NO_RTR if p.transmit else 0)
        _var(objects, p.communication_index, "cob_id", 32, False, "rw", default_cob, LOCAL, sub=1, parent=comm,
             key=f"{'t' if p.transmit else 'r'}pdo{p.number}_cob_id",
             description="bit 31 = not valid; the 11-bit ID is fixed")
        sync_tpdo = p.transmit and p.synchronous
        _var(objects, p.communication_index, "transmission_type", 8, False, "rw" if sync_tpdo else "const",
             p.transmission, LOCAL if sync_tpdo else CONSTANT, sub=2, parent=comm,
             key=f"tpdo{p.number}_transmission" if sync_tpdo else None,
             minimum=1 if sync_tpdo else None, maximum=MAX_SYNC_DIVIDER if sync_tpdo else None,
             description="every n-th SYNC, n a power of two" if sync_tpdo else "")
        mapping = f"{'tpdo' if p.transmit else 'rpdo'}{p.number}_mapping"
        map_entries = [index << 16 | sub << 8 | size * 8 for (index, sub), size in zip(p.entries, p.sizes)]
        _var(objects, p.mapping_index, "highest_subindex", 8, False, "const", len(map_entries), CONSTANT,
             parent=mapping)
        for k, value in enumerate(map_entries, 1):
            _var(objects, p.mapping_index, f"mapped_object_{k}", 32, False, "const", value, CONSTANT, sub=k,
                 parent=mapping)
    objects = dict(sorted(objects.items()))
    profile = DeviceProfile(robot_name, node_id, n, update_hz, register_map, objects, tpdos, rpdos, 1)
    from .busload import default_sync_period
    profile.sync_period_updates = default_sync_period(profile, max_sync_load_percent)
    objects[SYNC_PERIOD_INDEX, 0] = replace(objects[SYNC_PERIOD_INDEX, 0], default=profile.sync_period_updates)
    objects[0x1006, 0] = replace(objects[0x1006, 0], default=profile.sync_period_us())
    return profile
