"""Batch simulation: many closed-loop runs of one robot in one compiled kernel.

Owns the fast path of the campaigns: the same loop as ``sim.closed_loop.ClosedLoop`` — the
plant (10 kHz), the Hall sensors and their ADCs, the encoders and the edge-timed velocity, the
float momentum observer (1 kHz), the PD controller with its reaction, the contact models and
the faults (``sim.contact``, ``sim.batch_faults``) — for a batch of runs, in one numba kernel
that loops over the batch dimension and, per run, over the ticks.  Nothing is written twice:
the dynamics are the traced Lagrangian's generated functions (``sim.dynamics``), the step loop
is the plant's own ``_INTEGRATOR_SOURCE`` (with the contact point chosen per run among the
robot file's ``[contact_points]``), and friction, sensor reads, the encoder edges' tracking and sampling, and the
excitation's harmonics are the compiled helpers of ``sim.friction``, ``sim.sensors``,
``sim.plant`` and ``sim.trajectory``.  Every constant (lag weights, thresholds, gains,
filter decays) is taken from the objects the single-run path builds, and the sensors' noise is
drawn from the same generator in the same order, so a run here gives the single run's onset,
detection time and false alarms, and its residuals bit for bit or to rounding
(``tests/test_batch.py``).  The one operation that differs is the controller's M(q_d)·q̈_d:
numpy's BLAS fuses multiply-adds, the kernel does not, so the current command can differ by an
ulp; an encoder count or an edge's 20 ns timestamp may later resolve that differently, after
which a long run's residuals differ by up to ~1e-3 N·m (measured on paper-2r; far below the
thresholds).

What it covers: the float observer with its friction model in the integrand (or none), the
``pd`` control law, the reactions ``none``, ``stop``, ``zero-g``, ``reflex``, ``cut-torque``,
quintic and random-excitation references, the ``Obstacle``, ``Clamp`` and ``BodyRegion``
contacts at the robot file's contact points, up to one ``TorqueLoss`` per joint, one
``SensorOffset`` and one sensor fault of ``sim.batch_faults`` per run.  Anything else (the fixed-point observer,
``computed-torque``, ``admittance``, the tearing sheet) raises ``BatchUnsupported`` naming it:
the caller then runs ``sim.closed_loop.simulate``.  It must not import ``host_tools``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import friction as friction_module
from . import kernels, plant as plant_module, sensors as sensors_module, trajectory as trajectory_module
from .batch_faults import SENSOR_FAULTS, fault_row
from .contact import BodyRegion, Clamp, Obstacle, SensorOffset, Sheet, TorqueLoss
from .controller import JointController
from .dynamics import Dynamics
from .observer import MomentumObserver
from .observer_config import ObserverConfig
from .plant import Plant, PlantConfig
from .robot import Robot
from .scenarios import Scenario
from .sensors import CurrentDecoder, EdgeTimedVelocity, HallCurrentSensor
from .trajectory import Quintic, RandomExcitation

__all__ = ["BatchSimulator", "BatchRun", "BatchUnsupported", "BATCH_REACTIONS"]

BATCH_REACTIONS = ("none", "stop", "zero-g", "reflex", "cut-torque")
_CONTACT_KINDS = {Obstacle: 1, Clamp: 2, BodyRegion: 3}


class BatchUnsupported(ValueError):
    """The batch kernel does not model this part of a run (the single-run path does)."""


@dataclass
class BatchRun:
    """One run's results: ``series`` (name -> array over ticks, the ``ClosedLoop`` column names
    ``t_s``, ``residual_nm``, ``contact_flag``, ``collision_flag``, ``stop``, ``current_cmd_a``,
    ``current_meas_a``, ``q_meas_rad``, ``qd_est_rad_s``, ``tau_ext_true_nm``,
    ``contact_force_n``; empty without ``record``), ``onset_s`` (first contact or fault onset,
    None), ``detection_time_s`` (first stop, None), ``false_alarms`` (collision-flag rising edges
    before the onset), ``max_abs_residual_before_onset_nm``, ``peak_contact_force_n``,
    ``duration_s``."""

    series: dict
    onset_s: float | None
    detection_time_s: float | None
    false_alarms: int
    max_abs_residual_before_onset_nm: np.ndarray
    peak_contact_force_n: float
    duration_s: float


_RUN_SOURCE = '''
@jit
def _contact_force(kind, par, geo, state, t_s, position, velocity, dt, out_force):
    """The contact models of sim.contact (Obstacle 1, Clamp 2, BodyRegion 3) on floats; ``state``:
    [first contact (s, -1 none), peak (N), body position (m), body velocity (m/s)].  Returns the
    force magnitude along the normal (N), writes the force (N, base frame)."""
    nx, ny, nz = geo[3], geo[4], geo[5]
    depth = -(nx * (position[0] - geo[0]) + ny * (position[1] - geo[1]) + nz * (position[2] - geo[2]))
    rate = -(nx * velocity[0] + ny * velocity[1] + nz * velocity[2])
    magnitude = 0.0
    if kind == 3:
        depth -= state[2]
        rate -= state[3]
        magnitude = max(0.0, par[0] * depth + par[1] * rate) if depth > 0 else 0.0
        accel = (magnitude - par[5] * state[2]) / par[4]
        state[3] += accel * dt
        state[2] += state[3] * dt
        if magnitude > 0.0 and state[0] < 0.0:
            state[0] = t_s
    else:
        if depth <= 0.0:
            out_force[0] = 0.0
            out_force[1] = 0.0
            out_force[2] = 0.0
            return 0.0
        if kind == 2 and depth > par[2]:
            spring = par[0] * par[2] + par[3] * (depth - par[2])
        else:
            spring = par[0] * depth
        magnitude = max(0.0, spring + par[1] * rate)
        if magnitude > 0.0 and state[0] < 0.0:
            state[0] = t_s
    state[1] = max(state[1], magnitude)
    out_force[0] = magnitude * nx
    out_force[1] = magnitude * ny
    out_force[2] = magnitude * nz
    return magnitude


@jit
def _reference(b, t, kind, ref_a, ref_b, ref_s, h_omega, h_phase, h_amp, h_amp_omega, h_amp_omega2, h_offset,
               pos, vel, acc):
    """Quintic.sample (kind 0) or RandomExcitation.sample (kind 1) of run b at t (s)."""
    n = pos.shape[0]
    if kind == 0:
        duration, t0 = ref_s[b, 0], ref_s[b, 1]
        s = min(max((t - t0) / duration, 0.0), 1.0)
        inside = 0.0 < (t - t0) < duration
        blend = math.pow(s, 3.0) * (10 - 15 * s + 6 * s * s)
        dblend = 30 * s * s * math.pow(1 - s, 2.0) / duration if inside else 0.0
        ddblend = 60 * s * (1 - s) * (1 - 2 * s) / math.pow(duration, 2.0) if inside else 0.0
        for j in range(n):
            delta = ref_b[b, j] - ref_a[b, j]
            pos[j] = ref_a[b, j] + blend * delta
            vel[j] = dblend * delta
            acc[j] = ddblend * delta
        return
    _harmonics(t, h_omega[b], h_phase[b], h_amp[b], h_amp_omega[b], h_amp_omega2[b], h_offset[b], pos, vel, acc)
    ramp = ref_s[b, 0]
    if t < ramp:
        s = t / ramp
        w = math.pow(s, 3.0) * (10 - 15 * s + 6 * s * s)
        dw = 30 * s * s * math.pow(1 - s, 2.0) / ramp
        ddw = 60 * s * (1 - s) * (1 - 2 * s) / math.pow(ramp, 2.0)
        for j in range(n):
            p, v, a = pos[j], vel[j], acc[j]
            pos[j] = w * p
            vel[j] = w * v + dw * p
            acc[j] = w * a + 2 * dw * v + ddw * p
    for j in range(n):
        pos[j] = ref_a[b, j] + pos[j]


@jit
def run_batch(ticks, q0, start_current, kp, kd, ref_kind, ref_a, ref_b, ref_s, h_omega, h_phase, h_amp, h_amp_omega,
              h_amp_omega2, h_offset, contact_kind, contact_point, contact_geo, contact_par, loss, loss_count,
              hall_fault, sensor_fault, noise_draws,
              dt, substeps, alpha, kt, limit, plant_friction,
              zero_v, volts_per_amp, noise_rms, decay, noise_scale, lsb_v, max_code, counts_per_rad, rad_per_count,
              apc_gain, zero_code, tick_s, rest_after_s,
              period, weight_old, weight_new, contact_th, collision_th, friction_on, friction_kind, tanh_rest,
              sigmoid_viscous, stiction, obs_friction, reaction, reflex_gain, mass_index,
              record, rec_residual, rec_flags, rec_stop, rec_cmd, rec_meas, rec_q, rec_qd, rec_tau, rec_force,
              out_first_contact, out_stop_tick, out_false_alarms, out_max_before, out_peak_force, out_fault_onset):
    B = ticks.shape[0]
    n = q0.shape[1]
    m = n * (n + 1) // 2
    for b in range(B):
        # ---- plant (sim.plant.Plant) and its kernel's buffers
        state = np.zeros((4, n))
        for j in range(n):
            state[0, j] = q0[b, j]
            state[2, j] = start_current[b, j]
        scratch = np.zeros((5, _scratch_width(n)))
        lower = np.zeros((n, n))
        contact = np.zeros(8)
        ckind = contact_kind[b]
        if ckind != 0:
            for i in range(3):
                contact[1 + i] = contact_geo[b, i]
                contact[4 + i] = contact_geo[b, 3 + i]
            contact[7] = contact_point[b]
        cstate = np.zeros(4)
        cstate[0] = -1.0
        faults = loss[b, :loss_count[b]]
        tau_ext = np.zeros(n)
        no_torque = np.zeros(n)
        contact_force = 0.0
        q_steps = np.empty((substeps, n))
        t_steps = np.empty(substeps)
        command = np.zeros(n)
        clamped = np.zeros(n)
        # ---- sensors (JointSensors, reset at the start current and pose)
        filtered = start_current[b].copy()
        noise = np.empty(n)
        for j in range(n):
            noise[j] = noise_rms[j] * noise_draws[b, 0, j]
        hall_offset = np.zeros(n)
        sensor_q = q0[b].copy()
        codes = np.empty(n, dtype=np.int64)
        counts = np.empty(n, dtype=np.int64)
        held = -1
        # ---- edge-timed velocity (EdgeTimedVelocity.reset(q0, 0))
        x_state = np.empty(n)
        count_state = np.empty(n, dtype=np.int64)
        for j in range(n):
            x_state[j] = q0[b, j] * counts_per_rad[j]
            count_state[j] = math.floor(x_state[j] + 1e-9)
        t_state = np.zeros(1)
        edge_count = np.empty(n)
        for j in range(n):
            edge_count[j] = float(count_state[j])
        edge_t = np.zeros(n)
        sample_count = edge_count.copy()
        sample_t = np.zeros(n)
        velocity = np.zeros(n)
        # ---- observer (MomentumObserver.reset(initial counts))
        _read_codes_and_counts(zero_v, hall_offset, volts_per_amp, filtered, noise, lsb_v, max_code, sensor_q,
                               counts_per_rad, codes, counts)
        q_meas = np.empty(n)
        for j in range(n):
            q_meas[j] = counts[j] * rad_per_count[j]
        terms = np.empty(2 * n)
        zero_v2 = np.zeros((1, n))
        friction = np.zeros((1, n))
        stuck = np.zeros((1, n), dtype=np.bool_)
        applied = np.zeros((1, n))
        observer_terms(q_meas, zero_v2[0], terms)
        if friction_on:
            _friction_kernel(friction_kind, tanh_rest, sigmoid_viscous, False, obs_friction, zero_v2, zero_v2,
                             friction, stuck)
        momentum_prev = terms[:n].copy()
        residual = np.zeros(n)
        contact_latched = np.zeros(n, dtype=np.bool_)
        collision_latched = np.zeros(n, dtype=np.bool_)
        collision_prev = False
        # ---- controller
        reacting = False
        triggered = False
        hold = np.zeros(n)
        pos = np.empty(n)
        vel = np.empty(n)
        acc = np.empty(n)
        grav = np.empty(n)
        upper = np.empty(m)
        current = np.empty(n)
        tau_m = np.empty(n)
        # ---- accumulators
        max_before = np.zeros(n)
        false_alarms = 0
        stop_tick = -1
        fault_onset = 1e300
        for f in range(loss_count[b]):
            fault_onset = min(fault_onset, loss[b, f, 2])
        if hall_fault[b, 0] >= 0:
            fault_onset = min(fault_onset, hall_fault[b, 2])
        if sensor_fault[b, 0] != 0:
            fault_onset = min(fault_onset, sensor_fault[b, 2])
        peak_force = 0.0
        fj = int(sensor_fault[b, 1])
        for k in range(ticks[b]):
            t = k * period
            # -- sample (ClosedLoop.sample): ADC codes and counts, sensor faults, velocity
            _read_codes_and_counts(zero_v, hall_offset, volts_per_amp, filtered, noise, lsb_v, max_code, sensor_q,
                                   counts_per_rad, codes, counts)
            kind = int(sensor_fault[b, 0])
            if kind != 0 and t >= sensor_fault[b, 2]:
                if kind == 1:
                    zc = sensor_fault[b, 4]
                    value = math.floor(zc + 0.5 + (1.0 + sensor_fault[b, 3]) * (float(codes[fj]) - zc))
                    codes[fj] = min(max(value, 0), int(sensor_fault[b, 5]))
                elif kind == 2:
                    if held < 0:
                        held = codes[fj]
                    codes[fj] = held
                elif kind == 3:
                    codes[fj] = int(sensor_fault[b, 5]) if sensor_fault[b, 3] != 0.0 else 0
                else:
                    counts[fj] -= int(sensor_fault[b, 3])
            _sample_edges(t, rest_after_s, rad_per_count, edge_t, edge_count, sample_t, sample_count, velocity)
            # -- observer update (MomentumObserver.update -> _step, friction in the integrand)
            for j in range(n):
                current[j] = apc_gain[j] * (codes[j] - zero_code[j]) - 0.0
                tau_m[j] = kt[j] * current[j]
                q_meas[j] = counts[j] * rad_per_count[j]
            observer_terms(q_meas, velocity, terms)
            if friction_on:
                for j in range(n):
                    zero_v2[0, j] = velocity[j]
                    applied[0, j] = tau_m[j] + terms[n + j]
                _friction_kernel(friction_kind, tanh_rest, sigmoid_viscous, stiction, obs_friction, zero_v2,
                                 applied, friction, stuck)
            stop = False
            collision_now = False
            for j in range(n):
                smooth = terms[n + j] - friction[0, j]
                known = tau_m[j] + smooth
                disturbance = (terms[j] - momentum_prev[j]) / period - known
                residual[j] = weight_old[j] * residual[j] + weight_new[j] * disturbance
                momentum_prev[j] = terms[j]
                magnitude = abs(residual[j])
                if magnitude > contact_th[j]:
                    contact_latched[j] = True
                if magnitude > collision_th[j]:
                    collision_latched[j] = True
                    collision_now = True
                if collision_latched[j]:
                    stop = True
            before = cstate[0] < 0.0 and t < fault_onset
            if before:
                for j in range(n):
                    max_before[j] = max(max_before[j], abs(residual[j]))
                if collision_now and not collision_prev:
                    false_alarms += 1
            collision_prev = collision_now
            # -- controller (JointController.trigger / command_a, law "pd")
            if stop and not triggered:
                triggered = True
                stop_tick = k
                if reaction != 0:
                    reacting = True
                    for j in range(n):
                        hold[j] = q_meas[j]
            _reference(b, t, ref_kind[b], ref_a, ref_b, ref_s, h_omega, h_phase, h_amp, h_amp_omega, h_amp_omega2,
                       h_offset, pos, vel, acc)
            if reacting and reaction == 4:
                for j in range(n):
                    command[j] = 0.0
            else:
                gravity(q_meas, grav)
                if reacting and reaction == 2:
                    for j in range(n):
                        command[j] = grav[j]
                elif reacting and reaction == 3:
                    for j in range(n):
                        command[j] = grav[j] + reflex_gain * residual[j]
                else:
                    if reacting:
                        for j in range(n):
                            pos[j] = hold[j]
                            vel[j] = 0.0
                            acc[j] = 0.0
                    mass_matrix(pos, upper)
                    for i in range(n):
                        total = 0.0
                        for j in range(n):
                            total += upper[mass_index[i, j]] * acc[j]
                        command[i] = grav[i] + kp[b, i] * (pos[i] - q_meas[i]) + kd[b, i] * (vel[i] - velocity[i]) + total
                for j in range(n):
                    command[j] = min(max(command[j] / kt[j], -limit[j]), limit[j])
            if record:
                rec_residual[b, k] = residual
                for j in range(n):
                    flags = 0
                    if abs(residual[j]) > contact_th[j]:
                        flags |= 1
                    if abs(residual[j]) > collision_th[j]:
                        flags |= 2
                    rec_flags[b, k, j] = flags
                    rec_cmd[b, k, j] = command[j]
                    rec_meas[b, k, j] = current[j]
                    rec_q[b, k, j] = q_meas[j]
                    rec_qd[b, k, j] = velocity[j]
                    rec_tau[b, k, j] = tau_ext[j]
                rec_stop[b, k] = stop
                rec_force[b, k] = contact_force
            # -- plant (Plant.advance): the kernel, and the contact steps
            for j in range(n):
                clamped[j] = min(max(command[j], -limit[j]), limit[j])
            done = 0
            while done < substeps:
                if ckind == 0:
                    contact[0] = 0.0
                elif ckind == 3 and cstate[0] >= 0.0:
                    contact[0] = -1.0
                else:
                    contact[0] = 1.0
                if contact[0] >= 0.0:
                    ran = integrate(state, clamped, no_torque, substeps - done, dt, alpha, kt, plant_friction, faults,
                                    contact, q_steps[done:], t_steps[done:], scratch, lower)
                    if ran:
                        for j in range(n):
                            tau_ext[j] = 0.0
                        contact_force = 0.0
                    done += ran
                    if done == substeps:
                        break
                flat = scratch[0]
                contact_kinematics(int(contact[7]), state[0], flat)
                position = flat[:3].copy()
                point_velocity = np.zeros(3)
                for r in range(3):
                    for j in range(n):
                        point_velocity[r] += flat[3 + r * n + j] * state[1, j]
                depth = -(contact[4] * (position[0] - contact[1]) + contact[5] * (position[1] - contact[2])
                          + contact[6] * (position[2] - contact[3]))
                for j in range(n):
                    tau_ext[j] = 0.0
                contact_force = 0.0
                if cstate[0] >= 0.0 or depth > 0.0:
                    force = np.zeros(3)
                    magnitude = _contact_force(ckind, contact_par[b], contact_geo[b], cstate, state[3, 0], position,
                                               point_velocity, dt, force)
                    contact_force = math.sqrt(force[0] * force[0] + force[1] * force[1] + force[2] * force[2])
                    if contact_force:
                        for j in range(n):
                            tau_ext[j] = (flat[3 + j] * force[0] + flat[3 + n + j] * force[1]
                                          + flat[3 + 2 * n + j] * force[2])
                    peak_force = max(peak_force, magnitude)
                contact[0] = 0.0
                integrate(state, clamped, tau_ext, 1, dt, alpha, kt, plant_friction, faults, contact,
                          q_steps[done:done + 1], t_steps[done:done + 1], scratch, lower)
                done += 1
            _track_edges(q_steps, t_steps, counts_per_rad, tick_s, x_state, count_state, t_state, edge_t, edge_count)
            for j in range(n):
                hall_offset[j] = 0.0
            if hall_fault[b, 0] >= 0 and state[3, 0] >= hall_fault[b, 2]:
                hall_offset[int(hall_fault[b, 0])] += hall_fault[b, 1]
            # -- sensors (HallCurrentSensor.advance over the period, the encoders' angle)
            for j in range(n):
                cur = state[2, j]
                filtered[j] = cur + (filtered[j] - cur) * decay[j]
                noise[j] = noise[j] * decay[j] + noise_scale[j] * noise_draws[b, k + 1, j]
                sensor_q[j] = state[0, j]
        out_first_contact[b] = cstate[0]
        out_stop_tick[b] = stop_tick
        out_false_alarms[b] = false_alarms
        out_max_before[b] = max_before
        out_peak_force[b] = peak_force
        out_fault_onset[b] = fault_onset
'''


def _module(dynamics: Dynamics, points: list):
    """The generated batch module of one robot and its list of contact points ``(link, point_m)``."""
    dyn_module = dynamics._compiled()
    names_q = [v.name for v in dynamics.q_vars]
    parts = []
    for i, (link, point) in enumerate(points):
        parts.append("@jit\n" + dynamics.graph.source(dynamics._point_nodes(int(link), point), [names_q],
                                                       f"contact_kinematics_{i}", "array"))
    dispatch = ["@jit", "def contact_kinematics(point, q, out):"]
    for i in range(len(points)):
        dispatch.append(f"    {'if' if i == 0 else 'elif'} point == {i}:\n        contact_kinematics_{i}(q, out)")
    if not points:
        dispatch.append("    pass")
    marker = "contact_kinematics(q, flat)"
    if plant_module._INTEGRATOR_SOURCE.count(marker) != 1:
        raise RuntimeError("sim.plant's integrator no longer calls contact_kinematics(q, flat) once: "
                           "update sim.batch._module")
    integrator = plant_module._INTEGRATOR_SOURCE.replace(marker, "contact_kinematics(int(contact[7]), q, flat)")
    source = ("# Generated by jointguard.sim.batch from the traced Lagrangian (sim.dynamics); do not edit.\n"
              "import math\n\nimport numpy as np\n\nfrom jointguard.sim.kernels import jit\n"
              f"from {dyn_module.__name__} import gravity, mass_matrix, observer_terms, plant_terms\n"
              "from jointguard.sim.friction import _friction_kernel\n"
              "from jointguard.sim.plant import _joint_friction, _scratch_width, _solve_mass\n"
              "from jointguard.sim.sensors import _read_codes_and_counts, _sample_edges, _track_edges\n"
              "from jointguard.sim.trajectory import _harmonics\n\n"
              "_sin, _cos = math.sin, math.cos\n\n\n" + "\n\n".join(parts) + "\n\n" + "\n".join(dispatch)
              + "\n\n" + integrator + "\n" + _RUN_SOURCE)
    return kernels.load_module(f"batch_{dynamics.n}dof", source,
                               depends_on=(__file__, kernels.__file__, plant_module.__file__, friction_module.__file__,
                                           sensors_module.__file__, trajectory_module.__file__))


class BatchSimulator:
    """Runs batches of scenarios of ``robot`` under one observer configuration.

    Parameters
    ----------
    robot : Robot
    observer_config : ObserverConfig
        The float observer's settings; the collision thresholds the loop reacts to are these.
    reaction : one of :data:`BATCH_REACTIONS`.
    plant : PlantConfig

    :meth:`run` takes ``(scenario, seed)`` pairs (``sim.scenarios.Scenario``, the sensors' noise
    seed: ``SimulationSettings.seed``) and returns one :class:`BatchRun` each.  A scenario may
    have one ``TorqueLoss`` per joint, one ``SensorOffset`` and one sensor fault of
    ``sim.batch_faults``; its contact must be at one of ``robot.contact_points``.
    """

    def __init__(self, robot: Robot, observer_config: ObserverConfig, *, reaction: str = "zero-g",
                 plant: PlantConfig = PlantConfig()):
        if reaction not in BATCH_REACTIONS:
            raise BatchUnsupported(f"reaction '{reaction}' is not in the batch kernel; expected one of "
                                   f"{', '.join(BATCH_REACTIONS)}")
        if observer_config.friction_compensation == "comparison":
            raise BatchUnsupported("friction_compensation 'comparison' is not in the batch kernel (integrand or none)")
        self.robot, self.config, self.reaction, self.plant_config = robot, observer_config, reaction, plant
        self.dynamics = dynamics = Dynamics(robot)
        self.n = n = robot.n_dof
        self.points = [(int(link), np.asarray(point, dtype=float)) for link, point in robot.contact_points.values()]
        self._module = _module(dynamics, self.points)
        # The single-run path's own objects give every constant.
        home = np.asarray(robot.position_limits().mean(axis=1))
        reference_plant = Plant(robot, dynamics, home, plant)
        self._plant = {"dt": plant.step_s, "alpha": reference_plant._alpha, "kt": reference_plant._kt,
                       "limit": reference_plant._limit, "friction": reference_plant._friction_table}
        period = observer_config.sample_period_s
        self.period = period
        self.substeps = int(round(period / plant.step_s))
        if self.substeps < 1 or abs(self.substeps * plant.step_s - period) > 1e-12:
            raise ValueError(f"control period {period} s is not a multiple of the plant step {plant.step_s} s")
        hall = HallCurrentSensor.from_robot(robot, 0)
        adc = sensors_module.Adc.from_robot(robot)
        decay = np.exp(-period / hall._time_constant_s)
        encoder = sensors_module.EncoderQuantizer.from_robot(robot)
        decoder = CurrentDecoder.from_robot(robot)
        self._sensors = {
            "zero_v": hall.zero_current_v, "volts_per_amp": hall.sensitivity_v_a * hall.sensitivity_scale,
            "noise_rms": hall.noise_v_rms, "decay": decay, "noise_scale": hall.noise_v_rms * np.sqrt(1.0 - decay * decay),
            "lsb_v": adc.lsb_v, "max_code": adc.max_code, "counts_per_rad": encoder._counts_per_rad,
            "rad_per_count": encoder.rad_per_count, "apc_gain": decoder.gain * decoder.amps_per_code,
            "zero_code": decoder.zero_code}
        velocity = EdgeTimedVelocity.from_robot(robot)
        self._tick_s, self._rest_after_s = 1.0 / velocity.clock_hz, velocity.rest_after_s
        observer = MomentumObserver.from_config(robot, dynamics, observer_config)
        friction = observer.friction
        self._observer = {
            "weight_old": observer._weight_old, "weight_new": observer._weight_new,
            "contact_th": observer.contact_threshold_nm, "collision_th": observer.collision_threshold_nm,
            "friction_on": friction is not None,
            "friction_kind": friction_module._KIND_CODES[friction.kind] if friction is not None else 0,
            "tanh_rest": friction is not None and friction.rest == "tanh",
            "sigmoid_viscous": bool(friction.sigmoid_viscous) if friction is not None else False,
            "stiction": friction is not None and observer.rest_friction == "stiction",
            "table": friction._table() if friction is not None else np.zeros((9, n))}
        self._mass_index = dynamics._square_index.astype(np.int64)
        self._reaction_code = BATCH_REACTIONS.index(reaction)
        self._reflex_gain = JointController(robot, dynamics, home).reflex_gain

    # ----------------------------------------------------------------- inputs
    def _point_index(self, contact) -> int:
        for i, (link, point) in enumerate(self.points):
            if link == contact.link_index and np.array_equal(point, contact.point_m):
                return i
        raise BatchUnsupported(f"contact at link {contact.link_index}, point {contact.point_m.tolist()} is not one "
                               "of the robot's [contact_points]")

    def _inputs(self, runs):
        robot, dynamics, n, period = self.robot, self.dynamics, self.n, self.period
        count = len(runs)
        ticks = np.zeros(count, dtype=np.int64)
        for b, (scenario, _) in enumerate(runs):
            ticks[b] = int(round(scenario.default_duration_s / period))
        max_ticks = int(ticks.max()) if count else 0
        harmonics = max([s.reference.omega.shape[0] for s, _ in runs if isinstance(s.reference, RandomExcitation)],
                        default=1)
        arrays = {
            "ticks": ticks, "q0": np.zeros((count, n)), "start_current": np.zeros((count, n)),
            "kp": np.zeros((count, n)), "kd": np.zeros((count, n)), "ref_kind": np.zeros(count, dtype=np.int64),
            "ref_a": np.zeros((count, n)), "ref_b": np.zeros((count, n)), "ref_s": np.zeros((count, 2)),
            "h_omega": np.zeros((count, harmonics)), "h_phase": np.zeros((count, n, harmonics)),
            "h_amp": np.zeros((count, n, harmonics)), "h_amp_omega": np.zeros((count, n, harmonics)),
            "h_amp_omega2": np.zeros((count, n, harmonics)), "h_offset": np.zeros((count, n)),
            "contact_kind": np.zeros(count, dtype=np.int64), "contact_point": np.zeros(count, dtype=np.int64),
            "contact_geo": np.zeros((count, 6)), "contact_par": np.zeros((count, 6)),
            "loss": np.zeros((count, n, 3)), "loss_count": np.zeros(count, dtype=np.int64),
            "hall_fault": np.full((count, 3), -1.0), "sensor_fault": np.zeros((count, 6)),
            "noise_draws": np.zeros((count, max_ticks + 1, n)),
        }
        for b, (scenario, seed) in enumerate(runs):
            if not isinstance(scenario, Scenario):
                raise TypeError(f"run {b}: {type(scenario).__name__}; expected a sim.scenarios.Scenario")
            q0 = np.asarray(scenario.q0, dtype=float)
            arrays["q0"][b] = q0
            arrays["start_current"][b] = dynamics.gravity(q0) / robot.torque_per_amp()
            controller = JointController(robot, dynamics, q0, law="pd", reaction=self.reaction)
            arrays["kp"][b], arrays["kd"][b] = controller.kp, controller.kd
            reference = scenario.reference
            if isinstance(reference, Quintic):
                arrays["ref_a"][b], arrays["ref_b"][b] = reference.start, reference.goal
                arrays["ref_s"][b] = (reference.duration_s, reference.t0_s)
            elif isinstance(reference, RandomExcitation):
                h = reference.omega.shape[0]
                if h != harmonics:
                    raise BatchUnsupported("random excitations with different numbers of harmonics in one batch")
                arrays["ref_kind"][b] = 1
                arrays["ref_a"][b] = reference.centre
                arrays["ref_s"][b, 0] = reference.ramp_s
                arrays["h_omega"][b] = reference.omega
                arrays["h_phase"][b], arrays["h_amp"][b] = reference.phase, reference.amp
                arrays["h_amp_omega"][b], arrays["h_amp_omega2"][b] = reference._amp_omega, reference._amp_omega2
                arrays["h_offset"][b] = reference._offset
            else:
                raise BatchUnsupported(f"reference {type(reference).__name__} (the batch kernel has Quintic and "
                                       "RandomExcitation)")
            contact = scenario.contact
            if contact is not None:
                kind = _CONTACT_KINDS.get(type(contact))
                if kind is None or isinstance(contact, Sheet):
                    raise BatchUnsupported(f"contact {type(contact).__name__} is not in the batch kernel")
                arrays["contact_kind"][b] = kind
                arrays["contact_point"][b] = self._point_index(contact)
                arrays["contact_geo"][b, :3], arrays["contact_geo"][b, 3:] = contact.plane_point_m, contact.normal
                par = [contact.stiffness_n_m, contact.damping_n_s_m, 0.0, 0.0, 1.0, 0.0]
                if isinstance(contact, Clamp):
                    par[2], par[3] = contact.soft_travel_m, contact.wall_stiffness_n_m
                if isinstance(contact, BodyRegion):
                    par[4], par[5] = contact.body_mass_kg, contact.support_n_m
                arrays["contact_par"][b] = par
            losses = [f for f in scenario.faults if isinstance(f, TorqueLoss)]
            offsets = [f for f in scenario.faults if isinstance(f, SensorOffset)]
            sensor = [f for f in scenario.faults if isinstance(f, SENSOR_FAULTS)]
            other = [f for f in scenario.faults if not isinstance(f, (TorqueLoss, SensorOffset) + SENSOR_FAULTS)]
            if len(losses) > n or len(offsets) > 1 or len(sensor) > 1 or other:
                raise BatchUnsupported("the batch kernel takes up to one torque loss per joint, one Hall offset and "
                                       f"one sensor fault per run; run {b} has {list(map(type, scenario.faults))}")
            for f, fault in enumerate(losses):
                arrays["loss"][b, f] = (fault.joint, 1.0 - fault.alpha, fault.onset_s)
            arrays["loss_count"][b] = len(losses)
            if offsets:
                arrays["hall_fault"][b] = (offsets[0].joint, offsets[0].offset_v, offsets[0].onset_s)
            if sensor:
                arrays["sensor_fault"][b] = fault_row(sensor[0])
            # the noise JointSensors(robot, seed) draws: one row at reset, one per period
            # (HallCurrentSensor's constructor draws one row that reset() replaces)
            rng = np.random.default_rng(seed)
            arrays["noise_draws"][b, : ticks[b] + 1] = rng.standard_normal((int(ticks[b]) + 2, n))[1:]
        return arrays, max_ticks

    # ----------------------------------------------------------------- run
    def run(self, runs, *, record: bool = True) -> list[BatchRun]:
        """Simulate ``runs`` (``[(scenario, seed), ...]``); with ``record`` every run's series too."""
        runs = list(runs)
        if not runs:
            return []
        arrays, max_ticks = self._inputs(runs)
        count, n = len(runs), self.n
        size = max_ticks if record else 1
        rec = {"residual": np.zeros((count, size, n)), "flags": np.zeros((count, size, n), dtype=np.int8),
               "stop": np.zeros((count, size), dtype=np.bool_), "cmd": np.zeros((count, size, n)),
               "meas": np.zeros((count, size, n)), "q": np.zeros((count, size, n)), "qd": np.zeros((count, size, n)),
               "tau": np.zeros((count, size, n)), "force": np.zeros((count, size))}
        out = {"first_contact": np.zeros(count), "stop_tick": np.zeros(count, dtype=np.int64),
               "false_alarms": np.zeros(count, dtype=np.int64), "max_before": np.zeros((count, n)),
               "peak_force": np.zeros(count), "fault_onset": np.zeros(count)}
        p, s, o = self._plant, self._sensors, self._observer
        self._module.run_batch(
            arrays["ticks"], arrays["q0"], arrays["start_current"], arrays["kp"], arrays["kd"], arrays["ref_kind"],
            arrays["ref_a"], arrays["ref_b"], arrays["ref_s"], arrays["h_omega"], arrays["h_phase"], arrays["h_amp"],
            arrays["h_amp_omega"], arrays["h_amp_omega2"], arrays["h_offset"], arrays["contact_kind"],
            arrays["contact_point"], arrays["contact_geo"], arrays["contact_par"], arrays["loss"],
            arrays["loss_count"], arrays["hall_fault"], arrays["sensor_fault"], arrays["noise_draws"],
            p["dt"], self.substeps, p["alpha"], p["kt"], p["limit"], p["friction"],
            s["zero_v"], s["volts_per_amp"], s["noise_rms"], s["decay"], s["noise_scale"], s["lsb_v"], s["max_code"],
            s["counts_per_rad"], s["rad_per_count"], s["apc_gain"], s["zero_code"], self._tick_s, self._rest_after_s,
            self.period, o["weight_old"], o["weight_new"], o["contact_th"], o["collision_th"], o["friction_on"],
            o["friction_kind"], o["tanh_rest"], o["sigmoid_viscous"], o["stiction"], o["table"],
            self._reaction_code, float(self._reflex_gain), self._mass_index,
            record, rec["residual"], rec["flags"], rec["stop"], rec["cmd"], rec["meas"], rec["q"], rec["qd"],
            rec["tau"], rec["force"],
            out["first_contact"], out["stop_tick"], out["false_alarms"], out["max_before"], out["peak_force"],
            out["fault_onset"])
        results = []
        for b in range(count):
            ticks = int(arrays["ticks"][b])
            first = float(out["first_contact"][b])
            fault = float(out["fault_onset"][b])
            onset = first if first >= 0 else (fault if fault < 1e299 else None)
            series = {}
            if record:
                series = {"t_s": np.arange(ticks) * self.period, "residual_nm": rec["residual"][b, :ticks],
                          "contact_flag": (rec["flags"][b, :ticks] & 1) != 0,
                          "collision_flag": (rec["flags"][b, :ticks] & 2) != 0, "stop": rec["stop"][b, :ticks],
                          "current_cmd_a": rec["cmd"][b, :ticks], "current_meas_a": rec["meas"][b, :ticks],
                          "q_meas_rad": rec["q"][b, :ticks], "qd_est_rad_s": rec["qd"][b, :ticks],
                          "tau_ext_true_nm": rec["tau"][b, :ticks], "contact_force_n": rec["force"][b, :ticks]}
            stop_tick = int(out["stop_tick"][b])
            results.append(BatchRun(series=series, onset_s=onset,
                                    detection_time_s=stop_tick * self.period if stop_tick >= 0 else None,
                                    false_alarms=int(out["false_alarms"][b]),
                                    max_abs_residual_before_onset_nm=out["max_before"][b].copy(),
                                    peak_contact_force_n=float(out["peak_force"][b]), duration_s=ticks * self.period))
        return results
