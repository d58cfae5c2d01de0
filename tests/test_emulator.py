"""Tests of host_tools/emulator.py: the emulated FPGA on a CAN bus.

Multi-process on loopback: the bus server (``host_tools.bus_server``), ``jointguard emulate``
and this test as a plain python-can / ``canopen`` master, each its own process, with two
python-can ``can_logger`` processes recording .blf and .asc; the master brings the node up (NMT,
SDO configuration read back, CiA 402) and moves the arm with segments and SYNCs; cantools
decodes both recordings with the generated DBC; every process is stopped by PID and none is left.
Lockstep determinism: the same master script twice gives byte-identical decoded frame logs and
time series.  In one process (frames handed to the emulator directly): the sheet is hit where
it stands, when the commanded motion gets there, and not by a motion elsewhere; a fault begins
at its place; lateness reports.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import can
import cantools
import numpy as np
import pytest

from emulator_support import Master, alive, can_logger, emulator, pd_gain_codes, stop
from protocol_support import device, sdo_download

from jointguard.host_tools.bus_server import BusServer
from jointguard.host_tools.emulator import LATE_EMCY_CODE, Emulator, EmulatorError, EmulatorSettings
from jointguard.host_tools.protocol_export import export_protocol
from jointguard.protocol.messages import EMCY_BASE, NMT_COB_ID, SDO_RX_BASE, SDO_TX_BASE, SYNC_COB_ID, NmtCommand
from jointguard.protocol.registers import object_of
from jointguard.sim.robot import load_robot

ROBOT = "paper-2r"


@pytest.fixture(scope="module")
def device_files(tmp_path_factory):
    out = tmp_path_factory.mktemp("device")
    paths = {p.suffix: p for p in export_protocol(ROBOT, out)}
    return paths[".eds"], cantools.database.load_file(str(paths[".dbc"]), encoding="cp1252")


def _move_script(master: Master, dev, delta_rad, duration_updates: int, syncs: int):
    """Bring-up with the PD gains, one segment per joint to home + ``delta_rad``, ``syncs`` SYNCs."""
    robot = dev.robot
    q0 = np.asarray(robot.home_rad, dtype=float)
    gains = pd_gain_codes(dev, q0)
    readback = master.bring_up(gains)
    target = robot.to_counts(q0 + np.asarray(delta_rad))
    master.send_segments(target, duration_updates)
    return gains, readback, target, master.sync(syncs)


def _decoded(db, messages) -> list[str]:
    """One line per frame the DBC knows: ID, message name and its signals (no timestamps)."""
    known = {m.frame_id for m in db.messages}
    lines = []
    for msg in messages:
        if msg.arbitration_id in known:
            decoded = db.decode_message(msg.arbitration_id, bytes(msg.data), decode_choices=False)
            name = db.get_message_by_frame_id(msg.arbitration_id).name
            lines.append(f"{msg.arbitration_id:03X} {name} {json.dumps(decoded, sort_keys=True)}")
    return lines


def test_three_processes_canopen_move_recorded_and_decoded(tmp_path, device_files):
    """Server, emulator and master in three processes (plus two loggers): NMT, SDO
    configuration read back, CiA 402 to operation enabled, a SYNC-driven move that reaches its
    target; the .blf and .asc recordings decode with the DBC to the positions the master got;
    the emulator stops cleanly on SIGTERM with its run file; no process is left."""
    eds, db = device_files
    dev = device(ROBOT)
    pids = []
    with BusServer(0) as server:
        pids.append(server.pid)
        loggers = [can_logger(server.config, tmp_path / name) for name in ("bus.blf", "bus.asc")]
        pids += [p.pid for p in loggers]
        master = Master(server.config, eds, dev.profile)
        emu = emulator(server.config, tmp_path / "run", ROBOT)
        pids.append(emu.pid)
        try:
            master.boot()
            gains, readback, target, positions = _move_script(master, dev, [0.1, -0.1], 400, 300)
        finally:
            master.close()
            code = stop(emu)
            for logger in loggers:
                stop(logger, signal.SIGINT)
        out, err = emu.communicate()
        assert code == 0, err.decode()
    assert not any(alive(pid) for pid in pids)

    assert all(readback[key] == value for key, value in gains.items())
    assert readback["producer_heartbeat_ms"] == 100
    assert readback["statusword"] & 0x6F == 0x27                       # operation enabled
    final = np.array(positions[-1])
    start = np.array(positions[0])
    assert np.all(np.abs(final - target) < 0.05 * np.abs(target - start)), (final, target, start)

    summary = json.loads(out)
    assert summary["syncs"] == 300 and summary["updates"] == 1 + 300 * summary["sync_period_updates"]
    assert summary["controller"] == "fpga" and summary["timing"] == "lockstep"
    run = tmp_path / "run"
    assert json.loads((run / "summary.json").read_text())["syncs"] == 300
    series = np.genfromtxt(run / "timeseries.csv", delimiter=",", names=True)
    assert len(series) == summary["updates"]
    q_end = dev.robot.to_counts([series["q_true_j1_rad"][-1], series["q_true_j2_rad"][-1]])
    assert np.all(np.abs(np.array(q_end) - target) < 0.05 * np.abs(target - start))

    state_ids = [t.cob_id for t in dev.profile.tpdos if t.name.endswith("_state")]
    for name, reader in (("bus.blf", can.BLFReader), ("bus.asc", can.ASCReader)):
        frames = list(reader(str(tmp_path / name)))
        lines = _decoded(db, frames)
        assert sum(f.arbitration_id == SYNC_COB_ID for f in frames) == 300, name
        sdo = {SDO_RX_BASE + 1, SDO_TX_BASE + 1}                     # the DBC has no SDO frames
        assert len(lines) == sum(f.arbitration_id not in sdo for f in frames), name
        logged = [db.decode_message(f.arbitration_id, bytes(f.data))[f"position_{state_ids.index(f.arbitration_id) + 1}"]
                  for f in frames if f.arbitration_id == state_ids[0]]
        assert logged == [p[0] for p in positions], name


def _lockstep_run(tmp_path, eds, tag, sig):
    dev = device(ROBOT)
    with BusServer(0) as server:
        server_pid = server.pid
        master = Master(server.config, eds, dev.profile)
        emu = emulator(server.config, tmp_path / tag, ROBOT)
        try:
            master.boot()
            _move_script(master, dev, [0.05, 0.05], 100, 80)
        finally:
            master.close()
            code = stop(emu, sig)
        emu.communicate()
        assert code == 0
        assert not alive(emu.pid)
    assert not alive(server_pid)
    return tmp_path / tag


def test_lockstep_runs_are_byte_identical(tmp_path, device_files):
    """Two lockstep runs with the same master script (one stopped by SIGTERM, one by SIGINT):
    the emulator's frame logs (simulated time, candump format), decoded with the DBC by
    ``cantools decode``, and its time series are byte-identical."""
    eds, db = device_files
    dbc = eds.with_suffix(".dbc")
    runs = [_lockstep_run(tmp_path, eds, tag, sig) for tag, sig in (("a", signal.SIGTERM), ("b", signal.SIGINT))]
    logs = [(run / "frames.log").read_bytes() for run in runs]
    decoded = [subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(dbc)],
                              input=log, capture_output=True, check=True).stdout for log in logs]
    assert decoded[0] == decoded[1] and decoded[0].count(b"TPDO2_joint1_state(") >= 80
    assert logs[0] == logs[1]
    assert (runs[0] / "timeseries.csv").read_bytes() == (runs[1] / "timeseries.csv").read_bytes()


# --------------------------------------------------------------------------- in one process
class _Direct:
    """The emulator with frames handed in directly (no bus thread): a master's frames."""

    def __init__(self, scenario, robot=ROBOT, frames_log=None, **kw):
        self.emu = Emulator(EmulatorSettings(load_robot(robot), scenario=scenario, timing="lockstep", **kw),
                            {"interface": "virtual", "channel": f"emulator-{scenario}-{id(self)}"},
                            frames_log=frames_log)
        self.emu.__enter__()
        self.emu._update()
        self.dev = self.emu.device
        self.sent = []

    def frame(self, can_id, data=b""):
        self.emu._receive(can_id, bytes(data))

    def sdo(self, index, sub, raw, size):
        self.frame(SDO_RX_BASE + self.emu.node.node_id, sdo_download(index, sub, raw, size))

    def bring_up(self):
        rmap = self.dev.register_map
        robot = self.dev.robot
        for (name, joint), code in pd_gain_codes(self.dev, np.asarray(robot.home_rad)).items():
            self.sdo(*object_of(rmap[name, joint]), code, 4)
        self.frame(NMT_COB_ID, bytes([NmtCommand.START, 0]))
        for command in (0x06, 0x07, 0x0F):
            self.sdo(0x6040, 0, command, 2)

    def move(self, target_rad, duration_updates):
        p = self.dev.profile
        for j, target in enumerate(self.dev.robot.to_counts(target_rad)):
            rpdo = p.segment_rpdo(j)
            data = b"".join(p.entry(*key).bytes_of(v) for key, v in zip(rpdo.entries, (int(target), duration_updates)))
            self.frame(rpdo.cob_id, data)

    def syncs(self, count):
        for _ in range(count):
            self.frame(SYNC_COB_ID)
            for _ in range(self.emu.sync_period_updates):
                self.emu._update()

    def close(self):
        self.emu.__exit__(None, None, None)
        return self.emu.result()


