"""The closed loop: plant → sensors → observer → controller (→ reaction) → plant.

Owns one simulated run and its summary (what ``jointguard simulate`` prints): the plant steps at
its own rate (10 kHz), the FPGA side (sampling, observer, control) at the observer's update rate
(1 kHz), and everything the FPGA side uses comes through the sensors as integers.  The observer
and the controller are objects given to the loop (:func:`simulate`'s ``make_observer`` and
``make_controller``): the float observer and the float controller by default; the fixed-point and
HDL ones are chosen by ``host_tools`` (``host_tools.runs``), which this module never imports.
The observer's settings are one ``sim.observer_config.ObserverConfig``.

Speed: after the controller, a tick is one compiled call (:data:`_TICK_SOURCE`, generated with
the plant's integrator: the row, the plant's steps, the edge tracking, the Hall step) on one
buffer that holds the plant's, the sensors' and the edge-timed velocity's states, and
:meth:`ClosedLoop.sample` one more (:func:`_sample_tick`); what they do not take (other types, a
contact evaluated in Python, sensor faults, refused values) goes the steps one by one, the
reference the compiled calls equal bit for bit (``tests/test_closed_loop.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import kernels
from .controller import JointController
from .dynamics import Dynamics
from .kernels import jit
from .observer import MomentumObserver
from .observer_config import ObserverConfig
from .plant import Plant, PlantConfig
from .robot import Robot
from .scenarios import SCENARIOS, Sheet, build_scenario
from .sensors import (_EDGE_ROWS, CurrentDecoder, EdgeTimedVelocity, JointSensors, _decode_codes, _read_codes_and_counts,
                      _sample_edge_rows, _vector)

__all__ = ["SimulationSettings", "SimulationResult", "ClosedLoop", "simulate", "run_loop", "calibrate_thresholds",
           "thresholds_from_peak", "CALIBRATION", "CALIBRATION_MARGINS", "OBSERVER_KINDS"]

#: Which observer runs in the loop: the float reference, the bit-exact model or the HDL
#: (the last two are built by ``host_tools.runs``).
OBSERVER_KINDS = ("float", "fixed", "hdl")
#: Calibration: (contact, collision) = margins × max |r| of a collision-free run.
CALIBRATION_MARGINS = (1.3, 1.6)
CALIBRATION = {"scenario": "free", "duration_s": 30.0, "seeds": (1000, 1001, 1002)}
#: Contact flags up to this long after the detection count for isolation (s).
ISOLATION_WINDOW_S = 0.05
#: The fault/collision diagnosis (``MomentumObserver.diagnose``) runs every 10 ms from this long
#: after the detection (s, enough history for its fits) until it reaches a verdict, for at most
#: DIAGNOSIS_SPAN_S.
DIAGNOSIS_DELAY_S = 0.03
DIAGNOSIS_SPAN_S = 0.3
_FLOAT64, _INT64 = np.dtype(np.float64), np.dtype(np.int64)
#: The recorded columns, in their order: name -> (width: 1 or "n" joints, dtype).  The float
#: columns are views of one (ticks, 2 + 11 n) block and the flags of one (ticks, 2 n + 1) block,
#: so that a tick is recorded by one call (:func:`_record_tick`, in this order).
COLUMNS = {"t_s": (1, float), "q_true_rad": ("n", float), "qd_true_rad_s": ("n", float),
           "q_meas_rad": ("n", float), "qd_est_rad_s": ("n", float), "q_ref_rad": ("n", float),
           "current_cmd_a": ("n", float), "current_true_a": ("n", float), "current_meas_a": ("n", float),
           "tau_ext_true_nm": ("n", float), "residual_nm": ("n", float), "friction_model_nm": ("n", float),
           "contact_force_n": (1, float), "contact_flag": ("n", bool), "collision_flag": ("n", bool),
           "stop": (1, bool)}


def _column_starts(dtype) -> dict:
    """Where each :data:`COLUMNS` column of ``dtype`` starts in a row of its block: ``(c, p)``,
    the start being c + p·n for n joints (the columns in their order; a per-joint one is n wide,
    the others their width)."""
    starts, c, p = {}, 0, 0
    for name, (width, kind) in COLUMNS.items():
        if kind is dtype:
            starts[name] = (c, p)
            if width == "n":
                p += 1
            else:
                c += width
    return starts


# :func:`_record_tick`'s places in the rows, from COLUMNS (numba reads module tuples as constants)
_ROW_AT, _FLAG_AT = _column_starts(float), _column_starts(bool)
(_T_AT, _Q_TRUE_AT, _QD_TRUE_AT, _Q_MEAS_AT, _QD_EST_AT, _Q_REF_AT, _COMMAND_AT, _CURRENT_TRUE_AT, _CURRENT_MEAS_AT,
 _TAU_EXT_AT, _RESIDUAL_AT, _FRICTION_AT, _FORCE_AT) = (
    _ROW_AT[name] for name in ("t_s", "q_true_rad", "qd_true_rad_s", "q_meas_rad", "qd_est_rad_s", "q_ref_rad",
                               "current_cmd_a", "current_true_a", "current_meas_a", "tau_ext_true_nm", "residual_nm",
                               "friction_model_nm", "contact_force_n"))
_CONTACT_AT, _COLLISION_AT, _STOP_AT = (_FLAG_AT[name] for name in ("contact_flag", "collision_flag", "stop"))
assert len(_ROW_AT) + len(_FLAG_AT) == len(COLUMNS) == 16, "_record_tick records every column"


@dataclass
class SimulationSettings:
    """One run.  Build with :meth:`for_robot`, which resolves the observer configuration."""

    robot: Robot
    scenario: str
    observer_config: ObserverConfig
    observer: str = "float"
    reaction: str = "zero-g"
    duration_s: float | None = None
    seed: int = 0
    control_law: str = "pd"
    plant: PlantConfig = field(default_factory=PlantConfig)

    @classmethod
    def for_robot(cls, robot: Robot, *, scenario: str, observer_config: ObserverConfig | None = None,
                  gain_per_s: float | None = None, threshold_nm: float | None = None,
                  friction_kind: str | None = None, rest_friction: str | None = None,
                  integration: str | None = None, **kw) -> "SimulationSettings":
        """Settings of one run; the observer options (``gain_per_s``, ``threshold_nm``,
        ``friction_kind``, ``rest_friction``, ``integration``) resolve with the robot file's
        ``[observer]`` table (``ObserverConfig.for_robot``) unless ``observer_config`` is given."""
        if scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario '{scenario}'; expected one of {sorted(SCENARIOS)}")
        if kw.get("observer") is not None and kw["observer"] not in OBSERVER_KINDS:
            raise ValueError(f"observer '{kw['observer']}'; expected one of {', '.join(OBSERVER_KINDS)}")
        if observer_config is None:
            observer_config = ObserverConfig.for_robot(
                robot, gain_per_s=gain_per_s, threshold_nm=threshold_nm, friction_kind=friction_kind,
                rest_friction=rest_friction, integration=integration)
        if kw.get("duration_s") is not None and not kw["duration_s"] > 0:
            raise ValueError(f"--duration {kw['duration_s']}; expected > 0 s")
        return cls(robot=robot, scenario=scenario, observer_config=observer_config,
                   **{k: v for k, v in kw.items() if v is not None})

    @property
    def control_period_s(self) -> float:
        """The FPGA side's period (s): the observer's sample period."""
        return self.observer_config.sample_period_s

    @property
    def collision_threshold_nm(self) -> np.ndarray:
        return np.array(self.observer_config.collision_threshold_nm)


@dataclass
class SimulationResult:
    """``series``: name -> array over control ticks (see README "Time series"); ``summary``: the JSON."""

    settings: SimulationSettings
    series: dict
    summary: dict
    units: dict


class ClosedLoop:
    """One run, tick by tick: :meth:`sample` gives what the FPGA samples at the tick, the
    observer (float, bit-exact or HDL) turns it into an output, :meth:`advance` runs the
    controller and the plant up to the next tick.  :func:`simulate` drives it; an HDL
    testbench can drive it too (``jointguard.host_tools.loop_observers``).
    """

    def __init__(self, settings: SimulationSettings, record_analog: bool = False, open_ended: bool = False,
                 scenario=None):
        self.settings = settings
        #: With ``open_ended`` the run has no end of its own (:attr:`done` stays False and the
        #: columns grow): a loop driven from outside, e.g. the emulator on a CAN bus, stops it.
        self.open_ended = open_ended
        robot = self.robot = settings.robot
        dynamics = self.dynamics = Dynamics(robot)
        # ``scenario``: a prebuilt ``sim.scenarios.Scenario`` (the campaigns' drawn runs) instead
        # of the catalogue's ``settings.scenario``
        if scenario is None:
            scenario = build_scenario(settings.scenario, robot, dynamics, seed=settings.seed,
                                      duration_s=settings.duration_s)
        self.scenario = scenario
        # faults at the sensors' outputs (``sim.batch_faults``), applied to every sample
        self._sensor_faults = tuple(f for f in scenario.faults if hasattr(f, "corrupt"))
        duration = settings.duration_s or scenario.default_duration_s
        period = self.period = settings.control_period_s
        self.substeps = int(round(period / settings.plant.step_s))
        if self.substeps < 1 or abs(self.substeps * settings.plant.step_s - period) > 1e-12:
            raise ValueError(f"control period {period} s is not a multiple of the plant step {settings.plant.step_s} s")
        self.plant = Plant(robot, dynamics, scenario.q0, settings.plant, scenario.contact, scenario.faults)
        self.sensors = JointSensors(robot, seed=settings.seed)
        # Hold the start pose: the drives start with the gravity current (no start-up transient).
        start_current = dynamics.gravity(scenario.q0) / robot.torque_per_amp()
        self.plant.current_a = start_current
        self.sensors.reset(start_current, scenario.q0)
        self.decoder = CurrentDecoder.from_robot(robot)
        self.velocity = EdgeTimedVelocity.from_robot(robot)
        self.velocity.reset(scenario.q0, 0.0)
        self.controller = JointController(robot, dynamics, scenario.q0, law=settings.control_law,
                                          reaction=settings.reaction)
        self.controller_kind = "float"
        self.ticks = int(round(duration / period))
        ticks, n = self.ticks, robot.n_dof
        self._allocate_columns(ticks)
        #: With ``record_analog``: the Hall voltage (V) at each tick and the joint angles (rad)
        #: at every plant step, for replaying the run through device models.
        self.record_analog = record_analog
        self.hall_v: list = []
        self.q_steps: list = [list(scenario.q0)]
        self.k = 0
        self.diagnose_at = None
        self.diagnosis = None
        self._codes = None
        self._zeros = np.zeros(n)
        self._zeros.setflags(write=False)
        self._compiled_record = True
        # the compiled tick (:data:`_TICK_SOURCE`; run as Python, the steps one by one) and the
        # state it advances, in one buffer (numba's call costs about 0.1 µs per array)
        self._tick = _tick_kernel(self.plant).tick if kernels.JIT_ENABLED else None
        self._allocate_tick_buffer()
        self._tick_arguments = None

    def set_controller(self, controller, kind: str) -> None:
        """Control with ``controller`` (``trigger`` and ``command_a`` as
        ``sim.controller.JointController``) instead of the float controller; ``kind`` is what the
        summary's ``controller`` reports (e.g. "fpga")."""
        self.controller = controller
        self.controller_kind = kind

    @property
    def done(self) -> bool:
        return not self.open_ended and self.k >= self.ticks

    def _allocate_columns(self, ticks: int) -> None:
        """:attr:`columns` (name -> array over ticks, :data:`COLUMNS`) for ``ticks`` ticks: views
        of two zeroed blocks, one of floats and one of flags."""
        n = self.robot.n_dof
        widths = {dtype: 0 for dtype in (float, bool)}
        places = {}
        for dtype in widths:
            for name, (c, p) in _column_starts(dtype).items():
                width = COLUMNS[name][0]
                size = n if width == "n" else width
                places[name] = (c + p * n, size, width == "n", dtype)
                widths[dtype] = max(widths[dtype], c + p * n + size)
        self._blocks = {dtype: np.zeros((ticks, width), dtype=dtype) for dtype, width in widths.items()}
        self._rows, self._flags = self._blocks[float], self._blocks[bool]
        self.columns = {}
        for name in COLUMNS:                     # in COLUMNS' order
            start, size, per_joint, dtype = places[name]
            block = self._blocks[dtype]
            self.columns[name] = block[:, start:start + size] if per_joint else block[:, start]

    def _grow(self) -> None:
        """Double the columns' length (an open-ended run)."""
        recorded = self._blocks
        self._allocate_columns(2 * len(recorded[float]))
        for dtype, block in recorded.items():
            self._blocks[dtype][: len(block)] = block

    def initial_counts(self) -> np.ndarray:
        return self.sensors.read()[1]

    def sample(self):
        """(current ADC codes, encoder counts, edge-timed velocity rad/s) at this tick."""
        fixed = self._tick_arguments
        if (self._tick is not None and not self._sensor_faults and fixed is not None and fixed[1] is self.sensors
                and fixed[2] is self.velocity):
            # read and velocity sample in one compiled call on the tick's buffer (:func:`_sample_tick`)
            read = self.sensors._read_arguments()
            if read is not None:
                n = self.robot.n_dof
                codes, counts, velocity = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64), np.empty(n)
                if _sample_tick(read[0], read[1], read[2], read[4], read[5], read[7], self._tick_buffer, n,
                                self.substeps, len(_EDGE_ROWS), self.k * self.period, self.velocity.rest_after_s,
                                codes, counts, velocity):
                    self._codes = codes
                    if self.record_analog:
                        self.hall_v.append(self.sensors.hall.voltage_v.copy())
                    return codes, counts, velocity
        codes, counts = self.sensors.read()                # (a non-finite value: its error)
        for fault in self._sensor_faults:
            codes, counts = fault.corrupt(self.k * self.period, codes, counts)
        self._codes = codes
        if self.record_analog:
            self.hall_v.append(self.sensors.hall.voltage_v.copy())
        return codes, counts, self.velocity.sample(self.k * self.period)

    def advance(self, out, observer=None, *, q_ref_rad=None) -> None:
        """Record the observer's output ``out``, run the controller and the plant to the next tick.

        ``q_ref_rad``: this tick's reference position (rad, one per joint), recorded as the
        ``q_ref_rad`` column instead of the scenario's reference, which is then not sampled: for a
        controller that follows a reference of its own (the emulator's FPGA, which takes its
        segments from the CAN bus).  The controller's ``reference_now`` is then ``(q_ref_rad,
        0, 0)`` (velocity and acceleration zero, read-only arrays); a ``q_ref_rad`` that is not
        one finite value per joint is refused (ValueError) before the plant moves."""
        k, period = self.k, self.period
        t = k * period
        if k >= len(self._rows):
            self._grow()
        plant, controller = self.plant, self.controller
        residual = out.external_torque_nm
        q_meas, qd_est = out.position_rad, out.velocity_rad_s
        stop = out.stop
        if stop and self.diagnose_at is None:
            controller.trigger(t, q_meas)
            self.diagnose_at = t + DIAGNOSIS_DELAY_S
        if (self.diagnose_at is not None and observer is not None and hasattr(observer, "diagnose")
                and self.diagnose_at <= t <= self.diagnose_at + DIAGNOSIS_SPAN_S
                and (self.diagnosis is None or self.diagnosis.kind == "none") and k % 10 == 0):
            self.diagnosis = observer.diagnose(contact_points=self.robot.contact_points, window_s=0.5)
        check_reference = False
        if q_ref_rad is None:
            reference_now = self.scenario.reference.sample(t)
            q_ref = reference_now[0]
        else:
            if type(q_ref_rad) is np.ndarray and q_ref_rad.dtype is _FLOAT64 and q_ref_rad.shape == self._zeros.shape:
                q_ref, check_reference = q_ref_rad, True       # finite? the recorder checks (no copy here)
            else:
                q_ref = _vector(q_ref_rad, self.robot.n_dof, "q_ref_rad")
            reference_now = (q_ref, self._zeros, self._zeros)
        command = controller.command_a(t, q_meas, qd_est, reference_now, residual, period)
        state = plant.state_rows          # q, qd, current (rows 0-2), read before the plant moves on
        friction, contact, collision = out.friction_torque_nm, out.contact, out.collision
        codes, decoder, tau_ext = self._codes, self.decoder, plant.tau_ext_nm
        nd = np.ndarray
        tick = self._tick
        if (tick is not None and type(command) is nd and command.dtype is _FLOAT64 and command.shape == self._zeros.shape
                and type(codes) is nd and codes.dtype is _INT64):
            # the whole tick in one compiled call (:data:`_TICK_SOURCE`; a type it does not take
            # fails before it runs); what it leaves undone (a refused row, a contact step, a refused
            # sensor step) goes on as below
            sensors, velocity = self.sensors, self.velocity
            fixed = self._tick_arguments
            if fixed is None or fixed[0] is not plant or fixed[1] is not sensors or fixed[2] is not velocity:
                fixed = self._tick_arguments = self._fixed_tick_arguments()
            if fixed is None:
                mode = -1.0
            elif plant.contact is None:
                mode = 0.0
            else:
                mode = plant._contact[0] = plant._contact_mode()
            if mode >= 0.0:
                hall = sensors.hall
                if hall._drawn == len(hall._normals):
                    hall._next_normals()
                try:
                    status = tick(self._rows, self._flags, k, t, q_meas, qd_est, q_ref, command, codes, decoder.max_code,
                                  decoder.amps_per_code_gained(), decoder.zero_code, decoder.offset_a, tau_ext, residual,
                                  friction, float(plant.contact_force_n), contact, collision, bool(stop),
                                  check_reference, 1.0 / velocity.clock_hz, hall._normals, hall._drawn, *fixed[3])
                except kernels.ARGUMENT_ERRORS:     # e.g. a list or a 2-D array: the steps one by one
                    status, self._tick = -1, None
                if status >= 0:
                    steps = self.substeps
                    if status:
                        plant._no_contact_force()
                    if status < steps:          # the kernel stopped at a contact: the plant's Python steps
                        plant._advance_contact(steps, self._q_steps, self._t_steps, status, stopped=True)
                        velocity.track_steps(self._q_steps, self._t_steps)
                    if self.record_analog:
                        self.q_steps.extend(self._q_steps.tolist())
                    hall.zero_offset_v = plant.hall_voltage_offset_v()
                    if status == steps:
                        hall._drawn += 1
                    else:                       # the sensors' own step (the error of a refused one)
                        sensors.advance(state[2], state[0], period)
                    self.k = k + 1
                    return
        recorded = False
        if (self._compiled_record and type(q_meas) is nd and type(qd_est) is nd and type(q_ref) is nd
                and type(command) is nd and type(codes) is nd and codes.dtype == np.int64 and type(tau_ext) is nd
                and type(residual) is nd and type(friction) is nd and type(contact) is nd and type(collision) is nd):
            try:
                recorded = _record_tick(self._blocks[float], self._blocks[bool], k, t, state, q_meas, qd_est, q_ref,
                                        command, codes, decoder.max_code, decoder.amps_per_code_gained(),
                                        decoder.zero_code, decoder.offset_a, tau_ext, residual, friction,
                                        float(plant.contact_force_n), contact, collision, bool(stop),
                                        check_reference)
            except Exception:   # a type the kernel does not take (e.g. 2-D, object): numpy's stores from now on
                self._compiled_record = False
        if not recorded:
            if check_reference:
                q_ref = _vector(q_ref_rad, self.robot.n_dof, "q_ref_rad")     # a non-finite value: its error
            self._record_checked(k, t, state, q_meas, qd_est, q_ref, command, residual, out)
        q_steps, t_steps = plant.advance(command, self.substeps)
        self.velocity.track_steps(q_steps, t_steps)
        if self.record_analog:
            self.q_steps.extend(q_steps.tolist())
        # The Hall filter (80 kHz) and its noise are advanced exactly over the whole period:
        # with a 2 µs time constant the sampled value is the same as stepping at 10 kHz.
        sensors = self.sensors
        sensors.hall.zero_offset_v = plant.hall_voltage_offset_v()
        sensors.advance(state[2], state[0], period)
        self.k = k + 1

    def _allocate_tick_buffer(self) -> None:
        """The compiled tick's buffer (:func:`_tick_views`' layout): the plant's, the sensors'
        and the edge-timed velocity's states move into it (``_move_state``), the plant steps'
        angles and times (:attr:`_q_steps`, :attr:`_t_steps`), zero torque, the Hall step of one
        period."""
        n, steps, rows = self.robot.n_dof, self.substeps, len(_EDGE_ROWS)
        buffer = self._tick_buffer = np.zeros(_tick_buffer_size(n, steps, rows))
        views = getattr(_tick_views, "py_func", _tick_views)(buffer, n, steps, rows)    # numpy's views of it
        plant_state, sensor_state, edges, self._q_steps, self._t_steps, _, decay, noise_scale = views
        self.plant._move_state(plant_state)
        self.sensors._move_state(sensor_state)
        self.velocity._move_state(edges)
        decay[:], noise_scale[:] = self.sensors.hall._step(self.period)
        self._tick_owners = (self.plant, self.sensors, self.velocity)

    def _fixed_tick_arguments(self) -> tuple:
        """(plant, sensors, velocity, the compiled tick's arguments from ``buffer`` on) while the
        three are the ones whose states are in the buffer, else None (the steps one by one)."""
        plant, sensors, velocity = self.plant, self.sensors, self.velocity
        owners = self._tick_owners
        if (owners[0] is not plant or owners[1] is not sensors or owners[2] is not velocity
                or plant._state.base is not self._tick_buffer or velocity._edges.base is not self._tick_buffer
                or sensors._q.base is not self._tick_buffer or sensors.hall._state.base is not self._tick_buffer):
            return None
        return (plant, sensors, velocity,
                (self._tick_buffer, plant.n, self.substeps, len(_EDGE_ROWS), plant._pack, plant._n_faults,
                 velocity._count))

    def _record_checked(self, k, t, state, q_meas, qd_est, q_ref, command, residual, out) -> None:
        """Tick ``k``'s row by numpy's stores (any input numpy takes; its errors, and the
        decoder's for a bad ADC code): what :func:`_record_tick` does for 1-D arrays."""
        columns, plant = self.columns, self.plant
        columns["t_s"][k] = t
        columns["q_true_rad"][k] = state[0]
        columns["qd_true_rad_s"][k] = state[1]
        columns["q_meas_rad"][k] = q_meas
        columns["qd_est_rad_s"][k] = qd_est
        columns["q_ref_rad"][k] = q_ref
        columns["current_cmd_a"][k] = command
        columns["current_true_a"][k] = state[2]
        columns["current_meas_a"][k] = self.decoder.current(self._codes)
        columns["tau_ext_true_nm"][k] = plant.tau_ext_nm
        columns["residual_nm"][k] = residual
        columns["friction_model_nm"][k] = out.friction_torque_nm
        columns["contact_force_n"][k] = plant.contact_force_n
        columns["contact_flag"][k] = out.contact
        columns["collision_flag"][k] = out.collision
        columns["stop"][k] = out.stop

    def result(self) -> SimulationResult:
        columns = {key: np.ascontiguousarray(value[: self.k]) for key, value in self.columns.items()}
        summary = _summarise(self.settings, self.scenario, columns, self.controller, self.plant, self.diagnosis)
        summary["controller"] = self.controller_kind
        units = {name: name.rsplit("_", 1)[-1] if "_" in name else "" for name in columns}
        return SimulationResult(self.settings, columns, summary, units)


