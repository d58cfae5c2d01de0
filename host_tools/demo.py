"""The paper's experiment end to end (``jointguard demo``): bus server, emulated FPGA and daemon as three processes.

Owns :func:`run_demo`, :class:`DemoSettings`, :func:`daemon_config_text` (the daemon
configuration the demo and the multi-process tests generate) and :class:`DemoError`.

What runs
---------
1. ``jointguard protocol export``'s files of the robot (EDS, DBC) into ``OUT/device/``.
2. Two runs at once, each with its own bus server (``host_tools.bus_server``, socketcand
   protocol on 127.0.0.1, a free port), emulator and daemon — fresh processes, fresh state, nothing shared:

   - ``with_detection``: ``jointguard emulate --lockstep --scenario paper-sheet`` (the sheet in
     the path of link 2, or the robot's ``sheet`` contact point; for an arm without one the
     scenario's fallback link) and ``jointguard daemon --waypoints`` with
     ``[telemetry] lockstep = true``: the daemon moves the arm home → goal with the
     scenario's own quintic (3 s, the velocity and acceleration limits set so that its segment
     is that quintic); the FPGA flags the collision and goes to zero-g at once; the daemon
     sends ``reaction_reset`` and backs off ``BACKOFF_RAD`` along the path under the FPGA's
     control, then holds.
   - ``without_detection``: the same motion with the detector switched off: both thresholds
     at the largest value the node accepts (the register's range) and both reactions
     ``none``; the arm moves on and the sheet tears.

   Each emulator stops by itself after :func:`run_duration_s` of simulated time; its daemon
   is stopped (SIGTERM) once its SYNCs have covered that time.
   Lockstep: simulated time advances one SYNC period per SYNC and the daemon's SYNCs wait for
   the node (``daemon.lockstep``), so the result does not depend on the machine's load.
3. Every process is stopped by PID (SIGTERM, SIGKILL after a grace period) when the runs are
   over, on an error in one of them, and on Ctrl-C / SIGTERM of the demo.

The summary
-----------
Per run, from the emulator's run file (``summary.json``, ``timeseries.csv``): ``detected``,
``detection_delay_ms`` (from the first non-zero contact force), ``peak_contact_force_n``,
``sheet_torn``; from the daemon's logs: the collision event (``events.jsonl``) and the time
the FPGA stamped on it, which must agree with the emulator's detection time (``event_time``:
both, and their difference): the FPGA stamps the clock cycle (since its reset) at which it
latched the flag; the update that samples at simulated time t runs in the update period after
it and latches within its update path, so the stamp is t plus 0 to one update period and the
update path (the bit-exact models stamp the update's start, the HDL the latch cycle itself).
``event_latency_us``: the collision event frame's latency from the sample that shows the
collision to the frame's end on the wire, in the FPGA's time: the update path (the program's
``cycles_per_update`` at the FPGA clock), the node's one clock to offer the frame, and the
frame itself at 1 Mbit/s with worst-case stuffing (``protocol.busload``) — a design figure of
the gateware and the node, not a wall-clock measurement (the emulator has no wire).
``reaction_latency_ms``: the daemon's own measure, wall clock, from the event frame's arrival
to its first reaction frame sent (``reaction_latency`` of ``ctl status``).
``bus_load_percent``: the bits of every frame of the run (the emulator's ``frames.log``,
worst-case stuffing) over its simulated duration at 1 Mbit/s.  Figures: ``fig7_contact_force.png``
(contact force with and without detection, the paper's Fig. 7) and ``fig8_residual.png``
(residual against the collision threshold around the collision, Fig. 8).
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from jointguard.board import FPGA_CLOCK_HZ
from jointguard.can_bus import bus_arguments
from jointguard.protocol.busload import CLASSICAL_BIT_RATE, classical_frame_bits
from jointguard.protocol.device_files import dbc_text, eds_text
from jointguard.sim.dynamics import Dynamics
from jointguard.sim.robot import Robot
from jointguard.sim.scenarios import MOVE_DURATION_S, scenario_poses

from .bus_server import BusServer
from .fpga import control_config_for
from .protocol_export import file_stem, robot_device

__all__ = ["DemoSettings", "DemoError", "run_demo", "estimate_wall_s", "daemon_config_text", "RUNS", "BACKOFF_RAD"]

#: The two runs, in order.
RUNS = ("with_detection", "without_detection")
#: The daemon's back-off after a collision, rad (joint space, along the path it came).
BACKOFF_RAD = 0.1
#: The FPGA kinds the demo can run.
FPGA_KINDS = ("model", "hdl")
_SYNC_PERIOD_UPDATES = 10          # 10 ms at 1 kHz: SYNC handshakes of the lockstep are the demo's cost
_SETTLE_S = 0.5                    # simulated time run after the planned end of the move (the arm settles), s
_GRACE_S = 20.0                    # SIGTERM → SIGKILL, s
#: Clock cycles per wall second of the whole FPGA (top + CAN node) on CXXRTL in ``emulate --fpga
#: hdl`` (``benchmarks/bench_cxxrtl_emulate.py``: 729,000 on this 2-core machine, paper-2r), the
#: rate ``--fpga hdl`` runs at; its first use also compiles the design (minutes, then cached).
_HDL_CYCLES_PER_S = 7.3e5


class DemoError(RuntimeError):
    """A demo that could not finish: which process, what it said."""


@dataclass
class DemoSettings:
    """``jointguard demo``'s options.  ``wall_timeout_s``: for the processes to come up and the
    runs to end (a stuck process ends the demo with its log); None: three times the estimate,
    at least 300 s."""

    robot: Robot
    robot_spec: str | None = None          # what --robot said (a name or a file), passed to the emulator
    fpga: str = "model"
    out_dir: pathlib.Path = field(default_factory=lambda: pathlib.Path("out/demo"))
    seed: int = 0
    wall_timeout_s: float | None = None

    def __post_init__(self):
        if self.fpga not in FPGA_KINDS:
            raise ValueError(f"--fpga {self.fpga}; expected one of {', '.join(FPGA_KINDS)}")
        self.out_dir = pathlib.Path(self.out_dir)


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + " }"
    if isinstance(value, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(float(value)) if isinstance(value, float) else str(value)


def daemon_config_text(sections: dict) -> str:
    """A daemon configuration (TOML) from ``{section: {key: value}}`` (``daemon/example.toml``
    documents the keys)."""
    lines = []
    for section, table in sections.items():
        lines.append(f"[{section}]")
        lines += [f"{key} = {_toml_value(value)}" for key, value in table.items()]
        lines.append("")
    return "\n".join(lines)


def _pd_gains(device, q0) -> dict:
    """``[drive]`` kp, kd (physical units of the EDS) of the position loop ``simulate`` runs
    the FPGA's controller with (critically damped on diag M(q0))."""
    robot = device.robot
    config = control_config_for(robot, device.program, Dynamics(robot), q0)
    rmap = device.register_map
    n = robot.n_dof
    return {"kp": [config.kp_init[j] * 2.0 ** -rmap["kp", j].frac_bits for j in range(n)],
            "kd": [config.kd_init[j] * 2.0 ** -rmap["kd", j].frac_bits for j in range(n)]}


