"""Sensor models: ADC codes, Hall noise and bandwidth, decoding and calibration, encoders, velocity."""

import math

import numpy as np
import pytest

from jointguard.sim.robot import load_robot
from jointguard.sim.sensors import (Adc, CurrentDecoder, EdgeTimedVelocity, EncoderQuantizer, HallCurrentSensor,
                                    JointSensors, VelocityEstimator)


@pytest.fixture(scope="module")
def robot():
    return load_robot("paper-2r")


# ----------------------------------------------------------------------------- ADC

def test_adc_codes_for_exact_voltages_and_corners():
    adc = Adc([5.0, 5.0, 5.0, 5.0, 5.0, 5.0], 12)
    lsb = 5.0 / 4096
    volts = [0.0, 2.5, 2.5 - 1e-9, 5.0 - lsb, 5.0 - 1e-9, 7.3 * lsb]
    np.testing.assert_array_equal(adc.codes(volts), [0, 2048, 2047, 4095, 4095, 7])
    np.testing.assert_array_equal(adc.codes([-0.2, 5.0, 5.2, 1 * lsb, lsb * (1 - 1e-12), 4094.5 * lsb]),
                                  [0, 4095, 4095, 1, 0, 4094])            # clamped at both ends
    assert adc.codes(volts).dtype == np.int64


def test_adc_bits_and_reference_per_joint_from_robot(robot):
    adc = Adc.from_robot(robot)
    np.testing.assert_array_equal(adc.max_code, [4095, 4095])
    np.testing.assert_allclose(adc.lsb_v, [5 / 4096] * 2)
    with pytest.raises(ValueError, match="bits"):
        Adc([5.0], 20)
    with pytest.raises(ValueError, match="reference_v"):
        Adc([0.0], 12)


# ----------------------------------------------------------------------------- Hall sensor

def test_hall_voltage_is_offset_plus_sensitivity_without_noise():
    hall = HallCurrentSensor([0.185, 0.066], [2.5, 2.5], [0.0, 0.0], [80e3, 80e3], seed=0)
    v = hall.sample([1.0, -10.0], 1e-3)
    np.testing.assert_allclose(v, [2.5 + 0.185, 2.5 - 0.66], rtol=1e-12)


def test_hall_noise_statistics_with_a_seed():
    hall = HallCurrentSensor([0.185] * 3, [2.5] * 3, [0.005, 0.01, 0.0], [80e3] * 3, seed=42)
    samples = np.array([hall.sample(np.zeros(3), 1e-3) for _ in range(20000)]) - 2.5
    np.testing.assert_allclose(samples.mean(axis=0), 0.0, atol=4 * 0.01 / math.sqrt(20000))
    np.testing.assert_allclose(samples[:, :2].std(axis=0), [0.005, 0.01], rtol=0.03)
    assert np.all(samples[:, 2] == 0.0)
    # samples 1 ms apart are independent (correlation time 2 µs)
    lag1 = np.corrcoef(samples[:-1, 0], samples[1:, 0])[0, 1]
    assert abs(lag1) < 0.03
    again = HallCurrentSensor([0.185] * 3, [2.5] * 3, [0.005, 0.01, 0.0], [80e3] * 3, seed=42)
    np.testing.assert_array_equal(again.sample(np.zeros(3), 1e-3) - 2.5, samples[0])


def test_hall_noise_is_band_limited_for_fine_steps():
    """Stepping at 0.1 µs, the noise keeps its rms and is correlated over ~2 µs (80 kHz)."""
    joints = 400                                       # many sensors in parallel: fewer calls
    hall = HallCurrentSensor([0.1] * joints, [2.5] * joints, [0.006] * joints, [80e3] * joints, seed=1)
    samples = np.array([hall.sample(np.zeros(joints), 1e-7) for _ in range(500)]) - 2.5
    assert samples.std() == pytest.approx(0.006, rel=0.02)
    tau = 1 / (2 * math.pi * 80e3)
    lag = int(round(tau / 1e-7))                      # one correlation time, 20 steps
    corr = np.mean(samples[:-lag] * samples[lag:]) / samples.var()
    assert corr == pytest.approx(math.exp(-lag * 1e-7 / tau), abs=0.03)


