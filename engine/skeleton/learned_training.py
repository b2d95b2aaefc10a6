"""Training the learned skeleton (:mod:`engine.skeleton.learned`) on ANSUR II: the pairs
(body fitted to the outside measurements, skeleton shape vector fitted to the bony ones) of the
training half, the cross-validated ridge regressor, its metrics and model card.

Kept apart from :mod:`engine.skeleton.learned` (what placement applies) because training
places rule skeletons (:mod:`engine.skeleton.placement`), which imports the learned model:
this way there is no import circle. Run by ``intus train skeleton``.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError
from .learned import (CORE, CORE_ARM, FEATURES, MODEL_PATH, TARGETS, VECTOR, _fit, _folds, body_features,
                      core_features, cross_validate, fit_vector, learned_model, measurements, pca)


@dataclass
class TrainingSet:
    """Per training subject: ``ids``, ``sex``, features ``x`` (N, F), fitted vectors ``v``
    (N, D), ANSUR truth ``truth`` (N, :data:`TARGETS`, mm) and outside inputs (mm / kg); the
    rule skeleton's measurements ``m_rules`` (N, T), the fitted skeleton's ``m_fit`` (N, T), the
    vector fit's residuals (mm)."""

    ids: NDArray[np.int64]
    sex: NDArray
    x: NDArray[np.float64]
    v: NDArray[np.float64]
    truth: NDArray[np.float64]
    inputs: NDArray[np.float64]
    m_rules: NDArray[np.float64]
    m_fit: NDArray[np.float64]
    fit_residual_mm: NDArray[np.float64]
    #: the body fit's residuals (:data:`engine.skeleton.ansur.INPUTS`, mm; kg)
    body_residual: NDArray[np.float64]

    #: the array fields, in order (all of them: a training set is plain arrays)
    FIELDS = ("ids", "sex", "x", "v", "truth", "inputs", "m_rules", "m_fit", "fit_residual_mm", "body_residual")

    def to_bytes(self) -> bytes:
        """NPZ bytes (no pickled objects: :meth:`from_bytes` reads them with ``allow_pickle=False``)."""
        import io

        buf = io.BytesIO()
        np.savez(buf, **{f: getattr(self, f) for f in self.FIELDS if f != "sex"}, sex=np.asarray(self.sex).astype(str))
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, blob: bytes) -> "TrainingSet":
        import io

        with np.load(io.BytesIO(blob), allow_pickle=False) as z:
            return cls(*(z[f] for f in cls.FIELDS))

    @classmethod
    def concatenate(cls, parts: Sequence["TrainingSet"]) -> "TrainingSet":
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in cls.FIELDS))


def _training_chunk(job: tuple) -> bytes:
    """One worker's share of :func:`training_set` (a process of its own: Anny built there),
    returned as plain arrays (:meth:`TrainingSet.to_bytes`: NPZ, nothing pickled)."""
    from ..body.model import cpu_fit_mode

    rows, samples, degree, seed, cache, threads, body_cache, bodies_only, arm = job
    with cpu_fit_mode(threads):
        ts = training_set(rows, samples, degree, seed, cache=cache, body_cache=body_cache, bodies_only=bodies_only,
                          arm=arm)
    return ts.to_bytes()


#: what a cached body fit depends on besides the subject (see :func:`training_set`)
def _body_key(samples: int, degree: int, seed: int, arm: bool = False) -> str:
    from .ansur import AGE_YEARS, FREE, fit_setting

    return repr((FREE, *fit_setting(arm), AGE_YEARS, samples, degree, seed))


def body_cache_dir(cache: Path, samples: int, degree: int, seed: int, arm: bool = False) -> Path:
    """Where the training subjects' body fits are cached (one NPZ per subject id): a folder per
    body-fit setting (:func:`_body_key`'s digest in its name), so that fits of other settings
    stay where they are."""
    import hashlib

    digest = hashlib.sha1(_body_key(samples, degree, seed, arm).encode()).hexdigest()[:8]
    return Path(cache) / f"train_bodies_n{samples}_d{degree}_s{seed}_{digest}"


