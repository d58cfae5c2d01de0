"""``jointguard verify``: one sensor stream through the HDL pipeline, the bit-exact model and the float reference.

Owns the three-way comparison of issue 4.  A closed-loop run (``random-hit``: random excitation
into an obstacle, float observer in the loop) is recorded as analog signals: the Hall sensor
voltage of every period and the joint angle at every plant step.  They drive device models (one
AD7476 per joint, one quadrature encoder per motor) attached to the whole gateware pipeline
(``hdl.pipeline.ObserverPipeline``: front end + observer engine) in the Amaranth simulator, at a
reduced clock that still follows the encoders.  At every update the engine's inputs (what the
front end handed over) are fed to the bit-exact model and, converted to physical units, to the
float reference (``sim.observer.MomentumObserver`` in the compiled program's configuration).
It must not change any of the three models.
"""

from __future__ import annotations

import math

import numpy as np

from jointguard.board import FPGA_CLOCK_HZ
from jointguard.hdl.frontend import SensorFrontEnd
from jointguard.hdl.pipeline import ObserverPipeline
from jointguard.hdl.qformat import CURRENT_A, VELOCITY_CPS
from jointguard.sim.ad7476 import Ad7476Model, ClockEdgeCounter
from jointguard.sim.closed_loop import ClosedLoop, SimulationSettings, run_loop
from jointguard.sim.encoder_model import EncoderModel
from jointguard.sim.observer import MomentumObserver
from jointguard.sim.observer_config import ObserverConfig

from .bitexact import BitExactObserver
from .cxxrtl import CxxrtlSimulator, make_simulator
from .runs import fixed_point_observer

__all__ = ["verify", "TARGET_CLOCK_HZ"]

#: The FPGA's system clock: update rates are reported for it.
TARGET_CLOCK_HZ = FPGA_CLOCK_HZ


def _simulation_clock_hz(robot, cycles_per_update: int, update_hz: float, peak_counts_s: float) -> int:
    """The slowest clock (a multiple of 100 kHz) at which the pipeline still works: the engine
    fits in one period with room for the front end, and the glitch filter follows the
    encoders at the robot's velocity limit (``SensorFrontEnd.from_robot``'s check)."""
    rates = robot.to_counts_per_s(robot.velocity_limits())
    need = max(1.5 * (cycles_per_update + 400) * update_hz, 4 * float(max(rates)), 4 * peak_counts_s)
    return int(math.ceil(need / 100e3) * 100e3)


