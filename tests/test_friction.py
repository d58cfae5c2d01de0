"""Friction models: closed-form values, v = 0 behaviour, continuity, monotonicity, perturbation."""

import math

import numpy as np
import pytest

from jointguard.sim.friction import FrictionModel
from jointguard.sim.robot import load_robot


@pytest.fixture(scope="module")
def robot():
    return load_robot("paper-2r")


def model(kind, **kw):
    """Two joints with round numbers, so closed forms are easy to write down."""
    base = dict(static_nm=[1.6, 1.1], coulomb_nm=[1.2, 0.8], viscous_nm_s_rad=[1.5, 1.0],
                stribeck_velocity_rad_s=[0.05, 0.1], sigmoid_amplitude_nm=[2.4, 1.6],
                sigmoid_steepness_s_rad=[60.0, 30.0], sigmoid_offset_rad_s=[0.0, 0.02],
                zero_velocity_band_rad_s=[1e-3, 1e-3])
    base.update(kw)
    return FrictionModel(kind=kind, **base)


def test_from_robot_reads_the_description(robot):
    f = FrictionModel.from_robot(robot, "stribeck")
    assert f.n == 2 and f.kind == "stribeck"
    np.testing.assert_array_equal(f.coulomb_nm, [j.friction.coulomb_nm for j in robot.joints])
    np.testing.assert_array_equal(f.static_nm, [1.6, 1.1])


def test_paper_model_closed_form():
    f = model("paper")
    v = np.array([0.4, -2.0])
    np.testing.assert_allclose(f.torque(v), [1.2 + 1.5 * 0.4, -0.8 - 1.0 * 2.0], rtol=0, atol=1e-15)


def test_stribeck_closed_form_and_limits():
    f = model("stribeck")
    v = np.array([0.03, -0.25])
    expect = [(1.2 + 0.4 * math.exp(-(0.03 / 0.05) ** 2)) + 1.5 * 0.03,
              -(0.8 + 0.3 * math.exp(-(0.25 / 0.1) ** 2)) - 1.0 * 0.25]
    np.testing.assert_allclose(f.torque(v), expect, rtol=1e-14)
    # just outside the band the level is the static torque; far out it is Coulomb + viscous
    np.testing.assert_allclose(f.torque([1.0001e-3, -1.0001e-3]), [1.6, -1.1], atol=2e-3)
    np.testing.assert_allclose(f.torque([5.0, 5.0]), [1.2 + 7.5, 0.8 + 5.0], rtol=1e-12)


def test_sigmoid_closed_form_zero_at_rest_and_asymptotes():
    f = model("sigmoid", sigmoid_viscous=False)
    v = np.array([0.02, -0.05])
    logistic = lambda x: 1 / (1 + math.exp(-x))
    expect = [2.4 * (logistic(60 * 0.02) - 0.5),
              1.6 * (logistic(30 * (-0.05 + 0.02)) - logistic(30 * 0.02))]
    np.testing.assert_allclose(f.torque(v), expect, rtol=1e-13)
    np.testing.assert_array_equal(f.torque([0.0, 0.0]), [0.0, 0.0])
    # φ = 0: ±A/2; φ ≠ 0: A − A/(1+e^{−αφ}) and −A/(1+e^{−αφ})
    high = f.torque([1e3, 1e3])
    low = f.torque([-1e3, -1e3])
    np.testing.assert_allclose(high, [1.2, 1.6 - 1.6 * logistic(0.6)], rtol=1e-12)
    np.testing.assert_allclose(low, [-1.2, -1.6 * logistic(0.6)], rtol=1e-12)
    with_viscous = model("sigmoid")
    np.testing.assert_allclose(with_viscous.torque(v) - f.torque(v), [1.5 * 0.02, -1.0 * 0.05], rtol=1e-12)


def test_no_overflow_for_extreme_sigmoid_arguments():
    f = model("sigmoid", sigmoid_steepness_s_rad=[1e6, 1e6])
    with np.errstate(all="raise"):
        out = f.torque([1e3, -1e3])
    assert np.all(np.isfinite(out))