def _threshold_max(device, name: str) -> list:
    """Per joint, the largest ``name`` the node accepts (the register's range, in N·m)."""
    regs = [device.register_map[name, j] for j in range(device.robot.n_dof)]
    return [reg.max_code * 2.0 ** -reg.frac_bits for reg in regs]


def _motion_limits(robot: Robot, home, goal):
    """Per-joint velocity and acceleration limits that make the daemon's quintic segment the
    scenario's own move (``MOVE_DURATION_S``): peak |q̇| = 15/8·|Δq|/T, peak |q̈| = 10/√3·|Δq|/T²."""
    delta = np.abs(np.asarray(goal) - np.asarray(home))
    velocity = np.maximum(1.875 * delta / MOVE_DURATION_S * 1.0005, 1e-3)
    acceleration = np.maximum(10.0 / math.sqrt(3.0) * delta / MOVE_DURATION_S ** 2 * 1.0005, 1e-3)
    return [float(v) for v in velocity], [float(a) for a in acceleration]


class _Processes:
    """The children of one run, stopped by PID in reverse order of start."""

    def __init__(self):
        self.children: list[tuple[str, subprocess.Popen, pathlib.Path]] = []
        self.pids: list[int] = []

    def start(self, name: str, args: list, log_dir: pathlib.Path, log_name: str) -> subprocess.Popen:
        log_dir.mkdir(parents=True, exist_ok=True)
        stderr = log_dir / f"{log_name}.stderr"
        process = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=open(log_dir / f"{log_name}.stdout", "wb"),
                                   stderr=open(stderr, "wb"), env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.children.append((name, process, stderr))
        self.pids.append(process.pid)
        return process

    def check(self, except_=()) -> None:
        for name, process, stderr in self.children:
            if name not in except_ and process.poll() is not None:
                tail = "\n".join(stderr.read_text(errors="replace").splitlines()[-8:])
                raise DemoError(f"the {name} (pid {process.pid}) exited with code {process.returncode}:\n{tail}")

    def stop(self, name: str) -> int | None:
        for entry in list(self.children):
            if entry[0] == name:
                code = _stop(entry[1])            # forgotten only once reaped: an interrupt meanwhile
                self.children.remove(entry)       # leaves it to stop_all
                return code
        return None

    def stop_all(self) -> None:
        while self.children:
            _stop(self.children[-1][1])
            self.children.pop()


