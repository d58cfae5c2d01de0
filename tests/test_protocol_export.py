"""Tests of host_tools/protocol_export.py and its commands (``jointguard protocol export``, ``bus load``)."""

from __future__ import annotations

import json

import canopen
import cantools
import pytest

from jointguard.cli import main
from jointguard.host_tools.protocol_export import bus_load_report, export_protocol
from jointguard.protocol.busload import BusLoadError


def test_export_writes_loadable_device_files(tmp_path):
    paths = export_protocol("paper-2r", tmp_path)
    assert [p.name for p in paths] == ["paper_2r.eds", "paper_2r.dbc", "paper_2r_registers.json", "paper_2r_pdo.json"]
    od = canopen.import_od(str(paths[0]), 1)
    assert od[0x1000].default == 0x00020192
    db = cantools.database.load_file(str(paths[1]))          # cp1252, as DBC tools read it
    assert db.get_message_by_frame_id(0x181).name == "TPDO1_collision_event"
    assert json.loads(paths[3].read_text())["node_id"] == 1


def test_bus_load_report_refuses_above_70_percent():
    assert bus_load_report("paper-2r")["total_percent"] <= 70
    with pytest.raises(BusLoadError, match=r"bus load 94\.1 %.*expected at most 70 %"):
        bus_load_report("paper-2r", sync_hz=1000)


def test_cli_protocol_export_and_bus_load(tmp_path, capsys):
    assert main(["protocol", "export", "--robot", "paper-2r", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "paper_2r.eds").exists()
    capsys.readouterr()
    assert main(["bus", "load", "--robot", "ur5", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["total_percent"] <= 70 and report["sync_hz"] == 250
    assert main(["bus", "load", "--robot", "ur5", "--fd", "--sync-hz", "1000", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["total_percent"] < 50
    assert main(["bus", "load", "--robot", "ur5", "--sync-hz", "1000"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bus load 233.1 %" in err[0]
    assert main(["bus", "load", "--robot", "paper-2r"]) == 0
    assert "total" in capsys.readouterr().out
