"""Sensor faults that act on what the FPGA reads: current-sensor gain drift, ADC stuck or
saturated, encoder count loss.

Owns the fault models that live between the sensors and the FPGA (the plant's own faults — a
drive's torque loss, a Hall offset — are ``sim.contact.TorqueLoss`` and ``SensorOffset``).  Each
has ``joint`` (0-based), ``onset_s`` (s) and ``corrupt(t_s, codes, counts) -> (codes, counts)``,
which ``sim.closed_loop.ClosedLoop.sample`` applies to the sampled ADC codes and encoder counts;
the batch simulator (``sim.batch``) encodes the same models in its kernel (:func:`fault_row`).
They must not change the plant: a sensor fault changes what is measured, never the arm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["CurrentGainDrift", "AdcStuck", "AdcSaturated", "EncoderCountLoss", "SENSOR_FAULTS", "fault_row",
           "FAULT_CODES"]


def _check_joint(joint: int, onset_s: float, what: str) -> None:
    if int(joint) < 0:
        raise ValueError(f"{what} joint {joint}; expected >= 0 (0-based)")
    if not (math.isfinite(onset_s) and onset_s >= 0):
        raise ValueError(f"{what} onset {onset_s} s; expected a finite time >= 0")


@dataclass
class CurrentGainDrift:
    """The Hall sensor of ``joint`` reads ``1 + gain_error`` times the true current from ``onset_s``.

    Modelled on the codes: ``code' = floor(zero_code + 0.5 + (1 + gain_error)·(code − zero_code))``
    clamped to the ADC's range, with ``zero_code`` the nominal decoder's zero (its bin centre), so
    the decoded current scales by ``1 + gain_error`` around 0 A (the sensor's noise scales too).
    """

    joint: int
    gain_error: float
    onset_s: float
    zero_code: float = 2047.5
    max_code: int = 4095

    def __post_init__(self):
        _check_joint(self.joint, self.onset_s, "current gain drift")
        if not (math.isfinite(self.gain_error) and self.gain_error > -1.0):
            raise ValueError(f"current gain error {self.gain_error}; expected > -1 (a sensitivity > 0)")

    def corrupt(self, t_s, codes, counts):
        if t_s < self.onset_s:
            return codes, counts
        codes = codes.copy()
        j = self.joint
        value = math.floor(self.zero_code + 0.5 + (1.0 + self.gain_error) * (float(codes[j]) - self.zero_code))
        codes[j] = min(max(value, 0), self.max_code)
        return codes, counts


@dataclass
class AdcStuck:
    """The ADC of ``joint`` repeats the code it read at ``onset_s`` from then on (a frozen converter)."""

    joint: int
    onset_s: float
    held_code: int | None = field(default=None, repr=False)

    def __post_init__(self):
        _check_joint(self.joint, self.onset_s, "ADC stuck")

    def corrupt(self, t_s, codes, counts):
        if t_s < self.onset_s:
            return codes, counts
        codes = codes.copy()
        if self.held_code is None:
            self.held_code = int(codes[self.joint])
        codes[self.joint] = self.held_code
        return codes, counts


@dataclass
class AdcSaturated:
    """The ADC of ``joint`` reads its full-scale code (``high``) or 0 from ``onset_s`` (a shorted input)."""

    joint: int
    onset_s: float
    high: bool = True
    max_code: int = 4095

    def __post_init__(self):
        _check_joint(self.joint, self.onset_s, "ADC saturated")

    def corrupt(self, t_s, codes, counts):
        if t_s < self.onset_s:
            return codes, counts
        codes = codes.copy()
        codes[self.joint] = self.max_code if self.high else 0
        return codes, counts


@dataclass
class EncoderCountLoss:
    """The decoder of ``joint`` loses ``lost_counts`` counts at ``onset_s`` (missed edges): from then
    on its count is that many below the true one (negative: counts gained)."""

    joint: int
    lost_counts: int
    onset_s: float

    def __post_init__(self):
        _check_joint(self.joint, self.onset_s, "encoder count loss")
        if int(self.lost_counts) == 0:
            raise ValueError("encoder count loss of 0 counts; expected a non-zero count")

    def corrupt(self, t_s, codes, counts):
        if t_s < self.onset_s:
            return codes, counts
        counts = counts.copy()
        counts[self.joint] -= int(self.lost_counts)
        return codes, counts


SENSOR_FAULTS = (CurrentGainDrift, AdcStuck, AdcSaturated, EncoderCountLoss)
#: The batch kernel's fault kinds (row 0 of :func:`fault_row`).
FAULT_CODES = {CurrentGainDrift: 1, AdcStuck: 2, AdcSaturated: 3, EncoderCountLoss: 4}


def fault_row(fault) -> np.ndarray:
    """``[kind, joint, onset_s, parameter, zero_code, max_code]`` of a sensor fault, for the
    batch kernel (kind: :data:`FAULT_CODES`; parameter: gain error, high flag or lost counts)."""
    kind = FAULT_CODES[type(fault)]
    parameter = {1: getattr(fault, "gain_error", 0.0), 2: 0.0, 3: float(getattr(fault, "high", 0.0)),
                 4: float(getattr(fault, "lost_counts", 0))}[kind]
    return np.array([kind, fault.joint, fault.onset_s, parameter, getattr(fault, "zero_code", 0.0),
                     getattr(fault, "max_code", 0)], dtype=float)