def _scenario_goal(emu):
    scenario = emu.loop.scenario
    return np.asarray(scenario.reference.sample(1e9)[0], dtype=float)


def test_the_sheet_is_where_it_stands_not_when():
    """The paper's sheet: the commanded move home → goal (slower than the scenario's, started
    later) meets it on the way, the observer detects it and the FPGA reacts; the same move in
    the other direction meets nothing."""
    hits, ends = {}, {}
    for sign in (1.0, -1.0):
        run = _Direct("paper-sheet")
        home = np.asarray(run.dev.robot.home_rad, dtype=float)
        goal = home + sign * (_scenario_goal(run.emu) - home)
        run.bring_up()
        run.syncs(800)                                   # 1.6 s at rest: the scenario planned its move at 0.5 s
        run.move(goal, 3000)
        run.syncs(1700)
        hits[sign] = run.close().summary
        ends[sign] = (run.emu.loop.plant.q, goal)
    hit, miss = hits[1.0], hits[-1.0]
    planned = run.emu.loop.scenario.planned_onset_s
    assert hit["collision_onset_s"] is not None and hit["collision_onset_s"] > planned + 1.0
    assert hit["detected"] and hit["detection_delay_ms"] < 100
    assert miss["collision_onset_s"] is None and not miss["detected"] and miss["peak_contact_force_n"] == 0.0
    q_end, goal = ends[-1.0]
    assert np.allclose(q_end, goal, atol=0.02)          # the other move did happen


