"""The skeleton learned from ANSUR II: a skeleton shape vector, its per-subject fit, and a
regressor from the body's outside to it (after OSSO, thesis chapter 3).

**Skeleton shape vector** (:data:`VECTOR`, 10 components) -- how the rule-based skeleton
(:func:`engine.skeleton.placement.place_skeleton` with ``skeleton="rules"``, the prior) is
changed (:func:`apply_vector`, through :func:`engine.skeleton.shape.stretch_skeleton`;
``v = 0`` is the rule skeleton):

* ``log_femur`` ... ``log_bicristal`` (dimensionless): per ANSUR bony quantity
  (:data:`~engine.skeleton.shape.QUANTITIES`) the log of the factor on the rule skeleton's
  value -- femur, tibia (with the fibula), humerus and forearm (ulna and radius) scaled along
  their joint axes about the proximal joint (the joints below follow), the shoulder blades
  (with the arms) moved sideways for the bi-acromial breadth, the pelvis widened for the
  bicristal breadth;
* ``shift_ankle``, ``shift_knee``, ``shift_pelvis``, ``shift_acromion`` (in units of
  :data:`SHIFT_UNIT_MM` = 100 mm, up): the vertical shifts of
  :data:`~engine.skeleton.shape.SHIFTS` -- the tibia and everything above it over the feet,
  the femur and above over the tibia, the iliac crests over the hip joints, the shoulder
  girdle with the arms -- so that ANSUR's six bony heights (:data:`~engine.skeleton.shape.HEIGHTS`,
  above the body's floor) can be matched too. The 100 mm unit makes a shift's effect on the
  millimetres (100 mm per unit) comparable with a length factor's (~300-400 mm per unit).

The 12 targets (:data:`TARGETS`: the six lengths and breadths, then the six heights) are
consistent for 10 components because ANSUR's femur and tibia are differences of its heights
(trochanterion - lateral femoral epicondyle, tibiale - lateral malleolus), as the skeleton's
are. The learned model stores a PCA basis of the training subjects' vectors (OSSO's skeleton
PCA).

**Per-subject fit** (:func:`fit_vector`): the vector whose skeleton's bony measurements
(:func:`measurements`: :meth:`SubjectSkeleton.measurements_mm` and the heights above the
floor ``SubjectSkeleton.floor_mm``) match given ones, by Gauss-Newton on
``[(m(v) - m*) / sigma; v / prior_sd]`` with a finite-difference Jacobian, to convergence.

**Regressor** (:class:`LearnedSkeleton`): ridge regression, its strength chosen per target by
K-fold cross-validation, from body features (:func:`body_features`: stature, skin-landmark
heights, lengths and skeletal breadths, trunk depths, torso tapes (chest, waist, buttocks:
:func:`torso_tapes`), limb tapes and the rule skeleton's own measurements, all measured on the
rest surface, mm) to the bony measurements :data:`TARGETS` (mm); the shape vector is then
fitted to the predicted measurements as it is to a training subject's measured ones
(:func:`fit_vector`) and clipped in the PCA basis of the training subjects' vectors (3 training
s.d. per component). Predicting the measurements rather than the vector keeps the regression
linear in what is measured (a ridge to the vector's log factors must also undo the rule
skeleton's own, body-dependent values: 0.5-1.3 % more error on the tibia, the forearm and three
heights in 5-fold cross-validation on the 3,030 training subjects). Trained by
:func:`engine.skeleton.learned_training.train_skeleton` (``intus train skeleton``) on the even-id
half of ANSUR II, each subject's body fitted to the outside measurements only
(:mod:`engine.skeleton.ansur`). Weights:
``resources/skeleton/learned_skeleton.npz`` (+ ``MODEL_CARD.md``, ``learned_skeleton.json``).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError, ModelError
from ..paths import resources_dir
from .ansur import ARM_INPUTS, INPUTS, ansur_named, arm_polyline_mm
from .shape import HEIGHTS, QUANTITIES, SHIFTS, ansur_points, bony_heights_mm, measure_bony, stretch_skeleton

#: components of the skeleton shape vector: log factors of :data:`QUANTITIES`, then the
#: vertical shifts of :data:`SHIFTS` (units of :data:`SHIFT_UNIT_MM`)
VECTOR = tuple(f"log_{q}" for q in QUANTITIES) + tuple(f"shift_{k}" for k in SHIFTS)
#: the first components are log factors
N_LOG = len(QUANTITIES)
#: mm per unit of a shift component
SHIFT_UNIT_MM = 100.0
#: what the per-subject fit matches and the learned model is judged on (mm): the six lengths
#: and breadths, then ANSUR's six bony heights above the floor
TARGETS = tuple(QUANTITIES) + tuple(HEIGHTS)
#: the shipped model
MODEL_PATH = resources_dir() / "skeleton" / "learned_skeleton.npz"
#: prior s.d. of each vector component in the per-subject fit (log units: +-25 %; shifts: 25 mm)
PRIOR_SD = 0.25
#: measurement s.d. (mm) of the per-subject fit
SIGMA_MM = 1.0
#: predicted PCA coefficients are clipped to this many training s.d.s
CLIP_SD = 3.0
#: the placement's vector fit stops at steps below this (log units: 0.04 mm on a 400 mm bone)
PLACEMENT_TOL = 1e-4
#: bounds (mm: lowest, highest) of the vertical shifts the default placement applies
#: (``shifts="bounded"``), set from anatomy: the feet's height over the sole (heel pad, arch)
#: and the iliac crest's height over the hip joints vary by about 15-20 mm between adults of
#: one stature, the shoulder girdle rests up to ~30 mm higher or lower on the thorax; the
#: knee's shift opens the femorotibial joint space (cartilage allows a few millimetres) and
#: may not close it (the femoral condyles would sink into the tibia). The predicted shifts on
#: 500 held-out ANSUR subjects (README): ankle 1.2 +- 6.2, knee 2.9 +- 3.9, pelvis -0.2 +- 8.6,
#: acromion -8.0 +- 12.8 mm (mean +- s.d.)
SHIFT_BOUNDS_MM = {"ankle": (-15.0, 15.0), "knee": (0.0, 5.0), "pelvis": (-20.0, 20.0), "acromion": (-30.0, 30.0)}
#: what the learned placement does with the vector's vertical shifts
SHIFT_MODES = ("bounded", "none", "free")
#: skin landmarks whose height above the sole is a feature
_HEIGHTS = ("acromion.R", "iliocristale.R", "trochanter.R", "femoral_epicondyle_lat.R", "malleolus_lat.R",
            "radial_styloid.R", "humeral_epicondyle_lat.R", "C7", "suprasternale", "ASIS.R")
_BREADTHS = ("pelvis_width", "pelvis_depth", "biacromial", "bicristal", "bitrochanteric", "knee_r",
             "elbow_r", "wrist_r", "ankle_r", "foot_r")
#: stature fractions of the trunk-depth sections
_DEPTH_LEVELS = (0.72, 0.62, 0.52)
#: fractions of the iliocristale -> suprasternale height of the waist tapes
_WAIST_LEVELS = (0.1, 0.2, 0.3)
FEATURES = (("stature",) + tuple(f"height_{n}" for n in _HEIGHTS) + tuple(f"breadth_{n}" for n in _BREADTHS)
            + ("upperarm_skin", "forearm_skin") + tuple(f"depth_{f:.2f}" for f in _DEPTH_LEVELS)
            + tuple(f"rules_{q}" for q in QUANTITIES)
            + ("tape_chest",) + tuple(f"tape_waist_{f:.1f}" for f in _WAIST_LEVELS) + ("tape_buttock",)
            + tuple(f"rules_{h}" for h in HEIGHTS) + ("foot_skin", "hand_skin", "tape_thigh", "tape_calf"))
#: the body's own outside measurements (:func:`engine.body.measure.measure_model` of the body
#: model's shape, ANSUR's names: what the ANSUR body fit matched, :data:`engine.skeleton.ansur.INPUTS`; mm, kg)
BODY = INPUTS
#: the core features (:func:`core_features`): the body's measurements, its sex (Anny's gender
#: parameter: 0 male, 1 female) and the measurements times it (a slope per sex)
def core_names(body: Sequence[str]) -> tuple[str, ...]:
    """The core feature names of the body measurements ``body``: each measurement, the sex,
    each measurement times the sex."""
    return tuple(f"body_{k}" for k in body) + ("female",) + tuple(f"female_x_body_{k}" for k in body)


def core_keys(names: Sequence[str]) -> tuple[str, ...]:
    """The body measurements (ANSUR names) that core features ``names`` read."""
    return tuple(n[len("body_"):] for n in names if n.startswith("body_"))


CORE = core_names(BODY)
#: the core features of a model trained on bodies fitted to the sleeve outseam too
#: (:data:`engine.skeleton.ansur.ARM_INPUTS`: ``intus train skeleton --option arm=true``); the
#: placement measures a body's outseam on its skin landmarks (:func:`engine.skeleton.ansur.arm_polyline_mm`)
CORE_ARM = core_names(ARM_INPUTS)


def measurements(skeleton: Any, floor_mm: float | None = None) -> NDArray[np.float64]:
    """The skeleton's bony measurements (mm) in :data:`TARGETS` order: the lengths and
    breadths of :meth:`SubjectSkeleton.measurements_mm`, then the bony heights above
    ``floor_mm`` (default ``skeleton.floor_mm``; NaN when neither is known), all in ANSUR's
    standing posture (:func:`engine.skeleton.shape.ansur_points` of the rest pose)."""
    p = ansur_points(skeleton, _rest_frames(skeleton))
    m = measure_bony(p)
    floor = floor_mm if floor_mm is not None else getattr(skeleton, "floor_mm", None)
    h = [np.nan] * len(HEIGHTS) if floor is None else list(bony_heights_mm(skeleton, float(floor), p).values())
    return np.array([m[q] for q in QUANTITIES] + h)


def apply_vector(skeleton: Any, v: Any, meshes: bool = True) -> Any:
    """The rule skeleton ``skeleton`` changed by the shape vector ``v`` (:data:`VECTOR`):
    each length or breadth ``m_i`` is asked to become ``m_i exp(v_i)``, and the shifts
    move by ``SHIFT_UNIT_MM * v`` mm (``meshes=False``: bone meshes left unchanged, for
    measuring)."""
    v = np.asarray(v, float).reshape(-1)
    if v.shape != (len(VECTOR),):
        raise InputError(f"a skeleton shape vector has {len(VECTOR)} components, not {v.size}")
    frames = _rest_frames(skeleton)
    m0 = measure_bony(ansur_points(skeleton, frames))
    return stretch_skeleton(skeleton, {q: float(m0[q] * np.expm1(x)) for q, x in zip(QUANTITIES, v[:N_LOG])}, meshes,
                            {k: float(SHIFT_UNIT_MM * x) for k, x in zip(SHIFTS, v[N_LOG:])}, frames, m0)


def _rest_frames(skeleton: Any) -> tuple:
    """``skeleton.rest_frames()``, kept on the skeleton for as long as its tree, rest pose and
    bony points are the same objects and values (a fit stretches one skeleton many times)."""
    key = (id(skeleton.tree), id(skeleton.bony), skeleton.q_rest.tobytes())
    hit = skeleton.__dict__.get("_rest_frames_cache")
    if hit is None or hit[0] != key:
        hit = skeleton.__dict__["_rest_frames_cache"] = (key, skeleton.rest_frames())
    return hit[1]


@dataclass
class VectorFit:
    """A per-subject fit: ``v`` (:data:`VECTOR`), the fitted measurements and residuals (mm),
    iterations and whether it converged."""

    v: NDArray[np.float64]
    measurements_mm: NDArray[np.float64]
    residual_mm: NDArray[np.float64]
    iterations: int
    converged: bool


def fit_vector(skeleton: Any, target_mm: Any, prior_sd: float = PRIOR_SD, sigma_mm: float = SIGMA_MM,
               tol: float = 1e-5, max_iterations: int = 30, step: float = 1e-4,
               hold: Mapping[int, float] | None = None) -> VectorFit:
    """The shape vector whose skeleton (:func:`apply_vector` of the rule skeleton, its floor
    ``skeleton.floor_mm`` set) has the bony measurements ``target_mm`` (:data:`TARGETS` order,
    mm; NaN targets are left out): Gauss-Newton on ``[(m(v) - target) / sigma_mm; v / prior_sd]``,
    the Jacobian started at its model (each length scaled by its own factor, each height moved
    by the shifts and lengths below it: :func:`_model_jacobian`) and updated by Broyden's
    rank-one formula while the energy falls (one evaluation per iteration), retaken by forward
    differences (step ``step``) when it does not; stops when the step's largest component is
    below ``tol`` (1e-5 is 0.004 mm on a 400 mm bone, 0.001 mm of a shift). ``hold``:
    components (index into :data:`VECTOR` -> value) held at the given values; the others are
    fitted."""
    t_all = np.asarray(target_mm, float)
    if t_all.shape != (len(TARGETS),):
        raise InputError(f"a skeleton fit takes {len(TARGETS)} target measurements ({', '.join(TARGETS)}), "
                         f"not {t_all.size}")
    ok = np.isfinite(t_all)
    t = t_all[ok]
    held = dict(hold or {})
    free = np.array([j for j in range(len(VECTOR)) if j not in held], np.int64)
    n = len(free)
    v = np.zeros(len(VECTOR))
    for j, x in held.items():
        v[j] = float(x)
    m_full = measurements(skeleton)
    if not np.isfinite(m_full[ok]).all():
        raise InputError("the skeleton's floor is not known (SubjectSkeleton.floor_mm): its bony heights "
                         "cannot be fitted")

    def meas(sk: Any) -> NDArray:  # the fitted targets only
        return measurements(sk)[ok]

    # the model Jacobian (at v = 0) is linear in the shifts: held shifts move the heights by it
    jac = _model_jacobian(m_full)[ok][:, free]
    m = meas(apply_vector(skeleton, v, False)) if held else m_full[ok]

    def energy(vv: NDArray, mm: NDArray) -> float:
        return float(((mm - t) ** 2).sum() / sigma_mm ** 2 + (vv[free] ** 2).sum() / prior_sd ** 2)

    def jacobian(vv: NDArray, mm: NDArray) -> NDArray:
        return vector_jacobian(skeleton, vv, step)[ok][:, free]

    e0 = energy(v, m)
    converged = False
    it = 0
    for it in range(1, max_iterations + 1):
        a = jac.T @ jac / sigma_mm ** 2 + np.eye(n) / prior_sd ** 2
        g = jac.T @ (m - t) / sigma_mm ** 2 + v[free] / prior_sd ** 2
        dv = -np.linalg.solve(a, g)
        v1 = v.copy()
        v1[free] += dv
        m1 = meas(apply_vector(skeleton, v1, False))
        e1 = energy(v1, m1)
        if e1 > e0 + 1e-12 * max(e0, 1.0):  # the Jacobian misleads: retake it here
            jac = jacobian(v, m)
            continue
        jac = jac + np.outer(m1 - m - jac @ dv, dv) / float(dv @ dv)  # Broyden's update
        v, m, e0 = v1, m1, e1
        if np.abs(dv).max() < tol:
            converged = True
            break
    m_out = np.full(len(TARGETS), np.nan)
    m_out[ok] = m
    return VectorFit(v, m_out, m_out - t_all, it, converged)



def vector_jacobian(skeleton: Any, v: Any, step: float = 1e-4) -> NDArray[np.float64]:
    """``d measurements / d v`` (:data:`TARGETS` x :data:`VECTOR`, mm per unit) of the rule
    skeleton ``skeleton`` at the vector ``v``, by forward differences (step ``step``)."""
    v = np.asarray(v, float)
    m = measurements(apply_vector(skeleton, v, False))
    jac = np.empty((len(TARGETS), len(VECTOR)))
    for j in range(len(VECTOR)):
        e = v.copy()
        e[j] += step
        jac[:, j] = (measurements(apply_vector(skeleton, e, False)) - m) / step
    return jac


def _model_jacobian(m0: NDArray) -> NDArray[np.float64]:
    """The model of ``d measurements / d v`` (:data:`TARGETS` x :data:`VECTOR`, mm per unit)
    at ``v = 0`` of a skeleton measuring ``m0``: each length scales with its own factor; the
    lateral malleolus height moves with the ankle shift, the tibiale with it and the tibia,
    the epicondyle with those and the knee shift, the trochanterion with those and the femur,
    the iliocristale with those and the pelvis shift, the acromion with its own shift."""
    j = np.zeros((len(TARGETS), len(VECTOR)))
    j[:N_LOG, :N_LOG] = np.diag(m0[:N_LOG])
    col = {k: N_LOG + i for i, k in enumerate(SHIFTS)}
    row = {k: N_LOG + i for i, k in enumerate(HEIGHTS)}
    u, q = SHIFT_UNIT_MM, {k: i for i, k in enumerate(QUANTITIES)}
    below = [("lateralmalleolusheight", [col["ankle"]], []),
             ("tibialheight", [col["ankle"]], ["tibia"]),
             ("lateralfemoralepicondyleheight", [col["ankle"], col["knee"]], ["tibia"]),
             ("trochanterionheight", [col["ankle"], col["knee"]], ["tibia", "femur"]),
             ("iliocristaleheight", [col["ankle"], col["knee"], col["pelvis"]], ["tibia", "femur"]),
             ("acromialheight", [col["acromion"]], [])]
    for name, shifts, lengths in below:
        j[row[name], shifts] = u
        for ln in lengths:
            j[row[name], q[ln]] = m0[q[ln]]
    return j


def core_features(body: Mapping[str, float], names: Sequence[str] = CORE) -> NDArray[np.float64]:
    """The core features ``names`` (default :data:`CORE`; :func:`core_names` of some
    measurements) of a body's measurements ``body`` (ANSUR names, mm and kg, plus
    ``"female"``: Anny's gender parameter, 0 male .. 1 female)."""
    keys = core_keys(names)
    if tuple(names) != core_names(keys):
        raise ModelError(f"unknown core features {', '.join(names)}")
    missing = [k for k in keys + ("female",) if k not in body or not np.isfinite(float(body[k]))]
    if missing:
        raise InputError(f"the body's measurements lack {', '.join(missing)}")
    m = np.array([float(body[k]) for k in keys])
    f = float(body["female"])
    return np.r_[m, f, f * m]


