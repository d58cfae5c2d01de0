# amaranth: UnusedElaboratable=no
"""Tests of hdl/quadrature.py against the encoder model: exact counts, filter, illegal
transitions, index modes, and the M/T velocity (bit-exact and within its documented bound)."""

import math

import numpy as np
import pytest
from amaranth.hdl import Elaboratable, Module
from amaranth.sim import Simulator

from jointguard.hdl.qformat import VELOCITY_CPS
from jointguard.hdl.quadrature import (IndexMode, MtVelocityEstimator, QuadratureDecoder, mt_velocity,
                                       position_width_for, velocity_error_bound)
from jointguard.sim.encoder_model import EncoderModel, angle_of_count
from jointguard.sim.robot import load_robot

UR5 = load_robot("ur5")
PAPER_2R = load_robot("paper-2r")

CLOCK_HZ = 1_000_000
MAX_FILTER = 15
LEAD_IN = MAX_FILTER + 20        # encoder at rest while the decoder settles


async def _ticks(ctx, count):
    for _ in range(count):
        await ctx.tick()


def _decoder(period=250, timeout=2000, width=24):
    return QuadratureDecoder(position_width=width, capture_period_cycles=period,
                             velocity_timeout_cycles=timeout, max_filter_length=MAX_FILTER)


class _Decoders(Elaboratable):
    """``n`` decoders and the estimator they share, attached as the front end attaches them."""

    def __init__(self, n, period, timeout, width=24, clock_hz=CLOCK_HZ):
        self.decoders = [_decoder(period, timeout, width) for _ in range(n)]
        self.estimator = MtVelocityEstimator(n, clock_hz=clock_hz, capture_period_cycles=period,
                                             velocity_timeout_cycles=timeout, count_bits=width)

    def elaborate(self, platform):
        m = Module()
        m.submodules.estimator = self.estimator
        for k, dec in enumerate(self.decoders):
            m.submodules[f"decoder{k}"] = dec
            self.estimator.attach(m, k, dec)
        return m


def _walk(rng, n_edges, spacing, reversal_probability, start=0, lead_in=LEAD_IN):
    """Counts per cycle of a random walk: one count change every ``spacing()`` clocks."""
    counts = [start] * lead_in
    value, direction = start, 1
    for _ in range(n_edges):
        if rng.random() < reversal_probability:
            direction = -direction
        value += direction
        counts += [value] * spacing()
    counts += [value] * 40
    return np.array(counts)


def _run_positions(counts, filter_length, lines=16, **model_kw):
    """Simulate; return (decoder positions per cycle, model, decoder latency)."""
    dut = _decoder()
    model = EncoderModel(dut.encoder.a, dut.encoder.b, dut.encoder.z, lines_per_rev=lines,
                         angles_rad=angle_of_count(counts, lines), **model_kw)
    sim = Simulator(dut)
    sim.add_clock(1 / CLOCK_HZ)
    sim.add_process(model.process)
    positions = []

    async def testbench(ctx):
        ctx.set(dut.filter_length, filter_length)
        for _ in range(len(counts)):
            positions.append(ctx.get(dut.position))
            await ctx.tick()

    sim.add_testbench(testbench)
    sim.run()
    return np.array(positions), model, dut.latency_cycles(filter_length)


def _mismatches(positions, model, latency):
    expected = np.array([model.count_at(c - latency) for c in range(len(positions))]) - model.counts[0]
    return np.flatnonzero(positions[LEAD_IN:] != expected[LEAD_IN:])


# ----------------------------------------------------------------------------- counting

@pytest.mark.parametrize("filter_length", [1, 2, 5])
def test_count_exact_at_the_maximum_edge_rate_with_reversals(filter_length):
    rng = np.random.default_rng(filter_length)
    # every edge exactly L clocks after the previous one: the fastest the filter allows
    counts = _walk(rng, 900, lambda: filter_length, 0.35, start=0)
    positions, model, latency = _run_positions(counts, filter_length)
    assert len(_mismatches(positions, model, latency)) == 0
    assert positions[-1] == model.counts[-1]
    assert len(np.flatnonzero(np.diff(counts))) == 900


