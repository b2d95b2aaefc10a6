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
from .learned import (FEATURES, MODEL_PATH, VECTOR, _fit, _folds, body_features, cross_validate, fit_vector, learned_model,
                      measurements, pca)
from .shape import QUANTITIES


@dataclass
class TrainingSet:
    """Per training subject: ``ids``, ``sex``, features ``x`` (N, F), fitted vectors ``v``
    (N, 6), ANSUR truth and outside inputs (mm / kg), the rule skeletons, fit residuals."""

    ids: NDArray[np.int64]
    sex: NDArray
    x: NDArray[np.float64]
    v: NDArray[np.float64]
    truth: NDArray[np.float64]
    inputs: NDArray[np.float64]
    rules: list
    fit_residual_mm: NDArray[np.float64]
    #: the body fit's residuals (:data:`engine.skeleton.ansur.INPUTS`, mm; kg)
    body_residual: NDArray[np.float64] | None = None


def _light(sk: Any) -> Any:
    """A rule skeleton without bone meshes or caches (what training needs of it: measuring
    and stretching; ~0.2 MB pickled instead of ~2.4 MB)."""
    from dataclasses import replace

    light = replace(sk, model=replace(sk.model, meshes=[], _cache={}))
    light.__dict__.pop("_compiled", None)
    return light


def _training_chunk(job: tuple) -> bytes:
    """One worker's share of :func:`training_set` (a process of its own: Anny built there),
    pickled here: plain pickling copies the skeletons' tensors, where multiprocessing's own
    would pass each through a file descriptor (thousands: "too many open files")."""
    import pickle

    from ..body.model import cpu_fit_mode

    rows, samples, degree, seed, cache, threads = job
    with cpu_fit_mode(threads):
        ts = training_set(rows, samples, degree, seed, cache=cache)
    ts.rules = [_light(r) for r in ts.rules]
    return pickle.dumps(ts, protocol=pickle.HIGHEST_PROTOCOL)


def training_set(rows: Sequence[dict], samples: int = 256, degree: int = 3, seed: int = 0,
                 progress: Any = None, cancel: Any = None, model: Any = None,
                 cache: Path | None = None, workers: int = 1, threads: int = 1) -> TrainingSet:
    """Pairs (body, skeleton) for ANSUR subjects ``rows``: each body fitted to the outside
    measurements (:func:`engine.skeleton.ansur.fit_body`: surrogate start, then exact steps on
    the real body with Anny's girth changes), the rule skeleton placed in it, its features
    and the shape vector fitted to the subject's bony measurements (:func:`fit_vector`).

    ``workers > 1`` (only with the default ``model``) splits the subjects into that many
    contiguous chunks run in their own processes (``threads`` torch threads each); the result
    is the same as with one (each subject's fit depends on that subject only), but progress
    is reported per chunk and cancelling waits for the running chunks."""
    from ..jobs import no_progress
    from .ansur import INPUTS, ansur_inputs, ansur_truth, fit_body, fit_model, surrogate
    from .landmarks import anny_landmarks
    from .placement import generic_skeleton, place_skeleton

    prog = progress or no_progress()
    mdl = model or fit_model()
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
        import pickle
        from concurrent.futures import ProcessPoolExecutor

        bounds = np.linspace(0, len(rows), workers + 1).round().astype(int)
        jobs = [(list(rows[a:b]), samples, degree, seed, cache, threads) for a, b in zip(bounds[:-1], bounds[1:])]
        parts = []
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
            for k, blob in enumerate(ex.map(_training_chunk, jobs)):
                part = pickle.loads(blob)  # our own worker's result, not a user's file
                parts.append(part)
                prog(0.3 + 0.65 * (k + 1) / workers, f"chunk {k + 1}/{workers} ({len(part.ids)} subjects)")
                if cancel is not None:
                    cancel.raise_if_cancelled()
        return TrainingSet(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("ids", "sex", "x", "v", "truth",
                                                                                     "inputs")),
                           [r for p in parts for r in p.rules], np.concatenate([p.fit_residual_mm for p in parts]),
                           np.concatenate([p.body_residual for p in parts]))
    xs, vs, truth, inputs, rules, res, ids, sex, body_res = [], [], [], [], [], [], [], [], []
    t0 = time.perf_counter()
    for i, r in enumerate(rows):
        if cancel is not None:
            cancel.raise_if_cancelled()
        target = ansur_inputs(r)
        body = fit_body(mdl, surs[r["sex"]], r["sex"], target)
        verts = body.vertices
        sk = place_skeleton(verts, lms, g, skeleton="rules")
        t = np.array([ansur_truth(r)[q] for q in QUANTITIES])
        fit = fit_vector(sk, t)
        xs.append(body_features(verts, lms.as_dict(verts), sk))
        vs.append(fit.v)
        truth.append(t)
        inputs.append([target[k] for k in INPUTS])
        rules.append(sk)
        res.append(fit.residual_mm)
        body_res.append(body.residual)
        ids.append(r["id"])
        sex.append(r["sex"])
        prog(0.3 + 0.65 * (i + 1) / len(rows), f"subject {i + 1}/{len(rows)} ({time.perf_counter() - t0:.0f} s)")
    return TrainingSet(np.array(ids), np.array(sex), np.array(xs), np.array(vs), np.array(truth),
                       np.array(inputs), rules, np.array(res), np.array(body_res))


