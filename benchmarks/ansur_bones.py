"""Bones from outside, on real people: Intus' skeleton against ANSUR II bony measurements.

    .venv/bin/python benchmarks/ansur_bones.py [--subjects 500] [--samples 256] [--seed 0]

For each subject of the held-out half of ANSUR II (6,068 US Army adults, shipped with
nimblephysics; split by subject id parity: the odd ids held out, ``--subjects`` of them drawn
at random, sexes in their ANSUR proportions; the learned skeleton was trained on even ids):

1. **Body fit to external measurements only** (:func:`engine.skeleton.ansur.fit_body`):
   stature, weight, chest, waist and buttock circumferences -- no bony landmark heights or
   lengths. The Anny phenotype (muscle, weight, height, proportions; gender from the recorded
   sex, age an adult 30 years) by least squares on a cubic surrogate of Anny's measurements
   (``--samples`` Sobol samples per sex, cached in ``$INTUS_CACHE_DIR/ansur``), then
   Gauss-Newton steps on the real Anny body with its girth changes until every
   measurement is within tolerance (residuals printed before and after).
2. **Intus, learned** (the default of :func:`engine.skeleton.placement.place_skeleton`): the
   rule-based skeleton corrected by the regressor learned from the training half
   (:mod:`engine.skeleton.learned`), its raw bony measurements (no calibration here):
   femur = trochanterion height - lateral femoral epicondyle height, tibia = tibiale height -
   lateral malleolus height, humerus = acromion-radiale, forearm = radiale-stylion,
   bi-acromial and bicristal breadth (:meth:`SubjectSkeleton.measurements_mm`), and the six
   bony landmark heights above the fitted body's lowest vertex
   (:func:`engine.skeleton.shape.bony_heights_mm`; in the learned shape vector since its
   height shifts).
3. **Intus, rules** (``skeleton="rules"``): the rule-based placement alone.
4. **Linear regression** from the same inputs (and sex), trained on the whole training half.
5. **The body model's own rig joints** (Anny bone heads of the fitted body): femur = hip -
   knee height, tibia = knee - ankle height, humerus = shoulder-elbow, forearm = elbow-wrist
   distance, bi-acromial = shoulder-joint distance, bicristal = hip-joint distance.

Prints and writes (``benchmarks/results/ansur_bones.json``) the mean absolute error (mm) per
quantity, the mean signed errors, the correlations, the body-fit residuals and timings.

``--arm``: the bodies are fitted to the sleeve outseam too (:data:`engine.skeleton.ansur.ARM_INPUTS`:
Anny's arms are shorter than the soldiers'), the regression gets it as well (and the five-input
regression is a row of its own); give ``--model`` a learned skeleton trained with ``arm=true``.
Written to ``benchmarks/results/ansur_bones_arm.json``. Both report where the bony radial styloid
lies against the skin's (does the hand stay in the body's hand).
"""
from __future__ import annotations

import argparse
import json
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


#: ANSUR II outside measurements of the second row ("more inputs"; mm)
RICH = ("sittingheight", "crotchheight", "hipbreadth", "bideltoidbreadth", "sleevelengthspinewrist",
        "thighcircumference", "shouldercircumference")
#: ridge strengths tried for the second row's learned regressor
RICH_ALPHAS = (1e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0, 3.0, 10.0)


def load_rich_model(cache: Path, train_rows: dict, fit, features):
    """The second row's learned regressor: ridge (strength per target by 5-fold CV, as
    ``intus train skeleton`` does: :func:`engine.skeleton.learned.cross_validate`) from the body
    features of the training subjects' fitted bodies (saved by ``intus train skeleton`` in the
    cache) and their :data:`RICH` measurements to the bony measurements, with the training
    vectors' PCA; None when no saved training set matches."""
    from intus.engine.skeleton.learned import CORE, TARGETS, VECTOR, cross_validate
    from intus.engine.skeleton.learned_training import SCALES, TrainingSet, core_rows

    files = sorted(cache.glob("training_set_n*_s0.npz"), key=lambda f: int(f.name.split("_n")[1].split("_")[0]))
    if not files:
        print("no saved training set: run 'intus train skeleton' first (second row left out)")
        return None
    z = np.load(files[-1], allow_pickle=False)
    if (tuple(str(f) for f in z["features"]) != tuple(features)
            or tuple(str(f) for f in z["vector"]) != VECTOR or tuple(str(f) for f in z["targets"]) != TARGETS):
        print(f"{files[-1].name} has other features or another skeleton vector (second row left out)")
        return None
    ts = TrainingSet(*(z[f] if f in z.files else np.zeros(0) for f in TrainingSet.FIELDS))
    n_core = len(CORE) + len(RICH)  # the extra outside measurements beside the body's own, penalised as they are
    x = np.c_[core_rows(ts), [[float(train_rows[int(i)][k]) for k in RICH] for i in z["ids"]], z["x"]]
    cv = cross_validate(x, z["truth"], RICH_ALPHAS, 5, 0, n_core, SCALES)
    print(f"second row: learned regressor on {len(x)} training bodies + {len(RICH)} more inputs, alpha {cv['alpha']}, "
          f"surface scale {cv['scale']}")
    return fit(x, z["truth"], z["v"], cv["alpha"], n_core=n_core, scale=cv["scale"])


