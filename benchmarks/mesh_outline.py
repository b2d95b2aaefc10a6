"""Mesh-outline timings: cutting a 100k-triangle mesh at every slice, and its projected outline.

Prints, best of ``--repeat`` rounds:

* building the :class:`engine.mesh_slicing.MeshSlicer` bucket index of one axis;
* one plane cut (mean over all slices of a 2 mm grid along each axis) against the brute-force
  cut of every triangle (what a slice change costs the outlines: target a few ms);
* the projected outline on a 1 mm DXA grid (rasterise + trace; done once per mesh, off the
  GUI thread).

    .venv/bin/python benchmarks/mesh_outline.py [--repeat 3] [--subdivisions 6]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from intus.engine.dxa import coronal_geometry  # noqa: E402
from intus.engine.mesh_slicing import MeshSlicer, plane_segments, projected_outline  # noqa: E402

from _results import write_result  # noqa: E402


def body_like(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """An icosphere stretched to a body's extent (mm): 400 wide, 250 deep, 1700 tall."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return np.asarray(s.vertices) * [200.0, 125.0, 850.0] + [0.0, 0.0, 850.0], np.asarray(s.faces)


def best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--subdivisions", type=int, default=6, help="icosphere level (6: 81,920 triangles)")
    a = ap.parse_args()
    v, f = body_like(a.subdivisions)
    print(f"mesh: {len(v)} vertices, {len(f)} triangles")
    numbers: dict = {"vertices": len(v), "triangles": len(f), "axes": {}}
    for axis, name in enumerate("xyz"):
        values = np.arange(v[:, axis].min(), v[:, axis].max(), 2.0)
        t_index = best(lambda: MeshSlicer(v, f)._bucket_index(axis), a.repeat)
        slicer = MeshSlicer(v, f)
        slicer._bucket_index(axis)
        t_cut = best(lambda: [slicer.cut(axis, x) for x in values], a.repeat) / len(values)
        some = values[:: max(1, len(values) // 10)]
        t_brute = best(lambda: [plane_segments(v, f, axis, x) for x in some], 1) / len(some)
        print(f"axis {name}: index {t_index * 1e3:.1f} ms; cut {t_cut * 1e3:.3f} ms per slice "
              f"({len(values)} slices); brute force {t_brute * 1e3:.2f} ms per slice")
        numbers["axes"][name] = {"index_ms": t_index * 1e3, "cut_ms_per_slice": t_cut * 1e3,
                                 "brute_force_ms_per_slice": t_brute * 1e3, "slices": len(values)}
    g = coronal_geometry((1.0, 1.0), origin=(-300.0, 0.0, 1750.0))
    t_proj = best(lambda: projected_outline(v, f, g, (1800, 600)), a.repeat)
    print(f"projected outline on a 1800 x 600 DXA grid (1 mm): {t_proj * 1e3:.0f} ms")
    numbers["projected_outline_ms_1800x600_1mm"] = t_proj * 1e3
    write_result("mesh_outline", numbers, settings=vars(a))


if __name__ == "__main__":
    main()
