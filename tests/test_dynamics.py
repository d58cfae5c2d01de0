"""sim.dynamics against Pinocchio (UR5, Panda) and the paper's closed form (eq. 20–22)."""

import math

import numpy as np
import pytest

from jointguard.sim.dynamics import Dynamics
from jointguard.sim.robot import Inertial, example_robot_data_dir, load_robot, robot_from_dh, robot_from_urdf

pin = pytest.importorskip("pinocchio")

RTOL = 1e-9


def _rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / max(np.max(np.abs(b)), 1e-12))


def _pinocchio_model(urdf, robot):
    model = pin.buildModelFromUrdf(str(urdf))
    locked = [model.getJointId(name) for name in model.names[1:]
              if name not in [j.name for j in robot.joints]]
    if locked:
        model = pin.buildReducedModel(model, locked, pin.neutral(model))
    model.gravity.linear = robot.gravity_m_s2
    model.armature = np.array([j.reflected_inertia_kgm2 for j in robot.joints])
    return model


CASES = {
    "ur5": lambda: (load_robot("ur5"), example_robot_data_dir() / "ur_description/urdf/ur5_robot.urdf"),
    "panda": lambda: (robot_from_urdf(example_robot_data_dir() / "panda_description/urdf/panda.urdf"),
                      example_robot_data_dir() / "panda_description/urdf/panda.urdf"),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_against_pinocchio(name):
    robot, urdf = CASES[name]()
    dyn = Dynamics(robot)
    model = _pinocchio_model(urdf, robot)
    data = model.createData()
    assert model.nv == robot.n_dof
    rng = np.random.default_rng(7)
    limits = robot.position_limits()
    for _ in range(20):
        q = rng.uniform(np.maximum(limits[:, 0], -3), np.minimum(limits[:, 1], 3))
        qd = rng.uniform(-2, 2, robot.n_dof)
        mass = pin.crba(model, data, q)
        mass = np.triu(mass) + np.triu(mass, 1).T
        gravity = pin.computeGeneralizedGravity(model, data, q)
        nle = pin.nonLinearEffects(model, data, q, qd)
        coriolis = pin.computeCoriolisMatrix(model, data, q, qd)
        assert _rel(dyn.mass_matrix(q), mass) < RTOL
        assert _rel(dyn.gravity(q), gravity) < RTOL
        assert _rel(dyn.bias(q, qd), nle) < RTOL
        assert _rel(dyn.momentum(q, qd), mass @ qd) < RTOL
        # Cᵀq̇ = Ṁq̇ − Cq̇ is the same for every factorisation with Ṁ = C + Cᵀ (Pinocchio's is one).
        assert _rel(dyn.observer_bias(q, qd), coriolis.T @ qd - gravity) < RTOL
        ours = dyn.coriolis_matrix(q, qd)
        assert _rel(ours @ qd, coriolis @ qd) < RTOL
        assert _rel(ours + ours.T, coriolis + coriolis.T) < RTOL


def test_christoffel_skew_symmetry():
    robot = load_robot("ur5")
    dyn = Dynamics(robot)
    rng = np.random.default_rng(3)
    for _ in range(5):
        q, qd = rng.uniform(-3, 3, 6), rng.uniform(-2, 2, 6)
        mdot = dyn.mass_matrix_derivatives(q) @ qd
        skew = mdot - 2 * dyn.coriolis_matrix(q, qd)
        assert np.max(np.abs(skew + skew.T)) < 1e-12 * np.max(np.abs(mdot))
        # Christoffel C gives Cᵀq̇ = ½ q̇ᵀ ∂M/∂q q̇ = ∂T/∂q.
        d = dyn.mass_matrix_derivatives(q)
        half = 0.5 * np.einsum("j,jki,k->i", qd, d, qd)
        assert _rel(dyn.coriolis_matrix(q, qd).T @ qd, half) < RTOL


def _point_mass_2r(m1, m2, d1, d2):
    rows = [dict(a=d1, alpha=0.0, d=0.0, theta=0.0, inertial=Inertial(m1, np.zeros(3), np.zeros((3, 3)))),
            dict(a=d2, alpha=0.0, d=0.0, theta=0.0, inertial=Inertial(m2, np.zeros(3), np.zeros((3, 3))))]
    return robot_from_dh("point-2r", rows, gravity_m_s2=np.array([9.81, 0.0, 0.0]))


def test_paper_closed_form_eq_20_22():
    """The paper's T1, T2 for point masses at the link ends, gravity in the plane (q = 0 hanging)."""
    m1, m2, d1, d2, grav = 0.679, 0.883, 0.30, 0.25, 9.81
    dyn = Dynamics(_point_mass_2r(m1, m2, d1, d2))
    rng = np.random.default_rng(11)
    for _ in range(20):
        q1, q2, v1, v2, a1, a2 = rng.uniform(-2, 2, 6)
        t1 = (((m1 + m2) * d1 ** 2 + m2 * d2 ** 2 + 2 * m2 * d1 * d2 * math.cos(q2)) * a1
              + (m2 * d2 ** 2 + m2 * d1 * d2 * math.cos(q2)) * a2
              - 2 * m2 * d1 * d2 * math.sin(q2) * v1 * v2 - m2 * d1 * d2 * math.sin(q2) * v2 ** 2
              + (m1 + m2) * grav * d1 * math.sin(q1) + m2 * grav * d2 * math.sin(q1 + q2))
        t2 = ((m2 * d2 ** 2 + m2 * d1 * d2 * math.cos(q2)) * a1 + m2 * d2 ** 2 * a2
              + m2 * d1 * d2 * math.sin(q2) * v1 ** 2 + m2 * grav * d2 * math.sin(q1 + q2))
        tau = dyn.inverse_dynamics([q1, q2], [v1, v2], [a1, a2])
        assert tau == pytest.approx([t1, t2], rel=1e-12, abs=1e-12)


def test_forward_inverse_round_trip_and_point_kinematics():
    robot = load_robot("paper-2r")
    dyn = Dynamics(robot)
    q, qd, tau = np.array([0.3, -0.4]), np.array([0.5, 1.0]), np.array([2.0, -1.0])
    qdd = dyn.forward_dynamics(q, qd, tau)
    assert dyn.inverse_dynamics(q, qd, qdd) == pytest.approx(tau, rel=1e-12)
    fk = dyn.point_kinematics(1, [0.15, 0.0, 0.0])
    position, jac = fk(q.tolist())
    assert position == pytest.approx(dyn.point_position(q, 1, [0.15, 0, 0]), abs=1e-12)
    assert jac == pytest.approx(dyn.jacobian(q, 1, [0.15, 0, 0])[:3], abs=1e-12)
    # Planar arm, hanging at q = 0 along +x: the point sits at d1 + 0.15 on x.
    assert dyn.point_position([0.0, 0.0], 1, [0.15, 0, 0]) == pytest.approx([0.45, 0, 0], abs=1e-12)


def test_rejects_wrong_shapes():
    dyn = Dynamics(load_robot("paper-2r"))
    with pytest.raises(ValueError, match="expected \\(2,\\)"):
        dyn.mass_matrix([0.0, 0.0, 0.0])


def _generated(dyn, point, layout):
    """The plant's generated dynamics (``Dynamics.kernel_source``) as plain Python or numpy code."""
    namespace = {"jit": lambda f: f, "_sin": math.sin, "_cos": math.cos}
    if layout == "batch":
        namespace.update(_sin=np.sin, _cos=np.cos)
    exec(dyn.kernel_source(point, layout), namespace)  # noqa: S102 - generated by the code under test
    return namespace


@pytest.mark.parametrize("name", sorted(CASES))
def test_plant_kernel_against_pinocchio_and_the_graph(name):
    """The compiled plant's M, h and contact kinematics: Pinocchio, the DAG evaluated directly,
    the numeric frames, and the batch layout over many states at once."""
    from jointguard.sim import kernels

    robot, urdf = CASES[name]()
    dyn = Dynamics(robot)
    n = robot.n_dof
    point = (n - 2, np.array([0.05, -0.02, 0.1]))
    header = "import math\nfrom jointguard.sim.kernels import jit\n_sin, _cos = math.sin, math.cos\n\n"
    compiled = kernels.load_module(f"test_plant_terms_{name}", header + dyn.kernel_source(point))
    batch = _generated(dyn, point, "batch")
    model = _pinocchio_model(urdf, robot)
    data = model.createData()
    rng = np.random.default_rng(11)
    limits = robot.position_limits()
    qs = rng.uniform(np.maximum(limits[:, 0], -3), np.minimum(limits[:, 1], 3), (20, n))
    qds = rng.uniform(-2, 2, (20, n))
    upper_index = np.triu_indices(n)
    m = len(upper_index[0])
    terms_batch, kin_batch = np.empty((20, m + n)), np.empty((20, 3 + 3 * n))
    batch["plant_terms"](qs, qds, terms_batch)
    batch["contact_kinematics"](qs, kin_batch)
    for k, (q, qd) in enumerate(zip(qs, qds)):
        terms, kin = np.empty(m + n), np.empty(3 + 3 * n)
        compiled.plant_terms(q, qd, terms)
        compiled.contact_kinematics(q, kin)
        values = {**{f"q{i}": q[i] for i in range(n)}, **{f"qd{i}": qd[i] for i in range(n)}}
        upper = [dyn.mass_nodes[i][j] for i, j in zip(*upper_index)]
        np.testing.assert_allclose(terms, dyn.graph.evaluate(upper + dyn.bias_nodes, values), rtol=1e-14, atol=1e-14)
        mass = pin.crba(model, data, q)
        assert _rel(terms[:m], np.triu(mass)[upper_index]) < RTOL
        assert _rel(terms[m:], pin.nonLinearEffects(model, data, q, qd)) < RTOL
        assert _rel(kin[:3], dyn.point_position(q, *point)) < RTOL
        assert _rel(kin[3:].reshape(3, n), dyn.jacobian(q, *point)[:3]) < RTOL
        np.testing.assert_allclose(terms_batch[k], terms, rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(kin_batch[k], kin, rtol=1e-14, atol=1e-14)


def test_numeric_api_is_the_graph_evaluated():
    """mass_matrix, gravity, observer_terms, plant_terms (compiled) = the DAG evaluated in Python."""
    robot = load_robot("ur5")
    dyn = Dynamics(robot)
    rng = np.random.default_rng(4)
    for _ in range(5):
        q, qd = rng.uniform(-2, 2, 6), rng.uniform(-2, 2, 6)
        values = {**{f"q{i}": q[i] for i in range(6)}, **{f"qd{i}": qd[i] for i in range(6)}}
        p, beta = dyn.observer_terms(q, qd)
        np.testing.assert_allclose(p, dyn.graph.evaluate(dyn.momentum_nodes, values), rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(beta, dyn.graph.evaluate(dyn.observer_bias_nodes, values), rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(dyn.gravity(q), dyn.graph.evaluate(dyn.gravity_nodes, values), rtol=1e-14,
                                   atol=1e-14)
        mass = np.array(dyn.graph.evaluate([dyn.mass_nodes[i][j] for i in range(6) for j in range(6)], values))
        np.testing.assert_allclose(dyn.mass_matrix(q), mass.reshape(6, 6), rtol=1e-14, atol=1e-14)
        mass_2, bias = dyn.plant_terms(q, qd)
        np.testing.assert_array_equal(mass_2, dyn.mass_matrix(q))
        np.testing.assert_allclose(bias, dyn.graph.evaluate(dyn.bias_nodes, values), rtol=1e-14, atol=1e-14)
