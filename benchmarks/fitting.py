"""End-to-end fit timings on the demo phantom and a mesh registration (``engine.fitting.run``).

Prints, best of ``--repeat`` rounds, each the whole :func:`engine.fitting.run.fit_input` call
(masks / skin points included):

* DXA fit on the demo scan (620 x 200 px at 3 mm; OSSO skin mask computed): seconds (target
  10 s or less on 2 cores) and IoU;
* MRI fit on the demo volume (310 x 112 x 200 voxels at 3 x 3 x 6 mm; threshold body mask,
  8,000 skin points by default, all four steps): seconds (target 30 s or less), mean /
  95th-percentile point-to-surface distance, volume difference;
* mesh registration (shape + pose, then free-form) of the body model to a posed Anny body
  re-meshed by quadric decimation (another topology): seconds, distances both ways, mean
  vertex error against the truth.

    .venv/bin/python benchmarks/fitting.py [--repeat 2] [--mri-points 8000]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from intus.engine.body.anny_model import anny_model  # noqa: E402
from intus.engine.demo import simulate  # noqa: E402
from intus.engine.fitting.run import fit_input  # noqa: E402
from intus.engine.mesh import Mesh  # noqa: E402

from _results import scalars, write_result  # noqa: E402


def best(fn, repeat: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(max(1, repeat)):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def decimated(v: np.ndarray, f: np.ndarray, reduction: float = 0.6) -> tuple[np.ndarray, np.ndarray]:
    from vtkmodules.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray, vtk_to_numpy
    from vtkmodules.vtkCommonCore import vtkPoints
    from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData
    from vtkmodules.vtkFiltersCore import vtkQuadricDecimation

    pts = vtkPoints()
    pts.SetData(numpy_to_vtk(np.ascontiguousarray(v, float), deep=True))
    cells = vtkCellArray()
    cells.SetData(numpy_to_vtkIdTypeArray(np.arange(0, 3 * len(f) + 1, 3, dtype=np.int64), deep=True),
                  numpy_to_vtkIdTypeArray(np.ascontiguousarray(np.asarray(f, np.int64).ravel()), deep=True))
    poly = vtkPolyData()
    poly.SetPoints(pts)
    poly.SetPolys(cells)
    d = vtkQuadricDecimation()
    d.SetInputData(poly)
    d.SetTargetReduction(reduction)
    d.VolumePreservationOn()
    d.Update()
    out = d.GetOutput()
    return (vtk_to_numpy(out.GetPoints().GetData()).astype(float),
            vtk_to_numpy(out.GetPolys().GetConnectivityArray()).astype(np.int64).reshape(-1, 3))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--mri-points", type=int, default=8000)
    args = ap.parse_args()

    t = time.perf_counter()
    model = anny_model()
    print(f"Anny construction (cached): {time.perf_counter() - t:.2f} s")
    t = time.perf_counter()
    demo = simulate(0)
    print(f"demo phantom simulated in memory: {time.perf_counter() - t:.2f} s")

    sec, res = best(lambda: fit_input(demo.dxa, model=model), args.repeat)
    m = res.metrics  # type: ignore[attr-defined]
    numbers: dict = {"dxa_fit": {"seconds_best": sec, "target_s": 10, **scalars(m)}}
    print(f"DXA fit, demo ({demo.dxa.soft.shape[1]}x{demo.dxa.soft.shape[2]} px at 3 mm, mask included): "
          f"{sec:.2f} s (target <= 10 s)  IoU {m['iou']:.4f}  outline {m['boundary_mm']:.2f} mm"
          f"{'  FLAGGED' if m['flagged'] else ''}")

    sec, res = best(lambda: fit_input(demo.mri, model=model, max_points=args.mri_points), args.repeat)
    m = res.metrics  # type: ignore[attr-defined]
    numbers["mri_fit"] = {"seconds_best": sec, "target_s": 30, **scalars(m)}
    print(f"MRI fit, demo (3x3x6 mm, {m['points']} skin points, mask included): {sec:.2f} s (target <= 30 s)  "
          f"mean {m['mean_mm']:.2f} mm  p95 {m['p95_mm']:.2f} mm  volume diff {m['volume_diff_pct']:+.2f} %"
          f"{'  FLAGGED' if m['flagged'] else ''}")

    truth = dict(gender=0.2, age=0.8, muscle=0.6, weight=0.65, height=0.6, proportions=0.45)
    s = model.shape_from_dict(truth)
    pose = model.zero_pose()
    lm = model.landmarks
    for name, rv in {"shoulder.L": (0.0, 0.35, 0.0), "shoulder.R": (0.0, -0.2, 0.0), "elbow.L": (0.5, 0.0, 0.0),
                     "hip.R": (0.0, 0.15, 0.0), "knee.R": (0.3, 0.0, 0.0), "pelvis": (0.0, 0.0, 0.3)}.items():
        pose[0, lm[name]] = torch.tensor(rv)
    with torch.no_grad():
        v = model(s, pose, translation_mm=torch.tensor([[20.0, -40.0, 950.0]])).vertices[0].double().numpy()
    tv, tf = decimated(v, model.faces)
    target = Mesh(tv, tf, name="decimated Anny")
    sec, res = best(lambda: fit_input(target, model=model), args.repeat)
    m = res.metrics  # type: ignore[attr-defined]
    vmm = float(np.linalg.norm(res.fit.vertices - v, axis=1).mean())  # type: ignore[attr-defined]
    print(f"mesh registration ({len(tv)} vertices, {len(tf)} triangles -> {model.num_vertices} model vertices, "
          f"free-form included): {sec:.2f} s  scan->fit {m['mean_mm']:.2f} / p95 {m['p95_mm']:.2f} mm  "
          f"fit->scan {m['fit_to_scan_mean_mm']:.2f} / {m['fit_to_scan_p95_mm']:.2f} mm  registered "
          f"{m['registered_mean_mm']:.2f} mm  volume diff {m['volume_diff_pct']:+.2f} %  "
          f"mean vertex error {vmm:.2f} mm")
    numbers["mesh_registration"] = {"seconds_best": sec, "target_vertices": len(tv), "mean_vertex_error_mm": vmm,
                                    **scalars(m)}
    write_result("fitting", numbers, settings=vars(args))


if __name__ == "__main__":
    main()