def save_training_set(ts: TrainingSet, path: Path) -> None:
    """The training pairs as NPZ (no pickles; rule skeletons as their measurements
    ``m_rules``), for benchmarks that fit other regressors on the same bodies."""
    import io

    from ..atomic import write_bytes_atomic

    buf = io.BytesIO()
    np.savez(buf, ids=ts.ids, sex=ts.sex.astype(str), x=ts.x, v=ts.v, truth=ts.truth, inputs=ts.inputs,
             m_rules=np.array([measurements(r) for r in ts.rules]), features=np.array(FEATURES),
             body_residual=ts.body_residual if ts.body_residual is not None else np.zeros((0,)))
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(path, buf.getvalue())


#: ridge strengths tried by the cross-validation (on standardised features; large: the mean correction)
ALPHAS = (1e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0, 3.0, 10.0, 100.0)


def linear_baseline_cv(ts: TrainingSet, folds: int, seed: int) -> NDArray[np.float64]:
    """K-fold MAE (mm) of the linear regression from the outside inputs and sex (same folds)."""
    d = np.c_[np.ones(len(ts.inputs)), ts.inputs, (ts.sex == "F").astype(float)]
    fold = _folds(len(d), folds, seed)
    pred = np.empty_like(ts.truth)
    for f in range(folds):
        tr, te = fold != f, fold == f
        pred[te] = d[te] @ np.linalg.lstsq(d[tr], ts.truth[tr], rcond=None)[0]
    return np.abs(pred - ts.truth).mean(0)


