# amaranth: UnusedElaboratable=no
"""Tests of host_tools/export.py: the pipeline's and the front end's Verilog, and the JSON description."""

import json
import re

import pytest

from jointguard.sim.observer_config import ObserverConfig
from jointguard.host_tools.export import export_verilog, observer_program
from jointguard.hdl.frontend import FrontEndRegister
from jointguard.hdl.qformat import CURRENT_A, POSITION_COUNTS, VELOCITY_CPS
from jointguard.sim.robot import load_robot


def _ports(verilog_text, module):
    """{port name: (direction, width)} of one module of the Verilog text."""
    body = verilog_text[verilog_text.index(f"module {module}("):]
    body = body[:body.index("endmodule")]
    return {name: (kind, width.strip()) for kind, width, name in
            re.findall(r"^\s*(input|output)\s+(?:signed\s+)?(\[\d+:0\]\s+)?(\w+);", body, re.M)}


def _modules(verilog_text):
    return re.findall(r"^module\s+(\S+)\s*\(", verilog_text, re.M)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    return export_verilog("paper-2r", tmp_path_factory.mktemp("export") / "out")


def test_export_paper_2r_files(exported):
    assert [p.name for p in exported] == ["paper-2r_pipeline.v", "paper-2r_frontend.v", "paper-2r.json"]
    assert all(p.is_file() for p in exported)
    # the two Verilog files can be compiled together: no module name is defined twice
    names = _modules(exported[0].read_text()) + _modules(exported[1].read_text())
    assert len(names) == len(set(names))


def test_export_pipeline_ports(exported):
    text = exported[0].read_text()
    ports = _ports(text, "jointguard_pipeline_paper_2r")
    for name in ("clk", "rst", "adc__cs_n", "adc__sclk", "driven", "config__valid", "reg_write", "clear",
                 "contact", "collision", "torque_enable", "samples_valid", "done"):
        assert name in ports, name
    assert ports["adc__sdata"] == ("input", "[1:0]")
    assert ports["encoder__1__z"] == ("input", "")
    assert ports["torque_enable"] == ("output", "")
    program = observer_program(load_robot("paper-2r"))
    w = program.word_width
    assert ports["residual__1"] == ("output", f"[{w - 1}:0]")
    assert ports["reg_data"] == ("input", f"[{w - 1}:0]")
    assert ports["engine_current__0"] == ("output", f"[{CURRENT_A.width - 1}:0]")
    assert ports["engine_position__1"] == ("output", f"[{POSITION_COUNTS.width - 1}:0]")
    assert ports["engine_velocity__1"] == ("output", f"[{VELOCITY_CPS.width - 1}:0]")
    assert "config__ready" not in ports                   # always_ready: a constant, not a wire
    # the engine is inside, with its program in ROM
    assert "module \\jointguard_pipeline_paper_2r.engine" in text


def test_export_frontend_ports(exported):
    text = exported[1].read_text()
    ports = _ports(text, "jointguard_frontend_paper_2r")
    for name in ("clk", "rst", "adc__cs_n", "adc__sclk", "update", "samples__valid", "config__valid"):
        assert name in ports, name
    assert ports["adc__sdata"] == ("input", "[1:0]")
    assert "samples__ready" not in ports and "config__ready" not in ports
    sample_bits = 2 * (CURRENT_A.width + 20 + VELOCITY_CPS.width + 4)
    assert ports["samples__payload"] == ("output", f"[{sample_bits - 1}:0]")


def test_export_description(exported):
    robot = load_robot("paper-2r")
    program = observer_program(robot)
    description = json.loads(exported[2].read_text())
    assert description["top"] == "jointguard_pipeline_paper_2r"
    assert description["frontend_top"] == "jointguard_frontend_paper_2r"
    assert description["n_joints"] == 2
    assert description["clock_hz"] == 50_000_000 and description["update_hz"] == 1000
    assert description["update_period_cycles"] == 50_000
    assert description["cycles_per_update"] == program.cycles_per_update()
    assert description["max_update_rate_hz"] == pytest.approx(50e6 / program.cycles_per_update())
    assert description["formats"]["CURRENT_A"]["format"] == str(CURRENT_A)
    assert description["formats"]["VELOCITY_CPS"]["width"] == VELOCITY_CPS.width
    assert description["formats"]["residual"]["format"] == str(program.residual_format)
    assert description["frontend"]["registers"] == {r.name: r.value for r in FrontEndRegister}
    assert description["register_maps"]["frontend_config"] == {r.name: r.value for r in FrontEndRegister}
    assert description["frontend"]["encoders"]["position_widths"] == [20, 20]
    # the observer's register map, with the robot's calibrated gain and thresholds as reset values
    registers = description["observer"]["registers"]
    assert [r["address"] for r in registers] == list(range(len(program.params)))
    by_name = {(r["name"], r["joint"]): r for r in registers}
    assert by_name[("gain_per_s", 0)]["init"] == pytest.approx(robot.observer_gain_per_s, rel=1e-6)
    for j in range(2):
        assert by_name[("collision_threshold_nm", j)]["init"] == pytest.approx(robot.collision_threshold_nm[j],
                                                                             abs=1e-6)
        assert by_name[("contact_threshold_nm", j)]["init"] == pytest.approx(robot.contact_threshold_nm[j], abs=1e-6)
    assert description["register_maps"]["observer"]["collision_threshold_nm[1]"] == \
        program.param("collision_threshold_nm", 1).address
    assert description["observer"]["program"]["instructions"] == len(program.instructions)


def test_export_accepts_a_robot_and_rates(tmp_path):
    robot = load_robot("paper-2r")
    paths = export_verilog(robot, tmp_path, clock_hz=25e6, config=ObserverConfig.for_robot(robot, update_hz=2000))
    description = json.loads(paths[2].read_text())
    assert description["clock_hz"] == 25_000_000 and description["update_period_cycles"] == 12500
    assert description["observer"]["program"]["sample_period_s"] == pytest.approx(0.5e-3)
    with pytest.raises(ValueError, match="update_hz = 3000"):
        export_verilog(robot, tmp_path / "bad", config=ObserverConfig.for_robot(robot, update_hz=3000))
    assert not (tmp_path / "bad").exists()


def test_export_refuses_an_engine_that_does_not_fit(tmp_path):
    # 1 MHz, 2 kHz: 500 clocks per update, fewer than the 2R program needs
    with pytest.raises(ValueError, match="cycles per update"):
        export_verilog("paper-2r", tmp_path / "slow", clock_hz=1e6,
                       config=ObserverConfig.for_robot(load_robot("paper-2r"), update_hz=2000))
    assert not (tmp_path / "slow").exists()