def bodies_path(samples: int, seed: int, arm: bool = False) -> Path:
    from intus.engine.paths import cache_dir

    import hashlib

    from intus.engine.skeleton.ansur import fit_setting

    digest = hashlib.sha1(repr(fit_setting(arm)).encode()).hexdigest()[:8]
    return cache_dir() / "ansur" / f"bodies_fit_n{samples}_s{seed}_{digest}.npz"


def load_bodies(samples: int, seed: int, arm: bool = False) -> dict:
    """Held-out subjects' fitted bodies saved by ``--bodies-only`` (id -> (BodyFit without the
    surface, seconds the fit took)), or {} when none match the body fit's settings."""
    from intus.engine.skeleton.ansur import ARM_LOCAL, FREE, LOCAL, BodyFit, fit_inputs, fit_setting

    f = bodies_path(samples, seed, arm)
    if not f.is_file():
        return {}
    z = np.load(f, allow_pickle=False)
    if str(z["settings"]) != repr(fit_setting(arm)):
        return {}
    nx, nl, ni = len(FREE), len(LOCAL) + (len(ARM_LOCAL) if arm else 0), len(fit_inputs(arm))
    out = {}
    for i, b in zip(z["ids"], z["body"]):
        out[int(i)] = (BodyFit(b[:nx], b[nx:nx + nl], {}, b[nx + nl:nx + nl + ni], b[nx + nl + ni:nx + nl + 2 * ni],
                               None, None, int(b[-3]), bool(b[-2])), float(b[-1]))
    return out


def save_bodies(samples: int, seed: int, ids: list, body: list, arm: bool = False) -> None:
    from intus.engine.atomic import write_npz_atomic
    from intus.engine.skeleton.ansur import fit_setting

    old = load_bodies(samples, seed, arm)
    keep = [(i, b) for i, b in zip(ids, body)]
    f = bodies_path(samples, seed, arm)
    if old:
        z = np.load(f, allow_pickle=False)
        have = set(ids)
        keep += [(int(i), b) for i, b in zip(z["ids"], z["body"]) if int(i) not in have]
    write_npz_atomic(f, ids=np.array([k[0] for k in keep]), body=np.array([k[1] for k in keep]),
                     settings=np.array(repr(fit_setting(arm))))


