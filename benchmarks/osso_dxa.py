"""OSSO on DXA phantoms: the refined skeleton against the unrefined one, the height-scaled
template (Anatomy Transfer baseline) and the true bones, on held-out phantom subjects.

    nice .venv/bin/python benchmarks/osso_dxa.py [--count 50] [--seed 1313] [--pose random]

Each subject (:func:`engine.phantom.generate.simulate_phantom`, sexes alternating, seed
``--seed`` that no test or training uses; posed with ``--pose random`` where the phantom
generator offers it) is rendered as a DXA pair; then, in one run:

* **osso**: the ``osso`` predictor's chain (:func:`plugins.osso.run_chain`: masks, body fit,
  learned skeleton, refinement to the bone mask);
* **skel**: the same skeleton before the refinement (what ``intus predict skel`` gives on
  that body fit, with the chain's pinned shoulders: :func:`plugins.skel.predictor.pinned_shoulder_fit`);
* **template**: the generic BSM scaled to the body's height and posed in the fitted body
  (:func:`engine.skeleton.template.template_rig`, the thesis's Anatomy Transfer baseline;
  skipped when that module is absent);
* **truth**: the phantom's true bones (on the DXA table) projected: the upper bound.

Metrics against the bone mask M_B computed from the DXA (OSSO's rule): intersection ratio,
directed HD M_B -> projection (px and mm), Dice, share of the projection inside M_B,
symmetric HD; against the true bones (``data.dxa_tissues``: the supine body on the table
that the DXA images, in the DXA's world frame): the 3-D error of the bony landmarks
(:mod:`engine.skeleton.bony`: 39, then 43 with the iliac-crest and heel-pad points), its
in-plane (coronal) part, its mean signed and absolute part per LPS axis (and the signed
A-P part per landmark), and the mean symmetric surface distance per bone (vertex to nearest
vertex, same BSM topology). Times: the whole OSSO prediction (masks, body fit, skeleton,
refinement) per subject, wall clock, torch on one thread, on the shared machine, and the
process's CPU time for the same (``predict_cpu_s``: the wall time of an idle core; the wall
clock of a loaded machine is up to twice it).

Per-subject rows go to ``~/.cache/intus/benchmarks/osso_dxa_subjects.jsonl`` as they finish
(a rerun with the same settings continues from them); the summary to
``benchmarks/results/osso_dxa.json`` (also written every 10 subjects).
"""
from __future__ import annotations

import argparse
import inspect
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

METHODS = ("osso", "skel", "template", "truth")
PROJ_KEYS = ("intersection_ratio", "hd_px", "hd_mm", "dice", "inside_percent", "hd_sym_px", "hd_sym_mm")


def surface_distance_mm(pred: Any, truth: Any) -> dict[str, float]:
    """``{bone: mean symmetric vertex-to-nearest-vertex distance (mm)}`` over bones of the
    same name in both lists."""
    from scipy.spatial import cKDTree

    t = {m.name: np.asarray(m.vertices, float) for m in truth}
    out = {}
    for m in pred:
        if m.name not in t:
            continue
        a, b = np.asarray(m.vertices, float), t[m.name]
        d1 = cKDTree(b).query(a)[0].mean()
        d2 = cKDTree(a).query(b)[0].mean()
        out[m.name] = float(0.5 * (d1 + d2))
    return out


def evaluate(bones: Any, truth_bones: Any, mb: Any, geometry: Any) -> dict[str, Any]:
    from intus.engine.osso.groups import group_of
    from intus.engine.osso.landmarks import bony_landmarks_mm, landmark_errors_mm
    from intus.engine.osso.metrics import skeleton_metrics

    m = skeleton_metrics(bones, mb, geometry)
    row: dict[str, Any] = {k: m[k] for k in PROJ_KEYS}
    pl, tl = bony_landmarks_mm(bones), bony_landmarks_mm(truth_bones)
    err = landmark_errors_mm(pl, tl)
    inplane = {k: float(np.linalg.norm((pl[k] - tl[k])[[0, 2]])) for k in err}
    row["landmark_mm"] = float(np.mean(list(err.values())))
    row["landmark_inplane_mm"] = float(np.mean(list(inplane.values())))
    row["landmarks"] = err
    d = np.array([pl[k] - tl[k] for k in err]).reshape(-1, 3)
    row["landmark_signed_xyz_mm"] = d.mean(0).tolist()  # mean signed error per LPS axis
    row["landmark_abs_xyz_mm"] = np.abs(d).mean(0).tolist()  # mean |error| per LPS axis
    row["landmarks_signed_y"] = {k: float(pl[k][1] - tl[k][1]) for k in err}  # + : too posterior
    sd = surface_distance_mm(bones, truth_bones)
    row["surface_mm"] = float(np.mean(list(sd.values())))
    by_group: dict[str, list[float]] = {}
    for k, v in sd.items():
        by_group.setdefault(group_of(k) or "other", []).append(v)
    row["surface_by_group_mm"] = {g: float(np.mean(v)) for g, v in by_group.items()}
    return row


