# amaranth: UnusedElaboratable=no
"""Tests of protocol/registers.py (the register map as data) and host_tools/register_map.py
(its per-robot part, from the compiled design): unique addresses, the CANopen object mapping,
the JSON round trip, the per-robot formats, and clear errors for bad input."""

from __future__ import annotations

import json

import pytest

from top_support import build_top

from jointguard.hdl.joint_control import KP_FORMAT
from jointguard.hdl.qformat import CURRENT_A, GAIN_Q, OFFSET_A, VELOCITY_CPS
from jointguard.host_tools.compiler import PARAM_KINDS
from jointguard.protocol.registers import (BLOCKS, MAX_JOINTS, OBJECT_INDEX_BASE, REACTION_NAMES, RegisterMap,
                                           Status, address_of_object, build_register_map, object_of)


def _minimal_per_robot() -> dict:
    """The per-robot data the map cannot do without: the program's formats."""
    need = [b.name for b in BLOCKS if b.frac_bits is None or b.unit is None]
    return {name: {"frac_bits": 20, "unit": "N·m"} for name in need}


@pytest.fixture(scope="module", params=["paper-2r", "ur5"])
def robot_map(request):
    clock = {"paper-2r": 2_000_000, "ur5": 8_000_000}[request.param]
    return build_top(request.param, clock, make_top=False)


def test_addresses_unique_and_laid_out_by_block_and_joint(robot_map):
    robot, program, control, frontend, rmap, _ = robot_map
    n = robot.n_dof
    addresses = [r.address for r in rmap]
    assert len(addresses) == len(set(addresses)) == rmap.size
    per_joint = [b for b in BLOCKS if b.per_joint]
    assert rmap.size == len(per_joint) * n + len(BLOCKS) - len(per_joint)
    for reg in rmap:
        assert reg.address == reg.block << 4 | (reg.joint or 0)
        assert rmap.at(reg.address) is reg
        assert rmap[reg.name, reg.joint] is reg
        assert 1 <= reg.width <= 32 and reg.min_code <= reg.max_code
    print(f"{robot.name}: {rmap.size} registers")


def test_canopen_mapping_needs_no_table(robot_map):
    """Object 0x2000 + block, subindex joint + 1 (arrays) / 0 (variables) ↔ the bus address."""
    rmap = robot_map[4]
    for reg in rmap:
        index, subindex = object_of(reg)
        assert index == OBJECT_INDEX_BASE + reg.block
        assert subindex == (0 if reg.joint is None else reg.joint + 1)
        assert address_of_object(index, subindex, reg.joint is not None) == reg.address
    with pytest.raises(ValueError, match="subindex 0 of an array"):
        address_of_object(0x2000, 0, True)
    with pytest.raises(ValueError, match="object index 0x1000"):
        address_of_object(0x1000, 0, False)


def test_json_round_trip(robot_map):
    rmap = robot_map[4]
    text = rmap.to_json()
    again = RegisterMap.from_json(text)
    assert again == rmap and again.to_json() == text
    data = json.loads(text)
    assert data["status"] == {s.name: s.value for s in Status}
    data["version"] = 2
    with pytest.raises(ValueError, match="version-1"):
        RegisterMap.from_json(json.dumps(data))