@pytest.mark.parametrize("kind", ["paper", "stribeck"])
def test_observer_model_is_zero_inside_the_band(kind):
    f = model(kind)
    np.testing.assert_array_equal(f.torque([0.0, 0.0]), [0.0, 0.0])
    np.testing.assert_array_equal(f.torque([0.9e-3, -1e-3])[:1], [0.0])   # |v| <= band is "at rest"
    inside = f.torque([-1e-3, 1e-3])
    np.testing.assert_array_equal(inside, [0.0, 0.0])


def test_tanh_rest_is_continuous_through_zero():
    f = model("stribeck", rest="tanh")
    v = np.linspace(-0.01, 0.01, 20001)
    values = f.torque(np.column_stack([v, v]))
    assert values[10000, 0] == 0.0
    # largest step between neighbours at dv = 1e-6: bounded by the slope static/band = 1600 N·m·s/rad
    assert np.max(np.abs(np.diff(values[:, 0]))) < 1.7e-3


@pytest.mark.parametrize("kind", ["paper", "stribeck", "sigmoid"])
def test_odd_symmetry_without_offset(kind):
    f = model(kind, sigmoid_offset_rad_s=[0.0, 0.0])
    v = np.column_stack([np.linspace(-3, 3, 601)] * 2)
    np.testing.assert_allclose(f.torque(v), -f.torque(-v), atol=1e-14)


@pytest.mark.parametrize("kind", ["paper", "sigmoid"])
def test_monotone_in_velocity(kind):
    f = model(kind)
    v = np.linspace(-3, 3, 60001)
    values = f.torque(np.column_stack([v, v]))
    assert np.all(np.diff(values, axis=0) >= -1e-12)


def test_stribeck_dips_from_static_to_coulomb():
    f = model("stribeck", viscous_nm_s_rad=[0.0, 0.0])
    v = np.linspace(2e-3, 1.0, 5000)
    values = f.torque(np.column_stack([v, v]))[:, 0]
    assert np.all(np.diff(values) <= 1e-15)          # decreasing without viscous friction
    assert values[0] == pytest.approx(1.6, abs=1e-3) and values[-1] == pytest.approx(1.2, abs=1e-12)


@pytest.mark.parametrize("kind", ["paper", "stribeck", "sigmoid"])
def test_continuous_away_from_zero(kind):
    f = model(kind)
    v = np.linspace(0.01, 3.0, 300001)
    values = f.torque(np.column_stack([v, -v]))
    # dv = 1e-5: steepest slope is the sigmoid's A·α/4 = 36 N·m·s/rad
    assert np.max(np.abs(np.diff(values, axis=0))) < 4e-4


def test_batches_broadcast_over_leading_axes():
    f = model("paper")
    v = np.random.default_rng(0).normal(size=(4, 5, 2))
    out = f.torque(v)
    assert out.shape == (4, 5, 2)
    np.testing.assert_array_equal(out[2, 3], f.torque(v[2, 3]))


def test_stiction_balances_applied_torque_up_to_break_away():
    f = model("paper")
    friction, stuck = f.stiction_torque([0.0, 0.0], [1.0, -0.5])
    np.testing.assert_array_equal(friction, [1.0, -0.5])
    np.testing.assert_array_equal(stuck, [True, True])
    friction, stuck = f.stiction_torque([0.0, 5e-4], [2.0, -3.0])        # above τ_s: breaks away
    np.testing.assert_array_equal(friction, [1.6, -1.1])
    np.testing.assert_array_equal(stuck, [False, False])
    friction, stuck = f.stiction_torque([0.5, -0.5], [0.1, 0.1])         # sliding: no stiction
    np.testing.assert_allclose(friction, f.torque([0.5, -0.5]))
    assert not stuck.any()


def test_break_away_without_static_value_is_coulomb_and_sigmoid_has_none():
    f = model("paper", static_nm=[0.0, 0.0])
    np.testing.assert_array_equal(f.break_away_nm, [1.2, 0.8])
    s = model("sigmoid")
    friction, stuck = s.stiction_torque([0.0, 0.0], [0.3, -0.3])
    np.testing.assert_array_equal(friction, [0.0, 0.0])
    assert not stuck.any()


def test_perturbed_true_friction_differs_and_keeps_the_original():
    f = model("paper")
    true = f.perturbed(scale_coulomb=[1.2, 0.9], scale_viscous=0.8, kind="stribeck")
    assert true.kind == "stribeck" and f.kind == "paper"
    np.testing.assert_allclose(true.coulomb_nm, [1.44, 0.72])
    np.testing.assert_allclose(true.viscous_nm_s_rad, [1.2, 0.8])
    np.testing.assert_array_equal(f.coulomb_nm, [1.2, 0.8])
    assert not np.allclose(true.torque([0.5, 0.5]), f.torque([0.5, 0.5]))


