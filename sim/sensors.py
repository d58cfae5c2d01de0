"""What the FPGA sees: Hall-effect current sensors, their ADC, encoders and a velocity estimate.

Owns the measurement models between the plant's physical state and the integers the FPGA front
end reads (design.md §6), vectorized over joints (numpy arrays of shape ``(n,)``) and
deterministic for a given seed (``numpy.random.Generator``):

* :class:`HallCurrentSensor` — motor current (A) to analog voltage (V): sensitivity, zero-current
  offset, first-order bandwidth, band-limited noise; stateful per joint.
* :class:`Adc` — voltage (V) to an unsigned ``bits``-bit code (AD7476: straight binary,
  ``code = floor(V / V_ref · 2^bits)`` clamped to ``0 … 2^bits − 1``).
* :class:`CurrentDecoder` — code back to current (A), nominal or calibrated per joint.
* :class:`EncoderQuantizer` — joint angle (rad) to integer counts of the motor-shaft encoder
  after 4x decoding, and back.
* :class:`VelocityEstimator` — joint velocity (rad/s) from encoder counts only.
* :class:`JointSensors` — the chain of all of them for one robot, for the plant.

It must not simulate the plant (``sim.plant``), the observer (``sim.observer``) or the FPGA's
bit-level front end (SPI frames, quadrature A/B decoding live in ``hdl``).
"""

from __future__ import annotations

import math

import numpy as np

from jointguard.board import FPGA_CLOCK_HZ, VELOCITY_TIMEOUT_S

from .kernels import jit

__all__ = ["HallCurrentSensor", "Adc", "CurrentDecoder", "EncoderQuantizer", "VelocityEstimator", "EdgeTimedVelocity",
           "JointSensors", "make_rng"]

# Encoder counts are floor(x) of x = q·counts/(2π); a position rebuilt from counts c gives back
# x = c·(1 ± 2 ulp), which floor() could turn into c − 1.  A nudge of 1e-9 counts (≈ 1.5e-14 rad
# on paper-2r) makes the round trip counts → rad → counts exact; it is far below one count.
_COUNT_NUDGE = 1e-9
#: Steps of Hall noise drawn from the generator at a time (HallCurrentSensor._draw).
_NORMALS_AHEAD = 128


def make_rng(seed) -> np.random.Generator:
    """A numpy Generator from an int seed, an existing Generator (shared) or None (fresh entropy)."""
    if isinstance(seed, np.random.Generator):
        return seed
    return np.random.default_rng(seed)


def _per_joint(value, n: int | None, what: str, *, positive=False, non_negative=False) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.ndim != 1:
        raise ValueError(f"{what}: shape {arr.shape}; expected one value per joint")
    if n is not None:
        if arr.shape[0] == 1 and n > 1:
            arr = np.repeat(arr, n)
        if arr.shape[0] != n:
            raise ValueError(f"{what}: {arr.shape[0]} values; expected {n} (one per joint)")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} = {arr.tolist()}; expected finite numbers")
    if positive and np.any(arr <= 0):
        raise ValueError(f"{what} = {arr.tolist()}; expected > 0")
    if non_negative and np.any(arr < 0):
        raise ValueError(f"{what} = {arr.tolist()}; expected >= 0")
    return arr.copy()


def _vector(value, n: int, what: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (n,):
        raise ValueError(f"{what}: shape {arr.shape}; expected ({n},)")
    if not _all_finite(arr):
        raise ValueError(f"{what} = {arr.tolist()}; expected finite numbers")
    return arr


def _period(dt_s, what: str = "time step") -> float:
    dt = float(dt_s)
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"{what} {dt_s!r} s; expected a finite value > 0")
    return dt


def _integer_vector(value, n: int, what: str) -> np.ndarray:
    arr = np.asarray(value)
    if arr.shape != (n,):
        raise ValueError(f"{what}: shape {arr.shape}; expected ({n},)")
    if arr.dtype.kind in "iu":
        return arr.astype(np.int64)
    if arr.dtype.kind == "f" and np.isfinite(arr).all() and (arr == np.round(arr)).all():
        return arr.astype(np.int64)
    raise ValueError(f"{what} = {arr.tolist()}; expected integers")


# ----------------------------------------------------------------------------- current

