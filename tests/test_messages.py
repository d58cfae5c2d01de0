"""Tests of protocol/messages.py: COB-IDs, the status → abort mapping, CiA 402 words and transitions."""

from __future__ import annotations

import pytest

from jointguard.protocol.messages import (Cia402State, SdoAbort, abort_of_status, check_node_id, cia402_transition,
                                          decode_controlword, pdo_node_ids, rpdo_cob_id, statusword_of, tpdo_cob_id)
from jointguard.protocol.registers import Status

S = Cia402State


def test_predefined_connection_set():
    """CiA 301: TPDO1..4 = 0x180/0x280/0x380/0x480 + id, RPDO1..4 = 0x200.. + id; PDO 5..8
    take the slots of the next node-ID."""
    assert [tpdo_cob_id(k, 5) for k in range(1, 6)] == [0x185, 0x285, 0x385, 0x485, 0x186]
    assert [rpdo_cob_id(k, 5) for k in range(1, 6)] == [0x205, 0x305, 0x405, 0x505, 0x206]
    assert pdo_node_ids(15, 9) == 4 and pdo_node_ids(1, 1) == 1
    assert check_node_id(124, 4) == 124
    with pytest.raises(ValueError, match="node-ID 125"):
        check_node_id(125, 4)
    with pytest.raises(ValueError, match="node-ID 0"):
        check_node_id(0)


def test_every_bus_status_has_an_abort_code():
    assert abort_of_status(Status.OK) is None
    assert {abort_of_status(s) for s in Status if s != Status.OK} == {
        SdoAbort.NO_OBJECT, SdoAbort.VALUE_RANGE, SdoAbort.READ_ONLY, SdoAbort.DEVICE_STATE}
    assert SdoAbort.VALUE_RANGE == 0x06090030 and SdoAbort.NO_OBJECT == 0x06020000 and SdoAbort.READ_ONLY == 0x06010002


def test_statusword_patterns():
    """The CiA 402 bit patterns (bits 0-6) and the manufacturer bits."""
    assert statusword_of(S.SWITCH_ON_DISABLED, 0, 0, 0) & 0x4F == 0x40
    assert statusword_of(S.READY_TO_SWITCH_ON, 0, 0, 0) & 0x6F == 0x21
    assert statusword_of(S.SWITCHED_ON, 0, 0, 0) & 0x6F == 0x23
    assert statusword_of(S.OPERATION_ENABLED, 0, 0, 0) & 0x6F == 0x27
    assert statusword_of(S.QUICK_STOP_ACTIVE, 0, 0, 0) & 0x6F == 0x07
    assert statusword_of(S.FAULT_REACTION_ACTIVE, 0, 0, 0) & 0x4F == 0x0F
    assert statusword_of(S.FAULT, 0, 0, 0) & 0x4F == 0x08
    word = statusword_of(S.OPERATION_ENABLED, 2, 2, 1)
    assert word >> 8 & 1 and word >> 14 == 2 and word >> 7 & 1 and word >> 9 & 1


def test_power_state_machine():
    """The usual bring-up 0x06, 0x07, 0x0F; quick stop; disable voltage; fault reset on a rising bit 7 only."""
    state, word = S.SWITCH_ON_DISABLED, 0
    for command, expected in ((0x06, S.READY_TO_SWITCH_ON), (0x07, S.SWITCHED_ON), (0x0F, S.OPERATION_ENABLED),
                              (0x0B, S.QUICK_STOP_ACTIVE), (0x0F, S.OPERATION_ENABLED), (0x07, S.SWITCHED_ON),
                              (0x00, S.SWITCH_ON_DISABLED), (0x0F, S.SWITCH_ON_DISABLED)):
        state, word = cia402_transition(state, decode_controlword(command), word, command), command
        assert state == expected, hex(command)
    assert cia402_transition(S.FAULT, "fault_reset", 0x00, 0x80) == S.SWITCH_ON_DISABLED
    assert cia402_transition(S.FAULT, "fault_reset", 0x80, 0x80) == S.FAULT
    assert cia402_transition(S.FAULT, "enable_operation", 0, 0x0F) == S.FAULT
    assert decode_controlword(0x0E) == "shutdown" and decode_controlword(0x05) == "disable_voltage"
