"""Tests of daemon/: configuration, bring-up against the node's bit-exact model on a python-can
``virtual`` bus (host_tools.bitexact_node pumped in real time by a thread), refusals, heartbeat
supervision, reactions, logs, systemd notify datagrams and the control socket."""

from __future__ import annotations

import contextlib
import json
import math
import os
import pathlib
import socket
import stat
import subprocess
import sys
import threading
import time

import can
import pytest

from protocol_support import device, make_top

from jointguard.can_bus import socketcand_config
from jointguard.daemon.config import ConfigError, load_config
from jointguard.daemon.control import NoDaemon, request
from jointguard.daemon.master import BringUpError, state_of_statusword
from jointguard.daemon.motion import (QUINTIC_PEAK_ACCELERATION, QUINTIC_PEAK_VELOCITY, backoff_target, plan_move,
                                      quintic_duration_s, read_waypoints)
from jointguard.daemon.notify import Notifier, watchdog_interval_s
from jointguard.daemon.service import JointGuardDaemon
from jointguard.host_tools.bitexact_node import BitExactNode
from jointguard.host_tools.node_bus import NodeOnBus
from jointguard.protocol.device_files import eds_text
from jointguard.protocol.messages import STATE_STATUS_BITS, Cia402State
from jointguard.protocol.registers import REACTION_NAMES, object_of

CLOCK_HZ = 1_000_000
ROBOT = "paper-2r"
CPR = 65189.86469044033                  # paper-2r: encoder counts per joint rad (sim.robot_model.counts_per_rad)
REPO = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def eds_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("eds") / "paper_2r.eds"
    path.write_text(eds_text(device(ROBOT).profile))
    return path


_channels = iter(range(1_000_000))


def write_config(tmp_path, eds_file, channel, **sections) -> pathlib.Path:
    """A config on the virtual bus ``channel``; ``sections`` replace whole tables (TOML text)."""
    tables = {
        "bus": f'interface = "virtual"\nchannel = "{channel}"',
        "node": f'id = 1\neds = "{eds_file}"\nmaster_id = 127',
        "heartbeat": "node_period_ms = 50\nnode_timeout_ms = 400\ndaemon_period_ms = 50\ndaemon_timeout_ms = 1000",
        "telemetry": "sync_period_updates = 20\ndivider = 1",
        "observer": "gain_per_s = 60.0\ncontact_threshold_nm = [5.0, 5.0]\ncollision_threshold_nm = [8.0, 8.0]",
        "drive": "kr = 1.0",
        "motion": f"counts_per_rad = {CPR}\nvelocity_limit_rad_s = 1.0\nacceleration_limit_rad_s2 = 4.0",
        "reactions": 'contact = { fpga = "none", daemon = "none" }\ncollision = { fpga = "zero-g", daemon = "backoff" }\n'
                     'fault = "stop"\nbackoff_rad = 0.05',
        "logs": f'dir = "{tmp_path / "logs"}"\nbus_format = "asc"',
        "control": f'socket = "{tmp_path / "ctl.sock"}"',
    }
    tables.update(sections)
    text = "\n".join(f"[{name}]\n{body}\n" for name, body in tables.items() if body is not None)
    path = tmp_path / "daemon.toml"
    path.write_text(text)
    return path


class NodeHarness:
    """The node's bit-exact model on a virtual bus, its clock following the wall clock (a thread
    advances it and runs an update every ~2 ms with the sensor values in ``currents``,
    ``positions``): the arm stands at q = 0 (no gravity torque)."""

    def __init__(self, channel: str, refuse=None):
        dev = device(ROBOT)
        self.profile = dev.profile
        self.node = BitExactNode(dev.profile, make_top(dev), CLOCK_HZ)
        if refuse is not None:                       # a node that refuses one object's writes
            original = self.node._sdo

            def sdo(data, original=original):
                index, sub = data[1] | data[2] << 8, data[3]
                if data[0] >> 5 == 1 and (index, sub) == refuse:
                    self.node._answer(bytes([0x80, data[1], data[2], sub]) + (0x06090030).to_bytes(4, "little"))
                    return
                original(data)
            self.node._sdo = sdo
        self.bus_config = channel if isinstance(channel, dict) else {"interface": "virtual", "channel": channel}
        self.bus = can.Bus(**self.bus_config)
        self.currents = [0, 0]               # Q6.11 A codes
        self.positions = [0, 0]
        self.paused = threading.Event()
        self.send_failures = 0
        self._stop = threading.Event()
        self.adapter = NodeOnBus(self.node, self.bus)
        self._thread = threading.Thread(target=self._pump, daemon=True)

    def __enter__(self):
        self.adapter.__enter__()
        self._thread.start()
        return self

    def _pump(self):
        last = time.monotonic()
        while not self._stop.wait(0.002):
            now = time.monotonic()
            cycles = int((now - last) * CLOCK_HZ)
            last += cycles / CLOCK_HZ
            if self.paused.is_set():
                continue
            try:
                self.adapter.advance(cycles)
                self.adapter.update(list(self.currents), list(self.positions), [0, 0])
            except (can.CanError, OSError):          # the bus server is gone (restart test)
                self.send_failures += 1

    def reconnect(self):
        """A new bus (after a bus server restart); the node's state is kept."""
        self.paused.set()
        time.sleep(0.02)
        self.adapter.__exit__(None, None, None)
        try:
            self.bus.shutdown()
        except Exception:                            # its server is gone: nothing to close politely
            self.bus._is_shutdown = True             # (python-can's flag; its __del__ would try again)
        self.bus = can.Bus(**self.bus_config)
        self.adapter = NodeOnBus(self.node, self.bus)
        self.adapter.__enter__()
        self.paused.clear()

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.adapter.__exit__(*exc)
        self.bus.shutdown()
        assert self.adapter.errors == []

    def read(self, name, joint=None):
        rmap = self.profile.register_map
        reg = rmap[name, joint]
        with self.adapter.lock:
            return reg.code_of(self.node.top.read(reg.address)[1])


