"""The device files of a node, generated from its :class:`~jointguard.protocol.dictionary.DeviceProfile`.

Owns the EDS (written with the ``canopen`` package's object dictionary and EDS writer; loaded
back by ``canopen.import_od``), the DBC of the cyclic and event frames (a ``cantools``
database: the TPDOs, the CSP and segment RPDOs, SYNC, EMCY, heartbeat and NMT, with the
objects' scalings and units; decodes ``candump`` logs), and the JSON of the PDO packing the
gateware is generated from.  It must not define an object or a frame (``protocol.dictionary``
does).  It imports only ``protocol`` and the two libraries.
"""

from __future__ import annotations

import io
import json
import warnings

import cantools
from cantools.database.conversion import BaseConversion
from canopen import objectdictionary as od
from canopen.objectdictionary import eds as _eds

from .dictionary import CONSTANT, DeviceProfile
from .messages import EMCY_BASE, HEARTBEAT_BASE, NMT_COB_ID, SYNC_COB_ID, EmcyCode, NmtState

__all__ = ["object_dictionary", "eds_text", "dbc_database", "dbc_text", "packing_json"]

_RECORD_PARENTS = ("identity", "_communication", "_mapping", "collision_event")
#: The EDS's FileInfo: fixed, so that the file depends on the profile only.
_FILE_INFO = {"FileName": "jointguard.eds", "FileVersion": 1, "FileRevision": 1, "EdsVersion": "4.0",
              "Description": "JointGuard FPGA joint controller (CiA 301 / CiA 402)", "CreatedBy": "jointguard",
              "CreationDate": "01-01-2026", "CreationTime": "12:00AM", "ModificationDate": "01-01-2026",
              "ModificationTime": "12:00AM"}


def _variable(entry, name=None) -> od.ODVariable:
    var = od.ODVariable(name or entry.name, entry.index, entry.subindex)
    var.data_type = entry.data_type
    var.access_type = entry.access
    var.default = entry.default
    var.default_raw = str(entry.default) if entry.signed else f"0x{entry.default:X}"
    if entry.writable:
        var.min, var.max = entry.low, entry.high
    var.unit = entry.unit
    if entry.frac_bits:
        var.factor = 2.0 ** -entry.frac_bits
    var.description = entry.description
    var.pdo_mappable = entry.pdo_mappable
    return var


def object_dictionary(profile: DeviceProfile) -> od.ObjectDictionary:
    """The ``canopen`` object dictionary of the node."""
    dictionary = od.ObjectDictionary()
    dictionary.node_id = profile.node_id
    info = dictionary.device_information
    info.vendor_name, info.product_name = "jointguard", f"JointGuard FPGA ({profile.robot_name or 'robot'})"
    info.product_number = profile.entry(0x1018, 2).default
    info.revision_number = profile.entry(0x1018, 3).default
    info.nr_of_RXPDO, info.nr_of_TXPDO = len(profile.rpdos), len(profile.tpdos)
    info.simple_boot_up_slave = True
    info.allowed_baudrates.add(1_000_000)
    for index in profile.indices():
        subs = sorted(s for i, s in profile.objects if i == index)
        first = profile.objects[index, subs[0]]
        if subs == [0] and first.parent is None:
            dictionary.add_object(_variable(first))
            continue
        parent = profile.objects[index, subs[-1]].parent
        holder = (od.ODRecord if any(key in parent for key in _RECORD_PARENTS) else od.ODArray)(parent, index)
        for sub in subs:
            holder.add_member(_variable(profile.objects[index, sub]))
        dictionary.add_object(holder)
    return dictionary


def eds_text(profile: DeviceProfile) -> str:
    """The EDS of the node (``canopen.import_od`` reads it back)."""
    buffer = io.StringIO()
    with warnings.catch_warnings():
        # canopen 2.4's writer calls datetime.utcnow() (deprecated from Python 3.12) even when
        # every date is given, as here
        warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"canopen\.")
        _eds.export_eds(object_dictionary(profile), buffer, file_info=dict(_FILE_INFO))
    return buffer.getvalue()


