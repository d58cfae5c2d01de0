"""cocotb testbench of the whole FPGA top (``hdl.top.JointGuardTop``) on the Verilog Amaranth emits.

Drives the sensor pins with the device models of ``tests/cocotb_devices.py`` (AD7476s,
encoders) from a recorded run, issues host requests on the register bus between updates, and
records every update.  Stimulus (``JG_STIMULUS``): the sensor stimulus
(``tests/cocotb_support.sensor_stimulus``) plus the requests ``req_after`` (the update after
whose ``update_done`` the request is issued; -1: before the first), ``req_address``,
``req_word``.  Results (``JG_RESULTS``), per update read at ``update_done``: the sample taps
(``engine_current/position/velocity``, ``sample_flags``), ``current_command``, ``contact``,
``collision``, ``reaction``, ``reaction_level``, ``drive_enable``, ``residual`` (the engine's
codes); the status of every request (``req_status``); ``frames`` (ADC frames completed),
``sim_cycles`` and ``wall_s``.
"""

from __future__ import annotations

import os
import time

import numpy as np

import cocotb
from cocotb.simtime import get_sim_time
from cocotb.triggers import FallingEdge, ReadOnly, RisingEdge, with_timeout

from cocotb_common import start_clock
from cocotb_devices import ad7476, encoders


#: Clocks a request may take before its ``ack`` (a segment write waits for a running update).
ACK_TIMEOUT_CYCLES = 5000


async def bus_write(dut, address: int, word: int) -> int:
    """One register-bus write, starting and ending between clock edges; returns the status.

    ``ack`` is high in the clock after its edge; the bus goes back to idle at the next edge, so
    this returns after that edge: a strobe in the ``ack`` clock would be a strobe while the
    request is outstanding, which ``hdl.regbus`` ignores (the next write would never be
    acknowledged)."""
    dut.host__address.value = address
    dut.host__write_data.value = word & 0xFFFF_FFFF
    dut.host__write.value = 1
    await RisingEdge(dut.clk)
    dut.host__write.value = 0
    for _ in range(ACK_TIMEOUT_CYCLES):
        await RisingEdge(dut.clk)
        await ReadOnly()
        if int(dut.host__ack.value):
            status = int(dut.host__status.value)
            break
    else:
        raise AssertionError(f"no ack {ACK_TIMEOUT_CYCLES} clocks after the write of {word} to address {address:#06x}")
    await RisingEdge(dut.clk)                  # the ack clock ends: the bus is idle again
    await FallingEdge(dut.clk)
    return status


@cocotb.test()
async def top_stream(dut):
    """Run the top on the recorded sensor stream with the host's requests; record every update."""
    with np.load(os.environ["JG_STIMULUS"]) as data:
        stimulus = {key: data[key] for key in data.files}
    n = int(stimulus["n"])
    updates = int(stimulus["updates"])
    period_ps = int(round(1e12 / int(stimulus["clock_hz"])))
    for name in ("rst", "fault", "host__write", "host__read", "host__address", "host__write_data"):
        getattr(dut, name).value = 0
    pins = [getattr(dut, f"encoder__{j}__{line}") for j in range(n) for line in ("a", "b", "z")]
    for pin, level in zip(pins, stimulus["initial_levels"].tolist()):
        pin.value = level
    stats = {"frames": 0}
    cocotb.start_soon(ad7476(dut, stimulus, period_ps, stats))
    cocotb.start_soon(encoders(pins, stimulus, period_ps))
    start_clock(dut, period_ps)
    requests: dict = {}
    for after, address, word in zip(stimulus["req_after"].tolist(), stimulus["req_address"].tolist(),
                                    stimulus["req_word"].tolist()):
        requests.setdefault(after, []).append((address, word))

    ports = {kind: [getattr(dut, f"{kind}__{j}") for j in range(n)]
             for kind in ("engine_current", "engine_position", "engine_velocity", "sample_flags", "current_command",
                          "residual")}
    per_joint = {kind: np.zeros((updates, n), dtype=np.int64) for kind in ports}
    scalars = ("contact", "collision", "reaction", "reaction_level", "drive_enable")
    flags = np.zeros((updates, len(scalars)), dtype=np.int64)
    statuses = []
    completed = 0
    start_wall = time.perf_counter()
    try:
        await FallingEdge(dut.clk)
        for address, word in requests.get(-1, ()):
            statuses.append(await bus_write(dut, address, word))
        update_ps = int(stimulus["period_cycles"]) * period_ps
        for k in range(updates):
            # an update every period: a missing one fails the run instead of hanging it
            await with_timeout(RisingEdge(dut.update_done), 3 * update_ps, "ps")
            await ReadOnly()
            for kind, handles in ports.items():
                for j in range(n):
                    value = handles[j].value
                    per_joint[kind][k, j] = value.to_unsigned() if kind == "sample_flags" else value.to_signed()
            flags[k] = [int(getattr(dut, name).value) for name in scalars]
            completed += 1
            if k in requests:
                await FallingEdge(dut.clk)
                for address, word in requests[k]:
                    statuses.append(await bus_write(dut, address, word))
    finally:
        done = completed
        np.savez(os.environ["JG_RESULTS"], **{kind: values[:done] for kind, values in per_joint.items()},
                 **{name: flags[:done, i] for i, name in enumerate(scalars)},
                 req_status=np.array(statuses, dtype=np.int64), frames=np.int64(stats["frames"]),
                 sim_cycles=np.int64(get_sim_time("ps") // period_ps),
                 wall_s=np.float64(time.perf_counter() - start_wall))