def simulate(settings: SimulationSettings, *, make_observer=None, make_controller=None,
             scenario=None) -> SimulationResult:
    """Run the closed loop and summarise it.

    ``make_observer(loop)`` returns the observer (default: the float observer of
    ``settings.observer_config``); ``make_controller(loop, observer)`` returns ``(controller,
    kind)`` or None to keep the float controller.  An observer with a ``run(loop)`` method drives
    the loop itself (an HDL testbench); otherwise :func:`run_loop` does.  ``scenario``: a
    prebuilt ``Scenario`` instead of the catalogue's ``settings.scenario``."""
    loop = ClosedLoop(settings, scenario=scenario)
    if make_observer is None:
        observer = MomentumObserver.from_config(settings.robot, loop.dynamics, settings.observer_config)
    else:
        observer = make_observer(loop)
    if make_controller is not None:
        chosen = make_controller(loop, observer)
        if chosen is not None:
            loop.set_controller(*chosen)
    if hasattr(observer, "run"):
        observer.run(loop)
    else:
        run_loop(loop, observer)
    return loop.result()


def run_loop(loop: "ClosedLoop", observer) -> None:
    """Tick ``loop`` to its end: sample, ``observer.update``, advance."""
    observer.reset(loop.initial_counts())
    while not loop.done:
        codes, counts, velocity = loop.sample()
        loop.advance(observer.update(codes, counts, velocity), observer)


