"""Host side of the cocotb/Icarus verification: recorded streams, stimulus files, the runner.

Owns what the pytest entry (``tests/test_cocotb.py``) and the benchmark
(``benchmarks/bench_icarus.py``) share: recording a closed-loop run (``sim.closed_loop``,
``random-hit``, reaction none) both as engine input codes per update and as analog signals;
turning the analog record into device-model stimulus for a given clock (encoder pin changes
per cycle, ADC codes per update period, as ``host_tools.verify`` replays them in the Amaranth
simulator); the control strobes of a run (flag clears, observer register writes) and the
bit-exact model's outputs under them; the whole top's stimulus (device models and host
requests) and the bit-exact top's check of what it recorded; writing the Verilog of the engine
or of the top (``host_tools.export``); running a cocotb module on it with
``cocotb_tools.runner`` (Icarus, ``timescale=("1ns", "1ps")``).  The Amaranth (and CXXRTL) twin
of a top run is ``host_tools.top_sim.replay_top``.  The HDL-side testbenches are
``tests/cocotb_engine.py``, ``tests/cocotb_control.py`` and ``tests/cocotb_top.py`` (device
models: ``tests/cocotb_devices.py``); stimulus and results travel as ``.npz`` files named by the
environment variables ``JG_STIMULUS`` and ``JG_RESULTS``.
It must not model the observer: expected outputs come from ``host_tools.bitexact`` and
``host_tools.bitexact_top``.
"""

from __future__ import annotations

import pathlib
import shutil
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from jointguard.host_tools.export import module_name, observer_program, write_verilog
from jointguard.hdl.observer_engine import ObserverEngine
from jointguard.host_tools.bitexact import BitExactObserver
from jointguard.host_tools.loop_observers import front_end_codes
from jointguard.sim.ad7476 import voltage_to_code
from jointguard.sim.encoder_model import EncoderModel

__all__ = ["Recording", "Strobes", "record_run", "flag_plan", "model_outputs", "count_mismatches",
           "engine_stimulus", "engine_steps", "outputs_as_results", "sensor_stimulus", "top_stimulus",
           "homing_requests", "top_model_check", "icarus_top", "write_engine", "write_top", "run_cocotb",
           "icarus_available",
           "observer_program", "UPDATE_HZ", "SIM_CLOCK_HZ"]

TESTS_DIR = pathlib.Path(__file__).resolve().parent
UPDATE_HZ = 1000.0
#: The first update tick comes one period after reset: the replayed tick k is hardware tick k + 1.
LEAD_PERIODS = 1
#: Reduced clocks (Hz) of the whole top's runs with device models: they follow the encoders at
#: the velocity limit and fit the update path (observer + the controller's bound: paper-2r 1,388,
#: UR5 5,262 clocks) in the 1 ms period, as ``host_tools.verify.simulation_clock_hz`` asks, and
#: their period is a whole, even number of picoseconds (cocotb's clock).
SIM_CLOCK_HZ = {"paper-2r": 2_000_000, "ur5": 6_250_000}
#: Engine-only runs are clocked at the target's 50 MHz (the period only scales the time axis).
ENGINE_CLOCK_PERIOD_PS = 20_000


def icarus_available() -> bool:
    return shutil.which("iverilog") is not None and shutil.which("vvp") is not None


# ------------------------------------------------------------------------------------ streams
@dataclass
class Recording:
    """One closed-loop run: engine input codes per update and the analog record."""

    robot: object
    current: np.ndarray          # (updates, n) CURRENT_A codes
    position: np.ndarray         # (updates, n) counts (absolute, as the plant's sensors count)
    velocity: np.ndarray         # (updates, n) VELOCITY_CPS codes
    hall_v: np.ndarray           # (updates, n) Hall sensor voltage at each tick (V)
    q_steps: np.ndarray          # (updates * substeps + 1, n) joint angles at every plant step (rad)
    step_s: float                # plant step (s)

    @property
    def period_s(self) -> float:
        """The update period (s), as ``host_tools.top_sim.AnalogRecording`` names it."""
        return 1.0 / UPDATE_HZ