def body_measurements(model: Any, shape: Any, female: float | None = None) -> dict[str, float]:
    """``{BODY name: value, "female": gender}`` of a body-model shape (``(1, S)``):
    :func:`engine.body.measure.measure_model` in the model's rest pose (mm, kg; ~0.1 s), the
    sex from ``female`` or the shape's ``gender`` parameter (Anny)."""
    from ..body.measure import measure_model

    if female is None:
        female = float(model.shape_to_dict(shape).get("gender", np.nan))
    return {**ansur_named(measure_model(model, shape)), "female": float(female)}


def body_features(vertices_mm: Any, landmarks_mm: Mapping[str, Any], rules: Any) -> NDArray[np.float64]:
    """Body features (:data:`FEATURES`, mm) of a rest surface (world LPS mm, +z up), its
    skin landmarks ``{name: (3,) mm}`` and the rule skeleton placed in it: stature, skin
    landmark heights above the floor (the lowest vertex), the rules' skeletal breadths, skin
    arm lengths, trunk depths, the rule skeleton's bony measurements (lengths, breadths and
    heights above the floor), torso tapes (:func:`torso_tapes`), skin foot (heel -> toe) and
    hand (radial styloid -> third knuckle) lengths."""
    v = np.asarray(vertices_mm, float)
    floor = float(v[:, 2].min())
    stature = float(v[:, 2].max() - floor)
    lm = {k: np.asarray(p, float) for k, p in landmarks_mm.items()}
    out = [stature] + [float(lm[n][2] - floor) for n in _HEIGHTS]
    out += [1000.0 * float(rules.centres.breadths[b]) for b in _BREADTHS]
    out += [float(np.linalg.norm(lm["acromion.R"] - lm["humeral_epicondyle_lat.R"])),
            float(np.linalg.norm(lm["humeral_epicondyle_lat.R"] - lm["radial_styloid.R"]))]
    for f in _DEPTH_LEVELS:
        z = floor + f * stature
        band = v[np.abs(v[:, 2] - z) < 10.0]
        out.append(float(np.ptp(band[:, 1])) if len(band) else 0.0)
    m_rules = measurements(rules, floor)
    out += m_rules[:N_LOG].tolist()
    out += torso_tapes(v, lm)
    out += m_rules[N_LOG:].tolist()
    out += [float(np.linalg.norm(lm["heel.R"] - lm["toe.R"])), float(np.linalg.norm(lm["radial_styloid.R"] - lm["MCP3.R"]))]
    out += leg_tapes(v, lm)
    return np.array(out)