@jit
def _record_tick(rows, flags, k, t, state, q_meas, qd_est, q_ref, command, codes, max_code, amps_per_code, zero_code,
                 offset_a, tau_ext, residual, friction, contact_force, contact, collision, stop, check_reference):
    """Tick ``k``'s row of the float block ``rows`` and the flag block ``flags`` (:data:`COLUMNS`'
    order), the ADC ``codes`` decoded as ``CurrentDecoder.current`` does.  False (the row
    unspecified) if an array is not one value per joint, a code is out of range or (with
    ``check_reference``) ``q_ref`` is not finite: the caller then records by numpy's stores (and
    their errors)."""
    n = state.shape[1]
    if (q_meas.shape[0] != n or qd_est.shape[0] != n or q_ref.shape[0] != n or command.shape[0] != n
            or codes.shape[0] != n or tau_ext.shape[0] != n or residual.shape[0] != n or friction.shape[0] != n
            or contact.shape[0] != n or collision.shape[0] != n):
        return False
    if check_reference:
        for j in range(n):
            if not math.isfinite(q_ref[j]):
                return False
    row = rows[k]
    current_meas = _CURRENT_MEAS_AT[0] + _CURRENT_MEAS_AT[1] * n
    if not _decode_codes(codes, max_code, amps_per_code, zero_code, offset_a, row[current_meas:current_meas + n]):
        return False
    row[_T_AT[0] + _T_AT[1] * n] = t
    q_true, qd_true = _Q_TRUE_AT[0] + _Q_TRUE_AT[1] * n, _QD_TRUE_AT[0] + _QD_TRUE_AT[1] * n
    q_meas_at, qd_est_at = _Q_MEAS_AT[0] + _Q_MEAS_AT[1] * n, _QD_EST_AT[0] + _QD_EST_AT[1] * n
    q_ref_at, command_at = _Q_REF_AT[0] + _Q_REF_AT[1] * n, _COMMAND_AT[0] + _COMMAND_AT[1] * n
    current_true, tau_ext_at = _CURRENT_TRUE_AT[0] + _CURRENT_TRUE_AT[1] * n, _TAU_EXT_AT[0] + _TAU_EXT_AT[1] * n
    residual_at, friction_at = _RESIDUAL_AT[0] + _RESIDUAL_AT[1] * n, _FRICTION_AT[0] + _FRICTION_AT[1] * n
    for j in range(n):
        row[q_true + j] = state[0, j]
        row[qd_true + j] = state[1, j]
        row[q_meas_at + j] = q_meas[j]
        row[qd_est_at + j] = qd_est[j]
        row[q_ref_at + j] = q_ref[j]
        row[command_at + j] = command[j]
        row[current_true + j] = state[2, j]
        row[tau_ext_at + j] = tau_ext[j]
        row[residual_at + j] = residual[j]
        row[friction_at + j] = friction[j]
    row[_FORCE_AT[0] + _FORCE_AT[1] * n] = contact_force
    flag = flags[k]
    contact_at, collision_at = _CONTACT_AT[0] + _CONTACT_AT[1] * n, _COLLISION_AT[0] + _COLLISION_AT[1] * n
    for j in range(n):
        flag[contact_at + j] = contact[j]
        flag[collision_at + j] = collision[j]
    flag[_STOP_AT[0] + _STOP_AT[1] * n] = stop
    return True


