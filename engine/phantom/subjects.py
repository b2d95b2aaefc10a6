"""Phantom subjects drawn from the ANSUR II survey, and their Anny phenotype.

ANSUR II (US Army anthropometric survey 2012, public data; 4,082 men and 1,986 women) ships
with ``nimblephysics`` (see :mod:`engine.skeleton.data`). Units in the CSV files: lengths in
mm, ``weightkg`` in tenths of a kilogram (``815`` = 81.5 kg), ``Age`` in years (17-58).

Sampling keeps the survey's *joint* distribution of (age, stature, weight): a subject is a
real row drawn at random plus a small Gaussian kernel jitter with the table's covariance,
shrunk toward the mean so that the sampled covariance equals the table's (the
variance-corrected smoothed bootstrap, Silverman 1986 sec. 6.4)::

    x = mean + (row - mean + h * L e) / sqrt(1 + h^2),   e ~ N(0, I),  L L^T = cov

with ``h`` = Silverman's rule for 3 dimensions. Ages are clipped to 18 or more (adults).
Two properties the survey lacks are drawn per subject: a muscle prior (Anny's ``muscle``,
falling slowly with age, sarcopenia) and Anny's ``proportions``.

:func:`fit_phenotype` finds Anny's ``height``, ``weight`` and ``muscle`` that reproduce the
subject's stature and mass (gender and age set from the subject, proportions fixed): a
bounded least-squares problem (stature within 2 mm, mass within 0.2 kg, muscle pulled to
its prior) solved with L-BFGS on Anny's differentiable forward pass; stature and mass are
then re-measured with :mod:`engine.body.measure` (mass = volume x 985 kg/m^3). Everything is
deterministic for a given seed.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError, ModelError
from ..jobs import CancelToken

#: namespace of the phantom generator's seed sequences
SEED_NAMESPACE = 0x50484E54  # "PHNT"
SEXES = ("F", "M")


@dataclass(frozen=True)
class AnsurTable:
    """Columns of one ANSUR II table: ``ids``, ``age_years``, ``stature_mm``, ``weight_kg``."""

    sex: str
    ids: NDArray[np.int64]
    age_years: NDArray[np.float64]
    stature_mm: NDArray[np.float64]
    weight_kg: NDArray[np.float64]

    @property
    def data(self) -> NDArray[np.float64]:
        """(n, 3) array of (age years, stature mm, weight kg)."""
        return np.stack([self.age_years, self.stature_mm, self.weight_kg], axis=1)

    def __len__(self) -> int:
        return len(self.ids)


def normalise_sex(sex: str | None) -> str | None:
    """``'F'``, ``'M'`` or None from ``female``/``male``/``f``/``m`` (any case)."""
    if sex is None:
        return None
    s = str(sex).strip().lower()
    if s in ("f", "female", "w", "woman"):
        return "F"
    if s in ("m", "male", "man"):
        return "M"
    raise InputError(f"sex must be 'female' or 'male', got {sex!r}")


@lru_cache(maxsize=2)
def ansur_table(sex: str) -> AnsurTable:
    """The ANSUR II table of ``sex`` (``'F'`` / ``'M'``), read once."""
    from ..skeleton.data import ansur_columns

    s = normalise_sex(sex)
    path, out = ansur_columns(s or "", ("subjectid", "age", "stature", "weightkg"))
    if len(out) < 100:
        raise ModelError(f"ANSUR II table {path} has only {len(out)} readable rows")
    a = np.array(out, dtype=np.float64)
    return AnsurTable(s or "", a[:, 0].astype(np.int64), a[:, 1], a[:, 2], a[:, 3] / 10.0)  # weight in 0.1 kg


@dataclass(frozen=True)
class Subject:
    """One phantom subject: sex ``'F'``/``'M'``, age (years), stature (mm), weight (kg), the
    muscle prior and Anny proportions (0..1), and the ANSUR row it was drawn around."""

    seed: int
    index: int
    sex: str
    age_years: float
    stature_mm: float
    weight_kg: float
    muscle_prior: float
    proportions: float
    ansur_id: int

    @property
    def bmi(self) -> float:
        return self.weight_kg / (self.stature_mm / 1000.0) ** 2

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["bmi"] = self.bmi
        return d


def seed_sequence(seed: int, index: int = 0) -> np.random.SeedSequence:
    """The root seed sequence of subject ``index`` of ``seed``."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"the phantom seed must be a non-negative integer, got {seed!r}")
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or index < 0:
        raise InputError(f"the subject index must be a non-negative integer, got {index!r}")
    return np.random.SeedSequence([int(seed), int(index), SEED_NAMESPACE])


def _bandwidth(n: int, d: int = 3) -> float:
    """Silverman's rule of thumb for a Gaussian kernel in ``d`` dimensions."""
    return (4.0 / (d + 2)) ** (1.0 / (d + 4)) * n ** (-1.0 / (d + 4))


@lru_cache(maxsize=2)
def _moments(sex: str) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    x = ansur_table(sex).data
    return x, x.mean(0), np.linalg.cholesky(np.cov(x, rowvar=False))