def test_count_exact_over_random_spacing_from_a_nonzero_start():
    rng = np.random.default_rng(11)
    counts = _walk(rng, 600, lambda: int(rng.integers(3, 12)), 0.2, start=2)   # A = B = 1 at reset
    positions, model, latency = _run_positions(counts, 3)
    assert len(_mismatches(positions, model, latency)) == 0
    assert positions[-1] == model.counts[-1] - 2


def test_reversals_faster_than_the_filter_are_lost():
    rng = np.random.default_rng(3)
    counts = _walk(rng, 300, lambda: 3, 0.5)          # L - 1 clocks between edges
    positions, model, latency = _run_positions(counts, 4)
    assert len(_mismatches(positions, model, latency)) > 0


def test_glitches_shorter_than_the_filter_are_ignored():
    rng = np.random.default_rng(5)
    counts = _walk(rng, 120, lambda: 60, 0.3)
    positions, model, latency = _run_positions(counts, 4, glitches=80, glitch_max_cycles=3, seed=2)
    assert len(model.glitch_list) == 80
    assert len(_mismatches(positions, model, latency)) == 0
    # the same disturbance with pulses up to L clocks does get through
    positions, model, latency = _run_positions(counts, 4, glitches=80, glitch_max_cycles=4, seed=2)
    assert len(_mismatches(positions, model, latency)) > 0


def test_contact_bounce_is_ignored():
    rng = np.random.default_rng(8)
    counts = _walk(rng, 100, lambda: 80, 0.3)
    positions, model, latency = _run_positions(counts, 5, bounce_cycles=20, glitch_max_cycles=4, seed=4)
    clean = np.array([model.count_at(c) for c in range(len(counts))])
    assert np.any(model.a_levels != ((np.mod(clean, 4) == 1) | (np.mod(clean, 4) == 2)))
    # bounce delays the filtered edge by up to the bounce window, so compare where settled
    expected = np.array([model.count_at(c - latency) for c in range(len(counts))])
    settled = [c for c in range(LEAD_IN, len(counts)) if np.all(counts[max(0, c - latency - 30):c + 1] == counts[c])]
    assert len(settled) > len(counts) // 2
    assert all(positions[c] == expected[c] for c in settled)
    assert positions[-1] == model.counts[-1]


def test_illegal_transitions_are_counted_and_do_not_move_the_position():
    dut = _decoder()
    sim = Simulator(dut)
    sim.add_clock(1 / CLOCK_HZ)
    seen = {}

    async def testbench(ctx):
        ctx.set(dut.filter_length, 2)
        await _ticks(ctx, LEAD_IN)
        # 00 -> 10 -> 11: +2; 11 -> 00 -> 11: 2 illegal; 11 -> 01: +1; 01 -> 10: illegal;
        # 10 -> 11: +1
        for a, b in [(1, 0), (1, 1), (0, 0), (1, 1), (0, 1), (1, 0), (1, 1)]:
            ctx.set(dut.encoder.a, a)
            ctx.set(dut.encoder.b, b)
            await _ticks(ctx, 10)
        seen["illegal"] = ctx.get(dut.illegal_count)
        seen["position"] = ctx.get(dut.position)

    sim.add_testbench(testbench)
    sim.run()
    assert seen == {"illegal": 3, "position": 4}


# ----------------------------------------------------------------------------- index

def _index_run(counts, lines, mode, arm_at=()):
    dut = _decoder()
    model = EncoderModel(dut.encoder.a, dut.encoder.b, dut.encoder.z, lines_per_rev=lines,
                         angles_rad=angle_of_count(counts, lines))
    sim = Simulator(dut)
    sim.add_clock(1 / CLOCK_HZ)
    sim.add_process(model.process)
    trace = []

    async def testbench(ctx):
        ctx.set(dut.filter_length, 3)
        ctx.set(dut.index_mode, mode)
        for cycle in range(len(counts)):
            ctx.set(dut.index_arm, cycle in arm_at)
            trace.append((ctx.get(dut.position), ctx.get(dut.index_position), ctx.get(dut.index_seen)))
            await ctx.tick()

    sim.add_testbench(testbench)
    sim.run()
    return trace, model


