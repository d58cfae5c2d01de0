"""sim.plant: true friction, integration accuracy, current loop, contacts and faults."""

import math

import numpy as np
import pytest

from jointguard.sim.contact import BodyRegion, Sheet, TorqueLoss
from jointguard.sim.dynamics import Dynamics
from jointguard.sim.plant import Plant, PlantConfig
from jointguard.sim.robot import load_robot


@pytest.fixture(scope="module")
def paper():
    robot = load_robot("paper-2r")
    return robot, Dynamics(robot)


def test_true_friction_is_the_friction_model_plus_ripple(paper):
    robot, dyn = paper
    plant = Plant(robot, dyn, [0.0, 0.0])
    rng = np.random.default_rng(5)
    for _ in range(200):
        v = rng.choice([0.0, 1e-4, -1e-4]) if rng.random() < 0.3 else rng.uniform(-2, 2)
        v2, q, applied = rng.uniform(-2, 2), rng.uniform(-2, 2, 2), rng.uniform(-3, 3, 2)
        expected, stuck = plant.friction.stiction_torque(np.array([v, v2]), applied)
        sliding = np.abs([v, v2]) > plant.friction.zero_velocity_band_rad_s     # ripple only while sliding
        ripple = np.where(sliding, np.array(plant._ripple) * np.sin(2 * q) * np.sign([v, v2]), 0.0)
        for j, vel in enumerate((v, v2)):
            got, got_stuck = plant.joint_friction_nm(j, vel, q[j], applied[j])
            assert got == pytest.approx(expected[j] + ripple[j], abs=1e-12)
            assert got_stuck == bool(stuck[j])


def test_true_friction_differs_from_the_nominal_model(paper):
    robot, dyn = paper
    plant = Plant(robot, dyn, [0.0, 0.0])
    nominal = np.array([j.friction.coulomb_nm for j in robot.joints])
    assert not np.allclose(plant.friction.coulomb_nm, nominal)
    assert plant.friction.kind == "stribeck"


def test_frictionless_pendulum_conserves_energy(paper):
    """Integration error: energy of the unforced, frictionless arm drifts < 0.1 % in 2 s at 10 kHz."""
    robot, dyn = paper
    config = PlantConfig(friction_scale=(0.0, 0.0, 0.0), ripple_fraction=0.0)
    plant = Plant(robot, dyn, [1.0, -0.5], config)
    plant.current_a = np.zeros(2)

    def energy():
        q, qd = np.array(plant.q), np.array(plant.qd)
        kinetic = 0.5 * qd @ dyn.mass_matrix(q) @ qd
        potential = -sum(np.dot(robot.gravity_m_s2, dyn.point_position(q, i, j.link.com_m)) * j.link.mass_kg
                         for i, j in enumerate(robot.joints))
        return kinetic + potential

    start = energy()
    swing = 0.0
    for _ in range(20000):
        plant.step([0.0, 0.0])
        swing = max(swing, abs(plant.qd[0]))
    assert swing > 1.0                        # it really swung
    assert abs(energy() - start) < 1e-3 * abs(start)


def test_current_loop_first_order(paper):
    robot, dyn = paper
    plant = Plant(robot, dyn, [0.0, 0.0])
    steps = int(round(1 / (2 * math.pi * plant.config.current_bandwidth_hz) / plant.config.step_s))
    for _ in range(steps):
        plant.step([1.0, 1.0])
    # one time constant: 1 − e^{−1} of the step (±1 step of discretization)
    assert plant.current_a[0] == pytest.approx(1 - math.exp(-1), abs=0.05)
    for _ in range(200):
        plant.step([100.0, -100.0])
    assert plant.current_a == pytest.approx([robot.joints[0].current_limit_a, -robot.joints[1].current_limit_a], rel=1e-3)


def test_torque_loss_scales_the_motor_torque(paper):
    robot, dyn = paper
    config = PlantConfig(friction_scale=(0.0, 0.0, 0.0), ripple_fraction=0.0)
    healthy = Plant(robot, dyn, [0.0, 0.0], config)
    faulty = Plant(robot, dyn, [0.0, 0.0], config, faults=(TorqueLoss(1, 0.5, 0.0),))
    for plant in (healthy, faulty):
        plant.current_a = [0.0, 2.0]
        plant.step([0.0, 2.0])
    # From rest at q = 0 (no gravity torque on joint 2 when hanging), q̈ ∝ the motor torque.
    assert faulty.qd[1] == pytest.approx(0.5 * healthy.qd[1], rel=1e-9)