def leg_tapes(vertices_mm: NDArray, lm: Mapping[str, NDArray]) -> list[float]:
    """Right thigh and calf tapes (mm; :func:`engine.body.measure.band_tape`, the other leg
    kept out by a left-right limit at the body's mid-plane): the thigh 30 % of the way from the
    skin trochanter down to the lateral femoral epicondyle, the calf 30 % of the way from the
    epicondyle down to the lateral malleolus; each about the midpoint of the lateral and medial
    landmarks below it (the knee's, the ankle's)."""
    from ..body.measure import band_tape

    mid_x = 0.5 * float(lm["ASIS.R"][0] + lm["ASIS.L"][0])
    knee = 0.5 * (lm["femoral_epicondyle_lat.R"] + lm["femoral_epicondyle_med.R"])
    ankle = 0.5 * (lm["malleolus_lat.R"] + lm["malleolus_med.R"])
    tr, ep, ma = (float(lm[k][2]) for k in ("trochanter.R", "femoral_epicondyle_lat.R", "malleolus_lat.R"))
    thigh = band_tape(vertices_mm, tr - 0.3 * (tr - ep), knee, abs(float(knee[0]) - mid_x))
    calf = band_tape(vertices_mm, ep - 0.3 * (ep - ma), ankle, abs(float(ankle[0]) - mid_x))
    return [thigh, calf]


