"""``jointguard verify``: one sensor stream through the whole FPGA top, its bit-exact model and the float reference.

Owns the three-way comparison of issue 4, on the whole top of issue 10.  A closed-loop run
(``random-hit``: random excitation into an obstacle, the bit-exact observer in the loop) is
recorded as analog signals: the Hall sensor voltage of every period and the joint angle at every
plant step.  They drive device models (one AD7476 per joint, one quadrature encoder per motor)
attached to the sensor pins of the FPGA top (``hdl.top.JointGuardTop``, built by
``host_tools.fpga.build_fpga``: front end → observer engine → joint control behind the register
bus), replayed by ``host_tools.top_sim.replay_top`` at a reduced clock that still follows the
encoders and fits the update path, in the CXXRTL simulator (the device models compiled into
the model) or the Amaranth simulator (the Python device models).  The host homes the
encoders over the register bus before the first update.  At every update the top's outputs
(residuals, current commands, flags, reaction, drive enable) are compared with the bit-exact
top (``host_tools.bitexact_top.BitExactTop``) fed with the sample the front end produced, and
the residuals with the float reference (``sim.observer.MomentumObserver`` in the compiled
program's configuration) fed with the same sample in physical units: within the compiler's
error bound plus what the program's disturbance clamp (±τ_clamp) can account for where the
reference's disturbance leaves it (``host_tools.bitexact.ClampAllowance``; such updates are
counted and reported as out of the program's range, not as a mismatch).  It must not change any
of the three models.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from jointguard.board import FPGA_CLOCK_HZ
from jointguard.hdl.qformat import CURRENT_A, VELOCITY_CPS
from jointguard.sim.closed_loop import ClosedLoop, SimulationSettings, run_loop
from jointguard.sim.observer import MomentumObserver
from jointguard.sim.observer_config import ObserverConfig

from .bitexact import ClampAllowance
from .fpga import build_fpga, control_config_for
from .runs import fixed_point_observer
from .top_sim import AnalogRecording, replay_top

__all__ = ["verify", "prepare", "VerifyRun", "simulation_clock_hz", "TARGET_CLOCK_HZ"]

#: The FPGA's system clock: update rates are reported for it.
TARGET_CLOCK_HZ = FPGA_CLOCK_HZ
#: Clocks of each update period left beside the update path's bound: the front end's sampling
#: (its sample comes 72–76 clocks after the tick) and the homing requests on the bus.
_PERIOD_MARGIN_CYCLES = 400


def simulation_clock_hz(robot, path_cycles: int, update_hz: float, peak_counts_s: float = 0.0) -> int:
    """The slowest clock (a multiple of 100 kHz) at which the top still works: the update path
    (``path_cycles``: the observer's cycles + the controller's bound) fits in one period with
    room for the front end, and the glitch filter follows the encoders at the robot's velocity
    limit and at the run's peak rate ``peak_counts_s`` (``SensorFrontEnd.from_robot``'s check).
    Simulation time is proportional to the clock."""
    rates = robot.to_counts_per_s(robot.velocity_limits())
    need = max((path_cycles + _PERIOD_MARGIN_CYCLES) * update_hz, 4 * float(max(rates)), 4 * peak_counts_s)
    return int(math.ceil(need / 100e3) * 100e3)


@dataclass
class VerifyRun:
    """What :func:`prepare` makes for a comparison: the observer ``config``, the recorded closed
    loop (``loop``, its ``run`` result, ``recording``), its ``program``, the simulation clock and
    the FPGA ``top`` built for it."""

    config: ObserverConfig
    loop: ClosedLoop
    run: object
    program: object
    recording: AnalogRecording
    simulation_clock_hz: int
    top: object


def prepare(robot, *, updates: int = 300, seed: int = 0, clock_hz: float | None = None,
            observer_config: ObserverConfig | None = None) -> VerifyRun:
    """Steps 1 and 2 of :func:`verify` before the replay: the closed loop recorded, the clock
    chosen, the top built (same arguments)."""
    if updates < 20:
        raise ValueError(f"--updates {updates}; expected >= 20")
    config = observer_config if observer_config is not None else ObserverConfig.for_robot(robot)
    period = config.sample_period_s
    settings = SimulationSettings.for_robot(robot, scenario="random-hit", reaction="none", observer_config=config,
                                            duration_s=updates * period, seed=seed, observer="fixed")
    # 1. The closed loop, with the bit-exact observer in it, recorded as analog signals.
    loop = ClosedLoop(settings, record_analog=True)
    loop_observer = fixed_point_observer(loop)
    run_loop(loop, loop_observer)
    run = loop.result()
    program = loop_observer.program
    recording = AnalogRecording.of_loop(loop)
    if len(recording.hall_v) < updates:
        raise RuntimeError(f"the closed loop recorded {len(recording.hall_v)} updates; expected {updates}")

    # 2. The whole top, fed by device models, and the bit-exact top on its samples.
    if clock_hz:
        sim_clock = int(clock_hz)
    else:
        # the controller's cycle bound does not depend on the clock: take it from the constants
        control = control_config_for(robot, program, loop.dynamics)
        peak_cps = float(np.max(np.abs(robot.to_counts_per_s(run.series["qd_true_rad_s"]))))
        sim_clock = simulation_clock_hz(robot, program.cycles_per_update() + control.cycles_bound, 1 / period,
                                        peak_cps)
    design = build_fpga(robot, config, clock_hz=sim_clock, program=program, dynamics=loop.dynamics)
    return VerifyRun(config, loop, run, program, recording, sim_clock, design.top())


def verify(robot, *, updates: int = 300, seed: int = 0, clock_hz: float | None = None,
           observer_config: ObserverConfig | None = None, simulator: str = "amaranth",
           timings: dict | None = None) -> dict:
    """Run the comparison over ``updates`` observer updates; return the report.  The observer is
    ``observer_config`` (default: the robot file's, ``ObserverConfig.for_robot``): the same
    program that ``simulate`` and ``hdl export`` build from it.  ``clock_hz``: the simulation
    clock (default :func:`simulation_clock_hz`).  ``simulator``: the gateware's simulator,
    ``"amaranth"`` or ``"cxxrtl"`` (``host_tools.cxxrtl``, compiled, with the device models
    compiled in; same results).  ``timings``: a dict that receives the wall seconds of each
    step (``record_and_build_s``, ``replay_s``, ``reference_s``) for benchmarks."""
    clock = time.perf_counter()
    prepared = prepare(robot, updates=updates, seed=seed, clock_hz=clock_hz, observer_config=observer_config)
    loop, run, program, sim_clock = prepared.loop, prepared.run, prepared.program, prepared.simulation_clock_hz
    config = prepared.config
    n = robot.n_dof
    stamps = [time.perf_counter()]
    replay = replay_top(prepared.top, robot, prepared.recording, start=0, updates=updates, simulator=simulator)
    stamps.append(time.perf_counter())

    # 3. The float reference on the same samples.
    reference = MomentumObserver.from_config(robot, loop.dynamics, config)
    reference.reset(np.array(replay.samples[0][1]))
    errors = np.zeros(n)
    allowance = ClampAllowance(program)
    bound = np.array(program.error_bound_nm)
    within = True
    first_detection = {"hdl": None, "model": None, "float": None}
    lsb = program.residual_format.lsb
    for k, ((currents, positions, velocities, _flags), hdl, model, (codes, _)) in enumerate(
            zip(replay.samples, replay.hdl, replay.model, replay.residuals)):
        ref = reference.update_currents(np.array(currents) * CURRENT_A.lsb, np.array(positions),
                                        robot.to_rad(np.array(velocities) * VELOCITY_CPS.lsb))
        error = np.abs(np.array(codes) * lsb - ref.residual_nm)
        errors = np.maximum(errors, error)
        within = within and bool(np.all(error <= bound + allowance.update(ref.residual_nm)))
        # a detection: some joint's collision flag latched (what starts the collision reaction)
        if first_detection["hdl"] is None and hdl[2]:
            first_detection["hdl"] = k
        if first_detection["model"] is None and model[2]:
            first_detection["model"] = k
        if first_detection["float"] is None and ref.stop:
            first_detection["float"] = k
    # agreement needs a detection to agree on: a run in which nothing fired proves nothing
    agree = (first_detection["hdl"] is not None and first_detection["hdl"] == first_detection["model"]
             and first_detection["float"] is not None and abs(first_detection["float"] - first_detection["hdl"]) <= 1)
    cycles = program.cycles_per_update()
    report = {
        "robot": robot.name,
        "updates": len(replay.hdl),
        "seed": seed,
        "hdl_vs_model_mismatches": replay.mismatches,
        "max_abs_error_vs_float_nm": errors.round(9).tolist(),
        "error_bound_nm": [round(b, 9) for b in program.error_bound_nm],
        "within_bound": within,
        # the reference's disturbance beyond ±τ_clamp: the program clamps it (by design), the
        # float observer does not; the comparison then allows what the clamp took
        "disturbance_outside_clamp_updates": allowance.outside_updates,
        "torque_clamp_nm": [round(c, 9) for c in program.torque_clamp_nm],
        "max_clamp_allowance_nm": allowance.peak_nm.round(9).tolist(),
        "cycles_per_update": cycles,
        "program_sha256": program.sha256,
        "clock_hz": TARGET_CLOCK_HZ,
        "update_rate_hz": round(TARGET_CLOCK_HZ / cycles, 1),
        "simulation_clock_hz": sim_clock,
        "simulator": replay.simulator,
        "collision_onset_s": run.summary["collision_onset_s"],
        "first_detection_update": first_detection,
        "detection_agreement": bool(agree),
        "adc_timing_violations": replay.adc_violations,
        "simulated_cycles": replay.cycles,
    }
    if timings is not None:
        timings.update(record_and_build_s=stamps[0] - clock, replay_s=stamps[1] - stamps[0],
                       reference_s=time.perf_counter() - stamps[1])
    return report