def _ramp(start, stop, spacing=8):
    step = 1 if stop > start else -1
    return [c for c in range(start, stop + step, step) for _ in range(spacing)]


def test_index_latch_mode_latches_the_count_of_every_index():
    lines = 8                                       # index every 32 counts
    counts = np.array([5] * LEAD_IN + _ramp(5, 70) + _ramp(70, -40))
    trace, model = _index_run(counts, lines, IndexMode.LATCH)
    latched = [trace[0][1]] + [t[1] for prev, t in zip(trace, trace[1:]) if t[1] != prev[1]]
    # decoder position = model count - 5; indices at counts 32, 64 forward and 64, 32, 0, -32 back
    assert latched[1:] == [27, 59, 27, -5, -37]     # 59 latched twice in a row shows once
    assert trace[-1][2] == 1
    assert trace[-1][0] == -45


def test_index_zero_mode_zeroes_once_per_arm():
    lines = 8
    counts = np.array([5] * LEAD_IN + _ramp(5, -70) + _ramp(-70, 10))
    arm = LEAD_IN + len(_ramp(5, -70))               # re-arm at the turning point
    trace, model = _index_run(counts, lines, IndexMode.ZERO, arm_at={arm})
    positions = np.array([t[0] for t in trace])
    # first index (model count 0, decoder -5): counter zeroed, the removed count latched
    first_zero = next(i for i, t in enumerate(trace) if t[2])
    assert trace[first_zero][1] == -5 and positions[first_zero] == 0
    # until re-armed the decoder follows the model exactly: -32 and -64 only latch
    assert positions[arm] == -70
    assert trace[arm - 1][1] == -64
    # re-armed on the way back: the index at model count -64 zeroes again
    assert positions[-1] == 10 + 64
    assert trace[-1][1] == 64 and trace[-1][2] == 1   # latched at model count 0
    assert trace[-1][0] - trace[-1][1] == 10


def test_index_off_mode_ignores_z():
    counts = np.array([5] * LEAD_IN + _ramp(5, -40))
    trace, _ = _index_run(counts, 8, IndexMode.OFF)
    assert all(t[1] == 0 and t[2] == 0 for t in trace)
    assert trace[-1][0] == -45


# ----------------------------------------------------------------------------- velocity

def _emulate_velocity(edges_x, counts_after, captures, latency, timeout, clock_hz, done=None):
    """Python emulation of the decoder's and the estimator's M/T state machine (module docstring),
    bit-exact.

    ``edges_x``: pin-change cycles of the count; the decoder's ``moved`` cycle is x + latency - 1.
    ``done[i]``: the estimator finished this channel for capture i (default all): the decoder's
    reference moves at every capture, the estimator's stale flag and velocity only when done.
    Returns per capture: (velocity, mode, m_ref, m_last, dt) with m_* the moved cycles of the
    interval (velocity None when not done).
    """
    moved = [x + latency - 1 for x in edges_x]
    done = [True] * len(captures) if done is None else done
    out = []
    ref_cycle, ref_count = None, 0          # None: reset, no reference (stale)
    stale = True
    velocity = 0
    seen = 0                                # edges consumed (moved cycle < capture cycle)
    for c, finished in zip(captures, done):
        new = [i for i in range(seen, len(moved)) if moved[i] < c]
        count = counts_after[new[-1]] if new else (counts_after[seen - 1] if seen else 0)
        elapsed = None if ref_cycle is None else c - ref_cycle
        stale_now = stale or elapsed is None or elapsed > timeout
        if new:
            m_last = moved[new[-1]]
            if stale_now:
                m_first = moved[new[0]]
                dn, dt = count - counts_after[new[0]], m_last - m_first
                m_ref = m_first
            else:
                dn, dt = count - ref_count, m_last - ref_cycle
                m_ref = ref_cycle
            result = (mt_velocity(dn, dt, clock_hz), "measure", m_ref, m_last, dt)
            ref_cycle, ref_count, stale_next = m_last, count, False
            seen = new[-1] + 1
        elif stale_now:
            result, stale_next = (0, "zero", None, None, None), True
        else:
            bound = mt_velocity(1, elapsed, clock_hz)
            value = int(math.copysign(min(abs(velocity), bound), velocity)) if velocity else 0
            result, stale_next = (value, "bound", None, None, None), False
        if finished:
            velocity, stale = result[0], stale_next
            out.append(result)
        else:
            out.append((None,) + result[1:])
    return out


