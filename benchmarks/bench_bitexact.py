"""Bit-exact observer model speed: CPU per ``BitExactObserver.update``, Python step vs compiled step.

Run: ``python benchmarks/bench_bitexact.py [--updates N] [--repeat R]``.  For paper-2r and the
UR5 (their robot files' observer configuration at 1 kHz) it prints the program size, the
compiled kernel's build time (cold, in an empty cache directory) and its load time from the
cache, and the thread CPU time per update (best of R passes) of the generated Python step and
of the compiled step (``host_tools.observer_kernel``, sin/cos included), on two input streams:
a smooth motion from rest (every joint's phase new at every update: the Python step runs
``cordic_sincos`` for each SINCOS) and a robot holding still with noisy currents and
velocities (the Python step's sin/cos come from its cache), and the cost of one sin/cos:
``cordic_sincos`` against the compiled unit (100,000 phases in one call).  Both steps are
checked to give the same outputs.

Measured 2026-12-16 (shared 2-core machine, loaded; thread CPU per update, best of 3 passes of
2000 updates, best of two runs alternated with session 6's start, whose compiled step left the
sin/cos to ``cordic_sincos`` between two C calls; sin/cos: compiled 70-100 ns, Python 5-7 us):

=========  =======  ===========  ===============  ============
robot      stream   Python step  compiled before  compiled now
=========  =======  ===========  ===============  ============
paper-2r   moving   38.9 us      16.6 us          3.4 us
paper-2r   holding  23.8 us      5.7 us           3.2 us
ur5        moving   154.2 us     36.1 us          6.3 us
ur5        holding  100.1 us     8.9 us           5.7 us
=========  =======  ===========  ===============  ============
"""

import argparse
import os
import tempfile
import time

import numpy as np

from jointguard.hdl.isa import Opcode
from jointguard.hdl.sincos import cordic_sincos
from jointguard.host_tools import observer_kernel
from jointguard.host_tools.observer_kernel import cordic_codes
from jointguard.host_tools.bitexact import BitExactObserver
from jointguard.host_tools.compiler import compile_observer
from jointguard.host_tools.streams import smooth_motion_codes
from jointguard.sim.dynamics import Dynamics
from jointguard.sim.observer_config import ObserverConfig
from jointguard.sim.robot import load_robot

PERIOD_S = 1e-3


def _holding(stream, updates, seed):
    """The first pose of ``stream`` held: positions fixed, currents and velocities with noise."""
    rng = np.random.default_rng(seed)
    current, position, velocity = stream[0]
    n = len(current)
    return [([int(c) for c in np.asarray(current) + rng.integers(-20, 21, n)], list(position),
             [int(v) for v in rng.integers(-300, 301, n)]) for _ in range(updates)]


def _cpu_per_update_us(model_factory, stream, repeat):
    best = float("inf")
    for _ in range(repeat):
        model = model_factory()
        start = time.thread_time()
        for codes in stream:
            model.update(*codes)
        best = min(best, (time.thread_time() - start) / len(stream))
    return best * 1e6


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--updates", type=int, default=2000)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    for name in ("paper-2r", "ur5"):
        robot = load_robot(name)
        dyn = Dynamics(robot)
        program = compile_observer(robot, ObserverConfig.for_robot(robot, update_hz=1 / PERIOD_S), dynamics=dyn)
        n_sincos = sum(ins.op == Opcode.SINCOS for ins in program.instructions)
        previous = os.environ.get("JOINTGUARD_CACHE_DIR")
        with tempfile.TemporaryDirectory() as cache:
            os.environ["JOINTGUARD_CACHE_DIR"] = cache
            observer_kernel._libraries.clear()
            cold = BitExactObserver(program, compiled=True).kernel.build_s
            observer_kernel._libraries.clear()
            start = time.perf_counter()
            BitExactObserver(program, compiled=True)
            load_s = time.perf_counter() - start
        if previous is None:
            del os.environ["JOINTGUARD_CACHE_DIR"]
        else:
            os.environ["JOINTGUARD_CACHE_DIR"] = previous
        observer_kernel._libraries.clear()
        BitExactObserver(program, compiled=True)          # the user's cache, built if missing
        moving = smooth_motion_codes(robot, dyn, args.updates, PERIOD_S, seed=1)
        holding = _holding(moving, args.updates, seed=2)
        python, compiled = BitExactObserver(program, compiled=False), BitExactObserver(program, compiled=True)
        for codes in moving[:300] + holding[:300]:
            assert python.update(*codes) == compiled.update(*codes), name
        assert compiled.kernel.refused == 0
        phase = 123456789
        start = time.thread_time()
        for k in range(2000):
            cordic_sincos(phase + k, program.cordic)
        cordic_us = (time.thread_time() - start) / 2000 * 1e6
        phases = np.arange(phase, phase + 100_000, dtype=np.int64)
        cordic_codes(program.cordic, phases[:10])      # built (or loaded) outside the timing
        start = time.thread_time()
        compiled_sincos = cordic_codes(program.cordic, phases)
        c_ns = (time.thread_time() - start) / len(phases) * 1e9
        assert [tuple(v) for v in compiled_sincos[:2000].tolist()] == [cordic_sincos(int(p), program.cordic)
                                                                       for p in phases[:2000]]
        print(f"{name}: {len(program.instructions)} instructions, {n_sincos} SINCOS | kernel build {cold:.2f} s cold, "
              f"load from cache {load_s * 1e3:.0f} ms (incl. the Python step's generation) | "
              f"sin/cos: cordic_sincos {cordic_us:.1f} us/call, compiled {c_ns:.0f} ns/call")
        for label, stream in (("moving", moving), ("holding", holding)):
            py = _cpu_per_update_us(lambda: BitExactObserver(program, compiled=False), stream, args.repeat)
            c = _cpu_per_update_us(lambda: BitExactObserver(program, compiled=True), stream, args.repeat)
            print(f"  {label:8s} CPU per update: Python step {py:6.1f} us, compiled step {c:5.1f} us ({py / c:4.1f}x)")


if __name__ == "__main__":
    main()
