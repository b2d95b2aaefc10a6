"""HIT inference speed: one whole-body 2 mm prediction (``intus predict hit --grid 2``'s
:func:`engine.hit.infer.predict_tissues`, meshes included) on a phantom, for both canonical
maps, and the fast path's agreement with the exact dense computation.

    .venv/bin/python benchmarks/hit_speed.py [--seed 202] [--index 0] [--repeats 3] [--threads 2]
        [--model M.npz] [--anny-model M.npz] [--dense-mm 4] [--timing-only] [--out hit_speed]

Phantom ``--index`` of ``--seed`` (:func:`engine.hit.data.phantom_example`, its known body as
the fit), the 2 mm grid around the body (:func:`engine.hit.infer.mm_grid`). Per canonical map:

* ``template``: ``--model`` (default the shipped weights, canonical ``template``);
* ``anny-rest``: ``--anny-model`` (a network trained with ``canonical=anny-rest``), or, without
  one, the ``--model`` network read through the anny-rest map (``CanonicalMap``): the same
  work, labels without meaning (``"network"`` in the figures says which);

``--repeats`` predictions at ``--threads`` torch threads (median, p95 of wall and CPU seconds, per-phase seconds,
points evaluated per level, lattice counts); peak memory of the first one by tracemalloc
(numpy's allocations; torch's are small here) and the process's peak RSS. Agreement: the
default fast path (8 mm coarse grid, 8 mm lattice map) against the exact dense computation
(every voxel within the margin evaluated, exact canonical map) on the ``--dense-mm`` grid:
voxel agreement and Dice per class; at 2 mm also against the coarse-to-fine path with the
exact map (template only: the anny-rest exact map costs ~30 us a point). Figures:
``benchmarks/results/hit_speed.json``.
"""
from __future__ import annotations

import argparse
import copy
import resource
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from intus.engine.hit.data import phantom_example  # noqa: E402
from intus.engine.hit.infer import load_model, mm_grid, predict_tissues  # noqa: E402
from intus.engine.hit.prediction import CLASSES  # noqa: E402
from intus.engine.hit.train import dice  # noqa: E402

from _results import write_result  # noqa: E402


def agreement(a: np.ndarray, b: np.ndarray) -> dict:
    """Voxel agreement over the voxels either calls body, and Dice per body class."""
    body = (a > 0) | (b > 0)
    return {"body_voxel_agreement": float((a[body] == b[body]).mean()) if body.any() else None,
            "dice": {n: dice(a, b, k) for k, n in enumerate(CLASSES) if k}}


def rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def phases(info: dict) -> dict:
    keys = ("seconds", "seconds_setup", "seconds_grid", "seconds_canonical", "seconds_network", "seconds_near",
            "seconds_meshes")
    return {k: round(float(info[k]), 3) for k in keys if k in info}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=202)
    ap.add_argument("--index", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--model", type=Path, default=None)
    ap.add_argument("--anny-model", type=Path, default=None)
    ap.add_argument("--dense-mm", type=float, default=4.0)
    ap.add_argument("--timing-only", action="store_true", help="skip the agreement runs")
    ap.add_argument("--out", default="hit_speed", help="result name (benchmarks/results/NAME.json)")
    args = ap.parse_args()

    import os

    import torch

    torch.set_num_threads(args.threads)
    ex = phantom_example(args.seed, args.index)
    base = load_model(args.model)
    nets = {"template": (base, "the --model network (canonical template)")}
    if args.anny_model:
        nets["anny-rest"] = (load_model(args.anny_model), "the --anny-model network (canonical anny-rest)")
    else:
        alt = copy.deepcopy(base)
        alt.spec.canonical = "anny-rest"
        nets["anny-rest"] = (alt, "the --model network read through the anny-rest map: timing only, labels meaningless")
    g2, sh2 = mm_grid(ex.fit, 2.0)
    gd, shd = mm_grid(ex.fit, args.dense_mm)
    from intus.engine.atomic import sha256_file
    from intus.engine.hit.infer import default_model_path

    model_file = Path(args.model or default_model_path())
    out: dict = {"phantom": ex.name, "grid_2mm_shape": list(sh2), "grid_2mm_voxels": int(np.prod(sh2)),
                 "threads": args.threads, "model": {"path": str(model_file), "sha256": sha256_file(model_file)},
                 "maps": {}}
    for kind, (net, what) in nets.items():
        row: dict = {"network": what, "runs": []}
        rss0 = rss_mib()
        for r in range(args.repeats):
            if r == 0:
                tracemalloc.start()
            load = os.getloadavg()[0]
            t, c = time.perf_counter(), time.process_time()
            pr = predict_tissues(net, ex.fit, g2, sh2, sex=ex.sex, threads=args.threads)
            sec, cpu = time.perf_counter() - t, time.process_time() - c
            if r == 0:
                row["peak_traced_memory_mib"] = tracemalloc.get_traced_memory()[1] / 2 ** 20
                tracemalloc.stop()
                row["levels"] = pr.info["levels"]
                row["evaluated_points"] = pr.info["evaluated_points"]
                row["lattice"] = pr.info.get("lattice")
                row["meshes_vertices"] = {n: int(len(m.vertices)) for n, m in pr.meshes.items()}
                fast2 = pr.labels.array.copy()
            row["runs"].append({"seconds": round(sec, 3), "cpu_seconds": round(cpu, 3),
                                "load_average_1min_before": round(load, 2), **phases(pr.info)})
            del pr
            print(f"{kind} 2 mm run {r + 1}: {sec:.1f} s wall, {cpu:.1f} s CPU (load {load:.1f})", flush=True)
        secs = [x["seconds"] for x in row["runs"]]
        cpus = [x["cpu_seconds"] for x in row["runs"]]
        row["seconds_median"] = float(np.median(secs))
        row["seconds_p95"] = float(np.percentile(secs, 95))
        row["cpu_seconds_median"] = float(np.median(cpus))
        row["cpu_seconds_p95"] = float(np.percentile(cpus, 95))
        row["process_peak_rss_mib"] = rss_mib()
        row["process_rss_before_mib"] = rss0
        if args.timing_only:
            out["maps"][kind] = row
            continue
        if kind == "template":  # the coarse-to-fine path with the exact map at 2 mm
            t = time.perf_counter()
            pe = predict_tissues(net, ex.fit, g2, sh2, sex=ex.sex, threads=args.threads, lattice_mm=0, meshes=False)
            row["exact_map_2mm"] = {"seconds_without_meshes": time.perf_counter() - t,
                                    "fast_vs_exact_map": agreement(fast2, pe.labels.array), **phases(pe.info)}
            del pe
        del fast2
        # fast vs the exact dense computation on the dense grid
        t = time.perf_counter()
        pf = predict_tissues(net, ex.fit, gd, shd, sex=ex.sex, threads=args.threads, meshes=False)
        t_fast = time.perf_counter() - t
        t = time.perf_counter()
        pd = predict_tissues(net, ex.fit, gd, shd, sex=ex.sex, threads=args.threads, meshes=False,
                             coarse_mm=args.dense_mm, lattice_mm=0)
        t_dense = time.perf_counter() - t
        row["dense"] = {"grid_mm": args.dense_mm, "shape": list(shd), "seconds_fast": t_fast, "seconds_exact_dense": t_dense,
                        "evaluated_fast": pf.info["evaluated_points"], "evaluated_dense": pd.info["evaluated_points"],
                        "fast_vs_exact_dense": agreement(pf.labels.array, pd.labels.array)}
        print(f"{kind} {args.dense_mm:g} mm: fast {t_fast:.1f} s vs dense {t_dense:.1f} s, "
              f"{row['dense']['fast_vs_exact_dense']}", flush=True)
        del pf, pd
        out["maps"][kind] = row
    out["notes"] = ["seconds: predict_tissues wall time (mapping setup, coarse-to-fine grid, meshes), "
                    "on a 2-core machine shared with other jobs: see load_average_1min_before per run",
                    "cpu_seconds: the process's user + system CPU time over the prediction (all its threads): "
                    "what the work costs whatever the load; on an idle 2-core machine the wall time is at most "
                    "this (the network's part runs on 2 threads)",
                    "this VM's first touch of fresh memory is slow (~5 s per GB at times): the 0.9 GB "
                    "probability array of a 2 mm whole-body grid pays it"]
    write_result(args.out, out, settings={k: str(v) for k, v in vars(args).items()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