def record_run(robot, updates: int, *, seed: int = 0, scenario: str = "random-hit") -> Recording:
    """A ``scenario`` run of ``updates`` ticks at 1 kHz, recorded both ways.  The float observer
    is in the loop and the reaction is none, so the motion does not depend on the observer under
    test (``random-hit`` runs into its obstacle at 60 % of the run)."""
    from jointguard.sim.closed_loop import ClosedLoop, SimulationSettings
    from jointguard.sim.observer import MomentumObserver

    period = 1.0 / UPDATE_HZ
    settings = SimulationSettings.for_robot(robot, scenario=scenario, reaction="none", duration_s=updates * period,
                                            seed=seed, observer="float")
    loop = ClosedLoop(settings, record_analog=True)
    observer = MomentumObserver.from_config(robot, loop.dynamics, settings.observer_config)
    observer.reset(loop.initial_counts())
    current, position, velocity = [], [], []
    while not loop.done:
        codes, counts, velocity_rad_s = loop.sample()
        currents, velocities = front_end_codes(robot, codes, velocity_rad_s)
        current.append(currents)
        position.append([int(c) for c in counts])
        velocity.append(velocities)
        loop.advance(observer.update(codes, counts, velocity_rad_s))
    return Recording(robot, np.array(current, dtype=np.int64), np.array(position, dtype=np.int64),
                     np.array(velocity, dtype=np.int64), np.array(loop.hall_v), np.array(loop.q_steps),
                     settings.plant.step_s)


# ------------------------------------------------------------------------------------ strobes and the model
@dataclass
class Strobes:
    """Control actions between updates: ``clear`` pulsed before the updates in ``clear_before``;
    observer register writes ``(before_update, address, code)``, one per clock, after the clear."""

    clear_before: tuple = ()
    writes: tuple = field(default_factory=tuple)

    def arrays(self) -> dict:
        writes = np.array(self.writes, dtype=np.int64).reshape(-1, 3)
        return {"clear_before": np.array(sorted(self.clear_before), dtype=np.int64),
                "write_before": writes[:, 0], "write_address": writes[:, 1], "write_code": writes[:, 2]}


def flag_plan(program, current, position, velocity, clear_at: int) -> Strobes:
    """Strobes that make the flags of a replay window say something.  A window that starts on a
    moving arm starts the observer with p_prev = 0, so its first residuals are large and latch
    every flag; and the pipeline's encoder counters start at 0 at reset, not at the arm's
    angle (no position offset in the gateware), which leaves a gravity error in its residuals.
    So: clear the flags at ``clear_at`` and set the thresholds of each joint between the
    residual there and the peak that follows (contact at 40 %, collision at 70 % of the way),
    from a model run on the approximate inputs; a joint without a clear rise gets thresholds
    at its writable maximum (never crossed)."""
    model = BitExactObserver(program)
    n = program.n_dof
    residual = np.array([model.update([int(x) for x in c], [int(x) for x in p], [int(x) for x in v]).residual_nm
                         for c, p, v in zip(current, position, velocity)])
    settled = np.max(np.abs(residual[clear_at:clear_at + 5]), axis=0)
    peak = np.max(np.abs(residual[clear_at:]), axis=0)
    writes = []
    for j in range(n):
        if peak[j] > 1.5 * settled[j] + 0.2:
            levels = {"contact_threshold_nm": settled[j] + 0.4 * (peak[j] - settled[j]),
                      "collision_threshold_nm": settled[j] + 0.7 * (peak[j] - settled[j])}
        else:
            top = program.param("collision_threshold_nm", j).max_value
            levels = {"contact_threshold_nm": top, "collision_threshold_nm": top}
        for name, value in levels.items():
            writes.append((clear_at, *program.param_code(name, j, value)))
    return Strobes(clear_before=(clear_at,), writes=tuple(writes))


def model_outputs(program, current, position, velocity, strobes: Strobes | None = None) -> dict:
    """The bit-exact model over a stream of engine inputs (arrays ``(updates, n)``) under the
    strobes; contact/collision as bit masks (bit j = joint j), like the engine's ports."""
    strobes = strobes or Strobes()
    model = BitExactObserver(program)
    n = program.n_dof
    clears = set(strobes.clear_before)
    residual, contact, collision, enable = [], [], [], []
    for k, (cur, pos, vel) in enumerate(zip(current, position, velocity)):
        if k in clears:
            model.clear()
        for before, address, code in strobes.writes:
            if before == k:
                model.write_register(address, code)
        out = model.update([int(x) for x in cur], [int(x) for x in pos], [int(x) for x in vel])
        residual.append(out.residual_codes)
        contact.append(sum(int(b) << j for j, b in enumerate(out.contact)))
        collision.append(sum(int(b) << j for j, b in enumerate(out.collision)))
        enable.append(int(out.torque_enable))
    return {"residual": np.array(residual, dtype=np.int64).reshape(-1, n), "contact": np.array(contact),
            "collision": np.array(collision), "torque_enable": np.array(enable)}