def _cached_body(model: Any, f: Path, key: str, sex: str) -> Any:
    """The body fit saved in ``f`` (None when absent or of other settings), its surface rebuilt
    by one Anny evaluation."""
    import torch

    from .ansur import BodyFit

    if not f.is_file():
        return None
    try:
        with np.load(f, allow_pickle=False) as z:
            if str(z["key"]) != key:
                return None
            b = BodyFit(z["x"], z["local"], {}, z["start_residual"], z["residual"], None, None, int(z["evaluations"]),
                        bool(z["converged"]))
    except (OSError, ValueError, KeyError):
        return None
    with torch.no_grad():
        o = model(model.shape_from_dict(b.phenotype(sex)), model.zero_pose())
    b.vertices, b.joints = o.vertices[0].double().numpy(), o.joints[0].double().numpy()
    return b


def _save_body(f: Path, key: str, b: Any) -> None:
    from ..atomic import write_npz_atomic

    write_npz_atomic(f, key=np.array(key), x=b.x, local=b.local, start_residual=b.start_residual,
                     residual=b.residual, evaluations=np.array(b.evaluations), converged=np.array(b.converged))


def training_set(rows: Sequence[dict], samples: int = 256, degree: int = 3, seed: int = 0,
                 progress: Any = None, cancel: Any = None, model: Any = None,
                 cache: Path | None = None, workers: int = 1, threads: int = 1,
                 body_cache: Path | None = None, bodies_only: bool = False, arm: bool = False) -> TrainingSet:
    """Pairs (body, skeleton) for ANSUR subjects ``rows``: each body fitted to the outside
    measurements (:func:`engine.skeleton.ansur.fit_body`: surrogate start, then exact steps on
    the real body with Anny's girth changes), the rule skeleton placed in it, its features
    and the shape vector fitted to the subject's bony measurements and heights
    (:func:`fit_vector`).

    ``body_cache`` (a folder; only meaningful with the default ``model``): each subject's body
    fit (phenotype and local changes) is saved there by subject id and reused, so a retrain
    after a change of the skeleton vector or features costs one Anny evaluation per subject.
    ``workers > 1`` (only with the default ``model``) splits the subjects into that many
    contiguous chunks run in their own processes (``threads`` torch threads each); the result
    is the same as with one (each subject's fit depends on that subject only), but progress
    is reported per chunk and cancelling waits for the running chunks. ``bodies_only`` (with a
    ``body_cache``) only fits and caches the bodies: the pairs it returns have ids only.
    ``arm``: the bodies are fitted to the sleeve outseam too (:data:`engine.skeleton.ansur.ARM_INPUTS`)."""
    from ..jobs import no_progress
    from .ansur import ansur_inputs, ansur_targets, fit_body, fit_inputs, fit_model, surrogate
    from .landmarks import anny_landmarks
    from .placement import generic_skeleton, place_skeleton

    prog = progress or no_progress()
    mdl = model or fit_model(arm)
    inputs = fit_inputs(arm)
    lms = anny_landmarks()
    g = generic_skeleton()
    sexes = sorted({r["sex"] for r in rows})
    surs = {}
    for i, s in enumerate(sexes):
        sub = prog.sub(0.3 * i / len(sexes), 0.3 * (i + 1) / len(sexes))
        surs[s] = surrogate(mdl, s, samples, seed, cache, degree, log=lambda msg: sub(0.5, msg))
        if cancel is not None:
            cancel.raise_if_cancelled()
    if workers > 1 and model is None and len(rows) >= 2 * workers:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        bounds = np.linspace(0, len(rows), workers + 1).round().astype(int)
        jobs = [(list(rows[a:b]), samples, degree, seed, cache, threads, body_cache, bodies_only, arm)
                for a, b in zip(bounds[:-1], bounds[1:])]
        parts = []
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
            for k, blob in enumerate(ex.map(_training_chunk, jobs)):
                part = TrainingSet.from_bytes(blob)
                parts.append(part)
                prog(0.3 + 0.65 * (k + 1) / workers, f"chunk {k + 1}/{workers} ({len(part.ids)} subjects)")
                if cancel is not None:
                    cancel.raise_if_cancelled()
        return TrainingSet.concatenate(parts)
    key = _body_key(samples, degree, seed, arm)
    cols: dict[str, list] = {f: [] for f in TrainingSet.FIELDS}
    t0 = time.perf_counter()
    for i, r in enumerate(rows):
        if cancel is not None:
            cancel.raise_if_cancelled()
        target = ansur_inputs(r, inputs)
        f_body = None if body_cache is None else Path(body_cache) / f"{int(r['id'])}_{r['sex']}.npz"
        body = None if f_body is None else _cached_body(mdl, f_body, key, r["sex"])
        if body is None:
            body = fit_body(mdl, surs[r["sex"]], r["sex"], target, arm=arm)
            if f_body is not None:
                _save_body(f_body, key, body)
        if bodies_only:
            cols["ids"].append(r["id"])
            cols["sex"].append(r["sex"])
            continue
        verts = body.vertices
        sk = place_skeleton(verts, lms, g, skeleton="rules")
        t = ansur_targets(r)
        fit = fit_vector(sk, t)
        for name, val in (("ids", r["id"]), ("sex", r["sex"]), ("x", body_features(verts, lms.as_dict(verts), sk)),
                          ("v", fit.v), ("truth", t), ("inputs", [target[k] for k in inputs]),
                          ("m_rules", measurements(sk)), ("m_fit", fit.measurements_mm),
                          ("fit_residual_mm", fit.residual_mm),
                          ("body_residual", body.residual)):
            cols[name].append(val)
        prog(0.3 + 0.65 * (i + 1) / len(rows), f"subject {i + 1}/{len(rows)} ({time.perf_counter() - t0:.0f} s)")
    n_t, n_v = len(TARGETS), len(VECTOR)
    empty = {"x": (0, len(FEATURES)), "v": (0, n_v), "truth": (0, n_t), "inputs": (0, len(inputs)),
             "m_rules": (0, n_t), "m_fit": (0, n_t), "fit_residual_mm": (0, n_t),
             "body_residual": (0, len(inputs))}
    return TrainingSet(*(np.array(cols[f]) if (cols[f] and len(cols[f]) == len(cols["ids"])) or f not in empty else np.zeros(empty[f])
                         for f in TrainingSet.FIELDS))