@jit
def _sample_tick(zero_v, offset_v, volts_per_amp, lsb_v, max_code, counts_per_rad, buffer, n, steps, edge_rows, t_s,
                 rest_after_s, codes, counts, velocity):
    """ClosedLoop.sample on the tick's buffer (``ClosedLoop._allocate_tick_buffer``): the
    sensors' read (``_read_codes_and_counts``, the Hall state and angles of the buffer) into
    ``codes`` and ``counts``, then, if it read, the edge-timed velocity's sample at ``t_s``
    (``_sample_edge_rows``) into ``velocity``.  False (nothing sampled) if a voltage or an angle
    is not finite."""
    _, sensors, edges, _, _, _, _, _ = _tick_views(buffer, n, steps, edge_rows)
    if not _read_codes_and_counts(zero_v, offset_v, volts_per_amp, sensors[0], sensors[1], lsb_v, max_code, sensors[2],
                                  counts_per_rad, codes, counts):
        return False
    _sample_edge_rows(t_s, rest_after_s, edges, velocity)
    return True


def _tick_buffer_size(n: int, steps: int, edge_rows: int) -> int:
    """Floats of the compiled tick's buffer (:func:`_tick_views`)."""
    return (4 + 3 + edge_rows + steps + 3) * n + steps


@jit
def _tick_views(buffer, n, steps, edge_rows):
    """The compiled tick's buffer as its parts, in order (the one definition of its layout;
    :func:`_tick_buffer_size` floats): the plant's state (4, n), the Hall state and the sensors'
    angles (3, n), the edge state (edge_rows, n), the plant steps' angles (steps, n) and times
    (steps), zero torque (n), the Hall decay (n) and noise scale (n) of one period."""
    o = 0
    state = buffer[o:o + 4 * n].reshape((4, n))
    o += 4 * n
    sensors = buffer[o:o + 3 * n].reshape((3, n))
    o += 3 * n
    edges = buffer[o:o + edge_rows * n].reshape((edge_rows, n))
    o += edge_rows * n
    q_steps = buffer[o:o + steps * n].reshape((steps, n))
    o += steps * n
    t_steps = buffer[o:o + steps]
    o += steps
    return (state, sensors, edges, q_steps, t_steps, buffer[o:o + n], buffer[o + n:o + 2 * n],
            buffer[o + 2 * n:o + 3 * n])