def count_mismatches(got: dict, want: dict) -> int:
    """Updates whose residuals, flags or torque enable differ (missing updates count too)."""
    updates = min(len(got["residual"]), len(want["residual"]))
    bad = np.any(got["residual"][:updates] != want["residual"][:updates], axis=1)
    for key in ("contact", "collision", "torque_enable"):
        bad |= got[key][:updates] != want[key][:updates]
    return int(np.count_nonzero(bad)) + abs(len(got["residual"]) - len(want["residual"]))


# ------------------------------------------------------------------------------------ stimulus
def engine_stimulus(recording: Recording, updates: int | None = None, *, start: int = 0,
                    strobes: Strobes | None = None) -> dict:
    """The engine's inputs of ticks ``start .. start + updates`` (to the end by default)."""
    stop = len(recording.current) if updates is None else start + updates
    window = slice(start, stop)
    return {"current": recording.current[window], "position": recording.position[window],
            "velocity": recording.velocity[window], "clock_period_ps": np.int64(ENGINE_CLOCK_PERIOD_PS),
            **(strobes or Strobes()).arrays()}


def engine_steps(stimulus: dict) -> list:
    """An engine stimulus (:func:`engine_stimulus`) as ``host_tools.engine_sim.EngineStep`` s, for
    ``simulate_engine`` (the clears and register writes before their updates)."""
    from jointguard.host_tools.engine_sim import EngineStep

    clears = set(stimulus["clear_before"].tolist())
    writes = {}
    for before, address, code in zip(stimulus["write_before"].tolist(), stimulus["write_address"].tolist(),
                                     stimulus["write_code"].tolist()):
        writes.setdefault(before, []).append((address, code))
    return [EngineStep(tuple(c), tuple(p), tuple(v), writes=tuple(writes.get(k, ())), clear=k in clears)
            for k, (c, p, v) in enumerate(zip(stimulus["current"].tolist(), stimulus["position"].tolist(),
                                              stimulus["velocity"].tolist()))]


def outputs_as_results(outputs) -> dict:
    """``simulate_engine``'s outputs in the form of :func:`model_outputs` (flags as bit masks)."""
    return {"residual": np.array([o.residual_codes for o in outputs], dtype=np.int64),
            "contact": np.array([sum(int(b) << j for j, b in enumerate(o.contact)) for o in outputs]),
            "collision": np.array([sum(int(b) << j for j, b in enumerate(o.collision)) for o in outputs]),
            "torque_enable": np.array([int(o.torque_enable) for o in outputs])}


