"""The CANopen message set of the FPGA node: COB-IDs, NMT, EMCY and SDO codes, the CiA 402 states.

Owns the constants of CiA 301 / CiA 402 that the node (``hdl.can_node``), its bit-exact model
(``host_tools.bitexact_node``), the generated device files and the daemon share, and the one
mapping from a register-bus :class:`~jointguard.protocol.registers.Status` to an SDO abort code.
The object dictionary and the PDO layouts are ``protocol.dictionary``.  It imports nothing of
the project but ``protocol.registers``.

COB-IDs (11 bit, lower = higher priority)
-----------------------------------------
======================  ============================  ==========================================
NMT command             0x000                         master → nodes, 2 bytes (command, node-ID)
SYNC                    0x080                         master, DLC 0
EMCY                    0x080 + node-ID               8 bytes: code u16, error register, 5 vendor
collision event         TPDO1 = 0x180 + node-ID       event-driven TPDO, sent at once on detection
TPDO k (k >= 1)         see :func:`tpdo_cob_id`       telemetry, SYNC-triggered
RPDO k (k >= 1)         see :func:`rpdo_cob_id`       segments, CSP setpoints
SDO response / request  0x580 / 0x600 + node-ID       expedited transfers (<= 4 bytes)
heartbeat               0x700 + node-ID               1 byte: NMT state
======================  ============================  ==========================================

The collision event is TPDO1: the lowest COB-ID of every PDO of the node (the EMCY range
0x081..0x0FF is taken by emergencies, 0x101..0x17F is restricted by CiA 301), so it wins
arbitration against all telemetry and every SDO; only NMT, SYNC and EMCY frames are above it.
CiA 301 predefines COB-IDs for four TPDOs and four RPDOs per node; a node with more PDOs takes
the predefined COB-IDs of the following node-IDs, as multi-axis drives do: PDO k uses the
predefined slot ``(k - 1) % 4`` of node-ID ``node_id + (k - 1) // 4``.  Those node-IDs must be
free on the bus (:func:`pdo_node_ids`).
"""

from __future__ import annotations

import enum

from .registers import Status

__all__ = ["NMT_COB_ID", "SYNC_COB_ID", "EMCY_BASE", "SDO_TX_BASE", "SDO_RX_BASE", "HEARTBEAT_BASE", "TPDO_BASES",
           "RPDO_BASES", "tpdo_cob_id", "rpdo_cob_id", "pdo_node_ids", "NmtCommand", "NmtState", "EmcyCode",
           "SdoAbort", "abort_of_status", "SdoCommand", "Cia402State", "Cia402Command", "STATUSWORD_BITS",
           "statusword_of", "decode_controlword", "cia402_transition", "ERROR_REGISTER_BITS", "MODE_SEGMENTS",
           "MODE_CSP", "MODES_OF_OPERATION", "COB_ID_INVALID", "COB_ID_NO_RTR", "check_node_id", "SENSOR_EMCY",
           "EMCY_ORDER", "STATE_STATUS_BITS"]

NMT_COB_ID = 0x000
SYNC_COB_ID = 0x080
EMCY_BASE = 0x080
SDO_TX_BASE = 0x580          #: server → client (the node's answers)
SDO_RX_BASE = 0x600          #: client → server (requests to the node)
HEARTBEAT_BASE = 0x700
TPDO_BASES = (0x180, 0x280, 0x380, 0x480)
RPDO_BASES = (0x200, 0x300, 0x400, 0x500)
#: Bits of a PDO communication parameter's COB-ID entry (sub-index 1): 31 = PDO not valid,
#: 30 = no RTR allowed (set for every TPDO of the node: it answers no remote frames).
COB_ID_INVALID = 1 << 31
COB_ID_NO_RTR = 1 << 30


def check_node_id(node_id: int, n_pdo_slots: int = 1) -> int:
    """``node_id`` if it and the ``n_pdo_slots - 1`` node-IDs after it are valid (1..127)."""
    if not (isinstance(node_id, int) and 1 <= node_id and node_id + n_pdo_slots - 1 <= 127):
        raise ValueError(f"node-ID {node_id!r}; expected an integer 1 .. {128 - n_pdo_slots} (the node's PDOs use "
                         f"node-IDs up to node-ID + {n_pdo_slots - 1})")
    return node_id


def tpdo_cob_id(k: int, node_id: int) -> int:
    """COB-ID of TPDO ``k`` (1-based) of ``node_id`` (module docstring)."""
    return TPDO_BASES[(k - 1) % 4] + node_id + (k - 1) // 4


def rpdo_cob_id(k: int, node_id: int) -> int:
    """COB-ID of RPDO ``k`` (1-based) of ``node_id`` (module docstring)."""
    return RPDO_BASES[(k - 1) % 4] + node_id + (k - 1) // 4


