"""cocotb testbench of the observer engine alone, on the Verilog that Amaranth emits (Icarus).

Owns the HDL side of the engine check: it drives the engine's ports update by update from a
recorded input stream (``JG_STIMULUS``: ``.npz`` with ``current``, ``position``, ``velocity``,
arrays ``(updates, n)`` of CURRENT_A / counts / VELOCITY_CPS codes, ``clock_period_ps``, and the
strobes: ``clear_before``, updates before which ``clear`` is pulsed, and register writes
``write_before``/``write_address``/``write_code``) and
writes what the ports show after each update (``JG_RESULTS``: ``residual``, ``contact``,
``collision``, ``torque_enable``, ``cycles`` per update; ``sim_cycles`` and ``wall_s``, the clock
cycles simulated and the wall time of the replay, for the speed figures).  The comparison with
the bit-exact model is made by the pytest side (``tests/test_cocotb.py``), which knows the
program; this module knows only port names.  Run it through ``tests/cocotb_support.run_cocotb``.

Protocol (as ``host_tools.engine_sim``): inputs and ``update`` are set between clock edges, the
rising edge latches them, ``update`` drops after it; the outputs are read when ``done`` rises,
after the signals settle.  The next update is requested in that same cycle, so consecutive
updates are ``cycles_per_update`` clocks apart, as in the Amaranth simulation.
"""

from __future__ import annotations

import os
import time

import numpy as np

import cocotb
from cocotb.simtime import get_sim_time
from cocotb.triggers import FallingEdge, RisingEdge

from cocotb_common import apply_strobes, control_strobes, port_writer, run_update, signed_value, start_clock


@cocotb.test()
async def engine_stream(dut):
    """Replay the recorded stream through the engine and record its outputs."""
    with np.load(os.environ["JG_STIMULUS"]) as stimulus:
        current, position, velocity = stimulus["current"], stimulus["position"], stimulus["velocity"]
        period_ps = int(stimulus["clock_period_ps"])
        strobes = control_strobes(stimulus)
    updates, n = current.shape
    for name in ("rst", "update", "restart", "clear", "reg_write", "reg_address", "reg_data"):
        getattr(dut, name).value = 0
    start_clock(dut, period_ps)
    writers = [[port_writer(getattr(dut, f"{kind}__{j}")) for j in range(n)]
               for kind in ("current", "position", "velocity")]
    residual_ports = [getattr(dut, f"residual__{j}") for j in range(n)]
    residual = np.zeros((updates, n), dtype=np.int64)
    flags = np.zeros((updates, 4), dtype=np.int64)         # contact, collision, torque_enable, cycles
    completed = 0
    await RisingEdge(dut.clk)
    await FallingEdge(dut.clk)
    start_cycle = get_sim_time("ps") // period_ps
    start_wall = time.perf_counter()
    try:
        for k in range(updates):
            await apply_strobes(dut, strobes, k)
            await run_update(dut, writers, (current[k], position[k], velocity[k]))
            for j in range(n):
                residual[k, j] = signed_value(residual_ports[j])
            flags[k] = (int(dut.contact.value), int(dut.collision.value), int(dut.torque_enable.value),
                        int(dut.cycles.value))
            completed += 1
            await FallingEdge(dut.clk)
    finally:
        done = completed
        np.savez(os.environ["JG_RESULTS"], residual=residual[:done], contact=flags[:done, 0],
                 collision=flags[:done, 1], torque_enable=flags[:done, 2], cycles=flags[:done, 3],
                 sim_cycles=np.int64(get_sim_time("ps") // period_ps - start_cycle),
                 wall_s=np.float64(time.perf_counter() - start_wall))
