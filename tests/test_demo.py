"""``jointguard demo`` end to end (bus server, emulator and daemon as processes), and its parts:
the daemon configuration it writes, the bus load of a frame log, the up-front estimate."""

from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import sys
import time
import tomllib

import pytest

from emulator_support import alive

from jointguard.host_tools.demo import (DemoSettings, _bus_load_percent, daemon_config_text, estimate_wall_s,
                                        run_duration_s)
from jointguard.protocol.busload import classical_frame_bits
from jointguard.sim.robot import load_robot

ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def _children(pid: int) -> set:
    """Every descendant of ``pid`` now (from /proc)."""
    parents = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    parents[int(entry)] = int(f.read().rsplit(")", 1)[1].split()[1])
            except (FileNotFoundError, ProcessLookupError, IndexError):
                continue
    found, frontier = set(), {pid}
    while frontier:
        frontier = {p for p, parent in parents.items() if parent in frontier} - found
        found |= frontier
    return found


def test_the_demo_runs_the_papers_experiment_and_leaves_no_process(tmp_path):
    out = tmp_path / "demo"
    result = subprocess.run([sys.executable, "-m", "jointguard", "demo", "--json", "--out", str(out)],
                            capture_output=True, text=True, timeout=300, env=ENV)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "expected wall time" in result.stderr.splitlines()[0]          # said up front
    assert "moving at" in result.stderr and "s simulated" in result.stderr   # progress: phase and simulated time
    summary = json.loads(result.stdout)
    with_d, without = summary["with_detection"], summary["without_detection"]
    for run in (with_d, without):
        assert {"detected", "detection_delay_ms", "peak_contact_force_n", "sheet_torn"} <= set(run)
    for key in ("event_latency_us", "reaction_latency_ms", "bus_load_percent", "log_dir"):
        assert key in summary
    # the paper's result: detected and backed off, the sheet intact; without, it tears
    assert with_d["detected"] and not with_d["sheet_torn"] and with_d["backed_off"]
    assert with_d["fpga_reaction"] == "zero-g" and with_d["daemon_reaction"] == "backoff"
    assert 0 < with_d["detection_delay_ms"] < 50
    assert with_d["peak_contact_force_n"] < 20.0
    assert not without["detected"] and without["sheet_torn"]
    assert without["peak_contact_force_n"] > with_d["peak_contact_force_n"]
    # the FPGA's and the daemon's logs agree on the event time: the FPGA's stamp (clocks since its
    # reset) of the update that latched the flag is within the update period after its sample
    event = with_d["event_time"]
    assert summary["event_times_agree"] and 0.0 <= event["difference_ms"] <= summary["event_window_ms"] + 1e-6
    assert summary["event_window_ms"] == pytest.approx(1.0 + summary["cycles_per_update"] / 50e3, abs=1e-3)
    assert summary["event_latency_us"] > summary["event_latency_parts_us"]["frame_on_wire_1mbit"] > 0
    assert summary["reaction_latency_ms"] > 0 and 0 < summary["bus_load_percent"] < 70
    # the logs and figures are where the summary says
    for run in ("with_detection", "without_detection"):
        for name in ("fpga/summary.json", "fpga/timeseries.csv", "fpga/frames.log", "daemon/bus.blf",
                     "daemon/signals.mcap", "daemon/events.jsonl"):
            assert (out / run / name).stat().st_size > 0, name
    for path in summary["figures"].values():
        assert os.path.getsize(path) > 10_000
    # every process it started is gone
    assert summary["pids"] and not any(alive(pid) for pid in summary["pids"])


def test_sigterm_stops_the_demo_and_every_process_it_started(tmp_path):
    demo = subprocess.Popen([sys.executable, "-m", "jointguard", "demo", "--out", str(tmp_path / "demo")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=ENV)
    started = set()
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and demo.poll() is None:
            started |= _children(demo.pid)
            if len(started) >= 3:                          # bus server, emulator, daemon
                break
            time.sleep(0.2)
        assert len(started) >= 3, started
        time.sleep(1.0)
        started |= _children(demo.pid)
        os.kill(demo.pid, signal.SIGTERM)
        _, err = demo.communicate(timeout=90)
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.wait()
    assert demo.returncode == 130, err.decode()[-2000:]
    assert b"every process it started is stopped" in err
    assert not any(alive(pid) for pid in started)
    assert not list(pathlib.Path("/tmp").glob(f"jointguard-demo-{demo.pid}-*.sock"))     # control sockets removed


def test_the_daemon_configuration_it_writes_is_toml_the_daemon_reads(tmp_path):
    text = daemon_config_text({"bus": {"interface": "virtual", "channel": "x"},
                               "reactions": {"collision": {"fpga": "zero-g", "daemon": "backoff"}, "backoff_rad": 0.1},
                               "telemetry": {"lockstep": True, "sync_period_updates": 10},
                               "motion": {"velocity_limit_rad_s": [0.5, 0.25]}})
    data = tomllib.loads(text)
    assert data["reactions"]["collision"] == {"fpga": "zero-g", "daemon": "backoff"}
    assert data["telemetry"]["lockstep"] is True and data["motion"]["velocity_limit_rad_s"] == [0.5, 0.25]


def test_bus_load_of_a_frame_log_is_its_bits_over_its_duration(tmp_path):
    log = tmp_path / "frames.log"
    # 11 eight-byte frames and 10 empty ones over 0.1 s
    lines = [f"({k * 0.01:.6f}) can0 181#0102030405060708 R" for k in range(11)]
    lines += [f"({k * 0.01 + 0.005:.6f}) can0 080# T" for k in range(10)]
    log.write_text("\n".join(sorted(lines, key=lambda x: float(x.split()[0].strip("()")))) + "\n")
    expected = 100 * (11 * classical_frame_bits(8) + 10 * classical_frame_bits(0)) / 0.1 / 1e6
    assert _bus_load_percent(log) == pytest.approx(expected, abs=0.01)
    assert _bus_load_percent(tmp_path / "missing.log") is None


def test_the_estimate_said_up_front_covers_both_fpga_kinds():
    robot = load_robot("paper-2r")
    model = estimate_wall_s(DemoSettings(robot, fpga="model"))
    hdl = estimate_wall_s(DemoSettings(robot, fpga="hdl"))
    assert model["sim_s"] == hdl["sim_s"] == run_duration_s()
    assert 0 < model["wall_s"] < 120 < hdl["wall_s"]
    assert "min" in hdl["text"]
    with pytest.raises(ValueError, match="--fpga"):
        DemoSettings(robot, fpga="verilog")