def test_fault_begins_at_its_place():
    """torque-loss: no fault while the arm holds still; it begins once the commanded motion
    passes the scenario's planned pose of the onset, and the observer sees it."""
    run = _Direct("torque-loss")
    run.bring_up()
    run.syncs(600)
    assert all(f.onset_s == float("inf") for f in run.emu.loop.plant.faults)
    home = np.asarray(run.dev.robot.home_rad, dtype=float)
    run.move(_scenario_goal(run.emu), 3000)
    run.syncs(1800)
    summary = run.close().summary
    onset = summary["collision_onset_s"]
    assert onset is not None and onset > 1.2 + 1.0
    assert summary["detected"]
    q = run.emu.loop.columns["q_true_rad"]
    k = int(round(onset / run.emu.loop.period))
    planned = np.asarray(run.emu.loop.scenario.reference.sample(run.emu.loop.scenario.planned_onset_s)[0])
    direction = planned - home
    assert np.dot(q[k - 1] - home, direction) / np.dot(direction, direction) < 1.0 <= np.dot(
        q[k] - home, direction) / np.dot(direction, direction)


def test_frames_before_sync_k_act_in_period_k():
    """Lockstep: a segment received after SYNC k-1 starts at the first update of period k, not
    before; SYNC k's TPDOs report the last update of period k-1."""
    run = _Direct("free")
    listener = can.Bus(interface="virtual", channel=run.emu.bus_config["channel"])
    run.bring_up()
    run.syncs(10)
    period = run.emu.sync_period_updates
    last = 10 * period                                   # the last update of period 10
    assert run.emu.loop.k == last + 1
    home = np.asarray(run.dev.robot.home_rad, dtype=float)
    run.move(home + 0.05, 200)
    assert run.emu.loop.k == last + 1                    # nothing ran: time stands still between SYNCs
    while listener.recv(0.05) is not None:
        pass
    run.syncs(1)
    state = next(t for t in run.dev.profile.tpdos if t.name == "joint1_state")
    frames = []
    while (msg := listener.recv(0.2)) is not None:
        frames.append(msg)
    listener.shutdown()
    reported = next(m for m in frames if m.arbitration_id == state.cob_id)
    position = run.dev.profile.entry(*state.entries[0]).raw_of(bytes(reported.data))
    columns = run.emu.loop.columns
    assert position == run.dev.robot.to_counts(columns["q_meas_rad"][last])[0]
    reference = columns["q_ref_rad"][: run.emu.loop.k, 0]
    assert reference[last] == reference[0] and reference[last + 1] != reference[last]
    run.close()