def test_hall_first_order_bandwidth_step_response():
    hall = HallCurrentSensor([0.1], [2.5], [0.0], [80e3], seed=0)
    tau = 1 / (2 * math.pi * 80e3)
    v = hall.sample([2.0], tau)
    assert (v[0] - 2.5) / 0.1 == pytest.approx(2.0 * (1 - math.exp(-1)), rel=1e-12)
    v = hall.sample([2.0], 20 * tau)
    assert (v[0] - 2.5) / 0.1 == pytest.approx(2.0, rel=1e-8)


def test_hall_unit_deviations_for_the_true_sensor(robot):
    hall = HallCurrentSensor.from_robot(robot, seed=0, zero_offset_v=[0.01, 0.0], sensitivity_scale=[1.0, 1.05])
    hall.noise_v_rms[:] = 0.0
    hall.reset()
    v = hall.sample([0.0, 2.0], 1e-3)
    np.testing.assert_allclose(v, [2.51, 2.5 + 0.185 * 1.05 * 2.0], rtol=1e-12)


# ----------------------------------------------------------------------------- decoding

def test_nominal_decoder_is_unbiased_and_matches_amps_per_code(robot):
    dec = CurrentDecoder.from_robot(robot)
    np.testing.assert_allclose(dec.zero_code, [2047.5, 2047.5])
    np.testing.assert_allclose(dec.amps_per_code, [j.current_sensor.amps_per_code for j in robot.joints])
    adc = Adc.from_robot(robot)
    currents = np.linspace(-10, 10, 4001)
    sens = 0.185
    errors = []
    for i in currents:
        codes = adc.codes(np.array([2.5 + sens * i, 2.5 - sens * i]))
        errors.append(dec.current(codes) - [i, -i])
    errors = np.array(errors)
    assert np.max(np.abs(errors)) <= 0.5 * dec.amps_per_code[0] + 1e-12
    assert abs(errors.mean()) < 0.02 * dec.amps_per_code[0]


def test_decoder_rejects_bad_codes_and_names_them(robot):
    dec = CurrentDecoder.from_robot(robot)
    with pytest.raises(ValueError, match="outside 0 … "):
        dec.current([4096, 10])
    with pytest.raises(ValueError, match="integers"):
        dec.current([1.5, 10])
    with pytest.raises(ValueError, match="shape"):
        dec.current([1, 2, 3])


def test_calibration_recovers_offset_and_gain(robot):
    sensors = JointSensors(robot, seed=7, zero_offset_v=[0.012, -0.02], sensitivity_scale=[0.97, 1.04])
    dec = CurrentDecoder.from_robot(robot)
    zero = np.array([sensors.sample([0.0, 0.0], [0.0, 0.0], 1e-3)[0] for _ in range(4000)])
    ref_current = np.array([3.0, -2.0])
    ref = np.array([sensors.sample(ref_current, [0.0, 0.0], 1e-3)[0] for _ in range(4000)])
    nominal_error = np.abs(dec.current(zero[0]))
    assert np.all(nominal_error > 0.05)                       # 12 mV / 185 mV/A = 65 mA off
    cal = dec.calibrated(zero, ref, ref_current)
    decoded = np.array([cal.current(c) for c in ref]).mean(axis=0)
    np.testing.assert_allclose(decoded, ref_current, atol=2e-3)
    at_zero = np.array([cal.current(c) for c in zero]).mean(axis=0)
    np.testing.assert_allclose(at_zero, 0.0, atol=1e-9)


# ----------------------------------------------------------------------------- encoder

def test_encoder_round_trip_within_one_count(robot):
    enc = EncoderQuantizer.from_robot(robot)
    assert enc.counts_per_rev.tolist() == [409600, 409600]
    q = np.random.default_rng(3).uniform(-2.6, 2.6, size=(5000, 2))
    for row in q:
        back = enc.position(enc.counts(row))
        err = row - back
        assert np.all(err >= -1e-12) and np.all(err < enc.rad_per_count + 1e-12)


def test_encoder_counts_are_floor_and_exact_on_count_boundaries():
    enc = EncoderQuantizer([4000, 409600])
    np.testing.assert_array_equal(enc.counts([2 * math.pi, -1e-12]), [4000, -1])
    counts = np.array([[c, -c] for c in range(-300000, 300000, 997)])
    for row in counts:
        np.testing.assert_array_equal(enc.counts(enc.position(row)), row)


# ----------------------------------------------------------------------------- velocity