#: One control tick after the controller, compiled per robot with the plant's ``integrate_packed``
#: (``sim.plant``; its generated module is named in the source): ``ClosedLoop.advance``'s row
#: (:func:`_record_tick`), the plant's steps, the edge tracking over them and the sensors' step,
#: in one call instead of four.
_TICK_SOURCE = '''
@jit
def tick(rows, flags, k, t, q_meas, qd_est, q_ref, command, codes, max_code, amps_per_code, zero_code, offset_a,
         tau_ext, residual, friction, contact_force, contact, collision, stop, check_reference, tick_s, normals, drawn,
         buffer, n, steps, edge_rows, pack, n_faults, count_state):
    """Tick ``k``: ``_record_tick``; the plant's ``steps`` steps (``integrate_packed``, the
    command clamped, on the plant's ``pack``) into the buffer's plant steps; ``_track_edge_rows``
    over them (and ``count_state``); the Hall sensors' step (``_sensors_step`` in place, with the
    normals of row ``drawn``).  ``buffer``: ``ClosedLoop._allocate_tick_buffer``'s
    (:func:`_tick_views`).  Returns the plant steps done: −1 nothing done
    (the row refused), fewer than ``steps`` (the kernel stopped at a contact: nothing after the
    plant done), ``steps`` (all done) or one more (the sensor step refused: a current or an
    angle not finite)."""
    state, sensors, edges, q_steps, t_steps, no_torque, decay, noise_scale = _tick_views(buffer, n, steps, edge_rows)
    if not _record_tick(rows, flags, k, t, state, q_meas, qd_est, q_ref, command, codes, max_code, amps_per_code,
                        zero_code, offset_a, tau_ext, residual, friction, contact_force, contact, collision, stop,
                        check_reference):
        return -1
    ran = integrate_packed(state, command, no_torque, steps, pack, n_faults, True, q_steps, t_steps)
    if ran < steps:
        return ran
    _track_edge_rows(q_steps, t_steps, tick_s, edges, count_state)
    current, q = state[2], state[0]
    if not _joint_vectors_finite(current, q, n):
        return steps + 1
    _sensors_step(current, q, sensors[0], sensors[1], decay, noise_scale, normals[drawn], sensors[0], sensors[1],
                  sensors[2])
    return steps
'''


