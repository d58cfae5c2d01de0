"""Shared set-up of the emulator's multi-process tests and benchmarks: processes started and
stopped by PID, and a CANopen master (the ``canopen`` package) that brings the emulated node up
and moves the arm with SYNC-driven segments, in lockstep (it waits for the node's last TPDO after
each SYNC, so that the frames it sends are the same, in the same order, run after run)."""

from __future__ import annotations

import os
import pathlib
import queue
import signal
import subprocess
import sys
import time

import can
import canopen

from jointguard.can_bus import bus_arguments
from jointguard.host_tools.loop_controllers import FpgaJointController
from jointguard.protocol.messages import HEARTBEAT_BASE, NmtCommand
from jointguard.protocol.registers import object_of
from jointguard.sim.dynamics import Dynamics

ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def _default_sigint() -> None:
    """In the child before exec: SIGINT at its default and not blocked, whatever the test process
    inherited or set (an ignored or blocked disposition survives exec, and a ``can_logger`` told to
    stop by SIGINT then never writes its .blf)."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start(args, **kw) -> subprocess.Popen:
    """A child process (own stdout/stderr pipes unless given)."""
    kw.setdefault("stdout", subprocess.PIPE)
    kw.setdefault("stderr", subprocess.PIPE)
    return subprocess.Popen(args, env=ENV, stdin=subprocess.DEVNULL, preexec_fn=_default_sigint, **kw)


def wait_for_line(process: subprocess.Popen, text: str, timeout_s: float = 30.0) -> str:
    """Read the child's stdout until a line containing ``text``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = process.stdout.readline().decode(errors="replace")
        if text in line:
            return line
        if not line and process.poll() is not None:
            break
    raise AssertionError(f"no line with {text!r} from pid {process.pid} (exit {process.poll()})")


def stop(process: subprocess.Popen, sig=signal.SIGTERM, timeout_s: float = 30.0) -> int:
    """Signal the child by PID and reap it (SIGKILL after ``timeout_s``); its exit code."""
    if process.poll() is None:
        os.kill(process.pid, sig)
        try:
            process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.kill(process.pid, signal.SIGKILL)
            process.wait()
    return process.returncode


def alive(pid: int) -> bool:
    """Whether ``pid`` names a process that is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except FileNotFoundError:
        return False


def listen_addresses(port: int) -> set[str]:
    """Local addresses of the sockets listening on ``port`` (/proc/net/tcp, hex little-endian:
    ``0100007F`` is 127.0.0.1)."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = open(table).read().splitlines()[1:]
        except FileNotFoundError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            address, hex_port = local.split(":")
            if int(hex_port, 16) == port and state == "0A":
                found.add(address)
    return found


def can_logger(config: dict, path) -> subprocess.Popen:
    """python-can's ``can_logger`` recording the bus into ``path`` (format by suffix), once connected
    (the settings beyond interface and channel — socketcand's host, port — as ``--bus-kwargs``)."""
    extra = [f"{key}={value}" for key, value in config.items() if key not in ("interface", "channel")]
    # its stderr to a file, not a pipe nobody reads: python-can's socketcand client logs a warning
    # for every frame split between two TCP reads, and a full pipe would block the logger (it
    # then missed SIGINT and was killed before writing its .blf)
    errors = open(pathlib.Path(path).with_suffix(".stderr"), "wb")
    process = start([sys.executable, "-m", "can.logger", "-i", config["interface"], "-c", config["channel"],
                     *(["--bus-kwargs", *extra] if extra else []), "-f", str(path)], stderr=errors)
    errors.close()
    wait_for_line(process, "Connected to")
    return process


def emulator(config: dict, out_dir, robot: str = "paper-2r", *extra) -> subprocess.Popen:
    """``jointguard emulate`` on the bus (lockstep unless ``extra`` says otherwise)."""
    timing = [] if "--realtime" in extra else ["--lockstep"]
    return start([sys.executable, "-m", "jointguard", "emulate", "--robot", robot, *timing, *bus_arguments(config),
                  "--out", str(out_dir), "--json", *extra],
                 stderr=subprocess.PIPE)


