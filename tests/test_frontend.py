# amaranth: UnusedElaboratable=no
"""Tests of hdl/frontend.py: the whole front end against AD7476 and encoder models.

Runs at a reduced clock (2 MHz, 4 kHz update: 500 clocks per period) so that a dozen periods
simulate in about a second; the 50 MHz target is elaborated and checked for its parameters.
"""

import math

import numpy as np
import pytest
from amaranth.hdl import Fragment
from amaranth.sim import Simulator

from jointguard.hdl.adc import adc_current, sensor_calibration
from jointguard.hdl.frontend import FrontEndRegister, SensorFrontEnd
from jointguard.hdl.qformat import ADC_CODE, CURRENT_A, GAIN_Q, VELOCITY_CPS
from jointguard.hdl.quadrature import (IndexMode, MtVelocityEstimator, QuadratureDecoder, position_width_for,
                                       velocity_error_bound)
from jointguard.sim.ad7476 import Ad7476Model, ClockEdgeCounter, voltage_to_code
from jointguard.sim.encoder_model import EncoderModel
from jointguard.sim.robot import load_robot

UR5 = load_robot("ur5")
PAPER_2R = load_robot("paper-2r")

CLOCK_HZ = 2_000_000
UPDATE_HZ = 4_000


async def _ticks(ctx, count):
    for _ in range(count):
        await ctx.tick()