def save_training_set(ts: TrainingSet, path: Path) -> None:
    """The training pairs as NPZ (no pickles; the skeletons as their measurements ``m_rules``,
    ``m_fit``), for benchmarks that fit other regressors on the same bodies."""
    from ..atomic import write_npz_atomic

    write_npz_atomic(path, ids=ts.ids, sex=ts.sex.astype(str), x=ts.x, v=ts.v, truth=ts.truth, inputs=ts.inputs,
                     m_rules=ts.m_rules, m_fit=ts.m_fit, features=np.array(FEATURES),
                     targets=np.array(TARGETS), vector=np.array(VECTOR), body_residual=ts.body_residual)


#: ridge strengths tried by the cross-validation (on standardised features; large: the mean correction)
ALPHAS = (1e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0, 3.0, 10.0, 100.0)
#: scales of the surface features beside the core ones tried by the cross-validation (0: left out)
SCALES = (0.0, 0.03, 0.1, 0.3, 1.0)


def core_rows(ts: TrainingSet) -> NDArray[np.float64]:
    """The core features (:data:`CORE`, or :data:`CORE_ARM` for bodies fitted to the outseam
    too) of the training subjects' fitted bodies: their measurements (the outside inputs plus
    the body fit's residuals: what the body itself measures) and sex."""
    from .ansur import ARM_INPUTS, fit_inputs

    arm = ts.inputs.shape[1] == len(ARM_INPUTS)
    core, meas = (CORE_ARM if arm else CORE), ts.inputs + ts.body_residual
    return np.array([core_features({**dict(zip(fit_inputs(arm), m)), "female": float(sx == "F")}, core)
                     for m, sx in zip(meas, ts.sex)])


def linear_baseline_cv(ts: TrainingSet, folds: int, seed: int) -> NDArray[np.float64]:
    """K-fold MAE (mm) of the linear regression from the outside inputs and sex (same folds)."""
    d = np.c_[np.ones(len(ts.inputs)), ts.inputs, (ts.sex == "F").astype(float)]
    fold = _folds(len(d), folds, seed)
    pred = np.empty_like(ts.truth)
    for f in range(folds):
        tr, te = fold != f, fold == f
        pred[te] = d[te] @ np.linalg.lstsq(d[tr], ts.truth[tr], rcond=None)[0]
    return np.abs(pred - ts.truth).mean(0)


