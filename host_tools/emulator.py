"""The emulated FPGA on a CAN bus: the plant, its sensors and the FPGA (bit-exact models or gateware), as one process on the bus.

Owns :class:`Emulator` (``jointguard emulate``): ``sim.closed_loop.ClosedLoop`` steps the plant
and the sensors (its own loop, not a second one), and the FPGA is (``--fpga model``) the
bit-exact top (``host_tools.bitexact_top.BitExactTop``: register bus + update path) behind the
CAN node's bit-exact model (``host_tools.bitexact_node.BitExactNode``), or (``--fpga hdl``) the
whole gateware FPGA, top + node, on CXXRTL (``host_tools.fpga_sim.HdlFpga``: fed the same
sample; some hundred times slower than real time at 50 MHz, logged at start), answering on any python-can
bus (``jointguard.can_bus``: the loopback bus server, ``socketcan``/``vcan0``, ``virtual``).
The arm is driven by the FPGA's controller only, from the segments / CSP setpoints received on
the bus; the scenario gives the start pose and what is in the workspace.  It must not
interpret a frame (the node's model does) nor define one (``protocol`` does).

Time
----
- ``lockstep``: simulated time advances one SYNC period (P updates: object 0x3000 as the node
  holds it) per SYNC frame on the bus, and stands still in between.  Update 0 (t = 0) runs at
  start; SYNC k runs period k, updates (k-1)·P + 1 .. k·P: every frame received before SYNC k
  acts in period k, before its first update, and SYNC k itself first (its TPDOs report the last
  update of period k-1, at t = (k-1)·P/f; CSP setpoints become the period's segments).  Nothing
  depends on the wall clock: the same frames in the same order give the same frames out, the
  same ``frames.log`` (candump format, simulated timestamps) and the same time series, byte
  for byte.  The node's millisecond timers (heartbeat producer, consumer timeout) run in
  simulated time too: in lockstep a master must send its heartbeats per simulated time (every
  so many SYNCs), not per wall clock.
- ``realtime``: update 0 runs at start (it loads the compiled kernels; then what is loaded is
  frozen out of the garbage collector's full collections, which over it take some 200 ms), then the clock starts:
  update k is due at wall time t0 + (k-1)·T_update; frames act when received (before the next
  update).  An update that starts later than ``late_threshold_s`` after its due time
  (default one SYNC period) puts the emulator "behind": a log line and an EMCY frame
  (code :data:`LATE_EMCY_CODE`, vendor bytes 0-3 the lateness in µs, u32 little-endian) when
  it falls behind, a log line when it has caught up.  It never skips updates: it catches up.
- A bus that fails (the server stopped, the interface went down) stops the run cleanly, as a
  signal does, with the error in the summary (``bus_errors``) and on the log.

Scenarios: contacts are geometric (``sim.scenarios`` places them where the scenario's planned
motion meets them), so a collision happens when the daemon's motion reaches the obstacle or the
sheet; a fault (torque loss, sensor offset) begins when the arm passes the pose where the
scenario plans its onset (joint space, along the line from the start pose).

Power-on: the emulated board writes ``reaction_reset`` on the register bus before the first
update (as ``host_tools.top_sim`` does), so the FPGA holds the position it measures then; the
joints are homed (``home_offset`` 0: the encoder counts are absolute).  The first update comes
one update period after reset, as on the FPGA (the front end's first tick): the node's
millisecond timers have run that period at update 0, in both FPGAs.
"""

from __future__ import annotations

import array
import gc
import logging
import math
import queue
import signal
import threading
import time
from dataclasses import dataclass

import can
import numpy as np

from jointguard.board import FPGA_CLOCK_HZ
from jointguard.can_bus import describe, open_bus
from jointguard.hdl.qformat import CURRENT_A
from jointguard.protocol.messages import EMCY_BASE, SYNC_COB_ID
from jointguard.protocol.registers import REACTION_NAMES
from jointguard.sim.closed_loop import ClosedLoop, SimulationSettings
from jointguard.sim.robot import Robot

from .bitexact_node import BitExactNode
from .bitexact_top import BitExactTop
from .loop_observers import FrontEndCodes, LoopOutput
from .protocol_export import robot_device