def sensor_stimulus(robot, recording, updates: int, clock_hz: int, *, start: int = 0,
                    strobes: Strobes | None = None) -> dict:
    """Device-model stimulus of ``updates`` hardware updates at ``clock_hz``, replaying
    ``recording`` (a :class:`Recording` or a ``host_tools.top_sim.AnalogRecording``: ``hall_v``,
    ``q_steps``, ``step_s``) from its tick ``start`` (reset comes ``LEAD_PERIODS`` before it):
    the encoder pin changes (``event_cycle``, ``event_pin``, ``event_value``; pin ``3 j + (0 A,
    1 B, 2 Z)``; the level of cycle c is driven after c clock edges), the initial levels, the
    ADC code of every joint for each update period (``adc_codes[k]``, period k as
    ``host_tools.top_sim.replay_top`` counts them), and the strobes."""
    n = robot.n_dof
    if not 0 <= start <= len(recording.hall_v) - updates:
        raise ValueError(f"start = {start}, updates = {updates}: the recording has {len(recording.hall_v)} ticks")
    period_cycles = int(round(clock_hz / UPDATE_HZ))
    total = (updates + LEAD_PERIODS + 1) * period_cycles
    t = np.arange(total) / clock_hz + (start - LEAD_PERIODS) / UPDATE_HZ
    q = recording.q_steps
    index = np.clip(t / recording.step_s, 0, len(q) - 1)
    low = np.floor(index).astype(int)
    high = np.minimum(low + 1, len(q) - 1)
    frac = (index - low)[:, None]
    q_cycles = q[low] * (1 - frac) + q[high] * frac
    waves = []
    for j, joint in enumerate(robot.joints):
        model = EncoderModel.for_joint(None, None, None, joint, q_cycles[:, j])
        waves += [model.a_levels, model.b_levels, model.z_levels]
    levels = np.array(waves, dtype=np.uint8)                      # (3 n, total)
    changes = np.zeros(levels.shape, dtype=bool)
    changes[:, 1:] = levels[:, 1:] != levels[:, :-1]
    cycles, pins = np.nonzero(changes.T)                          # sorted by cycle, then pin
    codes = np.array([[voltage_to_code(float(v), j.current_sensor.adc_reference_v)
                       for v, j in zip(row, robot.joints)] for row in recording.hall_v[start:]], dtype=np.int64)
    return {
        "clock_hz": np.int64(clock_hz), "period_cycles": np.int64(period_cycles),
        "lead_periods": np.int64(LEAD_PERIODS), "updates": np.int64(updates), "n": np.int64(n),
        "total_cycles": np.int64(total), "initial_levels": levels[:, 0].astype(np.int64),
        "event_cycle": cycles.astype(np.int64), "event_pin": pins.astype(np.int64),
        "event_value": levels[pins, cycles].astype(np.int64), "adc_codes": codes,
        **(strobes or Strobes()).arrays(),
    }


def top_stimulus(robot, recording, updates: int, clock_hz: int, *, start: int, requests: dict) -> dict:
    """:func:`sensor_stimulus` plus the host's bus writes of ``tests/cocotb_top.py``:
    ``requests`` ``{update: [(address, word), ...]}``, issued after that update's
    ``update_done`` (-1: before the first update)."""
    stimulus = sensor_stimulus(robot, recording, updates, clock_hz, start=start)
    flat = [(k, a, w) for k, items in sorted(requests.items()) for a, w in items]
    stimulus.update(req_after=np.array([f[0] for f in flat], dtype=np.int64).reshape(-1),
                    req_address=np.array([f[1] for f in flat], dtype=np.int64).reshape(-1),
                    req_word=np.array([f[2] for f in flat], dtype=np.int64).reshape(-1))
    return stimulus


def homing_requests(top, robot, recording, start: int) -> list:
    """The bus writes before the first update of a replay from ``start``: each joint's
    ``home_offset`` (``host_tools.top_sim.home_counts``), then ``reaction_reset``, as
    ``replay_top`` issues them."""
    from jointguard.host_tools.top_sim import home_counts

    rmap = top.register_map
    return ([(rmap["home_offset", j].address, h) for j, h in enumerate(home_counts(robot, recording, start))]
            + [(rmap["reaction_reset"].address, 1)])


def top_model_check(top, got: dict, requests: dict) -> tuple[int, list]:
    """The bit-exact top (``host_tools.bitexact_top``) on the samples an HDL run of ``top``
    recorded (``tests/cocotb_top.py``'s results) under the same ``requests``: (updates whose
    commands, flags, reaction, drive enable or residuals differ; the model's status of every request, in
    order)."""
    from jointguard.hdl.qformat import POSITION_COUNTS
    from jointguard.host_tools.bitexact_top import BitExactTop

    model = BitExactTop(top.program, top.control_config, top.register_map)
    statuses = [model.write(a, w) for a, w in requests.get(-1, ())]
    mismatches = 0
    for k in range(len(got["current_command"])):
        raw = [POSITION_COUNTS.wrap(int(q) - model.held["home_offset", j])
               for j, q in enumerate(got["engine_position"][k])]
        out = model.update([int(c) for c in got["engine_current"][k]], raw,
                           [int(v) for v in got["engine_velocity"][k]], [int(f) for f in got["sample_flags"][k]])
        row = (tuple(int(c) for c in got["current_command"][k]), int(got["contact"][k]), int(got["collision"][k]),
               int(got["reaction"][k]), int(got["reaction_level"][k]), bool(got["drive_enable"][k]),
               tuple(int(r) for r in got["residual"][k]))
        mismatches += row != (out.current_command, out.contact, out.collision, out.reaction, out.reaction_level,
                              out.drive_enable, out.residual_codes)
        statuses += [model.write(a, w) for a, w in requests.get(k, ())]
    return mismatches, [int(s) for s in statuses]