def test_velocity_from_counts_and_its_resolution(robot):
    est = VelocityEstimator.from_robot(robot, 1e-3)
    np.testing.assert_allclose(est.resolution_rad_s, 2 * math.pi / 409600 / 1e-3)
    assert est.resolution_rad_s[0] == pytest.approx(0.01534, rel=1e-3)
    enc = EncoderQuantizer.from_robot(robot)
    est.reset(enc.counts([0.0, 0.0]))
    speed = np.array([0.7, -1.3])
    estimates = [est.update(enc.counts(speed * k * 1e-3)) for k in range(1, 1001)]
    estimates = np.array(estimates)
    # each estimate within one count per period, the mean within a count over the whole second
    assert np.max(np.abs(estimates - speed)) <= est.resolution_rad_s[0] + 1e-12
    np.testing.assert_allclose(estimates.mean(axis=0), speed, atol=est.resolution_rad_s[0] / 1000 + 1e-12)


def test_velocity_low_pass_is_a_first_order_lag():
    est = VelocityEstimator([1000], 1e-3, cutoff_hz=10.0)
    est.reset([0])
    a = math.exp(-2 * math.pi * 10.0 * 1e-3)
    out = [est.update([5 * k])[0] for k in range(1, 51)]
    raw = 5 * 2 * math.pi / 1000 / 1e-3
    np.testing.assert_allclose(out, raw * (1 - a ** np.arange(1, 51)), rtol=1e-12)


def test_velocity_peek_does_not_change_state():
    est = VelocityEstimator([1000, 1000], 1e-3)
    est.reset([0, 0])
    first = est.peek([3, -2])
    np.testing.assert_array_equal(est.peek([3, -2]), first)
    np.testing.assert_array_equal(est.update([3, -2]), first)
    with pytest.raises(ValueError, match="integers"):
        est.update([1.5, 0])


def test_joint_sensors_chain_is_deterministic(robot):
    def run(seed):
        s = JointSensors(robot, seed=seed)
        s.reset(q_rad=[0.1, 0.2])
        return [s.sample([0.5, -0.5], [0.1 + 1e-4 * k, 0.2], 1e-3) for k in range(50)]
    a, b = run(5), run(5)
    for (ca, pa), (cb, pb) in zip(a, b):
        np.testing.assert_array_equal(ca, cb)
        np.testing.assert_array_equal(pa, pb)
    assert any(not np.array_equal(x[0], y[0]) for x, y in zip(a, run(6)))


def test_edge_timed_velocity_measures_a_constant_speed(robot):
    """Constant speed: the M/T estimate is the speed, to the 50 MHz timestamps' resolution."""
    velocity = EdgeTimedVelocity.from_robot(robot)
    speed = np.array([0.3, -0.05])                                   # rad/s
    q0 = np.array([0.1, 0.2])
    velocity.reset(q0, 0.0)
    estimates = []
    for k in range(1, 21):                                           # 1 kHz samples, 10 kHz plant steps
        times = (k - 1) * 1e-3 + np.arange(1, 11) * 1e-4
        velocity.track_steps(q0 + times[:, None] * speed, times)
        estimates.append(velocity.sample(k * 1e-3))
    # after the first sample (which starts from rest) every estimate is the speed
    np.testing.assert_allclose(np.array(estimates[2:]), np.tile(speed, (18, 1)), rtol=2e-4)


def test_edge_timed_velocity_steps_in_one_call_equal_step_by_step(robot):
    rng = np.random.default_rng(8)
    batched, single = EdgeTimedVelocity.from_robot(robot), EdgeTimedVelocity.from_robot(robot)
    q = np.array([0.4, -0.3])
    for estimator in (batched, single):
        estimator.reset(q, 0.0)
    t = 0.0
    for k in range(1, 51):
        steps = q + np.cumsum(rng.normal(scale=2e-5, size=(10, 2)), axis=0)   # wanders, reverses
        times = t + np.arange(1, 11) * 1e-4
        batched.track_steps(steps, times)
        for row, t_s in zip(steps, times):
            single.track(row.tolist(), float(t_s))
        q, t = steps[-1], times[-1]
        np.testing.assert_array_equal(batched.sample(k * 1e-3), single.sample(k * 1e-3))
    assert np.any(batched.velocity_rad_s != 0)


