"""Pieces shared by the cocotb testbenches (``tests/cocotb_engine.py``, ``tests/cocotb_control.py``,
``tests/cocotb_top.py``; the sensor models are ``tests/cocotb_devices.py``).

Owns port access that does not depend on a port's declared signedness, the clock, and the
control strobes between updates (flag clears, observer register writes) read from a stimulus
file.  It holds no test.
"""

from __future__ import annotations

from cocotb.clock import Clock
from cocotb.triggers import FallingEdge, ReadOnly, RisingEdge


def port_writer(handle):
    """A setter of ``handle`` taking a two's-complement integer whatever the port's signedness."""
    width = len(handle)
    mask = (1 << width) - 1
    if handle.is_signed:
        def write(value):
            handle.value = int(value)
    else:
        def write(value):
            handle.value = int(value) & mask
    return write


def signed_value(handle) -> int:
    return handle.value.to_signed()


def control_strobes(stimulus) -> tuple[set, dict]:
    """(updates preceded by a clear, {update: [(address, code), ...]}) from the stimulus."""
    clears = set(stimulus["clear_before"].tolist())
    writes: dict = {}
    for before, address, code in zip(stimulus["write_before"].tolist(), stimulus["write_address"].tolist(),
                                     stimulus["write_code"].tolist()):
        writes.setdefault(before, []).append((address, code))
    return clears, writes


async def pulse(dut, handle) -> None:
    """Hold ``handle`` high over one rising clock edge; starts and ends between clock edges."""
    handle.value = 1
    await RisingEdge(dut.clk)
    handle.value = 0
    await FallingEdge(dut.clk)


async def offer(dut, valid, ready) -> None:
    """Hold a stream's ``valid`` high until a rising edge with ``ready`` high (the transfer;
    ``ready`` is registered logic, read between edges); starts and ends between clock edges."""
    valid.value = 1
    taken = False
    while not taken:
        taken = bool(ready.value)
        await RisingEdge(dut.clk)
        await FallingEdge(dut.clk)
    valid.value = 0


async def apply_strobes(dut, strobes, k: int) -> None:
    """Before update ``k``, between clock edges: pulse ``clear``, then the register writes, one
    per clock (the order of ``host_tools.engine_sim``).  Ends between clock edges."""
    clears, writes = strobes
    if k in clears:
        await pulse(dut, dut.clear)
    if k in writes:
        data = port_writer(dut.reg_data)
        for address, code in writes[k]:
            dut.reg_address.value = address
            data(code)
            dut.reg_write.value = 1
            await RisingEdge(dut.clk)
            dut.reg_write.value = 0
            await FallingEdge(dut.clk)


async def run_update(dut, writers, rows) -> None:
    """Set the input ports (``writers[kind][joint]``) to ``rows[kind][joint]``, pulse ``update``
    and wait for ``done``; returns in the read-only phase of that edge, outputs settled."""
    for writer, codes in zip(writers, rows):
        for j, write in enumerate(writer):
            write(codes[j])
    dut.update.value = 1
    await RisingEdge(dut.clk)
    dut.update.value = 0
    await RisingEdge(dut.done)
    await ReadOnly()


def start_clock(dut, period_ps: int) -> None:
    """The C-level (GPI) clock, starting low so that the first rising edge comes after the
    inputs are set at time 0 (an X-to-1 transition would count as an edge).  The GPI clock costs
    about 5 us of wall time per cycle here, the Python coroutine clock (cocotb's default on
    Icarus) about 30 us: the difference between a usable and an unusable long run."""
    Clock(dut.clk, int(period_ps), unit="ps", impl="gpi").start(start_high=False)
