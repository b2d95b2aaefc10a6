"""Per-tissue Dice of the classical MRI segmentation (``mri-classic``) on anatomical phantoms.

    .venv/bin/python benchmarks/segmentation_phantoms.py [--seed 0] [--count 10] [--cache DIR]
        [--reference OLD_MRI_PY]

Simulates phantoms ``0 .. count-1`` of ``--seed`` (:func:`engine.phantom.generate.simulate_phantom`,
default settings: 2 x 2 x 10 mm MRI) -- or reads them back from ``--cache`` where an earlier run
left them --, segments each MRI with :func:`engine.segmentation.mri.segment_mri` (default
parameters) and scores it against the phantom truth:

* Dice of LT, SAT and IMVAT against the truth labels (``truth/tissues.nii.gz``), over all
  voxels and ``*_ignoring_other_bones`` (the voxels of truth bones that BT does not cover left
  out: the phantom's skull is a filled solid, so its "brain" is truth BT);
* ``BT`` against HIT's bones only (thesis section 5.3): the **long bones** (:data:`LONG_BONES`:
  femur, tibia, fibula, humerus, radius, ulna) and the **hip bones** (:data:`HIP_BONES`, os
  coxae), both sides; sacrum, spine, ribs, scapulae, patellae, skull, hands and feet excluded.
  A truth BT voxel belongs to a group where that group's volume fraction is the largest
  (per-bone meshes of the simulated phantom). ``BT_long_bones_only`` and ``BT_all_bones`` too;
* head fat fraction: of the body voxels above the neck joint, the fraction labelled SAT or
  IMVAT (segmentation and truth), and the fraction of the truth's lean head voxels labelled fat;
* seconds per volume (wall clock, including N4).

Figures: ``benchmarks/results/mri_segmentation_phantoms.json`` (per phantom and mean).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from intus.engine.geometry import Geometry  # noqa: E402
from intus.engine.image import Image  # noqa: E402
from intus.engine.segmentation.mri import BT_BONES, HIP_BONE_NAMES, LONG_BONE_NAMES, segment_mri  # noqa: E402

from _results import write_result  # noqa: E402

BT, LT, SAT, IMVAT = 1, 2, 3, 4
#: the phantom bones (Rajagopal mesh names) scored as BT, and the hip bones (scored apart)
LONG_BONES = LONG_BONE_NAMES
HIP_BONES = HIP_BONE_NAMES


def dice(a: np.ndarray, b: np.ndarray) -> float:
    s = int(a.sum()) + int(b.sum())
    return float(2 * int((a & b).sum()) / s) if s else float("nan")


def simulate(seed: int, index: int) -> dict[str, np.ndarray]:
    """One phantom's MRI, truth labels, long-bone truth mask and neck height (LPS mm)."""
    from intus.engine.phantom import voxelize as vx
    from intus.engine.phantom.generate import _bone_union, simulate_phantom

    data = simulate_phantom(seed, index)
    t = data.mri_tissues
    geom, shape = data.mri.geometry, data.mri.shape
    xs, zs = vx.sub_rays(geom, shape)
    groups = [[m for m in t.bones if m.name in LONG_BONES], [m for m in t.bones if m.name in HIP_BONES],
              [m for m in t.bones if m.name not in LONG_BONES | HIP_BONES]]
    f = np.stack([vx.fractions(_bone_union(g, xs, zs), geom, shape) for g in groups])
    truth = data.labels.array
    group = np.where(truth == BT, 1 + np.argmax(f, axis=0), 0).astype(np.uint8)
    long_m = groups[0]
    return {"mri": data.mri.array, "origin": geom.origin, "spacing": geom.spacing, "direction": geom.direction,
            "truth": truth, "bone_group": group,
            "neck_z": np.float64(t.joints["neck"][2]), "sex": np.array(data.subject.sex),
            "bmi": np.float64(data.subject.bmi), "bones_found": np.array(sorted(m.name for m in long_m))}


def load(seed: int, index: int, cache: Path | None) -> dict[str, np.ndarray]:
    path = None if cache is None else cache / f"phantom_{seed}_{index:03d}.npz"
    if path is not None and path.exists():
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    t = time.perf_counter()
    d = simulate(seed, index)
    print(f"phantom {seed}/{index} simulated in {time.perf_counter() - t:.1f} s", flush=True)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **d)
    return d


