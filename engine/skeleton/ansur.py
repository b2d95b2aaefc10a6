"""ANSUR II subjects for the skeleton: their bony truth, their outside measurements, and the
Anny body fitted to those measurements.

ANSUR II (6,068 US Army adults, 17-58 years; shipped with nimblephysics, see
:mod:`engine.skeleton.data`) records palpated bony measurements beside the outside ones.
The learned skeleton (:mod:`engine.skeleton.learned`) and ``benchmarks/ansur_bones.py`` split
it by subject id parity: even ids train, odd ids are held out.

**Body fit to outside measurements only** (:data:`INPUTS`: stature, weight, chest, waist and
buttock circumferences): the Anny phenotype (muscle, weight, height, proportions; gender from
the recorded sex, age fixed at an adult 30 years) is found by bounded least squares on a
polynomial surrogate of :func:`engine.body.measure.measure_model` (:func:`surrogate`, fitted
once per sex on Sobol samples of the phenotype and cached), then :func:`fit_body` takes
Gauss-Newton steps on the real Anny body (:func:`body_measurements`), with Anny's bust, waist,
hip, thigh, upper-arm and calf changes (:data:`LOCAL`) freed as well, until every measurement
is within :data:`TOLERANCE` (mean absolute girth residuals fall from 20-29 mm to about 1 mm). With
``arm=True`` the fit also matches the sleeve outseam (:data:`ARM_INPUTS`) with Anny's arm-length
changes (:data:`ARM_LOCAL`): Anny's arms are shorter than the soldiers' of the same stature. All
lengths in mm, weight in kg.
"""
from __future__ import annotations

import csv
import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

#: the outside measurements the body fit (and the linear-regression baseline) use; ANSUR's
#: thigh circumference (at the gluteal furrow) and hip breadth (standing, legs together) are
#: left out: Anny's A-pose and its thigh level do not measure the same thing
INPUTS = ("stature", "weightkg", "chestcircumference", "waistcircumference", "buttockcircumference")
#: the outside measurements of the extended body fit (``arm=True``): :data:`INPUTS` and ANSUR's
#: sleeve outseam (acromion to wrist along the outside of the arm, mm), measured on the body as
#: :func:`skin_arm_mm`. Anny's arms are shorter than ANSUR's people of the same stature (the
#: rule skeleton's acromion -> radial styloid falls ~90 mm short of ANSUR's bony arm, the skin's
#: polyline ~85 mm short of their outseam), so a body fitted to :data:`INPUTS` alone has short arms
ARM_INPUTS = INPUTS + ("sleeveoutseam",)
#: the bony quantities (names of :meth:`SubjectSkeleton.measurements_mm`)
QUANTITIES = ("femur", "tibia", "humerus", "forearm", "biacromial", "bicristal")
#: residual scales of the body fit (mm; kg for weight)
SIGMA = {"stature": 5.0, "weightkg": 1.5, "chestcircumference": 15.0, "waistcircumference": 15.0,
         "buttockcircumference": 15.0, "sleeveoutseam": 10.0}
#: the phenotype parameters the body fit frees (each in [0, 1])
FREE = ("muscle", "weight", "height", "proportions")
#: the adult age (years) of every fitted body
AGE_YEARS = 30.0


def ansur_truth(row: dict) -> dict[str, float]:
    """ANSUR's bony quantities of one subject (mm): femur = trochanterion height - lateral
    femoral epicondyle height, tibia = tibiale height - lateral malleolus height, humerus =
    acromion-radiale length, forearm = radiale-stylion length, bi-acromial and bicristal
    breadth."""
    f = lambda k: float(row[k])  # noqa: E731
    return {"femur": f("trochanterionheight") - f("lateralfemoralepicondyleheight"),
            "tibia": f("tibialheight") - f("lateralmalleolusheight"),
            "humerus": f("acromionradialelength"), "forearm": f("radialestylionlength"),
            "biacromial": f("biacromialbreadth"), "bicristal": f("bicristalbreadth")}


def ansur_targets(row: dict) -> NDArray[np.float64]:
    """The learned skeleton's targets of one subject (mm, :data:`engine.skeleton.learned.TARGETS`
    order): :func:`ansur_truth`'s six quantities, then the six bony heights of
    :data:`engine.skeleton.shape.HEIGHTS` (ANSUR column names: standing, from the floor)."""
    from .shape import HEIGHTS

    t = ansur_truth(row)
    return np.array([t[q] for q in QUANTITIES] + [float(row[h]) for h in HEIGHTS])