def pd_gain_codes(device, q0) -> dict:
    """{(register, joint): code} of the position loop ``simulate`` runs the FPGA's controller
    with (``host_tools.loop_controllers.FpgaJointController``: critically damped, 6 Hz, on diag M(q0))."""
    robot = device.robot
    config = FpgaJointController(robot, Dynamics(robot), device.program, 1.0 / device.profile.update_hz, q0).config
    return {**{("kp", j): c for j, c in enumerate(config.kp_init)}, **{("kd", j): c for j, c in enumerate(config.kd_init)}}


class Master:
    """A CANopen master on the bus: the ``canopen`` package's network and remote node (from the
    EDS), and a queue of every frame it receives (so nothing is missed between a send and a wait)."""

    def __init__(self, config: dict, eds, profile):
        self.profile = profile
        self.frames: queue.Queue = queue.Queue()
        self.network = canopen.Network()
        self.network.connect(**config)
        self.network.notifier.add_listener(self._Listener(self.frames))
        self.node = canopen.RemoteNode(profile.node_id, str(eds))
        self.network.add_node(self.node)

    class _Listener(can.Listener):
        def __init__(self, frames):
            self.frames = frames

        def on_message_received(self, msg):
            self.frames.put((msg.arbitration_id, bytes(msg.data)))

    def expect(self, can_id: int, timeout_s: float = 30.0, data=None) -> bytes:
        """The next frame with ``can_id`` (and ``data``, if given)."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError(f"no frame 0x{can_id:03X} within {timeout_s} s")
            try:
                got_id, got = self.frames.get(timeout=remaining)
            except queue.Empty:
                continue
            if got_id == can_id and (data is None or got == data):
                return got

    def boot(self, timeout_s: float = 60.0) -> None:
        """Wait for the node's boot-up heartbeat."""
        self.expect(HEARTBEAT_BASE + self.profile.node_id, timeout_s, bytes([0]))

    def bring_up(self, registers: dict, producer_heartbeat_ms: int = 100) -> dict:
        """Reset communication, configure by SDO — ``registers`` {(name, joint): code} and the
        heartbeat — reading every value back, read the TPDO mappings, start the node and enable
        operation; returns what was read back."""
        node = self.node
        self.network.nmt.send_command(NmtCommand.RESET_COMMUNICATION)
        self.boot(10.0)
        node.sdo[0x1017].raw = producer_heartbeat_ms
        readback = {"producer_heartbeat_ms": node.sdo[0x1017].raw, "sync_period_updates": node.sdo[0x3000].raw,
                    "device_type": node.sdo[0x1000].raw}
        rmap = self.profile.register_map
        for key, code in registers.items():
            index, sub = object_of(rmap[key])
            node.sdo[index][sub].raw = code
            readback[key] = node.sdo[index][sub].raw
        node.tpdo.read()
        node.nmt.state = "OPERATIONAL"
        for command in (0x06, 0x07, 0x0F):
            node.sdo[0x6040].raw = command
        readback["statusword"] = node.sdo[0x6041].raw
        return readback

    def send_segments(self, targets_counts, duration_updates: int) -> None:
        """One quintic segment per joint, on the joints' segment RPDOs (layout from the profile)."""
        p = self.profile
        for j, target in enumerate(targets_counts):
            rpdo = p.segment_rpdo(j)
            values = (int(target), int(duration_updates))
            data = b"".join(p.entry(*key).bytes_of(v) for key, v in zip(rpdo.entries, values))
            self.network.send_message(rpdo.cob_id, data)

    def sync(self, count: int) -> list:
        """``count`` SYNCs, each after the node's last SYNC TPDO of the one before; the decoded
        joint positions (counts) at each."""
        p = self.profile
        last = [t for t in p.tpdos if t.synchronous][-1]
        states = [t for t in p.tpdos if t.name.endswith("_state")]
        positions = []
        for _ in range(count):
            self.network.sync.transmit()
            seen = {}
            while True:
                can_id, data = self.expect_any({t.cob_id for t in states} | {last.cob_id})
                seen[can_id] = data
                if can_id == last.cob_id:
                    break
            positions.append([p.entry(*t.entries[0]).raw_of(seen[t.cob_id]) if t.cob_id in seen else None
                              for t in states])
        return positions

    def expect_any(self, ids, timeout_s: float = 30.0):
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError(f"none of {sorted(hex(i) for i in ids)} within {timeout_s} s")
            try:
                can_id, data = self.frames.get(timeout=remaining)
            except queue.Empty:
                continue
            if can_id in ids:
                return can_id, data

    def close(self) -> None:
        self.network.disconnect()
