"""The Levenberg-Marquardt solver shared by the rest-pose IK and the skeleton fit."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from intus.engine.skeleton.lm import levenberg_marquardt, limited_step, torch_threads

NO_LIMITS = (np.full(2, -np.inf), np.full(2, np.inf))


def _rosenbrock(x: torch.Tensor) -> torch.Tensor:
    return torch.stack([10 * (x[:, 1] - x[:, 0] ** 2), 1 - x[:, 0]], 1)


def test_lm_converges_on_rosenbrock_with_and_without_a_limit():
    x0 = torch.tensor([-1.2, 1.0], dtype=torch.float64)
    res = levenberg_marquardt(_rosenbrock, x0, [0, 1], *NO_LIMITS, 0.0, 200, ptol=1e-14)
    assert res.stop == "ptol" and res.evaluations < 60
    np.testing.assert_allclose(res.x.numpy(), [1.0, 1.0], atol=1e-6)
    assert res.energy < 1e-12 and res.gradient < 1e-6
    # x0 <= 0.5 by the penalty w relu(x0 - 0.5)^2: then x1 = x0^2 and x0 = (1 + w / 2) / (1 + w)
    w = 1e4
    res = levenberg_marquardt(_rosenbrock, x0, [0, 1], np.array([-np.inf, -np.inf]), np.array([0.5, np.inf]),
                              w, 200, ptol=1e-14)
    x = (1 + w / 2) / (1 + w)
    np.testing.assert_allclose(res.x.numpy(), [x, x * x], atol=1e-7)
    # only the free coordinates move
    res = levenberg_marquardt(_rosenbrock, x0, [1], *NO_LIMITS, 0.0, 50, ptol=1e-14)
    assert res.x[0] == x0[0] and abs(float(res.x[1]) - 1.44) < 1e-7


def test_the_secant_term_speeds_up_a_large_residual_problem():
    # Dennis & Schnabel's large-residual example (plus a coupled second coordinate): at the
    # minimum x = 0 the residuals stay large and Gauss-Newton converges slowly
    def res(x: torch.Tensor) -> torch.Tensor:
        return torch.stack([x[:, 0] + 1, -x[:, 0] ** 2 + x[:, 0] - 1, 0.3 * (x[:, 1] - x[:, 0])], 1)

    x0 = torch.tensor([1.0, 0.0], dtype=torch.float64)
    plain = levenberg_marquardt(res, x0, [0, 1], *NO_LIMITS, 0.0, 200, ptol=1e-14)
    sec = levenberg_marquardt(res, x0, [0, 1], *NO_LIMITS, 0.0, 200, ptol=1e-14, secant=True)
    for r in (plain, sec):
        assert r.stop == "ptol"
        np.testing.assert_allclose(r.x.numpy(), [0.0, 0.0], atol=1e-6)
        assert abs(r.energy - 2.0) < 1e-12
    assert sec.evaluations * 2 < plain.evaluations


def test_torch_threads_restores_the_thread_count():
    old = torch.get_num_threads()
    with torch_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == old


@pytest.mark.parametrize("seed", [4, 9])
def test_limited_step_minimises_the_model_with_the_exact_limit_term(seed):
    rng = np.random.default_rng(seed)
    m = rng.normal(size=(8, 8))
    a = m @ m.T + 0.5 * np.eye(8)
    g = rng.normal(size=8)
    x = np.r_[0.2, np.zeros(7)]  # the first coordinate starts past its upper limit
    lo, hi = np.full(8, -0.05), np.full(8, 0.05)
    lo[-1], hi[-1] = -np.inf, np.inf  # e.g. a translation: no limits
    w = 1e3

    def model(z):
        y = x + z
        return g @ z + z @ a @ z + w * ((np.maximum(y - hi, 0) + np.maximum(lo - y, 0)) ** 2).sum()

    np.testing.assert_allclose(limited_step(a, g, x, np.full(8, -np.inf), np.full(8, np.inf), w),
                               np.linalg.solve(2 * a, -g))  # no limits: the Newton step
    s = limited_step(a, g, x, lo, hi, w)
    y = x + s
    grad = g + 2 * a @ s + 2 * w * (np.maximum(y - hi, 0) - np.maximum(lo - y, 0))
    assert np.abs(grad).max() < 1e-9  # stationary, and the model is convex: the minimiser
    assert model(s) < model(np.zeros(8))
    assert np.all(y[:-1] < hi[:-1] + 0.01) and np.all(y[:-1] > lo[:-1] - 0.01)  # limits nearly hold
    for _ in range(100):
        assert model(s + rng.normal(scale=0.01, size=8)) >= model(s)
