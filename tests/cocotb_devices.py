"""cocotb device models of the FPGA's sensors, for the testbenches of the whole top (``tests/cocotb_top.py``).

Owns the two device models that drive the top's sensor pins:

* :func:`ad7476` — the AD7476 ADCs on the shared CS/SCLK and the per-joint SDATA lines.  A
  falling CS samples the input (the code of the update period, from the stimulus) and starts a
  16-bit frame: four leading zeros, then the 12 bits MSB first, one bit per SCLK falling edge;
  after the 16th falling edge SDATA returns to three-state (the pull-up: 1).  Each new bit
  appears one clock after the edge that asks for it (the access time t4, as ``sim/ad7476.py``
  models it), so this model and the Amaranth-simulator one give the controller the same bits in
  the same clocks.
* :func:`encoders` — the quadrature encoders: the A/B/Z levels precomputed per clock cycle
  (``sim/encoder_model.py``), replayed as a change list; the level of cycle c is driven after
  c clock edges.

Their stimulus (written by ``tests/cocotb_support.sensor_stimulus``): clock, the ADC codes per
update period, the encoder pin changes.  Timing convention: the clock starts low, its rising
edge number e (0-based) comes at (e + 1/2) periods.  It holds no test.
"""

from __future__ import annotations

from cocotb.simtime import get_sim_time
from cocotb.triggers import FallingEdge, RisingEdge, Timer

_FRAME_BITS = 16
_CODE_MASK = 0xFFF


def _edge_index(period_ps: int) -> int:
    """The rising clock edge (0-based) at or just before now."""
    return int(round(get_sim_time("ps") / period_ps - 0.5))


def _code_table_index(stimulus: dict, edge: int) -> int:
    """Which update period's code a conversion started after ``edge`` takes (as
    ``host_tools.top_sim.replay_top`` maps time to the recorded Hall voltage)."""
    period = int(stimulus["period_cycles"])
    k = (edge - int(stimulus["lead_periods"]) * period) // period + 1
    return min(max(k, 0), len(stimulus["adc_codes"]) - 1)


def _bit_column(words, bit: int) -> int:
    """SDATA of every ADC (bit j = joint j) showing ``bit`` of each 16-bit frame word."""
    return sum(((w >> bit) & 1) << j for j, w in enumerate(words))


async def ad7476(dut, stimulus: dict, period_ps: int, stats: dict) -> None:
    """The ADCs (module docstring); ``stats["frames"]`` counts completed frames."""
    n = int(stimulus["n"])
    idle = (1 << n) - 1
    codes = stimulus["adc_codes"]
    dut.adc__sdata.value = idle
    while True:
        await FallingEdge(dut.adc__cs_n)
        words = [int(c) & _CODE_MASK for c in codes[_code_table_index(stimulus, _edge_index(period_ps))]]
        await RisingEdge(dut.clk)
        dut.adc__sdata.value = _bit_column(words, _FRAME_BITS - 1)     # first leading zero
        for fall in range(1, _FRAME_BITS + 1):
            await FallingEdge(dut.adc__sclk)
            await RisingEdge(dut.clk)
            dut.adc__sdata.value = idle if fall == _FRAME_BITS else _bit_column(words, _FRAME_BITS - 1 - fall)
        stats["frames"] += 1


async def encoders(pins, stimulus: dict, period_ps: int) -> None:
    """The encoders (module docstring): pin ``3 j + (0 A, 1 B, 2 Z)``."""
    cycles, pin_ids, levels = (stimulus[k].tolist() for k in ("event_cycle", "event_pin", "event_value"))
    now_ps = 0
    index = 0
    while index < len(cycles):
        cycle = cycles[index]
        target_ps = cycle * period_ps          # between edge cycle - 1 and edge cycle
        await Timer(target_ps - now_ps, unit="ps")
        now_ps = target_ps
        while index < len(cycles) and cycles[index] == cycle:
            pins[pin_ids[index]].value = levels[index]
            index += 1