def _tick_kernel(plant: Plant):
    """The compiled module of :data:`_TICK_SOURCE` for ``plant``'s integrator."""
    from . import sensors
    source = ("# Generated by jointguard.sim.closed_loop: one control tick; do not edit.\n"
              "from jointguard.sim.closed_loop import _record_tick, _tick_views\n"
              "from jointguard.sim.kernels import jit\n"
              "from jointguard.sim.sensors import _joint_vectors_finite, _sensors_step, _track_edge_rows\n"
              f"from {plant._kernel.__name__} import integrate_packed\n\n" + _TICK_SOURCE)
    return kernels.load_module(f"tick_{plant.n}dof", source, depends_on=(__file__, sensors.__file__, kernels.__file__))


def _summarise(settings, scenario, columns, controller, plant, diagnosis) -> dict:
    t = columns["t_s"]
    period = settings.control_period_s
    contact = scenario.contact
    onset = None
    if contact is not None and contact.first_contact_s is not None:
        onset = contact.first_contact_s
    elif scenario.faults:
        onset = min(f.onset_s for f in scenario.faults)
    stop = columns["stop"]
    detected_index = int(np.argmax(stop)) if stop.any() else None
    detection_time = float(t[detected_index]) if detected_index is not None else None
    before = t < onset if onset is not None else np.ones_like(t, dtype=bool)
    collision_raw = np.abs(columns["residual_nm"]) > settings.collision_threshold_nm
    rising = collision_raw.any(axis=1) & ~np.concatenate([[False], collision_raw.any(axis=1)[:-1]])
    false_alarms = int(np.count_nonzero(rising & before))
    detected = detection_time is not None and (onset is None or detection_time >= onset)
    isolated = None
    if detected_index is not None:
        # The last joint whose contact flag rose between the onset and ISOLATION_WINDOW_S after
        # the detection names the link (τ_ext = J_cᵀF is zero on the joints after link c).
        start = int(np.searchsorted(t, onset)) if onset is not None else detected_index
        stop_at = int(np.searchsorted(t, t[detected_index] + ISOLATION_WINDOW_S))
        flagged = np.flatnonzero(columns["contact_flag"][start:max(stop_at, detected_index + 1)].any(axis=0))
        isolated = int(flagged.max()) + 1 if flagged.size else None
    max_before = (np.abs(columns["residual_nm"][before]).max(axis=0).round(4).tolist()
                  if before.any() else [0.0] * settings.robot.n_dof)
    config = settings.observer_config
    summary = {
        "robot": settings.robot.name,
        "scenario": settings.scenario,
        "observer": settings.observer,
        "reaction": settings.reaction,
        "gain_per_s": list(config.gain_per_s),
        "contact_threshold_nm": np.round(config.contact_threshold_nm, 4).tolist(),
        "collision_threshold_nm": np.round(config.collision_threshold_nm, 4).tolist(),
        "friction_kind": config.friction_kind,
        "rest_friction": config.rest_friction,
        "integration": config.integration,
        "duration_s": float(t[-1] + period) if len(t) else 0.0,
        "collision_onset_s": onset,
        "detected": bool(detected),
        "detection_time_s": detection_time,
        "detection_delay_ms": (round((detection_time - onset) * 1e3, 3)
                               if detected and onset is not None else None),
        "isolated_link": isolated if detected else None,
        "diagnosis": diagnosis.kind if diagnosis is not None else None,
        "fault_actuator": (diagnosis.actuator + 1 if diagnosis is not None and diagnosis.actuator is not None
                           else None),
        "peak_contact_force_n": round(float(columns["contact_force_n"].max()), 3) if len(t) else 0.0,
        "sheet_torn": bool(contact.torn) if isinstance(contact, Sheet) else None,
        "max_abs_residual_before_onset_nm": max_before,
        "false_alarms": false_alarms,
        "seed": settings.seed,
    }
    return summary