class HallCurrentSensor:
    """Hall-effect current sensors with analog output (Allegro ACS712/ACS724 class), one per joint.

    Output ``V = zero_current_v + zero_offset_v + sensitivity_v_a · sensitivity_scale · i_f + n``,
    where ``i_f`` is the motor current through a first-order low-pass of ``bandwidth_hz`` (the
    sensor's −3 dB bandwidth, 80 kHz for the ACS712) and ``n`` is output noise of
    ``noise_v_rms``, itself band-limited to the same bandwidth (an Ornstein–Uhlenbeck process with
    correlation time ``1 / (2π · bandwidth_hz)``).  Both are advanced exactly for any time step
    with the input current held constant over the step (zero-order hold), so the statistics do
    not depend on how finely the plant steps: samples taken much more than 2 µs apart
    (80 kHz) are independent with standard deviation ``noise_v_rms``.

    Parameters
    ----------
    sensitivity_v_a, zero_current_v, noise_v_rms, bandwidth_hz : array_like, one per joint
        Datasheet values (V/A, V, V rms, Hz); ``CurrentSensor`` in ``jointguard.sim.robot``.
    seed : int, numpy.random.Generator or None
        Noise source; equal seeds give equal noise.
    zero_offset_v : array_like, optional
        Deviation of this unit's zero-current output from the datasheet value (V): a "true"
        sensor that differs from the nominal one, or a sensor-offset fault.
    sensitivity_scale : array_like, optional
        Actual / datasheet sensitivity (gain error of this unit).

    Attributes
    ----------
    n : number of joints.
    filtered_current_a : (n,) present state of the bandwidth filter (A).
    voltage_v : (n,) present output voltage (V).
    """

    def __init__(self, sensitivity_v_a, zero_current_v, noise_v_rms, bandwidth_hz, seed=None, *,
                 zero_offset_v=0.0, sensitivity_scale=1.0):
        self.sensitivity_v_a = _per_joint(sensitivity_v_a, None, "Hall sensitivity_v_a", positive=True)
        n = self.n = self.sensitivity_v_a.shape[0]
        self.zero_current_v = _per_joint(zero_current_v, n, "Hall zero_current_v")
        self.noise_v_rms = _per_joint(noise_v_rms, n, "Hall noise_v_rms", non_negative=True)
        self.bandwidth_hz = _per_joint(bandwidth_hz, n, "Hall bandwidth_hz", positive=True)
        self.zero_offset_v = _per_joint(zero_offset_v, n, "Hall zero_offset_v")
        self.sensitivity_scale = _per_joint(sensitivity_scale, n, "Hall sensitivity_scale", positive=True)
        # read-only: JointSensors.read keeps their product (build a new sensor to change them)
        self.sensitivity_v_a.setflags(write=False)
        self.sensitivity_scale.setflags(write=False)
        self._time_constant_s = 1.0 / (2.0 * math.pi * self.bandwidth_hz)
        self._step_terms: dict = {}
        self._rng = make_rng(seed)
        # The noise's standard normals are drawn ahead, _NORMALS_AHEAD steps at a time (one
        # draw of the generator per block: the same numbers in the same order as one draw per
        # step), unless the generator is shared (``seed`` a Generator): then one step at a time.
        self._normals_ahead = 1 if isinstance(seed, np.random.Generator) else _NORMALS_AHEAD
        self._normals, self._drawn = np.empty((0, n)), 0
        # the state in one (2, n) array: filtered current (A), noise (V); advanced in place (the
        # same array until _move_state)
        self._state = np.zeros((2, n))
        self._noise_v = self._state[1]
        self.reset()

    @classmethod
    def from_robot(cls, robot, seed=None, *, zero_offset_v=0.0, sensitivity_scale=1.0) -> "HallCurrentSensor":
        """The sensors of ``robot`` (``joint.current_sensor``), optionally with unit deviations."""
        sensors = [j.current_sensor for j in robot.joints]
        return cls([s.sensitivity_v_a for s in sensors], [s.zero_current_v for s in sensors],
                   [s.noise_v_rms for s in sensors], [s.bandwidth_hz for s in sensors], seed,
                   zero_offset_v=zero_offset_v, sensitivity_scale=sensitivity_scale)

    def reset(self, current_a=None) -> None:
        """Settle the filter at ``current_a`` (A, default 0) and draw a fresh noise state."""
        current = np.zeros(self.n) if current_a is None else _vector(current_a, self.n, "motor current (A)")
        self._state[0] = current
        np.multiply(self.noise_v_rms, self._draw(), out=self._noise_v)

    def _move_state(self, state: np.ndarray) -> None:
        """Keep the state in ``state`` (shape (2, n): filtered current, noise; e.g. a view of a
        closed loop's buffer) from now on, its values copied."""
        state[...] = self._state
        self._state, self._noise_v = state, state[1]

    @property
    def filtered_current_a(self) -> np.ndarray:
        """The bandwidth filter's state (A, shape (n,)), a copy."""
        return self._state[0].copy()

    @filtered_current_a.setter
    def filtered_current_a(self, value) -> None:
        self._state[0] = value

    def _next_normals(self) -> np.ndarray:
        """The next step's standard normals, shape (n,): row :attr:`_drawn` of :attr:`_normals`
        (drawn now if the block is used up), not yet taken (:meth:`_draw` takes it)."""
        if self._drawn == len(self._normals):
            self._normals, self._drawn = self._rng.standard_normal((self._normals_ahead, self.n)), 0
        return self._normals[self._drawn]

    def _draw(self) -> np.ndarray:
        """The next step's standard normals, shape (n,), taken."""
        normals = self._next_normals()
        self._drawn += 1
        return normals

    @property
    def voltage_v(self) -> np.ndarray:
        return (self.zero_current_v + self.zero_offset_v
                + self.sensitivity_v_a * self.sensitivity_scale * self._state[0] + self._noise_v)

    def advance(self, current_a, dt_s: float) -> None:
        """Advance filter and noise by ``dt_s`` (s) with ``current_a`` (A) held over the step."""
        current = _vector(current_a, self.n, "motor current (A)")
        decay, noise_scale = self._step(dt_s)
        state = self._state
        _hall_step(current, state[0], state[1], decay, noise_scale, self._draw(), state[0], state[1])

    def _step(self, dt_s) -> tuple[np.ndarray, np.ndarray]:
        """(decay, noise scale) of a step of ``dt_s`` (s), checked; the same step repeats every
        sample, so each is computed once."""
        step = self._step_terms.get(dt_s) if type(dt_s) is float else None     # only checked steps are kept
        if step is None:
            dt = _period(dt_s)
            step = self._step_terms.get(dt)
            if step is None:
                decay = np.exp(-dt / self._time_constant_s)
                step = self._step_terms[dt] = (decay, self.noise_v_rms * np.sqrt(1.0 - decay * decay))
        return step

    def sample(self, current_a, dt_s: float) -> np.ndarray:
        """:meth:`advance`, then the output voltage (V), shape (n,)."""
        self.advance(current_a, dt_s)
        return self.voltage_v