__all__ = ["Emulator", "EmulatorSettings", "FPGA_KINDS", "TIMINGS", "LATE_EMCY_CODE", "EmulatorError"]

log = logging.getLogger("jointguard.emulator")

#: ``--fpga``: the bit-exact models, or the whole FPGA's gateware on CXXRTL.
FPGA_KINDS = ("model", "hdl")
#: ``--realtime`` / ``--lockstep``.
TIMINGS = ("realtime", "lockstep")
#: EMCY code of "the emulator fell behind real time" (device-specific range 0xFFxx; the
#: emulator's, not the FPGA's: a real node never sends it).
LATE_EMCY_CODE = 0xFFE0
#: Channel name written in ``frames.log``.
LOG_CHANNEL = "can0"
_FRAC_SETPOINT = 16                    # the trajectory's setpoints are counts << 16


class EmulatorError(ValueError):
    """A setting the emulator cannot run (one line)."""


@dataclass
class EmulatorSettings:
    """One emulator run.

    ``duration_s``: stop after that much simulated time (None: until SIGINT/SIGTERM).
    ``late_threshold_s``: realtime lateness that counts as "behind" (None: one SYNC period).
    """

    robot: Robot
    scenario: str = "free"
    fpga: str = "model"
    timing: str = "realtime"
    duration_s: float | None = None
    seed: int = 0
    node_id: int = 1
    late_threshold_s: float | None = None

    def __post_init__(self):
        if self.fpga not in FPGA_KINDS:
            raise EmulatorError(f"--fpga {self.fpga}; expected one of {', '.join(FPGA_KINDS)}")
        if self.timing not in TIMINGS:
            raise EmulatorError(f"timing {self.timing!r}; expected one of {', '.join(TIMINGS)}")
        if self.duration_s is not None and not self.duration_s > 0:
            raise EmulatorError(f"--duration {self.duration_s}; expected > 0 s")
        if self.late_threshold_s is not None and not self.late_threshold_s > 0:
            raise EmulatorError(f"late threshold {self.late_threshold_s}; expected > 0 s")


class _FpgaCommands:
    """The closed loop's controller: the current commands the FPGA's update gave (A)."""

    reacting = False
    reacted_at_s = None

    def __init__(self, n: int):
        self.current_a = np.zeros(n)

    def trigger(self, t_s, q_meas) -> None:
        """The FPGA reacts by itself (its controller); recorded only."""
        if not self.reacting:
            self.reacting, self.reacted_at_s = True, t_s

    def command_a(self, t_s, q_meas, qd_est, reference_now, residual_nm, period_s) -> np.ndarray:
        return self.current_a


class _Queue(can.Listener):
    """Frames from the bus into the emulator's thread (data frames with 11-bit IDs only)."""

    def __init__(self):
        self.frames: queue.Queue = queue.Queue()
        self.errors: list = []

    def on_message_received(self, msg: can.Message) -> None:
        if not (msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or msg.is_fd):
            self.frames.put((msg.arbitration_id, bytes(msg.data)))

    def on_error(self, exc: Exception) -> None:
        self.errors.append(exc)