def calibrate_thresholds(robot: Robot, *, duration_s: float = CALIBRATION["duration_s"], seeds=CALIBRATION["seeds"],
                         margins=CALIBRATION_MARGINS, **observer_options) -> dict:
    """Thresholds from collision-free runs, as the paper sets its 2 N·m ("according to the
    maximum value of r̂(t) when there is no collision").

    Runs the ``free`` scenario (random excitation, no reaction) for each seed with the observer
    that ``observer_options`` (``ObserverConfig.for_robot``'s: ``gain_per_s``,
    ``friction_kind``, ``rest_friction``, ``integration``) and the robot file configure, and
    returns the settings, the largest |r| per joint over all runs and (contact, collision) =
    ``margins`` × that maximum (N·m).
    """
    seeds = tuple(int(s) for s in seeds)
    if not seeds:
        raise ValueError("calibration needs at least one seed")
    if not (duration_s > 0):
        raise ValueError(f"duration {duration_s}; expected > 0 s")
    config = ObserverConfig.for_robot(robot, threshold_nm=1e9, **observer_options)
    peak = None
    for seed in seeds:
        settings = SimulationSettings.for_robot(robot, scenario=CALIBRATION["scenario"], observer_config=config,
                                                duration_s=duration_s, seed=seed, reaction="none")
        run_peak = np.abs(simulate(settings).series["residual_nm"]).max(axis=0)
        peak = run_peak if peak is None else np.maximum(peak, run_peak)
    return {"gain_per_s": config.gain_per_s[0], "friction_kind": config.friction_kind,
            "rest_friction": config.rest_friction, "integration": config.integration,
            "duration_s": duration_s, "seeds": list(seeds), **thresholds_from_peak(peak, margins)}


def thresholds_from_peak(peak_nm, margins=CALIBRATION_MARGINS) -> dict:
    """The calibration's margin rule: (contact, collision) = ``margins`` × the largest
    collision-free |r| per joint (N·m), as :func:`calibrate_thresholds` and
    ``jointguard calibrate --log`` apply it."""
    peak = np.asarray(peak_nm, dtype=float)
    return {"max_abs_residual_nm": peak.round(4).tolist(),
            "contact_threshold_nm": (margins[0] * peak).round(3).tolist(),
            "collision_threshold_nm": (margins[1] * peak).round(3).tolist()}