class Adc:
    """Unipolar successive-approximation ADCs (AD7476 class), one per joint.

    ``code = floor(V / reference_v · 2^bits)`` clamped to ``0 … 2^bits − 1`` (straight binary;
    the AD7476's first transition is at 1 LSB and its reference is V_DD, 5 V in our robot files).

    Parameters
    ----------
    reference_v : array_like, one per joint (V).
    bits : int or array_like of int, one per joint (8 … 16).
    """

    def __init__(self, reference_v, bits):
        self.reference_v = _per_joint(reference_v, None, "ADC reference_v", positive=True)
        self.n = self.reference_v.shape[0]
        bits_arr = np.atleast_1d(np.asarray(bits))
        if bits_arr.shape[0] == 1 and self.n > 1:
            bits_arr = np.repeat(bits_arr, self.n)
        if bits_arr.shape != (self.n,) or bits_arr.dtype.kind not in "iuf" or np.any(bits_arr != np.round(bits_arr)):
            raise ValueError(f"ADC bits = {np.asarray(bits).tolist()}; expected one integer per joint")
        if np.any((bits_arr < 8) | (bits_arr > 16)):
            raise ValueError(f"ADC bits = {bits_arr.tolist()}; expected 8 … 16")
        self.bits = bits_arr.astype(np.int64)
        self.full_scale_codes = (np.int64(1) << self.bits).astype(np.int64)   # 2^bits
        self.max_code = self.full_scale_codes - 1
        self.lsb_v = self.reference_v / self.full_scale_codes

    @classmethod
    def from_robot(cls, robot) -> "Adc":
        sensors = [j.current_sensor for j in robot.joints]
        return cls([s.adc_reference_v for s in sensors], [int(s.adc_bits) for s in sensors])

    def codes(self, voltage_v) -> np.ndarray:
        """ADC codes (int64, shape (n,)) for input voltages (V); out-of-range inputs clamp."""
        volts = _vector(voltage_v, self.n, "ADC input voltage (V)")
        raw = np.floor(volts / self.lsb_v)
        return np.minimum(np.maximum(raw, 0), self.max_code).astype(np.int64)