class Bench:
    """A front end for ``robot`` with one AD7476 model and one encoder model per joint.

    ``currents_a[k][j]``: motor current of joint j during period k (A, held for the period);
    ``joint_rates[j]``: joint velocity (rad/s) after ``LEAD`` periods of rest.
    """

    LEAD = 1

    def __init__(self, robot, periods, currents_a, joint_rates, clock_hz=CLOCK_HZ, update_hz=UPDATE_HZ,
                 **overrides):
        self.robot = robot
        self.clock_hz = clock_hz
        self.dut = SensorFrontEnd.from_robot(robot, clock_hz=clock_hz, update_hz=update_hz, **overrides)
        self.period = self.dut.update_period_cycles
        self.n = robot.n_dof
        self.periods = periods
        self.currents_a = currents_a
        n_cycles = (periods + 1) * self.period
        t = np.arange(n_cycles) / clock_hz
        start = self.LEAD * self.period / clock_hz
        self.joint_rates = joint_rates
        self.encoders = []
        for j, joint in enumerate(robot.joints):
            q = 0.01 + joint_rates[j] * np.clip(t - start, 0, None)
            self.encoders.append(EncoderModel.for_joint(
                self.dut.encoder[j].a, self.dut.encoder[j].b, self.dut.encoder[j].z, joint, q))
        self.adcs = []
        self.timebase = ClockEdgeCounter(clock_hz)
        for j, joint in enumerate(robot.joints):
            sensor = joint.current_sensor
            self.adcs.append(Ad7476Model(self.dut.adc.cs_n, self.dut.adc.sclk, self.dut.adc.sdata[j],
                                         clock_hz=clock_hz, vref_v=sensor.adc_reference_v,
                                         voltage=self._voltage(j), name=f"adc{j}", timebase=self.timebase))

    def _voltage(self, j):
        sensor = self.robot.joints[j].current_sensor

        def volts(t_s):
            k = min(int(round(t_s * self.clock_hz)) // self.period, len(self.currents_a) - 1)
            return sensor.zero_current_v + self.currents_a[k][j] * sensor.sensitivity_v_a
        return volts

    def run(self, each_cycle=None):
        """Simulate; return [(cycle of valid, payload)] and the cycles at which update was high."""
        dut = self.dut
        sim = Simulator(dut)
        sim.add_clock(1 / self.clock_hz)
        sim.add_process(self.timebase.process)
        for model in self.adcs + self.encoders:
            sim.add_process(model.process)
        samples, updates = [], []

        async def testbench(ctx):
            for cycle in range(self.periods * self.period + 2):
                if each_cycle is not None:
                    each_cycle(cycle, ctx)
                if ctx.get(dut.update):
                    updates.append(cycle)
                if ctx.get(dut.samples.valid):
                    samples.append((cycle, ctx.get(dut.samples.payload)))
                await ctx.tick()

        sim.add_testbench(testbench)
        sim.run()
        return samples, updates


def test_from_robot_parameters_at_the_target_clock():
    for robot in (PAPER_2R, UR5):
        fe = SensorFrontEnd.from_robot(robot)
        Fragment.get(fe, None)          # elaborates
        assert fe.n_joints == robot.n_dof
        assert fe.position_widths == [position_width_for(j) for j in robot.joints]
        assert fe.schedule.clock_hz == 50_000_000 and fe.schedule.update_hz == 1000
        assert fe.schedule.sclk_hz == 12.5e6 and fe.schedule.oversampling == 16
        assert fe.filter_length_init == [15] * robot.n_dof
        assert [(o, g) for o, g in zip(fe.offsets_init, fe.gains_init)] == \
            [sensor_calibration(j.current_sensor) for j in robot.joints]
        # one velocity unit for all joints: 2 + n * 29 clocks, within the ADC schedule's lead
        assert fe.velocity_latency_cycles == MtVelocityEstimator.latency_for(robot.n_dof, 50_000) == \
            2 + robot.n_dof * 29
        assert fe.velocity_latency_cycles <= fe.schedule.lead_cycles
        assert fe.sample_latency_s == (fe.schedule.lead_cycles + 1) / 50e6
    # paper-2r's lead is the ADC frame's (1.44 us), the UR5's the six velocities' (3.56 us)
    assert SensorFrontEnd.from_robot(PAPER_2R).schedule.lead_cycles == 71
    assert SensorFrontEnd.from_robot(UR5).schedule.lead_cycles == 2 + 6 * 29 + 1
    assert SensorFrontEnd.from_robot(UR5).position_width == 22


def test_parameters_are_checked():
    with pytest.raises(ValueError, match=r"clock_hz = 200000 cannot follow 2 x 4.2\d*e\+05 counts/s"):
        SensorFrontEnd.from_robot(UR5, clock_hz=200e3, update_hz=1e3)
    with pytest.raises(ValueError, match=r"update_hz = 3000: clock_hz / update_hz = 16666.7"):
        SensorFrontEnd.from_robot(PAPER_2R, update_hz=3000)
    with pytest.raises(ValueError, match=r"sclk_divider = 1 gives SCLK = 25 MHz"):
        SensorFrontEnd.from_robot(PAPER_2R, sclk_divider=1)
    with pytest.raises(ValueError, match=r"filter_length = 99; expected 0 .. max_filter_length = 63"):
        SensorFrontEnd(2, clock_hz=50e6, filter_length=99)
    with pytest.raises(ValueError, match=r"n_joints = 0"):
        SensorFrontEnd(0, clock_hz=50e6)


def test_samples_are_aligned_to_the_tick_and_match_the_models():
    rng = np.random.default_rng(4)
    periods = 12
    currents = rng.uniform(-8, 8, size=(periods + 1, 2))
    currents[3] = [14.0, -14.0]                 # beyond +-13.5 A: ADC saturates
    rates = [0.3, -0.45]                         # rad/s at the joint
    bench = Bench(PAPER_2R, periods, currents, rates)
    dut = bench.dut
    samples, updates = bench.run()
    period, sch = bench.period, dut.schedule

    assert updates == [k * period + period - 1 for k in range(periods)]
    assert [c for c, _ in samples] == [u + 1 for u in updates]
    latency = QuadratureDecoder.latency_cycles(dut.filter_length_init[0])
    worst = 0.0
    for k, (cycle, payload) in enumerate(samples):
        capture = k * period + sch.start_phases[-1]
        for j, joint in enumerate(PAPER_2R.joints):
            sample = payload[j]
            sensor = joint.current_sensor
            volts = sensor.zero_current_v + currents[k][j] * sensor.sensitivity_v_a
            code = voltage_to_code(volts, sensor.adc_reference_v)
            mean = code << ADC_CODE.frac_bits
            assert sample.current == adc_current(mean, dut.offsets_init[j], dut.gains_init[j])
            assert sample.flags.saturated == (code in (0, 4095))
            assert sample.flags.missing == 0 and sample.flags.stuck == 0
            if code not in (0, 4095):
                error = abs(CURRENT_A.to_float(sample.current) - currents[k][j])
                assert error <= sensor.amps_per_code + CURRENT_A.lsb
            enc = bench.encoders[j]
            assert sample.position == enc.count_at(capture - latency) - enc.counts[0]
            if k >= Bench.LEAD + 2:
                true = rates[j] * joint.gear_ratio * 4 * joint.encoder.lines_per_rev / (2 * math.pi)
                error = abs(VELOCITY_CPS.to_float(sample.velocity) - true)
                # the interval is at least one period less one count interval long
                dt = period - CLOCK_HZ / abs(true)
                assert error <= velocity_error_bound(true, int(dt))
                worst = max(worst, error / abs(true))
    assert worst < 0.02
    for model in bench.adcs:
        assert model.violations == [] and model.frames_completed == periods * sch.oversampling


def test_config_writes_and_flags():
    periods = 8
    currents = np.full((periods + 1, 2), 1.0)
    bench = Bench(PAPER_2R, periods, currents, [0.0, 0.0])
    dut, period = bench.dut, bench.period
    new_gain = GAIN_Q.to_int(0.01)
    writes = {
        10: (FrontEndRegister.ADC_GAIN, 1, new_gain),
        11: (FrontEndRegister.STUCK_LIMIT, 0, 6),
        2 * period + 5: (FrontEndRegister.INDEX_MODE, 0, IndexMode.LATCH.value),
        4 * period + 5: (FrontEndRegister.ADC_OFFSET, 0, 0),
    }

    def each_cycle(cycle, ctx):
        ctx.set(dut.driven, 0b01)
        write = writes.get(cycle)
        ctx.set(dut.config.valid, write is not None)
        if write is not None:
            ctx.set(dut.config.payload, {"register": write[0], "joint": write[1], "value": write[2]})
        # unplug the second ADC during period 5
        bench.adcs[1].responding = not (5 * period <= cycle < 6 * period)

    samples, _ = bench.run(each_cycle)
    code = voltage_to_code(2.5 + 1.0 * 0.185, 5.0) << ADC_CODE.frac_bits
    currents_got = [(p[0].current, p[1].current) for _, p in samples]
    assert currents_got[0][1] == adc_current(code, dut.offsets_init[1], new_gain)
    assert currents_got[0][0] == adc_current(code, dut.offsets_init[0], dut.gains_init[0])
    assert currents_got[4][0] == adc_current(code, 0, dut.gains_init[0])      # offset 0 from period 4
    # stuck: joint 0 driven with a constant code: 6 equal conversions (R = 4) by the 2nd tick
    assert [p[0].flags.stuck for _, p in samples] == [0] + [1] * (periods - 1)
    assert all(p[1].flags.stuck == 0 for _, p in samples)                      # not driven
    assert [p[1].flags.missing for _, p in samples] == [0, 0, 0, 0, 0, 1, 0, 0]
    assert samples[5][1][1].current == samples[4][1][1].current                # held
    assert all(p[0].flags.index_seen == 0 for _, p in samples)                 # motor at rest


def test_six_joint_ur5_front_end_runs():
    periods = 4
    rng = np.random.default_rng(9)
    currents = rng.uniform(-10, 10, size=(periods + 1, 6))
    bench = Bench(UR5, periods, currents, [0.2, -0.2, 0.1, 0.5, -0.5, 1.0])
    dut = bench.dut
    assert dut.filter_length_init == [2] * 6
    samples, updates = bench.run()
    assert len(samples) == periods
    for k, (_, payload) in enumerate(samples):
        for j, joint in enumerate(UR5.joints):
            sensor = joint.current_sensor
            code = voltage_to_code(sensor.zero_current_v + currents[k][j] * sensor.sensitivity_v_a, 5.0)
            assert payload[j].current == adc_current(code << 4, dut.offsets_init[j], dut.gains_init[j])
    # joints move in the direction of their rates; each joint's velocity is its own (the
    # shared unit's channels in joint order), within the bound of its interval
    last = samples[-1][1]
    assert [np.sign(last[j].position) for j in range(6)] == [1, -1, 1, 1, -1, 1]
    assert [np.sign(last[j].velocity) for j in range(6)] == [1, -1, 1, 1, -1, 1]
    for j, joint in enumerate(UR5.joints):
        true = bench.joint_rates[j] * joint.gear_ratio * 4 * joint.encoder.lines_per_rev / (2 * math.pi)
        dt = bench.period - CLOCK_HZ / abs(true)
        assert abs(VELOCITY_CPS.to_float(last[j].velocity) - true) <= velocity_error_bound(true, int(dt))


@pytest.mark.slow
def test_ur5_at_the_target_clock():
    """Two full 1 kHz periods of the 6-joint front end at 50 MHz with strict AD7476 models."""
    periods = 2
    rng = np.random.default_rng(2)
    currents = rng.uniform(-20, 20, size=(periods + 1, 6))
    bench = Bench(UR5, periods, currents, [0.5, -0.5, 1.0, -1.0, 2.0, -2.0], clock_hz=50_000_000, update_hz=1_000)
    samples, updates = bench.run()
    assert len(samples) == periods and bench.dut.schedule.sclk_hz == 12.5e6
    for k, (_, payload) in enumerate(samples):
        for j, joint in enumerate(UR5.joints):
            sensor = joint.current_sensor
            code = voltage_to_code(sensor.zero_current_v + currents[k][j] * sensor.sensitivity_v_a, 5.0)
            assert payload[j].current == adc_current(code << 4, bench.dut.offsets_init[j], bench.dut.gains_init[j])
    assert all(m.violations == [] and m.frames_completed == 2 * 16 for m in bench.adcs)
