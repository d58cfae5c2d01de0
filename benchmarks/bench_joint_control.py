"""Cycles per update of the FPGA side: front end (sample latency) + observer engine (with the
gravity outputs) + joint control (trajectory + PD loop), for paper-2r and ur5 at 50 MHz; and
the host's cost of the bit-exact joint control's update (``BitExactJointControl.update``),
Python against compiled (``host_tools.control_kernel``), at rest and moving, n = 2 and 6.

The control cycles are measured in the Amaranth simulator, ``start`` to ``done``, in the worst
update (every joint starting a segment: the 33-clock divider) and a steady one.  The update
costs are CPU time per call (best of 5 repeats of 10,000 calls: one 65,535-update segment, lists of Python ints as the
emulator passes them).
Run: ``python benchmarks/bench_joint_control.py [--only cycles|update]``.
"""

import argparse
import time

from amaranth.sim import Simulator

from jointguard.hdl.frontend import SensorFrontEnd
from jointguard.hdl.joint_control import ControlConfig, JointControl
from jointguard.host_tools.bitexact_control import BitExactJointControl
from jointguard.host_tools.compiler import compile_observer
from jointguard.sim.robot import load_robot
from jointguard.sim.observer_config import ObserverConfig

CLOCK_HZ = 50e6
UPDATE_HZ = 1000


def control_cycles(config) -> tuple[int, int]:
    dut = JointControl(config)
    n = config.n
    measured = []

    async def bench(ctx):
        for j in range(n):
            lim = config.limits[j]
            ctx.set(dut.segment.payload, {"joint": j, "target": lim.position_max // 1000, "duration": 500})
            ctx.set(dut.segment.valid, 1)
            await ctx.tick()
        ctx.set(dut.segment.valid, 0)
        for _ in range(3):
            ctx.set(dut.start, 1)
            await ctx.tick()
            ctx.set(dut.start, 0)
            cycles = 1
            while not ctx.get(dut.done):
                await ctx.tick()
                cycles += 1
            measured.append(cycles)

    sim = Simulator(dut)
    sim.add_clock(1 / CLOCK_HZ)
    sim.add_testbench(bench)
    sim.run()
    return max(measured), measured[-1]


def update_cost_us(config, compiled: bool, moving: bool, calls: int = 10000) -> float:
    """CPU time (us) of one ``BitExactJointControl.update``, every joint on a long segment if
    ``moving`` (each call a step of it), else at rest."""
    model = BitExactJointControl(config, compiled=compiled)
    n = config.n
    if compiled and model.kernel is None:
        raise SystemExit("no compiled joint control here (no C++ compiler, or JOINTGUARD_NO_JIT set)")
    if moving:
        for j in range(n):
            assert model.push_segment(j, config.limits[j].position_max // 4, (1 << 16) - 1) == 0
    position, velocity = [1000 * (j + 1) for j in range(n)], [-300 * j for j in range(n)]
    gravity, residual = [12345 << 8] * n, [-(678 << 8)] * n
    update = model.update
    best = float("inf")
    for _ in range(5):
        start = time.thread_time()
        for _ in range(calls):
            update(position, velocity, gravity, residual, 0, 0, False)
        best = min(best, (time.thread_time() - start) / calls)
    assert any(model.trajectory.moving) == moving
    return best * 1e6


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=("cycles", "update"), help="one section only")
    args = parser.parse_args()
    for name in ("paper-2r", "ur5"):
        robot = load_robot(name)
        program = compile_observer(robot, ObserverConfig.for_robot(robot, update_hz=UPDATE_HZ, gain_per_s=10.0, friction_kind="stribeck", rest_friction="stiction"))
        config = ControlConfig.from_robot(robot, program, UPDATE_HZ, kp_nm_rad=100.0, kd_nm_s_rad=5.0)
        if args.only != "cycles":
            costs = {(compiled, moving): update_cost_us(config, compiled, moving)
                     for compiled in (False, True) for moving in (False, True)}
            print(f"{name:9s} n = {config.n}: BitExactJointControl.update  Python {costs[False, False]:5.2f} us "
                  f"at rest, "
                  f"{costs[False, True]:5.2f} us moving;  compiled {costs[True, False]:5.2f} us at rest, "
                  f"{costs[True, True]:5.2f} us moving (CPU per call)")
        if args.only == "update":
            continue
        observer_only = compile_observer(robot, ObserverConfig.for_robot(robot, update_hz=UPDATE_HZ, gain_per_s=10.0, friction_kind="stribeck", rest_friction="stiction"), gravity=False)
        frontend = SensorFrontEnd.from_robot(robot, CLOCK_HZ, UPDATE_HZ)
        fe_cycles = round(frontend.sample_latency_s * CLOCK_HZ)
        worst, steady = control_cycles(config)
        obs = program.cycles_per_update()
        total = fe_cycles + obs + worst
        print(f"{name:9s} front end {fe_cycles:5d} + observer {obs:5d} (observer only {observer_only.cycles_per_update()}, "
              f"+{obs - observer_only.cycles_per_update()} for g(q)) + control {worst:4d} worst / {steady:4d} steady "
              f"= {total:5d} cycles = {total / CLOCK_HZ * 1e6:.1f} us per update at 50 MHz")


if __name__ == "__main__":
    main()