class Emulator:
    """The plant, the sensors and the FPGA of one robot on one CAN bus (module docstring).

    ``with Emulator(settings, bus_config) as emu: emu.run()`` — :meth:`run` returns when the
    duration is reached or :meth:`request_stop` was called (SIGINT/SIGTERM with
    :meth:`install_signal_handlers`); :meth:`result` is then the run (``SimulationResult``
    with the emulator's figures in its summary).
    """

    def __init__(self, settings: EmulatorSettings, bus_config: dict, *, frames_log=None):
        self.settings = settings
        robot = self.robot = settings.robot
        self.device = robot_device(robot, node_id=settings.node_id)
        self.profile = self.device.profile
        sim_settings = SimulationSettings.for_robot(robot, scenario=settings.scenario, observer="fixed",
                                                    reaction=self._reaction_name(self.device.control.reaction_init[1]),
                                                    duration_s=settings.duration_s, seed=settings.seed)
        self.loop = ClosedLoop(sim_settings, open_ended=settings.duration_s is None)
        self.update_hz = self.profile.update_hz
        if abs(self.loop.period * self.update_hz - 1.0) > 1e-9:
            raise EmulatorError(f"the loop's period {self.loop.period} s is not the FPGA's update period "
                                f"1/{self.update_hz} s")
        self.cycles_per_update = FPGA_CLOCK_HZ // self.update_hz
        if settings.fpga == "hdl":
            self.top = None
            self.node = self._hdl_fpga()
            self.node.power_on()                                    # power-on: hold the measured position
        else:
            self.top = BitExactTop(self.device.program, self.device.control, self.device.register_map)
            # the engine model's compiled step from the first update (built once per machine:
            # some seconds for a 6-joint program; without a C compiler the Python step)
            compiled = self.top.observer.compile()
            log.info("observer engine model: the %s step", "compiled (C)" if compiled else "Python")
            self.node = BitExactNode(self.profile, self.top, FPGA_CLOCK_HZ)
            rmap = self.profile.register_map
            self.top.write(rmap["reaction_reset"].address, 1)       # power-on: hold the measured position
        self.commands = _FpgaCommands(robot.n_dof)
        self.loop.set_controller(self.commands, "fpga")
        self._front_end = FrontEndCodes(robot)
        self._lsb = self.device.program.residual_format.lsb
        self._zero = np.zeros(robot.n_dof)
        self._counts_per_rad = robot.counts_per_rad()           # Robot.to_rad's divisor, computed once
        # setpoint codes (counts << 16) per radian
        self._setpoint_per_rad = np.asarray(self._counts_per_rad, dtype=float) * (1 << _FRAC_SETPOINT)
        # _update's block of one update's codes in SI, (multipliers, divisors) of its codes and its
        # four parts: current commands CURRENT_A → A, residuals (the program's format) → N·m,
        # counts → rad, setpoints → rad
        n, ones = robot.n_dof, np.ones(robot.n_dof)
        block = np.zeros(4 * n)
        self._block = (block, (np.concatenate([ones * CURRENT_A.lsb, ones * self._lsb, ones, ones]),
                               np.concatenate([ones, ones, np.asarray(self._counts_per_rad, dtype=float),
                                               self._setpoint_per_rad])),
                       tuple(block[i * n:(i + 1) * n] for i in range(4)))
        # row m: joint j's bit of the flag mask m (read-only rows the loop copies into its columns)
        masks = np.arange(1 << robot.n_dof)
        self._mask_bits = (masks[:, None] >> np.arange(robot.n_dof)[None, :] & 1).astype(bool)
        self._mask_bits.setflags(write=False)
        self._fault_pose = self._planned_fault_pose()
        self.bus_config = bus_config
        self.bus = None
        self._notifier = None
        self._listener = _Queue()
        self._frames_log = frames_log
        self._log_writer = None
        self._stop = threading.Event()
        self.stats = {"updates": 0, "syncs": 0, "frames_in": 0, "frames_out": 0, "falls_behind": 0,
                      "max_lateness_ms": 0.0}
        self.lateness_s = array.array("d")        # s, every realtime update's
        self._behind = False
        self._wall_start = None
        self._compute_s = 0.0                  # wall time in updates (after update 0)
        self._cpu_s = 0.0                      # the emulator thread's CPU time in updates

    # ----------------------------------------------------------------- set-up
    def _hdl_fpga(self):
        """The whole FPGA on CXXRTL; says up front how fast it will run (measured at start)."""
        from .cxxrtl import CompilerNotFound, find_compiler
        from .fpga_sim import HdlFpga
        try:
            find_compiler()
        except CompilerNotFound as error:
            raise EmulatorError(f"--fpga hdl needs a C++ compiler for CXXRTL: {error}") from None
        fpga = HdlFpga(self.device)
        factor = fpga.cycles_per_s / FPGA_CLOCK_HZ
        log.info("--fpga hdl: the whole FPGA (top + CAN node) on CXXRTL, %d clocks per update at %g MHz; "
                 "%.0f clocks/s here: about %.3fx real time (1 s emulated takes about %.0f s of computing)",
                 self.cycles_per_update, FPGA_CLOCK_HZ / 1e6, fpga.cycles_per_s, factor, 1 / factor)
        return fpga

    @staticmethod
    def _reaction_name(code: int) -> str:
        return REACTION_NAMES[code]

    def _planned_fault_pose(self):
        """(start pose, direction) of a fault placed in the workspace, or None."""
        scenario = self.loop.scenario
        if not scenario.faults or scenario.planned_onset_s is None:
            return None
        start = np.asarray(scenario.q0, dtype=float)
        direction = np.asarray(scenario.reference.sample(scenario.planned_onset_s)[0], dtype=float) - start
        if not np.dot(direction, direction) > 0:
            return None
        self.loop.plant.start_faults(math.inf)
        scenario.faults = tuple(self.loop.plant.faults)
        return start, direction

    def __enter__(self) -> "Emulator":
        self.bus = open_bus(self.bus_config)
        self._notifier = can.Notifier(self.bus, [self._listener], timeout=0.05)
        if self._frames_log is not None:
            self._log_writer = can.CanutilsLogWriter(self._frames_log, channel=LOG_CHANNEL)
        log.info("emulating %s (%d joints, node-ID %d) on %s, %s, SYNC period %d updates",
                 self.robot.name, self.robot.n_dof, self.node.node_id, describe(self.bus_config),
                 self.settings.timing, self.sync_period_updates)
        self._send_pending()                                         # the boot-up heartbeat
        return self

    def __exit__(self, *exc) -> None:
        if self._notifier is not None:
            self._notifier.stop()
        if self.bus is not None:
            try:
                self.bus.shutdown()
            except (can.CanError, OSError) as error:      # a bus that already failed cannot close cleanly:
                log.info("closing the CAN bus: %s", " ".join(str(error).split()))
                can.BusABC.shutdown(self.bus)                 # marked closed, so that its __del__ does not retry
        if self._log_writer is not None:
            self._log_writer.stop()
        self._notifier = self.bus = self._log_writer = None

    def install_signal_handlers(self) -> None:
        """SIGINT and SIGTERM stop the run cleanly (main thread only), until
        :meth:`restore_signal_handlers`."""
        self._previous_handlers = {sig: signal.signal(sig, lambda *_: self.request_stop())
                                   for sig in (signal.SIGINT, signal.SIGTERM)}

    def restore_signal_handlers(self) -> None:
        for sig, handler in getattr(self, "_previous_handlers", {}).items():
            signal.signal(sig, handler)
        self._previous_handlers = {}

    def request_stop(self) -> None:
        self._stop.set()

    # ----------------------------------------------------------------- frames
    @property
    def sim_time_s(self) -> float:
        return self.loop.k * self.loop.period

    @property
    def sync_period_updates(self) -> int:
        if self.top is None:
            return int(self.node.sync_period_updates)
        return int(self.node.store["sync_period_updates"])

    def _log(self, message: can.Message) -> None:
        """``frames.log`` (with one being written): ``message`` at the simulated time (its
        ``is_rx``: R received, T sent; the writer's channel, LOG_CHANNEL)."""
        message.timestamp = self.sim_time_s
        self._log_writer.on_message_received(message)

    def _send(self, can_id: int, data: bytes) -> bool:
        """One frame out; False when the bus failed (the run stops, :meth:`_bus_failed`)."""
        message = can.Message(arbitration_id=can_id, data=data, is_extended_id=False, is_rx=False)
        try:
            self.bus.send(message)
        except (can.CanError, OSError) as exc:          # the bus went away: stop cleanly, say why
            self._bus_failed(exc)
            return False
        if self._log_writer is not None:
            self._log(message)          # the sent message itself (the interfaces read it in send)
        return True

    def _send_pending(self) -> None:
        frames = self.node.take()
        if frames:
            send, stats = self._send, self.stats
            for can_id, data in frames:
                stats["frames_out"] += send(can_id, data)

    def _receive(self, can_id: int, data: bytes) -> None:
        self.stats["frames_in"] += 1
        if self._log_writer is not None:
            self._log(can.Message(arbitration_id=can_id, data=data, is_extended_id=False, is_rx=True))
        if can_id == SYNC_COB_ID:
            self.stats["syncs"] += 1
        self.node.receive(can_id, data)
        self._send_pending()

    # ----------------------------------------------------------------- one update
    def _update(self) -> None:
        """One FPGA update: the node's clock to this update, the sample through the front end's
        conversions, the top's update, then the plant to the next one."""
        loop, node = self.loop, self.node
        if self._fault_pose is not None:
            self._check_fault_pose()
        codes, counts, velocity = loop.sample()
        counts_list = counts.tolist() if isinstance(counts, np.ndarray) else [int(c) for c in counts]
        if self.top is not None:
            # the models: the front end's conversions in the top's call (one compiled call,
            # BitExactTop.update_sample); a sample they refuse (a velocity not finite, which the
            # edge timer does not give) raises there, after the node's clock has moved on
            node.advance(self.cycles_per_update)       # update k comes at clock (k + 1)·P (module docstring)
            out = node.update_sample(codes, counts_list, velocity, self._front_end)
        else:
            currents, velocities = self._front_end(codes, velocity)
            node.advance(self.cycles_per_update)
            out = node.update(currents, counts_list, velocities)
        # the reference recorded is the FPGA's own setpoint of this update (its trajectory's)
        position = node.setpoints() if self.top is None else self.top.control.trajectory.position
        # the codes to SI in one pass over one block (×1 and /1 are exact): current commands (A),
        # residuals (N·m), positions (rad, Robot.to_rad), setpoints (rad); the block is reused (the
        # loop and the plant copy what they keep of it)
        block, (multipliers, divisors), (command_a, residual_nm, position_rad, setpoint_rad) = self._block
        block[:] = (*out.current_command, *out.residual_codes, *counts_list, *position)
        np.multiply(block, multipliers, out=block)
        np.divide(block, divisors, out=block)
        self.commands.current_a = command_a
        record = LoopOutput(
            external_torque_nm=residual_nm, position_rad=position_rad,
            velocity_rad_s=np.asarray(velocity, dtype=float), friction_torque_nm=self._zero,
            contact=self._mask_bits[out.contact], collision=self._mask_bits[out.collision], stop=out.reaction != 0)
        loop.advance(record, q_ref_rad=setpoint_rad)
        self.stats["updates"] += 1
        self._send_pending()

    def _check_fault_pose(self) -> None:
        if self._fault_pose is None:
            return
        start, direction = self._fault_pose
        progress = float(np.dot(np.asarray(self.loop.plant.q) - start, direction) / np.dot(direction, direction))
        if progress >= 1.0:
            self.loop.plant.start_faults(self.loop.plant.t_s)
            self.loop.scenario.faults = tuple(self.loop.plant.faults)
            log.info("t = %.3f s: the arm reached the fault's place; %s begins", self.sim_time_s,
                     ", ".join(type(f).__name__ for f in self.loop.plant.faults))
            self._fault_pose = None

    def _bus_failed(self, exc: Exception) -> None:
        if not self._listener.errors or self._listener.errors[-1] is not exc:
            self._listener.errors.append(exc)
        if not self._stop.is_set():
            log.error("t = %.3f s: the CAN bus failed (%s); stopping", self.sim_time_s, " ".join(str(exc).split()))
        self._stop.set()

    @property
    def _finished(self) -> bool:
        if self._listener.errors and not self._stop.is_set():     # the bus thread's receive failed
            self._bus_failed(self._listener.errors[-1])
        return self._stop.is_set() or self.loop.done

    # ----------------------------------------------------------------- the two timings
    def run(self) -> None:
        """Until the duration or a stop request (module docstring: lockstep / realtime)."""
        cpu_start = time.process_time()
        if self.loop.k == 0 and not self._finished:
            self._update()                                # update 0, before the clock starts
        # Everything allocated so far (the libraries, the models, the compiled kernels that update
        # 0 loaded: some 10^5 objects) out of the garbage collector's sight: a full collection
        # over them takes some 200 ms here, which in real time is that long an update late.
        # (Frozen before update 0, the kernels' objects stayed in: p99.9 lateness 218 ms.)
        gc.collect()
        gc.freeze()
        self._wall_start = time.monotonic()
        try:
            if self.settings.timing == "lockstep":
                self._run_lockstep()
            else:
                self._run_realtime()
        finally:
            gc.unfreeze()                                 # collectable again (a caller that runs many)
        self._wall_s = time.monotonic() - self._wall_start
        self._process_cpu_s = time.process_time() - cpu_start

    def _run_lockstep(self) -> None:
        frames = self._listener.frames
        while not self._finished:
            try:
                can_id, data = frames.get(timeout=0.1)
            except queue.Empty:
                continue
            self._receive(can_id, data)
            if can_id == SYNC_COB_ID:
                t, cpu = time.perf_counter(), time.thread_time()
                for _ in range(self.sync_period_updates):
                    if self.loop.done:
                        break
                    self._update()
                self._compute_s += time.perf_counter() - t
                self._cpu_s += time.thread_time() - cpu

    def _run_realtime(self) -> None:
        frames = self._listener.frames
        period = self.loop.period
        threshold = (self.settings.late_threshold_s if self.settings.late_threshold_s is not None
                     else self.sync_period_updates * period)
        start = time.monotonic()
        k = 0
        while not self._finished:
            due = start + k * period            # of update k + 1
            while True:                                   # frames act when received, before the update
                wait = due - time.monotonic()
                try:
                    can_id, data = frames.get(timeout=wait) if wait > 0 else frames.get_nowait()
                except queue.Empty:
                    break
                self._receive(can_id, data)
                if self._stop.is_set():
                    return
            lateness = time.monotonic() - due
            self.lateness_s.append(lateness)
            self._track_lateness(lateness, threshold)
            t, cpu = time.perf_counter(), time.thread_time()
            self._update()
            self._compute_s += time.perf_counter() - t
            self._cpu_s += time.thread_time() - cpu
            k += 1

    def _track_lateness(self, lateness: float, threshold: float) -> None:
        self.stats["max_lateness_ms"] = max(self.stats["max_lateness_ms"], lateness * 1e3)
        if not self._behind and lateness > threshold:
            self._behind = True
            self.stats["falls_behind"] += 1
            us = min(round(lateness * 1e6), 0xFFFFFFFF)
            log.warning("t = %.3f s: behind real time by %.1f ms (threshold %.1f ms)", self.sim_time_s,
                        lateness * 1e3, threshold * 1e3)
            emcy = (LATE_EMCY_CODE.to_bytes(2, "little") + bytes([self.node.error_register])
                    + us.to_bytes(4, "little") + b"\0")
            self.stats["frames_out"] += self._send(EMCY_BASE + self.node.node_id, emcy)
        elif self._behind and lateness <= threshold / 2:
            self._behind = False
            log.info("t = %.3f s: caught up with real time (lateness %.1f ms)", self.sim_time_s, lateness * 1e3)

    # ----------------------------------------------------------------- the run's record
    def result(self):
        """The ``SimulationResult`` of the run so far; its summary gains the emulator's figures."""
        result = self.loop.result()
        summary = result.summary
        reaction = self.node.collision_reaction if self.top is None else self.top.control.collision_reaction
        summary["reaction"] = self._reaction_name(reaction)
        summary["fpga"] = self.settings.fpga
        summary["timing"] = self.settings.timing
        summary["bus"] = describe(self.bus_config)
        summary["node_id"] = self.node.node_id
        summary["sync_period_updates"] = self.sync_period_updates
        summary["program_sha256"] = self.device.program.sha256
        summary["cycles_per_update"] = self.device.program.cycles_per_update()
        summary.update(self.stats)
        summary["max_lateness_ms"] = round(self.stats["max_lateness_ms"], 3)
        sim_s = self.sim_time_s
        # simulated time per second spent in updates: wall (what the load of the machine allows)
        # and this thread's CPU (what the code costs)
        summary["compute_real_time_factor"] = round(sim_s / self._compute_s, 2) if self._compute_s else None
        summary["cpu_real_time_factor"] = round(sim_s / self._cpu_s, 2) if self._cpu_s else None
        process_cpu = getattr(self, "_process_cpu_s", 0.0)
        # ... and per CPU second of the whole process (updates, frames, the bus thread)
        summary["process_cpu_real_time_factor"] = round(sim_s / process_cpu, 2) if process_cpu else None
        if self.lateness_s:
            late = np.array(self.lateness_s) * 1e3
            summary["lateness_ms"] = {f"p{q}": round(float(np.percentile(late, q)), 3) for q in (50, 90, 99, 99.9)}
            summary["lateness_ms"]["max"] = round(float(late.max()), 3)
        wall = getattr(self, "_wall_s", None)
        if self.settings.timing == "realtime" and wall:
            summary["real_time_factor"] = round(sim_s / wall, 4)
        if self._listener.errors:
            summary["bus_errors"] = [str(e) for e in self._listener.errors[:5]]
        return result