def torso_tapes(vertices_mm: NDArray, lm: Mapping[str, NDArray]) -> list[float]:
    """Torso tapes (mm; :func:`engine.body.measure.band_tape` on the vertices, arms kept out
    by a left-right limit from the skin acromions' half distance ``h``): the chest (largest
    tape 15-45 % of the iliocristale -> suprasternale height ``d`` below the suprasternale,
    within 0.8 ``h``), the waist at :data:`_WAIST_LEVELS` of ``d`` above the iliocristale
    (within 0.9 ``h``) and the buttocks (largest tape from 30 % of the trochanter ->
    iliocristale height below the trochanter up to the iliocristale, within 1.2 ``h``) --
    after ANSUR's chest, waist and buttock circumferences."""
    from ..body.measure import band_tape

    mid = 0.5 * (lm["acromion.R"] + lm["acromion.L"])
    half = 0.5 * abs(float(lm["acromion.R"][0] - lm["acromion.L"][0]))
    su, il, tr = float(lm["suprasternale"][2]), float(lm["iliocristale.R"][2]), float(lm["trochanter.R"][2])
    d = su - il
    v = vertices_mm[(vertices_mm[:, 2] > tr - 0.3 * (il - tr) - 10.0) & (vertices_mm[:, 2] < su + 10.0)]
    chest = max(band_tape(v, z, mid, 0.8 * half) for z in np.linspace(su - 0.45 * d, su - 0.15 * d, 7))
    waist = [band_tape(v, il + f * d, mid, 0.9 * half) for f in _WAIST_LEVELS]
    butt = max(band_tape(v, z, mid, 1.2 * half) for z in np.linspace(tr - 0.3 * (il - tr), il, 7))
    return [chest, *waist, butt]


