"""Run time of the automatic segmentations on the demo study (prints seconds and Dice).

    .venv/bin/python benchmarks/segmentation.py [--seed 0] [--repeat 3] [--study FOLDER]

Writes the demo study into a temporary folder (or uses ``--study``), then times the DXA
masks (OSSO) and the MRI tissue pipeline (with and without N4), printing the best of
``--repeat`` runs and, where the study has ground truth (``truth/tissues.nii.gz``,
``truth/dxa_masks.nii.gz``), the Dice per label.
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
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.study
        if folder is None:
            from intus.engine.demo import make_demo_study

            folder = Path(tmp) / "demo"
            t = time.perf_counter()
            make_demo_study(folder, seed=args.seed)
            print(f"demo study written in {time.perf_counter() - t:.2f} s")
        study = Study.load(folder)
        if study.dxa is not None:
            soft = study.dxa.soft
            sec, lm = _best(lambda: dxa_masks(study.dxa), args.repeat)
            print(f"DXA masks (OSSO) {soft.shape[1]}x{soft.shape[2]} px: {sec:.3f} s")
            truth = folder / "truth" / "dxa_masks.nii.gz"
            if truth.exists():
                t = read_labels(truth).array
                body, tbody = lm.array > 0, t > 0
                print(f"  body IoU {(body & tbody).sum() / (body | tbody).sum():.3f}, "
                      f"bone Dice {_dice(lm.array == 2, t == 2):.3f}")
        vols = [im for im in study.images if not im.is_2d]
        if vols:
            img = vols[0]
            mvox = img.array.size / 1e6
            truth = folder / "truth" / "tissues.nii.gz"
            t = read_labels(truth).array if truth.exists() else None
            for label, params in (("with N4", MriSegParams()), ("without N4", MriSegParams(bias_correction=False))):
                sec, lm = _best(lambda: segment_mri(img, params), args.repeat)
                print(f"MRI tissues {label} {img.shape} ({mvox:.1f} Mvoxel): {sec:.2f} s")
                if t is not None:
                    print("  Dice: " + ", ".join(f"{name} {_dice(lm.array == v, t == v):.3f}" for v, name in
                                               ((1, "BT"), (2, "LT"), (3, "SAT"), (4, "IMVAT"))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
