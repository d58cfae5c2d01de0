"""Multi-process tests of the daemon: bus server, emulator (``jointguard emulate --realtime``) and
daemon (``jointguard daemon``) as separate processes on loopback, driven by ``jointguard ctl``:
a move into the paper's sheet, the collision, the FPGA's zero-g and the daemon's back-off, the
logs decoded; SIGKILL of the daemon mid-move and its restart; a bus server restart.  Every
process is stopped by PID and none is left."""

from __future__ import annotations

import json
import pathlib
import signal
import subprocess
import sys
import time

import can
import numpy as np
import pytest

from emulator_support import alive, pd_gain_codes, start, stop
from protocol_support import device

from jointguard.can_bus import bus_arguments
from jointguard.host_tools.bus_server import BusServer
from jointguard.protocol.device_files import dbc_text, eds_text
from jointguard.protocol.registers import object_of

ROBOT = "paper-2r"
pytestmark = pytest.mark.slow


def _bus_lines(bus: dict) -> str:
    """The ``[bus]`` table's lines of a python-can configuration (strings quoted, booleans lower-case)."""
    return "\n".join(f"{k} = {json.dumps(v)}" for k, v in bus.items())


def _config(tmp_path, bus: dict, gains: dict, fmt: str = "blf", collision: str = "backoff") -> pathlib.Path:
    dev = device(ROBOT)
    eds = tmp_path / "paper_2r.eds"
    eds.write_text(eds_text(dev.profile))
    (tmp_path / "paper_2r.dbc").write_text(dbc_text(dev.profile), encoding="cp1252")
    rmap = dev.register_map
    kp = [gains["kp", j] * 2.0 ** -rmap["kp", j].frac_bits for j in range(2)]
    kd = [gains["kd", j] * 2.0 ** -rmap["kd", j].frac_bits for j in range(2)]
    cpr = [float(c) for c in dev.robot.counts_per_rad()]
    text = f"""
[bus]
{_bus_lines(bus)}
[node]
id = 1
eds = "paper_2r.eds"
[heartbeat]
node_period_ms = 100
node_timeout_ms = 1000
daemon_period_ms = 100
daemon_timeout_ms = 600
[telemetry]
sync_period_updates = 10
[observer]
contact_threshold_nm = 1.0
collision_threshold_nm = 2.0
[drive]
kp = {kp}
kd = {kd}
[motion]
counts_per_rad = {cpr}
velocity_limit_rad_s = 0.8
acceleration_limit_rad_s2 = 2.0
[reactions]
contact = {{ fpga = "none", daemon = "none" }}
collision = {{ fpga = "zero-g", daemon = "{collision}" }}
fault = "stop"
backoff_rad = 0.1
[logs]
dir = "logs"
bus_format = "{fmt}"
[control]
socket = "{tmp_path / 'ctl.sock'}"
"""
    path = tmp_path / "daemon.toml"
    path.write_text(text)
    return path