_ARRAYS = ("x_mean", "x_sd", "coef", "intercept", "v_mean", "basis", "z_sd", "alpha", "scale")


@dataclass(frozen=True, eq=False)
class LearnedSkeleton:
    """The regressor body -> bony measurements, and the skeleton shape space (see the module
    docstring).

    ``features`` name the inputs: the :data:`CORE` features first when the model uses them
    (``n_core`` of them), then surface features of :data:`FEATURES`; ``x_mean``, ``x_sd``
    standardise them; ``coef`` (F, T), ``intercept`` (T,) predict the bony measurements
    :data:`TARGETS` (mm; per target a ridge of strength ``alpha[t]`` with the surface features
    scaled by ``scale[t]`` at training, i.e. penalised ``1 / scale^2`` times more: folded into
    ``coef``). ``surface``: the model of the surface features alone, used for a body whose
    measurements are not known. ``v_mean``, ``basis`` (K, D; rows orthonormal), ``z_sd``: the
    PCA of the training subjects' fitted shape vectors (OSSO's skeleton PCA): a vector fitted to
    predicted measurements has its coordinates ``z = (v - v_mean) @ basis.T`` clipped to
    :data:`CLIP_SD` times their training s.d. (:meth:`clip`), so that a body far from the
    training range gets a plausible skeleton."""

    x_mean: NDArray[np.float64]
    x_sd: NDArray[np.float64]
    coef: NDArray[np.float64]
    intercept: NDArray[np.float64]
    v_mean: NDArray[np.float64]
    basis: NDArray[np.float64]
    z_sd: NDArray[np.float64]
    alpha: NDArray[np.float64]
    scale: NDArray[np.float64]
    features: tuple[str, ...] = FEATURES
    n_core: int = 0
    surface: "LearnedSkeleton | None" = None

    def predict(self, x: Any, body: Mapping[str, float] | NDArray | None = None) -> NDArray[np.float64]:
        """Bony measurements ``(N, T)`` (or ``(T,)``; mm, :data:`TARGETS`) of surface-feature
        rows ``x`` ``(N, F)`` (or ``(F,)``: the model's surface features, or all of
        :data:`FEATURES`), with the body's measurements ``body`` for a model that uses them
        (one body's ``{name: value}``: :func:`body_measurements`, or core-feature rows
        ``(N, n_core)``: :func:`core_features`); without them the ``surface`` model answers."""
        xa = np.asarray(x, float)
        one = xa.ndim == 1
        xa = np.atleast_2d(xa)
        if self.n_core:
            if body is None:
                if self.surface is None:
                    raise ModelError("this learned skeleton needs the body's measurements (stature, weight, "
                                     "girths, sex)")
                return self.surface.predict(x)
            rows = (core_features(body, self.features[:self.n_core]) if isinstance(body, Mapping)
                    else np.asarray(body, float))
            core = np.broadcast_to(rows, (len(xa), self.n_core))
        surf = self.features[self.n_core:]
        if xa.shape[1] == len(FEATURES) and surf != FEATURES:  # a model of fewer surface features
            xa = xa[:, [FEATURES.index(f) for f in surf]]
        if self.n_core:
            xa = np.c_[core, xa]
        m = ((xa - self.x_mean) / self.x_sd) @ self.coef + self.intercept
        return m[0] if one else m

    def clip(self, v: Any) -> NDArray[np.float64]:
        """Shape vectors ``v`` (D,) or (N, D) with their PCA coordinates clipped to
        :data:`CLIP_SD` training s.d.s."""
        va = np.asarray(v, float)
        z = (va - self.v_mean) @ self.basis.T
        return va + (np.clip(z, -CLIP_SD * self.z_sd, CLIP_SD * self.z_sd) - z) @ self.basis

    def _arrays(self, prefix: str = "") -> dict[str, Any]:
        out: dict[str, Any] = {prefix + k: np.asarray(getattr(self, k), float) for k in _ARRAYS}
        out[prefix + "features"] = np.array(self.features)
        out[prefix + "n_core"] = np.array(self.n_core)
        return out

    def save(self, path: str | Path, meta: Mapping[str, Any] | None = None) -> None:
        """Write the weights (NPZ, no pickled objects) atomically."""
        from ..atomic import write_npz_atomic

        arrays = self._arrays()
        if self.surface is not None:
            arrays.update(self.surface._arrays("surface_"))
        write_npz_atomic(path, **arrays, targets=np.array(TARGETS), vector=np.array(VECTOR),
                         meta=np.array(json.dumps(dict(meta or {}), sort_keys=True)))

    @classmethod
    def load(cls, path: str | Path) -> "LearnedSkeleton":
        p = Path(path)
        if not p.is_file():
            raise ModelError(f"the learned skeleton model {p} is missing: regenerate it with "
                             "'intus train skeleton', or place the skeleton with skeleton='rules'")
        try:
            with np.load(p, allow_pickle=False) as z:
                targets = tuple(str(f) for f in z["targets"]) if "targets" in z.files else ()
                vec = tuple(str(f) for f in z["vector"])
                parts = [cls._from(z, pre, p) for pre in ("", "surface_") if pre + "coef" in z.files]
        except (OSError, ValueError, KeyError) as e:
            raise ModelError(f"{p} is not a learned skeleton model of this Intus ({e}): regenerate it with "
                             "'intus train skeleton'") from None
        if targets != TARGETS or vec != VECTOR:
            raise ModelError(f"{p} was trained for other measurements or another skeleton vector (or by an "
                             "earlier Intus that regressed the vector itself): regenerate it with "
                             "'intus train skeleton'")
        if len(parts) == 2:
            from dataclasses import replace

            return replace(parts[0], surface=parts[1])
        return parts[0]

    @classmethod
    def _from(cls, z: Any, prefix: str, p: Path) -> "LearnedSkeleton":
        feats = tuple(str(f) for f in z[prefix + "features"])
        n_core = int(z[prefix + "n_core"])
        arrays = {k: np.asarray(z[prefix + k], float) for k in _ARRAYS}
        if (feats[:n_core] not in (CORE[:n_core], CORE_ARM) or not set(feats[n_core:]) <= set(FEATURES)
                or arrays["coef"].shape != (len(feats), len(TARGETS)) or arrays["basis"].shape[1:] != (len(VECTOR),)):
            raise ModelError(f"{p} was trained for other features: regenerate it with 'intus train skeleton'")
        return cls(**arrays, features=feats, n_core=n_core)