def test_sheet_tears_above_breaking_force(paper):
    robot, dyn = paper
    sheet = Sheet(link_index=1, point_m=np.array([0.15, 0, 0]), plane_point_m=np.array([0.45, 0.0, 0.0]),
                  normal=np.array([0.0, -1.0, 0.0]), stiffness_n_m=500.0, breaking_force_n=5.0)
    f = sheet.force_n(0.0, np.array([0.45, 0.005, 0.0]), np.zeros(3), 1e-4)
    assert f == pytest.approx([0, -2.5, 0])
    assert not sheet.torn
    assert np.all(sheet.force_n(0.1, np.array([0.45, 0.02, 0.0]), np.zeros(3), 1e-4) == 0)
    assert sheet.torn and sheet.torn_at_s == 0.1
    assert np.all(sheet.force_n(0.2, np.array([0.45, 0.001, 0.0]), np.zeros(3), 1e-4) == 0)


_KINEMATICS = {}


def _kinematics(dyn, contact):
    key = (id(dyn), contact.link_index, tuple(contact.point_m))
    if key not in _KINEMATICS:
        _KINEMATICS[key] = dyn.point_kinematics(contact.link_index, contact.point_m)
    return _KINEMATICS[key]


def _reference_step(plant, q, qd, current, t, command, contact=None):
    """One plant step by the per-step numpy algorithm the compiled integrator replaced (8b66834):
    M and h from the graph's pure-Python evaluation, friction from ``FrictionModel.stiction_torque``
    plus the ripple, ``np.linalg.solve``.  Returns (q, qd, current, t, tau_ext)."""
    robot, dyn, config = plant.robot, plant.dynamics, plant.config
    n, dt = robot.n_dof, config.step_s
    limit = np.array([j.current_limit_a for j in robot.joints])
    command = np.clip(np.asarray(command, dtype=float), -limit, limit)
    current = current + plant._alpha * (command - current)
    gain = np.ones(n)
    for fault in plant.faults:
        if isinstance(fault, TorqueLoss) and t >= fault.onset_s:
            gain[fault.joint] = 1.0 - fault.alpha
    values = {**{f"q{i}": q[i] for i in range(n)}, **{f"qd{i}": qd[i] for i in range(n)}}
    mass = np.array(dyn.graph.evaluate([dyn.mass_nodes[i][j] for i in range(n) for j in range(n)], values))
    mass = mass.reshape(n, n)
    bias = np.array(dyn.graph.evaluate(dyn.bias_nodes, values))
    tau_ext = np.zeros(n)
    if contact is not None:
        position, jac = _kinematics(dyn, contact)(list(q))
        depth = -float(contact.normal @ (position - contact.plane_point_m))
        if contact.first_contact_s is not None or depth > 0.0:
            tau_ext = jac.T @ contact.force_n(t, position, jac @ qd, dt)
    applied = robot.torque_per_amp() * current * gain + tau_ext - bias
    friction, stuck = plant.friction.stiction_torque(qd, applied)
    sliding = np.abs(qd) > plant.friction.zero_velocity_band_rad_s
    friction = friction + np.where(sliding, np.array(plant._ripple) * np.sin(2 * q) * np.sign(qd), 0.0)
    qdd = np.linalg.solve(mass, applied - friction)
    qd = np.where(stuck, 0.0, qd + qdd * dt)
    return q + qd * dt, qd, current, t + dt, tau_ext