def test_per_robot_part_from_the_compiled_design(robot_map):
    """Observer registers carry the program's formats, ranges and initial codes; the fixed
    formats are the gateware's; control resets are the ControlConfig's."""
    robot, program, control, frontend, rmap, _ = robot_map
    for p in program.params:
        reg = rmap[p.name, p.joint]
        assert (reg.frac_bits, reg.min_code, reg.max_code, reg.reset_code, reg.unit) == \
            (p.fmt.frac_bits, p.min_code, p.max_code, p.init_code, p.unit)
        assert reg.max_code < 1 << 31
    assert {r.name for r in rmap.group("observer")} == set(PARAM_KINDS)
    assert rmap["adc_offset", 0].frac_bits == OFFSET_A.frac_bits and rmap["adc_offset", 0].width == OFFSET_A.width
    assert rmap["adc_gain", 0].frac_bits == GAIN_Q.frac_bits and rmap["adc_gain", 0].width == GAIN_Q.width
    assert rmap["kp", 0].frac_bits == KP_FORMAT.frac_bits
    assert rmap["velocity", 0].frac_bits == VELOCITY_CPS.frac_bits
    assert rmap["current_command", 0].frac_bits == CURRENT_A.frac_bits == rmap["current", 0].frac_bits
    assert rmap["residual", 0].frac_bits == program.residual_format.frac_bits - (program.word_width - 32)
    for j in range(robot.n_dof):
        assert rmap["kp", j].reset_code == control.kp_init[j]
        assert rmap["acceleration_limit", j].reset_code == control.limits[j].acceleration_max
        assert rmap["position_max", j].reset_code == control.limits[j].position_max
        assert rmap["adc_offset", j].reset_code == frontend.offsets_init[j]
    assert rmap["collision_reaction"].max_code == len(REACTION_NAMES) - 1
    assert rmap["n_joints"].reset_code == robot.n_dof
    assert rmap["program_hash"].reset_code == int(program.sha256[:8], 16)


def test_build_errors_name_the_value():
    per_robot = _minimal_per_robot()
    build_register_map(1, per_robot)
    build_register_map(MAX_JOINTS, per_robot)
    with pytest.raises(ValueError, match="n_joints = 17; expected an integer 1 .. 16"):
        build_register_map(17, per_robot)
    with pytest.raises(ValueError, match="frac_bits and unit are per robot"):
        build_register_map(2, {})
    with pytest.raises(ValueError, match="unknown register 'kq'"):
        build_register_map(2, {**per_robot, "kq": {"reset": 1}})
    with pytest.raises(ValueError, match="keys \\['scale'\\]"):
        build_register_map(2, {**per_robot, "kp": {"scale": 1}})
    with pytest.raises(ValueError, match="3 values; expected one or 2"):
        build_register_map(2, {**per_robot, "kp": {"reset": [1, 2, 3]}})
    with pytest.raises(ValueError, match="kr joint 0: writable range \\[0, 2097152\\] not inside the 20-bit"):
        build_register_map(2, {**per_robot, "kr": {"max": 1 << 21}})
    with pytest.raises(ValueError, match="contact_reaction: reset code 7 outside \\[0, 4\\]"):
        build_register_map(2, {**per_robot, "contact_reaction": {"reset": 7}})


def test_register_codes_and_words():
    rmap = build_register_map(2, _minimal_per_robot())
    offset = rmap["home_offset", 1]
    assert offset.code_of(0xFFFF_FFFF) == -1 and offset.word_of(-1) == 0xFFFF_FFFF
    kp = rmap["kp", 0]
    assert kp.code_of(0xFFFF_FFFF) == 0xFFFF_FFFF
    with pytest.raises(KeyError, match="has no joint 2"):
        rmap["kp", 2]
    with pytest.raises(KeyError, match="register 'nope'"):
        rmap["nope"]


def test_segment_refusal_codes_are_the_gateways_and_have_names():
    """The trajectory's reason codes are the protocol's (one definition), each with its name;
    ``segment_status`` holds all of them; an unknown code is named as unknown."""
    from jointguard.hdl import trajectory
    from jointguard.protocol import registers

    codes = [registers.REFUSE_NONE, registers.REFUSE_JOINT, registers.REFUSE_INHIBITED,
             registers.REFUSE_QUEUE_FULL, registers.REFUSE_DURATION, registers.REFUSE_POSITION,
             registers.REFUSE_VELOCITY, registers.REFUSE_ACCELERATION]
    assert codes == list(range(len(registers.REFUSAL_NAMES)))
    assert trajectory.REFUSE_INHIBITED is registers.REFUSE_INHIBITED
    assert registers.refusal_name(registers.REFUSE_INHIBITED) == "reaction active"
    assert registers.refusal_name(99) == "unknown reason 99"
    status = next(b for b in registers.BLOCKS if b.name == "segment_status")
    assert max(codes) < 1 << status.width