def ansur_inputs(row: dict, inputs: tuple[str, ...] = INPUTS) -> dict[str, float]:
    """The outside measurements ``inputs`` (default :data:`INPUTS`; mm, weight in kg)."""
    out = {k: float(row[k]) for k in inputs}
    out["weightkg"] /= 10.0  # ANSUR records weight in 0.1 kg
    return out


def skin_arm_mm(vertices_mm: Any, landmarks: Any = None) -> float:
    """The arm's outside length of an Anny surface (rest pose, world LPS mm): the right arm's
    skin acromion -> lateral humeral epicondyle -> radial styloid (the polyline along the arm's
    outside, as ANSUR's sleeve outseam runs; mm). ``landmarks``: a
    :class:`~engine.skeleton.landmarks.LandmarkSet` (default Anny's)."""
    from .landmarks import anny_landmarks

    return arm_polyline_mm((landmarks or anny_landmarks()).as_dict(np.asarray(vertices_mm, float)))


def arm_polyline_mm(skin: Any) -> float:
    """:func:`skin_arm_mm` of skin landmarks ``{name: (3,) mm}`` already taken (NaN without
    the right arm's acromion, lateral epicondyle and radial styloid)."""
    try:
        a, e, w = (np.asarray(skin[k], float) for k in ("acromion.R", "humeral_epicondyle_lat.R", "radial_styloid.R"))
    except KeyError:
        return float("nan")
    return float(np.linalg.norm(e - a) + np.linalg.norm(w - e))


def load_ansur(data: str | Path | None = None) -> list[dict]:
    """Every ANSUR II subject as its CSV row (strings) plus ``sex`` ('M' / 'F') and ``id``;
    ``data``: a folder with ``ANSUR_II_MALE_Public.csv`` and ``ANSUR_II_FEMALE_Public.csv``
    (default: the tables nimblephysics ships)."""
    from ..errors import InputError
    from .data import ansur_csv_path

    rows = []
    for sex in ("M", "F"):
        path = ansur_csv_path(sex) if data is None else Path(data) / f"ANSUR_II_{'MALE' if sex == 'M' else 'FEMALE'}_Public.csv"
        if not path.is_file():
            raise InputError(f"the ANSUR II table {path.name} is not in {path.parent}")
        with open(path, newline="", encoding="latin-1") as fh:
            for r in csv.DictReader(fh):
                r["sex"] = sex
                r["id"] = int(r.get("subjectid") or r.get("SubjectId"))
                rows.append(r)
    return rows


def split(rows: list[dict]) -> tuple[list[dict], list[dict]]:
    """(training half: even subject ids, held-out half: odd ids)."""
    return [r for r in rows if r["id"] % 2 == 0], [r for r in rows if r["id"] % 2 == 1]


def phenotype(sex: str, x: Any) -> dict[str, float]:
    """The Anny phenotype of a sex and the free parameters ``x`` (:data:`FREE` order)."""
    from ..body.anny_model import anny_age_from_years

    return {"gender": 0.0 if sex == "M" else 1.0, "age": float(anny_age_from_years(AGE_YEARS)),
            **dict(zip(FREE, np.asarray(x, float).tolist()))}


#: Anny's local changes (MakeHuman's measurement targets, each in [-1, 1]) that the exact body
#: fit frees after the phenotype: one per girth of :data:`INPUTS` (chest, waist, buttock), then
#: the thigh, upper-arm and calf girths, which let a body gain or lose mass without changing
#: the torso girths. Without the limb changes the fit reached every tolerance on 43 % of the
#: training subjects only: the dense, muscular bodies of many soldiers weigh more than Anny's
#: body of their torso girths (the fit stopped at the phenotype's bounds, weight 1.5 kg short on
#: average); with them, 25 of 30 of those failures converged in the same number of steps.
LOCAL = ("measure-bust-circ-incr", "measure-waist-circ-incr", "measure-hips-circ-incr",
         "measure-thigh-circ-incr", "measure-upperarm-circ-incr", "measure-calf-circ-incr")