def test_edge_timed_velocity_reads_zero_at_rest(robot):
    velocity = EdgeTimedVelocity.from_robot(robot)
    velocity.reset([0.0, 0.0], 0.0)
    times = np.arange(1, 11) * 1e-4
    velocity.track_steps(times[:, None] * np.array([0.5, 0.5]), times)     # moves, then stops
    assert np.all(velocity.sample(1e-3) > 0)
    still = velocity._x / velocity._cpr_array
    for k in range(2, 80):
        velocity.track_steps(np.tile(still, (10, 1)), (k - 1) * 1e-3 + times)
        out = velocity.sample(k * 1e-3)
    np.testing.assert_array_equal(out, [0.0, 0.0])                    # rest_after_s = 50 ms


def test_compiled_sensor_steps_are_the_numpy_formulas(robot):
    """The Hall sensor's step, the difference velocity and the edge-timed sample (compiled) give
    the numbers of their numpy / Python forms bit for bit."""
    hall = HallCurrentSensor.from_robot(robot, seed=7)
    twin = np.random.default_rng(7)
    twin.standard_normal(2)                                   # the draw of reset()
    filtered, noise = hall.filtered_current_a.copy(), hall._noise_v.copy()
    estimator = VelocityEstimator.from_robot(robot, 1e-3, cutoff_hz=40.0)
    estimator.reset([0, 0])
    previous, velocity = np.zeros(2, dtype=np.int64), np.zeros(2)
    edges = EdgeTimedVelocity.from_robot(robot)
    edges.reset([0.1, -0.2], 0.0)
    rad = edges._quantizer.rad_per_count.tolist()
    sample_t, sample_count, out = [0.0, 0.0], edges._edge_count.tolist(), np.zeros(2)
    rng = np.random.default_rng(1)
    for k in range(1, 300):
        current = rng.normal(0.0, 2.0, 2)
        hall.advance(current, 1e-3)
        decay, scale = hall._step_terms[1e-3]
        filtered = current + (filtered - current) * decay
        noise = noise * decay + scale * twin.standard_normal(2)
        assert np.array_equal(hall.filtered_current_a, filtered) and np.array_equal(hall._noise_v, noise)
        counts = previous + rng.integers(-40, 40, 2)
        got = estimator.update(counts)
        velocity = estimator._smoothing * velocity + (1.0 - estimator._smoothing) * ((counts - previous) * estimator._scale)
        previous = counts
        assert np.array_equal(got, velocity)
        t = k * 1e-3
        q = np.array([0.1, -0.2]) + 0.3 * np.sin(np.array([3.0, 5.0]) * t) * (k < 200)
        edges.track_steps(np.linspace(q - 1e-5, q, 10), np.linspace(t - 0.9e-3, t, 10))
        got = edges.sample(t)
        edge_t, edge_count = edges._edge_t.tolist(), edges._edge_count.tolist()
        for j in range(2):            # EdgeTimedVelocity.sample's Python loop (before its kernel)
            if edge_t[j] > sample_t[j]:
                out[j] = (edge_count[j] - sample_count[j]) * rad[j] / (edge_t[j] - sample_t[j])
                sample_t[j], sample_count[j] = edge_t[j], edge_count[j]
            else:
                since = t - edge_t[j]
                bound = rad[j] / since if since > 0 else abs(out[j])
                if since >= edges.rest_after_s:
                    out[j] = 0.0
                elif abs(out[j]) > bound:
                    out[j] = math.copysign(bound, out[j])
        assert np.array_equal(got, out), k
    assert (out == 0.0).all()                 # the rest branch was reached too