def _stop(process: subprocess.Popen) -> int:
    if process.poll() is None:
        try:
            os.kill(process.pid, signal.SIGTERM)
            process.wait(_GRACE_S)
        except subprocess.TimeoutExpired:
            os.kill(process.pid, signal.SIGKILL)
            process.wait()
        except ProcessLookupError:
            pass
    process.wait()
    return process.returncode


def _status(sock: pathlib.Path) -> dict | None:
    from jointguard.daemon.control import NoDaemon, request
    try:
        answer = request(sock, {"command": "status"}, timeout_s=5.0)
    except (NoDaemon, OSError):
        return None
    return answer if answer.get("ok") else None


def _events(path: pathlib.Path) -> list:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


class _Run:
    """One run: its emulator and daemon, until the motion is over."""

    def __init__(self, demo: "_Demo", name: str):
        self.demo, self.name = demo, name
        self.dir = demo.out / name
        self.fpga_dir = self.dir / "fpga"
        self.daemon_dir = self.dir / "daemon"
        self.sock = pathlib.Path(f"/tmp/jointguard-demo-{os.getpid()}-{name}.sock")

    def config(self) -> pathlib.Path:
        demo, detection = self.demo, self.name == "with_detection"
        robot, device = demo.robot, demo.device
        velocity, acceleration = _motion_limits(robot, demo.home, demo.goal)
        sections = {
            "bus": dict(self.server.config),
            "node": {"id": 1, "eds": str(demo.eds)},
            "heartbeat": {"node_period_ms": 100, "node_timeout_ms": 1000, "daemon_period_ms": 100,
                          "daemon_timeout_ms": 600},
            "telemetry": {"sync_period_updates": _SYNC_PERIOD_UPDATES, "lockstep": True},
            "observer": {} if detection else {
                "contact_threshold_nm": _threshold_max(device, "contact_threshold_nm"),
                "collision_threshold_nm": _threshold_max(device, "collision_threshold_nm")},
            "drive": _pd_gains(device, demo.home),
            "motion": {"counts_per_rad": [float(c) for c in robot.counts_per_rad()],
                       "velocity_limit_rad_s": velocity, "acceleration_limit_rad_s2": acceleration},
            "reactions": {"contact": {"fpga": "none", "daemon": "none"},
                          "collision": ({"fpga": "zero-g", "daemon": "backoff"} if detection
                                        else {"fpga": "none", "daemon": "none"}),
                          "fault": "stop", "backoff_rad": BACKOFF_RAD},
            "logs": {"dir": str(self.daemon_dir), "bus_format": "blf"},
            "control": {"socket": str(self.sock), "bringup_timeout_s": 60.0},
        }
        if not sections["observer"]:
            del sections["observer"]
        self.dir.mkdir(parents=True, exist_ok=True)
        path = self.dir / "daemon.toml"
        path.write_text(daemon_config_text(sections))
        return path

    def start(self) -> None:
        """Its bus server, emulator and daemon (the daemon's move begins once the node is up)."""
        demo = self.demo
        processes = demo.processes
        self.dir.mkdir(parents=True, exist_ok=True)
        self.server = BusServer(0, log_path=self.dir / "bus_server.log")
        demo.servers.append(self.server)            # stopped at the end even if interrupted while starting
        self.server.start()
        processes.pids.append(self.server.pid)
        config = self.config()
        waypoints = self.dir / "waypoints.txt"
        waypoints.write_text(" ".join(repr(float(q)) for q in demo.goal) + "\n")
        bus = self.server.config
        self.emulator = processes.start(self.key("emulator"), [
            sys.executable, "-m", "jointguard", "emulate", "--robot", demo.robot_arg, "--scenario", "paper-sheet",
            "--lockstep", "--duration", repr(demo.duration_s), "--fpga", demo.settings.fpga, "--seed",
            str(demo.settings.seed), *bus_arguments(bus),
            "--out", str(self.fpga_dir), "--json"], self.dir, "emulator")
        self.daemon = processes.start(self.key("daemon"), [
            sys.executable, "-m", "jointguard", "daemon", "--config", str(config), "--waypoints", str(waypoints)],
            self.dir, "daemon")
        self.phase, self.t = "starting", 0.0
        self.daemon_code = None
        self.emulator_code = None

    def key(self, what: str) -> str:
        return f"{what} of the run {self.name.replace('_', ' ')}"

    def step(self) -> bool:
        """One look at the run; True once it is over.  The emulator stops by itself at the
        run's duration; the daemon is stopped first, once its SYNCs have covered that duration
        (after it nothing would answer them)."""
        demo, processes = self.demo, self.demo.processes
        if self.emulator_code is not None:
            return True
        if self.emulator.poll() is not None:
            self.emulator_code = processes.stop(self.key("emulator"))
            if self.emulator_code != 0:
                raise DemoError(f"the emulator (pid {self.emulator.pid}) stopped with code {self.emulator_code}; "
                                f"see {self.dir / 'emulator.stderr'}")
            if self.daemon_code is None:
                self._stop_daemon()
            return True
        if self.daemon_code is None:
            status = _status(self.sock)
            if status is not None:
                self.phase, self.t = status["state"], status.get("sim_time_s") or 0.0
                if self.t >= demo.duration_s - 1e-9:
                    self.phase = "stopping"
                    self._stop_daemon()
        return False

    def _stop_daemon(self) -> None:
        self.daemon_code = self.demo.processes.stop(self.key("daemon"))
        if self.daemon_code != 0:
            raise DemoError(f"the daemon (pid {self.daemon.pid}) stopped with code {self.daemon_code}; "
                            f"see {self.dir / 'daemon.stderr'}")

    def result(self) -> dict:
        summary = json.loads((self.fpga_dir / "summary.json").read_text())
        events = _events(self.daemon_dir / "events.jsonl")
        collision = next((e for e in events if e["kind"] == "collision"), None)
        stopped = next((e for e in reversed(events) if e["kind"] == "stopped"), {})
        out = {
            "detected": bool(summary.get("detected")),
            "detection_delay_ms": summary.get("detection_delay_ms"),
            "peak_contact_force_n": summary.get("peak_contact_force_n"),
            "sheet_torn": summary.get("sheet_torn"),
            "collision_onset_s": summary.get("collision_onset_s"),
            "detection_time_s": summary.get("detection_time_s"),
            "fpga_reaction": collision["fpga_reaction"] if collision else None,
            "daemon_reaction": collision["daemon_reaction"] if collision else None,
            "backed_off": any(e["kind"] == "backoff" and "target_rad" in e for e in events),
            "reaction_latency": stopped.get("latency", {"count": 0}),
            "bus_load_percent": _bus_load_percent(self.fpga_dir / "frames.log"),
            "event_time": None,
            "logs": {"fpga": str(self.fpga_dir), "daemon": str(self.daemon_dir)},
        }
        if collision is not None:
            fpga_s = collision["fpga_timestamp"] / FPGA_CLOCK_HZ
            emulator_s = summary.get("detection_time_s")
            out["event_time"] = {
                "daemon_event_fpga_time_s": fpga_s, "emulator_detection_time_s": emulator_s,
                "difference_ms": None if emulator_s is None else round((fpga_s - emulator_s) * 1e3, 3)}
        return out


