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


def training_set(rows: Sequence[dict], samples: int = 256, degree: int = 3, seed: int = 0,
                 progress: Any = None, cancel: Any = None, model: Any = None,
                 cache: Path | None = None) -> TrainingSet:
    """Pairs (body, skeleton) for ANSUR subjects ``rows``: each body fitted to the outside
    measurements (:mod:`engine.skeleton.ansur`), the rule skeleton placed in it, its features
    and the shape vector fitted to the subject's bony measurements (:func:`fit_vector`)."""
    import torch

    from ..body.anny_model import anny_model
    from ..jobs import no_progress
    from .ansur import INPUTS, ansur_inputs, ansur_truth, fit_phenotype, phenotype, surrogate
    from .landmarks import anny_landmarks
    from .placement import generic_skeleton, place_skeleton

    prog = progress or no_progress()
    mdl = model or anny_model()
    lms = anny_landmarks()
    g = generic_skeleton()
    sexes = sorted({r["sex"] for r in rows})
    surs = {}
    for i, s in enumerate(sexes):
        sub = prog.sub(0.3 * i / len(sexes), 0.3 * (i + 1) / len(sexes))
        surs[s] = surrogate(mdl, s, samples, seed, cache, degree, log=lambda msg: sub(0.5, msg))
        if cancel is not None:
            cancel.raise_if_cancelled()
    xs, vs, truth, inputs, rules, res, ids, sex = [], [], [], [], [], [], [], []
    t0 = time.perf_counter()
    for i, r in enumerate(rows):
        if cancel is not None:
            cancel.raise_if_cancelled()
        target = ansur_inputs(r)
        x = fit_phenotype(surs[r["sex"]], target)
        with torch.no_grad():
            out = mdl(mdl.shape_from_dict(phenotype(r["sex"], x)), mdl.zero_pose())
        verts = out.vertices[0].double().numpy()
        sk = place_skeleton(verts, lms, g, skeleton="rules")
        t = np.array([ansur_truth(r)[q] for q in QUANTITIES])
        fit = fit_vector(sk, t)
        xs.append(body_features(verts, lms.as_dict(verts), sk))
        vs.append(fit.v)
        truth.append(t)
        inputs.append([target[k] for k in INPUTS])
        rules.append(sk)
        res.append(fit.residual_mm)
        ids.append(r["id"])
        sex.append(r["sex"])
        prog(0.3 + 0.65 * (i + 1) / len(rows), f"subject {i + 1}/{len(rows)} ({time.perf_counter() - t0:.0f} s)")
    return TrainingSet(np.array(ids), np.array(sex), np.array(xs), np.array(vs), np.array(truth),
                       np.array(inputs), rules, np.array(res))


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
                   progress: Any = None, cancel: Any = None, model: Any = None) -> dict[str, Any]:
    """Train the learned skeleton (see the module docstring) on the even-id half of ANSUR II
    (``subjects`` of them drawn with ``seed``, sexes in proportion; None: all) and write
    ``learned_skeleton.npz``, ``learned_skeleton.json`` (metrics) and ``MODEL_CARD.md`` to
    ``out`` (default ``resources/skeleton``). ``data``: a folder with ANSUR II's two CSV
    tables (default: nimblephysics'). Deterministic for given arguments and ``threads``
    (torch intra-op threads). Returns the metrics."""
    from ..body.model import cpu_fit_mode
    from ..jobs import no_progress
    from ..paths import cache_dir
    from .ansur import load_ansur, split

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
                          cache_dir() / "ansur")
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
        "fitted body: stature, skin-landmark heights, lengths and breadths, trunk depths, and the rule-based "
        "skeleton's own bony measurements) to a skeleton shape vector (log factors on the rule-based skeleton's "
        "femur, tibia, humerus and forearm lengths, bi-acromial and bicristal breadths; PCA basis of the training "
        "vectors). Code: `engine/skeleton/learned.py`; regenerate with `intus train skeleton`.", "",
        f"**Data**: {m['data']}: US Army personnel, adults 17-58 years, both sexes. **Split**: {m['split']}. "
        f"Trained on {m['subjects']} of the {m['training_half']} training-half subjects ({m['men']} men, "
        f"{m['women']} women; drawn with seed {m['seed']}; a subset to keep training within 30 min on 2 cores).", "",
        "**Inputs at training**: each subject's Anny body fitted to stature, weight, chest, waist and buttock "
        f"circumference only (phenotype by least squares on a degree-{m['surrogate_degree']} polynomial surrogate "
        f"of Anny's measurements, {m['surrogate_samples']} Sobol samples per sex; the real Anny mesh of that "
        "phenotype is then used); the target vector per subject is fitted (Gauss-Newton with a prior) so that the "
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
