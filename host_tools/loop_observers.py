"""The fixed-point observer in the closed loop: the bit-exact model.

Owns the adapter between ``sim.closed_loop.ClosedLoop`` (which samples ADC codes, encoder
counts and the edge-timed velocity) and the compiled observer: the front end's bit-exact
conversions (``hdl.adc.adc_current`` with the nominal calibration registers; velocity in
``VELOCITY_CPS``), the bit-exact model, and the output
in the form the loop records.  It must not change the observer's arithmetic, and it does not
run the HDL (``host_tools.hdl_loop``).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np

from jointguard.hdl.adc import adc_current, sensor_calibration
from jointguard.hdl.qformat import ADC_CODE, VELOCITY_CPS

from .bitexact import BitExactObserver
from .compiler import compile_observer

__all__ = ["LoopOutput", "FixedPointLoopObserver", "front_end_codes", "FrontEndCodes"]


class LoopOutput(NamedTuple):
    """What the loop records of one update (the fields it reads of ``sim.observer.ObserverOutput``).
    (A named tuple: one per update, built in a third of a frozen dataclass's time.)"""

    external_torque_nm: np.ndarray
    position_rad: np.ndarray
    velocity_rad_s: np.ndarray
    friction_torque_nm: np.ndarray
    contact: np.ndarray
    collision: np.ndarray
    stop: bool


class FrontEndCodes:
    """:func:`front_end_codes` with the robot's constants (ADC calibration, counts per radian)
    computed once: ``FrontEndCodes(robot)(current_codes, velocity_rad_s)``."""

    def __init__(self, robot):
        self.calibration = [sensor_calibration(joint.current_sensor) for joint in robot.joints]
        self.counts_per_rad = np.asarray(robot.counts_per_rad(), dtype=float)
        self._counts_per_rad = self.counts_per_rad.tolist()
        # a pure function of the velocity: kept for the values seen last (a joint at rest reads
        # 0 every update)
        self._velocity_code = functools.lru_cache(maxsize=4096)(
            lambda v: VELOCITY_CPS.to_int(v, saturate=True, what="velocity (counts/s)"))
        # per joint, a pure function of the ADC code (at most 2^bits of them)
        shift = ADC_CODE.frac_bits
        self._current_code = [functools.lru_cache(maxsize=None)(
            lambda code, offset=offset, gain=gain: adc_current(code << shift, offset, gain))
            for offset, gain in self.calibration]

    def __call__(self, current_codes, velocity_rad_s) -> tuple[list[int], list[int]]:
        if type(current_codes) is np.ndarray and current_codes.dtype.kind == "i":
            codes = current_codes.tolist()
        else:
            codes = [int(c) for c in current_codes]
        currents = [convert(code) for convert, code in zip(self._current_code, codes)]
        # counts/s = counts/rad · rad/s, one float product per joint (numpy's float64 product, bit for bit)
        velocity = np.asarray(velocity_rad_s, dtype=float).reshape(-1).tolist()
        if len(velocity) != len(self._counts_per_rad) or len(codes) != len(self._counts_per_rad):
            raise ValueError(f"{len(codes)} current codes and {len(velocity)} velocities; expected "
                             f"{len(self._counts_per_rad)} of each (one per joint)")
        velocities = [self._velocity_code(c * v) for c, v in zip(self._counts_per_rad, velocity)]
        return currents, velocities


def front_end_codes(robot, current_codes, velocity_rad_s) -> tuple[list[int], list[int]]:
    """ADC codes → CURRENT_A codes (the front end's correction, nominal registers) and joint
    velocity (rad/s) → VELOCITY_CPS codes (counts/s), as the FPGA front end hands them over."""
    return FrontEndCodes(robot)(current_codes, velocity_rad_s)


class FixedPointLoopObserver:
    """The compiled observer of the run's robot, from the run's ``ObserverConfig``: ``update``
    runs the bit-exact model.  (``host_tools.hdl_loop.HdlLoopObserver`` runs the engine in the
    Amaranth simulator instead, for ``--observer hdl``.)"""

    def __init__(self, settings, dynamics):
        robot = self.robot = settings.robot
        self.settings = settings
        self.program = compile_observer(robot, settings.observer_config, dynamics=dynamics)
        self.model = BitExactObserver(self.program)
        #: What the FPGA controller reads of the engine after each update (residual_codes,
        #: gravity_codes, flags): the bit-exact model, or the HDL's outputs in the HDL loop.
        self.engine_state = self.model
        self._zero = np.zeros(robot.n_dof)

    def reset(self, counts) -> None:
        self.model.restart()

    def output(self, out, counts, velocity_rad_s) -> LoopOutput:
        """The loop's record of one update from the engine's outputs (``ObserverOutputs``)."""
        return LoopOutput(
            external_torque_nm=np.array(out.residual_nm), position_rad=self.robot.to_rad(counts),
            velocity_rad_s=np.asarray(velocity_rad_s, dtype=float), friction_torque_nm=self._zero,
            contact=np.array(out.contact_now), collision=np.array(out.collision_now), stop=not out.torque_enable)

    def update(self, current_codes, counts, velocity_rad_s) -> LoopOutput:
        currents, velocities = front_end_codes(self.robot, current_codes, velocity_rad_s)
        out = self.model.update(currents, [int(c) for c in counts], velocities)
        return self.output(out, counts, velocity_rad_s)