# ------------------------------------------------------------------------------------ Verilog + runner
def write_engine(program, build_dir) -> tuple[pathlib.Path, str]:
    name = module_name("engine", program.robot_name)
    path = write_verilog(ObserverEngine.from_program(program), pathlib.Path(build_dir) / f"{name}.v", name)
    return path, name


def write_top(top, build_dir) -> tuple[pathlib.Path, str]:
    """The Verilog of ``top`` (an ``hdl.top.JointGuardTop``): (path, top-module name)."""
    name = module_name("top", top.program.robot_name)
    return write_verilog(top, pathlib.Path(build_dir) / f"{name}.v", name), name


def icarus_top(top, robot, recording, *, start: int, updates: int, requests: dict, work_dir) -> dict:
    """``top``'s Verilog on Icarus (``tests/cocotb_top.py``) over ``updates`` updates of
    ``recording`` from ``start`` with the host's ``requests`` (:func:`top_stimulus`), checked
    by :func:`top_model_check`: the cocotb module's results plus ``mismatches``,
    ``model_status`` (list), ``encoder_edges`` and ``run_s`` (the runner's wall time, start-up
    included)."""
    stimulus = top_stimulus(robot, recording, updates, int(top.frontend.clock_hz), start=start, requests=requests)
    path, name = write_top(top, work_dir)
    got, wall = run_cocotb(path, name, "cocotb_top", stimulus, pathlib.Path(work_dir) / "run")
    mismatches, model_status = top_model_check(top, got, requests)
    return {**got, "mismatches": mismatches, "model_status": model_status,
            "encoder_edges": len(stimulus["event_cycle"]), "run_s": wall}


def run_cocotb(verilog_path, toplevel: str, test_module: str, stimulus: dict, work_dir) -> tuple[dict, float]:
    """Build ``verilog_path`` with Icarus and run the cocotb module ``test_module`` (in tests/) on
    it; return the results it wrote and the wall time of ``runner.test`` (s: simulator start,
    cocotb start-up and the run).  Under pytest a failing cocotb test fails the calling test."""
    from cocotb_tools.runner import get_runner

    work = pathlib.Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    stimulus_path = work / "stimulus.npz"
    results_path = work / "results.npz"
    np.savez(stimulus_path, **stimulus)
    if results_path.exists():
        results_path.unlink()
    if str(TESTS_DIR) not in sys.path:           # the runner hands sys.path to the simulator's Python
        sys.path.insert(0, str(TESTS_DIR))
    runner = get_runner("icarus")
    build_dir = work / "sim_build"
    # -g2005 after the runner's -g2012: Yosys's Verilog makes every `always @*` run at time 0 by
    # a dummy `reg ... = 0` in its sensitivity; Icarus in SystemVerilog mode sets declaration
    # initialisers before time 0 without an event, so those blocks (a constant-table mux whose
    # index starts at its final value, say) stay X until an input changes.  Verilog-2005 mode
    # runs the initialiser as a time-0 event, as the trick expects (amaranth-lang/amaranth#594).
    runner.build(sources=[verilog_path], hdl_toplevel=toplevel, build_dir=build_dir, timescale=("1ns", "1ps"),
                 build_args=["-g2005"], always=True, log_file=work / "build.log")
    start = time.perf_counter()
    runner.test(hdl_toplevel=toplevel, test_module=test_module, build_dir=build_dir, test_dir=work,
                extra_env={"JG_STIMULUS": str(stimulus_path), "JG_RESULTS": str(results_path)},
                timescale=("1ns", "1ps"), log_file=work / "sim.log")
    elapsed = time.perf_counter() - start
    if not results_path.exists():
        raise RuntimeError(f"the cocotb module {test_module} wrote no results; see {work / 'sim.log'}")
    with np.load(results_path) as data:
        results = {key: data[key] for key in data.files}
    return results, elapsed