def pdo_node_ids(n_tpdos: int, n_rpdos: int) -> int:
    """How many consecutive node-IDs, from the node's own, the PDOs occupy."""
    return max(1, (max(n_tpdos, n_rpdos) + 3) // 4)


class NmtCommand(enum.IntEnum):
    """NMT command specifiers (byte 0 of a frame on 0x000; byte 1 the node-ID, 0 = all)."""

    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(enum.IntEnum):
    """NMT states as the heartbeat byte carries them."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class EmcyCode(enum.IntEnum):
    """Emergency error codes (CiA 301 generic ones and the device-specific 0xFFxx)."""

    ERROR_RESET = 0x0000          #: no error (sent when an error condition clears)
    CAN_OVERRUN = 0x8110          #: a received frame was lost (the node's RX FIFO was full)
    CAN_ERROR_PASSIVE = 0x8120    #: from the bit-level controller's error counters (not at the frame level)
    HEARTBEAT_LOST = 0x8130       #: the consumer heartbeat of the master timed out; vendor byte 0 = its node-ID
    BUS_OFF_RECOVERED = 0x8140    #: from the bit-level controller (not at the frame level)
    ENCODER_ERROR = 0xFF01        #: device-specific; vendor bytes 0-1 = joint mask (no source in the top yet)
    ADC_STUCK = 0xFF02            #: a joint's ADC code stopped changing while driven; vendor bytes 0-1 = joints
    ADC_SATURATED = 0xFF03        #: a joint's ADC code hit 0 or 4095; vendor bytes 0-1 = joints
    ADC_MISSING = 0xFF04          #: no complete ADC frame by the tick; vendor bytes 0-1 = joints
    ACTUATOR_FAULT = 0xFF05       #: an actuator fault isolated on one joint (reported by the daemon's logic)


#: EMCY code of each sensor-flag bit (``registers.SENSOR_FLAG_NAMES``: saturated, stuck, missing).
SENSOR_EMCY = (EmcyCode.ADC_SATURATED, EmcyCode.ADC_STUCK, EmcyCode.ADC_MISSING)
#: The order the node sends pending EMCYs in: heartbeat lost, recovered (error reset), RX
#: overrun, then the sensor flags by bit.
EMCY_ORDER = ("lost", "recovered", "overrun", "sensor0", "sensor1", "sensor2")

#: Error register (object 0x1001) bits the node sets.
ERROR_REGISTER_BITS = {"generic": 0, "current": 1, "communication": 4, "manufacturer": 7}


class SdoAbort(enum.IntEnum):
    """SDO abort codes (CiA 301) the node answers with."""

    TIMEOUT = 0x05040000                  #: client side only: the node never times out (expedited only)
    BAD_COMMAND = 0x05040001              #: unknown or unsupported command specifier (segmented, block)
    UNSUPPORTED_ACCESS = 0x06010000
    WRITE_ONLY = 0x06010001               #: upload of a ``wo`` object
    READ_ONLY = 0x06010002                #: download to a ``ro``/``const`` object
    NO_OBJECT = 0x06020000                #: object (index) does not exist
    LENGTH_MISMATCH = 0x06070010          #: the download's size is not the object's
    NO_SUBINDEX = 0x06090011              #: the index exists, the sub-index does not
    #: refused value: a segment the joint cannot follow, a bus load above 70 %, a COB-ID the node cannot take
    VALUE_RANGE = 0x06090030
    VALUE_TOO_HIGH = 0x06090031
    VALUE_TOO_LOW = 0x06090032
    DEVICE_STATE = 0x08000022             #: the device cannot take it now (segment queue full, reaction active)


_ABORT_OF_STATUS = {Status.BAD_ADDRESS: SdoAbort.NO_OBJECT, Status.OUT_OF_RANGE: SdoAbort.VALUE_RANGE,
                    Status.READ_ONLY: SdoAbort.READ_ONLY, Status.BUSY: SdoAbort.DEVICE_STATE}


def abort_of_status(status: Status) -> SdoAbort | None:
    """The SDO abort code of a register-bus status (None for OK).  A write outside the
    object's range is refused by the SDO server before the bus with VALUE_TOO_HIGH / LOW; the
    bus's OUT_OF_RANGE then comes from a segment the trajectory refuses (VALUE_RANGE)."""
    return None if status == Status.OK else _ABORT_OF_STATUS[Status(status)]


class SdoCommand(enum.IntEnum):
    """SDO command bytes (byte 0) of expedited transfers; ``n`` unused bytes in bits 2-3."""

    UPLOAD_REQUEST = 0x40               #: client: initiate upload
    UPLOAD_RESPONSE = 0x43              #: server: expedited, size indicated, | (4 - size) << 2
    DOWNLOAD_REQUEST = 0x23             #: client: expedited, size indicated, | (4 - size) << 2 (0x22: size not indicated)
    DOWNLOAD_RESPONSE = 0x60
    ABORT = 0x80


# ----------------------------------------------------------------------------- CiA 402
class Cia402State(enum.IntEnum):
    """The drive's power state machine (one for all joints of the node)."""

    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7


class Cia402Command(enum.IntEnum):
    """Controlword commands (the values a master writes; :func:`decode_controlword`)."""

    SHUTDOWN = 0x06
    SWITCH_ON = 0x07
    ENABLE_OPERATION = 0x0F
    DISABLE_VOLTAGE = 0x00
    QUICK_STOP = 0x02
    DISABLE_OPERATION = 0x07       # same bits as SWITCH_ON; from OPERATION_ENABLED it goes to SWITCHED_ON
    FAULT_RESET = 0x80


#: Statusword bits: CiA 402 (0-7, 9) and the manufacturer's: bit 8 a reaction of the FPGA is
#: active (the ``reaction`` register is not "none"), bits 14-15 what started it
#: (``protocol.registers.REACTION_LEVELS``: 1 contact, 2 collision, 3 fault) — which of the
#: configured ``contact_reaction`` / ``collision_reaction`` / ``fault_reaction`` runs.  Bit 7
#: (warning) is a latched contact flag.
STATUSWORD_BITS = {"ready_to_switch_on": 0, "switched_on": 1, "operation_enabled": 2, "fault": 3,
                   "voltage_enabled": 4, "quick_stop": 5, "switch_on_disabled": 6, "warning": 7,
                   "reaction_active": 8, "remote": 9, "reaction_level": 14}

_STATE_BITS = {
    Cia402State.NOT_READY_TO_SWITCH_ON: 0x0000,
    Cia402State.SWITCH_ON_DISABLED: 0x0040,
    Cia402State.READY_TO_SWITCH_ON: 0x0031,
    Cia402State.SWITCHED_ON: 0x0033,
    Cia402State.OPERATION_ENABLED: 0x0037,
    Cia402State.QUICK_STOP_ACTIVE: 0x0017,
    Cia402State.FAULT_REACTION_ACTIVE: 0x001F,
    Cia402State.FAULT: 0x0018,
}
#: Statusword bits 0-6 of each state (index = state).
STATE_STATUS_BITS = tuple(_STATE_BITS[s] for s in Cia402State)


def statusword_of(state: int, reaction: int, reaction_level: int, contact_mask: int) -> int:
    """The statusword (object 0x6041) of a state and the FPGA's reaction status."""
    return (STATE_STATUS_BITS[state] | (1 << STATUSWORD_BITS["remote"])
            | (int(contact_mask != 0) << STATUSWORD_BITS["warning"])
            | (int(reaction != 0) << STATUSWORD_BITS["reaction_active"])
            | ((reaction_level & 3) << STATUSWORD_BITS["reaction_level"]))


#: Modes of operation (object 0x6060) the node supports: 7 interpolated position (the
#: quintic segments of the trajectory queue, one RPDO per joint), 8 cyclic synchronous
#: position (a setpoint per joint every SYNC, interpolated on the FPGA as one segment of one
#: SYNC period).
MODE_SEGMENTS = 7
MODE_CSP = 8
MODES_OF_OPERATION = {MODE_SEGMENTS: "interpolated position (segments)", MODE_CSP: "cyclic synchronous position"}


def decode_controlword(word: int) -> str | None:
    """The command a controlword carries (CiA 402 table), or None (no transition)."""
    if word & 0x80:
        return "fault_reset"
    if not word & 0x02:
        return "disable_voltage"
    if not word & 0x04:
        return "quick_stop"
    low = word & 0x0F
    if low == 0x06 or low == 0x0E:
        return "shutdown"
    if low == 0x07:
        return "switch_on"
    if low == 0x0F:
        return "enable_operation"
    return None


def cia402_transition(state: int, command: str | None, previous_word: int, word: int) -> int:
    """The state after a controlword write (``previous_word`` → ``word``); fault reset acts
    on a rising bit 7 only.  Faults enter FAULT_REACTION_ACTIVE elsewhere (the node)."""
    S = Cia402State
    state = S(state)
    if command == "fault_reset":
        if state == S.FAULT and not previous_word & 0x80:
            return S.SWITCH_ON_DISABLED
        return state
    if state in (S.FAULT, S.FAULT_REACTION_ACTIVE, S.NOT_READY_TO_SWITCH_ON) or command is None:
        return state
    if command == "disable_voltage":
        return S.SWITCH_ON_DISABLED
    if command == "quick_stop":
        return S.QUICK_STOP_ACTIVE if state in (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE) else S.SWITCH_ON_DISABLED
    if command == "shutdown":
        return S.READY_TO_SWITCH_ON if state in (S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.SWITCHED_ON,
                                                  S.OPERATION_ENABLED) else state
    if command == "switch_on":
        return S.SWITCHED_ON if state in (S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.OPERATION_ENABLED) else state
    if command == "enable_operation":
        return S.OPERATION_ENABLED if state in (S.SWITCHED_ON, S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE) else state
    return state
