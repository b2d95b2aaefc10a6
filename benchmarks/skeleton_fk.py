"""Forward-kinematics time of the skeleton models (prints milliseconds per call).

    .venv/bin/python benchmarks/skeleton_fk.py [--repeat 20] [--threads N]

Times :func:`engine.skeleton.kinematics.fk` on the Rajagopal 2015 model (37 coordinates,
22 bodies) and on the BSM skeleton (46 pose DOF + root translation, 26 bodies) for batches
of 1 and 64 poses, in float32 and float64, forward only and forward + backward (the cost of
one fitting step), and the posing of all BSM bone meshes (106 meshes, ~31k vertices).
Prints the best of ``--repeat`` runs after one warm-up call.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from intus.engine.skeleton.bsm import default_bsm  # noqa: E402
from intus.engine.skeleton.data import load_rajagopal  # noqa: E402
from intus.engine.skeleton.kinematics import as_tree, fk  # noqa: E402


def _best_ms(fn, repeat: int) -> float:
    fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1000 * min(times)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: leave as is)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    t = time.perf_counter()
    raj = load_rajagopal()
    bsm = default_bsm()
    print(f"load Rajagopal + build BSM: {time.perf_counter() - t:.2f} s")
    print(f"{'model':10s} {'batch':>5s} {'dtype':>8s} {'fk ms':>8s} {'fk+grad ms':>11s} {'per pose us':>12s}")
    for name, model in (("Rajagopal", raj), ("BSM", bsm)):
        tree = as_tree(model)
        for batch in (1, 64):
            for dtype in (torch.float32, torch.float64):
                q0 = torch.tensor(tree.defaults, dtype=dtype).expand(batch, -1).clone()

                def forward() -> None:
                    with torch.no_grad():
                        fk(tree, q0)

                def backward() -> None:
                    q = q0.clone().requires_grad_(True)
                    fk(tree, q).joint_centres.sum().backward()

                f = _best_ms(forward, args.repeat)
                b = _best_ms(backward, args.repeat)
                print(f"{name:10s} {batch:5d} {str(dtype)[6:]:>8s} {f:8.2f} {b:11.2f} {1000 * f / batch:12.1f}")
    pose = torch.zeros(1, 46)
    n_vert = sum(len(m.vertices) for m in bsm.meshes)
    with torch.no_grad():
        ms = _best_ms(lambda: bsm.pose_meshes(pose), args.repeat)
    print(f"BSM pose all {len(bsm.meshes)} meshes ({n_vert} vertices), batch 1 float32: {ms:.2f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
