"""Skeleton fit to posed bodies: time per frame, recovered DOF, vertex distances.

    .venv/bin/python benchmarks/skel_fit.py [--frames 30] [--threads 1] [--solvers lm,lbfgs]

1. **Sequence of the rig's own poses** (a walking-like motion: hips, knees, ankles, pelvis,
   spine, shoulders, elbows): frame 0 fitted from the rest pose in stages, the others
   warm-started from the previous frame (:func:`engine.skeleton.fit.fit_sequence`); prints
   the time per frame, the mean DOF error over the moved DOF and the vertex distances.
2. **Anny's own posed bodies** (Anny's linear blend skinning on its 104-bone rig, not the
   BSM rig): random flexions of knees, hips, elbows, shoulders and spine; the BSM rig of the
   same shape is fitted by vertex correspondence with regressed joints; prints the mean and
   max vertex distance (the published SKEL-to-SMPL fits: 9-11 mm mean).

Each part runs once per solver (``--solvers``, default ``lm,lbfgs``: the Levenberg-Marquardt
solver and the former LBFGS one as the baseline, in the same run). The time of a frame is that
of :func:`~engine.skeleton.fit.fit_to_mesh` (joint regression, set-up, stages, distances); the
rig (:func:`~engine.skeleton.rig.build_rig`, once per body shape) is built before and timed
apart.

Target (DESIGN.md): 1 s or less per frame on 2 cores.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

MOTION = {  # DOF: (amplitude, phase) of a sinusoid over the sequence (rad)
    "hip_flexion_r": (0.45, 0.0), "hip_flexion_l": (0.45, np.pi), "knee_angle_r": (0.5, 0.6),
    "knee_angle_l": (0.5, np.pi + 0.6), "ankle_angle_r": (0.2, 0.3), "ankle_angle_l": (0.2, np.pi + 0.3),
    "pelvis_rotation": (0.12, 0.0), "pelvis_list": (0.05, 0.5), "lumbar_twist": (-0.1, 0.0),
    "thorax_extension": (0.05, 1.0), "shoulder_r_z": (0.35, np.pi), "shoulder_l_z": (0.35, 0.0),
    "elbow_flexion_r": (0.3, np.pi), "elbow_flexion_l": (0.3, 0.0),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--bodies", type=int, default=5, help="Anny-posed bodies for part 2")
    ap.add_argument("--solvers", default="lm,lbfgs", help="comma-separated FitOptions.solver values")
    args = ap.parse_args(argv)
    solvers = [x.strip() for x in args.solvers.split(",") if x.strip()]
    os.environ.setdefault("INTUS_ANNY_CACHE_DIR", str(Path.home() / ".cache" / "intus" / "anny"))
    import torch

    from intus.engine.body.anny_model import anny_model
    from intus.engine.skeleton.fit import COORDS, FitOptions, fit_sequence, fit_to_mesh
    from intus.engine.skeleton.rig import build_rig

    model = anny_model()
    t0 = time.perf_counter()
    rig = build_rig(model, {"gender": 0.3, "height": 0.6, "weight": 0.55})
    print(f"torch {torch.__version__}, fit threads {args.threads}, {os.cpu_count()} CPUs, load average "
          f"{', '.join(f'{x:.2f}' for x in os.getloadavg())}; rig built in {time.perf_counter() - t0:.2f} s "
          "(once per body shape, not part of a frame's time)")

    # 1. the rig's own motion
    frames, truth = [], []
    for k in range(args.frames):
        ph = 2 * np.pi * k / max(args.frames, 1)
        q = rig.q_rest.copy()
        for dof, (amp, phase) in MOTION.items():  # the knees stay flexed (inside their range)
            q[COORDS.index(dof)] += amp * np.sin(ph + phase) + (0.55 if dof.startswith("knee") else 0.0)
        q[-3] += 0.02 * k  # walking forward (model +X = anterior)
        with torch.no_grad():
            frames.append(rig(torch.as_tensor(q[None])).vertices[0].numpy())
        truth.append(q)
    moved = [COORDS.index(d) for d in MOTION]
    numbers: dict = {"sequence": {}, "anny_bodies": {}}
    print("\n1. sequence of the rig's own poses "
          f"({args.frames} frames, {len(MOTION)} moving DOF, vertex correspondence + regressed joints)")
    for solver in solvers:
        fits = fit_sequence(rig, frames, options=FitOptions(threads=args.threads, solver=solver))
        err = np.array([np.degrees(np.abs(f.q[moved] - q[moved])).mean() for f, q in zip(fits, truth)])
        times = np.array([f.seconds for f in fits])
        verdict = "met" if times[0] <= 1.0 else "MISSED"
        print(f"   [{solver}] first frame (staged, from rest): {times[0]:.2f} s (target <= 1 s: {verdict}), "
              f"{fits[0].evaluations} evaluations, DOF error {err[0]:.2f} deg, "
              f"vertices mean {fits[0].mean_mm:.2f} / max {fits[0].max_mm:.1f} mm")
        if len(fits) > 1:
            verdict = "met" if times[1:].max() <= 1.0 else "MISSED"
            print(f"   [{solver}] warm frames: {times[1:].mean():.2f} s per frame (max {times[1:].max():.2f}, "
                  f"target <= 1 s: {verdict}), {np.mean([f.evaluations for f in fits[1:]]):.0f} evaluations, "
                  f"DOF error {err[1:].mean():.2f} deg, vertices mean {np.mean([f.mean_mm for f in fits[1:]]):.2f}"
                  f" / max {max(f.max_mm for f in fits[1:]):.1f} mm")
        numbers["sequence"][solver] = {
            "first_frame_s": float(times[0]), "warm_frame_mean_s": float(times[1:].mean()) if len(fits) > 1 else None,
            "warm_frame_max_s": float(times[1:].max()) if len(fits) > 1 else None,
            "dof_error_first_deg": float(err[0]), "dof_error_warm_mean_deg": float(err[1:].mean()) if len(fits) > 1 else None,
            "vertex_mean_mm": float(np.mean([f.mean_mm for f in fits]))}

    # 2. Anny's own posed bodies
    rng = np.random.default_rng(0)
    shape = model.shape_from_dict({"gender": 0.3, "height": 0.6, "weight": 0.55})
    bodies = []
    bones = {"lowerleg01": (0, 0.0, 1.2), "upperleg01": (0, -0.9, 0.2), "lowerarm01": (1, -1.0, 0.2),
             "upperarm01": (0, -0.5, 0.5), "spine03": (0, -0.2, 0.3)}
    for b in range(args.bodies):
        pose = torch.zeros(1, model.num_joints, 3)
        for bone, (axis, lo, hi) in bones.items():
            for side in ((".L", ".R") if bone != "spine03" else ("",)):
                pose[0, model.joint_index(bone + side), axis] = float(rng.uniform(lo, hi))
        with torch.no_grad():
            bodies.append(model(shape, pose).vertices[0].double().numpy())
    print(f"\n2. Anny's own posed bodies ({args.bodies}, random flexions; Anny's skinning, not the BSM rig's)")
    for solver in solvers:
        fits = [fit_to_mesh(rig, v, options=FitOptions(threads=args.threads, solver=solver)) for v in bodies]
        dists = [f.mean_mm for f in fits]
        secs = [f.seconds for f in fits]
        print(f"   [{solver}] vertex distance mean {np.mean(dists):.2f} mm (per body "
              f"{', '.join(f'{d:.2f}' for d in dists)}), max {max(f.max_mm for f in fits):.0f} mm; "
              f"{np.mean(secs):.2f} s per fit (max {max(secs):.2f}), energy "
              f"{np.mean([f.stages[-1]['energy'] for f in fits]):.3f}")
        numbers["anny_bodies"][solver] = {"vertex_mean_mm": float(np.mean(dists)),
                                          "vertex_max_mm": float(max(f.max_mm for f in fits)),
                                          "seconds_per_fit_mean": float(np.mean(secs))}
    from _results import write_result

    write_result("skel_fit", numbers, settings=vars(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