class CurrentDecoder:
    """ADC code to motor current (A): ``i = gain · amps_per_code · (code − zero_code) − offset_a``.

    The nominal decoder puts the zero at the centre of the bin that holds the datasheet's
    zero-current voltage, ``zero_code = zero_current_v / lsb − 0.5`` (2047.5 for 2.5 V on a 5 V,
    12-bit ADC), which makes the reconstruction unbiased: floor() loses half an LSB on average.
    Calibration replaces ``zero_code`` (from codes recorded at zero current) and ``gain`` (from
    codes at a known current), per joint.

    Parameters
    ----------
    amps_per_code : array_like (A/LSB)
        ``reference_v / 2^bits / sensitivity_v_a`` (``CurrentSensor.amps_per_code``).
    zero_code : array_like
        Code (fractional) that decodes to 0 A.
    max_code : array_like of int
        Largest valid code (``2^bits − 1``): codes outside ``0 … max_code`` are rejected.
    gain : array_like, optional
        Calibrated gain correction (dimensionless).
    offset_a : array_like, optional
        Current subtracted after scaling (A).
    """

    def __init__(self, amps_per_code, zero_code, max_code, gain=1.0, offset_a=0.0):
        self.amps_per_code = _per_joint(amps_per_code, None, "amps_per_code", positive=True)
        n = self.n = self.amps_per_code.shape[0]
        self.zero_code = _per_joint(zero_code, n, "zero_code")
        self.max_code = _per_joint(max_code, n, "max_code", positive=True).astype(np.int64)
        self.gain = _per_joint(gain, n, "gain", positive=True)
        self.offset_a = _per_joint(offset_a, n, "offset_a")
        # read-only: current() keeps their product (calibrated() makes a new decoder)
        self.amps_per_code.setflags(write=False)
        self.gain.setflags(write=False)

    @classmethod
    def from_robot(cls, robot) -> "CurrentDecoder":
        """The nominal decoder from the datasheet values in ``robot`` (no calibration)."""
        sensors = [j.current_sensor for j in robot.joints]
        full = np.array([1 << int(s.adc_bits) for s in sensors], dtype=float)
        ref = np.array([s.adc_reference_v for s in sensors])
        zero = np.array([s.zero_current_v for s in sensors]) / (ref / full) - 0.5
        return cls([s.amps_per_code for s in sensors], zero, full - 1)

    def check_codes(self, codes) -> np.ndarray:
        """Codes as int64 (n,), or ValueError naming the bad value and the allowed range."""
        arr = _integer_vector(codes, self.n, "current ADC codes")
        bad = (arr < 0) | (arr > self.max_code)
        if bad.any():
            raise ValueError(f"current ADC codes {arr.tolist()}: joint(s) {np.flatnonzero(bad).tolist()} "
                             f"outside 0 … {self.max_code.tolist()}")
        return arr

    def current(self, codes) -> np.ndarray:
        """Motor currents (A, shape (n,)) for ADC codes."""
        if isinstance(codes, np.ndarray) and codes.dtype == np.int64 and codes.shape == (self.n,):
            out = np.empty(self.n)
            if _decode_codes(codes, self.max_code, self.amps_per_code_gained(), self.zero_code, self.offset_a, out):
                return out
        arr = self.check_codes(codes)          # other types, or a bad code: the checked path (and its error)
        return self.gain * self.amps_per_code * (arr - self.zero_code) - self.offset_a

    def amps_per_code_gained(self) -> np.ndarray:
        """``gain · amps_per_code`` (A/LSB, shape (n,)), kept while both stay the same arrays."""
        scale = self.__dict__.get("_scale")
        if scale is None or scale[0] is not self.gain or scale[1] is not self.amps_per_code:
            scale = self._scale = (self.gain, self.amps_per_code, self.gain * self.amps_per_code)
        return scale[2]

    def calibrated(self, zero_current_codes, reference_codes=None, reference_current_a=None) -> "CurrentDecoder":
        """A decoder calibrated from recorded codes.

        Parameters
        ----------
        zero_current_codes : array_like, shape (m, n)
            Codes recorded with no motor current (drives disabled); their mean is the new
            ``zero_code``.  Sensor noise of a few LSB dithers the quantizer, so the mean resolves
            the zero to a fraction of an LSB.
        reference_codes : array_like, shape (m, n), optional
            Codes recorded at a known current ``reference_current_a`` (A, one per joint, non-zero):
            sets ``gain`` so that they decode to it.
        """
        zero_samples = np.asarray(zero_current_codes, dtype=float)
        if zero_samples.ndim != 2 or zero_samples.shape[1] != self.n or zero_samples.shape[0] < 1:
            raise ValueError(f"zero-current codes: shape {zero_samples.shape}; expected (m, {self.n})")
        zero = zero_samples.mean(axis=0)
        gain = self.gain
        if reference_codes is not None:
            ref_samples = np.asarray(reference_codes, dtype=float)
            if ref_samples.ndim != 2 or ref_samples.shape[1] != self.n:
                raise ValueError(f"reference codes: shape {ref_samples.shape}; expected (m, {self.n})")
            current = _vector(reference_current_a, self.n, "reference current (A)")
            if np.any(current == 0):
                raise ValueError(f"reference current {current.tolist()} A; expected non-zero on every joint")
            span = self.amps_per_code * (ref_samples.mean(axis=0) - zero)
            if np.any(span * current <= 0):
                raise ValueError("reference codes do not move away from the zero codes in the direction "
                                 f"of the reference current {current.tolist()} A")
            gain = current / span
        return CurrentDecoder(self.amps_per_code, zero, self.max_code, gain, self.offset_a)


# ----------------------------------------------------------------------------- position

class EncoderQuantizer:
    """Incremental encoders on the motor shafts, decoded 4x, as joint counts.

    ``counts = floor(q · counts_per_rev / (2π))`` and back ``q = counts · 2π / counts_per_rev``,
    with ``counts_per_rev = 4 · lines_per_rev · gear_ratio`` (``Joint.counts_per_joint_rev``:
    409 600 on paper-2r, 0.0153 mrad per count).  The rebuilt angle is below the true one by
    0 … 1 count.  Counts are relative to the angle q = 0 (the index pulse / homing position).

    Parameters
    ----------
    counts_per_rev : array_like of int, one per joint
    """

    def __init__(self, counts_per_rev):
        counts = np.atleast_1d(np.asarray(counts_per_rev))
        if counts.ndim != 1 or np.any(counts != np.round(counts)) or np.any(counts < 1):
            raise ValueError(f"counts_per_rev = {counts.tolist()}; expected positive integers, one per joint")
        self.counts_per_rev = counts.astype(np.int64)
        self.n = counts.shape[0]
        self.rad_per_count = 2.0 * math.pi / self.counts_per_rev
        self._counts_per_rad = self.counts_per_rev / (2.0 * math.pi)

    @classmethod
    def from_robot(cls, robot) -> "EncoderQuantizer":
        return cls([j.counts_per_joint_rev for j in robot.joints])

    def counts(self, q_rad) -> np.ndarray:
        """Integer counts (int64, shape (n,)) for joint angles (rad)."""
        q = _vector(q_rad, self.n, "joint angle (rad)")
        return np.floor(q * self._counts_per_rad + _COUNT_NUDGE).astype(np.int64)

    def position(self, counts) -> np.ndarray:
        """Joint angles (rad, shape (n,)) for integer counts."""
        if type(counts) is np.ndarray and counts.dtype == np.int64 and counts.shape == (self.n,):
            return counts * self.rad_per_count
        return _integer_vector(counts, self.n, "encoder counts") * self.rad_per_count