@lru_cache(maxsize=4)
def learned_model(path: str | None = None) -> LearnedSkeleton:
    """The shipped learned skeleton (or the one at ``path``), cached."""
    return LearnedSkeleton.load(path or MODEL_PATH)


def learned_skeleton(rules: Any, vertices_mm: Any, landmarks_mm: Mapping[str, Any],
                     model: LearnedSkeleton | None = None, shifts: str = "bounded",
                     body: Mapping[str, float] | None = None) -> Any:
    """The learned skeleton of a body: the bony measurements :data:`TARGETS` predicted from the
    body's features (:meth:`LearnedSkeleton.predict`), the shape vector fitted to them
    (:func:`fit_vector`, as for the training subjects) and clipped in the training vectors' PCA
    basis (:meth:`LearnedSkeleton.clip`), the rule skeleton ``rules`` changed by it
    (``skeleton.shape_vector`` set; the floor, where ``rules`` lacks it, is the body's lowest
    vertex). ``body``: the body's own measurements and sex (:func:`body_measurements`), which
    the model's core features read (the sleeve outseam of a model trained with the arm is
    taken on the skin landmarks when ``body`` lacks it); without them, or when one cannot be
    taken on this body, the model of the surface features alone predicts (a little less
    accurately: README).

    ``shifts`` (:data:`SHIFT_MODES`): what becomes of the vector's vertical shifts, which match
    ANSUR's bony heights by moving sub-skeletons against each other (the feet stretched
    vertically, the femur against the tibia, the ilium stretched, the shoulder girdle moved);
    the six lengths and breadths do not depend on them:

    * ``"bounded"`` (``skeleton.placement = "learned"``, the default placement): each shift
      within :data:`SHIFT_BOUNDS_MM`; where a fitted shift lies beyond its bound it is held at
      the bound and the rest of the vector is fitted again (the lengths then take up what the
      shift cannot, e.g. the knee's);
    * ``"none"`` (``"learned-lengths"``): the lengths and breadths only, the shifts 0;
    * ``"free"`` (``"learned-heights"``): the whole vector as fitted."""
    if shifts not in SHIFT_MODES:
        raise InputError(f"unknown shift mode {shifts!r}: use one of {', '.join(SHIFT_MODES)}")
    mdl = model or learned_model()
    if getattr(rules, "floor_mm", None) is None:
        from dataclasses import replace

        rules = replace(rules, floor_mm=float(np.asarray(vertices_mm, float)[:, 2].min()))
    if body is not None and "sleeveoutseam" not in body:  # what a model trained with the arm reads
        body = {**body, "sleeveoutseam": arm_polyline_mm(landmarks_mm)}
    if body is not None and mdl.n_core and not all(np.isfinite(float(body.get(k, np.nan)))
                                                   for k in core_keys(mdl.features[:mdl.n_core])):
        body = None  # a measurement the model reads cannot be taken on this body: the surface model
    m = mdl.predict(body_features(vertices_mm, landmarks_mm, rules), body)
    # the whole vector is fitted and clipped (the lengths and breadths do not depend on the
    # shifts, but the PCA basis couples them)
    v = mdl.clip(fit_vector(rules, m, tol=PLACEMENT_TOL).v)
    if shifts == "none":
        v = np.r_[v[:N_LOG], np.zeros(len(v) - N_LOG)]
    elif shifts == "bounded":
        lo, hi = (np.array([SHIFT_BOUNDS_MM[k][i] for k in SHIFTS]) / SHIFT_UNIT_MM for i in (0, 1))
        held = np.clip(v[N_LOG:], lo, hi)
        out = held != v[N_LOG:]
        if out.any():
            hold = {N_LOG + i: float(held[i]) for i in np.flatnonzero(out)}
            v = mdl.clip(fit_vector(rules, m, tol=PLACEMENT_TOL, hold=hold).v)
            for j, x in hold.items():
                v[j] = x
        v[N_LOG:] = np.clip(v[N_LOG:], lo, hi)  # the clip in the PCA basis may move them again
    sk = apply_vector(rules, v)
    sk.placement = {"bounded": "learned", "none": "learned-lengths", "free": "learned-heights"}[shifts]
    sk.shape_vector = v
    return sk


