# amaranth: UnusedElaboratable=no
"""Tests of host_tools/export.py: the whole FPGA top's Verilog and its JSON design file."""

import json
import re

import pytest

from jointguard.hdl.qformat import CURRENT_A, VELOCITY_CPS
from jointguard.host_tools.export import export_verilog, observer_program
from jointguard.host_tools.fpga import build_fpga
from jointguard.protocol.registers import RegisterMap
from jointguard.sim.observer_config import ObserverConfig
from jointguard.sim.robot import load_robot


def _ports(verilog_text, module):
    """{port name: (direction, width)} of one module of the Verilog text."""
    body = verilog_text[verilog_text.index(f"module {module}("):]
    body = body[:body.index("endmodule")]
    return {name: (kind, width.strip()) for kind, width, name in
            re.findall(r"^\s*(input|output)\s+(?:signed\s+)?(\[\d+:0\]\s+)?(\w+);", body, re.M)}


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    return export_verilog("paper-2r", tmp_path_factory.mktemp("export") / "out")


def test_export_paper_2r_files(exported):
    assert [p.name for p in exported] == ["paper-2r_top.v", "paper-2r.json"]
    assert all(p.is_file() for p in exported)


def test_export_top_ports(exported):
    text = exported[0].read_text()
    ports = _ports(text, "jointguard_top_paper_2r")
    for name in ("clk", "rst", "adc__cs_n", "adc__sclk", "host__address", "host__write", "host__read",
                 "fault", "drive_enable", "update_done", "contact", "collision"):
        assert name in ports, name
    assert ports["adc__sdata"] == ("input", "[1:0]")
    assert ports["encoder__1__z"] == ("input", "")
    assert ports["host__address"] == ("input", "[15:0]") and ports["host__write_data"] == ("input", "[31:0]")
    assert ports["host__read_data"] == ("output", "[31:0]") and ports["host__status"] == ("output", "[2:0]")
    assert ports["host__ack"] == ("output", "") and ports["drive_enable"] == ("output", "")
    assert ports["current_command__1"] == ("output", f"[{CURRENT_A.width - 1}:0]")
    # front end, engine (its program in ROM) and joint control are inside
    for sub in ("frontend", "engine", "control"):
        assert f"module \\jointguard_top_paper_2r.{sub}" in text, sub


def test_export_description(exported):
    robot = load_robot("paper-2r")
    program = observer_program(robot)
    design = build_fpga(robot)
    description = json.loads(exported[1].read_text())
    assert description["top"] == "jointguard_top_paper_2r"
    assert description["n_joints"] == 2
    assert description["clock_hz"] == 50_000_000 and description["update_hz"] == 1000
    assert description["update_period_cycles"] == 50_000
    assert description["cycles_per_update"] == program.cycles_per_update()
    assert description["program_sha256"] == program.sha256
    assert description["max_update_rate_hz"] == pytest.approx(50e6 / program.cycles_per_update())
    assert description["latency"]["update_path_cycles_bound"] == program.cycles_per_update() + \
        design.control.cycles_bound
    assert description["formats"]["CURRENT_A"]["format"] == str(CURRENT_A)
    assert description["formats"]["VELOCITY_CPS"]["width"] == VELOCITY_CPS.width
    assert description["formats"]["residual"]["format"] == str(program.residual_format)
    assert description["frontend"]["encoders"]["position_widths"] == [20, 20]
    # the one register map, with the robot's calibrated gain and thresholds as reset values
    rmap = RegisterMap.from_json(json.dumps(description["register_map"]))
    assert rmap == design.register_map and description["register_map_size"] == len(rmap)
    gain = rmap.lookup("gain_per_s", 0)
    assert gain.to_physical(gain.reset_code) == pytest.approx(robot.observer_gain_per_s, rel=1e-6)
    for j in range(2):
        for level in ("contact", "collision"):
            reg = rmap.lookup(f"{level}_threshold_nm", j)
            stored = getattr(robot, f"{level}_threshold_nm")[j]
            assert reg.to_physical(reg.reset_code) == pytest.approx(stored, abs=1e-6)
    assert description["observer"]["program"]["instructions"] == len(program.instructions)
    assert description["observer"]["config"]["friction_kind"] == "stribeck"


def test_export_accepts_a_robot_and_rates(tmp_path):
    robot = load_robot("paper-2r")
    paths = export_verilog(robot, tmp_path, clock_hz=25e6, config=ObserverConfig.for_robot(robot, update_hz=2000))
    description = json.loads(paths[1].read_text())
    assert description["clock_hz"] == 25_000_000 and description["update_period_cycles"] == 12500
    assert description["observer"]["program"]["sample_period_s"] == pytest.approx(0.5e-3)
    with pytest.raises(ValueError, match="update_hz = 3000"):
        export_verilog(robot, tmp_path / "bad", config=ObserverConfig.for_robot(robot, update_hz=3000))
    assert not (tmp_path / "bad").exists()


def test_export_refuses_an_update_path_that_does_not_fit(tmp_path):
    # 1 MHz, 2 kHz: 500 clocks per update, fewer than the 2R program needs
    with pytest.raises(ValueError, match="cycles"):
        export_verilog("paper-2r", tmp_path / "slow", clock_hz=1e6,
                       config=ObserverConfig.for_robot(load_robot("paper-2r"), update_hz=2000))
    assert not (tmp_path / "slow").exists()