def _estimator_schedule(captures, n, channel_cycles):
    """The documented timing of the shared estimator: per capture, the clock its channel 0 is
    selected in less one (``start``), and per channel whether it finishes before the next
    capture.  After an idle estimator, one clock gathers channel 0's interval; an early capture
    instead realigns the state file (n - channels done clocks, n if all were done in that very
    clock)."""
    starts, done, busy_until = [], [], None
    for i, c in enumerate(captures):
        if busy_until is None or c > busy_until:
            start = c + 1
        else:
            finished = sum(c >= starts[-1] + (k + 1) * channel_cycles for k in range(n))
            start = c + (n - finished if finished < n else n)
        starts.append(start)
        busy_until = start + n * channel_cycles
        nxt = captures[i + 1] if i + 1 < len(captures) else math.inf
        done.append([nxt >= start + (k + 1) * channel_cycles for k in range(n)])
    return starts, done


#: velocity segments (start clock, counts/s): fast, reversal, slow (< 1 count per period), stop
#: (decay then zero), faster still
_SEGMENTS = [(0, 0.0), (400, 20000.0), (3400, -7000.0), (6400, 900.0), (9400, 0.0), (13000, 45000.0)]


def _run_velocity(n, captures, factors, period=250, timeout=2000, filter_length=3, lines=16, cycles=15000,
                  clock_hz=CLOCK_HZ):
    """Simulate ``n`` decoders sharing an estimator, channel k moving as _SEGMENTS x factors[k]
    (the same counts per clock at any ``clock_hz``); return the bench, the models, the segments
    per channel (counts/s) and per channel [(cycle, velocity)] of its ``velocity_valid`` strobes."""
    bench = _Decoders(n, period, timeout, clock_hz=clock_hz)
    sim = Simulator(bench)
    sim.add_clock(1 / clock_hz)
    models, segments = [], []
    for dec, factor in zip(bench.decoders, factors):
        segs = [(start, v * factor * clock_hz / CLOCK_HZ) for start, v in _SEGMENTS]
        rate = np.zeros(cycles)
        for (start, v), (stop, _) in zip(segs, segs[1:] + [(cycles, 0.0)]):
            rate[start:stop] = v
        position = 0.3 + np.cumsum(rate) / clock_hz
        model = EncoderModel(dec.encoder.a, dec.encoder.b, dec.encoder.z, lines_per_rev=lines,
                             angles_rad=position * 2 * math.pi / (4 * lines))
        sim.add_process(model.process)
        models.append(model)
        segments.append(segs)
    strobes = [[] for _ in range(n)]
    est = bench.estimator
    capture_set = set(captures)

    async def testbench(ctx):
        for dec in bench.decoders:
            ctx.set(dec.filter_length, filter_length)
        for cycle in range(cycles):
            ctx.set(est.capture, cycle in capture_set)
            valid = ctx.get(est.velocity_valid)
            for k in range(n):
                if valid >> k & 1:
                    strobes[k].append((cycle, ctx.get(est.velocity[k])))
            await ctx.tick()

    sim.add_testbench(testbench)
    sim.run()
    return bench, models, segments, strobes


