"""Levenberg-Marquardt for the skeleton's least-squares problems: the rest-pose inverse
kinematics of :func:`~engine.skeleton.placement.place_skeleton` and the pose fits of
:mod:`engine.skeleton.fit`.

The energy of coordinates ``x`` (N,) is a sum of squares plus a joint-limit penalty::

    E(x) = |r(x)|^2 + w sum_i phi_i(x_i),   phi_i(y) = relu(y - hi_i)^2 + relu(lo_i - y)^2

``r`` is evaluated batched, ``(B, N) -> (B, M)``: one call poses ``x`` and its forward-
difference neighbours along the free coordinates together (float64), which gives ``r`` and
the Jacobian ``J`` of one iterate. The limit term is kept exact in each step's model (it is
quadratic in pieces, :func:`limited_step`), so that steps do not overshoot into a limit the
linearisation cannot see. Damping: Nielsen's update, scaled by the diagonal of ``J^T J``;
optionally a secant estimate of the second-order term for large-residual problems.
"""
from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable, Iterator, Sequence

import numpy as np
import torch
from numpy.typing import NDArray

from ..jobs import CancelToken

#: damping above which no step lowers the energy: converged to rounding
_MU_MAX = 1e12


@dataclass
class LMResult:
    """The end of a :func:`levenberg_marquardt` run: ``x`` (N,) float64, its energy, the
    steps computed (``iterations``: accepted, rejected, or at a ``ptol`` stop the one not
    tried), the batched residual evaluations, the largest ``|dE/dx_i|`` over the free
    coordinates at ``x`` (forward differences, limit term exact), the largest coordinate
    change of the last step computed, and why it stopped (``"ftol"``, ``"ptol"``,
    ``"rounding"`` or ``"iterations"``)."""

    x: torch.Tensor
    energy: float
    iterations: int
    evaluations: int
    gradient: float
    step: float
    stop: str

    def report(self) -> dict[str, float | str]:
        return {"energy": self.energy, "iterations": self.iterations, "evaluations": self.evaluations,
                "gradient": self.gradient, "step": self.step, "stop": self.stop}


def _solve(a: NDArray, b: NDArray) -> NDArray:
    try:
        return np.linalg.solve(a, b)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(a, b, rcond=None)[0]


def limited_step(a: NDArray, g: NDArray, x: NDArray, lo: NDArray, hi: NDArray, w: float) -> NDArray:
    """The minimiser ``s`` of the model ``g.s + s.a.s + w sum phi(x + s)`` (``a`` positive
    definite; ``phi(y) = relu(y - hi)^2 + relu(lo - y)^2``, the limit term, exact: it is
    quadratic in pieces) by semi-smooth Newton on which coordinates lie past a limit."""
    n = len(x)
    up, dn = x > hi, x < lo
    s = np.zeros(n)
    for _ in range(2 * n + 5):
        m = a.copy()
        m[np.diag_indices(n)] += w * (up | dn)
        rhs = -0.5 * g
        rhs = rhs - w * np.where(up, x - hi, 0.0) - w * np.where(dn, x - lo, 0.0)
        s = _solve(m, rhs)
        y = x + s
        if ((y > hi) == up).all() and ((y < lo) == dn).all():
            break
        up, dn = y > hi, y < lo
    return s


@contextmanager
def torch_threads(threads: int) -> Iterator[None]:
    """Run torch on ``threads`` intra-op threads, restored on exit (a result that must not
    depend on the caller's thread count runs on one)."""
    old = torch.get_num_threads()
    torch.set_num_threads(max(1, threads))
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _augmented(a: NDArray, s: NDArray) -> NDArray:
    """``a + s`` with the eigenvalues of ``s`` in the metric of ``a`` (positive definite)
    clipped at ``-(1 - 1e-6)``, so that the sum stays positive definite."""
    try:
        c = np.linalg.cholesky(a)
    except np.linalg.LinAlgError:
        return a
    m = np.linalg.solve(c, np.linalg.solve(c, s).T)
    lam, v = np.linalg.eigh(0.5 * (m + m.T))
    w = c @ v
    return a + (w * np.maximum(lam, -(1 - 1e-6))) @ w.T