class VelocityEstimator:
    """Joint velocity from encoder counts only: a backward difference, optionally low-passed.

    ``v_k = (c_k − c_{k−1}) · (2π / counts_per_rev) / T``, then, if ``cutoff_hz`` is given,
    ``y_k = a·y_{k−1} + (1 − a)·v_k`` with ``a = exp(−2π · cutoff_hz · T)`` (a first-order lag,
    discretized exactly for a held input).

    Quantization: the difference moves in steps of one count per period, so the velocity
    resolution is ``2π / (counts_per_rev · T)`` (:attr:`resolution_rad_s`: 0.0153 rad/s for
    paper-2r at 1 kHz, 0.0076 rad/s for the UR5); the smallest non-zero estimate is one such step,
    and a joint slower than that reads 0 in most periods and one step in the others.  The
    difference is the average velocity over the last period, i.e. the velocity half a period ago;
    a low-pass adds ``1 / (2π · cutoff_hz)`` of lag (and therefore a momentum error during
    accelerations), which is why the observer uses the unfiltered difference by default.

    Parameters
    ----------
    counts_per_rev : array_like of int, one per joint
    sample_period_s : float
        Update period T (s).
    cutoff_hz : float, array_like or None
        Low-pass cut-off (Hz), per joint or one for all; None for the raw difference.
    """

    def __init__(self, counts_per_rev, sample_period_s: float, cutoff_hz=None):
        self._quantizer = EncoderQuantizer(counts_per_rev)
        self.n = self._quantizer.n
        self.sample_period_s = _period(sample_period_s, "velocity estimator sample period")
        self.cutoff_hz = (None if cutoff_hz is None
                          else _per_joint(cutoff_hz, self.n, "velocity cutoff_hz", positive=True))
        self._smoothing = (np.zeros(self.n) if self.cutoff_hz is None
                           else np.exp(-2.0 * math.pi * self.cutoff_hz * self.sample_period_s))
        self._scale = self._quantizer.rad_per_count / self.sample_period_s
        self._previous_counts: np.ndarray | None = None
        self.velocity_rad_s = np.zeros(self.n)

    @classmethod
    def from_robot(cls, robot, sample_period_s: float, cutoff_hz=None) -> "VelocityEstimator":
        return cls([j.counts_per_joint_rev for j in robot.joints], sample_period_s, cutoff_hz)

    @property
    def resolution_rad_s(self) -> np.ndarray:
        """One count per period (rad/s), per joint."""
        return self._scale.copy()

    def reset(self, counts, velocity_rad_s=None) -> None:
        """Start from ``counts`` with a velocity estimate (rad/s, default 0: at rest)."""
        self._previous_counts = _integer_vector(counts, self.n, "encoder counts").copy()
        self.velocity_rad_s = (np.zeros(self.n) if velocity_rad_s is None
                               else _vector(velocity_rad_s, self.n, "velocity (rad/s)").copy())

    def peek(self, counts) -> np.ndarray:
        """The estimate :meth:`update` would return for ``counts``, without changing the state."""
        return self._estimate(_integer_vector(counts, self.n, "encoder counts"))

    def _estimate(self, counts: np.ndarray) -> np.ndarray:
        if self._previous_counts is None:
            raise RuntimeError("velocity estimator used before reset(counts)")
        out = np.empty(self.n)
        _difference_velocity(counts, self._previous_counts, self._scale, self._smoothing, self.velocity_rad_s, out)
        return out

    def update(self, counts) -> np.ndarray:
        """Consume one sample of counts; return the velocity estimate (rad/s, shape (n,))."""
        return self._consume(counts).copy()

    def _consume(self, counts) -> np.ndarray:
        """:meth:`update` returning the estimate itself (:attr:`velocity_rad_s`, not a copy: a
        caller that keeps it must copy it)."""
        if type(counts) is np.ndarray and counts.dtype == np.int64 and counts.shape == (self.n,):
            counts = counts.copy()                  # our own: the caller may reuse its buffer
        else:
            counts = _integer_vector(counts, self.n, "encoder counts")      # a new int64 array
        estimate = self._estimate(counts)
        self._previous_counts = counts
        self.velocity_rad_s = estimate
        return estimate


# ----------------------------------------------------------------------------- chain