# 50 MHz: the target's scale constant (its odd part 390625 << 15) with a short capture period
@pytest.mark.parametrize("n, clock_hz", [(1, CLOCK_HZ), (3, CLOCK_HZ), (3, 50_000_000)])
def test_velocity_is_bit_exact_and_within_its_bound(n, clock_hz):
    period, timeout, filter_length = 250, 2000, 3
    cycles = 15000
    captures = list(range(period - 1, cycles - period, period))
    factors = [1.0, -1.3, 1.7][:n]
    bench, models, segments, strobes = _run_velocity(n, captures, factors, period, timeout, filter_length,
                                                     cycles=cycles, clock_hz=clock_hz)
    est = bench.estimator
    assert est.velocity_latency_cycles == 2 + n * est.channel_cycles
    latency = QuadratureDecoder.latency_cycles(filter_length)
    for k in range(n):
        # channel k's velocity strobes 2 + (k + 1) * channel_cycles clocks after each capture
        assert [c for c, _ in strobes[k]] == [c + 2 + (k + 1) * est.channel_cycles for c in captures]
        got = [v for _, v in strobes[k]]
        model = models[k]
        edges = np.flatnonzero(np.diff(model.counts)) + 1
        expected = _emulate_velocity(edges.tolist(), model.counts[edges].tolist(), captures, latency,
                                     timeout, clock_hz)
        assert got == [e[0] for e in expected]
        modes = [e[1] for e in expected]
        assert {"measure", "bound", "zero"} <= set(modes)

        # bound against the true (segment) velocity, where the interval lies inside one segment
        checked, worst = 0, 0.0
        segs = segments[k]
        for value, mode, m_ref, m_last, dt in expected:
            if mode != "measure" or dt is None or dt < 2:
                continue
            x_ref, x_last = m_ref - latency + 1, m_last - latency + 1
            seg = [s for s in segs if s[0] <= x_ref]
            start = seg[-1][0]
            following = [s[0] for s in segs if s[0] > start]
            stop = following[0] if following else cycles
            # the count before the reference edge must already be at the segment's speed
            if not (start + 2 * clock_hz / max(abs(seg[-1][1]), 1) <= x_ref and x_last < stop):
                continue
            true = seg[-1][1]
            error = abs(VELOCITY_CPS.to_float(value) - true)
            bound = velocity_error_bound(true, dt)
            assert error <= bound, (value, true, dt)
            worst = max(worst, error / bound)
            checked += 1
        counts = {m: modes.count(m) for m in set(modes)}
        print(f"channel {k}: {checked} intervals checked, worst error {worst:.3f} x bound; modes {counts}")
        assert checked >= 25
        # the zero velocity after the stop and the decay before it
        zero_index = next(i for i, c in enumerate(captures) if c > _SEGMENTS[4][0] and modes[i] == "zero")
        assert all(got[i] == 0 for i, mode in enumerate(modes) if mode == "zero")
        assert got[zero_index - 1] != 0 and abs(got[zero_index - 1]) < abs(got[zero_index - 3])


def test_velocity_saturates_bit_exact():
    # 50 MHz, the last segment at 8 x 45000 x 50 = 1.8e7 counts/s, beyond VELOCITY_CPS (8.4e6)
    period, timeout, filter_length = 250, 2000, 2
    captures = list(range(period - 1, 15000 - period, period))
    bench, models, _, strobes = _run_velocity(2, captures, [8.0, -8.0], period, timeout, filter_length,
                                              clock_hz=50_000_000)
    latency = QuadratureDecoder.latency_cycles(filter_length)
    for k, sign in enumerate((1, -1)):
        edges = np.flatnonzero(np.diff(models[k].counts)) + 1
        expected = _emulate_velocity(edges.tolist(), models[k].counts[edges].tolist(), captures, latency,
                                     timeout, 50_000_000)
        got = [v for _, v in strobes[k]]
        assert got == [e[0] for e in expected]
        assert got[-1] == sign * VELOCITY_CPS.max_int and got.count(sign * VELOCITY_CPS.max_int) >= 5


