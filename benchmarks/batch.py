"""Cohort throughput of ``intus batch``: subjects per hour with 1 and 2 Dask workers, their ratio
(in one run, on the same machine and load), and the scheduler's overhead per task.

    .venv/bin/python benchmarks/batch.py [--subjects 6] [--steps segment,fit,predict:skel] [--quick]

Subjects: DXA phantoms (the analytic demo subject's dual-energy scan shifted sideways, with
other sex and height in the manifest), as DICOM pairs. Each configuration runs the same
cohort into a fresh folder on a fresh LocalCluster, its start-up (worker processes importing
torch and loading the body model) included in its wall time, as a user would see it.
``--quick`` uses a short DXA fit (10 + 20 iterations on a 6 mm grid) as the tests do.
The scheduler's overhead per task: wall time of 400 empty tasks on one running worker, per
task. Writes benchmarks/results/batch.json.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from _results import write_result  # noqa: E402

QUICK = ["fit.stage1_iterations=10", "fit.stage2_iterations=20", "fit.work_spacing_mm=6"]


def make_cohort(root: Path, n: int) -> Path:
    import numpy as np

    from intus.engine.demo import simulate
    from intus.engine.dxa import DxaScan
    from intus.engine.image import Image
    from intus.engine.io.dicom_write import write_dxa

    dxa = simulate(0).dxa
    lines = ["subject,path,sex,height_m"]
    for i in range(n):
        shift, sex, h = (i % 5) * 3 - 6, "FM"[i % 2], 1.52 + 0.06 * (i % 6)
        soft, bone = (Image(np.roll(im.array, shift, axis=-1), im.geometry, im.name, im.modality)
                      for im in (dxa.soft, dxa.bone))
        write_dxa(DxaScan(soft, bone, sex, h, None), root / "scans" / f"S{i:03d}")
        lines.append(f"S{i:03d},scans/S{i:03d},{sex},{h}")
    (root / "cohort.csv").write_text("\n".join(lines) + "\n")
    return root / "cohort.csv"


def _noop(i: int) -> int:
    return i


def scheduler_overhead(n: int = 400) -> float:
    """Seconds per empty task on one already running worker (submission to result)."""
    import logging

    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None,
                      silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        client.submit(_noop, -1, pure=False).result()  # the worker is up
        t0 = time.perf_counter()
        futures = [client.submit(_noop, i, key=f"noop-{i}", pure=False) for i in range(n)]
        client.gather(futures)
        return (time.perf_counter() - t0) / n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, default=6)
    ap.add_argument("--steps", default="segment,fit,predict:skel")
    ap.add_argument("--quick", action="store_true", help="the tests' short DXA fit")
    args = ap.parse_args(argv)
    from intus.engine.batch import parse_params, read_manifest, run_batch

    params = parse_params(QUICK if args.quick else [])
    print(f"CPU cores visible: {os.cpu_count()}, load average {os.getloadavg()[0]:.1f}")
    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        manifest = make_cohort(Path(tmp), args.subjects)
        subjects = read_manifest(manifest)
        for workers in (1, 2):
            t0 = time.perf_counter()
            res = run_batch(subjects, args.steps, Path(tmp) / f"out{workers}", params=params, workers=workers,
                            log_stream=None)
            wall = time.perf_counter() - t0
            busy = sum(r["seconds"] for r in res.rows)
            runs[workers] = {"wall_s": round(wall, 2), "subjects_per_hour": round(args.subjects / wall * 3600, 1),
                             "done": res.done, "failed": res.failed, "task_seconds_total": round(busy, 2),
                             "load_average": round(os.getloadavg()[0], 2)}
            print(f"{workers} worker(s): {args.subjects} subjects in {wall:.1f} s = "
                  f"{runs[workers]['subjects_per_hour']:.0f} subjects/h ({res.done} done, {res.failed} failed; "
                  f"tasks busy {busy:.1f} s)")
    overhead = scheduler_overhead()
    ratio = runs[2]["subjects_per_hour"] / runs[1]["subjects_per_hour"]
    print(f"2 workers / 1 worker: {ratio:.2f}x; scheduler overhead {overhead * 1000:.2f} ms per task")
    write_result("batch", {"workers_1": runs[1], "workers_2": runs[2], "ratio_2_over_1": round(ratio, 3),
                           "scheduler_overhead_ms_per_task": round(overhead * 1000, 3)}, settings=vars(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