class BusRecorder(can.Listener):
    """Every frame seen on the virtual bus by a third party."""

    def __init__(self, channel):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.frames = []
        self.notifier = can.Notifier(self.bus, [self], timeout=0.01)

    def on_message_received(self, msg):
        self.frames.append(msg)

    def close(self):
        self.notifier.stop()
        self.bus.shutdown()


def channel_name() -> str:
    return f"daemon-test-{os.getpid()}-{next(_channels)}"


def wait_until(predicate, timeout_s=5.0, what="condition"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def events_of(config):
    path = config.log_dir / "events.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()]


# ----------------------------------------------------------------------------- configuration
def test_example_config_is_valid_against_the_exported_eds(tmp_path, eds_file):
    text = (REPO / "daemon" / "example.toml").read_text().replace('eds = "paper_2r.eds"', f'eds = "{eds_file}"')
    path = tmp_path / "example.toml"
    path.write_text(text)
    config = load_config(path)
    assert config.n_joints == 2 and config.update_hz == pytest.approx(1000.0)
    assert config.reactions["collision"].daemon == "backoff" and config.csp_supported
    assert config.bus == socketcand_config()                # the default bus server, as bus serve prints it
    gains = [v for v in config.node_values if v.name.startswith("gain_per_s")]
    assert [v.raw for v in gains] == [round(60.0 / config.od[0x2010][1].factor)] * 2
    codes = {v.key: v.raw for v in config.node_values}
    assert codes["reactions.collision.fpga"] == REACTION_NAMES.index("zero-g")


@pytest.mark.parametrize("sections, message", [
    ({"observer": "gain_per_s = 5000.0"}, "observer.gain_per_s[1] = 5000 out of range; expected 0 .. 1000 1/s"),
    ({"observer": "collision_threshold_nm = [2.0, -1.0]"}, "observer.collision_threshold_nm[2] = -1 out of range"),
    ({"telemetry": "sync_period_updates = 0"}, "telemetry.sync_period_updates = 0 out of range; expected 1 .. 65535"),
    ({"heartbeat": "node_period_ms = 70000"}, "heartbeat.node_period_ms = 70000 out of range; expected 1 .. 65535 ms"),
    ({"observer": "no_such_object = 1"}, "observer.no_such_object: no object named"),
    ({"observer": "residual = 1"}, "is not writable"),
    ({"reactions": 'collision = { fpga = "explode", daemon = "hold" }'}, "reactions.collision.fpga = 'explode'"),
    ({"bus": 'interface = "udp_multicast"\nchannel = "x"'}, "udp_multicast"),
    ({"telemetry": "divider = 3"}, "expected a power of two"),
])
def test_out_of_range_values_are_refused_before_any_frame(tmp_path, eds_file, sections, message):
    """load_config refuses (one line naming key, value and the EDS range); the CLI exits 2 and
    not one frame reaches the bus."""
    channel = channel_name()
    path = write_config(tmp_path, eds_file, channel, **sections)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert message in str(info.value) and "\n" not in str(info.value)
    recorder = BusRecorder(channel)
    try:
        result = subprocess.run([sys.executable, "-c", "import sys; from jointguard.cli import main; "
                                 f"sys.exit(main(['daemon', '--config', {str(path)!r}]))"],
                                capture_output=True, text=True, timeout=60)
    finally:
        recorder.close()
    assert result.returncode == 2, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and message in result.stderr
    assert recorder.frames == []


def test_malformed_config_exits_2_with_one_line(tmp_path, eds_file):
    path = tmp_path / "bad.toml"
    path.write_text("[bus\ninterface = virtual\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(path)
    missing = write_config(tmp_path, eds_file, "x", node='id = 1\neds = "nowhere.eds"')
    with pytest.raises(ConfigError, match="node.eds = 'nowhere.eds': no such file"):
        load_config(missing)
    from jointguard.cli import main
    assert main(["daemon", "--config", str(path)]) == 2


def test_out_of_range_value_refused_in_process_sends_nothing(tmp_path, eds_file):
    """The same on a virtual bus in this process: with a node answering on the bus, a refused
    value leaves the bus silent (the node's boot-up frame is the only one)."""
    channel = channel_name()
    path = write_config(tmp_path, eds_file, channel, observer="contact_threshold_nm = 100.0")
    recorder = BusRecorder(channel)
    try:
        with pytest.raises(ConfigError, match=r"contact_threshold_nm\[1\] = 100 out of range; expected 0 \.\. 72\.72"):
            JointGuardDaemon(load_config(path))
        time.sleep(0.1)
    finally:
        recorder.close()
    assert recorder.frames == []


# ----------------------------------------------------------------------------- pure parts
def test_statusword_decoding_inverts_the_protocol_table():
    for state in Cia402State:
        for extra in (0, 1 << 9, 1 << 8, 3 << 14, 1 << 7):
            assert state_of_statusword(STATE_STATUS_BITS[state] | extra) == state


def test_quintic_duration_meets_the_limits_exactly():
    d, v, a = 0.8, 1.0, 2.0
    t = quintic_duration_s(d, v, a)
    assert QUINTIC_PEAK_VELOCITY * d / t <= v + 1e-12 and QUINTIC_PEAK_ACCELERATION * d / t ** 2 <= a + 1e-12
    assert math.isclose(QUINTIC_PEAK_VELOCITY * d / t, v) or math.isclose(QUINTIC_PEAK_ACCELERATION * d / t ** 2, a)
    # the closed-form peaks of s(τ) = 10τ³ − 15τ⁴ + 6τ⁵, sampled
    taus = [k / 10000 for k in range(10001)]
    ds = max(30 * x ** 2 - 60 * x ** 3 + 30 * x ** 4 for x in taus)
    dds = max(abs(60 * x - 180 * x ** 2 + 120 * x ** 3) for x in taus)
    assert ds == pytest.approx(QUINTIC_PEAK_VELOCITY, rel=1e-6) and dds == pytest.approx(QUINTIC_PEAK_ACCELERATION, rel=1e-4)
    seg = plan_move([0, 0], [0.5, -0.25], [CPR, CPR], [1.0, 1.0], [2.0, 2.0], 1000.0)
    assert seg.targets_counts == (round(0.5 * CPR), round(-0.25 * CPR))
    assert seg.duration_updates == math.ceil(quintic_duration_s(0.5, 1.0, 2.0) * 1000)


def test_waypoints_and_backoff_path(tmp_path):
    f = tmp_path / "w.txt"
    f.write_text("# two joints\n0.1, 0.2\n0.3 0.4  # second\n\n")
    assert read_waypoints(f, 2) == [[0.1, 0.2], [0.3, 0.4]]
    f.write_text("0.1\n")
    with pytest.raises(ValueError, match="line 1: 1 values; expected 2"):
        read_waypoints(f, 2)
    path = [(0.01 * k, 0.0) for k in range(11)]                 # 0 .. 0.1 rad along joint 1
    assert backoff_target(path, 0.035) == pytest.approx([0.065, 0.0])
    assert backoff_target(path, 1.0) == pytest.approx([0.0, 0.0])
    assert backoff_target([], 0.1) is None


# ----------------------------------------------------------------------------- systemd notify
def test_notify_datagrams_reach_a_local_notify_socket(tmp_path, monkeypatch):
    address = str(tmp_path / "notify.sock")
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(address)
    server.settimeout(2.0)
    try:
        monkeypatch.setenv("NOTIFY_SOCKET", address)
        monkeypatch.setenv("WATCHDOG_USEC", "3000000")
        monkeypatch.delenv("WATCHDOG_PID", raising=False)
        assert watchdog_interval_s() == pytest.approx(1.5)
        monkeypatch.setenv("WATCHDOG_PID", str(os.getpid() + 1))
        assert watchdog_interval_s() is None
        n = Notifier()
        assert n.ready("up") and n.watchdog() and n.status("moving  to\n 1") and n.stopping()
        got = [server.recv(4096).decode() for _ in range(4)]
        assert got == ["READY=1\nSTATUS=up", "WATCHDOG=1", "STATUS=moving to 1", "STOPPING=1"]
        n.close()
    finally:
        server.close()
    monkeypatch.delenv("NOTIFY_SOCKET")
    assert not Notifier().enabled and Notifier().ready() is False


# ----------------------------------------------------------------------------- bring-up on the node's model
def test_bring_up_writes_verifies_and_enables_operation(tmp_path, eds_file, monkeypatch):
    channel = channel_name()
    config = load_config(write_config(tmp_path, eds_file, channel))
    notify_path = str(tmp_path / "notify.sock")
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(notify_path)
    server.settimeout(3.0)
    with NodeHarness(channel) as harness:
        daemon = JointGuardDaemon(config, notifier=Notifier(notify_path))
        try:
            daemon.start()
            assert daemon.bringup.resynchronized is False
            rmap = harness.profile.register_map
            for j in range(2):
                reg = rmap["collision_threshold_nm", j]
                assert harness.read("collision_threshold_nm", j) == round(8.0 * 2 ** reg.frac_bits)
                assert harness.read("gain_per_s", j) == round(60.0 * 2 ** rmap["gain_per_s", j].frac_bits)
            assert harness.read("collision_reaction") == REACTION_NAMES.index("zero-g")
            assert harness.node.store["consumer_heartbeat"] == 127 << 16 | 1000
            assert harness.node.store["sync_period_updates"] == 20
            assert state_of_statusword(daemon.bringup.statusword) == Cia402State.OPERATION_ENABLED
            assert harness.node.cia402 == Cia402State.OPERATION_ENABLED
            wait_until(lambda: daemon.telemetry.sample_count >= 3, what="telemetry")
            assert daemon.state == "ready"
            status = request(config.socket_path, {"command": "status"})
            assert status["ok"] and status["node"]["cia402"] == "operation_enabled"
            assert status["joints"][0]["collision_threshold_nm"] == pytest.approx(8.0)
            assert stat.S_IMODE(os.stat(config.socket_path).st_mode) == 0o600
            datagram = server.recv(4096).decode()
            while not datagram.startswith("READY=1"):
                datagram = server.recv(4096).decode()
            assert "STATUS=ready" in datagram
        finally:
            daemon.close()
            server.close()
    kinds = [e["kind"] for e in events_of(config)]
    assert kinds[0] == "configuration" and "bring_up" in kinds and kinds[-1] == "stopped"
    assert not config.socket_path.exists()


def test_a_refused_write_stops_bring_up_naming_object_value_and_abort(tmp_path, eds_file):
    channel = channel_name()
    config = load_config(write_config(tmp_path, eds_file, channel))
    index, sub = object_of(device(ROBOT).register_map["contact_threshold_nm", 1])
    with NodeHarness(channel, refuse=(index, sub)) as harness:
        daemon = JointGuardDaemon(config)
        try:
            with pytest.raises(BringUpError) as info:
                daemon.start()
        finally:
            daemon.close()
        text = str(info.value)
        assert "contact_threshold_nm_2 (0x2011 sub 2)" in text and "0x06090030 (value_range)" in text
        assert f"= {round(5.0 / config.od[0x2011][2].factor)}" in text
        # nothing after the refusal: the collision thresholds keep the node's defaults, the node is not started
        assert harness.read("collision_threshold_nm", 0) == harness.profile.register_map["collision_threshold_nm", 0].reset_code
        assert harness.node.cia402 == Cia402State.SWITCH_ON_DISABLED


def test_node_heartbeat_timeout_puts_the_daemon_into_fault(tmp_path, eds_file):
    channel = channel_name()
    config = load_config(write_config(tmp_path, eds_file, channel))
    err = _Lines()
    with NodeHarness(channel) as harness:
        daemon = JointGuardDaemon(config, err=err)
        runner = threading.Thread(target=daemon.run, daemon=True)
        try:
            daemon.start()
            runner.start()
            time.sleep(0.3)
            assert daemon.state == "ready"
            harness.paused.set()                       # the node falls silent
            wait_until(lambda: daemon.state == "fault", 3.0, "fault")
            assert "heartbeat lost" in daemon.state_detail and "timeout 400 ms" in daemon.state_detail
            wait_until(lambda: any("FAULT: node 1 heartbeat lost" in line for line in err.lines), 2.0,
                       "the fault said on stderr")
            answer = request(config.socket_path, {"command": "move", "target_rad": [0.1, 0.0]})
            assert not answer["ok"] and "the daemon is fault" in answer["error"]
        finally:
            daemon.request_stop()
            daemon.close()
    faults = [e for e in events_of(config) if e["kind"] == "fault"]
    assert faults and faults[0]["reason"] == "node_heartbeat_lost" and faults[0]["silent_ms"] >= 400


class _Lines:
    def __init__(self):
        self.lines = []

    def write(self, text):
        self.lines.extend(line for line in text.splitlines() if line)

    def flush(self):
        pass


@contextlib.contextmanager
def running_daemon(config):
    """The daemon started and run in a thread; stopped and closed at the end of the block."""
    daemon = JointGuardDaemon(config)
    runner = threading.Thread(target=daemon.run, daemon=True)
    try:
        daemon.start()
        runner.start()
        yield daemon
    finally:
        daemon.request_stop()
        runner.join(2.0)
        daemon.close()


def move_then_collide(daemon, config, harness):
    """The daemon moves joint 1 towards 0.2 rad, the harness's arm reaches 0.1 rad (the path the
    daemon records), then +3.9 A on joint 1: a collision."""
    wait_until(lambda: daemon.telemetry.sample_count >= 3, what="telemetry")
    move = request(config.socket_path, {"command": "move", "target_rad": [0.2, 0.0]})
    assert move["ok"], move
    wait_until(lambda: len(daemon._path) >= 3, what="path recorded")
    harness.positions = [round(0.1 * CPR), 0]
    wait_until(lambda: len(daemon._path) >= 6, what="path recorded")
    harness.currents = [8000, 0]


def test_collision_then_backoff_and_logs(tmp_path, eds_file):
    """A current step makes the observer's residual cross both thresholds: the node sends its
    event frames; the daemon logs the collision, sends reaction_reset then a back-off segment,
    holds, and resumes only after ctl reset.  The bus log, MCAP and event log are decoded."""
    channel = channel_name()
    config = load_config(write_config(tmp_path, eds_file, channel))
    recorder = BusRecorder(channel)
    with NodeHarness(channel) as harness:
        daemon = JointGuardDaemon(config)
        runner = threading.Thread(target=daemon.run, daemon=True)
        try:
            daemon.start()
            runner.start()
            move_then_collide(daemon, config, harness)
            wait_until(lambda: daemon.state == "holding", 5.0, "back-off done")
            answer = request(config.socket_path, {"command": "move", "target_rad": [0.0, 0.0]})
            assert not answer["ok"] and "holding" in answer["error"]
            harness.currents = [0, 0]
            wait_until(lambda: abs(daemon.telemetry.latest.residual_nm[0]) < 4.0, 5.0, "residual back")
            answer = request(config.socket_path, {"command": "reset"})
            assert answer["ok"] and answer["state"] == "ready", answer
            status = request(config.socket_path, {"command": "status"})
            assert status["last_event"]["kind"] in ("collision", "reset", "state", "contact")
        finally:
            daemon.request_stop()
            daemon.close()
            recorder.close()
    events = events_of(config)
    collisions = [e for e in events if e["kind"] == "collision"]
    assert collisions and collisions[0]["joints"] == [0] and collisions[0]["daemon_reaction"] == "backoff"
    backoff = [e for e in events if e["kind"] == "backoff"]
    assert backoff and backoff[0]["target_rad"][0] == pytest.approx(0.1 - 0.05, abs=1e-3)
    # latency: event frame → the first reaction frame (an SDO download of reaction_reset)
    assert len(daemon.latencies_s) >= 1 and 0 <= daemon.latencies_s[0] < 1.0
    # ... of which inside the daemon (python-can handed it the frame → the reaction frame sent): no more
    assert len(daemon.internal_latencies_s) == len(daemon.latencies_s)
    assert 0 <= daemon.internal_latencies_s[0] <= daemon.latencies_s[0] + 1e-3
    assert daemon.latency_summary()["internal"]["count"] == len(daemon.latencies_s)
    # the bus log (ASC) holds the event frame, the reaction_reset request and the back-off RPDO
    frames = list(can.LogReader(str(config.log_dir / "bus.asc")))
    profile = harness.profile
    event_cob = profile.event_tpdo.cob_id
    reset_index, _ = object_of(profile.register_map["reaction_reset"])
    ids = [(f.arbitration_id, bytes(f.data)) for f in frames]
    first_event = next(k for k, (i, _) in enumerate(ids) if i == event_cob)
    collision_frame = next(k for k, (i, d) in enumerate(ids) if i == event_cob and d[2] == 2)
    reaction = next(k for k, (i, d) in enumerate(ids) if k > collision_frame and i == 0x601 and d[0] >> 5 == 1
                    and d[1] | d[2] << 8 == reset_index)
    assert first_event < collision_frame < reaction
    # the latency the daemon kept is the one its bus log shows
    assert frames[reaction].timestamp - frames[collision_frame].timestamp == pytest.approx(daemon.latencies_s[0], abs=2e-3)
    seg = profile.segment_rpdo(0).cob_id
    backoff_frames = [d for i, d in ids[reaction:] if i == seg]
    assert backoff_frames and abs(int.from_bytes(backoff_frames[0][:4], "little", signed=True)
                                     - (round(0.1 * CPR) - 0.05 * CPR)) <= 1
    # the third party saw the same frames the daemon logged as sent
    seen = {(m.arbitration_id, bytes(m.data)) for m in recorder.frames}
    assert ids[reaction] in seen
    # MCAP: the residual of joint 1 crosses the collision threshold
    from mcap.reader import make_reader
    with open(config.log_dir / "signals.mcap", "rb") as f:
        reader = make_reader(f)
        joints = [json.loads(m.data) for _, ch, m in reader.iter_messages(topics=["/joints"])]
    with open(config.log_dir / "signals.mcap", "rb") as f:
        topics = {ch.topic for _, ch, _ in make_reader(f).iter_messages()}
    assert {"/joints", "/events"} <= topics
    above = [abs(j["residual_nm"][0]) > j["collision_threshold_nm"][0] for j in joints]
    assert any(above) and not above[0]


def test_backoff_refused_as_reaction_active_is_offered_again(tmp_path, eds_file):
    """Between the daemon's statusword read (the reaction left) and its back-off segment, a flag
    of joint 2 rises (the arm still leans on what it hit): the FPGA enters its reaction again
    and refuses the segment, ``segment_status`` 2.  The daemon resets the reaction again, waits
    for it to be left, re-plans and offers the back-off again: it is accepted, the daemon holds."""
    channel = channel_name()
    config = load_config(write_config(tmp_path, eds_file, channel))
    with NodeHarness(channel) as harness:
        seg = harness.profile.segment_rpdo(0).cob_id
        original = harness.adapter._receive
        armed = {"push": True, "refused": []}
        daemons = []

        def receive(can_id, data):
            if can_id == seg and armed["push"] and daemons and daemons[0].state == "reacting" \
                    and harness.node.top.control.reaction == 0:
                armed["push"] = False                # joint 2 crosses its thresholds now, before the segment
                with harness.adapter.lock:
                    for _ in range(2000):
                        harness.node.update([8000, 8000], list(harness.positions), [0, 0])
                        if harness.node.top.control.reaction != 0:
                            break
                    harness.adapter._flush()
                original(can_id, data)
                armed["refused"].append(harness.read("segment_status"))
                return
            original(can_id, data)

        harness.adapter._receive = receive
        with running_daemon(config) as daemon:
            daemons.append(daemon)
            move_then_collide(daemon, config, harness)
            wait_until(lambda: daemon.state == "holding", 8.0, "back-off done")
            harness.currents = [0, 0]
    assert armed["refused"] == [2]                   # REFUSE_INHIBITED: "reaction active"
    events = events_of(config)
    backoff = [e for e in events if e["kind"] == "backoff"]
    assert backoff[0]["target_rad"][0] == pytest.approx(0.05, abs=1e-3)
    assert [e.get("refused") for e in backoff[1:]] == ["reaction active"]
    assert daemon.state != "fault"


def test_restarted_daemon_resynchronizes_without_moving(tmp_path, eds_file):
    """A second daemon meets a running node: no NMT command, no controlword, no segment; it
    reads the state and goes on."""
    channel = channel_name()
    config = load_config(write_config(tmp_path, eds_file, channel))
    with NodeHarness(channel) as harness:
        first = JointGuardDaemon(config)
        try:
            first.start()
        finally:
            first.close()                           # a graceful stop: the node keeps running (its consumer is 1 s)
        recorder = BusRecorder(channel)
        second = JointGuardDaemon(load_config(write_config(tmp_path, eds_file, channel)))
        try:
            second.start()
            assert second.bringup.resynchronized and second.bringup.written == {}
            assert second.state == "ready"
        finally:
            second.close()
            recorder.close()
        sent = [(m.arbitration_id, bytes(m.data)) for m in recorder.frames]
        assert not any(i == 0x000 for i, _ in sent)                                   # no NMT
        assert not any(i == 0x601 and d[0] >> 5 == 1 and d[1] | d[2] << 8 == 0x6040 for i, d in sent)
        segments = {r.cob_id for r in harness.profile.rpdos}
        assert not any(i in segments for i, _ in sent)
        assert harness.node.cia402 == Cia402State.OPERATION_ENABLED


# ----------------------------------------------------------------------------- ctl
def test_ctl_without_a_daemon_says_so_in_one_line(tmp_path):
    path = tmp_path / "none.sock"
    with pytest.raises(NoDaemon, match="does not exist"):
        request(path, {"command": "status"})
    result = subprocess.run([sys.executable, "-m", "jointguard", "ctl", "--socket", str(path), "status", "--json"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 1
    assert result.stderr.strip() == f"jointguard ctl: no daemon running: control socket {path} does not exist"
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))
    stale.close()                                    # a socket file nobody listens on
    with pytest.raises(NoDaemon, match="nothing answers"):
        request(path, {"command": "status"})


def test_ctl_status_json_against_a_running_daemon(tmp_path, eds_file):
    channel = channel_name()
    config = load_config(write_config(tmp_path, eds_file, channel))
    with NodeHarness(channel):
        daemon = JointGuardDaemon(config)
        try:
            daemon.start()
            wait_until(lambda: daemon.telemetry.sample_count >= 2, what="telemetry")
            result = subprocess.run([sys.executable, "-m", "jointguard", "ctl", "--socket", str(config.socket_path),
                                     "status", "--json"], capture_output=True, text=True, timeout=60)
            assert result.returncode == 0, result.stderr
            status = json.loads(result.stdout)
            assert status["state"] == "ready" and len(status["joints"]) == 2
            assert status["joints"][1]["contact_threshold_nm"] == pytest.approx(5.0)
            result = subprocess.run([sys.executable, "-m", "jointguard", "ctl", "--socket", str(config.socket_path),
                                     "reaction", "collision", "--fpga", "stop", "--daemon", "hold"],
                                    capture_output=True, text=True, timeout=60)
            assert result.returncode == 0, result.stderr
            assert daemon.config.reactions["collision"].daemon == "hold"
        finally:
            daemon.close()


def test_admittance_streams_csp_setpoints_along_the_residual(tmp_path, eds_file):
    """Collision with ``daemon = "admittance"``: reaction_reset, mode 8, then every SYNC a CSP
    setpoint q_d += T·K_A·r̂ (rate limited); ``ctl reset`` returns to segments."""
    channel = channel_name()
    reactions = ('contact = { fpga = "none", daemon = "none" }\ncollision = { fpga = "zero-g", daemon = "admittance" }\n'
                 'admittance_gain = 0.01\nadmittance_speed_limit_rad_s = 0.5')
    config = load_config(write_config(tmp_path, eds_file, channel, reactions=reactions))
    recorder = BusRecorder(channel)
    with NodeHarness(channel) as harness:
        daemon = JointGuardDaemon(config)
        runner = threading.Thread(target=daemon.run, daemon=True)
        try:
            daemon.start()
            runner.start()
            wait_until(lambda: daemon.telemetry.sample_count >= 3, what="telemetry")
            harness.currents = [8000, 0]
            wait_until(lambda: daemon.state == "admittance", 5.0, "admittance")
            assert harness.node.store["mode"] == 8
            csp = harness.profile.csp_rpdos[0].cob_id
            wait_until(lambda: sum(m.arbitration_id == csp for m in recorder.frames) >= 5, 5.0, "CSP setpoints")
            # the setpoints of this admittance only: after the reset the push (still there) may be
            # detected again and start a new admittance from where the arm is then
            frames = list(recorder.frames)
            answer = request(config.socket_path, {"command": "reset"})
            assert answer["ok"], answer
            assert harness.node.store["mode"] == 7
        finally:
            daemon.request_stop()
            daemon.close()
            recorder.close()
    targets = [int.from_bytes(m.data[:4], "little", signed=True) for m in frames if m.arbitration_id == csp]
    steps = [b - a for a, b in zip(targets, targets[1:])]
    # r̂ < 0 on joint 1 (a push against +current): the setpoint walks the negative way, at most
    # 0.5 rad/s · T per SYNC (T = 20 updates / 1 kHz), and at least one step moves
    period = 20 / 1000
    assert all(s <= 0 for s in steps) and any(s < 0 for s in steps)
    assert all(abs(s) <= math.ceil(0.5 * period * CPR) for s in steps)
    residual = -13.5                               # about what the observer shows for this step (N·m)
    assert min(steps) >= round(0.01 * residual * 1.2 * period * CPR) - 1


def test_watch_view_renders_residuals_against_thresholds():
    from rich.console import Console
    from jointguard.daemon.cli import _watch_table
    status = {"state": "ready", "detail": "", "node": {"cia402": "operation_enabled", "reaction": "none"},
              "joints": [{"position_rad": 0.1, "current_a": 0.5, "residual_nm": 3.0, "contact_threshold_nm": 1.0,
                          "collision_threshold_nm": 2.0},
                         {"position_rad": -0.2, "current_a": 0.0, "residual_nm": 0.5, "contact_threshold_nm": 1.0,
                          "collision_threshold_nm": 2.0}],
              "last_event": {"kind": "collision", "time": 0, "joints": [0]}}
    console = Console(record=True, width=140)
    console.print(_watch_table(status))
    text = console.export_text()
    assert "+3.000" in text and "+0.500" in text and "collision" in text and "operation_enabled" in text


def test_a_silent_bus_stops_bring_up_with_one_line(tmp_path, eds_file):
    channel = channel_name()
    config = load_config(write_config(tmp_path, eds_file, channel, control=f'socket = "{tmp_path / "c.sock"}"\n'
                                                                           "bringup_timeout_s = 0.5"))
    daemon = JointGuardDaemon(config)
    try:
        started = time.monotonic()
        with pytest.raises(BringUpError, match="node 1 does not answer SDO .* within 0.5 s"):
            daemon.start()
        assert time.monotonic() - started < 5.0
    finally:
        daemon.close()


def test_watchdog_at_half_watchdog_usec_and_stopping(tmp_path, eds_file, monkeypatch):
    """Under systemd (NOTIFY_SOCKET, WATCHDOG_USEC = 200 ms): READY=1 after bring-up, WATCHDOG=1
    about every 100 ms from the supervision loop, STATUS= on state changes, STOPPING=1 at close."""
    channel = channel_name()
    config = load_config(write_config(tmp_path, eds_file, channel))
    address = str(tmp_path / "notify.sock")
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(address)
    server.settimeout(0.05)
    monkeypatch.setenv("NOTIFY_SOCKET", address)
    monkeypatch.setenv("WATCHDOG_USEC", "200000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    got = []
    reading = threading.Event()

    def read():
        while not reading.is_set():
            try:
                got.append(server.recv(4096).decode())
            except socket.timeout:
                pass
    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    with NodeHarness(channel), running_daemon(config):
        time.sleep(1.0)
    time.sleep(0.2)
    reading.set()
    reader.join(1.0)
    server.close()
    ready = next(k for k, d in enumerate(got) if d.startswith("READY=1"))
    watchdogs = [k for k, d in enumerate(got) if d == "WATCHDOG=1"]
    assert all(k > ready for k in watchdogs) and 7 <= len(watchdogs) <= 12, got
    assert got[-1].startswith("STOPPING=1")
    assert any(d.startswith("STATUS=ready") for d in got)


def test_waypoint_file_is_sent_as_segments_in_order(tmp_path, eds_file):
    channel = channel_name()
    config = load_config(write_config(tmp_path, eds_file, channel))
    waypoints = tmp_path / "path.txt"
    waypoints.write_text("0.01 0.0\n0.02, -0.01  # second\n")
    recorder = BusRecorder(channel)
    with NodeHarness(channel) as harness:
        daemon = JointGuardDaemon(config)
        try:
            daemon.start()
            wait_until(lambda: daemon.telemetry.sample_count >= 2, what="telemetry")
            answer = request(config.socket_path, {"command": "move", "waypoints": str(waypoints)})
            assert answer["ok"] and answer["waypoints_rad"] == [[0.01, 0.0], [0.02, -0.01]]
            wait_until(lambda: daemon.state == "ready", 10.0, "move done")
        finally:
            daemon.close()
            recorder.close()
    seg1 = harness.profile.segment_rpdo(0).cob_id
    seg2 = harness.profile.segment_rpdo(1).cob_id
    j1 = [int.from_bytes(m.data[:4], "little", signed=True) for m in recorder.frames if m.arbitration_id == seg1]
    j2 = [int.from_bytes(m.data[:4], "little", signed=True) for m in recorder.frames if m.arbitration_id == seg2]
    assert j1 == [round(0.01 * CPR), round(0.02 * CPR)] and j2 == [0, round(-0.01 * CPR)]
    kinds = [e["kind"] for e in events_of(config)]
    assert "move" in kinds and "move_done" in kinds


def test_late_answers_to_the_boot_probes_are_dropped_before_bring_up_goes_on():
    """A node that came up late answers every probe it received while booting; those answers
    must not be taken for the next transfers' (they were: "Node returned a value for 0x1000")."""
    import queue as queue_module
    from types import SimpleNamespace

    from jointguard.daemon.master import _drain_late_answers
    responses = queue_module.Queue()
    node = SimpleNamespace(sdo=SimpleNamespace(responses=responses))
    for _ in range(3):
        responses.put(bytes([0x43, 0x00, 0x10, 0x00, 0x92, 0x01, 0x00, 0x00]))
    late = threading.Timer(0.1, lambda: responses.put(bytes(8)))     # one more, a little later
    late.start()
    _drain_late_answers(node, quiet_s=0.3)
    late.join()
    assert responses.empty()
