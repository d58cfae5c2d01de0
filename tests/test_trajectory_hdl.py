"""Tests of hdl/trajectory.py: bit-exact against host_tools.bitexact_control.BitExactTrajectory,
the quintic against the float one (sim.trajectory.Quintic), the queue (a segment queued while
one runs starts right after it), and refusals that leave the running motion undisturbed."""

import math

import numpy as np
from amaranth.sim import Simulator

from jointguard.hdl.qformat import VELOCITY_CPS
from jointguard.hdl.trajectory import (REFUSE_ACCELERATION, REFUSE_NONE, REFUSE_POSITION, REFUSE_QUEUE_FULL,
                                       REFUSE_VELOCITY, SETPOINT_COUNTS, JointLimits, TrajectoryInterpolator)
from jointguard.host_tools.bitexact_control import BitExactTrajectory
from jointguard.host_tools.engine_sim import offer
from jointguard.sim.robot import load_robot
from jointguard.sim.trajectory import Quintic

UPDATE_HZ = 1000


def limits():
    return JointLimits.from_robot(load_robot("paper-2r"), acceleration_limit_rad_s2=20.0)


def run(lims, schedule, updates):
    """``schedule``: {update index: [(joint, target, N), ...]} offered before that update.
    Returns (positions, velocities, statuses) of the HDL and of the model."""
    dut = TrajectoryInterpolator(lims, UPDATE_HZ)
    model = BitExactTrajectory(lims, UPDATE_HZ)
    n = len(lims)
    hdl_out, model_out, hdl_status, model_status = [], [], [], []

    async def bench(ctx):
        for k in range(updates):
            for joint, target, duration in schedule.get(k, ()):
                await offer(ctx, dut.segment, {"joint": joint, "target": target, "duration": duration})
                await ctx.tick()
                hdl_status.append(ctx.get(dut.status))
                model_status.append(model.push(joint, target, duration))
            ctx.set(dut.start, 1)
            await ctx.tick()
            ctx.set(dut.start, 0)
            await ctx.tick().until(dut.done)
            hdl_out.append((tuple(ctx.get(dut.position[j]) for j in range(n)),
                            tuple(ctx.get(dut.velocity[j]) for j in range(n))))
            pos, vel = model.step()
            model_out.append((tuple(pos), tuple(vel)))

    sim = Simulator(dut)
    sim.add_clock(1e-6)
    sim.add_testbench(bench)
    sim.run()
    return hdl_out, model_out, hdl_status, model_status


def test_quintic_matches_float_and_model():
    lims = limits()
    cpr = load_robot("paper-2r").joints[0].counts_per_joint_rev
    target, duration = 60000, 800                     # 0.92 rad in 0.8 s
    hdl, model, _, _ = run(lims, {0: [(0, target, duration)]}, duration + 5)
    assert hdl == model
    reference = Quintic(np.array([0.0]), np.array([float(target)]), duration / UPDATE_HZ, t0_s=-1.0 / UPDATE_HZ)
    worst_p = worst_v = 0.0
    for k, (pos, vel) in enumerate(hdl):
        q_ref, qd_ref, _ = reference.sample(k / UPDATE_HZ)
        worst_p = max(worst_p, abs(pos[0] * SETPOINT_COUNTS.lsb - q_ref[0]))
        worst_v = max(worst_v, abs(vel[0] * VELOCITY_CPS.lsb - qd_ref[0]))
    assert worst_p < 0.01                              # counts
    assert worst_v < 0.05                              # counts/s
    assert hdl[duration - 1][0][0] == target << 16 and hdl[-1] == ((target << 16, 0), (0, 0))
    print(f"quintic: max position error {worst_p:.2e} counts, velocity {worst_v:.2e} counts/s "
          f"({worst_v * 2 * math.pi / cpr:.2e} rad/s)")


def test_refusals_leave_the_running_motion_undisturbed():
    # segments of 150 updates at the speeds of 400-update ones (targets scaled by 150/400), so
    # 2.7x the acceleration: the limit raised from 20 to 80 rad/s² for them to pass
    lims = JointLimits.from_robot(load_robot("paper-2r"), acceleration_limit_rad_s2=80.0)
    n = 150
    first = {0: [(0, 11250, n), (1, -7500, n)]}
    queued = {**first, 50: [(0, 3750, n)]}
    refused = {**queued,
               60: [(0, 20000, 100),                     # queue full
                    (1, lims[1].position_max + 1, 300),  # beyond the position limit
                    (1, 0, 1),                           # far too fast
                    ]}
    base_hdl, base_model, _, _ = run(lims, queued, 2 * n + 20)
    hdl, model, status, model_status = run(lims, refused, 2 * n + 20)
    assert hdl == model and status == model_status
    assert status == [REFUSE_NONE, REFUSE_NONE, REFUSE_NONE, REFUSE_QUEUE_FULL, REFUSE_POSITION, REFUSE_VELOCITY]
    assert hdl == base_hdl                             # not one setpoint changed
    # the queued segment starts on the update after the first one ends, from its target
    assert hdl[n - 1][0][0] == 11250 << 16 and hdl[n][0][0] < 11250 << 16 and hdl[2 * n - 1][0][0] == 3750 << 16


def test_acceleration_refusal():
    lims = limits()
    to_counts = load_robot("paper-2r").joints[0].counts_per_joint_rev / (2 * math.pi)
    # 0.1 rad in 0.08 s: 5.77·0.1/0.0064 = 90 rad/s² > 20; speed 2.3 rad/s < 3
    _, _, status, model_status = run(lims, {0: [(0, round(0.1 * to_counts), 80)]}, 1)
    assert status == model_status == [REFUSE_ACCELERATION]