def train_skeleton(out: str | Path | None = None, data: str | Path | None = None, subjects: int | None = None,
                   seed: int = 0, threads: int = 1, samples: int = 256, degree: int = 3, folds: int = 5,
                   progress: Any = None, cancel: Any = None, model: Any = None, workers: int = 2,
                   cached_only: bool = False, bodies_only: bool = False, arm: bool = False) -> dict[str, Any]:
    """Train the learned skeleton (see the module docstring) on the even-id half of ANSUR II
    (``subjects`` of them drawn with ``seed``, sexes in proportion; None, the default: all
    3,030) and write
    ``learned_skeleton.npz``, ``learned_skeleton.json`` (metrics) and ``MODEL_CARD.md`` to
    ``out`` (default ``resources/skeleton``). ``data``: a folder with ANSUR II's two CSV
    tables (default: nimblephysics'). Deterministic for given arguments and ``threads``
    (torch intra-op threads), whatever ``workers`` (processes for the per-subject fits;
    default 2). With the default body model each subject's body fit is cached
    (:func:`body_cache_dir` under ``$INTUS_CACHE_DIR/ansur``): a first run on all subjects
    (``intus train skeleton``) is estimated at ~15-20 min on 2 idle cores from per-subject
    times (not measured end to end: on a machine loaded 7-9 the body fits ran at 27-47
    subjects a minute), a retrain after a change of the vector or the features from the
    cache took 7 min for 1,046 subjects under load ~5. The subjects are fitted in an order shuffled with ``seed``,
    so that the body fits cached by a stopped run are a random sample of them;
    ``cached_only`` trains on those only (the subjects whose body fit is cached);
    ``bodies_only`` only fits and caches the bodies (nothing is trained or written; returns
    ``{"bodies": n}``). ``arm``: the bodies are fitted to the sleeve outseam too
    (:data:`engine.skeleton.ansur.ARM_INPUTS`, their own cache) and the model's core features
    are :data:`CORE_ARM` (the placement measures the outseam on the body's skin landmarks).
    Returns the metrics."""
    from ..body.model import cpu_fit_mode
    from ..jobs import no_progress
    from ..paths import cache_dir
    from .ansur import TOLERANCE, fit_inputs, load_ansur, split

    t0 = time.perf_counter()
    prog = progress or no_progress()
    out_dir = Path(out) if out is not None else MODEL_PATH.parent
    rows = load_ansur(data)
    train, test = split(rows)
    if subjects is not None and subjects < len(train):
        pick = np.sort(np.random.default_rng(seed).choice(len(train), size=int(subjects), replace=False))
        train = [train[i] for i in pick]
    train = [train[i] for i in np.random.default_rng(seed + 1).permutation(len(train))]
    cache = cache_dir() / "ansur"
    bodies = body_cache_dir(cache, samples, degree, seed, bool(arm)) if model is None else None
    if cached_only:
        have = {f.name for f in bodies.glob("*.npz")} if bodies is not None and bodies.is_dir() else set()
        train = [r for r in train if f"{int(r['id'])}_{r['sex']}.npz" in have]
    if len(train) < 2 * folds:
        raise InputError(f"{len(train)} training subjects are too few for {folds}-fold cross-validation")
    with cpu_fit_mode(threads):
        ts = training_set(train, samples, degree, seed, prog.sub(0.0, 0.9), cancel, model, cache, int(workers),
                          threads, bodies, bool(bodies_only) and bodies is not None, bool(arm))
    if bodies_only:
        prog(1.0, f"{len(ts.ids)} body fits cached in {bodies}")
        return {"bodies": int(len(ts.ids)), "cache": str(bodies)}
    save_training_set(ts, cache / f"training_{'arm_' if arm else ''}set_n{len(ts.ids)}_s{seed}.npz")
    x_core = core_rows(ts)
    core, inputs = (CORE_ARM if arm else CORE), fit_inputs(bool(arm))
    cv = cross_validate(np.c_[x_core, ts.x], ts.truth, ALPHAS, folds, seed, len(core), SCALES)
    cv_s = cross_validate(ts.x, ts.truth, ALPHAS, folds, seed)
    final = _fit(np.c_[x_core, ts.x], ts.truth, ts.v, cv["alpha"], n_core=len(core), scale=cv["scale"], core=core,
                 surface=_fit(ts.x, ts.truth, ts.v, cv_s["alpha"]))
    m_rules = ts.m_rules
    _, _, ratio = pca(ts.v)
    tq = list(TARGETS)
    metrics = {
        "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "data": "ANSUR II (nimblephysics' tables)" if data is None else str(data),
        "split": "training half: even subject ids; held out (never used here): odd ids",
        "subjects": int(len(ts.ids)), "men": int((ts.sex == "M").sum()), "women": int((ts.sex == "F").sum()),
        "training_half": len(rows) - len(test), "cached_only": bool(cached_only), "seed": seed, "threads": threads, "surrogate_samples": samples,
        "surrogate_degree": degree, "folds": folds, "alpha": dict(zip(TARGETS, map(float, cv["alpha"]))),
        "surface_scale": dict(zip(TARGETS, map(float, cv["scale"]))),
        "surface_only_alpha": dict(zip(TARGETS, map(float, cv_s["alpha"]))),
        "core_features": list(core), "body_fit_inputs": list(inputs), "quantities": tq,
        "features": list(FEATURES), "vector": list(VECTOR), "pca_components": int(final.basis.shape[0]),
        "pca_explained": [float(r) for r in ratio],
        "cv_mae_mm": dict(zip(tq, map(float, cv["mae"]))),
        "cv_bias_mm": dict(zip(tq, map(float, cv["bias"]))),
        "cv_surface_only_mae_mm": dict(zip(tq, map(float, cv_s["mae"]))),
        "rules_mae_mm": dict(zip(tq, map(float, np.abs(m_rules - ts.truth).mean(0)))),
        "rules_bias_mm": dict(zip(tq, map(float, (m_rules - ts.truth).mean(0)))),
        "linear_regression_cv_mae_mm": dict(zip(tq, map(float, linear_baseline_cv(ts, folds, seed)))),
        "cv_note": "learned CV errors: the held-out folds' predicted bony measurements (a placed skeleton "
                   "measures them to the vector fit's residual)",
        "vector_fit_max_residual_mm": float(np.abs(ts.fit_residual_mm).max()),
        "body_fit_mean_abs_residual": dict(zip(inputs, map(float, np.nanmean(np.abs(ts.body_residual), 0)))),
        "body_fit_within_tolerance": float(np.mean(np.all(np.abs(ts.body_residual)
                                                          <= np.array([TOLERANCE[k] for k in inputs]), 1))),
        "mae_by_alpha": cv["mae_by_alpha"], "seconds": round(time.perf_counter() - t0, 1),
    }
    prog(0.95, "writing the model")
    final.save(out_dir / MODEL_PATH.name, {k: metrics[k] for k in ("date", "subjects", "seed", "alpha", "split")})
    from ..atomic import write_text_atomic

    write_text_atomic(out_dir / "learned_skeleton.json", json.dumps(metrics, indent=1, sort_keys=True) + "\n")
    write_text_atomic(out_dir / "MODEL_CARD.md", model_card(metrics))
    learned_model.cache_clear()
    prog(1.0, "done")
    return metrics


def model_card(m: Mapping[str, Any]) -> str:
    """The model card (Markdown) of a training run's metrics."""
    q = m["quantities"]
    row = lambda name, d: f"| {name} | " + " | ".join(f"{d[k]:.1f}" for k in q) + " |"  # noqa: E731
    arm = "sleeveoutseam" in m.get("body_fit_inputs", ())  # bodies fitted to the sleeve outseam too
    n_in = "six" if arm else "five"
    return "\n".join([
        "# Learned skeleton (Intus): model card", "",
        "**What**: a ridge regressor from the body (core features: the body's own measurements - stature, "
        "mass, chest, waist and buttock circumference as `engine.body.measure.measure_model` takes them"
        + (", and the sleeve outseam on the skin landmarks" if arm else "")
        + " - and its "
        "sex, with a slope per sex; beside them, at a scale chosen per target by cross-validation, features "
        "measured on the rest surface: stature, skin-landmark heights, lengths and breadths, trunk depths, torso "
        "and limb tapes, skin foot and hand lengths, and the rule-based skeleton's own bony measurements and "
        "heights; a second model of the surface features alone serves bodies whose measurements are not given) "
        "to ANSUR's "
        "bony measurements (femur, tibia, humerus and forearm lengths, bi-acromial and bicristal breadths, six bony "
        "heights above the floor), and a skeleton shape space: the vector (log factors on the rule-based "
        "skeleton's six lengths and breadths, four vertical shifts in 100 mm units; PCA basis of the training "
        "subjects' vectors) is fitted to the predicted measurements as to a training subject's measured ones and "
        "clipped in the PCA basis. The default placement (`learned`) applies the lengths and breadths and the "
        "shifts within anatomical bounds (feet and ilium +-15-20 mm, shoulder girdle +-30 mm, the knee's joint "
        "space opened by up to 5 mm and never closed; a shift beyond its bound is held there and the rest of the "
        "vector refitted); `learned-lengths` leaves the shifts out, `learned-heights` applies them unbounded. Code: `engine/skeleton/learned.py`; regenerate "
        "with `intus train skeleton` (all training-half subjects, 2 worker processes; body fits cached).", "",
        f"**Data**: {m['data']}: US Army personnel, adults 17-58 years, both sexes. **Split**: {m['split']}. "
        f"Trained on {m['subjects']} of the {m['training_half']} training-half subjects ({m['men']} men, "
        f"{m['women']} women" + ("" if m["subjects"] >= m["training_half"] else
                                 f"; those whose body fits were cached by a stopped run that fitted the training "
                                 f"half in an order shuffled with seed {m['seed'] + 1}: a random sample"
                                 if m.get("cached_only") else f"; drawn with seed {m['seed']}") + ").", "",
        "**Inputs at training**: each subject's Anny body fitted to stature, weight, chest, waist and buttock "
        + ("circumference and the sleeve outseam (the skin's acromion -> lateral epicondyle -> radial styloid) "
           if arm else "circumference only ")
        + f"(phenotype by least squares on a degree-{m['surrogate_degree']} polynomial surrogate "
        f"of Anny's measurements, {m['surrogate_samples']} Sobol samples per sex, then Gauss-Newton steps on the "
        "real Anny body with its bust, waist, hip, thigh, upper-arm and calf changes"
        + (" and its upper-arm and forearm length changes" if arm else "")
        + "; mean absolute residuals "
        + ", ".join(f"{k} {v:.1f}" for k, v in m.get("body_fit_mean_abs_residual", {}).items())
        + f" mm (weight kg); {100 * m.get('body_fit_within_tolerance', float('nan')):.0f} % of the bodies within "
        f"tolerance on all {n_in}); the vector per subject is fitted (Gauss-Newton with a prior) so that the "
        "skeleton's bony measurements and landmark heights equal ANSUR's palpated ones "
        f"(largest residual {m['vector_fit_max_residual_mm']:.2f} mm).", "",
        f"**Metrics** ({m['folds']}-fold cross-validation on the training subjects, MAE mm; the learned rows "
        "are the held-out folds' predicted measurements; ridge strengths "
        + ", ".join(f"{k} {v:g}" for k, v in m["alpha"].items()) + "):", "",
        "| | " + " | ".join(q) + " |", "| --- |" + " --- |" * len(q),
        row("learned (CV)", m["cv_mae_mm"]), row("learned bias (CV)", m["cv_bias_mm"]),
        row("learned, surface features only (CV; a body whose measurements are not given)",
            m["cv_surface_only_mae_mm"]),
        row("rule-based placement", m["rules_mae_mm"]),
        row("linear regression from the inputs + sex (CV)", m["linear_regression_cv_mae_mm"]), "",
        "Held-out figures (odd ids): `benchmarks/ansur_bones.py"
        + (" --arm` -> `benchmarks/results/ansur_bones_arm.json`." if arm else "` -> `benchmarks/results/ansur_bones.json`."),
        "",
        "**Limits**: adults 17-58 of the US Army (fit, young, few very old or obese people); Anny bodies fitted to "
        f"{n_in} outside measurements, so the model can carry no more than they say (it ties the regression from "
        "them); the learned part changes four bone lengths, two breadths and four vertical offsets only (joint "
        "positions elsewhere, bone cross-sections and the spine follow the rules); bony landmarks and heights are "
        "measured in ANSUR's standing posture (`engine.skeleton.shape.ansur_points`); the shifts (feet height, "
        "femur over tibia, ilium height, shoulder girdle) are small beside the rule skeleton now (means within "
        "10 mm) but the knee shift moves the femur against the tibia, which anatomy allows by a few millimetres "
        "of joint space only, hence the default's bounds; "
        + ("the outseam is the skin's (acromion to the skin's radial styloid), ANSUR's tape ends short of the bony "
           "arm, so the hand bones still reach ~23 mm (held-out mean) beyond the skin's styloid (README); " if arm else
           "the arm bones follow ANSUR's arm lengths, longer than the Anny bodies' arms of the same stature, so the "
           "hand bones reach beyond the body's hands (README); ")
        + "vectors are clipped "
        "to 3 training s.d. per PCA component; children or bodies far from the training range get the clipped "
        "correction.", "",
    ])


def _register() -> None:
    from ..training import register_trainer

    register_trainer("skeleton", train_skeleton, title="Learned skeleton (ANSUR II)",
                     data_help="folder with ANSUR II's two CSV tables (default: nimblephysics')",
                     default_out=lambda: MODEL_PATH.parent)


_register()