#: Anny's arm-length changes the extended fit (``arm=True``) frees beside :data:`LOCAL`
#: (each +-1 lengthens the skin's upper arm by +70 / -48 mm, the forearm by +65 / -44 mm)
ARM_LOCAL = ("measure-upperarm-length-incr", "measure-lowerarm-length-incr")
#: tolerances of the exact body fit (mm; kg for weight): it stops when every residual is within
TOLERANCE = {"stature": 1.0, "weightkg": 0.3, "chestcircumference": 2.0, "waistcircumference": 2.0,
             "buttockcircumference": 2.0, "sleeveoutseam": 2.0}


def fit_inputs(arm: bool = False) -> tuple[str, ...]:
    """What a body fit matches: :data:`INPUTS`, or :data:`ARM_INPUTS` with ``arm``."""
    return ARM_INPUTS if arm else INPUTS


def fit_setting(arm: bool = False) -> tuple:
    """What a body fit's result depends on besides the subject (for cache keys; the plain
    fit's as its caches were first keyed)."""
    tol = {k: TOLERANCE[k] for k in fit_inputs(arm)}
    return (LOCAL + ARM_LOCAL, ARM_INPUTS, tol) if arm else (LOCAL, tol)


@lru_cache(maxsize=2)
def fit_model(arm: bool = False) -> Any:
    """The Anny body model with the :data:`LOCAL` changes (and :data:`ARM_LOCAL` with ``arm``;
    shared; ~10 s to build once)."""
    from ..body.anny_model import AnnyModel

    return AnnyModel(list(LOCAL + ARM_LOCAL) if arm else list(LOCAL))


def ansur_named(m: Any) -> dict[str, float]:
    """:data:`INPUTS` (ANSUR's names; mm, kg) of :class:`engine.body.measure.BodyMeasurements`
    ``m`` (NaN for a girth not found)."""
    return {"stature": m.stature_mm, "weightkg": m.mass_kg, "chestcircumference": m.chest_mm or np.nan,
            "waistcircumference": m.waist_mm or np.nan, "buttockcircumference": m.hip_mm or np.nan}


def body_measurements(model: Any, phen: dict[str, float], surface: bool = True, arm: bool = False
                      ) -> tuple[dict[str, float], NDArray | None, NDArray | None]:
    """ANSUR-named measurements of an Anny body (:data:`INPUTS`, and with ``arm`` the sleeve
    outseam as :func:`skin_arm_mm`; rest pose), its zero-pose vertices (world LPS mm) and joints
    (mm) (None, None with ``surface=False``: faster)."""
    import torch

    from ..body.measure import measure_model

    shape = model.shape_from_dict(phen)
    meas = ansur_named(measure_model(model, shape))
    if not surface and not arm:
        return meas, None, None
    with torch.no_grad():
        out = model(shape, model.zero_pose())
    verts = out.vertices[0].double().numpy()
    if arm:
        meas["sleeveoutseam"] = skin_arm_mm(verts)
    if not surface:
        return meas, None, None
    return meas, verts, out.joints[0].double().numpy()


def poly_features(x: NDArray, degree: int = 3) -> NDArray[np.float64]:
    """Polynomial features of phenotype rows (N, 4) up to ``degree`` (2: 15, 3: 35 columns)."""
    x = np.atleast_2d(x)
    n = x.shape[1]
    cols = [np.ones(len(x))] + [x[:, i] for i in range(n)]
    if degree >= 2:
        cols += [x[:, i] * x[:, j] for i in range(n) for j in range(i, n)]
    if degree >= 3:
        cols += [x[:, i] * x[:, j] * x[:, k] for i in range(n) for j in range(i, n) for k in range(j, n)]
    return np.stack(cols, 1)


def surrogate(model: Any, sex: str, samples: int, seed: int, cache: Path | None, degree: int = 3,
              log: Callable[[str], None] | None = None) -> dict[str, NDArray]:
    """Polynomial surrogate phenotype (:data:`FREE`) -> :data:`INPUTS` for one sex, fitted by
    least squares on ``samples`` Sobol samples (cached as NPZ in ``cache`` when given):
    ``coef``, the samples ``x`` and their measurements ``y``, ``degree``."""
    from scipy.stats import qmc

    gender = 0.0 if sex == "M" else 1.0
    f = None if cache is None else cache / f"ansur_surrogate_g{gender:.1f}_a{AGE_YEARS:.0f}_n{samples}_s{seed}.npz"
    if f is not None and f.is_file():
        z = np.load(f)
        x, y = z["x"], z["y"]
    else:
        x = qmc.Sobol(len(FREE), seed=seed).random(1 << int(np.ceil(np.log2(samples))))[:samples]
        ys = []
        t0 = time.perf_counter()
        for i, row in enumerate(x):
            meas, _, _ = body_measurements(model, phenotype(sex, row))
            ys.append([meas[k] for k in INPUTS])
            if log is not None and (i + 1) % 32 == 0:
                log(f"surrogate {sex}: {i + 1}/{samples} ({time.perf_counter() - t0:.0f} s)")
        y = np.array(ys)
        if f is not None:
            from ..atomic import write_npz_atomic

            write_npz_atomic(f, x=x, y=y)
    ok = np.isfinite(y).all(1)
    coef = np.linalg.lstsq(poly_features(x[ok], degree), y[ok], rcond=None)[0]
    return {"coef": coef, "x": x, "y": y, "degree": np.array(degree)}