def test_realtime_run_to_its_duration():
    """--realtime with a duration: stops by itself after that much simulated time, every update
    has its lateness recorded (no assertion on the wall clock's values)."""
    channel = "emulator-realtime"
    emu = Emulator(EmulatorSettings(load_robot(ROBOT), scenario="free", duration_s=0.2),
                   {"interface": "virtual", "channel": channel})
    with emu:
        emu.run()
    summary = emu.result().summary
    assert summary["updates"] == 200 and summary["timing"] == "realtime"
    assert len(emu.lateness_s) == 199 and summary["real_time_factor"] > 0


def test_lateness_is_reported_once_per_episode():
    """Falling behind: one log line and one EMCY (code LATE_EMCY_CODE, vendor bytes the
    lateness in µs) per episode; caught up below half the threshold."""
    channel = "emulator-late"
    listener = can.Bus(interface="virtual", channel=channel)
    emu = Emulator(EmulatorSettings(load_robot(ROBOT), scenario="free"), {"interface": "virtual", "channel": channel})
    with emu:
        for lateness in (0.001, 0.0031, 0.005, 0.0012, 0.0009, 0.0042):
            emu._track_lateness(lateness, 0.002)
    frames = []
    while (msg := listener.recv(0.2)) is not None:
        frames.append(msg)
    listener.shutdown()
    emcy = [m for m in frames if m.arbitration_id == EMCY_BASE + 1]
    assert [int.from_bytes(m.data[:2], "little") for m in emcy] == [LATE_EMCY_CODE] * 2
    assert [int.from_bytes(m.data[3:7], "little") for m in emcy] == [3100, 4200]
    assert emu.stats["falls_behind"] == 2 and emu.stats["max_lateness_ms"] == pytest.approx(5.0)


def test_bad_settings_are_refused():
    robot = load_robot(ROBOT)
    with pytest.raises(EmulatorError, match="--fpga gates; expected one of model, hdl"):
        EmulatorSettings(robot, fpga="gates")
    with pytest.raises(EmulatorError, match="--duration"):
        EmulatorSettings(robot, duration_s=0)
    with pytest.raises(EmulatorError, match="timing"):
        EmulatorSettings(robot, timing="fast")


def test_a_failed_bus_stops_the_run_cleanly():
    """The bus server goes away mid-run: the emulator stops by itself and says why."""
    import threading
    with BusServer(0) as server:
        emu = Emulator(EmulatorSettings(load_robot(ROBOT), scenario="free", timing="lockstep"), server.config)
        emu.__enter__()
        thread = threading.Thread(target=emu.run)
        thread.start()
    thread.join(30)
    emu.__exit__(None, None, None)
    assert not thread.is_alive()
    assert emu.result().summary["bus_errors"]


