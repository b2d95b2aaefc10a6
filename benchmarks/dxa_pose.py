"""The DXA body fit on posed phantoms, with and without the silhouette pose estimate.

    .venv/bin/python benchmarks/dxa_pose.py [--seed 31] [--posed 20] [--lying 5] [--pixel-mm 2]

Makes ``--posed`` phantoms with ``pose="random"`` (subjects 0.. of ``--seed``: arms abducted
5-60 deg further than lying, elbows flexed, legs apart, head turned and tilted; see
:mod:`engine.phantom.pose`) and ``--lying`` phantoms in the lying pose (subjects of
``--seed + 1``), renders their DXA on a ``--pixel-mm`` grid (coarse MRI: it is not used),
and on each phantom's true skin mask runs

* the pose estimate (:func:`engine.fitting.dxa_pose.estimate_dxa_pose`): its coronal angles
  against the true skeleton's (deg) and its joint centres against the true ones (in-plane mm);
* the body fit (:func:`engine.fitting.dxa.fit_dxa`) twice, ``pose_init`` off (the fixed lying
  start) and on: silhouette IoU and mean boundary distance (mm) against the mask, and the
  fitted body's joints (Anny landmarks) against the phantom body's own posed Anny joints
  (in the image plane and in 3-D, mm; the DXA body is the table-pressed one, whose joints
  the table moves by a few mm at most), seconds.

Writes ``benchmarks/results/dxa_pose.json`` (per phantom and summaries).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from _results import write_result  # noqa: E402

#: the joints compared (Anny landmark names = the estimate's names)
LIMB_JOINTS = ("shoulder.L", "shoulder.R", "elbow.L", "elbow.R", "wrist.L", "wrist.R", "hip.L", "hip.R",
               "knee.L", "knee.R", "ankle.L", "ankle.R")
ANGLES = ("shoulder_abduction_l", "shoulder_abduction_r", "forearm_abduction_l", "forearm_abduction_r",
          "hip_abduction_l", "hip_abduction_r", "shank_abduction_l", "shank_abduction_r", "head_tilt")


def _settings(pixel_mm: float):  # type: ignore[no-untyped-def]
    from intus.engine.phantom.generate import PhantomSettings
    from intus.engine.phantom.table import TableSettings
    from intus.engine.phantom.tissues import TissueModel

    return PhantomSettings(mri_spacing=(6.0, 6.0, 20.0), mri_supersample=(1, 2), dxa_pixel_mm=pixel_mm,
                           tissue=TissueModel(coarse_mm=6.0), table=TableSettings(grid_mm=10.0, gap_mm=10.0, outer=5))


def _summary(rows: list[dict], key: str) -> dict[str, float]:
    v = np.array([r[key] for r in rows], float)
    return {"mean": float(v.mean()), "median": float(np.median(v)), "min": float(v.min()), "max": float(v.max())}


def one(data, model) -> dict:  # type: ignore[no-untyped-def]
    from intus.engine.fitting.dxa import DxaFitOptions, fit_dxa
    from intus.engine.fitting.dxa_pose import coronal_angles, estimate_dxa_pose
    from intus.engine.phantom.pose import BSM_JOINTS

    mask = data.dxa_masks.array[0] > 0
    geom = data.dxa_masks.geometry
    sk = data.skeleton
    true = {BSM_JOINTS[k]: np.asarray(v, float) for k, v in sk["joints_mm"].items() if k in BSM_JOINTS}
    if data.pose is not None:
        true["head"] = np.asarray(data.pose["joints_mm"]["head"], float)
    true_angles = coronal_angles(true)
    t0 = time.monotonic()
    est = estimate_dxa_pose(mask, geom, data.dxa.height_m)
    row: dict = {"seed": data.subject.seed, "index": data.subject.index, "posed": data.pose is not None,
                 "sex": data.subject.sex, "bmi": round(data.subject.bmi, 2), "estimate_seconds": time.monotonic() - t0,
                 "limbs": est.limbs}
    row["angle_error_deg"] = {k: est.angles[k] - true_angles[k] for k in ANGLES if k in true_angles and k in est.angles}
    row["estimate_joint_error_mm"] = float(np.mean([np.linalg.norm(est.joints[k] - true[k][[0, 2]])
                                                    for k in LIMB_JOINTS]))
    anny = {k: np.asarray(v, float) for k, v in data.tissues.joints.items()}
    for init in (False, True):
        t0 = time.monotonic()
        fit = fit_dxa(mask, geom, model, sex=data.subject.sex, height_m=data.dxa.height_m,
                      options=DxaFitOptions(pose_init=init))
        sec = time.monotonic() - t0
        j = {k: fit.joints[model.landmarks[k]] for k in LIMB_JOINTS}
        d2 = [float(np.linalg.norm((j[k] - anny[k])[[0, 2]])) for k in LIMB_JOINTS]
        d3 = [float(np.linalg.norm(j[k] - anny[k])) for k in LIMB_JOINTS]
        tag = "with_estimate" if init else "lying_start"
        row[tag] = {"iou": fit.iou, "boundary_mm": fit.metrics["boundary_mm"], "joint_error_2d_mm": float(np.mean(d2)),
                    "joint_error_2d_max_mm": float(np.max(d2)), "joint_error_3d_mm": float(np.mean(d3)),
                    "seconds": sec, "iterations": fit.metrics["iterations"]}
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=31)
    ap.add_argument("--posed", type=int, default=20)
    ap.add_argument("--lying", type=int, default=5)
    ap.add_argument("--pixel-mm", type=float, default=2.0)
    args = ap.parse_args(argv)

    import torch

    from intus.engine.body.anny_model import anny_model
    from intus.engine.phantom.generate import simulate_phantom

    torch.set_num_threads(min(2, torch.get_num_threads()))
    model = anny_model()
    cfg = _settings(args.pixel_mm)
    rows = []
    jobs = [(args.seed, i, "random") for i in range(args.posed)] + [(args.seed + 1, i, None) for i in range(args.lying)]
    for seed, i, pose in jobs:
        t0 = time.monotonic()
        data = simulate_phantom(seed, i, settings=cfg, model=model, pose=pose)
        row = one(data, model)
        row["phantom_seconds"] = time.monotonic() - t0 - row["lying_start"]["seconds"] - row["with_estimate"]["seconds"]
        rows.append(row)
        a, b = row["lying_start"], row["with_estimate"]
        print(f"seed {seed} #{i} {'posed' if pose else 'lying'}: IoU {a['iou']:.3f} -> {b['iou']:.3f}, "
              f"boundary {a['boundary_mm']:.1f} -> {b['boundary_mm']:.1f} mm, joints "
              f"{a['joint_error_2d_mm']:.1f} -> {b['joint_error_2d_mm']:.1f} mm", flush=True)

    numbers: dict = {}
    for group, sel in (("posed", [r for r in rows if r["posed"]]), ("lying", [r for r in rows if not r["posed"]])):
        if not sel:
            continue
        g: dict = {"count": len(sel)}
        for tag in ("lying_start", "with_estimate"):
            flat = [r[tag] for r in sel]
            g[tag] = {k: _summary(flat, k) for k in ("iou", "boundary_mm", "joint_error_2d_mm", "joint_error_3d_mm",
                                                      "seconds")}
            g[tag]["iou_below_0.9"] = int(sum(f["iou"] < 0.9 for f in flat))
        err = {k: [r["angle_error_deg"][k] for r in sel if k in r["angle_error_deg"]] for k in ANGLES}
        g["estimate_angle_abs_error_deg"] = {k: {"mean": float(np.mean(np.abs(v))), "max": float(np.max(np.abs(v))),
                                                 "bias": float(np.mean(v))} for k, v in err.items() if v}
        g["estimate_joint_error_mm"] = _summary(sel, "estimate_joint_error_mm")
        g["estimate_seconds"] = _summary(sel, "estimate_seconds")
        numbers[group] = g
    numbers["phantoms"] = rows
    write_result("dxa_pose", numbers, settings={"seed": args.seed, "posed": args.posed, "lying": args.lying,
                                                "dxa_pixel_mm": args.pixel_mm, "fit": "fit_dxa defaults",
                                                "lying_seed": args.seed + 1})
    for group in ("posed", "lying"):
        if group in numbers:
            g = numbers[group]
            print(group, {t: {k: round(g[t][k]["mean"], 3) for k in ("iou", "boundary_mm", "joint_error_2d_mm")}
                          for t in ("lying_start", "with_estimate")})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