def test_an_early_capture_abandons_the_channels_not_done():
    n, period = 3, 250
    bench = _Decoders(n, period, 2000)
    channel_cycles = bench.estimator.channel_cycles
    regular = list(range(period - 1, 14000, period))
    # 10 clocks after capture 10: no channel done; 40 after capture 20: channel 0 done (25 clocks);
    # in the clock where capture 30's last channel finishes: all done, then the file realigns
    captures = sorted(regular + [regular[10] + 10, regular[20] + 40, regular[30] + 1 + 3 * channel_cycles])
    starts, done = _estimator_schedule(captures, n, channel_cycles)
    assert [i for i, d in enumerate(done) if not all(d)] == [10, 21] and done[21] == [True, False, False]
    assert [s - c for s, c in zip(starts, captures) if s != c + 1] == [3, 2, 3]
    _, models, _, strobes = _run_velocity(n, captures, [1.0, -1.3, 1.7], period)
    latency = QuadratureDecoder.latency_cycles(3)
    for k in range(n):
        model = models[k]
        edges = np.flatnonzero(np.diff(model.counts)) + 1
        expected = _emulate_velocity(edges.tolist(), model.counts[edges].tolist(), captures, latency, 2000,
                                     CLOCK_HZ, done=[d[k] for d in done])
        assert strobes[k] == [(start + 1 + (k + 1) * channel_cycles, e[0])
                              for start, e in zip(starts, expected) if e[0] is not None]


def test_velocity_bound_at_the_target_clock():
    # 50 MHz, 1 kHz: relative error bound about 2e-5 at a UR5 joint's velocity limit
    joint = UR5.joints[0]
    rate = joint.velocity_limit / (2 * math.pi) * joint.counts_per_joint_rev
    dt = 50_000 - 1
    assert velocity_error_bound(rate, dt) / rate < 2.1e-5
    assert mt_velocity(int(rate * 1e-3), 50_000, 50_000_000) == pytest.approx(int(rate * 1e-3) * 1000 * 256, abs=1)


def test_velocity_saturates_and_handles_zero():
    big = mt_velocity(10 ** 6, 1, 50_000_000)
    assert big == VELOCITY_CPS.max_int and mt_velocity(-10 ** 6, 1, 50_000_000) == -VELOCITY_CPS.max_int
    assert mt_velocity(0, 10, 1000) == 0


# ----------------------------------------------------------------------------- parameters

def test_position_width_from_the_robot():
    ur5, paper = UR5, PAPER_2R
    assert position_width_for(ur5.joints[0]) == 22     # 2 turns x 827392 counts
    assert position_width_for(ur5.joints[2]) == 21     # 1 turn
    assert position_width_for(paper.joints[0]) == 20   # 5.2 rad x 409600 / 2pi
    for joint in ur5.joints + paper.joints:
        width = position_width_for(joint)
        lo, hi = joint.position_limits
        span = (hi - lo) / (2 * math.pi) * joint.counts_per_joint_rev
        assert span <= 2 ** (width - 1) - 1


def test_parameters_are_checked():
    with pytest.raises(ValueError, match="position_width = 8: a capture period of 50000"):
        QuadratureDecoder(position_width=8, capture_period_cycles=50000, velocity_timeout_cycles=10 ** 6)
    with pytest.raises(ValueError, match="max_filter_length = 0"):
        QuadratureDecoder(position_width=24, capture_period_cycles=100, velocity_timeout_cycles=1000,
                          max_filter_length=0)
    with pytest.raises(ValueError, match=r"clock_hz = 1500000.5"):
        MtVelocityEstimator(2, clock_hz=1500000.5, capture_period_cycles=100, velocity_timeout_cycles=1000,
                            count_bits=24)
    with pytest.raises(ValueError, match=r"n_channels = 0"):
        MtVelocityEstimator(0, clock_hz=1e6, capture_period_cycles=100, velocity_timeout_cycles=1000, count_bits=24)
    with pytest.raises(ValueError, match=r"count_bits = 8; expected 9 .. 64"):
        MtVelocityEstimator(1, clock_hz=1e6, capture_period_cycles=100, velocity_timeout_cycles=1000, count_bits=8)
    estimator = MtVelocityEstimator(2, clock_hz=1e6, capture_period_cycles=100, velocity_timeout_cycles=1000,
                                    count_bits=24)
    with pytest.raises(ValueError, match=r"decoder: 11-bit stamps, 24-bit counts; expected 12-bit stamps"):
        estimator.attach(Module(), 0, _decoder(period=100, timeout=500))
    with pytest.raises(ValueError, match=r"channel = 2; expected 0 .. 1"):
        estimator.attach(Module(), 2, _decoder(period=100, timeout=1000))