def verify(robot, *, updates: int = 300, seed: int = 0, clock_hz: float | None = None,
           observer_config: ObserverConfig | None = None, simulator: str = "amaranth") -> dict:
    """Run the comparison over ``updates`` observer updates; return the report.  The observer is
    ``observer_config`` (default: the robot file's, ``ObserverConfig.for_robot``): the same
    program that ``simulate`` and ``hdl export`` build from it.  ``simulator``: the gateware's
    simulator, ``"amaranth"`` or ``"cxxrtl"`` (``host_tools.cxxrtl``, compiled; same results)."""
    if updates < 20:
        raise ValueError(f"--updates {updates}; expected >= 20")
    config = observer_config if observer_config is not None else ObserverConfig.for_robot(robot)
    period = config.sample_period_s
    settings = SimulationSettings.for_robot(robot, scenario="random-hit", reaction="none", observer_config=config,
                                            duration_s=updates * period, seed=seed, observer="fixed")
    # 1. The closed loop, with the bit-exact observer in it, recorded as analog signals.
    loop = ClosedLoop(settings, record_analog=True)
    loop_observer = fixed_point_observer(loop)
    loop_counts0 = loop.initial_counts()
    run_loop(loop, loop_observer)
    run = loop.result()
    program = loop_observer.program
    q_steps = np.array(loop.q_steps)                          # (updates * substeps + 1, n)
    hall = np.array(loop.hall_v)                              # (updates, n)
    n = robot.n_dof
    peak_cps = float(np.max(np.abs(robot.to_counts_per_s(run.series["qd_true_rad_s"])))) if len(hall) else 0.0
    sim_clock = int(clock_hz) if clock_hz else _simulation_clock_hz(
        robot, program.cycles_per_update(), 1 / period, peak_cps)

    # 2. The pipeline in the Amaranth simulator, fed by device models.
    frontend = SensorFrontEnd.from_robot(robot, clock_hz=sim_clock, update_hz=1 / period)
    dut = ObserverPipeline(frontend, program)
    cycles_per_period = frontend.update_period_cycles
    # The first tick comes one period after reset; the recorded run's tick k is hardware tick k + 1.
    lead_periods = 1
    total_cycles = (updates + lead_periods + 1) * cycles_per_period
    step_s = settings.plant.step_s
    t_cycles = np.arange(total_cycles) / sim_clock - lead_periods * period
    index = np.clip(t_cycles / step_s, 0, len(q_steps) - 1)
    low = np.floor(index).astype(int)
    high = np.minimum(low + 1, len(q_steps) - 1)
    frac = (index - low)[:, None]
    q_cycles = q_steps[low] * (1 - frac) + q_steps[high] * frac
    timebase = ClockEdgeCounter(sim_clock)
    encoders = [EncoderModel.for_joint(dut.encoder[j].a, dut.encoder[j].b, dut.encoder[j].z, joint, q_cycles[:, j])
                for j, joint in enumerate(robot.joints)]

    def voltage_of(j):
        def volts(t_s):
            k = int(math.floor((t_s - lead_periods * period) / period + 1e-9)) + 1
            return float(hall[min(max(k, 0), len(hall) - 1), j])
        return volts

    adcs = [Ad7476Model(dut.adc.cs_n, dut.adc.sclk, dut.adc.sdata[j], clock_hz=sim_clock,
                        vref_v=joint.current_sensor.adc_reference_v, voltage=voltage_of(j), name=f"adc{j}",
                        timebase=timebase) for j, joint in enumerate(robot.joints)]
    hdl_out, engine_in = [], []

    home_counts = [int(c) for c in loop_counts0]

    async def bench(ctx):
        ctx.set(dut.driven, (1 << n) - 1)
        # Homing: the absolute count of each joint at power-up (the encoder model starts there).
        for j, count in enumerate(home_counts):
            ctx.set(dut.home_joint, j)
            ctx.set(dut.home_value, count)
            ctx.set(dut.home_write, 1)
            await ctx.tick()
        ctx.set(dut.home_write, 0)
        while len(hdl_out) < updates:
            await ctx.tick().until(dut.done)
            engine_in.append((tuple(ctx.get(dut.engine_current[j]) for j in range(n)),
                              tuple(ctx.get(dut.engine_position[j]) for j in range(n)),
                              tuple(ctx.get(dut.engine_velocity[j]) for j in range(n))))
            hdl_out.append((tuple(ctx.get(dut.residual[j]) for j in range(n)),
                            ctx.get(dut.contact), ctx.get(dut.collision), ctx.get(dut.torque_enable)))

    sim = make_simulator(dut, simulator)
    sim.add_clock(1 / sim_clock)
    sim.add_process(timebase.process)
    for model in adcs + encoders:
        sim.add_process(model.process)
    sim.add_testbench(bench)
    sim.run()

    # 3. The bit-exact model and the float reference on the engine's inputs.
    model = BitExactObserver(program)
    reference = MomentumObserver.from_config(robot, loop.dynamics, config)
    first = engine_in[0]
    reference.reset(np.array(first[1]))
    mismatches = 0
    errors = np.zeros(n)
    first_detection = {"hdl": None, "model": None, "float": None}
    lsb = program.residual_format.lsb
    for k, ((currents, positions, velocities), (codes, contact, collision, enable)) in enumerate(zip(engine_in, hdl_out)):
        out = model.update(currents, positions, velocities)
        mask_contact = sum(int(b) << j for j, b in enumerate(out.contact))
        mask_collision = sum(int(b) << j for j, b in enumerate(out.collision))
        if (tuple(out.residual_codes) != tuple(codes) or mask_contact != contact
                or mask_collision != collision or out.torque_enable != bool(enable)):
            mismatches += 1
        ref = reference.update_currents(np.array(currents) * CURRENT_A.lsb, np.array(positions),
                                        robot.to_rad(np.array(velocities) * VELOCITY_CPS.lsb))
        errors = np.maximum(errors, np.abs(np.array(codes) * lsb - ref.residual_nm))
        if first_detection["hdl"] is None and not enable:
            first_detection["hdl"] = k
        if first_detection["model"] is None and not out.torque_enable:
            first_detection["model"] = k
        if first_detection["float"] is None and ref.stop:
            first_detection["float"] = k
    # agreement needs a detection to agree on: a run in which nothing fired proves nothing
    agree = (first_detection["hdl"] is not None and first_detection["hdl"] == first_detection["model"]
             and first_detection["float"] is not None and abs(first_detection["float"] - first_detection["hdl"]) <= 1)
    violations = [v for adc in adcs for v in adc.violations]
    cycles = program.cycles_per_update()
    return {
        "robot": robot.name,
        "updates": len(hdl_out),
        "seed": seed,
        "hdl_vs_model_mismatches": mismatches,
        "max_abs_error_vs_float_nm": errors.round(9).tolist(),
        "error_bound_nm": [round(b, 9) for b in program.error_bound_nm],
        "within_bound": bool(np.all(errors <= np.array(program.error_bound_nm))),
        "cycles_per_update": cycles,
        "program_sha256": program.sha256,
        "clock_hz": TARGET_CLOCK_HZ,
        "update_rate_hz": round(TARGET_CLOCK_HZ / cycles, 1),
        "simulation_clock_hz": sim_clock,
        "simulator": "cxxrtl" if isinstance(sim, CxxrtlSimulator) else "amaranth",
        "collision_onset_s": run.summary["collision_onset_s"],
        "first_detection_update": first_detection,
        "detection_agreement": bool(agree),
        "adc_timing_violations": len(violations),
    }