def draw_from_table(table: AnsurTable, rng: np.random.Generator) -> tuple[int, NDArray[np.float64]]:
    """(row index, (age, stature, weight)) by the variance-corrected smoothed bootstrap."""
    x, mean, chol = _moments(table.sex)
    h = _bandwidth(len(x))
    row = int(rng.integers(len(x)))
    e = rng.standard_normal(3)
    return row, mean + (x[row] - mean + h * (chol @ e)) / math.sqrt(1.0 + h * h)


def sample_subject(seed: int, index: int = 0, sex: str | None = None) -> Subject:
    """Subject ``index`` of ``seed`` (``sex`` forced when given, else 50/50)."""
    rng = np.random.default_rng(seed_sequence(seed, index).spawn(1)[0])
    s = normalise_sex(sex)
    u = rng.random()  # drawn even when sex is forced, so the other draws do not shift
    if s is None:
        s = "F" if u < 0.5 else "M"
    table = ansur_table(s)
    row, (age, stature, weight) = draw_from_table(table, rng)
    age = float(np.clip(age, 18.0, 65.0))
    muscle = float(np.clip(rng.normal(0.5 - 0.005 * (age - 30.0), 0.12), 0.05, 0.95))
    proportions = float(np.clip(rng.normal(0.5, 0.15), 0.1, 0.9))
    return Subject(int(seed), int(index), s, round(age, 2), round(float(stature), 2),
                   round(float(weight), 3), round(muscle, 4), round(proportions, 4),
                   int(table.ids[row]))


def sample_subjects(seed: int, count: int = 1, sex: str | None = None) -> list[Subject]:
    """Subjects ``0 .. count-1`` of ``seed``."""
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
        raise InputError(f"the number of phantom subjects must be a positive integer, got {count!r}")
    return [sample_subject(seed, i, sex) for i in range(int(count))]


# -- phenotype fit ------------------------------------------------------------------------
@dataclass
class PhenotypeFit:
    """Anny phenotype of a subject and how well it hits the targets."""

    phenotype: dict[str, float]
    stature_mm: float
    mass_kg: float
    target_stature_mm: float
    target_mass_kg: float
    iterations: int
    history: list[float] = field(default_factory=list)

    @property
    def stature_error_mm(self) -> float:
        return self.stature_mm - self.target_stature_mm

    @property
    def mass_error_kg(self) -> float:
        return self.mass_kg - self.target_mass_kg

    def to_dict(self) -> dict[str, Any]:
        return {"phenotype": self.phenotype, "stature_mm": self.stature_mm, "mass_kg": self.mass_kg,
                "target_stature_mm": self.target_stature_mm, "target_mass_kg": self.target_mass_kg,
                "stature_error_mm": self.stature_error_mm, "mass_error_kg": self.mass_error_kg,
                "iterations": self.iterations}


def _stature_mass(model, shape):  # type: ignore[no-untyped-def]
    import torch

    from ..body.measure import BODY_DENSITY_KG_M3

    out = model(shape)
    v = out.rest_vertices[0]
    f = torch.as_tensor(model.faces)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    vol = (torch.cross(a, b, dim=1) * c).sum() / 6.0
    return v[:, 2].max() - v[:, 2].min(), vol.abs() * 1e-9 * BODY_DENSITY_KG_M3


#: the muscle phenotype is kept in this range: above it Anny's weight and muscle blend shapes
#: also change the stature (by up to 70 mm), which makes the fit ill-posed
MUSCLE_RANGE = (0.02, 0.75)
STATURE_TOL_MM = 1.0
MASS_TOL_KG = 0.1


def _solve_height_weight(model, base, idx, targets, start, cancel,  # type: ignore[no-untyped-def]
                         max_iter: int = 20) -> tuple[NDArray[np.float64], NDArray[np.float64], int]:
    """Damped Gauss-Newton on Anny (height, weight) in [0, 1]^2 for (stature, mass) targets.

    Returns (height, weight), residuals (mm, kg) and the iteration count.
    """
    import torch

    scale = np.array([STATURE_TOL_MM, MASS_TOL_KG])
    p = np.clip(np.asarray(start, float), 0.0, 1.0)

    def evaluate(q: NDArray, grad: bool):
        x = torch.tensor(q, dtype=base.dtype, requires_grad=grad)
        s = base.clone()
        s[0, idx[0]], s[0, idx[1]] = x[0], x[1]
        st, m = _stature_mass(model, s)
        r = np.array([float(st.detach()) - targets[0], float(m.detach()) - targets[1]])
        if not grad:
            return r, None
        jac = np.stack([torch.autograd.grad(st, x, retain_graph=True)[0].double().numpy(),
                        torch.autograd.grad(m, x)[0].double().numpy()])
        return r, jac

    r, jac = evaluate(p, True)
    it = 0
    for it in range(1, max_iter + 1):
        cancel.raise_if_cancelled()
        if np.all(np.abs(r) <= scale):
            break
        js = jac / scale[:, None]
        rs = r / scale
        # active bounds: drop a variable that would leave [0, 1]
        free = np.ones(2, bool)
        step = np.zeros(2)
        for _ in range(2):
            if not free.any():
                break
            if free.all():
                sol, *_ = np.linalg.lstsq(js, -rs, rcond=None)
            elif free[0]:  # weight at its bound: the stature alone decides the height
                sol = np.array([-rs[0] / js[0, 0]]) if abs(js[0, 0]) > 1e-12 else np.zeros(1)
            else:
                sol, *_ = np.linalg.lstsq(js[:, free], -rs, rcond=None)
            step[:] = 0.0
            step[free] = sol
            blocked = ((p <= 0.0) & (step < 0)) | ((p >= 1.0) & (step > 0))
            if not (blocked & free).any():
                break
            free &= ~blocked
        if not free[1] and abs(r[0]) <= scale[0]:
            break  # weight at its bound, stature met: the mass is out of reach here
        # with the weight at its bound only the stature is minimised
        w = np.array([1.0, 1.0 if free[1] else 0.0])
        t, cost = 1.0, float(np.sum((w * rs) ** 2))
        with torch.no_grad():
            while True:
                q = np.clip(p + t * step, 0.0, 1.0)
                r_new, _ = evaluate(q, False)
                if float(np.sum((w * r_new / scale) ** 2)) < cost or t < 1e-3:
                    break
                t *= 0.5
        if np.allclose(q, p, atol=1e-7):
            break
        p = q
        r, jac = evaluate(p, True)
    return p, r, it


