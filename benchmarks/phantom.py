"""Seconds per anatomical phantom at the default resolution (target: 60 s or less on 2 cores).

    .venv/bin/python benchmarks/phantom.py [--seed 0] [--count 2] [--keep DIR]

Generates ``--count`` phantom studies (MRI 2 x 2 x 10 mm, DXA 1 mm, skeleton-in-body bones) into a
temporary folder (or ``--keep DIR``), printing the time of each stage (subject fit, tissues,
bones, the two table contacts, MRI and DXA rendering, writing), seconds per subject, and
each subject's body-fat percentage beside the Deurenberg (1991) prediction. The first subject
includes one-off loading (Anny model, Rajagopal bones); the mean excludes it when
``--count`` > 1.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from intus.engine.phantom.generate import deurenberg, simulate_phantom, write_phantom  # noqa: E402

from _results import write_result  # noqa: E402

#: progress messages that end a stage -> the stage's name
STAGES = {"phenotype fitted": "fit", "tissues ready": "tissues", "bones placed": "bones",
          "on the table": "table", "MRI rendered": "MRI", "DXA rendered": "DXA"}


def bone_fraction_inside_skin(tissues, spacing_mm=(2.0, 2.0, 4.0)) -> float:
    """Volume fraction of the (free, unflattened) bones inside the skin, on a ``spacing_mm`` grid:
    the measure of tests/engine/phantom/test_generate.py::test_true_skeleton_is_saved_and_inside_the_body."""
    import numpy as np

    from intus.engine.phantom.bones import merge_meshes
    from intus.engine.phantom.generate import _bone_union
    from intus.engine.phantom.voxelize import fractions, grid_for_bounds, intervals, sub_rays

    body, bones = tissues.skin, merge_meshes(tissues.bones, "Bones")
    g, shape = grid_for_bounds(body.vertices.min(0), body.vertices.max(0), spacing_mm)
    xs, zs = sub_rays(g, shape, (1, 1))
    fb = fractions(_bone_union([bones], xs, zs), g, shape, (1, 1))
    fs = fractions(intervals(body.vertices, body.faces, xs, zs), g, shape, (1, 1))
    return float(np.minimum(fb, fs).sum() / fb.sum())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--count", type=int, default=2)
    ap.add_argument("--keep", type=Path, default=None, help="write the studies here and keep them")
    args = ap.parse_args(argv)
    print(f"CPU cores visible: {os.cpu_count()}")
    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep or Path(tmp)
        totals, subjects = [], []
        for i in range(args.count):
            marks: list[tuple[float, str]] = []
            t0 = time.perf_counter()

            def progress(f: float, m: str) -> None:
                marks.append((time.perf_counter() - t0, m))

            data = simulate_phantom(args.seed, i, progress=progress)
            t_sim = time.perf_counter() - t0
            write_phantom(data, root / f"phantom_{args.seed}_{i:03d}")
            total = time.perf_counter() - t0
            totals.append(total)
            last, parts = 0.0, []
            for t, m in marks:
                if m in STAGES:
                    parts.append(f"{STAGES[m]} {t - last:.1f}")
                    last = t
            s = data.subject
            print(f"subject {i} ({s.sex}, {s.age_years:.0f} y, BMI {s.bmi:.1f}): {total:.1f} s "
                  f"(simulate {t_sim:.1f}: {', '.join(parts)}; write {total - t_sim:.1f}); "
                  f"MRI {data.mri.shape}, DXA {data.dxa.soft.shape[1:]}; "
                  f"BF {data.composition['body_fat_percent']:.1f} % vs Deurenberg "
                  f"{deurenberg(s.bmi, s.age_years, s.sex):.1f} %; table volume change "
                  f"{data.mri_table['volume_change_percent']:+.3f} % (prone), "
                  f"{data.dxa_table['volume_change_percent']:+.3f} % (supine)")
            inside = bone_fraction_inside_skin(data.tissues)
            print(f"  bones inside the skin: {100 * inside:.1f} % of their volume (2 x 2 x 4 mm grid)")
            subjects.append({"index": i, "sex": s.sex, "age_years": s.age_years, "bmi": s.bmi, "seconds": total,
                             "simulate_s": t_sim, "body_fat_percent": data.composition["body_fat_percent"],
                             "deurenberg_percent": deurenberg(s.bmi, s.age_years, s.sex),
                             "bone_fraction_inside_skin": inside})
        steady = totals[1:] or totals
        summary = {"seconds_per_subject": round(sum(steady) / len(steady), 2),
                   "first_subject_s": round(totals[0], 2), "target_s": 60}
        print(json.dumps(summary))
        write_result("phantom", {**summary, "subjects": subjects}, settings=vars(args))
        if args.keep:
            print(f"studies kept in {root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