class JointSensors:
    """The sensors of one robot as the plant drives them: Hall sensors → ADC, and encoders.

    The plant calls :meth:`advance` at its own time step (so the Hall bandwidth filter and
    noise see the current as it evolves) and :meth:`read` when the FPGA samples; :meth:`sample`
    does both for a plant that steps at the observer rate.

    Parameters
    ----------
    robot : jointguard.sim.robot.Robot
    seed : int, numpy.random.Generator or None
        Sensor noise seed.
    zero_offset_v, sensitivity_scale : array_like, optional
        Deviations of the Hall sensors from the datasheet (:class:`HallCurrentSensor`).

    Attributes
    ----------
    hall : HallCurrentSensor
    adc : Adc
    encoder : EncoderQuantizer
    """

    def __init__(self, robot, seed=None, *, zero_offset_v=0.0, sensitivity_scale=1.0):
        self.hall = HallCurrentSensor.from_robot(robot, seed, zero_offset_v=zero_offset_v,
                                                 sensitivity_scale=sensitivity_scale)
        self.adc = Adc.from_robot(robot)
        self.encoder = EncoderQuantizer.from_robot(robot)
        self.n = robot.n_dof
        self._q = np.zeros(self.n)
        self._compiled_step = True

    def reset(self, current_a=None, q_rad=None) -> None:
        self.hall.reset(current_a)
        # in place: the same array until _move_state
        self._q[:] = 0.0 if q_rad is None else _vector(q_rad, self.n, "joint angle (rad)")

    def advance(self, current_a, q_rad, dt_s: float) -> None:
        """The plant moved by ``dt_s`` (s) with motor currents ``current_a`` (A) to ``q_rad`` (rad)."""
        hall = self.hall
        if type(current_a) is np.ndarray and type(q_rad) is np.ndarray and self._compiled_step:
            # one compiled pass (HallCurrentSensor.advance's step and the angle's copy); a value
            # that is not one finite number per joint takes the checked path below for its error,
            # before the noise is drawn (a refused step leaves the sensors as they were)
            n = self.n
            try:
                usable = _joint_vectors_finite(current_a, q_rad, n)
            except Exception:                 # a type the kernel does not take (e.g. 2-D): the checked path
                usable = self._compiled_step = False
            if usable:
                decay, noise_scale = hall._step(dt_s)
                state = hall._state
                _sensors_step(current_a, q_rad, state[0], state[1], decay, noise_scale, hall._draw(), state[0], state[1],
                              self._q)
                return
        q = _vector(q_rad, self.n, "joint angle (rad)")
        hall.advance(current_a, dt_s)
        self._q[:] = q

    def _move_state(self, state: np.ndarray) -> None:
        """Keep the state in ``state`` (shape (3, n): the Hall state's two rows, the joint angles;
        e.g. a view of a closed loop's buffer) from now on, its values copied."""
        self.hall._move_state(state[:2])
        state[2] = self._q
        self._q = state[2]
        self.__dict__.pop("_read_key", None)

    def _read_arguments(self) -> tuple | None:
        """:func:`_read_codes_and_counts`' inputs but the outputs (the Hall state as one array), or
        None if the Hall offset is not one value per joint (then only the checked path reads).
        Kept while the arrays they come from stay the same objects (the sensitivities are
        read-only: their product is kept)."""
        hall, adc = self.hall, self.adc
        key = self.__dict__.get("_read_key")
        if (key is not None and key[0] is hall.zero_offset_v and key[1] is hall.zero_current_v
                and key[2] is hall.sensitivity_v_a and key[3] is hall.sensitivity_scale and key[4] is adc.lsb_v
                and key[5] is adc.max_code):
            return key[6]
        offset = np.asarray(hall.zero_offset_v, dtype=float)
        if offset.shape != (self.n,):
            return None
        arguments = (hall.zero_current_v, offset, hall.sensitivity_v_a * hall.sensitivity_scale, hall._state,
                     adc.lsb_v, adc.max_code, self._q, self.encoder._counts_per_rad)
        if offset is hall.zero_offset_v:          # an array of its own (not a conversion): kept
            self._read_key = (offset, hall.zero_current_v, hall.sensitivity_v_a, hall.sensitivity_scale, adc.lsb_v,
                              adc.max_code, arguments)
        return arguments

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """(current ADC codes, encoder counts), both int64 (n,), as the FPGA samples them now."""
        codes, counts = np.empty(self.n, dtype=np.int64), np.empty(self.n, dtype=np.int64)
        arguments = self._read_arguments()
        if arguments is not None:
            zero, offset, gain, state, lsb, max_code, q, counts_per_rad = arguments
            if _read_codes_and_counts(zero, offset, gain, state[0], state[1], lsb, max_code, q, counts_per_rad, codes,
                                      counts):
                return codes, counts
        return self.adc.codes(self.hall.voltage_v), self.encoder.counts(self._q)   # non-finite: the checked path

    def sample(self, current_a, q_rad, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`advance` then :meth:`read`."""
        self.advance(current_a, q_rad, dt_s)
        return self.read()


class EdgeTimedVelocity:
    """Velocity from encoder edge timestamps (M/T method), as the FPGA front end measures it.

    The front end timestamps every count edge with its clock (``clock_hz``).  At each sample
    the estimate is the counts between the last edge before this sample and the last edge
    before the previous one, divided by the time between those two edges:

        v_k = (c_edge,k − c_edge,k−1) · (2π / counts_per_rev) / (t_edge,k − t_edge,k−1)

    i.e. the exact mean velocity between two edges (no count quantization, only the clock's
    1/clock_hz on each timestamp).  With no edge since the previous sample the joint is slower
    than one count per (t − t_edge): the estimate keeps its sign and is capped at that bound,
    and returns to 0 once the bound drops below one count per ``rest_after_s``.

    The plant calls :meth:`track` at every plant step (the edge times are interpolated
    linearly within the step) and :meth:`sample` at every observer sample.

    Parameters
    ----------
    counts_per_rev : array_like of int, one per joint
    clock_hz : timestamp clock (Hz), default 50 MHz (the FPGA's).
    rest_after_s : time without edges after which the joint reads 0 (s).
    """

    def __init__(self, counts_per_rev, clock_hz: float = FPGA_CLOCK_HZ, rest_after_s: float = VELOCITY_TIMEOUT_S):
        self._quantizer = EncoderQuantizer(counts_per_rev)
        self.n = self._quantizer.n
        self.clock_hz = float(clock_hz)
        self.rest_after_s = float(rest_after_s)
        self._rad = self._quantizer.rad_per_count.tolist()
        self._cpr = self._quantizer._counts_per_rad.tolist()
        self.reset(np.zeros(self.n), 0.0)

    @classmethod
    def from_robot(cls, robot, clock_hz: float = FPGA_CLOCK_HZ) -> "EdgeTimedVelocity":
        return cls([j.counts_per_joint_rev for j in robot.joints], clock_hz)

    def reset(self, q_rad, t_s: float) -> None:
        """At rest at ``q_rad`` (rad), time ``t_s`` (s)."""
        q = _vector(q_rad, self.n, "joint angle (rad)").tolist()
        x = [qj * c for qj, c in zip(q, self._cpr)]
        if "_edges" not in self.__dict__:
            # the float state in one array, a row per :data:`_EDGE_ROWS` entry (the kernels take it
            # as one argument); it and the counts are reset in place, the same arrays until
            # _move_state
            self._bind_rows(np.zeros((len(_EDGE_ROWS), self.n)))
            self._count = np.zeros(self.n, dtype=np.int64)
        self._edges[:] = 0.0
        self._count[:] = [math.floor(v + _COUNT_NUDGE) for v in x]
        self._x[:] = x                                              # position in counts (float)
        self._t[0] = float(t_s)
        self._edge_count[:] = self._count                           # position of the last edge, counts
        self._edge_t[:] = float(t_s)
        self._sample_count[:] = self._edge_count                    # edge position and time at the last sample
        self._sample_t[:] = float(t_s)
        self._cpr_array[:] = self._cpr
        self._rad_array[:] = self._rad

    def _bind_rows(self, edges: np.ndarray) -> None:
        """Use ``edges`` as the float state: the attributes of :data:`_EDGE_ROWS` are its rows
        (``_estimate``: the last sample's estimate; ``_t``: [0] of its row)."""
        self._edges = edges
        for name, row in _EDGE_ROWS.items():
            setattr(self, name, edges[row])
        self._t = edges[_EDGE_ROWS["_t"], :1]

    def _move_state(self, edges: np.ndarray) -> None:
        """Keep the float state in ``edges`` (shape (len(_EDGE_ROWS), n), e.g. a view of a
        closed loop's buffer) from now on, its values copied."""
        edges[...] = self._edges
        self._bind_rows(edges)

    def track(self, q_rad: list, t_s: float) -> None:
        """The plant reached ``q_rad`` (list of floats, rad) at ``t_s`` (s)."""
        self.track_steps(np.array([q_rad], dtype=float), np.array([t_s], dtype=float))

    def track_steps(self, q_steps: np.ndarray, t_steps: np.ndarray) -> None:
        """:meth:`track` for each row of ``q_steps`` (steps, n) (rad) at times ``t_steps`` (s), in one call."""
        _track_edge_rows(q_steps, t_steps, 1.0 / self.clock_hz, self._edges, self._count)

    def sample(self, t_s: float) -> np.ndarray:
        """The estimate at sample time ``t_s`` (rad/s, shape (n,))."""
        out = np.empty(self.n)
        _sample_edge_rows(float(t_s), self.rest_after_s, self._edges, out)
        return out

    @property
    def velocity_rad_s(self) -> np.ndarray:
        """The last sample's estimate (rad/s, shape (n,)), a copy."""
        return self._estimate.copy()


@jit
def _track_edges(q_steps, t_steps, counts_per_rad, tick_s, x_state, count_state, t_state, edge_t, edge_count):
    """EdgeTimedVelocity's edge tracking over plant steps (its state arrays updated in place).

    For each step and joint: the count floor(q·counts_per_rad); on a change, the last count
    boundary crossed is timed by linear interpolation within the step and quantized to the
    timestamp clock (``tick_s``).  A non-finite angle leaves that joint's state as it was (no
    count of it exists: compiled, its floor would be an undefined integer; as Python, an error
    before the sensors' own refusal of the angle).
    """
    for s in range(q_steps.shape[0]):
        t_s = t_steps[s]
        for j in range(q_steps.shape[1]):
            x = q_steps[s, j] * counts_per_rad[j]
            if not math.isfinite(x):
                continue
            count = math.floor(x + _COUNT_NUDGE)
            if count != count_state[j]:
                x0 = x_state[j]
                # the last count boundary crossed: floor(x) = count means x >= count going up,
                # x < count + 1 going down
                boundary = float(count if count > count_state[j] else count + 1)
                fraction = (boundary - x0) / (x - x0) if x != x0 else 1.0
                edge = t_state[0] + min(max(fraction, 0.0), 1.0) * (t_s - t_state[0])
                edge_t[j] = math.floor(edge / tick_s) * tick_s
                edge_count[j] = boundary
                count_state[j] = count
            x_state[j] = x
        t_state[0] = t_s


@jit
def _sample_edges(t_s, rest_after_s, rad_per_count, edge_t, edge_count, sample_t, sample_count, out):
    """EdgeTimedVelocity.sample on its state arrays: ``out`` holds the previous estimate and
    gets the new one; the last sample's edge (``sample_t``, ``sample_count``) moves on."""
    for j in range(out.shape[0]):
        if edge_t[j] > sample_t[j]:
            dt = edge_t[j] - sample_t[j]
            out[j] = (edge_count[j] - sample_count[j]) * rad_per_count[j] / dt
            sample_t[j], sample_count[j] = edge_t[j], edge_count[j]
        else:
            since = t_s - edge_t[j]
            bound = rad_per_count[j] / since if since > 0 else abs(out[j])
            if since >= rest_after_s:
                out[j] = 0.0
            elif abs(out[j]) > bound:
                out[j] = math.copysign(bound, out[j])


#: EdgeTimedVelocity's float state: attribute -> row of its ``_edges`` array (``_t``: [0] of its row).
_EDGE_ROWS = {"_x": 0, "_edge_t": 1, "_edge_count": 2, "_sample_t": 3, "_sample_count": 4, "_cpr_array": 5,
              "_rad_array": 6, "_t": 7, "_estimate": 8}
# the rows as the kernels below index them (numba takes module-level ints as constants)
_ROW_X, _ROW_EDGE_T, _ROW_EDGE_COUNT = _EDGE_ROWS["_x"], _EDGE_ROWS["_edge_t"], _EDGE_ROWS["_edge_count"]
_ROW_SAMPLE_T, _ROW_SAMPLE_COUNT = _EDGE_ROWS["_sample_t"], _EDGE_ROWS["_sample_count"]
_ROW_CPR, _ROW_RAD, _ROW_T = _EDGE_ROWS["_cpr_array"], _EDGE_ROWS["_rad_array"], _EDGE_ROWS["_t"]
_ROW_ESTIMATE = _EDGE_ROWS["_estimate"]


@jit
def _track_edge_rows(q_steps, t_steps, tick_s, edges, count_state):
    """:func:`_track_edges` on EdgeTimedVelocity's ``_edges`` rows (:data:`_EDGE_ROWS`)."""
    _track_edges(q_steps, t_steps, edges[_ROW_CPR], tick_s, edges[_ROW_X], count_state, edges[_ROW_T, :1],
                 edges[_ROW_EDGE_T], edges[_ROW_EDGE_COUNT])


@jit
def _sample_edge_rows(t_s, rest_after_s, edges, out):
    """:func:`_sample_edges` on EdgeTimedVelocity's ``_edges`` rows (:data:`_EDGE_ROWS`): the
    estimate row moves on, ``out`` gets a copy of it."""
    estimate = edges[_ROW_ESTIMATE]
    _sample_edges(t_s, rest_after_s, edges[_ROW_RAD], edges[_ROW_EDGE_T], edges[_ROW_EDGE_COUNT], edges[_ROW_SAMPLE_T],
                  edges[_ROW_SAMPLE_COUNT], estimate)
    for j in range(out.shape[0]):
        out[j] = estimate[j]


@jit
def _difference_velocity(counts, previous_counts, scale, smoothing, velocity, out):
    """VelocityEstimator's ``smoothing·v + (1 − smoothing)·(c − c_prev)·scale`` (rad/s), numpy's
    operations in their order."""
    for j in range(out.shape[0]):
        raw = (counts[j] - previous_counts[j]) * scale[j]
        out[j] = smoothing[j] * velocity[j] + (1.0 - smoothing[j]) * raw


@jit
def _all_finite(values):
    """``np.isfinite(values).all()`` for a 1-D array, without numpy's per-call overhead."""
    for x in values:
        if not math.isfinite(x):
            return False
    return True


@jit
def _hall_step(current, filtered, noise, decay, noise_scale, normals, filtered_out, noise_out):
    """HallCurrentSensor.advance's filter and noise update (numpy's operations, in their order)."""
    for j in range(current.shape[0]):
        filtered_out[j] = current[j] + (filtered[j] - current[j]) * decay[j]
        noise_out[j] = noise[j] * decay[j] + noise_scale[j] * normals[j]


@jit
def _joint_vectors_finite(current, q_rad, n):
    """True if ``current`` and ``q_rad`` are each one finite value per joint (``n``)."""
    if current.shape[0] != n or q_rad.shape[0] != n:
        return False
    for j in range(n):
        if not (math.isfinite(current[j]) and math.isfinite(q_rad[j])):
            return False
    return True


@jit
def _sensors_step(current, q_rad, filtered, noise, decay, noise_scale, normals, filtered_out, noise_out, q_out):
    """JointSensors.advance on inputs :func:`_joint_vectors_finite` accepted: the Hall step
    (:func:`_hall_step`) and the joint angles copied to ``q_out``."""
    _hall_step(current, filtered, noise, decay, noise_scale, normals, filtered_out, noise_out)
    for j in range(q_out.shape[0]):
        q_out[j] = q_rad[j]


@jit
def _decode_codes(codes, max_code, amps_per_code, zero_code, offset_a, out):
    """CurrentDecoder.current for valid codes; False (out unspecified) if a code is out of range."""
    for j in range(codes.shape[0]):
        if codes[j] < 0 or codes[j] > max_code[j]:
            return False
        out[j] = amps_per_code[j] * (codes[j] - zero_code[j]) - offset_a[j]
    return True


@jit
def _read_codes_and_counts(zero_v, offset_v, volts_per_amp, filtered_a, noise_v, lsb_v, max_code, q_rad,
                           counts_per_rad, codes, counts):
    """JointSensors.read: Hall voltage → ADC code, joint angle → encoder count, in one pass
    (the operations of HallCurrentSensor.voltage_v, Adc.codes and EncoderQuantizer.counts, in
    their order).  False if a voltage or an angle is not finite (the caller then raises)."""
    for j in range(codes.shape[0]):
        volts = zero_v[j] + offset_v[j] + volts_per_amp[j] * filtered_a[j] + noise_v[j]
        if not (math.isfinite(volts) and math.isfinite(q_rad[j])):
            return False
        codes[j] = int(min(max(math.floor(volts / lsb_v[j]), 0), max_code[j]))
        counts[j] = math.floor(q_rad[j] * counts_per_rad[j] + _COUNT_NUDGE)
    return True
