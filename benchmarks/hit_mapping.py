"""HIT's canonical map (engine/hit/canonical.py) against the phantoms' true deformation.

    .venv/bin/python benchmarks/hit_mapping.py [--subjects 3] [--seed 21] [--mri-fit 1]

For ``--subjects`` phantoms of ``--seed`` (anatomical phantoms with the true skeleton, the
table compression by the BMI rule, MRI grid 4 x 4 x 12 mm), each **lying** (the phantom's
own lying pose) and **posed** (``pose="random"``: arms abducted up to 60 degrees, elbows,
legs, head), the map of the phantom's ideal fit (:func:`engine.hit.truth.phantom_fit`: true
shape, true pose -- for posed phantoms the Anny pose fitted to the free skin --, the skin on
the MRI table as the compressed surface) is compared with what the phantom knows
(:func:`engine.hit.truth.phantom_truth`):

* **skin**: every body vertex, canonical truth = the true shape's zero pose (exact);
* **bones**: every bone vertex inside the free skin, canonical truth = the true skeleton at
  its rest pose in the zero-pose body. The phantom moves bones rigidly (and fits its skeleton
  to the lying skin, ``skeleton_pose_fit_mm``), the map by blended skinning: this is the
  interior error; by region (trunk: pelvis, spine, ribs, skull; legs; arms: scapulae to
  wrists; hands), next to ``skeleton_vs_skin_by_region``: how far the skeleton's own
  skinning at the phantom's pose lies from the phantom's skin (where the true skeleton does
  not follow the skin -- the upper arms -- the bone figure is the phantom's, not the map's);
* **compression only** (lying phantoms, whose fit pose is exact): the pressed bone vertices
  decompressed vs their true free position, next to the true displacement;
* **identity**: the error of not mapping at all (scan point taken as canonical), for scale;
* **round trip** scan -> canonical -> scan over every voxel centre inside the scanned body;
* **timings**: map construction, and to_canonical / to_scan per point on a 4 mm grid inside
  the body.

With ``--mri-fit K`` the first K lying phantoms are also mapped through the real MRI fit
(:func:`engine.fitting.run.fit_input`, kind mri, prone table normal): error against the
truth end to end (fit and map together). Writes ``benchmarks/results/hit_mapping.json``.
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

REGIONS = {
    "trunk": ("pelvis", "sacrum", "spine", "ribs", "skull", "jaw"),
    "legs": ("femur", "tibia", "fibula", "patella", "talus", "foot", "calcn", "toes"),
    "arms": ("scapula", "humerus", "ulna", "radius"),
}


#: body-model parts (Anny vertex labels) of each region, for the skeleton-vs-skin check
SKIN_PARTS = {"trunk": ("torso", "pelvis", "neck", "head"),
              "legs": ("thigh.L", "thigh.R", "shank.L", "shank.R", "foot.L", "foot.R"),
              "arms": ("upper_arm.L", "upper_arm.R", "forearm.L", "forearm.R"), "hands": ("hand.L", "hand.R")}


def cm_parts():
    from intus.engine.body.anny_model import anny_model

    return anny_model().part_labels


def region(name: str) -> str:
    for k, keys in REGIONS.items():
        if any(s in name for s in keys):
            return k
    return "hands"


def stats(e: np.ndarray) -> dict[str, float]:
    e = np.asarray(e, float)
    if not len(e):
        return {"n": 0}
    return {"n": int(len(e)), "mean_mm": float(e.mean()), "median_mm": float(np.median(e)),
            "p95_mm": float(np.percentile(e, 95)), "p99_mm": float(np.percentile(e, 99)),
            "max_mm": float(e.max()), "over_10mm_fraction": float((e > 10.0).mean())}


def inside_voxels(labels, step: int = 1) -> np.ndarray:
    k, j, i = np.nonzero(labels.array[::step, ::step, ::step] > 0)
    g = labels.geometry
    return g.origin + (np.stack([i, j, k], 1) * step * g.spacing) @ g.direction.T


def grid_inside(cm, spacing: float) -> np.ndarray:
    """Points of a ``spacing`` mm grid inside the scanned (compressed) body."""
    from intus.engine.hit.canonical import occupancy_grid

    occ = occupancy_grid(cm.scan_vertices, cm.faces, spacing, 0.0)
    idx = np.stack(np.nonzero(occ.values[..., 0] > 0.5), 1)
    return occ.origin + spacing * idx


def one(data, cm, truth, lying: bool, bone_names: list[str], bone_sizes: list[int]) -> dict:
    out: dict = {}
    c = cm.to_canonical(truth.skin_scan)
    out["skin_to_canonical"] = stats(np.linalg.norm(c - truth.skin_canonical, axis=1))
    out["skin_to_scan"] = stats(np.linalg.norm(cm.to_scan(truth.skin_canonical) - truth.skin_scan, axis=1))
    out["skin_identity"] = stats(np.linalg.norm(truth.skin_scan - truth.skin_canonical, axis=1))
    if truth.bone_scan is not None:
        names = np.repeat(np.array([region(n) for n in bone_names]), bone_sizes)
        ins = cm.posed_occupancy(truth.bone_free)[:, 0] > 0.5
        cb = cm.to_canonical(truth.bone_scan[ins])
        e = np.linalg.norm(cb - truth.bone_canonical[ins], axis=1)
        out["bones_to_canonical"] = stats(e)
        out["bones_to_canonical_by_region"] = {r: stats(e[names[ins] == r]) for r in (*REGIONS, "hands")}
        out["bones_identity"] = stats(np.linalg.norm(truth.bone_scan[ins] - truth.bone_canonical[ins], axis=1))
        out["bones_inside_skin_fraction"] = float(ins.mean())
        out["skeleton_rebuild_mm"] = truth.bone_fit_mm
        parts = np.asarray(cm_parts())
        out["skeleton_vs_skin_by_region"] = {r: stats(truth.skeleton_skin_mm[np.isin(parts, ps)])
                                             for r, ps in SKIN_PARTS.items()}
        if lying:
            p = cm.decompress(truth.bone_scan)
            out["bones_decompress"] = stats(np.linalg.norm(p - truth.bone_free, axis=1))
            out["bones_true_compression"] = stats(np.linalg.norm(truth.bone_scan - truth.bone_free, axis=1))
    pts = inside_voxels(data.labels)
    back = cm.to_scan(cm.to_canonical(pts))
    rt = np.linalg.norm(back - pts, axis=1)
    out["round_trip"] = {**stats(rt), "p99_9_mm": float(np.percentile(rt, 99.9))}
    out["skeleton_pose_fit_mm"] = (data.skeleton or {}).get("pose_fit_mm")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--subjects", type=int, default=3)
    ap.add_argument("--seed", type=int, default=21)
    ap.add_argument("--mri-fit", type=int, default=1, help="lying phantoms also mapped through the real MRI fit")
    ap.add_argument("--speed-grid-mm", type=float, default=4.0)
    args = ap.parse_args()

    import torch

    from intus.engine.body.anny_model import anny_model
    from intus.engine.hit.canonical import CanonicalMap
    from intus.engine.hit.truth import phantom_fit, phantom_truth
    from intus.engine.phantom.generate import PhantomSettings, simulate_phantom
    from intus.engine.phantom.tissues import TissueModel

    torch.set_num_threads(1)
    model = anny_model()
    settings = PhantomSettings(mri_spacing=(4.0, 4.0, 12.0), mri_supersample=(1, 2), dxa_pixel_mm=4.0,
                               tissue=TissueModel(coarse_mm=6.0))
    cases = []
    speed = None
    for index in range(args.subjects):
        for pose in (None, "random"):
            t0 = time.perf_counter()
            data = simulate_phantom(args.seed, index, settings=settings, model=model, pose=pose)
            t_ph = time.perf_counter() - t0
            t0 = time.perf_counter()
            fit = phantom_fit(data, model)
            t_fit = time.perf_counter() - t0
            t0 = time.perf_counter()
            cm = CanonicalMap.from_fit(fit, model)
            t_map = time.perf_counter() - t0
            truth = phantom_truth(data, model)
            names = [b.name for b in data.tissues.bones]
            sizes = [len(b.vertices) for b in data.tissues.bones]
            res = one(data, cm, truth, pose is None, names, sizes)
            res.update(subject=index, pose=pose or "lying", sex=data.subject.sex, bmi=round(data.subject.bmi, 1),
                       table_depth_mm=data.mri_table["depth_mm"], movements_deg=(data.pose or {}).get("movements_deg"),
                       fit_pose_mean_mm=fit.metrics["pose_fit_mean_mm"], fit_pose_max_mm=fit.metrics["pose_fit_max_mm"],
                       compression_max_mm=cm.info.get("compression_max_mm"), seconds_phantom=t_ph,
                       seconds_pose_fit=t_fit, seconds_map=t_map)
            if speed is None:
                g = grid_inside(cm, args.speed_grid_mm)
                t0 = time.perf_counter()
                c = cm.to_canonical(g)
                t_c = time.perf_counter() - t0
                t0 = time.perf_counter()
                cm.to_scan(c)
                t_s = time.perf_counter() - t0
                speed = {"grid_mm": args.speed_grid_mm, "points": int(len(g)),
                         "to_canonical_s": t_c, "to_scan_s": t_s,
                         "to_canonical_us_per_point": 1e6 * t_c / len(g), "to_scan_us_per_point": 1e6 * t_s / len(g),
                         "map_build_s": t_map}
                print(f"speed: {speed}", file=sys.stderr)
            if pose is None and index < args.mri_fit:
                from intus.engine.fitting.run import fit_input

                t0 = time.perf_counter()
                real = fit_input(data.mri, kind="mri", model=model, table_normal=(0.0, 1.0, 0.0),
                                 sex=data.subject.sex).fit
                t_real = time.perf_counter() - t0
                cm_real = CanonicalMap.from_fit(real, model)
                c = cm_real.to_canonical(truth.skin_scan)
                ins = cm.posed_occupancy(truth.bone_free)[:, 0] > 0.5
                res["mri_fit"] = {
                    "seconds_fit": t_real, "fit_metrics": {k: v for k, v in real.metrics.items()
                                                           if isinstance(v, (int, float))},
                    "skin_to_canonical": stats(np.linalg.norm(c - truth.skin_canonical, axis=1)),
                    "canonical_shape_error": stats(np.linalg.norm(cm_real.canonical_vertices - truth.skin_canonical,
                                                                  axis=1)),
                    "bones_to_canonical": stats(np.linalg.norm(cm_real.to_canonical(truth.bone_scan[ins])
                                                               - truth.bone_canonical[ins], axis=1)),
                }
            cases.append(res)
            print(f"subject {index} {res['pose']}: skin median {res['skin_to_canonical']['median_mm']:.2f} "
                  f"p95 {res['skin_to_canonical']['p95_mm']:.2f} mm; bones median "
                  f"{res.get('bones_to_canonical', {}).get('median_mm', float('nan')):.2f} p95 "
                  f"{res.get('bones_to_canonical', {}).get('p95_mm', float('nan')):.2f} mm; round trip max "
                  f"{res['round_trip']['max_mm']:.3f} mm", file=sys.stderr)

    def pooled(key: str, pose: str, field: str) -> float:
        vals = [c[key][field] for c in cases if c["pose"] == pose and key in c]
        return float(np.mean(vals)) if vals else float("nan")

    summary = {pose: {f"{key}_{field}": pooled(key, pose, field)
                      for key in ("skin_to_canonical", "bones_to_canonical", "bones_identity", "round_trip")
                      for field in ("median_mm", "p95_mm", "max_mm")}
               for pose in ("lying", "random")}
    for pose in ("lying", "random"):
        for r in (*REGIONS, "hands"):
            vals = [c["bones_to_canonical_by_region"][r].get("median_mm", np.nan) for c in cases if c["pose"] == pose]
            summary[pose][f"bones_{r}_median_mm"] = float(np.mean(vals))
            sk = [c["skeleton_vs_skin_by_region"][r].get("median_mm", np.nan) for c in cases if c["pose"] == pose]
            summary[pose][f"skeleton_vs_skin_{r}_median_mm"] = float(np.mean(sk))
    summary["lying"]["bones_decompress_p95_mm"] = pooled("bones_decompress", "lying", "p95_mm")
    summary["lying"]["bones_true_compression_p95_mm"] = pooled("bones_true_compression", "lying", "p95_mm")
    write_result("hit_mapping", {"summary_mean_over_subjects": summary, "speed": speed, "cases": cases},
                 settings=vars(args))


if __name__ == "__main__":
    main()
