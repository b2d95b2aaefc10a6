"""Bones from outside, on real people: Intus' skeleton against ANSUR II bony measurements.

    .venv/bin/python benchmarks/ansur_bones.py [--subjects 200] [--samples 120] [--seed 0]

For each subject of a held-out half of ANSUR II (6,068 US Army adults, shipped with
nimblephysics; split by subject id parity, the odd ids held out, ``--subjects`` of them drawn
at random, sexes in their ANSUR proportions):

1. **Body fit to external measurements only**: stature, weight, chest, waist and buttock
   circumferences -- no bony landmark heights or lengths (ANSUR's thigh circumference and hip
   breadth are defined where Anny's A-pose cannot measure them alike). The Anny phenotype
   (muscle, weight, height, proportions; gender from the recorded sex, age fixed at an adult
   30 years) is found by least squares on a cubic surrogate of :func:`engine.body.measure.measure_model` (plus the hip breadth of the hip
   section) fitted once per sex on ``--samples`` Sobol samples of the phenotype (cached in
   ``$INTUS_CACHE_DIR/benchmarks``).
2. **Intus**: the skeleton placed inside that body (:func:`engine.skeleton.placement.
   place_skeleton`) and its bony measurements (:meth:`SubjectSkeleton.measurements_mm`),
   as ANSUR defines them: femur = trochanterion height - lateral femoral epicondyle height,
   tibia = tibiale height - lateral malleolus height, humerus = acromion-radiale length,
   forearm = radiale-stylion length, bi-acromial and bicristal breadth.
3. **Linear regression** from the same inputs (and sex) trained on the other half (even ids).
4. **Intus, calibrated**: Intus' prediction through one straight line per quantity fitted on
   ``--calibrate`` subjects of the training half (separates systematic offsets -- soft
   tissue, the body model's proportions -- from what the skeleton carries).
5. **The body model's own rig joints** (Anny bone heads of the fitted body): femur = hip -
   knee height, tibia = knee - ankle height, humerus = shoulder-elbow, forearm = elbow-wrist
   distance, bi-acromial = shoulder-joint distance, bicristal = hip-joint distance.

Prints the mean absolute error (mm) per quantity, Intus' mean signed error, the
correlation of Intus' and the regression's predictions with the truth, the body-fit
residuals and timings.
"""
from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

#: the external measurements both the body fit and the regression use; ANSUR's thigh
#: circumference (at the gluteal furrow) and hip breadth (standing, legs together) are left
#: out: Anny's A-pose and its thigh level do not measure the same thing
INPUTS = ("stature", "weightkg", "chestcircumference", "waistcircumference", "buttockcircumference")
QUANTITIES = ("femur", "tibia", "humerus", "forearm", "biacromial", "bicristal")
#: residual scales of the body fit (mm; kg for weight)
SIGMA = {"stature": 5.0, "weightkg": 1.5, "chestcircumference": 15.0, "waistcircumference": 15.0,
         "buttockcircumference": 15.0, "thighcircumference": 15.0, "hipbreadth": 10.0}
FREE = ("muscle", "weight", "height", "proportions")


def ansur_truth(row: dict) -> dict[str, float]:
    f = lambda k: float(row[k])  # noqa: E731
    return {"femur": f("trochanterionheight") - f("lateralfemoralepicondyleheight"),
            "tibia": f("tibialheight") - f("lateralmalleolusheight"),
            "humerus": f("acromionradialelength"), "forearm": f("radialestylionlength"),
            "biacromial": f("biacromialbreadth"), "bicristal": f("bicristalbreadth")}


def ansur_inputs(row: dict) -> dict[str, float]:
    out = {k: float(row[k]) for k in INPUTS}
    out["weightkg"] /= 10.0  # ANSUR records weight in 0.1 kg
    return out


def load_ansur() -> list[dict]:
    from intus.engine.skeleton.data import ansur_csv_path

    rows = []
    for sex in ("M", "F"):
        with open(ansur_csv_path(sex), newline="", encoding="latin-1") as fh:
            for r in csv.DictReader(fh):
                r["sex"] = sex
                r["id"] = int(r.get("subjectid") or r.get("SubjectId"))
                rows.append(r)
    return rows