def template_bones(fit: Any, stature_mm: float | None) -> Any:
    """The height-scaled template posed in the fitted body (the skel predictor's path with
    the template rig), or ``None`` when the template module is absent."""
    try:
        from intus.engine.skeleton.template import template_rig
    except ImportError:
        return None
    from intus.plugins.skel.predictor import SkelPredictor

    class TemplateSkel(SkelPredictor):
        def rig_for(self, model, shape, skeleton="learned", model_path=None):  # type: ignore[no-untyped-def]
            return template_rig(model, dict(shape), stature_mm=stature_mm)

    return TemplateSkel().predict({"fitted_body": fit}, {"skeleton": "learned", "model": None,
                                                         "model_file": None})["bone_meshes"]


def phantom(seed: int, index: int, sex: str, pixel_mm: float, pose: str | None) -> Any:
    from intus.engine.phantom.generate import PhantomSettings, simulate_phantom

    cfg = PhantomSettings(mri_spacing=(8.0, 8.0, 30.0), mri_supersample=(1, 1), dxa_pixel_mm=pixel_mm)
    kw: dict[str, Any] = {}
    if pose and "pose" in inspect.signature(simulate_phantom).parameters:
        kw["pose"] = pose
    return simulate_phantom(seed, index, sex, settings=cfg, **kw), bool(kw)