def _bus_load_percent(frames_log: pathlib.Path) -> float | None:
    """Bits of every frame of a candump-format log (worst-case stuffing) per simulated second,
    as a percentage of 1 Mbit/s."""
    if not frames_log.exists():
        return None
    bits, first, last = 0, None, None
    for line in frames_log.read_text().splitlines():
        parts = line.split()
        if len(parts) < 3 or "#" not in parts[2]:
            continue
        t = float(parts[0].strip("()"))
        data = parts[2].split("#", 1)[1]
        bits += classical_frame_bits(len(data) // 2)
        first = t if first is None else first
        last = t
    if first is None or last <= first:
        return None
    return round(100.0 * bits / (last - first) / CLASSICAL_BIT_RATE, 2)


class _Demo:
    def __init__(self, settings: DemoSettings, progress):
        self.settings = settings
        self.robot = settings.robot
        self.robot_arg = settings.robot_spec or self.robot.name
        self.device = robot_device(self.robot)
        self.out = settings.out_dir.resolve()
        self.processes = _Processes()
        self.progress = progress or (lambda runs: None)
        self.home, self.goal = scenario_poses(self.robot)
        self.servers: list[BusServer] = []
        self.eds = None
        self.duration_s = run_duration_s()
        self.wall_timeout_s = settings.wall_timeout_s or max(300.0, 3.0 * estimate_wall_s(settings)["wall_s"])

    def write_device_files(self) -> None:
        device_dir = self.out / "device"
        device_dir.mkdir(parents=True, exist_ok=True)
        stem = file_stem(self.robot.name)
        self.eds = device_dir / f"{stem}.eds"
        self.eds.write_text(eds_text(self.device.profile))
        (device_dir / f"{stem}.dbc").write_text(dbc_text(self.device.profile), encoding="cp1252")

    def run(self) -> dict:
        """Both runs at once, each on its own bus server (in lockstep neither depends on the
        other's load); every process stopped at the end, on an error and on an interrupt."""
        self.write_device_files()
        if self.settings.fpga == "hdl":
            self.compile_gateware()
        runs = [_Run(self, name) for name in RUNS]
        try:
            for run in runs:
                run.start()
            deadline = time.monotonic() + self.wall_timeout_s
            while True:
                self.processes.check(except_=[run.key("emulator") for run in runs])   # they stop by themselves
                over = [run.step() for run in runs]
                self.progress({run.name: (run.phase if not done else "done", run.t) for run, done in zip(runs, over)})
                if all(over):
                    break
                if time.monotonic() > deadline:
                    slow = ", ".join(f"{r.name} (daemon {r.phase} at simulated t = {r.t:.2f} s)"
                                     for r, done in zip(runs, over) if not done)
                    raise DemoError(f"not finished within {self.wall_timeout_s:.0f} s: {slow}; logs in {self.out}")
                time.sleep(0.1)
        finally:
            self.processes.stop_all()
            for server in self.servers:
                server.stop()
            for run in runs:                       # a daemon killed before it closed leaves its socket
                run.sock.unlink(missing_ok=True)
        return self.summary({run.name: run.result() for run in runs})

    def event_window_ms(self) -> float:
        """How much later than the sample's simulated time the FPGA may stamp its event, ms:
        one update period and the update path (the program's cycles at the FPGA clock)."""
        return 1e3 / self.device.profile.update_hz + 1e3 * self.device.program.cycles_per_update() / FPGA_CLOCK_HZ

    def compile_gateware(self) -> None:
        """``--fpga hdl``: the whole FPGA compiled with CXXRTL here, once, so that the two
        emulators load it from the cache instead of compiling it side by side."""
        from .cxxrtl import CompilerNotFound, find_compiler
        try:
            find_compiler()
        except CompilerNotFound as error:
            raise DemoError(f"--fpga hdl needs a C++ compiler for CXXRTL: {error}") from None
        from .fpga_sim import HdlFpga
        self.progress({name: ("compiling the gateware", 0.0) for name in RUNS})
        HdlFpga(self.device)

    def summary(self, results: dict) -> dict:
        with_d, without = results["with_detection"], results["without_detection"]
        figures = _figures(self.out, self.robot, with_d, without, self.device)
        latency = with_d["reaction_latency"]
        program = self.device.program
        frame_us = classical_frame_bits(8) / CLASSICAL_BIT_RATE * 1e6
        update_us = program.cycles_per_update() / FPGA_CLOCK_HZ * 1e6
        offer_us = 1 / FPGA_CLOCK_HZ * 1e6
        loads = [r["bus_load_percent"] for r in results.values() if r["bus_load_percent"] is not None]
        event = with_d["event_time"]
        return {
            "robot": self.robot.name, "fpga": self.settings.fpga, "timing": "lockstep",
            "with_detection": with_d, "without_detection": without,
            "event_latency_us": round(update_us + offer_us + frame_us, 2),
            "event_latency_parts_us": {"update_path": round(update_us, 2), "node_offer": round(offer_us, 3),
                                       "frame_on_wire_1mbit": round(frame_us, 2)},
            "reaction_latency_ms": None if not latency.get("count") else round(latency["median_ms"], 3),
            "reaction_latency": latency,
            "bus_load_percent": max(loads) if loads else None,
            # the FPGA stamps clocks since its reset; the update that samples at simulated time
            # t runs in the update period after it, and latches the flag within its update path
            "event_window_ms": round(self.event_window_ms(), 4),
            "event_times_agree": None if event is None or event["difference_ms"] is None
            else 0.0 <= event["difference_ms"] <= self.event_window_ms() + 1e-6,
            "log_dir": str(self.out), "figures": figures, "pids": self.processes.pids,
            "program_sha256": program.sha256, "cycles_per_update": program.cycles_per_update(),
        }


def _series(run_dir: pathlib.Path) -> dict:
    data = np.genfromtxt(run_dir / "timeseries.csv", delimiter=",", names=True)
    return {name: data[name] for name in data.dtype.names}


def _figures(out: pathlib.Path, robot: Robot, with_d: dict, without: dict, device) -> dict:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a = _series(pathlib.Path(with_d["logs"]["fpga"]))
    b = _series(pathlib.Path(without["logs"]["fpga"]))
    onset_a, onset_b = with_d["collision_onset_s"], without["collision_onset_s"]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for series, onset, label in ((a, onset_a, "with detection"), (b, onset_b, "without detection")):
        t0 = onset if onset is not None else 0.0
        ax.plot((series["t_s"] - t0) * 1e3, series["contact_force_n"], label=label)
    ax.axhline(20.0, color="k", lw=0.6, ls=":", label="sheet tears (20 N)")
    ax.set_xlim(-100, 600)
    ax.set_xlabel("time from the first contact (ms)")
    ax.set_ylabel("contact force (N)")
    ax.set_title(f"{robot.name}: contact force with and without collision detection (paper Fig. 7)", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig7 = out / "fig7_contact_force.png"
    fig.savefig(fig7, dpi=120)
    plt.close(fig)

    n = robot.n_dof
    threshold = [device.design.config.collision_threshold_nm[j] for j in range(n)]
    fig, axes = plt.subplots(n, 1, figsize=(7, 1.8 * n + 0.6), sharex=True, squeeze=False)
    t0 = onset_a if onset_a is not None else 0.0
    window = (a["t_s"] >= t0 - 0.2) & (a["t_s"] <= t0 + 0.4)
    for j in range(n):
        ax = axes[j, 0]
        ax.plot((a["t_s"][window] - t0) * 1e3, a[f"residual_j{j + 1}_nm"][window], lw=0.8, label="residual")
        for sign in (1, -1):
            ax.axhline(sign * threshold[j], color="r", lw=0.6, ls="--",
                       label="collision threshold" if sign > 0 else None)
        if with_d["detection_time_s"] is not None:
            ax.axvline((with_d["detection_time_s"] - t0) * 1e3, color="k", lw=0.6, ls=":",
                       label="detected" if j == 0 else None)
        ax.set_ylabel(f"r{j + 1} (N·m)")
        if j == 0:
            ax.legend(fontsize=7, loc="upper left")
    axes[-1, 0].set_xlabel("time from the first contact (ms)")
    fig.suptitle(f"{robot.name}: residual against threshold, with detection (paper Fig. 8)", fontsize=9)
    fig.tight_layout()
    fig8 = out / "fig8_residual.png"
    fig.savefig(fig8, dpi=120)
    plt.close(fig)
    return {"fig7_contact_force": str(fig7), "fig8_residual": str(fig8)}


#: Wall time outside the simulation: four processes started at once (imports, the plant's
#: compiled kernels loaded), bring-up, stop, the run files and their figures written — about
#: 20 s measured on this project's 2-core machine (paper-2r and ur5 alike; up to 30 s while
#: other jobs share it), s.
_PROCESS_OVERHEAD_S = 20.0
#: Simulated seconds per wall second of the emulator in lockstep with the daemon (SYNC every
#: 10 updates), measured on the same machine: the bit-exact models, paper-2r 2.6, ur5 1.1.
_MODEL_RATE = {2: 2.6, 6: 1.1}


def run_duration_s() -> float:
    """Simulated time of each run, s: the scenario's move and the settling after it (the
    emulator stops there by itself, so that the run files have the same length every time)."""
    return MOVE_DURATION_S + _SETTLE_S


def estimate_wall_s(settings: DemoSettings) -> dict:
    """The demo's expected wall time (``text``: said up front) and simulated time per run
    (``sim_s``), at the rates measured here."""
    sim_s = run_duration_s()
    n = settings.robot.n_dof
    if settings.fpga == "model":
        rate = _MODEL_RATE.get(n, _MODEL_RATE[6] * 6 / max(n, 1))
        wall = _PROCESS_OVERHEAD_S + sim_s / rate          # the two runs side by side, one core each
        return {"sim_s": sim_s, "wall_s": wall, "text": f"about {wall:.0f} s"}
    cycles = sim_s * FPGA_CLOCK_HZ
    rate = _HDL_CYCLES_PER_S
    wall = _PROCESS_OVERHEAD_S + cycles / rate
    return {"sim_s": sim_s, "wall_s": wall,
            "text": f"about {wall / 60:.0f} min (the whole FPGA simulated cycle by cycle on CXXRTL: {cycles:.3g} "
                    f"clocks a run at ~{rate:.2g} clocks/s), plus its compilation the first time (several minutes)"}


def run_demo(settings: DemoSettings, progress=None) -> dict:
    """The demo (module docstring); ``progress({run: (phase, sim_time_s)})`` is called while
    it runs.  Raises :class:`DemoError` (every process stopped) if a process fails."""
    return _Demo(settings, progress).run()