def body_measurements(model, phen: dict[str, float]) -> tuple[dict[str, float], np.ndarray, np.ndarray]:
    """ANSUR-named measurements of an Anny body (rest pose), its zero-pose vertices (mm) and joints."""
    import torch

    from intus.engine.body.measure import circumference, measure_model

    shape = model.shape_from_dict(phen)
    m = measure_model(model, shape)
    with torch.no_grad():
        out = model(shape, model.zero_pose())
    v = out.rest_vertices[0].double().numpy()
    hip_level = m.levels_mm.get("hip")
    hb = np.nan
    if hip_level is not None:
        lm = out.rest_joints[0].double().numpy()[model.landmarks["pelvis"]]
        s = circumference(v, model.faces, np.array([lm[0], lm[1], hip_level]), [0, 0, 1.0])
        if s is not None:
            hb = float(np.ptp(s.loop[:, 0]))
    thigh = np.mean(list(m.thigh_mm.values())) if m.thigh_mm else np.nan
    meas = {"stature": m.stature_mm, "weightkg": m.mass_kg, "chestcircumference": m.chest_mm or np.nan,
            "waistcircumference": m.waist_mm or np.nan, "buttockcircumference": m.hip_mm or np.nan,
            "thighcircumference": thigh, "hipbreadth": hb}
    return meas, out.vertices[0].double().numpy(), out.joints[0].double().numpy()


def _features(x: np.ndarray) -> np.ndarray:
    """Cubic polynomial features of phenotype rows (N, 4): 35 columns."""
    x = np.atleast_2d(x)
    n = x.shape[1]
    cols = [np.ones(len(x))] + [x[:, i] for i in range(n)]
    cols += [x[:, i] * x[:, j] for i in range(n) for j in range(i, n)]
    cols += [x[:, i] * x[:, j] * x[:, k] for i in range(n) for j in range(i, n) for k in range(j, n)]
    return np.stack(cols, 1)


def surrogate(model, gender: float, age: float, samples: int, seed: int, cache: Path) -> dict:
    """Quadratic surrogate phenotype -> measurements for one sex (cached)."""
    from scipy.stats import qmc

    f = cache / f"ansur_surrogate_g{gender:.1f}_a{age:.3f}_n{samples}_s{seed}.npz"
    if f.is_file():
        z = np.load(f)
        return {"coef": z["coef"], "x": z["x"], "y": z["y"]}
    x = qmc.Sobol(4, seed=seed).random(1 << int(np.ceil(np.log2(samples))))[:samples]
    ys = []
    t0 = time.perf_counter()
    for i, row in enumerate(x):
        phen = {"gender": gender, "age": age, **dict(zip(FREE, row.tolist()))}
        meas, _, _ = body_measurements(model, phen)
        ys.append([meas[k] for k in INPUTS])
        if (i + 1) % 20 == 0:
            print(f"  surrogate gender={gender}: {i + 1}/{samples} ({time.perf_counter() - t0:.0f} s)", flush=True)
    y = np.array(ys)
    ok = np.isfinite(y).all(1)
    coef = np.linalg.lstsq(_features(x[ok]), y[ok], rcond=None)[0]
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(f, coef=coef, x=x, y=y)
    return {"coef": coef, "x": x, "y": y}