def fit_phenotype(subject: Subject, model=None, cancel: CancelToken | None = None  # type: ignore[no-untyped-def]
                  ) -> PhenotypeFit:
    """Anny ``height``, ``weight``, ``muscle`` for the subject's stature and mass.

    ``gender`` = 0 (male) / 1 (female), ``age`` from the years, ``proportions`` from the
    subject. (height, weight) are solved by Gauss-Newton for the muscle prior; when the
    mass is out of reach there (weight at a bound), muscle is lowered in steps -- in Anny a
    lower muscle widens the reachable mass range both ways -- and the highest muscle that
    reaches the mass is refined by bisection. Tolerances: 1 mm, 0.1 kg.
    """
    import torch

    from ..body.anny_model import anny_age_from_years, anny_model
    from ..body.measure import mass_kg, stature_mm, volume_mm3
    from ..body.model import cpu_fit_mode

    cancel = cancel or CancelToken()
    model = model or anny_model()
    fixed = {"gender": 1.0 if subject.sex == "F" else 0.0, "age": anny_age_from_years(subject.age_years),
             "proportions": subject.proportions}
    names = model.shape_names
    ih, iw, im = (names.index(n) for n in ("height", "weight", "muscle"))
    targets = (float(subject.stature_mm), float(subject.weight_kg))
    mu0 = float(np.clip(subject.muscle_prior, *MUSCLE_RANGE))
    history: list[float] = []
    iters = 0

    def solve(mu: float, start):  # type: ignore[no-untyped-def]
        nonlocal iters
        base = model.shape_from_dict({**fixed, "muscle": mu}).detach()
        p, r, it = _solve_height_weight(model, base, (ih, iw), targets, start, cancel)
        iters += it
        history.append(float(np.hypot(r[0] / STATURE_TOL_MM, r[1] / MASS_TOL_KG)))
        return p, r

    def ok(r) -> bool:  # type: ignore[no-untyped-def]
        return abs(r[0]) <= STATURE_TOL_MM and abs(r[1]) <= MASS_TOL_KG

    with cpu_fit_mode(1):
        mu = mu0
        p, r = solve(mu, (0.5, 0.5))
        best = (mu, p, r)
        if not ok(r):
            hi = mu  # muscle that fails
            found = False
            for mu_try in np.arange(mu0 - 0.1, MUSCLE_RANGE[0] - 1e-9, -0.1).tolist() + [MUSCLE_RANGE[0]]:
                p2, r2 = solve(mu_try, p)
                if np.hypot(*(r2 / (STATURE_TOL_MM, MASS_TOL_KG))) < np.hypot(*(best[2] / (STATURE_TOL_MM, MASS_TOL_KG))):
                    best = (mu_try, p2, r2)
                if ok(r2):
                    found, lo = True, mu_try
                    break
                hi, p = mu_try, p2
            if found:
                for _ in range(3):  # the highest muscle that still reaches the targets
                    mid = 0.5 * (lo + hi)
                    p3, r3 = solve(mid, best[1])
                    if ok(r3):
                        lo, best = mid, (mid, p3, r3)
                    else:
                        hi = mid
        mu, p, r = best
        with torch.no_grad():
            pheno = {**fixed, "muscle": mu, "height": float(p[0]), "weight": float(p[1])}
            # round so that the phenotype is reproduced exactly from the saved JSON
            pheno = {n: round(float(pheno.get(n, model.shape_default[i])), 6) for i, n in enumerate(names)}
            rest = model(model.shape_from_dict(pheno)).rest_vertices[0].double().numpy()
    vol = volume_mm3(rest, model.faces)
    return PhenotypeFit(pheno, stature_mm(rest), mass_kg(vol), targets[0], targets[1], iters, history)