def run_subject(seed: int, index: int, sex: str, pixel_mm: float, pose: str | None) -> dict[str, Any]:
    from intus.plugins.osso.predictor import run_chain

    t = time.monotonic()
    ph, posed = phantom(seed, index, sex, pixel_mm, pose)
    t_ph = time.monotonic() - t
    dxa = ph.dxa
    t, c = time.monotonic(), time.process_time()
    res = run_chain(dxa, keep_unrefined=True)
    t_pred, c_pred = time.monotonic() - t, time.process_time() - c
    from intus.engine.segmentation.dxa import dxa_masks

    mb = dxa_masks(dxa).array[0] == 2  # the M_B the chain used (deterministic)
    truth = ph.dxa_tissues.bones
    rows = {"osso": evaluate(res["bone_meshes"], truth, mb, dxa.geometry),
            "skel": evaluate(res["unrefined_bones"], truth, mb, dxa.geometry),
            "truth": evaluate(truth, truth, mb, dxa.geometry)}
    tb = template_bones(res["body_fit"], None if dxa.height_m is None else 1000.0 * dxa.height_m)
    if tb is not None:
        rows["template"] = evaluate(tb, truth, mb, dxa.geometry)
    s = ph.subject
    return {"index": index, "sex": s.sex, "bmi": float(s.bmi), "stature_mm": float(s.stature_mm), "posed": posed,
            "phantom_s": t_ph, "predict_s": t_pred, "predict_cpu_s": c_pred, "times_s": res["metrics"]["times_s"],
            "body_fit_iou": res["metrics"]["body_fit_iou"],
            "refine_rounds": res["metrics"]["refinement"].get("rounds"),
            "refine_converged": res["metrics"]["refinement"].get("converged"), "methods": rows}


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {"subjects": len(rows),
                           "sexes": {s: sum(r["sex"] == s for r in rows) for s in ("F", "M")},
                           "bmi_range": [min(r["bmi"] for r in rows), max(r["bmi"] for r in rows)] if rows else [],
                           "posed_subjects": sum(bool(r["posed"]) for r in rows)}
    for meth in METHODS:
        have = [r["methods"][meth] for r in rows if meth in r["methods"]]
        if not have:
            continue
        d: dict[str, Any] = {"n": len(have)}
        for k in PROJ_KEYS + ("landmark_mm", "landmark_inplane_mm", "surface_mm"):
            v = np.array([h[k] for h in have], float)
            d[k] = {"mean": float(v.mean()), "sd": float(v.std()), "median": float(np.median(v))}
        for sex in ("F", "M"):
            hs = [r["methods"][meth] for r in rows if meth in r["methods"] and r["sex"] == sex]
            if hs:
                d[f"by_sex_{sex}"] = {k: float(np.mean([h[k] for h in hs]))
                                      for k in ("intersection_ratio", "hd_px", "landmark_mm")}
        groups: dict[str, list[float]] = {}
        for h in have:
            for g, v in h["surface_by_group_mm"].items():
                groups.setdefault(g, []).append(v)
        d["surface_by_group_mm"] = {g: float(np.mean(v)) for g, v in groups.items()}
        for k in ("landmark_signed_xyz_mm", "landmark_abs_xyz_mm"):
            if all(k in h for h in have):
                d[k] = np.mean([h[k] for h in have], 0).tolist()
        lms: dict[str, list[float]] = {}
        for h in have:
            for k, v in h["landmarks"].items():
                lms.setdefault(k, []).append(v)
        d["landmark_by_name_mm"] = {k: float(np.mean(v)) for k, v in lms.items()}
        if all("landmarks_signed_y" in h for h in have):
            d["landmark_by_name_signed_y_mm"] = {k: float(np.mean([h["landmarks_signed_y"][k] for h in have]))
                                                 for k in lms}
        out[meth] = d
    if rows and all("skel" in r["methods"] for r in rows):
        better = [r["methods"]["osso"]["landmark_mm"] < r["methods"]["skel"]["landmark_mm"] for r in rows]
        out["refinement_lowers_landmark_error_share"] = float(np.mean(better))
    t = np.array([r["predict_s"] for r in rows], float)
    if len(t):
        out["predict_s"] = {"mean": float(t.mean()), "median": float(np.median(t)), "max": float(t.max())}
        for k in ("masks_s", "body_fit_s", "skeleton_s", "refine_s"):
            v = [r["times_s"].get(k, 0.0) for r in rows]
            out["predict_s"][k] = float(np.mean(v))
        out["refine_converged_share"] = float(np.mean([bool(r["refine_converged"]) for r in rows]))
        c = np.array([r.get("predict_cpu_s", np.nan) for r in rows], float)
        if np.isfinite(c).all():  # CPU time of the process: what a prediction costs on an idle core
            out["predict_cpu_s"] = {"mean": float(c.mean()), "median": float(np.median(c)), "max": float(c.max())}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=50)
    ap.add_argument("--seed", type=int, default=1313, help="phantom seed (held out: no test or training uses it)")
    ap.add_argument("--pixel-mm", type=float, default=2.0, help="DXA pixel size of the phantoms (mm)")
    ap.add_argument("--pose", default="random", help="phantom pose ('random' where offered; 'none' for lying)")
    ap.add_argument("--deadline-s", type=float, default=0.0, help="stop starting subjects after this many seconds")
    ap.add_argument("--fresh", action="store_true", help="ignore the per-subject rows of an earlier run")
    ap.add_argument("--reverse", action="store_true",
                    help="take the subjects from the last one down (a second process beside a running one)")
    args = ap.parse_args(argv)
    from benchmarks._results import write_result

    pose = None if args.pose in ("", "none") else args.pose
    settings = {"count": args.count, "seed": args.seed, "pixel_mm": args.pixel_mm, "pose": pose}
    jsonl = Path.home() / ".cache" / "intus" / "benchmarks" / "osso_dxa_subjects.jsonl"
    jsonl.parent.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    if jsonl.is_file() and not args.fresh:
        for line in jsonl.read_text().splitlines():
            r = json.loads(line)
            if r.get("settings") == settings and r["row"]["index"] not in {x["index"] for x in rows}:
                rows.append(r["row"])  # the first row of each subject (two processes may overlap)
    elif jsonl.is_file():
        jsonl.unlink()
    done = {r["index"] for r in rows}
    t0 = time.monotonic()
    for i in (range(args.count - 1, -1, -1) if args.reverse else range(args.count)):
        if i in done:
            continue
        if args.deadline_s and time.monotonic() - t0 > args.deadline_s:
            print(f"deadline reached after {len(rows)} subjects", file=sys.stderr)
            break
        sex = "F" if i % 2 == 0 else "M"
        row = run_subject(args.seed, i, sex, args.pixel_mm, pose)
        rows.append(row)
        with jsonl.open("a") as f:
            f.write(json.dumps({"settings": settings, "row": row}) + "\n")
        m = row["methods"]
        print(f"{i:3d} {sex} BMI {row['bmi']:4.1f}: predict {row['predict_s']:5.1f} s | " + " | ".join(
            f"{k} {m[k]['intersection_ratio']:5.1f} % {m[k]['hd_px']:5.1f} px {m[k]['landmark_mm']:5.1f} mm"
            for k in METHODS if k in m), file=sys.stderr, flush=True)
        if len(rows) % 10 == 0:
            write_result("osso_dxa", summarise(rows), settings={**settings, "partial": True})
    rows.sort(key=lambda r: r["index"])
    write_result("osso_dxa", summarise(rows), settings={**settings, "partial": len(rows) < args.count})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
