"""Body-model timings: Anny forward pass (batch 1 and 16) and the DXA silhouette fit.

Prints, best of ``--repeat`` rounds:

* Anny construction from the cache (the first build, about a minute, is not timed here);
* forward pass (shape + pose -> LPS mm vertices and joints), no gradient and with a
  backward pass, for batch 1 and 16, on 1 and 2 torch threads;
* a DXA fit (``engine.fitting.dxa.fit_dxa``) to a 1.5 mm silhouette rendered from the model
  with a known phenotype and lying pose, its A-P extent centred on the image plane (the DXA
  depth convention): seconds (target 10 s or less on 2 cores), IoU and mean vertex error;
* an MRI skin fit (``engine.fitting.points.fit_points``, all four steps) to 8,000 points
  sampled on such a body: seconds (target 30 s or less), mean / 95th-percentile distance.

    .venv/bin/python benchmarks/body_model.py [--repeat 3]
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
from intus.engine.body.model import cpu_fit_mode  # noqa: E402
from intus.engine.dxa import coronal_geometry  # noqa: E402
from intus.engine.fitting.dxa import fit_dxa, lying_pose  # noqa: E402
from intus.engine.fitting.points import fit_points, surface_samples  # noqa: E402
from intus.engine.fitting.silhouette import silhouette  # noqa: E402

from _results import scalars, write_result  # noqa: E402


def best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    t = time.perf_counter()
    model = anny_model()
    print(f"Anny construction (cached): {time.perf_counter() - t:.2f} s "
          f"({model.num_vertices} vertices, {model.num_joints} joints)")

    numbers: dict = {"forward": []}
    for threads in (1, 2):
        with cpu_fit_mode(threads=threads):
            for batch in (1, 16):
                rng = np.random.default_rng(0)
                shape = torch.as_tensor(rng.uniform(0.2, 0.8, (batch, model.num_shape)), dtype=torch.float32)
                pose = torch.as_tensor(rng.normal(0, 0.1, (batch, model.num_joints, 3)), dtype=torch.float32)

                def fwd() -> None:
                    with torch.no_grad():
                        model(shape, pose)

                def fwd_bwd() -> None:
                    s = shape.clone().requires_grad_(True)
                    p = pose.clone().requires_grad_(True)
                    model(s, p).vertices.square().mean().backward()

                fwd()
                a, b = best(fwd, 5 * args.repeat), best(fwd_bwd, 5 * args.repeat)
                print(f"forward  batch {batch:2d}, {threads} thread(s): {a * 1e3:7.1f} ms   "
                      f"forward+backward: {b * 1e3:7.1f} ms   ({a * 1e3 / batch:.1f} ms per body)")
                numbers["forward"].append({"threads": threads, "batch": batch, "forward_ms": a * 1e3,
                                           "forward_backward_ms": b * 1e3})

    truth = dict(gender=0.0, age=0.8, muscle=0.6, weight=0.7, height=0.45, proportions=0.4)
    s = model.shape_from_dict(truth)
    pose = lying_pose(model, s, 10.0, 15.0, 5.0)
    pose[0, model.landmarks["shoulder.L"]] += torch.tensor([0.0, -0.05, 0.0])
    with torch.no_grad():
        out = model(s, pose, translation_mm=torch.tensor([[3.0, 0.0, -1050.0]]))
    verts = out.vertices[0].double().numpy()
    # the DXA depth convention (engine.fitting.dxa, engine.dxa): the body's A-P extent is
    # centred on the image plane (y = 0 here), as the fit places its body (the mean vertex
    # error is measured in that convention, as tests/engine/fitting/test_dxa.py does)
    verts[:, 1] -= 0.5 * (verts[:, 1].min() + verts[:, 1].max())
    geom = coronal_geometry((1.5, 1.5), origin=(-450.0, 0.0, 0.0))
    mask = silhouette(verts, model.faces, geom, (1450, 600))
    fits = []

    def run_fit() -> None:
        fits.append(fit_dxa(mask, geom, model, sex="M"))

    sec = best(run_fit, args.repeat)
    fit = fits[-1]
    vmm = float(np.linalg.norm(fit.vertices - verts, axis=1).mean())
    err = max(abs(fit.shape[k] - v) for k, v in truth.items())
    print(f"DXA fit (1450x600 px at 1.5 mm, {fit.metrics['iterations']} iterations): {sec:.2f} s "
          f"(target <= 10 s)  IoU {fit.iou:.4f}  mean vertex error {vmm:.1f} mm  "
          f"max phenotype error {err:.3f}")
    numbers["dxa_fit_1450x600_1.5mm"] = {"seconds_best": sec, "target_s": 10, "iou": fit.iou,
                                         "mean_vertex_error_mm": vmm, "max_phenotype_error": err,
                                         "iterations": fit.metrics["iterations"]}

    pts, nrm = surface_samples(verts, model.faces, 8000)
    pfits = []
    sec = best(lambda: pfits.append(fit_points(pts, nrm, model, sex="M")), max(1, args.repeat - 1))
    m = pfits[-1].metrics
    vmm = float(np.linalg.norm(pfits[-1].vertices - verts, axis=1).mean())
    print(f"MRI skin fit (8000 points, 4 steps): {sec:.2f} s (target <= 30 s)  mean {m['mean_mm']:.2f} mm  "
          f"p95 {m['p95_mm']:.2f} mm  volume diff {m['volume_diff_pct']:+.2f} %  mean vertex error {vmm:.1f} mm")
    numbers["mri_skin_fit_8000_points"] = {"seconds_best": sec, "target_s": 30, "mean_vertex_error_mm": vmm,
                                           **scalars(m)}
    write_result("body_model", numbers, settings=vars(args))


if __name__ == "__main__":
    main()
