"""Brush strokes on a 512x512x300 label map: ms per stroke segment and undo bytes per stroke.

Targets (DESIGN.md): a stroke segment in 16 ms or less; undo memory per stroke at most
twice the stroke's bounding box (uint8 voxels). Also prints the cost of finishing a
stroke, undo / redo, and the autosave after a stroke.

    .venv/bin/python benchmarks/brush_stroke.py [--repeat 3]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from intus.engine.editing import Autosaver, SegmentEditor  # noqa: E402
from intus.engine.geometry import Geometry  # noqa: E402
from intus.engine.labels import LabelMap, LabelTable  # noqa: E402

from _results import write_result  # noqa: E402

SHAPE = (300, 512, 512)  # k, j, i
SPACING = (0.9, 0.9, 2.0)  # mm along i, j, k


def _volume() -> tuple[LabelMap, np.ndarray]:
    """A body-like label map (an ellipsoid of LT with a SAT shell) and an int16 image."""
    nk, nj, ni = SHAPE
    labels = np.zeros(SHAPE, np.uint8)
    image = np.zeros(SHAPE, np.int16)
    jj, ii = np.ogrid[:nj, :ni]
    rng = np.random.default_rng(0)
    noise = rng.integers(-40, 40, (nj, ni), dtype=np.int16)
    for k in range(nk):
        s = 1.0 - ((k - nk / 2) / (nk * 0.55)) ** 2
        rr = ((ii - ni / 2) / (200 * s)) ** 2 + ((jj - nj / 2) / (140 * s)) ** 2
        labels[k][rr <= 1.0] = 3
        labels[k][rr <= 0.8] = 2
        image[k] = np.where(rr <= 1.0, np.where(rr <= 0.8, 400, 900), 0) + noise
    return LabelMap(labels, Geometry(spacing=SPACING), LabelTable.named("tissues")), image


def _stroke_points(n: int, k: float, rng: np.random.Generator) -> np.ndarray:
    """A curved mouse path in slice ``k``, 4..12 voxels between events (a fast stroke)."""
    steps = rng.uniform(4, 12, n)
    ang = np.cumsum(rng.normal(0, 0.25, n)) + 0.3
    x = 120 + np.cumsum(steps * np.cos(ang))
    y = 140 + np.cumsum(steps * np.sin(ang))
    return np.stack([np.clip(x, 0, 511), np.clip(y, 0, 511), np.full(n, k)], axis=1)


def _run(ed: SegmentEditor, pts: np.ndarray, *, sphere: bool, radius: float, value: int,
         erase: bool = False, threshold=None) -> dict:
    ed.sphere, ed.radius_mm, ed.active_value, ed.intensity_range = sphere, radius, value, threshold
    seg_ms = []
    ed.begin_stroke(pts[0], erase=erase)
    for p in pts[1:]:
        t = time.perf_counter()
        ed.stroke_to(p)
        seg_ms.append((time.perf_counter() - t) * 1000)
    t = time.perf_counter()
    step = ed.end_stroke()
    end_ms = (time.perf_counter() - t) * 1000
    t = time.perf_counter()
    ed.undo()
    undo_ms = (time.perf_counter() - t) * 1000
    t = time.perf_counter()
    ed.redo()
    redo_ms = (time.perf_counter() - t) * 1000
    return {"seg_ms": np.array(seg_ms), "end_ms": end_ms, "undo_ms": undo_ms, "redo_ms": redo_ms,
            "undo_bytes": step.nbytes if step else 0, "box_bytes": step.box_bytes if step else 0,
            "deltas": len(step.deltas) if step else 0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="strokes per brush kind")
    ap.add_argument("--segments", type=int, default=120, help="mouse events per stroke")
    args = ap.parse_args()
    t = time.perf_counter()
    lm, image = _volume()
    print(f"label map {SHAPE[::-1]} (i, j, k) uint8, spacing {SPACING} mm, "
          f"built in {time.perf_counter() - t:.1f} s")
    rec = Path(tempfile.mkdtemp(prefix="intus-bench-"))
    saver = Autosaver(lm, rec)
    ed = SegmentEditor(lm, image=image, autosaver=saver)
    t = time.perf_counter()
    saver.save()
    print(f"first autosave (whole map): {(time.perf_counter() - t) * 1000:.0f} ms, "
          f"{saver.path.stat().st_size / 1e6:.2f} MB")
    rng = np.random.default_rng(1)
    kinds = [
        ("disk r=5 mm", dict(sphere=False, radius=5.0, value=4)),
        ("disk r=15 mm", dict(sphere=False, radius=15.0, value=1)),
        ("disk r=15 mm, threshold 300..500", dict(sphere=False, radius=15.0, value=4, threshold=(300, 500))),
        ("eraser disk r=10 mm", dict(sphere=False, radius=10.0, value=0, erase=True)),
        ("sphere r=5 mm", dict(sphere=True, radius=5.0, value=5)),
        ("sphere r=10 mm", dict(sphere=True, radius=10.0, value=5)),
    ]
    print(f"\n{'brush':34s} {'median':>7s} {'p95':>7s} {'max':>7s}  ms/segment | "
          f"{'undo B':>9s} {'bbox B':>10s} {'ratio':>6s} | end/undo/redo ms | autosave ms")
    worst_ratio = 0.0
    worst_p95 = 0.0
    per_brush: dict[str, dict[str, float]] = {}
    for name, kw in kinds:
        for r in range(args.repeat):
            pts = _stroke_points(args.segments, float(rng.integers(40, 260)), rng)
            res = _run(ed, pts, **kw)
            t = time.perf_counter()
            saver.save_if_dirty()
            save_ms = (time.perf_counter() - t) * 1000
            s = res["seg_ms"]
            ratio = res["undo_bytes"] / max(res["box_bytes"], 1)
            worst_ratio = max(worst_ratio, ratio)
            worst_p95 = max(worst_p95, float(np.percentile(s, 95)))
            row = per_brush.setdefault(name, {"p95_ms_max": 0.0, "median_ms_max": 0.0, "undo_over_box_max": 0.0})
            row["p95_ms_max"] = max(row["p95_ms_max"], float(np.percentile(s, 95)))
            row["median_ms_max"] = max(row["median_ms_max"], float(np.median(s)))
            row["undo_over_box_max"] = max(row["undo_over_box_max"], ratio)
            print(f"{name if r == 0 else '':34s} {np.median(s):7.2f} {np.percentile(s, 95):7.2f} "
                  f"{s.max():7.2f}             | {res['undo_bytes']:9d} {res['box_bytes']:10d} {ratio:6.3f} | "
                  f"{res['end_ms']:5.1f}/{res['undo_ms']:5.1f}/{res['redo_ms']:5.1f}   | {save_ms:7.1f}")
    print(f"\nworst p95 per segment: {worst_p95:.2f} ms (target <= 16); "
          f"worst undo bytes / bbox bytes: {worst_ratio:.3f} (target <= 2)")
    saver.discard()
    write_result("brush_stroke", {"shape_kji": SHAPE, "spacing_mm_ijk": SPACING, "per_brush": per_brush,
                                  "worst_p95_ms_per_segment": worst_p95, "target_ms": 16,
                                  "worst_undo_over_box": worst_ratio, "target_undo_over_box": 2},
                 settings=vars(args))


if __name__ == "__main__":
    main()
