"""The plant: the true arm, its drives' current loops, true friction, contacts and faults.

Owns the continuous-time truth that the sensors measure: it integrates M q̈ + C q̇ + g =
τ_m − τ_f + τ_ext with a fixed step (semi-implicit Euler, default 10 kHz) and gives the analog
quantities the sensors convert (motor current, Hall voltage, motor shaft angle).  It must not
quantize (``sim.sensors``) or estimate anything (``sim.observer``).

The true friction deliberately differs from the observer's model, as on a real robot: it is a
Stribeck curve with its own coefficients (scaled from the robot's nominal ones), plus a
position-dependent ripple of the strain-wave gear, plus stiction (Karnopp: inside a small
velocity band the joint sticks while the applied torque stays below the break-away torque).

Speed: the integration runs in one compiled kernel per robot (``sim.kernels``): the dynamics
come from the traced Lagrangian (``Dynamics.kernel_source``) and the step loop is
:data:`_INTEGRATOR_SOURCE`, so a control period's ten steps are one call (through
:data:`_PACKED_SOURCE`'s ``integrate_packed``: the constants in one buffer, the command clamped on
the way in, since numba's call costs about 0.1 µs per argument).  A contact model is
Python (``sim.contact``, with its own state): the kernel stops at the first step where the
contact point penetrates its plane, the plant evaluates the contact force for that step in
Python and lets the kernel integrate that one step with it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from . import kernels
from .contact import PlaneContact, SensorOffset, Sheet, TorqueLoss
from .dynamics import Dynamics
from .friction import FrictionModel
from .kernels import jit
from .robot import Robot

__all__ = ["Plant", "PlantConfig"]

_FLOAT64 = np.dtype(np.float64)


@dataclass(frozen=True)
class PlantConfig:
    """Plant settings.

    step_s : integration step (s); 1e-4 (10 kHz) keeps the integration error of the
        collision-free residual far below the friction-model mismatch (see tests/test_plant.py).
    current_bandwidth_hz : closed-loop bandwidth of each drive's current loop (first order),
        1.5 kHz [ASSUMED: typical of PWM servo drives at 20 kHz].
    friction_scale : (static, coulomb, viscous) factors from the robot's nominal friction to the
        true one [ASSUMED: a model identified to ~±20 % is usual].
    ripple_fraction : gear friction ripple amplitude as a fraction of Coulomb friction, at two
        cycles per output revolution [ASSUMED].
    stick_band_rad_s : velocity band of the Karnopp stiction model (rad/s).
    """

    step_s: float = 1e-4
    current_bandwidth_hz: float = 1500.0
    friction_scale: tuple[float, float, float] = (1.15, 1.12, 0.9)
    ripple_fraction: float = 0.08
    stick_band_rad_s: float = 2e-3



# ----------------------------------------------------------------------------- compiled helpers
# One definition each, used by the generated integrator (below) and by the Python side.

@jit
def _joint_friction(v, q, applied, band, break_away, coulomb, static, stribeck, ripple, viscous):
    """True friction of one joint (N·m) and whether it sticks (``Plant.joint_friction_nm``)."""
    if abs(v) <= band:
        if abs(applied) < break_away:
            return applied, True
        return (math.copysign(break_away, applied) if break_away > 0 else 0.0), False
    sign = 1.0 if v > 0 else -1.0
    ratio = v / stribeck
    level = coulomb + (static - coulomb) * math.exp(-(ratio * ratio))
    return (level + ripple * math.sin(2.0 * q)) * sign + viscous * v, False


@jit
def _solve_mass(upper, rhs, out, lower):
    """``out = M⁻¹ rhs``, M given by its upper triangle row by row; closed form up to 2 DOF,
    else Cholesky (M is symmetric positive definite) with ``lower`` (n, n) as scratch."""
    n = rhs.shape[0]
    if n == 1:
        out[0] = rhs[0] / upper[0]
        return
    if n == 2:
        m11, m12, m22 = upper[0], upper[1], upper[2]
        det = m11 * m22 - m12 * m12
        out[0] = (m22 * rhs[0] - m12 * rhs[1]) / det
        out[1] = (m11 * rhs[1] - m12 * rhs[0]) / det
        return
    k = 0
    for i in range(n):
        for j in range(i, n):
            lower[j, i] = upper[k]
            k += 1
    for j in range(n):
        total = lower[j, j]
        for k in range(j):
            total -= lower[j, k] * lower[j, k]
        diagonal = math.sqrt(total)
        lower[j, j] = diagonal
        for i in range(j + 1, n):
            total = lower[i, j]
            for k in range(j):
                total -= lower[i, k] * lower[j, k]
            lower[i, j] = total / diagonal
    for i in range(n):
        total = rhs[i]
        for k in range(i):
            total -= lower[i, k] * out[k]
        out[i] = total / lower[i, i]
    for i in range(n - 1, -1, -1):
        total = out[i]
        for k in range(i + 1, n):
            total -= lower[k, i] * out[k]
        out[i] = total / lower[i, i]


@jit
def _clamp(command, limit, out):
    """``np.minimum(np.maximum(command, −limit), limit)`` into ``out`` (a NaN stays NaN, as there);
    False (``out`` unspecified) if ``command`` is not one value per joint."""
    if command.shape[0] != out.shape[0]:
        return False
    for j in range(out.shape[0]):
        value = float(command[j])
        if value < -limit[j]:
            value = -limit[j]
        if value > limit[j]:
            value = limit[j]
        out[j] = value
    return True


#: The step loop, compiled per robot together with its ``plant_terms`` and
#: ``contact_kinematics`` (``Dynamics.kernel_source``).  Semi-implicit Euler; see Plant.step.
_INTEGRATOR_SOURCE = '''
@jit
def integrate(state, command, tau_ext, steps, dt, alpha, kt, friction, faults, contact, q_steps, t_steps,
              scratch, lower):
    """Advance ``state`` (rows q, qd, current; row 3: [t]) by up to ``steps`` steps.

    Writes q (rad) and t (s) after each step into ``q_steps`` and ``t_steps``.  Returns the
    steps done: fewer when ``contact[0]`` is set and the contact point
    (``contact[1:4]`` plane point, ``contact[4:7]`` normal) penetrates the plane at the start of
    a step; that step is left undone for the Python contact model.
    """
    n = state.shape[1]
    q, qd, current = state[0], state[1], state[2]
    m = n * (n + 1) // 2
    flat = scratch[0]
    net = scratch[1, :n]
    qdd = scratch[2, :n]
    gain = scratch[3, :n]
    stuck = scratch[4, :n]
    t = state[3, 0]
    for s in range(steps):
        if contact[0] != 0.0:
            contact_kinematics(q, flat)
            depth = -(contact[4] * (flat[0] - contact[1]) + contact[5] * (flat[1] - contact[2])
                      + contact[6] * (flat[2] - contact[3]))
            if depth > 0.0:
                state[3, 0] = t
                return s
        for j in range(n):
            current[j] = current[j] + alpha * (command[j] - current[j])
            gain[j] = 1.0
        for f in range(faults.shape[0]):
            if t >= faults[f, 2]:
                gain[int(faults[f, 0])] = faults[f, 1]
        plant_terms(q, qd, flat)
        for j in range(n):
            applied = kt[j] * current[j] * gain[j] + tau_ext[j] - flat[m + j]
            fr, st = _joint_friction(qd[j], q[j], applied, friction[0, j], friction[1, j], friction[2, j],
                                     friction[3, j], friction[4, j], friction[5, j], friction[6, j])
            net[j] = applied - fr
            stuck[j] = 1.0 if st else 0.0
        _solve_mass(flat, net, qdd, lower)
        for j in range(n):
            qd[j] = 0.0 if stuck[j] != 0.0 else qd[j] + qdd[j] * dt
            q[j] = q[j] + qd[j] * dt
            q_steps[s, j] = q[j]
        t = t + dt
        t_steps[s] = t
    state[3, 0] = t
    return steps
'''


@jit
def _scratch_width(n):
    """Columns of the integrator's scratch rows (the mass matrix's lower triangle and a vector;
    the contact's point and Jacobian)."""
    return max(n * (n + 1) // 2 + n, 3 + 3 * n)


def _pack_size(n: int, n_faults: int) -> int:
    """Floats of ``Plant._pack`` (:func:`_pack_views`)."""
    return 2 + (2 + 7 + 1) * n + 3 * n_faults + 7 + 5 * getattr(_scratch_width, "py_func", _scratch_width)(n) + n * n


@jit
def _pack_views(pack, n, n_faults):
    """``Plant._pack`` as its parts after dt and alpha, in order (the one definition of its
    layout; :func:`_pack_size` floats): kt (n), the current limit (n), the friction table (7, n),
    the torque-loss faults (n_faults, 3), the contact (7), the held command (n), the scratch rows
    (5, :func:`_scratch_width`), the lower triangle's work matrix (n, n)."""
    o = 2
    kt = pack[o:o + n]
    o += n
    limit = pack[o:o + n]
    o += n
    friction = pack[o:o + 7 * n].reshape((7, n))
    o += 7 * n
    faults = pack[o:o + 3 * n_faults].reshape((n_faults, 3))
    o += 3 * n_faults
    contact = pack[o:o + 7]
    o += 7
    held = pack[o:o + n]
    o += n
    width = _scratch_width(n)
    scratch = pack[o:o + 5 * width].reshape((5, width))
    o += 5 * width
    lower = pack[o:o + n * n].reshape((n, n))
    return kt, limit, friction, faults, contact, held, scratch, lower


#: ``integrate`` with its constants and work arrays taken from one buffer (one argument instead of
#: nine: numba's call costs about 0.1 µs per argument), and the command clamped on the way in.
_PACKED_SOURCE = '''
@jit
def integrate_packed(state, command, tau_ext, steps, pack, n_faults, clamp, q_steps, t_steps):
    """``integrate`` on ``Plant._pack`` (dt, alpha, kt, limit, friction table (7, n), faults
    (n_faults, 3), contact (7), command (n), scratch (5, w), lower (n, n)): ``command`` is clamped
    to ±limit (``_clamp``; with ``clamp`` False, already clamped: copied) into the buffer's command,
    which the steps hold."""
    n = state.shape[1]
    kt, limit, friction, faults, contact, held, scratch, lower = _pack_views(pack, n, n_faults)
    if clamp:
        _clamp(command, limit, held)
    else:
        for j in range(n):
            held[j] = command[j]
    return integrate(state, held, tau_ext, steps, pack[0], pack[1], kt, friction, faults, contact, q_steps, t_steps,
                     scratch, lower)
'''


def _integrator(dynamics: Dynamics, contact: PlaneContact | None):
    """The compiled ``integrate`` (and the dynamics functions) of one robot and contact point."""
    point = (contact.link_index, contact.point_m) if contact is not None else None
    body = dynamics.kernel_source(point)
    if point is None:
        # never called (contact[0] == 0), but the integrator names it
        body += "\n\n@jit\ndef contact_kinematics(q, out):\n    pass\n"
    source = ("# Generated by jointguard.sim.plant from the traced Lagrangian (sim.dynamics); do not edit.\n"
              "import math\n\nfrom jointguard.sim.kernels import jit\n"
              "from jointguard.sim.plant import _clamp, _joint_friction, _pack_views, _solve_mass\n\n"
              "_sin, _cos = math.sin, math.cos\n\n\n" + body + "\n\n" + _INTEGRATOR_SOURCE + "\n" + _PACKED_SOURCE)
    return kernels.load_module(f"plant_{dynamics.n}dof", source, depends_on=(__file__, kernels.__file__))


class Plant:
    """Integrates the true arm.  ``step(current_command_a)`` advances one step, ``advance`` several.

    Attributes
    ----------
    t_s : simulated time (s).
    q, qd : true joint positions (rad) and velocities (rad/s), lists of floats.
    current_a : actual motor currents (A), after the drives' current loops.
    tau_ext_nm : external joint torque of the last step (N·m), Jᵀ F of the contact.
    contact_force_n : magnitude of the contact force of the last step (N).
    """

    def __init__(self, robot: Robot, dynamics: Dynamics, q0, config: PlantConfig = PlantConfig(),
                 contact: PlaneContact | None = None, faults: tuple = ()):
        self.robot, self.dynamics, self.config = robot, dynamics, config
        n = self.n = robot.n_dof
        # rows: q (rad), qd (rad/s), motor current (A), [t (s), 0...]: the kernel's state
        self._state = np.zeros((4, n))
        self._state[0] = [float(x) for x in q0]
        self.tau_ext_nm = self._no_torque_out = np.zeros(n)     # a new zero array after each contact
        self.contact_force_n = 0.0
        self.contact = contact
        self.faults = tuple(faults)
        s_static, s_coulomb, s_viscous = config.friction_scale
        nominal = FrictionModel.from_robot(robot, "stribeck")
        self.friction = replace(nominal.perturbed(scale_static=s_static, scale_coulomb=s_coulomb,
                                                  scale_viscous=s_viscous),
                                zero_velocity_band_rad_s=np.full(n, config.stick_band_rad_s))
        self._alpha = 1.0 - math.exp(-2 * math.pi * config.current_bandwidth_hz * config.step_s)
        fr = self.friction
        self._ripple = (config.ripple_fraction * fr.coulomb_nm).tolist()
        # the kernel's friction table, one row per _joint_friction parameter
        self._friction_table = np.array([fr.zero_velocity_band_rad_s, fr.break_away_nm, fr.coulomb_nm,
                                         fr.static_nm, fr.stribeck_velocity_rad_s, self._ripple,
                                         fr.viscous_nm_s_rad], dtype=float)
        self._kt = robot.torque_per_amp().astype(float)
        self._limit = np.array([j.current_limit_a for j in robot.joints], dtype=float)
        self._negative_limit = -self._limit
        losses = [f for f in self.faults if isinstance(f, TorqueLoss)]
        self._faults = np.array([[f.joint, 1.0 - f.alpha, f.onset_s] for f in losses], dtype=float).reshape(-1, 3)
        self._contact = np.zeros(7)
        if contact is not None:
            self._contact[1:4] = contact.plane_point_m
            self._contact[4:7] = contact.normal
        self._kernel = _integrator(dynamics, contact)
        self._no_torque = np.zeros(n)
        self._no_offset = np.zeros(n)           # writable: a read-only array is another type to the kernels
        # integrate_packed's buffer (_pack_views' layout); these attributes are views of it (the
        # kernels write the last three)
        self._n_faults = self._faults.shape[0]
        self._pack = np.zeros(_pack_size(n, self._n_faults))
        self._pack[:2] = config.step_s, self._alpha
        views = getattr(_pack_views, "py_func", _pack_views)(self._pack, n, self._n_faults)
        names = ("_kt", "_limit", "_friction_table", "_faults", "_contact", "_command", "_scratch", "_lower")
        for name, view in zip(names, views):
            view[...] = getattr(self, name, 0.0)
            setattr(self, name, view)
        self._shape = (n,)

    def _move_state(self, state: np.ndarray) -> None:
        """Keep the integrator's state in ``state`` (shape (4, n), e.g. a view of a closed loop's
        buffer) from now on, its values copied."""
        state[...] = self._state
        self._state = state

    @property
    def t_s(self) -> float:
        return float(self._state[3, 0])

    @property
    def state_rows(self) -> np.ndarray:
        """The integrator's state, shape (4, n): q (rad), q̇ (rad/s), motor current (A), [t (s), 0…]
        — the array the plant advances in place (for recording without copies; do not write it)."""
        return self._state

    @property
    def q(self) -> list:
        return self._state[0].tolist()

    @q.setter
    def q(self, value) -> None:
        self._state[0] = value

    @property
    def qd(self) -> list:
        return self._state[1].tolist()

    @qd.setter
    def qd(self, value) -> None:
        self._state[1] = value

    def motor_angle_rad(self) -> np.ndarray:
        """Motor shaft angles (rad): the encoder's input, q · n."""
        return self._state[0] * np.array([j.gear_ratio for j in self.robot.joints])

    def hall_voltage_offset_v(self) -> np.ndarray:
        """Fault offsets added to the Hall sensors' outputs at the current time (V).  Without a
        ``SensorOffset`` fault: the same zeros every call (no allocation per tick; do not write them)."""
        offsets = self.__dict__.get("_offset_faults")
        if offsets is None or offsets[0] is not self.faults:
            offsets = self._offset_faults = (self.faults, tuple(f for f in self.faults if isinstance(f, SensorOffset)))
        if not offsets[1]:
            return self._no_offset
        out = np.zeros(self.n)
        for fault in offsets[1]:
            if self.t_s >= fault.onset_s:
                out[fault.joint] += fault.offset_v
        return out

    def start_faults(self, onset_s: float) -> None:
        """Every fault of the plant begins at ``onset_s`` (s) instead of its own onset: a fault
        placed in the workspace (the emulator's scenarios) begins when the arm gets there."""
        self.faults = tuple(replace(f, onset_s=float(onset_s)) for f in self.faults)
        self._faults[:, 2] = float(onset_s)

    def step(self, current_command_a) -> None:
        """Advance one step with the drives commanded to ``current_command_a`` (A)."""
        self.advance(current_command_a, 1)

    def advance(self, current_command_a, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """Advance ``steps`` steps with the drives commanded to ``current_command_a`` (A), held.

        Each step: the current loops (first order) track the clamped command; a torque-loss
        fault scales the motor torque from its onset; the contact, if the point penetrates its
        plane (or a contact that keeps state apart from it, once touched), gives τ_ext = Jᵀ F;
        friction (:meth:`joint_friction_nm`) balances or opposes the applied torque; then
        q̈ = M⁻¹(τ_m + τ_ext − C q̇ − g − τ_f), q̇ += q̈·dt (0 for a sticking joint), q += q̇·dt.

        Returns the joint angles after each step, shape ``(steps, n)`` (rad), and the times
        after each step, shape ``(steps,)`` (s).
        """
        n, dt = self.n, self.config.step_s
        command, clamp = current_command_a, True
        if not (type(command) is np.ndarray and command.dtype is _FLOAT64 and command.shape == self._shape):
            command = np.minimum(np.maximum(np.asarray(command, dtype=float), self._negative_limit), self._limit)
            clamp = False
        q_steps, t_steps = np.empty((steps, n)), np.empty(steps)
        contact = self.contact
        if contact is None:           # no contact model: the kernel runs the whole period
            self._contact[0] = 0.0
            if self._kernel.integrate_packed(self._state, command, self._no_torque, steps, self._pack, self._n_faults,
                                             clamp, q_steps, t_steps):
                self._no_contact_force()
            return q_steps, t_steps
        if clamp:                     # the command the Python contact steps hold too
            _clamp(command, self._limit, self._command)
        else:
            self._command[:] = command
        self._advance_contact(steps, q_steps, t_steps, 0)
        return q_steps, t_steps

    def _contact_mode(self) -> float:
        """The kernel's contact flag for the next steps: 0 "free", the kernel runs to the end (no
        contact, or a torn sheet: it pushes no more); 1 "watch", the kernel stops where the point
        penetrates; −1 a contact that keeps state apart from its plane (a body region), once
        touched: evaluated in Python every step."""
        contact = self.contact
        if contact is None or (isinstance(contact, Sheet) and contact.torn):
            return 0.0
        if contact.acts_apart and contact.first_contact_s is not None:
            return -1.0
        return 1.0

    def _advance_contact(self, steps: int, q_steps: np.ndarray, t_steps: np.ndarray, done: int,
                         stopped: bool = False) -> None:
        """Steps ``done`` … ``steps`` − 1 of :meth:`advance` with a contact model, the command held in
        :attr:`_command` (clamped); ``stopped``: the kernel has just stopped at a penetration
        (step ``done`` is the Python contact model's)."""
        command, flag = self._command, self._contact
        while done < steps:
            if not stopped:
                mode = flag[0] = self._contact_mode()
                if mode >= 0.0:
                    rest_q, rest_t = (q_steps, t_steps) if done == 0 else (q_steps[done:], t_steps[done:])
                    ran = self._kernel.integrate_packed(self._state, command, self._no_torque, steps - done,
                                                        self._pack, self._n_faults, False, rest_q, rest_t)
                    if ran:
                        self._no_contact_force()
                    done += ran
                    if done == steps:
                        break
            stopped = False
            self._contact_step(command, q_steps[done:done + 1], t_steps[done:done + 1])
            done += 1

    def _no_contact_force(self) -> None:
        """The last step had no contact force: τ_ext = 0 (a new zero array only after a contact,
        the same one while none acts)."""
        if self.contact_force_n or self.tau_ext_nm is not self._no_torque_out:
            self.tau_ext_nm = self._no_torque_out = np.zeros(self.n)
            self.contact_force_n = 0.0

    def _contact_step(self, command: np.ndarray, q_steps: np.ndarray, t_steps: np.ndarray) -> None:
        """One step with the contact model in Python (it keeps its own state)."""
        contact, dt, n = self.contact, self.config.step_s, self.n
        flat_k = self._scratch[0]
        self._kernel.contact_kinematics(self._state[0], flat_k)
        position, jac = flat_k[:3].copy(), flat_k[3: 3 + 3 * n].reshape(3, n).copy()
        normal, plane = contact.normal, contact.plane_point_m
        # the integrator's expression, term for term
        depth = -(normal[0] * (position[0] - plane[0]) + normal[1] * (position[1] - plane[1])
                  + normal[2] * (position[2] - plane[2]))
        tau_ext = self._no_torque
        self.contact_force_n = 0.0
        if contact.first_contact_s is not None or depth > 0.0:
            force = contact.force_n(self.t_s, position, jac @ self._state[1], dt)
            self.contact_force_n = float(np.linalg.norm(force))
            if self.contact_force_n:
                tau_ext = jac.T @ force
        self.tau_ext_nm = np.array(tau_ext)
        self._contact[0] = 0.0
        self._kernel.integrate(self._state, command, np.ascontiguousarray(tau_ext, dtype=float), 1, dt, self._alpha,
                               self._kt, self._friction_table, self._faults, self._contact, q_steps, t_steps,
                               self._scratch, self._lower)

    def joint_friction_nm(self, j: int, velocity_rad_s: float, q_rad: float, applied_nm: float):
        """True friction of joint ``j`` (N·m) and whether it sticks, for the net applied torque.

        ``FrictionModel.stiction_torque`` of :attr:`friction` (Stribeck + viscous, Karnopp
        stiction) written on floats, plus the gear ripple ``ripple·sin(2q)·sgn(v)``; the
        integrator's own function.
        """
        table = self._friction_table[:, j]
        friction, stuck = _joint_friction(float(velocity_rad_s), float(q_rad), float(applied_nm), *table.tolist())
        return float(friction), bool(stuck)

    @property
    def current_a(self) -> np.ndarray:
        return self._state[2].copy()

    @current_a.setter
    def current_a(self, value) -> None:
        self._state[2] = [float(x) for x in value]