# -- training --------------------------------------------------------------------------------
def pca(v: NDArray, keep: float = 0.9999) -> tuple[NDArray, NDArray, NDArray]:
    """(mean, basis (K, D) orthonormal rows, explained variance ratios of all D) of rows
    ``v``; K components explain at least ``keep`` of the variance."""
    mean = v.mean(0)
    _, s, vt = np.linalg.svd(v - mean, full_matrices=False)
    ratio = s ** 2 / max(float((s ** 2).sum()), 1e-300)
    k = int(np.searchsorted(np.cumsum(ratio), keep) + 1)
    return mean, vt[: min(k, len(s))], ratio


def ridge(x: NDArray, y: NDArray, alpha: Any) -> tuple[NDArray, NDArray]:
    """Ridge on standardised ``x``, one strength per output column (``alpha`` scalar or
    (K,)): (coef (F, K), intercept (K,))."""
    ym = y.mean(0)
    f = x.shape[1]
    alphas = np.broadcast_to(np.asarray(alpha, float), (y.shape[1],))
    xc = x - x.mean(0)
    coef = np.empty((f, y.shape[1]))
    for a in np.unique(alphas):
        cols = np.flatnonzero(alphas == a)
        coef[:, cols] = np.linalg.solve(xc.T @ xc + a * len(x) * np.eye(f), xc.T @ (y[:, cols] - ym[cols]))
    return coef, ym - x.mean(0) @ coef


