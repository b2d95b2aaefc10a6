"""Time of one skeleton correction (engine/skeleton/correct.py): the solve a handle drag runs
on each mouse move, bone meshes included (prints seconds, wall and CPU).

    .venv/bin/python benchmarks/skeleton_correction.py [--repeat 5] [--threads N]

The skel predictor's result on an Anny body given by its shape (the learned skeleton); for
each point below, a drag is simulated as ``--repeat`` warm-started solves with the point
``--move-mm`` from where the prediction had it, growing by 2 % a step (the first solve of a
corrector includes its shape Jacobian, timed apart). Reports the median and worst solve (wall
and CPU seconds of the solving thread: on a machine shared with other jobs the wall time is
longer), the distance of the point from its target and the LM iterations. The GUI solves on its
own thread while a solve takes under 0.3 s.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from _results import write_result  # noqa: E402

SHAPE = {"gender": 0.8, "height": 0.45, "weight": 0.6}
#: (point, direction of the move in LPS): knee down, wrist out, acromion in, hip up
MOVES = (("walker_knee_r", (0, 0, -1)), ("radius_hand_l", (1, 0.5, 0.3)), ("acromion_r", (-1, 0, 0.5)),
         ("hip_l", (0, 0.3, 1)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--move-mm", type=float, default=25.0)
    ap.add_argument("--threads", type=int, default=0, help="torch threads of the caller (0: leave as is)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    from intus.engine.skeleton.correct import PointConstraint, SkeletonCorrector
    from intus.plugins.skel.predictor import SkelPredictor

    t = time.perf_counter()
    pred = SkelPredictor().predict({"fitted_body": {"model": "anny", "shape": SHAPE}})
    print(f"skel prediction: {time.perf_counter() - t:.1f} s")
    rows = []
    for name, direction in MOVES:
        c = SkeletonCorrector(pred["skeleton"], pred["q"])
        p0 = c.points_mm()[name]
        d = np.asarray(direction, float)
        d /= np.linalg.norm(d)
        t = time.perf_counter()
        c.shape_jacobian()
        setup = time.perf_counter() - t
        wall, cpu, resid, its = [], [], [], []
        for k in range(args.repeat):
            a = c.solve([PointConstraint.at(name, p0 + args.move_mm * (1 + 0.02 * k) * d)])
            wall.append(a.seconds)
            cpu.append(a.cpu_seconds)
            resid.append(a.residual_mm[name])
            its.append(a.iterations)
        row = {"point": name, "move_mm": args.move_mm, "setup_s": setup, "median_wall_s": float(np.median(wall)),
               "max_wall_s": max(wall), "median_cpu_s": float(np.median(cpu)), "max_cpu_s": max(cpu),
               "max_residual_mm": max(resid), "lm_iterations": its}
        rows.append(row)
        print(f"{name:14s} set-up {setup:.3f} s, solve median {row['median_wall_s']:.3f} s wall "
              f"({row['median_cpu_s']:.3f} s CPU), worst {row['max_wall_s']:.3f} s, "
              f"residual <= {row['max_residual_mm']:.2f} mm, LM iterations {its}")
    write_result("skeleton_correction", {"moves": rows,
                                         "median_wall_s": float(np.median([r["median_wall_s"] for r in rows])),
                                         "median_cpu_s": float(np.median([r["median_cpu_s"] for r in rows]))},
                 settings=vars(args))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
