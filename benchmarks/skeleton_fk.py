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

from _results import write_result  # noqa: E402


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
    ap.add_argument("--nimble-poses", type=int, default=200,
                    help="random Rajagopal poses compared with nimblephysics' FK (0: skip)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    t = time.perf_counter()
    raj = load_rajagopal()
    bsm = default_bsm()
    print(f"load Rajagopal + build BSM: {time.perf_counter() - t:.2f} s")
    print(f"{'model':10s} {'batch':>5s} {'dtype':>8s} {'fk ms':>8s} {'fk+grad ms':>11s} {'per pose us':>12s}")
    rows = []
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
                rows.append({"model": name, "batch": batch, "dtype": str(dtype)[6:], "fk_ms": f, "fk_grad_ms": b})
    pose = torch.zeros(1, 46)
    n_vert = sum(len(m.vertices) for m in bsm.meshes)
    with torch.no_grad():
        ms = _best_ms(lambda: bsm.pose_meshes(pose), args.repeat)
    print(f"BSM pose all {len(bsm.meshes)} meshes ({n_vert} vertices), batch 1 float32: {ms:.2f} ms")
    numbers = {"fk": rows, "bsm_pose_all_meshes_ms": ms, "bsm_meshes": len(bsm.meshes), "bsm_vertices": n_vert}
    if args.nimble_poses:
        numbers["vs_nimblephysics"] = _against_nimble(raj, args.nimble_poses)
        print("against nimblephysics ({poses} random poses, float64): worst joint centre / body origin "
              "{worst_position_m:.1e} m, worst rotation entry {worst_rotation:.1e}".format(**numbers["vs_nimblephysics"]))
    write_result("skeleton_fk", numbers, settings=vars(args))
    return 0


def _against_nimble(raj, n: int, seed: int = 7) -> dict:
    """Largest difference from nimblephysics' FK of the same ``.osim`` over ``n`` random poses
    (coordinates uniform in their ranges, pelvis translations in +-1 m): joint centres and body
    origins (m), body rotation matrix entries (the check of tests/engine/skeleton/test_kinematics.py)."""
    import nimblephysics as nimble
    import numpy as np

    from intus.engine.skeleton.data import rajagopal_osim_path

    tree = as_tree(raj)
    sk = nimble.biomechanics.OpenSimParser.parseOsim(str(rajagopal_osim_path())).skeleton
    order = [tree.coordinate_index(d.getName()) for d in sk.getDofs()]
    joints = [sk.getJoint(i) for i in range(sk.getNumJoints())]
    bodies = [sk.getBodyNode(i).getName() for i in range(sk.getNumBodyNodes())]
    rng = np.random.default_rng(seed)
    lo, hi = tree.ranges[:, 0], tree.ranges[:, 1]
    q = lo + (hi - lo) * rng.random((n, len(lo)))
    for name in ("pelvis_tx", "pelvis_ty", "pelvis_tz"):
        q[:, tree.coordinate_index(name)] = rng.uniform(-1.0, 1.0, n)
    ours = fk(raj, torch.tensor(q, dtype=torch.float64))
    pos = rot = 0.0
    for k in range(n):
        for i, j in enumerate(order):  # nimble's array setters crash under numpy 2
            sk.setPosition(i, float(q[k, j]))
        for jt, p in zip(joints, sk.getJointWorldPositions(joints).reshape(-1, 3)):
            pos = max(pos, float(np.abs(ours.joint(jt.getName())[k].numpy() - p).max()))
        for b in bodies:
            ref, mine = sk.getBodyNode(b).getWorldTransform().matrix(), ours.body(b)[k].numpy()
            pos = max(pos, float(np.abs(mine[:3, 3] - ref[:3, 3]).max()))
            rot = max(rot, float(np.abs(mine[:3, :3] - ref[:3, :3]).max()))
    return {"poses": n, "joints": len(joints), "bodies": len(bodies), "worst_position_m": pos,
            "worst_rotation": rot, "test_bounds": {"position_m": 1e-5, "rotation": 1e-6}}


if __name__ == "__main__":
    raise SystemExit(main())