def _emulator(bus: dict, out_dir: pathlib.Path, *extra) -> subprocess.Popen:
    """``jointguard emulate --realtime`` (its log lines to a file: a pipe nobody reads would fill up)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    return start([sys.executable, "-m", "jointguard", "emulate", "--robot", ROBOT, "--realtime", *bus_arguments(bus),
                  "--out", str(out_dir), "--json", *extra],
                 stdout=open(out_dir / "stdout.txt", "wb"), stderr=open(out_dir / "stderr.txt", "wb"))


def _daemon(config_path, tag: str = "daemon", *extra) -> subprocess.Popen:
    log = config_path.parent / f"{tag}.stderr"
    process = start([sys.executable, "-m", "jointguard", "daemon", "--config", str(config_path), *extra],
                    stdout=subprocess.DEVNULL, stderr=open(log, "wb"))
    process.log = log
    return process


def _wait_stderr(process, text, timeout_s=60.0) -> list:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        lines = process.log.read_text(errors="replace").splitlines()
        if any(text in line for line in lines):
            return lines
        if process.poll() is not None:
            break
        time.sleep(0.05)
    raise AssertionError(f"no line with {text!r} from pid {process.pid}: {process.log.read_text()} "
                         f"(exit {process.poll()})")


def _ctl(config_path, *args) -> dict | str:
    result = subprocess.run([sys.executable, "-m", "jointguard", "ctl", "--config", str(config_path), *args],
                            capture_output=True, text=True, timeout=60)
    if result.returncode != 0:
        raise AssertionError(f"ctl {args}: {result.stderr}")
    try:
        return json.loads(result.stdout)
    except json.JSONDecodeError:
        return result.stdout


def _status(config_path) -> dict:
    """``ctl status --json`` in this process (a ``jointguard ctl`` process takes a second to start)."""
    from jointguard.daemon.control import request
    answer = request(config_path.parent / "ctl.sock", {"command": "status"})
    assert answer.pop("ok"), answer
    return answer


def _wait_state(config_path, states, timeout_s=30.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        status = _status(config_path)
        if status["state"] in states:
            return status
        time.sleep(0.2)
    raise AssertionError(f"state {status['state']} ({status['detail']}); expected one of {states}")


def _wait_telemetry(config_path, timeout_s=20.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        status = _status(config_path)
        if status["telemetry_sets"] > 2:
            return status
        time.sleep(0.1)
    raise AssertionError(f"no telemetry from the node: {status}")


def _events(tmp_path) -> list:
    return [json.loads(line) for line in (tmp_path / "logs" / "events.jsonl").read_text().splitlines()]


def test_move_into_the_sheet_collision_backoff_and_logs(tmp_path):
    dev = device(ROBOT)
    robot = dev.robot
    gains = pd_gain_codes(dev, np.asarray(robot.home_rad, dtype=float))
    pids = []
    with BusServer(0) as server:
        pids.append(server.pid)
        config = _config(tmp_path, server.config, gains)
        emu = _emulator(server.config, tmp_path / "run", "--scenario", "paper-sheet")
        pids.append(emu.pid)
        daemon = None
        try:
            time.sleep(2.0)                                  # the emulator loads its kernels
            daemon = _daemon(config)
            pids.append(daemon.pid)
            _wait_stderr(daemon, "ready:")
            status = _wait_telemetry(config)
            assert status["state"] == "ready" and status["node"]["cia402"] == "operation_enabled"
            assert status["joints"][0]["position_rad"] == pytest.approx(robot.home_rad[0], abs=0.01)
            goal = [str(x) for x in robot.goal_rad]
            _ctl(config, "move", *goal)
            status = _wait_state(config, ("holding",), 30.0)
            assert "backed off" in status["detail"], status
            assert status["last_event"] is not None
            latency = status["reaction_latency"]
            assert latency["count"] == 1
            answer = subprocess.run([sys.executable, "-m", "jointguard", "ctl", "--config", str(config), "move", *goal],
                                    capture_output=True, text=True, timeout=60)
            assert answer.returncode == 1 and "refused" in answer.stderr
        finally:
            if daemon is not None:
                code = stop(daemon)
                assert code == 0, daemon.log.read_text()[-3000:]
            stop(emu)
    assert not any(alive(pid) for pid in pids)
    events = _events(tmp_path)
    kinds = [e["kind"] for e in events]
    assert kinds[0] == "configuration" and kinds[-1] == "stopped"
    collision = next(e for e in events if e["kind"] == "collision")
    assert collision["joints"] and collision["fpga_reaction"] == "zero-g" and collision["daemon_reaction"] == "backoff"
    backoff = next(e for e in events if e["kind"] == "backoff")
    # the bus log (BLF, closed on SIGTERM: complete) has the event frame and the daemon's reaction after it
    frames = list(can.BLFReader(str(tmp_path / "logs" / "bus.blf")))
    event_cob = dev.profile.event_tpdo.cob_id
    reset_index, _ = object_of(dev.register_map["reaction_reset"])
    ids = [(f.arbitration_id, bytes(f.data)) for f in frames]
    collision_frame = next(k for k, (i, d) in enumerate(ids) if i == event_cob and d[2] == 2)
    reaction = next(k for k, (i, d) in enumerate(ids) if k > collision_frame and i == 0x601 and d[0] >> 5 == 1
                    and d[1] | d[2] << 8 == reset_index)
    assert frames[reaction].timestamp >= frames[collision_frame].timestamp
    # MCAP: the residual crosses the collision threshold on a joint of the event
    from mcap.reader import make_reader
    with open(tmp_path / "logs" / "signals.mcap", "rb") as f:
        joints = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/joints"])]
    j = collision["joints"][0]
    crossing = [abs(s["residual_nm"][j]) > s["collision_threshold_nm"][j] for s in joints]
    assert not crossing[0] and any(crossing)
    # the back-off went back along the path: its target is nearer the start than where it stopped
    start = np.asarray(robot.home_rad)
    target = np.asarray(backoff["target_rad"])
    hit = np.asarray(joints[crossing.index(True)]["position_rad"])
    assert np.linalg.norm(target - start) < np.linalg.norm(hit - start)


class _Watcher(can.Listener):
    """A plain python-can client on the bus: every frame with its receive time."""

    def __init__(self, config):
        self.bus = can.Bus(**config)
        self.frames = []
        self.notifier = can.Notifier(self.bus, [self], timeout=0.01)

    def on_message_received(self, msg):
        self.frames.append((time.monotonic(), msg.arbitration_id, bytes(msg.data)))

    def close(self):
        self.notifier.stop()
        self.bus.shutdown()


def test_sigkill_mid_move_node_reaches_its_safe_state_and_restart_resynchronizes(tmp_path):
    """SIGKILL of the daemon during a move: the node's heartbeat consumer (600 ms) sends EMCY
    0x8130 and runs its fault reaction by itself; a new daemon reads the node's state (fault),
    sends nothing that moves the arm (no NMT, no controlword, no segment), reports it and the
    arm stays where it stopped; ``ctl reset`` then enables it again."""
    dev = device(ROBOT)
    robot = dev.robot
    gains = pd_gain_codes(dev, np.asarray(robot.home_rad, dtype=float))
    pids = []
    with BusServer(0) as server:
        pids.append(server.pid)
        config = _config(tmp_path, server.config, gains)
        emu = _emulator(server.config, tmp_path / "run")
        pids.append(emu.pid)
        watcher = _Watcher(server.config)
        first = second = None
        try:
            time.sleep(2.0)
            first = _daemon(config, "first")
            pids.append(first.pid)
            _wait_stderr(first, "ready:")
            _wait_telemetry(config)
            from jointguard.daemon.control import request
            assert request(tmp_path / "ctl.sock", {"command": "move", "target_rad": list(robot.goal_rad)})["ok"]
            time.sleep(1.0)
            moving = _status(config)
            assert moving["state"] == "moving"
            stop(first, signal.SIGKILL)
            killed_at = time.monotonic()
            deadline = killed_at + 10.0
            emcy = None
            while emcy is None and time.monotonic() < deadline:
                emcy = next((t for t, i, d in watcher.frames if t > killed_at and i == 0x81 and d[:2] == b"\x30\x81"),
                            None)
                time.sleep(0.02)
            assert emcy is not None, "no EMCY 0x8130 after the daemon was killed"
            lost_after_s = emcy - killed_at
            assert lost_after_s < 0.6 + 0.5, lost_after_s         # consumer timeout + emulator lateness margin
            restart_at = time.monotonic()
            second = _daemon(config, "second")
            pids.append(second.pid)
            lines = _wait_stderr(second, "ready:")
            assert any("resynchronized" in line for line in lines), lines
            status = _status(config)
            assert status["state"] == "holding" and "fault" in status["detail"], status
            q1 = np.asarray([j["position_rad"] for j in status["joints"]])
            time.sleep(1.0)
            q2 = np.asarray([j["position_rad"] for j in _status(config)["joints"]])
            assert np.max(np.abs(q2 - q1)) < 1e-3, (q1, q2)          # the arm does not move
            sent = [(i, d) for t, i, d in watcher.frames if t > restart_at]
            assert not any(i == 0x000 for i, _ in sent)
            assert not any(i == 0x601 and d[0] >> 5 == 1 and d[1] | d[2] << 8 == 0x6040 for i, d in sent)
            segment_ids = {r.cob_id for r in dev.profile.rpdos}
            assert not any(i in segment_ids for i, _ in sent)
            reset = _ctl(config, "reset")
            assert reset["state"] == "ready", reset
        finally:
            watcher.close()
            if first is not None:
                stop(first, signal.SIGKILL)            # already killed unless the test failed before
            if second is not None:
                assert stop(second) == 0
            stop(emu)
    assert not any(alive(pid) for pid in pids)
    events = _events(tmp_path)
    assert sum(e["kind"] == "configuration" for e in events) == 2
    bring_ups = [e for e in events if e["kind"] == "bring_up"]
    assert [b["resynchronized"] for b in bring_ups] == [False, True]


def test_a_restarted_bus_server_is_reconnected_to(tmp_path):
    """The bus server stops and starts again on its port: the daemon goes ``disconnected``,
    reconnects, resynchronizes with the node (the node's model, in this process, attaches again
    too) and is ready, with nothing that moves the arm sent."""
    from test_daemon import NodeHarness
    from jointguard.host_tools.bus_server import free_port
    dev = device(ROBOT)
    gains = pd_gain_codes(dev, np.asarray(dev.robot.home_rad, dtype=float))
    port = free_port()
    server = BusServer(port).start()
    pids = [server.pid]
    daemon = None
    try:
        config = _config(tmp_path, server.config, gains, fmt="asc")
        with NodeHarness(server.config) as harness:
            daemon = _daemon(config)
            pids.append(daemon.pid)
            _wait_stderr(daemon, "ready:")
            _wait_telemetry(config)
            server.stop()
            _wait_stderr(daemon, "bus lost", 20.0)
            assert _status(config)["state"] in ("disconnected", "fault")
            server = BusServer(port).start()
            pids.append(server.pid)
            harness.reconnect()
            lines = _wait_stderr(daemon, "reconnected", 30.0)
            assert any("resynchronized" in line for line in lines if "reconnected" in line), lines
            # the node lost the daemon's heartbeat (600 ms) during the outage: it is in fault, by
            # itself; the daemon says so and waits for an explicit reset
            status = _wait_state(config, ("holding", "ready"), 10.0)
            if status["state"] == "holding":
                assert "fault" in status["detail"], status
                assert _ctl(config, "reset")["state"] == "ready"
            status = _wait_telemetry(config)
            assert status["state"] == "ready" and status["node"]["cia402"] == "operation_enabled"
            harness.adapter.errors.clear()
    finally:
        if daemon is not None:
            assert stop(daemon) == 0
        server.stop()
    assert not any(alive(pid) for pid in pids)
    kinds = [e["kind"] for e in _events(tmp_path)]
    assert "reconnected" in kinds and kinds[-1] == "stopped"
