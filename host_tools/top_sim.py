"""Run the whole FPGA top (``hdl.top.JointGuardTop``) in the Amaranth simulator on a recorded closed-loop run.

Owns the replay of a closed-loop run recorded as analog signals (``sim.closed_loop.ClosedLoop``
with ``record_analog``: the Hall voltage of every period, the joint angles at every plant step)
through device models — one AD7476 per joint, one quadrature encoder per motor — attached to the
top's sensor pins, at a reduced clock, with host requests on the register bus between updates,
and the comparison of every update with the bit-exact model of the top
(``host_tools.bitexact_top.BitExactTop``) fed with the sample the gateware's front end produced
(:func:`replay_top`), in the Amaranth simulator or the compiled CXXRTL one
(``host_tools.cxxrtl.make_simulator``: the same testbench and device models).  It must not
model the gateware or the devices.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from jointguard.hdl.qformat import POSITION_COUNTS
from jointguard.protocol.registers import DATA_BITS, Status
from jointguard.sim.ad7476 import Ad7476Model, ClockEdgeCounter
from jointguard.sim.encoder_model import EncoderModel, counts_of_angles

from .bitexact_top import BitExactTop
from .cxxrtl import CxxrtlSimulator, make_simulator

__all__ = ["AnalogRecording", "replay_top", "TopReplay", "home_counts", "LEAD_PERIODS"]

#: The first update tick comes one period after reset: the replayed tick k is hardware tick k + 1.
LEAD_PERIODS = 1


@dataclass
class AnalogRecording:
    """A closed-loop run as analog signals: ``q_steps`` (plant steps + 1, n) joint angles (rad)
    every ``step_s``; ``hall_v`` (updates, n) the Hall voltage of each update period (V);
    ``period_s`` the update period."""

    q_steps: np.ndarray
    hall_v: np.ndarray
    step_s: float
    period_s: float

    @classmethod
    def of_loop(cls, loop) -> "AnalogRecording":
        """From a finished ``ClosedLoop(settings, record_analog=True)``."""
        return cls(np.array(loop.q_steps), np.array(loop.hall_v), loop.settings.plant.step_s, loop.period)


@dataclass
class TopReplay:
    """What :func:`replay_top` saw: per update the HDL's and the model's outputs (``(commands,
    contact, collision, reaction, level, drive_enable)``), the bus answers ``(address, word,
    hdl status, model status)`` and the number of mismatching updates.  Per update also the
    sample the engine ran on (``samples``: CURRENT_A codes, homed POSITION_COUNTS, VELOCITY_CPS
    codes, sensor flags; what a float reference is fed) and the residual codes of the HDL and of
    the model (``residuals``, program format); ``cycles``: clock cycles simulated;
    ``simulator``: the one that ran (``"cxxrtl"`` or ``"amaranth"``)."""

    hdl: list = field(default_factory=list)
    model: list = field(default_factory=list)
    requests: list = field(default_factory=list)
    adc_violations: int = 0
    samples: list = field(default_factory=list)
    residuals: list = field(default_factory=list)
    cycles: int = 0
    simulator: str = "amaranth"

    @property
    def mismatches(self) -> int:
        """Updates whose outputs or residuals differ between HDL and model (missing ones count)."""
        differ = [a != b or ra != rb for a, b, (ra, rb) in zip(self.hdl, self.model, self.residuals)]
        return sum(differ) + abs(len(self.hdl) - len(self.model))


def home_counts(robot, recording: AnalogRecording, start: int) -> list[int]:
    """The ``home_offset`` of each joint for a replay from update ``start``: the decoder counts
    from 0 at reset, one period before the tick of update ``start``; the absolute count there is
    the encoder's count of the angle then (``sim.encoder_model.counts_of_angles``)."""
    t = (start - LEAD_PERIODS) * recording.period_s
    index = min(max(t / recording.step_s, 0.0), len(recording.q_steps) - 1.0)
    low = int(math.floor(index))
    high = min(low + 1, len(recording.q_steps) - 1)
    q = recording.q_steps[low] * (1 - (index - low)) + recording.q_steps[high] * (index - low)
    return [int(counts_of_angles([float(q[j]) * joint.gear_ratio], joint.encoder.lines_per_rev)[0])
            for j, joint in enumerate(robot.joints)]


