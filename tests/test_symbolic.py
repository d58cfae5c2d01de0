"""sim.symbolic: folding, CSE, derivatives and compiled code against closed forms."""

import math

import pytest

from jointguard.sim.symbolic import Graph


def test_folding_and_common_subexpressions():
    g = Graph()
    x, y = g.var("x"), g.var("y")
    assert (x * 1.0) is x and (x + 0.0) is x and (x * 0.0) is g.zero and (x - x) is g.zero
    assert (x * y) is (y * x)                         # hash-consed, commutative
    assert (2.0 * g.const(3.0)).value == 6.0


def test_gradient_and_jvp_match_closed_form():
    g = Graph()
    x, y = g.var("x"), g.var("y")
    f = g.sin(x) * y * y + g.cos(x * y)
    dfx, dfy = g.grad(f, [x, y])
    values = {"x": 0.7, "y": -1.3}
    fx = math.cos(0.7) * 1.69 - math.sin(0.7 * -1.3) * -1.3
    fy = 2 * math.sin(0.7) * -1.3 - math.sin(0.7 * -1.3) * 0.7
    assert g.evaluate([dfx, dfy], values) == pytest.approx([fx, fy], rel=1e-12)
    (jx,) = g.jvp([f], {x: g.one})
    assert g.evaluate([jx], values)[0] == pytest.approx(fx, rel=1e-12)
    compiled = g.compile([f, dfx, dfy], [["x", "y"]])
    assert compiled([0.7, -1.3]) == pytest.approx(g.evaluate([f, dfx, dfy], values), rel=1e-15)


def test_compile_rejects_unknown_variables():
    g = Graph()
    with pytest.raises(ValueError, match="not among the inputs"):
        g.compile([g.var("z") * 2.0], [["x"]])


def test_source_layouts_agree_to_the_last_bit():
    """list, array (numba's form) and batch (numpy over a leading axis) perform the same operations."""
    import numpy as np

    g = Graph()
    x, y = g.var("x"), g.var("y")
    outputs = [g.sin(x) * y * y + g.cos(x * y), g.const(2.5), x, y - g.cos(y) * x]
    namespace = {"_sin": math.sin, "_cos": math.cos}
    exec(g.source(outputs, [["x"], ["y"]], "as_list", "list"), namespace)
    exec(g.source(outputs, [["x"], ["y"]], "as_array", "array"), namespace)
    batch_namespace = {"_sin": np.sin, "_cos": np.cos}
    exec(g.source(outputs, [["x"], ["y"]], "as_batch", "batch"), batch_namespace)
    rng = np.random.default_rng(1)
    xs, ys = rng.uniform(-3, 3, (50, 1)), rng.uniform(-3, 3, (50, 1))
    batch = np.empty((50, len(outputs)))
    batch_namespace["as_batch"](xs, ys, batch)
    for k in range(50):
        row = np.empty(len(outputs))
        namespace["as_array"](xs[k], ys[k], row)
        expected = namespace["as_list"](xs[k].tolist(), ys[k].tolist())
        assert row.tolist() == expected
        # numpy's sin/cos may differ from the C library's in the last bit
        np.testing.assert_allclose(batch[k], expected, rtol=1e-15, atol=1e-15)
    assert g.evaluate(outputs, {"x": float(xs[0, 0]), "y": float(ys[0, 0])}) == namespace["as_list"](
        xs[0].tolist(), ys[0].tolist())


def test_source_rejects_an_unknown_layout():
    g = Graph()
    with pytest.raises(ValueError, match="layout 'simd'; expected one of"):
        g.source([g.var("x")], [["x"]], layout="simd")
