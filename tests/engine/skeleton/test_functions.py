"""OpenSim functions against independent computations (numpy / scipy)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.interpolate import CubicSpline

from intus.engine.errors import ModelError
from intus.engine.skeleton.functions import (Constant, LinearFunction, MultiplierFunction, NaturalCubicSpline,
                                       PiecewiseLinearFunction, PolynomialFunction, SimmSpline)


def fmm_reference(x: np.ndarray, y: np.ndarray) -> CubicSpline:
    """The Forsythe-Malcolm-Moler spline built independently: solve the full system for the
    knot second derivatives M with end conditions s''' = third derivative of the cubic through
    the 4 end knots (6 * third divided difference), then let scipy build the cubic spline with
    those end second derivatives."""
    n = len(x)
    h = np.diff(x)
    a = np.zeros((n, n))
    r = np.zeros(n)
    for i in range(1, n - 1):
        a[i, i - 1], a[i, i], a[i, i + 1] = h[i - 1], 2 * (h[i - 1] + h[i]), h[i]
        r[i] = 6 * ((y[i + 1] - y[i]) / h[i] - (y[i] - y[i - 1]) / h[i - 1])

    def dd3(xs, ys):
        c = np.polyfit(xs - xs[0], ys, 3)  # exact cubic through 4 points
        return 6 * c[0]  # its third derivative
    a[0, 0], a[0, 1] = -1 / h[0], 1 / h[0]
    r[0] = dd3(x[:4], y[:4])
    a[-1, -2], a[-1, -1] = -1 / h[-1], 1 / h[-1]
    r[-1] = dd3(x[-4:], y[-4:])
    m = np.linalg.solve(a, r)
    return CubicSpline(x, y, bc_type=((2, m[0]), (2, m[-1])))


def test_constant_linear_polynomial_multiplier():
    x = np.linspace(-2, 3, 11)
    assert np.allclose(Constant(0.7)(x), 0.7)
    assert np.allclose(LinearFunction(-1.5, 0.25)(x), -1.5 * x + 0.25)
    coef = (2.0, -3.0, 0.5, 4.0)  # decreasing powers, as Simbody's Polynomial
    assert np.allclose(PolynomialFunction(coef)(x), 2 * x ** 3 - 3 * x ** 2 + 0.5 * x + 4)
    assert np.allclose(PolynomialFunction(coef)(x), np.polyval(coef, x))
    assert np.allclose(MultiplierFunction(LinearFunction(2.0, 1.0), -3.0)(x), -3 * (2 * x + 1))
    t = torch.tensor(x, dtype=torch.float32)
    out = LinearFunction(2.0, 1.0).torch(t)
    assert out.dtype == torch.float32 and torch.allclose(out, 2 * t + 1)


def test_simm_spline_is_the_fmm_spline_not_the_natural_one():
    rng = np.random.default_rng(3)
    x = np.cumsum(rng.uniform(0.1, 0.4, 9))
    y = rng.normal(size=9)
    s = SimmSpline(tuple(x), tuple(y))
    t = np.linspace(x[0], x[-1], 500)
    assert np.allclose(s(t), fmm_reference(x, y)(t), atol=1e-12)
    assert np.allclose(s(x), y, atol=1e-14)
    natural = CubicSpline(x, y, bc_type="natural")
    assert np.abs(s(t) - natural(t)).max() > 1e-3
    # FMM end conditions reproduce any cubic exactly (a natural spline does not)
    cub = np.array([0.3, -1.2, 0.5, 2.0])
    sc = SimmSpline(tuple(x), tuple(np.polyval(cub, x)))
    assert np.allclose(sc(t), np.polyval(cub, t), atol=1e-10)


def test_simm_spline_extrapolates_linearly_and_small_cases():
    x = np.array([0.0, 0.5, 1.2, 2.0, 2.1])
    y = np.array([0.0, 0.4, -0.3, 0.2, 0.25])
    s = SimmSpline(tuple(x), tuple(y))
    ref = fmm_reference(x, y)
    for d in (0.1, 0.7):
        assert np.isclose(s(x[0] - d), y[0] - d * ref(x[0], 1), atol=1e-12)
        assert np.isclose(s(x[-1] + d), y[-1] + d * ref(x[-1], 1), atol=1e-12)
    x3, y3 = np.array([0.0, 1.0, 3.0]), np.array([1.0, -1.0, 2.0])
    par = np.polyfit(x3, y3, 2)
    t = np.linspace(0, 3, 50)
    assert np.allclose(SimmSpline(tuple(x3), tuple(y3))(t), np.polyval(par, t), atol=1e-12)
    assert np.allclose(SimmSpline((0.0, 2.0), (1.0, 3.0))(t), 1 + t)


def test_simm_spline_gradient_matches_derivative():
    x = np.linspace(0, 2.0944, 13)
    y = np.sin(x) * 0.03
    s = SimmSpline(tuple(x), tuple(y))
    q = torch.tensor(np.linspace(0.01, 2.08, 40), requires_grad=True)
    s.torch(q).sum().backward()
    assert np.allclose(q.grad.numpy(), fmm_reference(x, y)(q.detach().numpy(), 1), atol=1e-10)


def test_natural_and_piecewise_linear():
    rng = np.random.default_rng(5)
    x = np.cumsum(rng.uniform(0.2, 1.0, 7))
    y = rng.normal(size=7)
    t = np.linspace(x[0], x[-1], 300)
    assert np.allclose(NaturalCubicSpline(tuple(x), tuple(y))(t), CubicSpline(x, y, bc_type="natural")(t),
                       atol=1e-12)
    assert np.allclose(PiecewiseLinearFunction(tuple(x), tuple(y))(t), np.interp(t, x, y), atol=1e-12)


def test_bad_knots_raise():
    with pytest.raises(ModelError):
        SimmSpline((0.0, 1.0, 1.0), (0.0, 1.0, 2.0))
    with pytest.raises(ModelError):
        SimmSpline((0.0, 1.0), (0.0,))