def fit_phenotype(sur: dict, target: dict[str, float]) -> NDArray[np.float64]:
    """The free phenotype (:data:`FREE`, in [0, 1]) whose surrogate measurements best match
    ``target`` (:data:`INPUTS`; residuals scaled by :data:`SIGMA`), best of three starts."""
    from scipy.optimize import least_squares

    t = np.array([target[k] for k in INPUTS])
    s = np.array([SIGMA[k] for k in INPUTS])
    deg = int(sur["degree"])

    def res(x: NDArray) -> NDArray:
        return (poly_features(x, deg)[0] @ sur["coef"] - t) / s

    best = None
    for x0 in (np.full(4, 0.5), np.array([0.5, 0.8, 0.5, 0.5]), np.array([0.5, 0.2, 0.5, 0.5])):
        r = least_squares(res, x0, bounds=(0.0, 1.0))
        if best is None or r.cost < best.cost:
            best = r
    return best.x


@dataclass
class BodyFit:
    """The body fitted to one subject's outside measurements: the phenotype ``x``
    (:data:`FREE`), the local changes ``local`` (:data:`LOCAL`), the real body's measurements
    (:data:`INPUTS`) and residuals (mm; kg) after the surrogate start (``start_residual``) and
    at the end (``residual``), its zero-pose vertices and joints (world LPS mm), the number of
    real body evaluations and whether every residual is within :data:`TOLERANCE`."""

    x: NDArray[np.float64]
    local: NDArray[np.float64]
    measurements: dict[str, float]
    start_residual: NDArray[np.float64]
    residual: NDArray[np.float64]
    vertices: NDArray[np.float64]
    joints: NDArray[np.float64]
    evaluations: int
    converged: bool

    def phenotype(self, sex: str) -> dict[str, float]:
        """Anny's shape parameters of the fit (the local changes: :data:`LOCAL`, then
        :data:`ARM_LOCAL` for a fit with ``arm``)."""
        return {**phenotype(sex, self.x), **dict(zip(LOCAL + ARM_LOCAL, self.local.tolist()))}


def _surrogate_jacobian(sur: dict, x: NDArray, h: float = 1e-4) -> NDArray[np.float64]:
    deg = int(sur["degree"])
    f0 = poly_features(x, deg)[0] @ sur["coef"]
    return np.stack([(poly_features(x + h * e, deg)[0] @ sur["coef"] - f0) / h for e in np.eye(len(x))], 1)