@pytest.mark.parametrize("change, message", [
    (dict(kind="dahl"), "friction kind"),
    (dict(rest="smooth"), "rest behaviour"),
    (dict(coulomb_nm=[-1.0, 0.8]), "coulomb_nm"),
    (dict(stribeck_velocity_rad_s=[0.0, 0.1]), "stribeck_velocity_rad_s"),
    (dict(viscous_nm_s_rad=[1.0, 2.0, 3.0]), "viscous_nm_s_rad"),
    (dict(static_nm=[np.nan, 1.0]), "static_nm"),
])
def test_invalid_parameters_name_the_value(change, message):
    kind = change.pop("kind", "paper")
    with pytest.raises(ValueError, match=message):
        model(kind, **change)


def test_invalid_velocity_shape_or_nan():
    f = model("paper")
    with pytest.raises(ValueError, match="shape"):
        f.torque([0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="non-finite"):
        f.torque([np.nan, 0.2])
    with pytest.raises(ValueError, match="applied torque"):
        f.stiction_torque([0.0, 0.0], [1.0])


def _numpy_reference(f, v, applied):
    """The models written with numpy ufuncs (the implementation the compiled kernel replaced)."""
    band = f.zero_velocity_band_rad_s
    viscous = f.viscous_nm_s_rad * v
    if f.kind == "sigmoid":
        def logistic(x):
            e = np.exp(-np.minimum(np.abs(x), 700.0))
            return np.where(x >= 0, 1.0 / (1.0 + e), e / (1.0 + e))
        curve = f.sigmoid_amplitude_nm * (logistic(f.sigmoid_steepness_s_rad * (v + f.sigmoid_offset_rad_s))
                                          - logistic(f.sigmoid_steepness_s_rad * f.sigmoid_offset_rad_s))
        sliding = curve + viscous if f.sigmoid_viscous else curve
    else:
        if f.rest == "tanh":
            sign = np.where(band > 0, np.tanh(v / np.where(band > 0, band, 1.0)), np.sign(v))
        else:
            sign = np.where(np.abs(v) <= band, 0.0, np.sign(v))
        if f.kind == "paper":
            sliding = f.coulomb_nm * sign + viscous
        else:
            decay = np.exp(-np.minimum((v / f.stribeck_velocity_rad_s) ** 2, 700.0))
            sliding = (f.coulomb_nm + (f.static_nm - f.coulomb_nm) * decay) * sign + viscous
        if f.rest == "zero":
            sliding = np.where(np.abs(v) <= band, 0.0, sliding)
    at_rest = np.abs(v) <= band
    limit = f.break_away_nm
    stuck = at_rest & (np.abs(applied) < limit)
    breaking = at_rest & ~stuck & (limit > 0)
    return sliding, np.where(stuck, applied, np.where(breaking, limit * np.sign(applied), sliding)), stuck


@pytest.mark.parametrize("kind", ["paper", "stribeck", "sigmoid"])
@pytest.mark.parametrize("rest", ["zero", "tanh"])
def test_compiled_models_match_the_numpy_formulas(kind, rest):
    f = model(kind).perturbed(rest=rest, sigmoid_offset_shift_rad_s=0.01)
    rng = np.random.default_rng(2)
    v = rng.normal(scale=0.5, size=(3, 200, 2))
    v[:, :40] = rng.choice([0.0, 1e-4, -1e-4, 5e-4], size=(3, 40, 2))     # inside and at the band
    applied = rng.uniform(-3, 3, size=v.shape)
    applied[0, :5] = 0.0
    sliding, friction, stuck = _numpy_reference(f, v, applied)
    np.testing.assert_allclose(f.torque(v), sliding, rtol=1e-14, atol=1e-15)
    got, got_stuck = f.stiction_torque(v, applied)
    np.testing.assert_allclose(got, friction, rtol=1e-14, atol=1e-15)
    np.testing.assert_array_equal(got_stuck, stuck)
    assert got.shape == v.shape and got_stuck.dtype == bool
