"""Rigid-body dynamics of any serial chain, from one traced Lagrangian.

Owns M(q), C(q, q̇) (Christoffel symbols, so Ṁ − 2C is skew), g(q), the generalized momentum
p = M q̇, the observer term Cᵀq̇ − g (= ∂L/∂q), the forward dynamics used by the plant, and
kinematics (frames, point Jacobians).  It must not know about sensors, friction or control.

How: the kinetic and potential energy of the chain are traced once as a scalar expression graph
(``sim.symbolic``) by propagating angular and linear velocities link by link in the links' own
frames.  Then, with L = T − V (design.md §4):

* p = ∂L/∂q̇ and β = ∂L/∂q = Cᵀq̇ − g come from one reverse sweep over L;
* g = ∂V/∂q; M_ij = ∂p_i/∂q̇_j;
* the plant's bias h = C q̇ + g = Ṁq̇ − β, with Ṁq̇ the derivative of p along q̇;
* C_ij = Σ_k Γ_ijk q̇_k with Γ_ijk = ½(∂M_ij/∂q_k + ∂M_ik/∂q_j − ∂M_jk/∂q_i).

Each expression becomes straight-line code once per robot (``Graph.source``), compiled by numba
where available (``sim.kernels``).  The same graph is what the
model compiler turns into the FPGA's program.

Motor rotors enter as reflected inertia n²·J_rotor on the diagonal of M (the usual reduced model
that neglects the rotors' gyroscopic coupling; Pinocchio's ``armature``).
"""

from __future__ import annotations

import math

import numpy as np

from . import kernels
from .robot import Robot
from .symbolic import Graph, Node

__all__ = ["Dynamics"]


def _snap(value: float) -> float:
    """Rotation entries within 1e-12 of 0 or ±1 are exactly that (URDF rpy of π/2 leaves 6e-17)."""
    for target in (0.0, 1.0, -1.0):
        if abs(value - target) < 1e-12:
            return target
    return value


def _mat_t_vec(rot, vec):
    """rotᵀ · vec for a 3x3 of nodes/floats and a 3-vector of nodes."""
    return [rot[0][k] * vec[0] + rot[1][k] * vec[1] + rot[2][k] * vec[2] for k in range(3)]


def _cross(a, b):
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


