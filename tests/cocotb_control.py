"""cocotb testbench of the observer engine + joint control (``host_tools.control_sim.EngineWithControl``) on Icarus.

Owns the HDL side of the controller check: it replays a recorded closed-loop stream
(``JG_STIMULUS``: ``.npz`` with ``current``, ``position``, ``velocity``, ``control_position``,
``control_velocity`` arrays ``(updates, n)``; the segments ``seg_update``, ``seg_joint``,
``seg_target``, ``seg_duration`` offered before their update; ``reset_before``, updates before
which ``reaction_reset`` is pulsed; ``clear_before``, updates before which the engine's
``clear`` is pulsed; ``hold_counts``, the controller's start pose;
``clock_period_ps``) and writes what the ports show after each update (``JG_RESULTS``:
``command``, ``residual``, ``gravity`` ``(updates, n)``, ``contact``, ``collision``,
``torque_enable``, ``reaction`` per update, ``status`` per segment, ``sim_cycles`` and
``wall_s``).  The comparison with the bit-exact models is the pytest side's
(``tests/test_control_sim.py``); this module knows only port names.  Run it through
``tests/cocotb_support.run_cocotb``.

Protocol (as ``host_tools.control_sim.simulate_engine_and_control``): before each update, between
clock edges, the clear, the segments (one per clock), the reaction reset and the restart; then the inputs
and ``update``; the outputs are read when the controller's ``done`` rises.
"""

from __future__ import annotations

import os
import time

import numpy as np

import cocotb
from cocotb.simtime import get_sim_time
from cocotb.triggers import FallingEdge, RisingEdge

from cocotb_common import offer, port_writer, pulse, run_update, signed_value, start_clock


def _segment_word(joint: int, target: int, duration: int) -> int:
    """``segment_layout`` packed LSB first: joint u8, target s32, duration u16."""
    return (int(joint) & 0xFF) | ((int(target) & 0xFFFFFFFF) << 8) | ((int(duration) & 0xFFFF) << 40)


@cocotb.test()
async def control_stream(dut):
    """Replay the recorded stream through engine + controller and record the commands."""
    with np.load(os.environ["JG_STIMULUS"]) as stimulus:
        data = {key: stimulus[key] for key in stimulus.files}
    current = data["current"]
    updates, n = current.shape
    period_ps = int(data["clock_period_ps"])
    segments: dict = {}
    for k, joint, target, duration in zip(data["seg_update"].tolist(), data["seg_joint"].tolist(),
                                          data["seg_target"].tolist(), data["seg_duration"].tolist()):
        segments.setdefault(k, []).append(_segment_word(joint, target, duration))
    resets = set(data["reset_before"].tolist())
    clears = set(data["clear_before"].tolist())
    for name in ("rst", "update", "restart", "clear", "reg_write", "reg_address", "reg_data", "control_reg_write",
                 "control_reg_address", "control_reg_data", "control_start", "reaction_reset", "segment__valid",
                 "segment__payload"):
        getattr(dut, name).value = 0
    start_clock(dut, period_ps)
    kinds = ("current", "position", "velocity", "control_position", "control_velocity")
    writers = [[port_writer(getattr(dut, f"{kind}__{j}")) for j in range(n)] for kind in kinds]
    streams = [data[kind] for kind in kinds]
    command_ports = [getattr(dut, f"current_command__{j}") for j in range(n)]
    residual_ports = [getattr(dut, f"residual__{j}") for j in range(n)]
    gravity_ports = [getattr(dut, f"gravity__{j}") for j in range(n)]
    command = np.zeros((updates, n), dtype=np.int64)
    residual = np.zeros((updates, n), dtype=np.int64)
    gravity = np.zeros((updates, n), dtype=np.int64)
    flags = np.zeros((updates, 4), dtype=np.int64)        # contact, collision, torque_enable, reaction
    status = []
    completed = 0
    await RisingEdge(dut.clk)
    await FallingEdge(dut.clk)
    start_cycle = get_sim_time("ps") // period_ps
    start_wall = time.perf_counter()
    try:
        # the start pose: a controller update on its own with a reaction reset takes the hold
        for j in range(n):
            writers[3][j](data["hold_counts"][j])
        dut.reaction_reset.value = 1
        await RisingEdge(dut.clk)
        dut.reaction_reset.value = 0
        dut.control_start.value = 1
        await RisingEdge(dut.clk)
        dut.control_start.value = 0
        await RisingEdge(dut.done)
        await FallingEdge(dut.clk)
        for k in range(updates):
            if k in clears:
                await pulse(dut, dut.clear)
            for word in segments.get(k, ()):
                dut.segment__payload.value = word
                await offer(dut, dut.segment__valid, dut.segment__ready)
                status.append(int(dut.segment_status.value))
            if k in resets:
                await pulse(dut, dut.reaction_reset)
            if k == 0:
                await pulse(dut, dut.restart)
            await run_update(dut, writers, [codes[k] for codes in streams])
            for j in range(n):
                command[k, j] = signed_value(command_ports[j])
                residual[k, j] = signed_value(residual_ports[j])
                gravity[k, j] = signed_value(gravity_ports[j])
            flags[k] = (int(dut.contact.value), int(dut.collision.value), int(dut.torque_enable.value),
                        int(dut.reaction.value))
            completed += 1
            await FallingEdge(dut.clk)
    finally:
        done = completed
        np.savez(os.environ["JG_RESULTS"], command=command[:done], residual=residual[:done], gravity=gravity[:done],
                 contact=flags[:done, 0], collision=flags[:done, 1], torque_enable=flags[:done, 2],
                 reaction=flags[:done, 3], status=np.array(status, dtype=np.int64),
                 sim_cycles=np.int64(get_sim_time("ps") // period_ps - start_cycle),
                 wall_s=np.float64(time.perf_counter() - start_wall))