def fit_body(model: Any, sur: dict, sex: str, target: dict[str, float], max_evaluations: int = 16,
             local_sd: float = 0.5, arm: bool = False) -> BodyFit:
    """The Anny body (``model`` with the :data:`LOCAL` changes: :func:`fit_model`; a model
    without them has its phenotype refined only) whose own
    measurements (:func:`body_measurements`, i.e. :func:`engine.body.measure.measure_model`:
    stature, mass, the largest chest and buttock tapes, Anny's waist ring) equal ``target``
    (:data:`INPUTS`).

    Starts at the surrogate phenotype (:func:`fit_phenotype`, local changes 0), then
    Gauss-Newton steps on the real body: residuals scaled by :data:`TOLERANCE`, a weak prior
    ``local / local_sd`` (the phenotype explains what it can), bounds by clipping; the Jacobian
    is the surrogate's for the phenotype and a forward difference (step 0.25) for the local
    changes (once per surrogate, at the mid phenotype), updated by Broyden's rank-one formula after each step. One real
    body evaluation per step; stops when every residual is within :data:`TOLERANCE` (or
    after ``max_evaluations``; ``converged`` says which). Deterministic.

    ``arm`` (``model``: :func:`fit_model` ``(arm=True)``): the sleeve outseam is matched too
    (:data:`ARM_INPUTS`, the body's as :func:`skin_arm_mm`), with Anny's arm-length changes
    (:data:`ARM_LOCAL`) freed; the surrogate knows the five :data:`INPUTS` only, so the
    outseam's row of the Jacobian starts as a forward difference at the mid phenotype (once per
    surrogate)."""
    from scipy.optimize import lsq_linear

    inputs = fit_inputs(arm)
    t = np.array([target[k] for k in inputs])
    tol = np.array([TOLERANCE[k] for k in inputs])
    names = LOCAL + ARM_LOCAL if arm else LOCAL
    local = [n for n in names if n in model.shape_names]  # none on a model without local changes
    nx, nl, n5 = len(FREE), len(local), len(INPUTS)
    x = fit_phenotype(sur, target)
    p = np.r_[x, np.zeros(nl)]
    lo = np.r_[np.zeros(nx), -np.ones(nl)]
    hi = np.r_[np.ones(nx), np.ones(nl)]

    def evaluate(pp: NDArray) -> tuple[NDArray, Any]:
        phen = {**phenotype(sex, pp[:nx]), **dict(zip(local, pp[nx:].tolist()))}
        meas = body_measurements(model, phen, surface=False, arm=arm)[0]
        return np.array([meas[k] for k in inputs]), meas

    m, out = evaluate(p)
    n_eval = 1
    start = m - t
    jac = np.zeros((len(inputs), nx + nl))
    jac[:n5, :nx] = _surrogate_jacobian(sur, x)
    key = "local_jacobian" if not arm else "arm_jacobian"
    if (nl or arm) and key not in sur:  # once per surrogate (sex), at the mid phenotype
        x_mid = np.r_[np.full(nx, 0.5), np.zeros(nl)]
        m_mid = evaluate(x_mid)[0]
        cols = range(0 if arm else nx, nx + nl)  # the outseam's phenotype columns too
        sur[key] = np.stack([(evaluate(x_mid + 0.25 * np.eye(nx + nl)[c])[0] - m_mid) / 0.25 for c in cols], 1)
    if arm:
        jac[n5:, :nx] = sur[key][n5:, :nx]
        jac[:, nx:] = sur[key][:, nx:]
    elif nl:
        jac[:, nx:] = sur[key]
    prior = np.r_[np.zeros(nx), np.full(nl, 1.0 / local_sd ** 2)]

    def cost(pp: NDArray, mm: NDArray) -> float:
        return float((((mm - t) / tol) ** 2).sum() + (prior * pp ** 2).sum())

    c0 = cost(p, m)
    lam = 1.0
    while n_eval < max_evaluations and np.isfinite(m).all() and not np.all(np.abs(m - t) <= tol):
        w = np.sqrt(prior + lam)
        a = np.vstack([jac / tol[:, None], np.diag(w)])
        b = np.r_[-(m - t) / tol, -np.sqrt(prior) * p * np.sqrt(prior) / w]
        dp = lsq_linear(a, b, bounds=(lo - p, hi - p)).x
        if float(dp @ dp) < 1e-14:
            break
        m1, out1 = evaluate(p + dp)
        n_eval += 1
        if not np.isfinite(m1).all():  # a girth not found on that body: a shorter step
            lam *= 4.0
            continue
        jac = jac + np.outer(m1 - m - jac @ dp, dp) / float(dp @ dp)  # Broyden's update
        c1 = cost(p + dp, m1)
        if c1 < c0:
            p, m, out, c0, lam = p + dp, m1, out1, c1, lam / 3.0
        else:
            lam *= 4.0
    phen = {**phenotype(sex, p[:nx]), **dict(zip(local, p[nx:].tolist()))}
    import torch

    with torch.no_grad():
        body = model(model.shape_from_dict(phen), model.zero_pose())
    meas, verts, joints = out, body.vertices[0].double().numpy(), body.joints[0].double().numpy()
    lc = np.zeros(len(names))
    lc[[names.index(n) for n in local]] = p[nx:]
    return BodyFit(p[:nx].copy(), lc, meas, start, m - t, verts, joints, n_eval,
                   bool(np.all(np.abs(m - t) <= tol)))
