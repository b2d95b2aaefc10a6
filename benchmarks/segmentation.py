"""Run time of the automatic segmentations on the demo study (prints seconds and Dice).

    .venv/bin/python benchmarks/segmentation.py [--seed 0] [--repeat 3] [--analytic | --study FOLDER]

Writes the demo study into a temporary folder (by default the phantom subject that
``intus demo`` writes; ``--analytic``: the small analytic phantom of ``intus demo --analytic``)
or uses ``--study``, then times the DXA masks (OSSO) and the MRI tissue pipeline (with and
without N4), printing the best of ``--repeat`` runs and, where the study has ground truth
(``truth/tissues.nii.gz``, ``truth/dxa_masks.nii.gz``), the Dice per label (by label name).
Figures: ``benchmarks/results/segmentation.json`` (``segmentation_analytic.json``,
``segmentation_<study>.json``).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from intus.engine.io.nifti import read_labels  # noqa: E402
from intus.engine.segmentation import MriSegParams, dxa_masks, segment_mri  # noqa: E402
from intus.engine.study import Study  # noqa: E402

from _results import write_result  # noqa: E402


def _dice(a: np.ndarray, b: np.ndarray) -> float:
    s = a.sum() + b.sum()
    return float(2 * (a & b).sum() / s) if s else float("nan")


def _best(fn, repeat: int):
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--study", type=Path, default=None, help="an existing study folder (default: a new demo)")
    ap.add_argument("--analytic", action="store_true", help="the analytic demo instead of the phantom subject")
    args = ap.parse_args(argv)
    numbers: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.study
        if folder is None:
            from intus.engine.demo import make_demo_study
            from intus.engine.phantom.generate import make_phantom_study

            folder = Path(tmp) / "demo"
            t = time.perf_counter()
            (make_demo_study if args.analytic else make_phantom_study)(folder, seed=args.seed)
            print(f"{'analytic' if args.analytic else 'phantom'} demo study written in {time.perf_counter() - t:.2f} s")
        numbers["study"] = str(args.study) if args.study else ("analytic demo" if args.analytic else "phantom demo")
        study = Study.load(folder)
        if study.dxa is not None:
            soft = study.dxa.soft
            sec, lm = _best(lambda: dxa_masks(study.dxa), args.repeat)
            print(f"DXA masks (OSSO) {soft.shape[1]}x{soft.shape[2]} px: {sec:.3f} s")
            numbers["dxa"] = {"shape": list(soft.shape[1:]), "seconds": sec}
            truth = folder / "truth" / "dxa_masks.nii.gz"
            if truth.exists():
                t = read_labels(truth).array
                body, tbody = lm.array > 0, t > 0
                iou, bone = float((body & tbody).sum() / (body | tbody).sum()), _dice(lm.array == 2, t == 2)
                print(f"  body IoU {iou:.3f}, bone Dice {bone:.3f}")
                numbers["dxa"].update(body_iou=iou, bone_dice=bone)
        vols = [im for im in study.images if not im.is_2d]
        if vols:
            img = vols[0]
            mvox = img.array.size / 1e6
            truth = folder / "truth" / "tissues.nii.gz"
            tl = read_labels(truth) if truth.exists() else None
            numbers["mri"] = {"shape_kji": list(img.shape), "spacing_mm": img.geometry.spacing.tolist()}
            for label, params in (("with N4", MriSegParams()), ("without N4", MriSegParams(bias_correction=False))):
                sec, lm = _best(lambda: segment_mri(img, params), args.repeat)
                print(f"MRI tissues {label} {img.shape} ({mvox:.1f} Mvoxel): {sec:.2f} s")
                row: dict = {"seconds": sec}
                if tl is not None and tl.shape == lm.shape:
                    tv = {e.name: e.value for e in tl.table}
                    row["dice"] = {e.name: _dice(lm.array == e.value, tl.array == tv[e.name])
                                   for e in lm.table if e.name in tv}
                    print("  Dice: " + ", ".join(f"{k} {v:.3f}" for k, v in row["dice"].items()))
                numbers["mri"]["with_n4" if params.bias_correction else "without_n4"] = row
    name = ("segmentation_" + args.study.name) if args.study else ("segmentation_analytic" if args.analytic
                                                                    else "segmentation")
    write_result(name, numbers, settings=vars(args))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