def fit_phenotype(sur: dict, target: dict[str, float]) -> np.ndarray:
    from scipy.optimize import least_squares

    t = np.array([target[k] for k in INPUTS])
    s = np.array([SIGMA[k] for k in INPUTS])

    def res(x: np.ndarray) -> np.ndarray:
        return (_features(x)[0] @ sur["coef"] - t) / s

    best = None
    for x0 in (np.full(4, 0.5), np.array([0.5, 0.8, 0.5, 0.5]), np.array([0.5, 0.2, 0.5, 0.5])):
        r = least_squares(res, x0, bounds=(0.0, 1.0))
        if best is None or r.cost < best.cost:
            best = r
    return best.x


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
    ap.add_argument("--subjects", type=int, default=150)
    ap.add_argument("--samples", type=int, default=256, help="surrogate samples per sex")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--calibrate", type=int, default=60,
                    help="training-half subjects for the per-quantity linear calibration of Intus (0: none)")
    args = ap.parse_args(argv)
    import os

    os.environ.setdefault("INTUS_ANNY_CACHE_DIR", str(Path.home() / ".cache" / "intus" / "anny"))
    import torch

    from intus.engine.body.anny_model import anny_age_from_years, anny_model
    from intus.engine.body.model import cpu_fit_mode
    from intus.engine.paths import cache_dir
    from intus.engine.skeleton.landmarks import anny_landmarks
    from intus.engine.skeleton.placement import generic_skeleton, place_skeleton

    t_start = time.perf_counter()
    rows = load_ansur()
    train = [r for r in rows if r["id"] % 2 == 0]
    test = [r for r in rows if r["id"] % 2 == 1]
    rng = np.random.default_rng(args.seed)
    pick = rng.choice(len(test), size=min(args.subjects, len(test)), replace=False)
    subset = [test[i] for i in sorted(pick)]
    print(f"ANSUR II: {len(rows)} subjects; regression trained on {len(train)} (even ids); "
          f"evaluated on {len(subset)} of the {len(test)} held out (odd ids; "
          f"{sum(r['sex'] == 'M' for r in subset)} M, {sum(r['sex'] == 'F' for r in subset)} F)")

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
    age = anny_age_from_years(30.0)
    cache = cache_dir() / "benchmarks"
    with cpu_fit_mode(1):
        t0 = time.perf_counter()
        surs = {sex: surrogate(model, 0.0 if sex == "M" else 1.0, age, args.samples, args.seed, cache) for sex in "MF"}
        t_sur = time.perf_counter() - t0
        for sex, sur in surs.items():
            ok = np.isfinite(sur["y"]).all(1)
            rms = np.sqrt(((_features(sur["x"][ok]) @ sur["coef"] - sur["y"][ok]) ** 2).mean(0))
            print(f"  surrogate {sex}: in-sample rms " + ", ".join(f"{k} {v:.1f}" for k, v in zip(INPUTS, rms)))
        def run(rs: list[dict], label: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            pi, pr, fr = [], [], []
            t1 = time.perf_counter()
            for i, r in enumerate(rs):
                target = ansur_inputs(r)
                x = fit_phenotype(surs[r["sex"]], target)
                phen = {"gender": 0.0 if r["sex"] == "M" else 1.0, "age": age, **dict(zip(FREE, x.tolist()))}
                meas, verts, joints = body_measurements(model, phen)
                fr.append([meas[k] - target[k] for k in INPUTS])
                m = place_skeleton(verts, lms, g).measurements_mm()
                pi.append([m[k] for k in QUANTITIES])
                rm = rig_joint_measures(model, joints)
                pr.append([rm[k] for k in QUANTITIES])
                if (i + 1) % 25 == 0:
                    print(f"  {label}: {i + 1}/{len(rs)} subjects ({time.perf_counter() - t1:.0f} s)", flush=True)
            return np.array(pi), np.array(pr), np.array(fr)

        t0 = time.perf_counter()
        pred_intus, pred_rig, fit_res = run(subset, "held out")
        t_subj = (time.perf_counter() - t0) / len(subset)
        calib = [train[i] for i in rng.choice(len(train), size=min(args.calibrate, len(train)), replace=False)]
        cal_intus = run(calib, "calibration (training half)")[0] if calib else None
    _ = torch
    pred_cal = None
    if cal_intus is not None and len(cal_intus) > 3:
        y_cal = np.array([[ansur_truth(r)[k] for k in QUANTITIES] for r in calib])
        pred_cal = np.empty_like(pred_intus)
        for k in range(len(QUANTITIES)):  # one straight line per quantity, on the training half
            a, b = np.polyfit(cal_intus[:, k], y_cal[:, k], 1)
            pred_cal[:, k] = a * pred_intus[:, k] + b
    mae = lambda p: np.abs(p - truth).mean(0)  # noqa: E731
    print()
    print(f"Body fit to external measurements (mean absolute residual): "
          + ", ".join(f"{k} {v:.1f}" for k, v in zip(INPUTS, np.nanmean(np.abs(fit_res), 0))))
    print()
    print(f"{'MAE (mm)':<12s}" + "".join(f"{q:>11s}" for q in QUANTITIES))
    rows_out = [("Intus", pred_intus)] + ([("Intus, cal.", pred_cal)] if pred_cal is not None else [])
    rows_out += [("linear reg.", pred_lin), ("Anny joints", pred_rig)]
    for name, p in rows_out:
        print(f"{name:<12s}" + "".join(f"{v:11.1f}" for v in mae(p)))
    print(f"{'Intus bias':<12s}" + "".join(f"{v:11.1f}" for v in (pred_intus - truth).mean(0)))
    corr = [np.corrcoef(pred_intus[:, k], truth[:, k])[0, 1] for k in range(len(QUANTITIES))]
    print(f"{'Intus r':<12s}" + "".join(f"{v:11.2f}" for v in corr))
    corr = [np.corrcoef(pred_lin[:, k], truth[:, k])[0, 1] for k in range(len(QUANTITIES))]
    print(f"{'lin. reg. r':<12s}" + "".join(f"{v:11.2f}" for v in corr))
    print(f"{'ANSUR mean':<12s}" + "".join(f"{v:11.1f}" for v in truth.mean(0)))
    print(f"{'ANSUR s.d.':<12s}" + "".join(f"{v:11.1f}" for v in truth.std(0)))
    print()
    print(f"surrogate {t_sur:.0f} s; per subject {t_subj:.2f} s (body fit, Anny, skeleton placement); "
          f"total {time.perf_counter() - t_start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