def _folds(n: int, k: int, seed: int) -> NDArray[np.int64]:
    return np.random.default_rng(seed).permutation(np.arange(n) % k)


def cross_validate(x: NDArray, truth: NDArray, alphas: Sequence[float], folds: int, seed: int, n_core: int = 0,
                   scales: Sequence[float] = (1.0,)) -> dict[str, Any]:
    """K-fold cross-validation of the regressor (standardisation and ridge refitted per fold)
    from features ``x`` (N, F; the first ``n_core`` the core features) to the bony
    measurements ``truth`` (N, :data:`TARGETS`, mm), for each ridge strength and each scale
    of the surface features (``scales``; 0 leaves them out); each target takes the pair of
    least MAE. Returns ``alpha`` and ``scale`` (T,), the per-target ``mae`` and ``bias`` (mm)
    there, ``mae_by_alpha`` (at the best scale per target) and the cross-validated
    ``predicted_mm`` (N, T). A placed skeleton measures what is predicted to the vector fit's
    residual (< 0.5 mm; clipping aside)."""
    fold = _folds(len(x), folds, seed)
    cs = tuple(scales) if n_core else (1.0,)
    t_n = truth.shape[1]
    errs = np.empty((len(cs), len(alphas), t_n))
    preds: dict[tuple[int, int], NDArray] = {}
    for (i, c), (j, a) in ((ic, ja) for ic in enumerate(cs) for ja in enumerate(alphas)):
        p = np.empty_like(truth)
        for f in range(folds):
            tr, te = fold != f, fold == f
            p[te] = _regressor(x[tr], truth[tr], a, n_core, c).predict(x[te][:, n_core:], x[te][:, :n_core])
        preds[i, j] = p
        errs[i, j] = np.abs(p - truth).mean(0)
    bs, ba = np.unravel_index(errs.reshape(-1, t_n).argmin(0), errs.shape[:2])
    pred = np.stack([preds[bs[t], ba[t]][:, t] for t in range(t_n)], 1)
    return {"alpha": np.array([alphas[j] for j in ba], float), "scale": np.array([cs[i] for i in bs], float),
            "mae": np.abs(pred - truth).mean(0), "bias": (pred - truth).mean(0),
            "mae_by_alpha": {float(a): errs[bs, j, np.arange(t_n)].tolist() for j, a in enumerate(alphas)},
            "predicted_mm": pred}


def _regressor(x: NDArray, truth: NDArray, alpha: Any, n_core: int = 0, scale: Any = 1.0,
               core: Sequence[str] = CORE) -> LearnedSkeleton:
    """The ridge part alone (no shape space: a zero-length PCA basis): features ``x`` (the
    first ``n_core`` core, named by ``core``), strength ``alpha`` and surface-feature scale
    ``scale`` (scalars or per target)."""
    t = truth.shape[1]
    alphas = np.broadcast_to(np.asarray(alpha, float), (t,))
    scales = np.broadcast_to(np.asarray(scale, float), (t,))
    x_mean, x_sd = x.mean(0), x.std(0)
    x_sd = np.where(x_sd > 1e-9, x_sd, 1.0)
    z = (x - x_mean) / x_sd
    coef, icpt = np.zeros((x.shape[1], t)), np.zeros(t)
    for a, c in sorted({(float(a), float(c)) for a, c in zip(alphas, scales)}):
        cols = np.flatnonzero((alphas == a) & (scales == c))
        w = np.r_[np.ones(n_core), np.full(x.shape[1] - n_core, c)]
        keep = w > 0
        k, i = ridge(z[:, keep] * w[keep], truth[:, cols], a)
        coef[np.ix_(keep, cols)] = k * w[keep][:, None]
        icpt[cols] = i
    d = len(VECTOR)
    core = tuple(core[:n_core]) + tuple(f"core_{j}" for j in range(len(core), n_core))  # other core columns: benchmarks
    surf = FEATURES if x.shape[1] == n_core + len(FEATURES) else tuple(f"surface_{j}" for j in range(x.shape[1] - n_core))
    names = core + surf
    return LearnedSkeleton(x_mean, x_sd, coef, icpt, np.zeros(d), np.zeros((0, d)), np.zeros(0), alphas.copy(),
                           scales.copy(), names, n_core)


def _fit(x: NDArray, truth: NDArray, v: NDArray, alpha: Any, keep: float = 0.9999, n_core: int = 0,
         scale: Any = 1.0, surface: LearnedSkeleton | None = None, core: Sequence[str] = CORE) -> LearnedSkeleton:
    """The learned skeleton of training features ``x`` (the first ``n_core`` core), bony
    measurements ``truth`` and fitted shape vectors ``v``: the ridge with strengths ``alpha``
    and surface scales ``scale`` (per target), the vectors' PCA, and ``surface`` (the model for
    bodies without measurements)."""
    reg = _regressor(x, truth, alpha, n_core, scale, core)
    v_mean, basis, _ = pca(v, keep)
    z = (v - v_mean) @ basis.T
    return LearnedSkeleton(reg.x_mean, reg.x_sd, reg.coef, reg.intercept, v_mean, basis, z.std(0) + 1e-12, reg.alpha,
                           reg.scale, reg.features, n_core, surface)
