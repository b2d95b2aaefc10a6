"""Bones from outside, on real people: Intus' skeleton against ANSUR II bony measurements.

    .venv/bin/python benchmarks/ansur_bones.py [--subjects 500] [--samples 256] [--seed 0]

For each subject of the held-out half of ANSUR II (6,068 US Army adults, shipped with
nimblephysics; split by subject id parity: the odd ids held out, ``--subjects`` of them drawn
at random, sexes in their ANSUR proportions; the learned skeleton was trained on even ids):

1. **Body fit to external measurements only** (:mod:`engine.skeleton.ansur`): stature, weight,
   chest, waist and buttock circumferences -- no bony landmark heights or lengths. The Anny
   phenotype (muscle, weight, height, proportions; gender from the recorded sex, age an adult
   30 years) by least squares on a cubic surrogate of Anny's measurements (``--samples``
   Sobol samples per sex, cached in ``$INTUS_CACHE_DIR/ansur``), then the real Anny body.
2. **Intus, learned** (the default of :func:`engine.skeleton.placement.place_skeleton`): the
   rule-based skeleton corrected by the regressor learned from the training half
   (:mod:`engine.skeleton.learned`), its raw bony measurements (no calibration here):
   femur = trochanterion height - lateral femoral epicondyle height, tibia = tibiale height -
   lateral malleolus height, humerus = acromion-radiale, forearm = radiale-stylion,
   bi-acromial and bicristal breadth (:meth:`SubjectSkeleton.measurements_mm`).
3. **Intus, rules** (``skeleton="rules"``): the rule-based placement alone.
4. **Linear regression** from the same inputs (and sex), trained on the whole training half.
5. **The body model's own rig joints** (Anny bone heads of the fitted body): femur = hip -
   knee height, tibia = knee - ankle height, humerus = shoulder-elbow, forearm = elbow-wrist
   distance, bi-acromial = shoulder-joint distance, bicristal = hip-joint distance.

Prints and writes (``benchmarks/results/ansur_bones.json``) the mean absolute error (mm) per
quantity, the mean signed errors, the correlations, the body-fit residuals and timings.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _results import write_result  # noqa: E402


def rig_joint_measures(model, joints: np.ndarray) -> dict[str, float]:
    j = {n: joints[i] for i, n in enumerate(model.joint_names)}
    s = "R"
    return {"femur": float(j[f"upperleg01.{s}"][2] - j[f"lowerleg01.{s}"][2]),
            "tibia": float(j[f"lowerleg01.{s}"][2] - j[f"foot.{s}"][2]),
            "humerus": float(np.linalg.norm(j[f"upperarm01.{s}"] - j[f"lowerarm01.{s}"])),
            "forearm": float(np.linalg.norm(j[f"lowerarm01.{s}"] - j[f"wrist.{s}"])),
            "biacromial": float(np.linalg.norm(j["upperarm01.L"] - j["upperarm01.R"])),
            "bicristal": float(np.linalg.norm(j["upperleg01.L"] - j["upperleg01.R"]))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, default=500)
    ap.add_argument("--samples", type=int, default=256, help="surrogate samples per sex")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    import os

    os.environ.setdefault("INTUS_ANNY_CACHE_DIR", str(Path.home() / ".cache" / "intus" / "anny"))
    from intus.engine.body.anny_model import anny_model
    from intus.engine.body.model import cpu_fit_mode
    from intus.engine.paths import cache_dir
    from intus.engine.skeleton.ansur import (INPUTS, QUANTITIES, ansur_inputs, ansur_truth, body_measurements,
                                             fit_phenotype, load_ansur, phenotype, poly_features, split, surrogate)
    from intus.engine.skeleton.landmarks import anny_landmarks
    from intus.engine.skeleton.learned import MODEL_PATH, learned_model, learned_skeleton
    from intus.engine.skeleton.placement import generic_skeleton, place_skeleton

    t_start = time.perf_counter()
    rows = load_ansur()
    train, test = split(rows)
    rng = np.random.default_rng(args.seed)
    pick = rng.choice(len(test), size=min(args.subjects, len(test)), replace=False)
    subset = [test[i] for i in sorted(pick)]
    n_m, n_f = sum(r["sex"] == "M" for r in subset), sum(r["sex"] == "F" for r in subset)
    print(f"ANSUR II: {len(rows)} subjects; regression trained on {len(train)} (even ids); "
          f"evaluated on {len(subset)} of the {len(test)} held out (odd ids; {n_m} M, {n_f} F)")

    def design(rs: list[dict]) -> np.ndarray:
        x = np.array([[ansur_inputs(r)[k] for k in INPUTS] + [1.0 if r["sex"] == "F" else 0.0] for r in rs])
        return np.c_[np.ones(len(x)), x]

    y_train = np.array([[ansur_truth(r)[k] for k in QUANTITIES] for r in train])
    beta = np.linalg.lstsq(design(train), y_train, rcond=None)[0]
    truth = np.array([[ansur_truth(r)[k] for k in QUANTITIES] for r in subset])
    pred_lin = design(subset) @ beta

    model = anny_model()
    lms = anny_landmarks()
    g = generic_skeleton()
    learned = learned_model()
    cache = cache_dir() / "ansur"
    pl, pr, pg, fr, t_rules, t_learned = [], [], [], [], [], []
    with cpu_fit_mode(1):
        t0 = time.perf_counter()
        surs = {s: surrogate(model, s, args.samples, args.seed, cache, 3, log=print) for s in "MF"}
        t_sur = time.perf_counter() - t0
        for sex, sur in surs.items():
            ok = np.isfinite(sur["y"]).all(1)
            rms = np.sqrt(((poly_features(sur["x"][ok]) @ sur["coef"] - sur["y"][ok]) ** 2).mean(0))
            print(f"  surrogate {sex}: in-sample rms " + ", ".join(f"{k} {v:.1f}" for k, v in zip(INPUTS, rms)))
        t1 = time.perf_counter()
        for i, r in enumerate(subset):
            target = ansur_inputs(r)
            x = fit_phenotype(surs[r["sex"]], target)
            meas, verts, joints = body_measurements(model, phenotype(r["sex"], x))
            fr.append([meas[k] - target[k] for k in INPUTS])
            ta = time.perf_counter()
            rules = place_skeleton(verts, lms, g, skeleton="rules")
            tb = time.perf_counter()
            sk = learned_skeleton(rules, verts, lms.as_dict(verts), learned)  # = place_skeleton's default
            tc = time.perf_counter()
            t_rules.append(tb - ta)
            t_learned.append(tc - ta)
            m_r, m_l = rules.measurements_mm(), sk.measurements_mm()
            pr.append([m_r[k] for k in QUANTITIES])
            pl.append([m_l[k] for k in QUANTITIES])
            rm = rig_joint_measures(model, joints)
            pg.append([rm[k] for k in QUANTITIES])
            if (i + 1) % 25 == 0:
                print(f"  {i + 1}/{len(subset)} subjects ({time.perf_counter() - t1:.0f} s)", flush=True)
    pred_learned, pred_rules, pred_rig, fit_res = map(np.array, (pl, pr, pg, fr))
    mae = lambda p: np.abs(p - truth).mean(0)  # noqa: E731
    bias = lambda p: (p - truth).mean(0)  # noqa: E731
    corr = lambda p: [float(np.corrcoef(p[:, k], truth[:, k])[0, 1]) for k in range(len(QUANTITIES))]  # noqa: E731
    methods = [("Intus, learned", pred_learned), ("Intus, rules", pred_rules),
               ("linear regression", pred_lin), ("Anny rig joints", pred_rig)]
    print()
    print("Body fit to external measurements (mean absolute residual): "
          + ", ".join(f"{k} {v:.1f}" for k, v in zip(INPUTS, np.nanmean(np.abs(fit_res), 0))))
    print()
    print(f"{'MAE (mm)':<18s}" + "".join(f"{q:>11s}" for q in QUANTITIES))
    for name, p in methods:
        print(f"{name:<18s}" + "".join(f"{v:11.1f}" for v in mae(p)))
    for name, p in methods[:3]:
        print(f"{'bias ' + name:<18s}" + "".join(f"{v:11.1f}" for v in bias(p)))
    print(f"{'ratio learned/lin':<18s}" + "".join(f"{v:11.2f}" for v in mae(pred_learned) / mae(pred_lin)))
    print(f"{'ANSUR mean':<18s}" + "".join(f"{v:11.1f}" for v in truth.mean(0)))
    print(f"{'ANSUR s.d.':<18s}" + "".join(f"{v:11.1f}" for v in truth.std(0)))
    total = time.perf_counter() - t_start
    print(f"\nsurrogate {t_sur:.0f} s; placement per subject: rules {np.mean(t_rules):.3f} s, learned "
          f"{np.mean(t_learned):.3f} s (rules + correction); total {total:.0f} s")
    numbers = {
        "subjects": len(subset), "men": int(n_m), "women": int(n_f),
        "split": "held out: odd ANSUR II subject ids; learned model and linear regression trained on even ids",
        "regression_training_subjects": len(train), "learned_model": str(MODEL_PATH.name),
        "quantities": list(QUANTITIES),
        "mae_mm": {name: dict(zip(QUANTITIES, map(float, mae(p)))) for name, p in methods},
        "bias_mm": {name: dict(zip(QUANTITIES, map(float, bias(p)))) for name, p in methods},
        "correlation": {name: dict(zip(QUANTITIES, corr(p))) for name, p in methods},
        "body_fit_mean_abs_residual": dict(zip(INPUTS, map(float, np.nanmean(np.abs(fit_res), 0)))),
        "ansur_mean_mm": dict(zip(QUANTITIES, map(float, truth.mean(0)))),
        "ansur_sd_mm": dict(zip(QUANTITIES, map(float, truth.std(0)))),
        "placement_rules_s_mean": float(np.mean(t_rules)), "placement_learned_s_mean": float(np.mean(t_learned)),
        "surrogate_s": float(t_sur), "total_s": float(total),
    }
    write_result("ansur_bones", numbers, settings=vars(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
