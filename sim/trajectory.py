"""Joint trajectories for the simulated controller: quintic point-to-point and random smooth excitation.

Owns reference generation only (position rad, velocity rad/s, acceleration rad/s² per joint at a
time t).  It must not know the plant or the controller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .kernels import jit
from .robot import Robot

__all__ = ["Quintic", "Waypoints", "RandomExcitation", "Hold"]


@dataclass(frozen=True)
class Quintic:
    """Rest-to-rest quintic from ``start`` to ``goal`` (rad) in ``duration_s``, starting at ``t0_s``."""

    start: np.ndarray
    goal: np.ndarray
    duration_s: float
    t0_s: float = 0.0

    def __post_init__(self):
        if not self.duration_s > 0:
            raise ValueError(f"quintic duration {self.duration_s} s; expected > 0")

    def sample(self, t: float):
        s = min(max((t - self.t0_s) / self.duration_s, 0.0), 1.0)
        inside = 0.0 < (t - self.t0_s) < self.duration_s
        blend = s ** 3 * (10 - 15 * s + 6 * s * s)
        dblend = 30 * s * s * (1 - s) ** 2 / self.duration_s if inside else 0.0
        ddblend = 60 * s * (1 - s) * (1 - 2 * s) / self.duration_s ** 2 if inside else 0.0
        delta = self.goal - self.start
        return self.start + blend * delta, dblend * delta, ddblend * delta

    def peak_velocity(self) -> np.ndarray:
        """Largest speed of each joint (rad/s): 15/8 · Δ / T for a quintic."""
        return 1.875 * np.abs(self.goal - self.start) / self.duration_s


@dataclass(frozen=True)
class Waypoints:
    """Quintic segments through ``points`` (rad), each taking ``segment_s``, after a hold of ``t0_s``."""

    points: tuple
    segment_s: float
    t0_s: float = 0.0

    def sample(self, t: float):
        k = int(max(t - self.t0_s, 0.0) // self.segment_s)
        k = min(k, len(self.points) - 2)
        seg = Quintic(np.asarray(self.points[k], float), np.asarray(self.points[k + 1], float),
                      self.segment_s, self.t0_s + k * self.segment_s)
        return seg.sample(t)


@dataclass(frozen=True)
class Hold:
    position: np.ndarray

    def sample(self, t: float):
        zero = np.zeros_like(self.position)
        return self.position, zero, zero


class RandomExcitation:
    """Smooth random motion: a sum of sinusoids per joint, scaled into the joint's limits.

    Each joint gets ``harmonics`` sinusoids of base frequency ``base_hz`` with random amplitudes
    and phases (seeded); the sum is scaled so that position stays inside ``fraction`` of the
    range around ``centre`` and speed below ``fraction`` of the velocity limit, and blended in
    from rest over ``ramp_s`` (a smoothstep) so the motion starts at rest.
    """

    def __init__(self, robot: Robot, centre, seed: int, base_hz: float = 0.1, harmonics: int = 5,
                 fraction: float = 0.5, accel_limit_rad_s2: float = 4.0, ramp_s: float = 1.0):
        rng = np.random.default_rng(seed)
        n = robot.n_dof
        self.centre = np.asarray(centre, dtype=float)
        self.omega = 2 * math.pi * base_hz * np.arange(1, harmonics + 1)             # rad/s
        amp = rng.normal(size=(n, harmonics)) / np.arange(1, harmonics + 1)
        phase = rng.uniform(0, 2 * math.pi, size=(n, harmonics))
        limits = robot.position_limits()
        room = np.minimum(self.centre - limits[:, 0], limits[:, 1] - self.centre) * fraction
        pos_peak = 2 * np.abs(amp).sum(axis=1)      # the value at t = 0 is removed
        vel_peak = (np.abs(amp) * self.omega).sum(axis=1)
        acc_peak = (np.abs(amp) * self.omega ** 2).sum(axis=1)
        scale = np.minimum.reduce([room / pos_peak, fraction * robot.velocity_limits() / vel_peak,
                                   accel_limit_rad_s2 / acc_peak])
        self.amp = amp * scale[:, None]
        self.phase = phase
        self.ramp_s = ramp_s
        # time-independent factors of sample(), computed once
        self._offset = (self.amp * np.sin(self.phase)).sum(axis=1)
        self._amp_omega = self.amp * self.omega
        self._amp_omega2 = self.amp * self.omega ** 2

    def sample(self, t: float):
        n = self.amp.shape[0]
        pos, vel, acc = np.empty(n), np.empty(n), np.empty(n)
        _harmonics(float(t), self.omega, self.phase, self.amp, self._amp_omega, self._amp_omega2, self._offset,
                   pos, vel, acc)
        if t < self.ramp_s:
            s = t / self.ramp_s
            w, dw, ddw = s ** 3 * (10 - 15 * s + 6 * s * s), 30 * s * s * (1 - s) ** 2 / self.ramp_s, \
                60 * s * (1 - s) * (1 - 2 * s) / self.ramp_s ** 2
            out_pos, out_vel, out_acc = np.empty(n), np.empty(n), np.empty(n)
            _ramp(self.centre, w, dw, 2 * dw, ddw, pos, vel, acc, out_pos, out_vel, out_acc)
            return out_pos, out_vel, out_acc
        return self.centre + pos, vel, acc


@jit
def _harmonics(t, omega, phase, amp, amp_omega, amp_omega2, offset, pos, vel, acc):
    """RandomExcitation's sums of sinusoids per joint: position (less its value at t = 0),
    velocity and acceleration (rad, rad/s, rad/s²), summed harmonic by harmonic."""
    for j in range(amp.shape[0]):
        p, v, a = 0.0, 0.0, 0.0
        for i in range(amp.shape[1]):
            arg = omega[i] * t + phase[j, i]
            s = math.sin(arg)
            p += amp[j, i] * s
            v += amp_omega[j, i] * math.cos(arg)
            a += amp_omega2[j, i] * s
        pos[j] = p - offset[j]
        vel[j] = v
        acc[j] = -a


@jit
def _ramp(centre, w, dw, two_dw, ddw, pos, vel, acc, out_pos, out_vel, out_acc):
    """RandomExcitation's blend from rest: ``centre + w·p``, ``w·v + ẇ·p``, ``w·a + 2ẇ·v + ẅ·p``
    (numpy's element-wise operations in their order; ``two_dw`` = 2·ẇ)."""
    for j in range(pos.shape[0]):
        p, v, a = pos[j], vel[j], acc[j]
        out_pos[j] = centre[j] + w * p
        out_vel[j] = w * v + dw * p
        out_acc[j] = w * a + two_dw * v + ddw * p
