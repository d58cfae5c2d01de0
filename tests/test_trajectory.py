"""sim.trajectory: quintic boundary conditions, excitation limits and smoothness."""

import numpy as np
import pytest

from jointguard.sim.robot import load_robot
from jointguard.sim.trajectory import Quintic, RandomExcitation


def test_quintic_rest_to_rest():
    move = Quintic(np.array([0.0, 1.0]), np.array([1.0, -1.0]), 2.0, 0.5)
    for t in (0.0, 0.5):
        q, qd, qdd = move.sample(t)
        assert q == pytest.approx([0, 1]) and qd == pytest.approx([0, 0]) and qdd == pytest.approx([0, 0])
    q, qd, _ = move.sample(1.5)
    assert q == pytest.approx([0.5, 0.0])
    assert np.abs(qd) == pytest.approx(move.peak_velocity())          # peak at the middle
    q, qd, qdd = move.sample(2.5)
    assert q == pytest.approx([1, -1]) and qd == pytest.approx([0, 0]) and qdd == pytest.approx([0, 0])
    with pytest.raises(ValueError, match="duration"):
        Quintic(np.zeros(1), np.ones(1), 0.0)


def test_excitation_stays_inside_limits_and_is_consistent():
    robot = load_robot("paper-2r")
    centre = np.array(robot.home_rad)
    traj = RandomExcitation(robot, centre, seed=4)
    times = np.arange(0.0, 30.0, 0.001)
    samples = [traj.sample(t) for t in times]
    q = np.array([s[0] for s in samples])
    qd = np.array([s[1] for s in samples])
    limits = robot.position_limits()
    assert np.all(q >= limits[:, 0]) and np.all(q <= limits[:, 1])
    assert np.all(np.abs(qd) <= 0.5 * robot.velocity_limits() + 1e-9)
    assert q[0] == pytest.approx(centre) and qd[0] == pytest.approx([0, 0])
    # velocity is the derivative of position
    assert np.gradient(q, times, axis=0)[5:-5] == pytest.approx(qd[5:-5], abs=1e-3)


def test_random_excitation_is_its_sum_of_sinusoids():
    """The compiled sums equal the numpy formula (positions less their t = 0 value, derivatives)."""
    robot = load_robot("ur5")
    motion = RandomExcitation(robot, np.zeros(6), seed=4, ramp_s=0.5)
    for t in np.linspace(0.6, 40.0, 300):
        arg = motion.omega[None, :] * t + motion.phase
        pos = (motion.amp * np.sin(arg)).sum(axis=1) - (motion.amp * np.sin(motion.phase)).sum(axis=1)
        vel = (motion.amp * motion.omega * np.cos(arg)).sum(axis=1)
        acc = -(motion.amp * motion.omega ** 2 * np.sin(arg)).sum(axis=1)
        got = motion.sample(t)
        np.testing.assert_allclose(got[0], pos, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(got[1], vel, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(got[2], acc, rtol=1e-13, atol=1e-15)


def test_random_excitation_ramp_is_the_numpy_blend():
    """Inside the ramp the compiled blend (``_ramp``) equals the numpy expressions of the smoothstep
    blend from rest, bit for bit: w·p + centre, w·v + ẇ·p, w·a + 2ẇ·v + ẅ·p."""
    from jointguard.sim.trajectory import _harmonics
    robot = load_robot("paper-2r")
    motion = RandomExcitation(robot, np.array([0.3, -0.2]), seed=2, ramp_s=1.0)
    for t in np.linspace(0.0, 0.999, 97):
        n = motion.amp.shape[0]
        pos, vel, acc = np.empty(n), np.empty(n), np.empty(n)
        _harmonics(float(t), motion.omega, motion.phase, motion.amp, motion._amp_omega, motion._amp_omega2,
                   motion._offset, pos, vel, acc)
        s = t / motion.ramp_s
        w = s ** 3 * (10 - 15 * s + 6 * s * s)
        dw = 30 * s * s * (1 - s) ** 2 / motion.ramp_s
        ddw = 60 * s * (1 - s) * (1 - 2 * s) / motion.ramp_s ** 2
        want = (motion.centre + w * pos, w * vel + dw * pos, w * acc + 2 * dw * vel + ddw * pos)
        for got, expected in zip(motion.sample(t), want):
            assert np.array_equal(got, expected), t