def _signal(entry, name, start_byte, byte_order="little_endian"):
    constant = entry.where == CONSTANT
    factor = 2.0 ** -entry.frac_bits if entry.frac_bits else 1
    return cantools.database.can.Signal(
        name=name, start=8 * start_byte, length=entry.bits, byte_order=byte_order, is_signed=entry.signed,
        conversion=BaseConversion.factory(scale=factor, offset=0),
        unit=entry.unit or None, comment=entry.description or None,
        minimum=None if constant or entry.minimum is None else entry.low * factor,
        maximum=None if constant or entry.maximum is None else entry.high * factor)


def _pdo_message(profile, pdo):
    signals = []
    for (index, sub), offset in zip(pdo.entries, pdo.offsets()):
        entry = profile.entry(index, sub)
        signals.append(_signal(entry, entry.name, offset))
    return cantools.database.can.Message(
        frame_id=pdo.cob_id, name=f"{'TPDO' if pdo.transmit else 'RPDO'}{pdo.number}_{pdo.name}", length=pdo.dlc,
        signals=signals, senders=["node"] if pdo.transmit else ["master"],
        comment=f"{'SYNC every ' + str(pdo.transmission) if pdo.synchronous else 'event'}; objects "
                + ", ".join(f"0x{i:04X}:{s}" for i, s in pdo.entries))


def _plain(name, bits, start, signed=False, choices=None, comment=None):
    return cantools.database.can.Signal(name=name, start=start, length=bits, is_signed=signed, comment=comment,
                                        conversion=BaseConversion.factory(choices=choices))


def dbc_database(profile: DeviceProfile) -> cantools.database.can.Database:
    """The DBC database of the cyclic and event frames."""
    node = profile.node_id
    messages = [_pdo_message(profile, p) for p in profile.tpdos + profile.rpdos]
    messages += [
        cantools.database.can.Message(frame_id=NMT_COB_ID, name="NMT", length=2, senders=["master"], signals=[
            _plain("command", 8, 0, choices={1: "start", 2: "stop", 0x80: "pre_operational", 0x81: "reset_node",
                                             0x82: "reset_communication"}),
            _plain("node_id", 8, 8)]),
        cantools.database.can.Message(frame_id=SYNC_COB_ID, name="SYNC", length=0, senders=["master"], signals=[]),
        cantools.database.can.Message(frame_id=EMCY_BASE + node, name="EMCY", length=8, senders=["node"], signals=[
            _plain("error_code", 16, 0, choices={c.value: c.name for c in EmcyCode}),
            _plain("error_register", 8, 16), _plain("vendor", 40, 24, comment="joint mask (0xFFxx) or node-ID (0x8130)")]),
        cantools.database.can.Message(frame_id=HEARTBEAT_BASE + node, name="heartbeat", length=1, senders=["node"],
                                      signals=[_plain("nmt_state", 7, 0, choices={s.value: s.name for s in NmtState})]),
    ]
    db = cantools.database.can.Database(messages=messages, nodes=[cantools.database.can.Node("node"),
                                                                  cantools.database.can.Node("master")])
    db.refresh()
    return db


def dbc_text(profile: DeviceProfile) -> str:
    return dbc_database(profile).as_dbc_string()


def packing_json(profile: DeviceProfile) -> str:
    """The PDO packing tables (what the gateware is generated from), as JSON."""
    def pdo(p):
        return {"number": p.number, "name": p.name, "cob_id": p.cob_id, "transmission": p.transmission, "dlc": p.dlc,
                "entries": [{"index": i, "subindex": s, "offset": o, "bytes": n,
                             "address": profile.entry(i, s).address, "name": profile.entry(i, s).name}
                            for (i, s), o, n in zip(p.entries, p.offsets(), p.sizes)]}
    return json.dumps({"format": "jointguard-pdo-packing", "version": 1, "robot": profile.robot_name,
                       "node_id": profile.node_id, "sync_period_updates": profile.sync_period_updates,
                       "update_hz": profile.update_hz, "tpdos": [pdo(p) for p in profile.tpdos],
                       "rpdos": [pdo(p) for p in profile.rpdos]}, indent=1)