def train_skeleton(out: str | Path | None = None, data: str | Path | None = None, subjects: int | None = 1000,
                   seed: int = 0, threads: int = 1, samples: int = 256, degree: int = 3, folds: int = 5,
                   progress: Any = None, cancel: Any = None, model: Any = None, workers: int = 1) -> dict[str, Any]:
    """Train the learned skeleton (see the module docstring) on the even-id half of ANSUR II
    (``subjects`` of them drawn with ``seed``, sexes in proportion; None: all) and write
    ``learned_skeleton.npz``, ``learned_skeleton.json`` (metrics) and ``MODEL_CARD.md`` to
    ``out`` (default ``resources/skeleton``). ``data``: a folder with ANSUR II's two CSV
    tables (default: nimblephysics'). Deterministic for given arguments and ``threads``
    (torch intra-op threads), whatever ``workers`` (processes for the per-subject fits).
    Returns the metrics."""
    from ..body.model import cpu_fit_mode
    from ..jobs import no_progress
    from ..paths import cache_dir
    from .ansur import INPUTS, load_ansur, split

    t0 = time.perf_counter()
    prog = progress or no_progress()
    out_dir = Path(out) if out is not None else MODEL_PATH.parent
    rows = load_ansur(data)
    train, test = split(rows)
    if subjects is not None and subjects < len(train):
        pick = np.sort(np.random.default_rng(seed).choice(len(train), size=int(subjects), replace=False))
        train = [train[i] for i in pick]
    if len(train) < 2 * folds:
        raise InputError(f"{len(train)} training subjects are too few for {folds}-fold cross-validation")
    with cpu_fit_mode(threads):
        ts = training_set(train, samples, degree, seed, prog.sub(0.0, 0.9), cancel, model,
                          cache_dir() / "ansur", int(workers), threads)
    save_training_set(ts, cache_dir() / "ansur" / f"training_set_n{len(ts.ids)}_s{seed}.npz")
    cv = cross_validate(ts.x, ts.v, ts.rules, ts.truth, ALPHAS, folds, seed)
    final = _fit(ts.x, ts.v, cv["alpha"])
    m_rules = np.array([measurements(r) for r in ts.rules])
    _, _, ratio = pca(ts.v)
    metrics = {
        "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "data": "ANSUR II (nimblephysics' tables)" if data is None else str(data),
        "split": "training half: even subject ids; held out (never used here): odd ids",
        "subjects": int(len(ts.ids)), "men": int((ts.sex == "M").sum()), "women": int((ts.sex == "F").sum()),
        "training_half": len(rows) - len(test), "seed": seed, "threads": threads, "surrogate_samples": samples,
        "surrogate_degree": degree, "folds": folds, "alpha": dict(zip(QUANTITIES, map(float, cv["alpha"]))), "quantities": list(QUANTITIES),
        "features": list(FEATURES), "vector": list(VECTOR), "pca_components": int(final.basis.shape[0]),
        "pca_explained": [float(r) for r in ratio],
        "cv_mae_mm": dict(zip(QUANTITIES, map(float, cv["mae"]))),
        "cv_bias_mm": dict(zip(QUANTITIES, map(float, cv["bias"]))),
        "rules_mae_mm": dict(zip(QUANTITIES, map(float, np.abs(m_rules - ts.truth).mean(0)))),
        "rules_bias_mm": dict(zip(QUANTITIES, map(float, (m_rules - ts.truth).mean(0)))),
        "linear_regression_cv_mae_mm": dict(zip(QUANTITIES, map(float, linear_baseline_cv(ts, folds, seed)))),
        "vector_fit_max_residual_mm": float(np.abs(ts.fit_residual_mm).max()),
        "body_fit_mean_abs_residual": dict(zip(INPUTS, map(float, np.nanmean(np.abs(ts.body_residual), 0)))),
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
    return "\n".join([
        "# Learned skeleton (Intus): model card", "",
        "**What**: a ridge regressor from the body's outside (features measured on the rest surface of the "
        "fitted body: stature, skin-landmark heights, lengths and breadths, trunk depths, torso tapes (chest, "
        "waist, buttocks), and the rule-based "
        "skeleton's own bony measurements) to a skeleton shape vector (log factors on the rule-based skeleton's "
        "femur, tibia, humerus and forearm lengths, bi-acromial and bicristal breadths; PCA basis of the training "
        "vectors). Code: `engine/skeleton/learned.py`; regenerate with `intus train skeleton`.", "",
        f"**Data**: {m['data']}: US Army personnel, adults 17-58 years, both sexes. **Split**: {m['split']}. "
        f"Trained on {m['subjects']} of the {m['training_half']} training-half subjects ({m['men']} men, "
        f"{m['women']} women; drawn with seed {m['seed']}; a subset to keep training within 30 min on 2 cores).", "",
        "**Inputs at training**: each subject's Anny body fitted to stature, weight, chest, waist and buttock "
        f"circumference only (phenotype by least squares on a degree-{m['surrogate_degree']} polynomial surrogate "
        f"of Anny's measurements, {m['surrogate_samples']} Sobol samples per sex, then Gauss-Newton steps on the "
        "real Anny body with its bust, waist and hip changes; mean absolute residuals "
        + ", ".join(f"{k} {v:.1f}" for k, v in m.get("body_fit_mean_abs_residual", {}).items())
        + " mm (weight kg)); the target vector per subject is fitted (Gauss-Newton with a prior) so that the "
        "skeleton's bony measurements equal ANSUR's palpated ones "
        f"(largest residual {m['vector_fit_max_residual_mm']:.2f} mm).", "",
        f"**Metrics** ({m['folds']}-fold cross-validation on the training subjects, MAE mm; ridge strengths "
        + ", ".join(f"{k} {v:g}" for k, v in m["alpha"].items()) + "):", "",
        "| | " + " | ".join(q) + " |", "| --- |" + " --- |" * len(q),
        row("learned (CV)", m["cv_mae_mm"]), row("learned bias (CV)", m["cv_bias_mm"]),
        row("rule-based placement", m["rules_mae_mm"]),
        row("linear regression from the inputs + sex (CV)", m["linear_regression_cv_mae_mm"]), "",
        "Held-out figures (odd ids): `benchmarks/ansur_bones.py` -> `benchmarks/results/ansur_bones.json`.", "",
        "**Limits**: adults 17-58 of the US Army (fit, young, few very old or obese people); Anny bodies fitted to "
        "five outside measurements; the learned part changes bone lengths and two breadths only (joint positions "
        "elsewhere, bone cross-sections and the spine follow the rules); predictions are clipped to 3 training "
        "s.d. per PCA component; children or bodies far from the training range get the clipped correction.", "",
    ])


def _register() -> None:
    from ..training import register_trainer

    register_trainer("skeleton", train_skeleton, title="Learned skeleton (ANSUR II)",
                     data_help="folder with ANSUR II's two CSV tables (default: nimblephysics')",
                     default_out=lambda: MODEL_PATH.parent)


_register()