class Dynamics:
    """Dynamics of ``robot`` (see the module docstring for the method).

    Attributes
    ----------
    robot : the :class:`~jointguard.sim.robot.Robot`.
    n : degrees of freedom.
    graph : the traced :class:`~jointguard.sim.symbolic.Graph`.
    q_vars, qd_vars : variable nodes q0..q{n-1} (rad or m), qd0..qd{n-1} (rad/s or m/s).
    momentum_nodes : p = ∂L/∂q̇ (N·m·s).
    observer_bias_nodes : β = ∂L/∂q = Cᵀq̇ − g (N·m).
    gravity_nodes : g(q) = ∂V/∂q (N·m).
    """

    def __init__(self, robot: Robot):
        self.robot = robot
        self.n = robot.n_dof
        g = self.graph = Graph()
        self.q_vars = [g.var(f"q{i}") for i in range(self.n)]
        self.qd_vars = [g.var(f"qd{i}") for i in range(self.n)]
        kinetic, potential = self._trace_energy()
        lagrangian = kinetic - potential
        grads = g.grad(lagrangian, self.q_vars + self.qd_vars)
        self.observer_bias_nodes = grads[: self.n]
        self.momentum_nodes = grads[self.n:]
        self.gravity_nodes = g.grad(potential, self.q_vars)
        n = self.n
        mass = [[None] * n for _ in range(n)]
        for j in range(n):
            column = g.jvp(self.momentum_nodes, {self.qd_vars[j]: g.one})
            for i in range(j, n):
                mass[i][j] = mass[j][i] = column[i]
        self.mass_nodes = mass
        mdot_qd = g.jvp(self.momentum_nodes, dict(zip(self.q_vars, self.qd_vars)))
        self.bias_nodes = [a - b for a, b in zip(mdot_qd, self.observer_bias_nodes)]
        self._upper_index = [(i, j) for i in range(n) for j in range(i, n)]
        position = {pair: k for k, pair in enumerate(self._upper_index)}
        self._square_index = np.array([[position[min(i, j), max(i, j)] for j in range(n)] for i in range(n)])
        self._numeric = None          # the compiled numeric API (see _compiled)
        self._dmass_fn = None

    # ----------------------------------------------------------------- tracing
    def _rotation(self, axis: np.ndarray, angle: Node):
        """Rot(axis, angle) as a 3x3 of nodes; axis-aligned axes give the sparse form."""
        g = self.graph
        c, s = g.cos(angle), g.sin(angle)
        for k in range(3):
            if abs(abs(axis[k]) - 1.0) < 1e-12:
                sign = 1.0 if axis[k] > 0 else -1.0
                i, j = (k + 1) % 3, (k + 2) % 3
                rot = [[g.zero] * 3 for _ in range(3)]
                rot[k][k] = g.one
                rot[i][i] = c
                rot[j][j] = c
                rot[i][j] = -s * sign
                rot[j][i] = s * sign
                return rot
        a = [float(x) for x in axis]
        one_minus_c = g.one - c
        skew = [[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]]
        return [[c * (1.0 if r == col else 0.0) + s * skew[r][col] + one_minus_c * (a[r] * a[col])
                 for col in range(3)] for r in range(3)]

    def _trace_energy(self):
        """T(q, q̇) and V(q), velocities propagated in each link's own frame."""
        g = self.graph
        zero = g.zero
        omega = [zero, zero, zero]                                  # angular velocity, local frame
        velocity = [zero, zero, zero]                               # velocity of the frame origin, local
        gravity = [g.const(x) for x in self.robot.gravity_m_s2]     # gravity vector, local frame
        height = zero                                               # g · (frame origin), world
        kinetic, potential = zero, zero
        for i, joint in enumerate(self.robot.joints):
            rot_o = [[g.const(_snap(joint.origin[r, c])) for c in range(3)] for r in range(3)]
            t_o = [g.const(x) for x in joint.origin[:3, 3]]
            height = height + _dot(gravity, t_o)
            velocity = _mat_t_vec(rot_o, [a + b for a, b in zip(velocity, _cross(omega, t_o))])
            omega = _mat_t_vec(rot_o, omega)
            gravity = _mat_t_vec(rot_o, gravity)
            axis = [g.const(_snap(x)) for x in joint.axis]
            q, qd = self.q_vars[i], self.qd_vars[i]
            if joint.kind == "revolute":
                rot_m = self._rotation(np.array([_snap(x) for x in joint.axis]), q)
                omega = [a + b * qd for a, b in zip(_mat_t_vec(rot_m, omega), axis)]
                velocity = _mat_t_vec(rot_m, velocity)
                gravity = _mat_t_vec(rot_m, gravity)
            else:
                shift = [a * q for a in axis]
                height = height + _dot(gravity, shift)
                velocity = [v + w + a * qd for v, w, a in zip(velocity, _cross(omega, shift), axis)]
            link = joint.link
            com = [g.const(x) for x in link.com_m]
            v_com = [a + b for a, b in zip(velocity, _cross(omega, com))]
            inertia = [[g.const(link.inertia_kgm2[r, c]) for c in range(3)] for r in range(3)]
            i_omega = [_dot(inertia[r], omega) for r in range(3)]
            kinetic = kinetic + 0.5 * (link.mass_kg * _dot(v_com, v_com) + _dot(omega, i_omega))
            kinetic = kinetic + 0.5 * joint.reflected_inertia_kgm2 * qd * qd
            potential = potential - link.mass_kg * (height + _dot(gravity, com))
        return kinetic, potential

    # ----------------------------------------------------------------- numeric API
    def _compiled(self):
        """The numeric API's kernels (``sim.kernels``): plant_terms, observer_terms, mass_matrix
        and gravity, each ``f(q[, qd], out)``, generated from the graph on first use."""
        if self._numeric is None:
            g, n = self.graph, self.n
            names_q = [v.name for v in self.q_vars]
            names_qd = [v.name for v in self.qd_vars]
            upper = [self.mass_nodes[i][j] for i, j in self._upper_index]
            functions = [
                (upper + self.bias_nodes, [names_q, names_qd], "plant_terms"),
                (self.momentum_nodes + self.observer_bias_nodes, [names_q, names_qd], "observer_terms"),
                (upper, [names_q], "mass_matrix"),
                (self.gravity_nodes, [names_q], "gravity"),
            ]
            source = ("# Generated by jointguard.sim.dynamics from the traced Lagrangian; do not edit.\n"
                      "import math\n\nfrom jointguard.sim.kernels import jit\n\n_sin, _cos = math.sin, math.cos\n\n\n"
                      + "\n\n".join("@jit\n" + g.source(outputs, inputs, name, "array")
                                      for outputs, inputs, name in functions))
            self._numeric = kernels.load_module(f"dynamics_{n}dof", source, depends_on=(kernels.__file__,))
        return self._numeric

    def _check(self, x, what: str) -> np.ndarray:
        arr = np.asarray(x, dtype=float)
        if arr.shape != (self.n,):
            raise ValueError(f"{what}: shape {arr.shape}; expected ({self.n},)")
        return np.ascontiguousarray(arr)

    def _upper(self, q: np.ndarray) -> np.ndarray:
        out = np.empty(len(self._upper_index))
        self._compiled().mass_matrix(q, out)
        return out

    def _observer_terms(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        out = np.empty(2 * self.n)
        self._compiled().observer_terms(q, qd, out)
        return out

    def _plant_terms(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        out = np.empty(len(self._upper_index) + self.n)
        self._compiled().plant_terms(q, qd, out)
        return out

    def _square(self, upper) -> np.ndarray:
        """The symmetric (n, n) matrix of an upper triangle stored row by row."""
        return np.asarray(upper, dtype=float)[self._square_index]

    def mass_matrix(self, q) -> np.ndarray:
        """M(q) (kg·m²), reflected rotor inertia included."""
        return self._square(self._upper(self._check(q, "q")))

    def gravity(self, q) -> np.ndarray:
        """g(q) (N·m), so that M q̈ + C q̇ + g = τ."""
        out = np.empty(self.n)
        self._compiled().gravity(self._check(q, "q"), out)
        return out

    def momentum(self, q, qd) -> np.ndarray:
        """p = M(q) q̇ (N·m·s)."""
        return self._observer_terms(self._check(q, "q"), self._check(qd, "qd"))[: self.n]

    def observer_bias(self, q, qd) -> np.ndarray:
        """β = Cᵀ(q, q̇) q̇ − g(q) (N·m): the term the momentum observer integrates."""
        return self._observer_terms(self._check(q, "q"), self._check(qd, "qd"))[self.n:]

    def observer_terms(self, q, qd) -> tuple[np.ndarray, np.ndarray]:
        """(p, β) in one evaluation."""
        out = self._observer_terms(self._check(q, "q"), self._check(qd, "qd"))
        return out[: self.n], out[self.n:]

    def observer_terms_into(self, q: np.ndarray, qd: np.ndarray, out: np.ndarray) -> None:
        """(p, β) into ``out`` (2n,) for float64 contiguous ``q``, ``qd`` (n,): :meth:`observer_terms`
        without its checks, for a caller that has checked them (the observer's update)."""
        self._compiled().observer_terms(q, qd, out)

    def gravity_into(self, q: np.ndarray, out: np.ndarray) -> None:
        """:meth:`gravity` into ``out`` (n,) for a float64 contiguous ``q`` (n,), unchecked."""
        self._compiled().gravity(q, out)

    def bias(self, q, qd) -> np.ndarray:
        """h = C q̇ + g (N·m)."""
        return self._plant_terms(self._check(q, "q"), self._check(qd, "qd"))[len(self._upper_index):]

    def plant_terms(self, q, qd) -> tuple[np.ndarray, np.ndarray]:
        """(M, h) in one evaluation."""
        out = self._plant_terms(self._check(q, "q"), self._check(qd, "qd"))
        k = len(self._upper_index)
        return self._square(out[:k]), out[k:]

    def forward_dynamics(self, q, qd, tau) -> np.ndarray:
        """q̈ = M⁻¹(τ − C q̇ − g)."""
        mass, bias = self.plant_terms(q, qd)
        return np.linalg.solve(mass, np.asarray(tau, dtype=float) - bias)

    def inverse_dynamics(self, q, qd, qdd) -> np.ndarray:
        """τ = M q̈ + C q̇ + g."""
        mass, bias = self.plant_terms(q, qd)
        return mass @ np.asarray(qdd, dtype=float) + bias

    def mass_matrix_derivatives(self, q) -> np.ndarray:
        """∂M/∂q as an array D[i, j, k] = ∂M_ij/∂q_k."""
        n = self.n
        if self._dmass_fn is None:
            g = self.graph
            upper = [self.mass_nodes[i][j] for i, j in self._upper_index]
            outputs = []
            for k in range(n):
                outputs.extend(g.jvp(upper, {self.q_vars[k]: g.one}))
            self._dmass_fn = g.compile(outputs, [[v.name for v in self.q_vars]], "mass_derivatives")
        flat = self._dmass_fn(self._check(q, "q").tolist())
        m = len(self._upper_index)
        out = np.empty((n, n, n))
        for k in range(n):
            out[:, :, k] = self._square(flat[k * m:(k + 1) * m])
        return out

    def coriolis_matrix(self, q, qd) -> np.ndarray:
        """C(q, q̇) from the Christoffel symbols of M (so Ṁ − 2C is skew-symmetric)."""
        d = self.mass_matrix_derivatives(q)
        qd = np.asarray(self._check(qd, "qd"))
        christoffel = 0.5 * (d + d.transpose(0, 2, 1) - d.transpose(2, 0, 1))
        return np.einsum("ijk,k->ij", christoffel, qd)

    # ----------------------------------------------------------------- kinematics
    def point_kinematics(self, link_index: int, point_m, raw: bool = False):
        """A fast function ``f(q: list) -> (position (3,), jacobian (3, n))`` of a point on a link.

        Traced and compiled once (for the plant's contact models, which need it every step).
        With ``raw`` the function returns one flat list of floats: position, then the Jacobian
        row by row.
        """
        outputs = self._point_nodes(link_index, point_m)
        fn = self.graph.compile(outputs, [[v.name for v in self.q_vars]], f"point_kinematics_{link_index}")
        if raw:
            return fn
        n = self.n

        def evaluate(q: list[float]):
            out = fn(q)
            return np.array(out[:3]), np.array(out[3:]).reshape(3, n)

        return evaluate

    def _point_nodes(self, link_index: int, point_m) -> list[Node]:
        """Position (3) then Jacobian rows (3 x n) of a point on a link, as graph nodes."""
        if not 0 <= link_index < self.n:
            raise ValueError(f"link_index {link_index}; expected 0..{self.n - 1}")
        g = self.graph
        rot = [[g.one if r == c else g.zero for c in range(3)] for r in range(3)]
        pos = [g.zero] * 3
        for i, joint in enumerate(self.robot.joints[: link_index + 1]):
            rot_o = [[_snap(joint.origin[r, c]) for c in range(3)] for r in range(3)]
            pos = [pos[r] + _dot(rot[r], [g.const(x) for x in joint.origin[:3, 3]]) for r in range(3)]
            rot = [[_dot(rot[r], [g.const(rot_o[k][c]) for k in range(3)]) for c in range(3)] for r in range(3)]
            axis = np.array([_snap(x) for x in joint.axis])
            if joint.kind == "revolute":
                rot_m = self._rotation(axis, self.q_vars[i])
                rot = [[_dot(rot[r], [rot_m[k][c] for k in range(3)]) for c in range(3)] for r in range(3)]
            else:
                pos = [pos[r] + _dot(rot[r], [g.const(a) * self.q_vars[i] for a in axis]) for r in range(3)]
        point = [g.const(float(x)) for x in np.asarray(point_m, dtype=float)]
        world = [pos[r] + _dot(rot[r], point) for r in range(3)]
        columns = [g.jvp(world, {self.q_vars[j]: g.one}) for j in range(self.n)]
        return world + [columns[j][r] for r in range(3) for j in range(self.n)]

    def kernel_source(self, contact_point=None, layout: str = "array") -> str:
        """Source of the plant's dynamics for ``sim.kernels`` (one source: the traced DAG).

        Defines ``plant_terms(q, qd, out)`` (upper triangle of M row by row, then h = C q̇ + g;
        the outputs of :meth:`plant_terms`) and, for ``contact_point = (link_index, point_m)``,
        ``contact_kinematics(q, out)`` (position, then Jacobian rows: ``point_kinematics(raw=True)``),
        decorated with ``@jit``.  ``layout="batch"`` gives the same functions over ``(B, n)``
        inputs and ``(B, m)`` outputs (``Graph.source``), for evaluating many states in one call.
        """
        g = self.graph
        names_q = [v.name for v in self.q_vars]
        names_qd = [v.name for v in self.qd_vars]
        upper = [self.mass_nodes[i][j] for i, j in self._upper_index]
        parts = ["@jit\n" + g.source(upper + self.bias_nodes, [names_q, names_qd], "plant_terms", layout)]
        if contact_point is not None:
            link, point = contact_point
            parts.append("@jit\n" + g.source(self._point_nodes(int(link), point), [names_q],
                                                "contact_kinematics", layout))
        return "\n\n".join(parts)

    def frames(self, q) -> list[np.ndarray]:
        """Base-frame 4x4 transform of each joint's child-link frame."""
        q = self._check(q, "q")
        out, pose = [], np.eye(4)
        for joint, angle in zip(self.robot.joints, q):
            pose = pose @ joint.origin
            motion = np.eye(4)
            if joint.kind == "revolute":
                a = joint.axis
                skew = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
                motion[:3, :3] = np.eye(3) + math.sin(angle) * skew + (1 - math.cos(angle)) * skew @ skew
            else:
                motion[:3, 3] = joint.axis * angle
            pose = pose @ motion
            out.append(pose)
        return out

    def point_position(self, q, link_index: int, point_m) -> np.ndarray:
        """Base-frame position (m) of a point fixed in link ``link_index`` (given in its frame)."""
        frame = self.frames(q)[link_index]
        return frame[:3, :3] @ np.asarray(point_m, dtype=float) + frame[:3, 3]

    def jacobian(self, q, link_index: int, point_m) -> np.ndarray:
        """(6, n) Jacobian [linear; angular] of a point on link ``link_index``, base frame.

        Columns of joints after ``link_index`` are zero: a contact there does not move them.
        """
        if not 0 <= link_index < self.n:
            raise ValueError(f"link_index {link_index}; expected 0..{self.n - 1}")
        frames = self.frames(q)
        point = frames[link_index][:3, :3] @ np.asarray(point_m, dtype=float) + frames[link_index][:3, 3]
        jac = np.zeros((6, self.n))
        for j in range(link_index + 1):
            axis = frames[j][:3, :3] @ self.robot.joints[j].axis
            if self.robot.joints[j].kind == "revolute":
                jac[:3, j] = np.cross(axis, point - frames[j][:3, 3])
                jac[3:, j] = axis
            else:
                jac[:3, j] = axis
        return jac