@pytest.mark.parametrize("argv, message", [
    (["--interface", "udp_multicast"], "leaves the loopback"),
    (["--node-id", "0"], "node-ID 0"),
    (["--duration", "-1"], "--duration -1"),
])
def test_emulate_command_refuses_bad_input_in_one_line(argv, message, capsys):
    from jointguard.cli import main
    assert main(["emulate", "--robot", ROBOT, *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_fpga_hdl_without_a_compiler_is_refused_in_one_line(monkeypatch, capsys):
    """``--fpga hdl`` needs the C++ compiler of CXXRTL: without one, one line names it."""
    from jointguard.cli import main
    monkeypatch.setenv("CXX", "no-such-c++")
    assert main(["emulate", "--robot", ROBOT, "--fpga", "hdl", "--interface", "virtual", "--channel", "no-cxx"]) == 2
    err = capsys.readouterr().err
    assert "--fpga hdl needs a C++ compiler for CXXRTL: C++ compiler CXX='no-such-c++' not found" in err
    assert err.count("\n") == 1


def _scripted_lockstep_run(fpga: str, frames_log):
    """Bring-up, a move of both joints (0.05 rad in 0.2 s) and 113 SYNCs, frames handed in directly,
    lockstep."""
    run = _Direct("free", fpga=fpga, frames_log=frames_log)
    run.bring_up()
    run.syncs(3)
    run.move(np.asarray(run.dev.robot.home_rad, dtype=float) + 0.05, 200)
    run.syncs(110)
    result = run.close()
    return result, {key: np.array(values[:run.emu.loop.k]) for key, values in run.emu.loop.columns.items()}


@pytest.mark.slow
def test_fpga_hdl_gives_the_models_frames_and_time_series(tmp_path):
    """``--fpga hdl`` (the whole FPGA, top + CAN node, on CXXRTL, fed the same sample) against
    ``--fpga model`` on one lockstep script (SDO bring-up, NMT, CiA 402, segment RPDOs, SYNCs
    and their TPDOs, heartbeats): byte-identical frames.log and time series.  Slow: the first
    run compiles the whole FPGA (minutes; then cached); 227 updates of 50,000 clocks."""
    runs = {fpga: _scripted_lockstep_run(fpga, tmp_path / f"{fpga}.log") for fpga in ("model", "hdl")}
    logs = {fpga: (tmp_path / f"{fpga}.log").read_bytes() for fpga in runs}
    assert logs["hdl"] == logs["model"] and logs["model"].count(b"\n") > 500
    (model, model_columns), (hdl, hdl_columns) = runs["model"], runs["hdl"]
    assert model_columns.keys() == hdl_columns.keys()
    for key in model_columns:
        floats = model_columns[key].dtype.kind == "f"
        assert np.array_equal(model_columns[key], hdl_columns[key], equal_nan=floats), key
    moved = model_columns["q_meas_rad"][-1] - model_columns["q_meas_rad"][0]
    assert (np.abs(moved - 0.05) < 0.01).all()                # the move happened, in both
    assert hdl.summary["fpga"] == "hdl" and hdl.summary["updates"] == model.summary["updates"] == 227


def test_emulate_command_with_a_bus_config_file(tmp_path, capsys):
    """``--bus-config`` (python-can's file format) chooses the bus; a realtime run with a
    duration ends by itself and writes the run file."""
    from jointguard.cli import main
    config = tmp_path / "bus.ini"
    config.write_text("[default]\ninterface = virtual\nchannel = emulate-cli\n")
    assert main(["emulate", "--robot", ROBOT, "--bus-config", str(config), "--duration", "0.05",
                 "--out", str(tmp_path / "run"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["bus"] == "interface=virtual channel=emulate-cli" and summary["updates"] == 50
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["updates"] == 50
    assert (tmp_path / "run" / "timeseries.csv").read_text().count("\n") == 51
    assert b"701#00" in (tmp_path / "run" / "frames.log").read_bytes()       # the boot-up, sent