def test_compiled_joint_sensor_step_is_the_checked_path(robot):
    """JointSensors.advance on arrays (one compiled pass, ``_sensors_step``) and on lists (the
    checked path: HallCurrentSensor.advance and a copy of the angles) give the same state and
    reads bit for bit; bad values get the checked path's errors and change nothing."""
    compiled, checked = JointSensors(robot, seed=3), JointSensors(robot, seed=3)
    for sensors in (compiled, checked):
        sensors.reset([0.2, -0.1], [0.1, 0.2])
    rng = np.random.default_rng(5)
    for k in range(300):
        current, q = rng.normal(0.0, 2.0, 2), rng.uniform(-3.0, 3.0, 2)
        compiled.advance(current, q, 1e-3)
        checked.advance(current.tolist(), q.tolist(), 1e-3)
        assert np.array_equal(compiled.hall.filtered_current_a, checked.hall.filtered_current_a)
        assert np.array_equal(compiled.hall._noise_v, checked.hall._noise_v)
        assert np.array_equal(compiled._q, checked._q) and compiled._q is not q
        for ours, theirs in zip(compiled.read(), checked.read()):
            assert np.array_equal(ours, theirs)
    with pytest.raises(ValueError, match=r"^joint angle \(rad\) = \[nan, 0.0\]; expected finite numbers$"):
        compiled.advance(np.zeros(2), np.array([np.nan, 0.0]), 1e-3)
    with pytest.raises(ValueError, match=r"^motor current \(A\) = \[inf, 0.0\]; expected finite numbers$"):
        compiled.advance(np.array([np.inf, 0.0]), np.zeros(2), 1e-3)
    # the refused steps drew no noise: the next step is still the checked path's, bit for bit
    compiled.advance(np.array([0.3, 0.1]), np.array([0.2, 0.1]), 1e-3)
    checked.advance([0.3, 0.1], [0.2, 0.1], 1e-3)
    assert np.array_equal(compiled.hall._noise_v, checked.hall._noise_v)
    assert np.array_equal(compiled.hall.filtered_current_a, checked.hall.filtered_current_a)
    with pytest.raises(ValueError, match=r"^joint angle \(rad\): shape \(1, 2\); expected \(2,\)$"):
        compiled.advance(np.zeros(2), np.zeros((1, 2)), 1e-3)      # a type the kernel does not take
    with pytest.raises(ValueError, match=r"^joint angle \(rad\): shape \(3,\); expected \(2,\)$"):
        compiled.advance(np.zeros(2), np.zeros(3), 1e-3)
    with pytest.raises(ValueError, match=r"^time step 0.0 s; expected a finite value > 0$"):
        compiled.advance(np.zeros(2), np.zeros(2), 0.0)


def test_hall_noise_drawn_in_blocks_is_the_per_step_draw(robot):
    """The Hall noise drawn ahead in blocks (a seed of its own) is the noise of one draw per
    step (a shared Generator: drawn step by step), bit for bit, across several blocks and a reset."""
    from jointguard.sim.sensors import _NORMALS_AHEAD
    blocks, shared = HallCurrentSensor.from_robot(robot, seed=11), HallCurrentSensor.from_robot(
        robot, seed=np.random.default_rng(11))
    assert blocks._normals_ahead == _NORMALS_AHEAD > 1 and shared._normals_ahead == 1
    rng = np.random.default_rng(2)
    for k in range(3 * _NORMALS_AHEAD + 5):
        current = rng.normal(0.0, 2.0, 2)
        blocks.advance(current, 1e-3)
        shared.advance(current.tolist(), 1e-3)
        if k == _NORMALS_AHEAD + 3:
            blocks.reset([0.1, 0.2])
            shared.reset([0.1, 0.2])
        assert np.array_equal(blocks.voltage_v, shared.voltage_v), k
        assert np.array_equal(blocks.filtered_current_a, shared.filtered_current_a)



def test_edge_tracking_leaves_a_non_finite_angle_out():
    """A step whose angle is NaN or inf leaves that joint's edge state as it was (compiled or
    not); the other joint's edges are tracked as without it."""
    from jointguard.sim.sensors import _EDGE_ROWS
    robot = load_robot("paper-2r")
    with_bad, clean = EdgeTimedVelocity.from_robot(robot), EdgeTimedVelocity.from_robot(robot)
    t = np.array([1e-4, 2e-4, 3e-4])
    q = np.array([[0.0, 0.0], [0.01, 0.02], [0.02, 0.04]])
    for bad in (np.nan, np.inf):
        q_bad = q.copy()
        q_bad[1:, 0] = bad
        before = with_bad._edges.copy(), with_bad._count.copy()
        with_bad.track_steps(q_bad, t)
        clean.track_steps(q, t)
        joint_rows = [row for name, row in _EDGE_ROWS.items() if name != "_t"]     # _t: the last step's time
        assert np.array_equal(with_bad._edges[joint_rows, 0], before[0][joint_rows, 0])
        assert with_bad._count[0] == before[1][0]
        assert with_bad._count[1] == clean._count[1] and with_bad._edge_t[1] == clean._edge_t[1]
        with_bad.reset(np.zeros(2), 0.0)
        clean.reset(np.zeros(2), 0.0)