@pytest.mark.parametrize("name", ["paper-2r", "ur5"])
def test_compiled_steps_match_the_reference_algorithm(name):
    """advance(10) = ten reference steps within float rounding, through stiction, slip and a fault."""
    robot = load_robot(name)
    dyn = Dynamics(robot)
    n = robot.n_dof
    rng = np.random.default_rng(3)
    q0 = rng.uniform(-1, 1, n)
    plant = Plant(robot, dyn, q0, faults=(TorqueLoss(n - 1, 0.4, 0.0105),))
    q, qd, current, t = q0.copy(), np.zeros(n), np.zeros(n), 0.0
    limit = np.array([j.current_limit_a for j in robot.joints])
    for tick in range(40):
        command = rng.uniform(-1.2, 1.2, n) * limit           # beyond the limit now and then: clamped
        q_steps, t_steps = plant.advance(command, 10)
        for s in range(10):
            q, qd, current, t, _ = _reference_step(plant, q, qd, current, t, command)
            np.testing.assert_allclose(q_steps[s], q, rtol=1e-12, atol=1e-12)
            assert t_steps[s] == t
        np.testing.assert_allclose(plant.qd, qd, rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(plant.current_a, current, rtol=1e-15)
    assert np.any(np.abs(qd) > 0.1)                           # it moved


@pytest.mark.parametrize("kind", ["sheet", "hand"])
def test_contact_steps_match_the_reference_algorithm(paper, kind):
    """A sheet (force only while penetrated) or a hand (a mass that keeps moving after the touch)
    in the path: the kernel hands those steps to the Python contact model."""
    robot, dyn = paper
    point = np.array([0.15, 0.0, 0.0])
    q0, command = np.array([0.3, 0.2]), np.array([2.0, 1.0])
    free = Plant(robot, dyn, q0)
    free.advance(command, 1000)                               # where the point is after 0.1 s: the plane
    position, jac = dyn.point_kinematics(1, point)(free.q)
    velocity = jac @ np.array(free.qd)

    def sheet():
        common = dict(link_index=1, point_m=point, plane_point_m=position, normal=-velocity / np.linalg.norm(velocity))
        if kind == "hand":
            return BodyRegion(stiffness_n_m=75_000.0, damping_n_s_m=20.0, body_mass_kg=0.6, **common)
        return Sheet(stiffness_n_m=2000.0, damping_n_s_m=2.0, breaking_force_n=15.0, **common)

    plant, reference = Plant(robot, dyn, q0, contact=sheet()), sheet()
    q, qd, current, t = q0.copy(), np.zeros(2), np.zeros(2), 0.0
    peak = 0.0
    for _ in range(160):
        q_steps, _ = plant.advance(command, 10)
        for s in range(10):
            q, qd, current, t, tau_ext = _reference_step(plant, q, qd, current, t, command, reference)
            np.testing.assert_allclose(q_steps[s], q, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(plant.tau_ext_nm, tau_ext, rtol=1e-9, atol=1e-12)
        peak = max(peak, plant.contact_force_n)
    assert reference.first_contact_s is not None and plant.contact.first_contact_s == reference.first_contact_s
    assert plant.contact.peak_force_n == pytest.approx(reference.peak_force_n, rel=1e-9)
    assert peak > 1.0


def test_step_is_advance_by_one(paper):
    robot, dyn = paper
    one, many = Plant(robot, dyn, [0.4, -0.2]), Plant(robot, dyn, [0.4, -0.2])
    for _ in range(10):
        one.step([1.0, -0.5])
    many.advance([1.0, -0.5], 10)
    assert one.q == many.q and one.qd == many.qd and one.t_s == many.t_s


_INTERPRETED = """
import numpy as np
from jointguard.sim import kernels
from jointguard.sim.dynamics import Dynamics
from jointguard.sim.plant import Plant
from jointguard.sim.robot import load_robot
assert not kernels.JIT_ENABLED
robot = load_robot("ur5")
plant = Plant(robot, Dynamics(robot), [0.3, -1.0, 1.2, -0.5, 0.4, 0.1])
for k in range(50):
    plant.advance(np.full(6, 0.2 * np.sin(k)), 10)
print(repr(plant.q + plant.qd))
"""


def test_interpreted_kernels_give_the_compiled_results():
    """JOINTGUARD_NO_JIT=1 runs the same generated source as Python: the same numbers, bit for bit."""
    import os
    import subprocess
    import sys

    robot = load_robot("ur5")
    plant = Plant(robot, Dynamics(robot), [0.3, -1.0, 1.2, -0.5, 0.4, 0.1])
    for k in range(50):
        plant.advance(np.full(6, 0.2 * np.sin(k)), 10)
    result = subprocess.run([sys.executable, "-c", _INTERPRETED], capture_output=True, text=True, check=True,
                            env={**os.environ, "JOINTGUARD_NO_JIT": "1"})
    assert eval(result.stdout.strip()) == plant.q + plant.qd  # noqa: S307 - our own repr of floats


def test_compiled_clamp_is_numpys(paper):
    """Plant.advance clamps a float array command with ``_clamp`` (compiled, in
    ``integrate_packed``), a list with numpy's ``minimum(maximum(·))``: the same commands (NaN
    stays NaN), the same motion, with and without a contact."""
    from jointguard.sim.plant import _clamp
    robot, dyn = paper
    limit = np.array([j.current_limit_a for j in robot.joints])
    rng = np.random.default_rng(2)
    for k in range(200):
        command = rng.normal(0.0, 2.0, 2) * limit
        if k % 3:                     # edge values on one joint
            command[k % 2] = [np.nan, np.inf, -np.inf, limit[k % 2], -limit[k % 2], 0.0, -0.0][k % 7]
        out = np.empty(2)
        assert _clamp(command, limit, out)
        np.testing.assert_array_equal(out, np.minimum(np.maximum(command, -limit), limit))
    assert not _clamp(np.zeros(3), limit, np.empty(2))
    for contact in (None, "sheet"):
        plants = []
        for _ in range(2):
            sheet = (Sheet(stiffness_n_m=2000.0, damping_n_s_m=2.0, breaking_force_n=1e9, link_index=1,
                           point_m=np.array([0.15, 0.0, 0.0]), plane_point_m=np.array([0.2, 0.05, 0.0]),
                           normal=np.array([-1.0, 0.0, 0.0])) if contact else None)
            plants.append(Plant(robot, dyn, [0.4, -0.2], contact=sheet))
        compiled, numpy_ = plants
        for k in range(100):
            command = 3.0 * limit * np.sin([0.1 * k, 0.17 * k])
            assert np.array_equal(compiled.advance(command, 10)[0], numpy_.advance(command.tolist(), 10)[0])
            assert np.array_equal(compiled.tau_ext_nm, numpy_.tau_ext_nm)
        assert compiled.q == numpy_.q and compiled.qd == numpy_.qd
        assert np.array_equal(compiled.current_a, numpy_.current_a)
        assert contact is None or compiled.contact.first_contact_s is not None      # the contact steps ran


def test_packed_integrator_is_the_integrator(paper):
    """``integrate_packed`` (one buffer for the constants) steps as ``integrate`` given them one by
    one, bit for bit, through a torque-loss fault's onset."""
    robot, dyn = paper
    packed = Plant(robot, dyn, [0.4, -0.2], faults=(TorqueLoss(1, 0.5, 0.05),))
    plain = Plant(robot, dyn, [0.4, -0.2], faults=(TorqueLoss(1, 0.5, 0.05),))
    state = plain._state.copy()
    scratch, lower = np.zeros_like(plain._scratch), np.zeros_like(plain._lower)
    for k in range(100):
        command = np.array([2.0 * np.sin(0.1 * k), -1.5])
        q_steps, t_steps = packed.advance(command, 10)
        mine_q, mine_t = np.empty((10, 2)), np.empty(10)
        clamped = np.minimum(np.maximum(command, -plain._limit), plain._limit)
        plain._kernel.integrate(state, clamped, np.zeros(2), 10, plain.config.step_s, plain._alpha,
                                plain._kt.copy(), plain._friction_table.copy(), plain._faults.copy(),
                                np.zeros(7), mine_q, mine_t, scratch, lower)
        assert np.array_equal(q_steps, mine_q) and np.array_equal(t_steps, mine_t)
    assert np.array_equal(packed._state, state) and packed._state[1].any()          # it moved


def test_hall_offset_of_sensor_faults(paper):
    """hall_voltage_offset_v: the same zeros every call without a SensorOffset fault; with one,
    its offset from its onset (and from a new onset given by start_faults)."""
    from jointguard.sim.contact import SensorOffset
    robot, dyn = paper
    plain = Plant(robot, dyn, [0.4, -0.2], faults=(TorqueLoss(1, 0.5, 0.0),))
    assert plain.hall_voltage_offset_v() is plain.hall_voltage_offset_v() and not plain.hall_voltage_offset_v().any()
    plant = Plant(robot, dyn, [0.4, -0.2], faults=(SensorOffset(0, 0.1, 0.0015), SensorOffset(0, 0.05, 0.0025)))
    seen = []
    for _ in range(4):
        seen.append(plant.hall_voltage_offset_v().tolist())
        plant.advance([0.0, 0.0], 10)
    assert seen == [[0.0, 0.0], [0.0, 0.0], [0.1, 0.0], [0.1 + 0.05, 0.0]]
    plant.start_faults(1.0)
    assert plant.hall_voltage_offset_v().tolist() == [0.0, 0.0]