def score(d: dict[str, np.ndarray], labels: np.ndarray) -> dict[str, float]:
    """Dice per tissue, BT on the long bones, and the head fat fractions."""
    t = d["truth"]
    geom = Geometry(origin=d["origin"], spacing=d["spacing"], direction=d["direction"])
    z_mm = geom.index_to_world(np.c_[np.zeros(t.shape[0]), np.zeros(t.shape[0]), np.arange(t.shape[0])])[:, 2]
    head = np.zeros(t.shape, bool)
    head[z_mm > float(d["neck_z"])] = True
    head &= t > 0
    fat = (labels == SAT) | (labels == IMVAT)
    long_ = d["bone_group"] == 1
    hips = long_ | (d["bone_group"] == 2)
    other = d["bone_group"] >= 2  # truth bones BT does not cover (their voxels left out)
    out = {"BT": dice(labels == BT, hips), "BT_long_bones_only": dice(labels == BT, long_),
           "BT_all_bones": dice(labels == BT, t == BT),
           "LT": dice(labels == LT, t == LT), "SAT": dice(labels == SAT, t == SAT),
           "IMVAT": dice(labels == IMVAT, t == IMVAT), "body": dice(labels > 0, t > 0),
           "BT_precision": float((hips[labels == BT]).mean()) if (labels == BT).any() else float("nan"),
           "BT_recall": float((labels[hips] == BT).mean()) if hips.any() else float("nan"),
           **{f"{n}_ignoring_other_bones": dice((labels == v) & ~other, (t == v) & ~other)
              for n, v in (("LT", LT), ("SAT", SAT), ("IMVAT", IMVAT))},
           "head_fat_fraction": float(fat[head].mean()),
           "head_fat_fraction_truth": float(((t == SAT) | (t == IMVAT))[head].mean()),
           "head_lean_labelled_fat": float(fat[head & (t == LT)].mean())}
    return out


def reference_segmenter(path: Path):
    """``segment_mri`` of another version of ``engine/segmentation/mri.py`` (e.g. the previous
    commit's, ``git show HEAD~1:engine/segmentation/mri.py > old_mri.py``), for a before/after."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("intus.engine.segmentation._reference_mri", path)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "intus.engine.segmentation"
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod.segment_mri


def _summary(rows: list[dict]) -> dict[str, dict[str, float]]:
    keys = [k for k, v in rows[0].items() if isinstance(v, float) and k != "bmi"]
    return {stat: {k: float(fn([r[k] for r in rows])) for k in keys}
            for stat, fn in (("mean", np.nanmean), ("min", np.nanmin), ("max", np.nanmax))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--count", type=int, default=10)
    ap.add_argument("--cache", type=Path, default=None, help="folder keeping the simulated phantoms")
    ap.add_argument("--name", default="mri_segmentation_phantoms")
    ap.add_argument("--reference", type=Path, default=None,
                    help="another mri.py to score on the same phantoms (before/after)")
    args = ap.parse_args(argv)
    methods = {"current": segment_mri}
    if args.reference is not None:
        methods["reference"] = reference_segmenter(args.reference)
    rows: dict[str, list[dict]] = {k: [] for k in methods}
    for i in range(args.count):
        d = load(args.seed, i, args.cache)
        geom = Geometry(origin=d["origin"], spacing=d["spacing"], direction=d["direction"])
        img = Image(d["mri"], geom, name=f"phantom {args.seed}/{i}", modality="MR")
        for key, fn in methods.items():
            t0 = time.perf_counter()
            lm = fn(img)
            sec = time.perf_counter() - t0
            row = {"index": i, "sex": str(d["sex"]), "bmi": float(d["bmi"]), "shape_kji": list(img.shape),
                   "seconds": sec, **score(d, lm.array)}
            rows[key].append(row)
            print(f"{key} {i}: " + ", ".join(f"{k} {v:.3f}" for k, v in row.items() if isinstance(v, float)),
                  flush=True)
    summary = _summary(rows["current"])
    mean, lo, hi = summary["mean"], summary["min"], summary["max"]
    print("mean: " + ", ".join(f"{k} {v:.3f}" for k, v in mean.items()))
    numbers = {"method": "mri-classic (default parameters)", "bt_scored_against": BT_BONES,
               "long_bones": sorted(LONG_BONES), "hip_bones": sorted(HIP_BONES),
               "phantoms": f"engine.phantom.generate.simulate_phantom(seed {args.seed}, index 0..{args.count - 1}), "
                           "default settings (MRI 2 x 2 x 10 mm)",
               "head": "body voxels above the neck joint (Anny landmark)",
               "mean": mean, "min": lo, "max": hi, "per_phantom": rows["current"]}
    if "reference" in rows:
        numbers["reference"] = {"file": str(args.reference), **_summary(rows["reference"]),
                                "per_phantom": rows["reference"]}
        print("reference mean: " + ", ".join(f"{k} {v:.3f}" for k, v in numbers["reference"]["mean"].items()))
    write_result(args.name, numbers, settings={k: str(v) for k, v in vars(args).items()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