def replay_top(top, robot, recording: AnalogRecording, *, start: int, updates: int, requests=None,
               simulator: str = "amaranth") -> TopReplay:
    """Replay updates ``start`` .. ``start + updates`` of ``recording`` through ``top`` (built
    for ``robot``, its front end's clock the simulation clock) and through its bit-exact model.

    The encoders start at the recorded angles of update ``start``; before the first update the
    host homes each joint there (``home_offset``) and resets the reaction (the trajectory holds
    the position measured at the first update).  ``requests``: ``{update index: [(address,
    word), ...]}`` bus writes issued after that update (between updates, in order, to the HDL
    and the model).  ``simulator``: ``"amaranth"`` or ``"cxxrtl"`` (``make_simulator``; without
    a C++ compiler it warns and runs the Amaranth simulator).
    """
    fe = top.frontend
    n = robot.n_dof
    clock = fe.clock_hz
    period = recording.period_s
    cycles_per_period = fe.update_period_cycles
    if abs(cycles_per_period / clock - period) > 1e-9:
        raise ValueError(f"the front end's update period {cycles_per_period / clock:g} s differs from the "
                         f"recording's {period:g} s")
    if not 0 <= start and start + updates <= len(recording.hall_v):
        raise ValueError(f"updates {start} .. {start + updates}; the recording has {len(recording.hall_v)}")
    lead = LEAD_PERIODS
    total_cycles = (updates + lead + 1) * cycles_per_period
    t_run = np.arange(total_cycles) / clock - lead * period + start * period
    index = np.clip(t_run / recording.step_s, 0, len(recording.q_steps) - 1)
    low = np.floor(index).astype(int)
    high = np.minimum(low + 1, len(recording.q_steps) - 1)
    frac = (index - low)[:, None]
    q_cycles = recording.q_steps[low] * (1 - frac) + recording.q_steps[high] * frac
    timebase = ClockEdgeCounter(clock)
    encoders = [EncoderModel.for_joint(top.encoder[j].a, top.encoder[j].b, top.encoder[j].z, joint, q_cycles[:, j])
                for j, joint in enumerate(robot.joints)]
    home = home_counts(robot, recording, start)
    assert home == [int(encoder.counts[0]) for encoder in encoders]

    def voltage_of(j):
        def volts(t_s):
            k = int(math.floor((t_s - lead * period) / period + 1e-9)) + 1 + start
            return float(recording.hall_v[min(max(k, 0), len(recording.hall_v) - 1), j])
        return volts

    adcs = [Ad7476Model(top.adc.cs_n, top.adc.sclk, top.adc.sdata[j], clock_hz=clock,
                        vref_v=joint.current_sensor.adc_reference_v, voltage=voltage_of(j), name=f"adc{j}",
                        timebase=timebase) for j, joint in enumerate(robot.joints)]
    model = BitExactTop(top.program, top.control_config, top.register_map)
    rmap = top.register_map
    result = TopReplay()
    requests = dict(requests or {})
    mask = (1 << DATA_BITS) - 1

    async def request(ctx, address, word):
        bus = top.host
        ctx.set(bus.address, address)
        ctx.set(bus.write_data, word & mask)
        ctx.set(bus.write, 1)
        await ctx.tick()
        ctx.set(bus.write, 0)
        while not ctx.get(bus.ack):
            await ctx.tick()
        got = Status(ctx.get(bus.status))
        await ctx.tick()
        result.requests.append((address, word, got, model.write(address, word & mask)))

    async def bench(ctx):
        for j in range(n):
            await request(ctx, rmap["home_offset", j].address, home[j])
        await request(ctx, rmap["reaction_reset"].address, 1)
        while len(result.hdl) < updates:
            await ctx.tick().until(top.update_done)
            homed = [ctx.get(top.engine_position[j]) for j in range(n)]
            raw = [POSITION_COUNTS.wrap(q - model.held["home_offset", j]) for j, q in enumerate(homed)]
            sample = (tuple(ctx.get(top.engine_current[j]) for j in range(n)), tuple(homed),
                      tuple(ctx.get(top.engine_velocity[j]) for j in range(n)),
                      tuple(ctx.get(top.sample_flags[j]) for j in range(n)))
            want = model.update(sample[0], raw, sample[2], sample[3])
            result.samples.append(sample)
            result.residuals.append((tuple(ctx.get(top.residual[j]) for j in range(n)), want.residual_codes))
            result.model.append((want.current_command, want.contact, want.collision, want.reaction,
                                 want.reaction_level, want.drive_enable))
            result.hdl.append((tuple(ctx.get(top.current_command[j]) for j in range(n)), ctx.get(top.contact),
                               ctx.get(top.collision), ctx.get(top.reaction), ctx.get(top.reaction_level),
                               bool(ctx.get(top.drive_enable))))
            await ctx.tick()
            for address, word in requests.get(len(result.hdl) - 1, ()):
                await request(ctx, address, word)

    sim = make_simulator(top, simulator)
    sim.add_clock(1 / clock)
    sim.add_process(timebase.process)
    for device in adcs + encoders:
        sim.add_process(device.process)
    sim.add_testbench(bench)
    sim.run()
    result.adc_violations = sum(len(adc.violations) for adc in adcs)
    result.cycles = timebase.edges
    result.simulator = "cxxrtl" if isinstance(sim, CxxrtlSimulator) else "amaranth"
    return result
