"""Synthetic input streams for the observer engine and its models: a smooth motion as codes.

Owns :func:`smooth_motion_codes`, the one generator of physically consistent engine inputs
without a plant: every joint moves as q = c + s (1 − cos ωt) from rest (as the observer's reset
assumes), the motor currents are the inverse dynamics plus the Coulomb + viscous part of the
robot's friction (scaled) minus an external torque, and the codes are what the front end would
hand over (``CURRENT_A``, encoder counts, ``VELOCITY_CPS``).  Used by the bit-exact tests and the
engine benchmark.  It must not simulate sensors (``sim.sensors``) or the loop (``sim.closed_loop``).
"""

from __future__ import annotations

import math

import numpy as np

from jointguard.hdl.qformat import CURRENT_A, VELOCITY_CPS

__all__ = ["smooth_motion_codes"]


def smooth_motion_codes(robot, dyn, steps: int, period_s: float, seed: int, *, external_nm=0.0,
                        friction_scale: float = 1.0) -> list[tuple[list, list, list]]:
    """``steps`` updates ``period_s`` (s) apart of (current codes, position counts, velocity codes).

    The motion: centre of each joint's range, amplitude 30 % of its half range (random sign),
    frequency 0.2–0.6 Hz (random), both from ``numpy.random.default_rng(seed)``.  ``dyn`` is the
    robot's ``sim.dynamics.Dynamics``; ``external_nm`` (N·m, scalar or per joint) is applied by
    the environment, so the motors supply that much less; ``friction_scale`` multiplies the
    robot's Coulomb and viscous friction (0: none)."""
    rng = np.random.default_rng(seed)
    n = robot.n_dof
    lim = robot.position_limits()
    centre = lim.mean(axis=1)
    span = 0.3 * (lim[:, 1] - lim[:, 0]) / 2 * rng.choice((-1.0, 1.0), n)
    w = 2 * math.pi * rng.uniform(0.2, 0.6, n)
    kt = robot.torque_per_amp()
    coulomb = np.array([j.friction.coulomb_nm for j in robot.joints]) * friction_scale
    viscous = np.array([j.friction.viscous_nm_s_rad for j in robot.joints]) * friction_scale
    out = []
    for k in range(steps):
        t = k * period_s
        q = centre + span * (1 - np.cos(w * t))
        qd = span * w * np.sin(w * t)
        qdd = span * w * w * np.cos(w * t)
        tau = dyn.inverse_dynamics(q, qd, qdd) + coulomb * np.sign(qd) + viscous * qd - external_nm
        out.append(([CURRENT_A.to_int(x) for x in tau / kt],
                    robot.to_counts(q), [VELOCITY_CPS.to_int(x) for x in robot.to_counts_per_s(qd)]))
    return out