def evaluate_subjects(job: tuple) -> dict[str, list]:
    """Fit, place and measure held-out subjects (one worker's share; see the module docstring)."""
    import os

    os.environ.setdefault("INTUS_ANNY_CACHE_DIR", str(Path.home() / ".cache" / "intus" / "anny"))
    from intus.engine.body.model import cpu_fit_mode
    from intus.engine.paths import cache_dir
    from intus.engine.skeleton.ansur import QUANTITIES, ansur_inputs, fit_body, fit_inputs, fit_model, surrogate
    from intus.engine.skeleton.landmarks import anny_landmarks
    from intus.engine.skeleton.learned import (N_LOG, PLACEMENT_TOL, SHIFT_UNIT_MM, apply_vector, body_features, core_features, fit_vector,
                                               learned_model, learned_skeleton)
    from intus.engine.skeleton.placement import generic_skeleton, place_skeleton
    from intus.engine.skeleton.shape import HEIGHTS, bony_heights_mm

    import torch

    subset, samples, seed, rich, bodies_only, model_path, other_path, arm = job
    inputs = fit_inputs(arm)
    model, lms, g = fit_model(arm), anny_landmarks(), generic_skeleton()
    learned = None if bodies_only else learned_model(model_path)
    other = learned_model(other_path) if other_path and not bodies_only else None
    cached = load_bodies(samples, seed, arm)
    out: dict[str, list] = {k: [] for k in ("pl", "ph", "pr", "pg", "fr", "fr0", "prich", "t_rules", "t_learned", "t_body",
                                            "n_eval", "conv", "c_learned", "ids", "body", "pother", "wrist", "psurf",
                                            "praw", "shifts", "pn")}
    t1 = time.perf_counter()
    with cpu_fit_mode(1):
        surs = {s: surrogate(model, s, samples, seed, cache_dir() / "ansur", 3) for s in "MF"}
        for i, r in enumerate(subset):
            tz = time.perf_counter()
            if r["id"] in cached:  # fitted before (--bodies-only): the same body, rebuilt
                body, dt = cached[r["id"]]
                with torch.no_grad():
                    o = model(model.shape_from_dict(body.phenotype(r["sex"])), model.zero_pose())
                body.vertices, body.joints = o.vertices[0].double().numpy(), o.joints[0].double().numpy()
            else:
                body = fit_body(model, surs[r["sex"]], r["sex"], ansur_inputs(r, inputs), arm=arm)
                dt = time.perf_counter() - tz
            out["t_body"].append(dt)
            out["ids"].append(r["id"])
            out["body"].append(np.r_[body.x, body.local, body.start_residual, body.residual, body.evaluations,
                                     float(body.converged), dt])
            verts, joints = body.vertices, body.joints
            out["fr"].append(body.residual)
            out["fr0"].append(body.start_residual)
            out["n_eval"].append(body.evaluations)
            out["conv"].append(body.converged)
            if bodies_only:
                if (i + 1) % 10 == 0 or i + 1 == len(subset):  # saved as it goes: a stopped run keeps its bodies
                    save_bodies(samples, seed, out["ids"], out["body"], arm)
                continue
            ta, ca = time.perf_counter(), time.process_time()
            rules = place_skeleton(verts, lms, g, skeleton="rules")
            tb = time.perf_counter()
            # the body's own measurements (what it measures: the inputs plus the fit's residuals) and sex
            meas = {**dict(zip(inputs, np.array([ansur_inputs(r, inputs)[k] for k in inputs]) + body.residual)),
                    "female": float(r["sex"] == "F")}
            sk = learned_skeleton(rules, verts, lms.as_dict(verts), learned, body=meas)  # = place_skeleton's default
            tc, cc = time.perf_counter(), time.process_time()
            sk_h = learned_skeleton(rules, verts, lms.as_dict(verts), learned, shifts="free", body=meas)
            sk_n = learned_skeleton(rules, verts, lms.as_dict(verts), learned, shifts="none", body=meas)
            m_n = sk_n.measurements_mm()
            out["pn"].append([m_n[k] for k in QUANTITIES] + list(bony_heights_mm(sk_n, float(verts[:, 2].min())).values()))
            out["praw"].append(learned.predict(body_features(verts, lms.as_dict(verts), rules), meas).tolist())
            out["shifts"].append((np.asarray(sk_h.shape_vector)[N_LOG:] * SHIFT_UNIT_MM).tolist())
            sk_s = learned_skeleton(rules, verts, lms.as_dict(verts), learned)  # the surface alone
            m_s, floor = sk_s.measurements_mm(), float(verts[:, 2].min())
            out["psurf"].append([m_s[k] for k in QUANTITIES] + list(bony_heights_mm(sk_s, floor).values()))
            out["t_rules"].append(tb - ta)
            out["t_learned"].append(tc - ta)
            out["c_learned"].append(cc - ca)
            m_r, m_l = rules.measurements_mm(), sk.measurements_mm()
            out["pr"].append([m_r[k] for k in QUANTITIES] + list(bony_heights_mm(rules, floor).values()))
            out["pl"].append([m_l[k] for k in QUANTITIES] + list(bony_heights_mm(sk, floor).values()))
            m_h = sk_h.measurements_mm()
            out["ph"].append([m_h[k] for k in QUANTITIES] + list(bony_heights_mm(sk_h, floor).values()))
            rm = rig_joint_measures(model, joints)
            out["pg"].append([rm[k] for k in QUANTITIES] + [np.nan] * len(HEIGHTS))
            skin = lms.as_dict(verts)
            axis = skin["radial_styloid.R"] - skin["humeral_epicondyle_lat.R"]
            axis = axis / np.linalg.norm(axis)
            wj = joints[model.joint_names.index("wrist.R")]
            out["wrist"].append([float((s_.world.apply_np(s_.bony_points()["radial_styloid_r"]) - ref) @ axis)
                                 for ref in (skin["radial_styloid.R"], wj) for s_ in (rules, sk)])
            if other is not None:
                sk_o = learned_skeleton(rules, verts, lms.as_dict(verts), other, body=meas)
                m_o = sk_o.measurements_mm()
                out["pother"].append([m_o[k] for k in QUANTITIES] + list(bony_heights_mm(sk_o, floor).values()))
            if rich is not None:
                core_r = np.r_[core_features(meas), [float(r[k]) for k in RICH]]
                pred_r = rich.predict(body_features(verts, lms.as_dict(verts), rules), core_r)
                v_r = rich.clip(fit_vector(rules, pred_r, tol=PLACEMENT_TOL).v)  # as the placement does
                sk_r = apply_vector(rules, v_r, False)
                m_x = sk_r.measurements_mm()
                out["prich"].append([m_x[k] for k in QUANTITIES] + list(bony_heights_mm(sk_r, floor).values()))
            if (i + 1) % 25 == 0:
                print(f"  {i + 1}/{len(subset)} subjects of a worker ({time.perf_counter() - t1:.0f} s)", flush=True)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, default=500)
    ap.add_argument("--samples", type=int, default=256, help="surrogate samples per sex")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=1, help="processes for the per-subject fits")
    ap.add_argument("--model", default=None, help="learned skeleton weights (default: the shipped ones)")
    ap.add_argument("--other-model", default=None, help="another learned skeleton, shown as an extra row")
    ap.add_argument("--cached-only", action="store_true",
                    help="evaluate only the subjects whose bodies a --bodies-only run saved")
    ap.add_argument("--bodies-only", action="store_true",
                    help="only fit the subjects' bodies and save them (in the cache) for a later run")
    ap.add_argument("--arm", action="store_true",
                    help="fit the bodies to the sleeve outseam too (engine.skeleton.ansur.ARM_INPUTS); the regression "
                         "gets it as well; results in ansur_bones_arm.json (use a --model trained with arm=true)")
    args = ap.parse_args(argv)
    import os

    os.environ.setdefault("INTUS_ANNY_CACHE_DIR", str(Path.home() / ".cache" / "intus" / "anny"))
    from intus.engine.body.model import cpu_fit_mode
    from intus.engine.paths import cache_dir
    from intus.engine.skeleton.ansur import (INPUTS, QUANTITIES, ansur_inputs, ansur_truth, fit_body, fit_inputs, fit_model,
                                             load_ansur, poly_features, split, surrogate)
    from intus.engine.skeleton.landmarks import anny_landmarks
    from intus.engine.skeleton.learned import FEATURES, MODEL_PATH, SHIFT_BOUNDS_MM, _fit, body_measurements
    from intus.engine.skeleton.placement import generic_skeleton, place_skeleton
    from intus.engine.skeleton.shape import HEIGHTS, SHIFTS

    t_start = time.perf_counter()
    ins = fit_inputs(args.arm)
    rows = load_ansur()
    train, test = split(rows)
    rng = np.random.default_rng(args.seed)
    pick = rng.choice(len(test), size=min(args.subjects, len(test)), replace=False)
    subset = [test[i] for i in sorted(pick)]
    # a random order (both sexes mixed), so that the bodies fitted by a stopped --bodies-only run are a
    # random sample of the subset; --cached-only evaluates those
    subset = [subset[i] for i in np.random.default_rng(args.seed + 1).permutation(len(subset))]
    if args.cached_only and not args.bodies_only:
        have = load_bodies(args.samples, args.seed, args.arm)
        subset = [r for r in subset if r["id"] in have]
    n_m, n_f = sum(r["sex"] == "M" for r in subset), sum(r["sex"] == "F" for r in subset)
    print(f"ANSUR II: {len(rows)} subjects; regression trained on {len(train)} (even ids); "
          f"evaluated on {len(subset)} of the {len(test)} held out (odd ids; {n_m} M, {n_f} F)")

    def design(rs: list[dict], extra: tuple[str, ...] = (), inputs: tuple[str, ...] = ins) -> np.ndarray:
        x = np.array([[ansur_inputs(r, inputs)[k] for k in inputs] + [1.0 if r["sex"] == "F" else 0.0]
                      + [float(r[k]) for k in extra] for r in rs])
        return np.c_[np.ones(len(x)), x]

    def all_truth(rs: list[dict]) -> np.ndarray:
        return np.array([[ansur_truth(r)[k] for k in QUANTITIES] + [float(r[h]) for h in HEIGHTS] for r in rs])

    y_train = all_truth(train)
    truth = all_truth(subset)
    pred_lin = design(subset) @ np.linalg.lstsq(design(train), y_train, rcond=None)[0]
    pred_lin5 = design(subset, inputs=INPUTS) @ np.linalg.lstsq(design(train, inputs=INPUTS), y_train, rcond=None)[0]
    pred_lin_rich = design(subset, RICH) @ np.linalg.lstsq(design(train, RICH), y_train, rcond=None)[0]
    rich = None if args.arm else load_rich_model(Path(os.environ.get("RICH_DIR", cache_dir() / "ansur")), {r["id"]: r for r in train}, _fit, FEATURES)

    model = fit_model(args.arm)
    lms = anny_landmarks()
    g = generic_skeleton()
    cache = cache_dir() / "ansur"
    with cpu_fit_mode(1):
        t0 = time.perf_counter()
        surs = {s: surrogate(model, s, args.samples, args.seed, cache, 3, log=print) for s in "MF"}
        t_sur = time.perf_counter() - t0
        for sex, sur in surs.items():
            ok = np.isfinite(sur["y"]).all(1)
            rms = np.sqrt(((poly_features(sur["x"][ok]) @ sur["coef"] - sur["y"][ok]) ** 2).mean(0))
            print(f"  surrogate {sex}: in-sample rms " + ", ".join(f"{k} {v:.1f}" for k, v in zip(INPUTS, rms)))
    bounds = np.linspace(0, len(subset), args.workers + 1).round().astype(int)
    jobs = [(subset[a:b], args.samples, args.seed, rich, args.bodies_only, args.model, args.other_model, args.arm)
            for a, b in zip(bounds[:-1], bounds[1:])]
    if args.workers > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(args.workers, mp_context=mp.get_context("spawn")) as ex:
            parts = list(ex.map(evaluate_subjects, jobs))
    else:
        parts = [evaluate_subjects(j) for j in jobs]
    res = {k: [x for p in parts for x in p[k]] for k in parts[0]}
    save_bodies(args.samples, args.seed, res["ids"], res["body"], args.arm)
    if args.bodies_only:
        print(f"{len(res['ids'])} fitted bodies saved in {bodies_path(args.samples, args.seed, args.arm)}")
        return 0
    pl, pr, pg, fr, fr0, prich = (res[k] for k in ("pl", "pr", "pg", "fr", "fr0", "prich"))
    t_rules, t_learned, t_body, n_eval, conv = (res[k] for k in ("t_rules", "t_learned", "t_body", "n_eval", "conv"))
    # placement time of the default (learned) skeleton, on its own (no benchmark worker beside it)
    quiet, quiet_cpu, quiet_meas = [], [], []
    with cpu_fit_mode(1):
        for r in subset[:10]:
            body = fit_body(model, surs[r["sex"]], r["sex"], ansur_inputs(r, ins), arm=args.arm)
            ta, ca = time.perf_counter(), time.process_time()
            place_skeleton(body.vertices, lms, g, model_path=args.model,
                           body={**body.measurements, "female": float(r["sex"] == "F")})
            quiet.append(time.perf_counter() - ta)
            quiet_cpu.append(time.process_time() - ca)
            tm = time.perf_counter()  # what a caller with the body model pays once per body (engine/skeleton/rig.py)
            body_measurements(model, model.shape_from_dict(body.phenotype(r["sex"])))
            quiet_meas.append(time.perf_counter() - tm)
    pred_learned, pred_rules, pred_rig, fit_res, fit_res0 = map(np.array, (pl, pr, pg, fr, fr0))
    names = list(QUANTITIES) + list(HEIGHTS)
    mae = lambda p: np.abs(p - truth).mean(0)  # noqa: E731
    bias = lambda p: (p - truth).mean(0)  # noqa: E731
    corr = lambda p: [float(np.corrcoef(p[:, k], truth[:, k])[0, 1]) for k in range(len(names))]  # noqa: E731
    methods = [("Intus, learned", pred_learned), ("Intus, learned, no height shifts", np.array(res["pn"])),
               ("Intus, learned, unbounded height shifts", np.array(res["ph"])),
               ("Intus, learned from the surface alone", np.array(res["psurf"])),
               ("Intus, rules", pred_rules),
               ("linear regression", pred_lin), ("Anny rig joints", pred_rig)]
    if args.other_model:
        methods += [("learned, other model", np.array(res["pother"]))]
    if args.arm:
        methods += [("linear regression from the five inputs (no outseam)", pred_lin5)]
    if rich is not None:
        methods += [("learned + more inputs", np.array(prich)), ("regression + more inputs", pred_lin_rich)]
    print()
    print("Body fit to external measurements, mean absolute residual (mm; kg), surrogate start -> exact steps: "
          + ", ".join(f"{k} {a:.1f} -> {b:.1f}" for k, a, b in zip(ins, np.nanmean(np.abs(fit_res0), 0),
                                                                   np.nanmean(np.abs(fit_res), 0))))
    print(f"  within tolerance for {np.mean(conv):.0%} of the subjects; {np.mean(n_eval):.1f} body evaluations, "
          f"{np.mean(t_body):.2f} s per subject")
    print()
    short = {"trochanterionheight": "troch_h", "lateralfemoralepicondyleheight": "femepi_h", "tibialheight": "tibiale_h",
             "lateralmalleolusheight": "malleol_h", "iliocristaleheight": "iliocr_h", "acromialheight": "acrom_h"}
    heads = [short.get(q, q) for q in names]
    print(f"{'MAE (mm)':<25s}" + "".join(f"{q:>11s}" for q in heads))
    for name, p in methods:
        print(f"{name:<25s}" + "".join(f"{v:11.1f}" for v in mae(p)))
    for name, p in methods:
        if name != "Anny rig joints":
            print(f"{'bias ' + name:<25s}" + "".join(f"{v:11.1f}" for v in bias(p)))
    print(f"{'ratio learned/lin':<25s}" + "".join(f"{v:11.2f}" for v in mae(pred_learned) / mae(pred_lin)))
    if rich is not None:
        print(f"{'ratio (more inputs)':<25s}" + "".join(f"{v:11.2f}" for v in mae(np.array(prich)) / mae(pred_lin_rich)))
    raw = np.array(res["praw"])
    print(f"{'regressor output':<25s}" + "".join(f"{v:11.1f}" for v in mae(raw)))
    sh = np.array(res["shifts"])
    shift_stats = {k: {"mean": float(a), "sd": float(b), "p5": float(c), "p95": float(d)} for k, a, b, c, d in
                   zip(SHIFTS, sh.mean(0), sh.std(0), np.percentile(sh, 5, 0), np.percentile(sh, 95, 0))}
    print("predicted height shifts (mm; mean / s.d. / 5th-95th percentile): " + ", ".join(
        f"{k} {x['mean']:.1f} / {x['sd']:.1f} / {x['p5']:.1f}..{x['p95']:.1f}" for k, x in shift_stats.items()))
    print(f"{'ANSUR mean':<25s}" + "".join(f"{v:11.1f}" for v in truth.mean(0)))
    print(f"{'ANSUR s.d.':<25s}" + "".join(f"{v:11.1f}" for v in truth.std(0)))
    total = time.perf_counter() - t_start
    w = np.array(res["wrist"])
    print("bony radial styloid beyond the skin styloid along the forearm (mm; rules / learned): mean "
          f"{w[:, 0].mean():.1f} / {w[:, 1].mean():.1f}, 95th percentile {np.percentile(w[:, 0], 95):.1f} / "
          f"{np.percentile(w[:, 1], 95):.1f}, max {w[:, 0].max():.1f} / {w[:, 1].max():.1f}; beyond Anny's wrist "
          f"joint: mean {w[:, 2].mean():.1f} / {w[:, 3].mean():.1f}, max {w[:, 2].max():.1f} / {w[:, 3].max():.1f}")
    print(f"\nsurrogate {t_sur:.0f} s; placement per subject: rules {np.mean(t_rules):.3f} s, learned "
          f"{np.mean(t_learned):.3f} s (rules + correction; median {np.median(t_learned):.3f} s; alone "
          f"{np.mean(quiet):.3f} s); CPU time {np.mean(res['c_learned']):.3f} s (alone {np.mean(quiet_cpu):.3f} s); "
          f"total {total:.0f} s")
    fl = lambda d: {name: dict(zip(names, [None if not np.isfinite(x) else float(x) for x in f(p)]))  # noqa: E731
                    for name, p in methods for f in [d]}
    numbers = {
        "subjects": len(subset), "men": int(n_m), "women": int(n_f),
        "split": "held out: odd ANSUR II subject ids; learned model and linear regression trained on even ids",
        "regression_training_subjects": len(train), "learned_model": str(args.model or MODEL_PATH.name),
        "learned_model_meta": json.loads(str(np.load(args.model or MODEL_PATH, allow_pickle=False)["meta"])),
        "other_model": args.other_model,
        "quantities": names,
        "heights": "bony landmark heights above the fitted body's lowest vertex (ANSUR: standing, from the floor); "
                   "the Anny rig has no such landmarks (null)",
        "more_inputs": list(RICH) if rich is not None else None,
        "more_inputs_note": "second row: the same fitted body (five outside measurements); the extra ANSUR outside "
                            "measurements are given to the learned regressor (beside the body features, ridge "
                            "trained on the same training subjects' bodies) and to the regression; the body itself "
                            "is not refitted to them",
        "mae_mm": fl(mae), "bias_mm": fl(bias), "correlation": fl(lambda p: np.array(corr(p))),
        "regressor_output_mae_mm": dict(zip(names, map(float, mae(raw)))),
        "predicted_shifts_mm": {"what": "the vertical shifts of the vector fitted to the predicted measurements, before "
                                        "the default placement's bounds (learned-heights applies them as they are)",
                                **shift_stats},
        "shift_bounds_mm": {k: list(v) for k, v in SHIFT_BOUNDS_MM.items()},
        "body_fit_inputs": list(ins),
        "body_fit_mean_abs_residual": dict(zip(ins, map(float, np.nanmean(np.abs(fit_res), 0)))),
        "body_fit_median_abs_residual": dict(zip(ins, map(float, np.nanmedian(np.abs(fit_res), 0)))),
        "body_fit_surrogate_start_mean_abs_residual": dict(zip(ins, map(float, np.nanmean(np.abs(fit_res0), 0)))),
        "body_fit_within_tolerance": float(np.mean(conv)), "body_fit_evaluations_mean": float(np.mean(n_eval)),
        "body_fit_s_mean": float(np.mean(t_body)),
        "ansur_mean_mm": dict(zip(names, map(float, truth.mean(0)))),
        "ansur_sd_mm": dict(zip(names, map(float, truth.std(0)))),
        "placement_rules_s_mean": float(np.mean(t_rules)), "placement_learned_s_mean": float(np.mean(t_learned)),
        "placement_learned_s_median": float(np.median(t_learned)),
        "wrist_beyond_skin_styloid_mm": {
            "what": "bony radial styloid beyond the skin's radial styloid landmark along the skin forearm "
                    "(lateral epicondyle -> styloid), right arm; > 0: into the hand",
            **{name: {"mean": float(np.mean(w)), "p95": float(np.percentile(w, 95)), "max": float(np.max(w))}
               for name, w in zip(("rules", "learned"), np.array(res["wrist"])[:, :2].T)}},
        "wrist_beyond_anny_wrist_joint_mm": {
            "what": "the same, beyond Anny's own wrist joint (rig bone head 'wrist.R' of the fitted body)",
            **{name: {"mean": float(np.mean(w)), "p95": float(np.percentile(w, 95)), "max": float(np.max(w))}
               for name, w in zip(("rules", "learned"), np.array(res["wrist"])[:, 2:].T)}},
        "placement_learned_s_alone_mean": float(np.mean(quiet)),
        "placement_learned_cpu_s_alone_mean": float(np.mean(quiet_cpu)),
        "placement_learned_cpu_s_mean": float(np.mean(res["c_learned"])),
        "body_measurements_s_alone_mean": float(np.mean(quiet_meas)),
        "placement_note": "rules + learned correction per subject inside the benchmark workers (machine shared by "
                          "other jobs); 'alone': place_skeleton (default, learned) timed in the main process "
                          "after the workers, 10 subjects; cpu: process CPU time (1 torch thread), what the placement costs "
                          "without other jobs on the cores",
        "surrogate_s": float(t_sur), "total_s": float(total),
    }
    write_result("ansur_bones_arm" if args.arm else "ansur_bones", numbers, settings=vars(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
