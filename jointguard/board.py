"""Facts of the target board that the gateware, the simulator and the tools all read, defined once.

Owns the FPGA's system clock, the datasheet limits of the current-sensing ADC (AD7476) and the
encoder velocity timeout of the M/T method.  Neutral ground: ``hdl/`` (which must not import
``sim/``) and ``sim/`` (which must not import ``hdl/``) both read it; it imports nothing of the
project and holds no behaviour.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["FPGA_CLOCK_HZ", "VELOCITY_TIMEOUT_S", "Ad7476Limits", "AD7476_LIMITS"]

#: The FPGA's system clock (Hz): 50 MHz on the reference LFE5U-25F board (design notes §7).
FPGA_CLOCK_HZ = 50_000_000
#: Time without an encoder count change after which a joint's M/T velocity reads 0 (s): the
#: front end's decoder (``hdl.quadrature``) and its model in the loop (``sim.sensors``).  At
#: 50 ms a 4x-decoded 500-line motor encoder behind a 100:1 gear still resolves 6e-4 rad/s at the
#: joint.
VELOCITY_TIMEOUT_S = 0.05


@dataclass(frozen=True)
class Ad7476Limits:
    """Datasheet timing limits of the AD7476 (all in seconds, except ``sclk_max_hz`` in Hz).

    Attributes
    ----------
    sclk_max_hz : maximum SCLK frequency, 20 MHz (1 MS/s with 16 SCLK + quiet time).
    sclk_min_phase : minimum SCLK low (t5) and high (t6) time as a fraction of the SCLK period.
    t1_cs_high_s : minimum CS pulse width, 10 ns.
    t2_cs_setup_s : CS falling edge to the first SCLK falling edge, 10 ns.
    t3_sdata_enable_s : CS falling edge to SDATA out of three-state (first leading zero valid),
        22 ns maximum; a controller reading the first zero at the first SCLK falling edge must
        wait at least this long.
    t4_access_s : data access time after an SCLK falling edge, 40 ns maximum.  The model drives
        each new bit (and the first zero after CS falls) one clock period after the edge, so a
        controller must not read SDATA sooner than one clock after the edge it made.
    t_quiet_s : quiet time between the end of a frame and the next CS falling edge, 50 ns.
    bits_per_frame : SCLK falling edges per conversion, 16.
    leading_zeros : zeros before the MSB, 4.
    """

    sclk_max_hz: float = 20e6
    sclk_min_phase: float = 0.4
    t1_cs_high_s: float = 10e-9
    t2_cs_setup_s: float = 10e-9
    t3_sdata_enable_s: float = 22e-9
    t4_access_s: float = 40e-9
    t_quiet_s: float = 50e-9
    bits_per_frame: int = 16
    leading_zeros: int = 4
    resolution_bits: int = 12


#: The one table of AD7476 limits (``hdl.adc``'s parameter checks and ``sim.ad7476``'s timing checker).
AD7476_LIMITS = Ad7476Limits()