def levenberg_marquardt(residuals: Callable[[torch.Tensor], torch.Tensor], x0: torch.Tensor,
                        free: Sequence[int], lo: NDArray, hi: NDArray, w_limits: float,
                        iterations: int, fd_step: float = 1e-6, ftol: float = 0.0,
                        ptol: float | None = None, secant: bool = False,
                        cancel: CancelToken | None = None) -> LMResult:
    """Minimise ``E`` (module docstring) over the coordinates ``free`` of ``x0`` (N,), the
    others held. ``residuals``: ``(B, N) -> (B, M)`` float64 (without the limit term);
    ``lo``, ``hi`` (N,) the limits (``-inf`` / ``inf`` for none), ``w_limits`` their weight;
    ``fd_step`` the forward-difference step.

    ``secant``: the step's model adds to ``J^T J`` a secant estimate ``S`` of the residuals'
    second-order term ``sum_m r_m d^2 r_m`` (Dennis, Gay & Welsch 1981, NL2SOL: structured
    update with ``y# = (J+ - J)^T r+``, sized), kept positive definite (:func:`_augmented`).
    Where large residuals turn as ``x`` moves along a valley, ``J^T J`` overstates the
    curvature and Gauss-Newton steps crawl; ``S`` learns the difference.

    Stops after ``iterations`` steps; when an accepted step lowered the energy by ``ftol * E``
    or less; with ``ptol``, before trying a step whose predicted decrease (the step's model,
    limit term exact) is ``ptol * E`` or less (converged: nothing left to gain above that); or
    when no step lowers the energy any more (rounding)."""
    idx = torch.as_tensor(list(free), dtype=torch.long)
    n = len(idx)
    h = fd_step
    rows = torch.arange(1, n + 1)
    lo_all, hi_all = np.asarray(lo, float), np.asarray(hi, float)
    lo_f, hi_f = lo_all[idx.numpy()], hi_all[idx.numpy()]
    limited = np.isfinite(lo_all) | np.isfinite(hi_all)
    lo_l, hi_l = lo_all[limited], hi_all[limited]
    wl = w_limits
    evaluations = 0

    def limits(xc: torch.Tensor) -> float:  # the limit term of the energy
        y = xc.numpy()[limited]
        return float(wl * ((np.maximum(y - hi_l, 0) + np.maximum(lo_l - y, 0)) ** 2).sum())

    def evaluate(xc: torch.Tensor) -> tuple[NDArray, NDArray, float, NDArray, NDArray]:
        """-> (J^T J, J^T r, energy, h J^T, r) at ``xc``."""
        nonlocal evaluations
        evaluations += 1
        xb = xc.expand(n + 1, -1).clone()
        xb[rows, idx] += h
        r = residuals(xb)
        dr = (r[1:] - r[0]).numpy()  # (n, M): h * J^T
        r0 = r[0].numpy()
        return dr @ dr.T / h ** 2, dr @ r0 / h, float(r0 @ r0) + limits(xc), dr, r0

    def gradient(xc: torch.Tensor, g: NDArray) -> float:
        y = xc[idx].numpy()
        lim = 2 * wl * (np.maximum(y - hi_f, 0) - np.maximum(lo_f - y, 0))
        return float(np.abs(2 * g + lim).max()) if n else 0.0

    with torch.no_grad():
        x = x0.detach().to(torch.float64).clone()
        a, g, e, dr, _ = evaluate(x)
        s2 = np.zeros((n, n))  # secant estimate of the second-order term
        mu, nu = 1e-3, 2.0  # damping relative to the diagonal of J^T J
        stop, last, k = "iterations", 0.0, 0
        for k in range(1, iterations + 1):
            if cancel is not None:
                cancel.raise_if_cancelled()
            d = np.diag(a)
            d = np.maximum(d, 1e-9 * d.max() + 1e-30)
            model = _augmented(a, s2) if secant and s2.any() else a
            step = limited_step(model + mu * np.diag(d), 2 * g, x[idx].numpy(), lo_f, hi_f, wl)
            xn = x.clone()
            xn[idx] += torch.as_tensor(step, dtype=x.dtype)
            predicted = -(2 * step @ g + step @ model @ step) + limits(x) - limits(xn)
            last = float(np.abs(step).max())
            if ptol is not None and 0 <= predicted <= ptol * e:
                stop = "ptol"
                break
            an, gn, en, drn, rn = evaluate(xn)
            rho = (e - en) / predicted if predicted > 0 else -1.0
            if rho > 0:
                if secant:
                    s2 = _secant_update(s2, step, gn - g, gn - dr @ rn / h)
                done = e - en <= ftol * e
                x, a, g, e, dr = xn, an, gn, en, drn
                mu *= max(1 / 3, 1 - (2 * rho - 1) ** 3)
                nu = 2.0
                if done:
                    stop = "ftol"
                    break
            else:
                mu *= nu
                nu *= 2
                if mu > _MU_MAX:
                    stop = "rounding"
                    break
    return LMResult(x, e, k, evaluations, gradient(x, g), last, stop)


def _secant_update(s2: NDArray, step: NDArray, y: NDArray, y_sharp: NDArray) -> NDArray:
    """NL2SOL's update of the second-order term ``S`` (units of ``J^T J``) after a step:
    ``y = J+^T r+ - J^T r`` (the gradient's change), ``y_sharp = (J+ - J)^T r+``; ``S`` is
    first sized down where it overstates ``y_sharp`` along the step, then the symmetric
    rank-two update makes ``S+ step = y_sharp``. Kept when ``y.step <= 0``."""
    ys = float(y @ step)
    if ys <= 0:
        return s2
    sss = float(step @ s2 @ step)
    if sss != 0:
        s2 = s2 * min(1.0, abs(float(step @ y_sharp)) / abs(sss))
    v = y_sharp - s2 @ step
    return s2 + (np.outer(v, y) + np.outer(y, v)) / ys - float(v @ step) * np.outer(y, y) / ys ** 2
