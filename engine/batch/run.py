"""Run a cohort: one task per subject and step on Dask (or in this process), results as they come.

:func:`run_batch` is what ``intus batch INPUTS --steps ... --out DIR`` calls:

* ``workers=None`` (default): a ``distributed.LocalCluster`` of process workers, one per CPU
  core the process may use (fewer when memory is short: about 1.5 GB each), each with one
  thread and one torch thread; ``workers=N``: N such workers; ``workers=0``: every task in
  this process, in order (the *serial run*; no Dask);
* ``scheduler="tcp://HOST:8786"``: the same tasks on an existing Dask cluster (e.g. started
  with ``dask scheduler`` / ``dask worker --nthreads 1``, or by dask-jobqueue on SLURM / PBS).
  Every worker must see ``out`` and the inputs at the same paths (a shared file system) and
  have Intus installed;
* ``client=``: a ``distributed.Client`` of the caller's (tests, notebooks); left open.

The Anny body-model cache is built once before any worker starts (locally:
:func:`engine.body.cache.ensure_cache_job`; on an existing cluster: one task on one worker,
awaited before the others are submitted), so workers never build it concurrently.

Tasks are keyed ``STEP:SUBJECT``; a worker that dies (killed, out of memory) has its task
run again on another worker by the scheduler (up to ``distributed.scheduler.allowed-failures``
times, then the subject is recorded with ``KilledWorker``). Outputs are written atomically
per subject and step, so a retried task replaces, never duplicates. The results table
(:mod:`engine.batch.table`) is rewritten as results arrive (at most every
``table_every_s``) and at the end; progress goes to ``log`` (stderr): subjects done / failed
/ to go, rate and ETA.
"""
from __future__ import annotations

import json
import logging
import os
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence, TextIO

from ..atomic import write_text_atomic
from ..errors import InputError
from .inputs import Subject
from .steps import parse_steps, run_step, upstream_steps, valid_records
from .table import subject_row, write_table

log = logging.getLogger(__name__)

#: memory a worker needs for the body model and a fit (bytes): caps the default worker count
WORKER_MEMORY = int(1.5 * 2**30)


def default_workers() -> int:
    """Workers for a LocalCluster: the usable CPU cores, fewer when memory is short."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cpus = os.cpu_count() or 1
    try:
        import psutil

        by_memory = int(psutil.virtual_memory().available // WORKER_MEMORY)
    except Exception:
        by_memory = cpus
    return max(1, min(cpus, by_memory))


def parse_key_values(items: Iterable[str] | None, flag: str = "--option") -> dict[str, Any]:
    """``["subjects=60", "name=x"]`` -> ``{"subjects": 60, "name": "x"}`` (values read as JSON
    when they parse, else as text); :class:`InputError` naming ``flag`` for a malformed item."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise InputError(f"{flag} takes KEY=VALUE, got {item!r}")
        try:
            out[key.strip()] = json.loads(value)
        except ValueError:
            out[key.strip()] = value
    return out


def parse_params(items: Iterable[str] | None) -> dict[str, dict[str, Any]]:
    """``["fit.stage2_iterations=60", "segment.method=dxa-osso"]`` -> per-step settings
    (values read as JSON when they parse, else as text)."""
    out: dict[str, dict[str, Any]] = {}
    for key, value in parse_key_values(items, "--param").items():
        step, dot, name = key.partition(".")
        if not dot or not step or not name:
            raise InputError(f"--param takes STEP.KEY=VALUE (e.g. fit.stage2_iterations=60), got {key!r}")
        out.setdefault(step, {})[name] = value
    return out


@dataclass
class BatchResult:
    """What a run did: the table rows, counts, the files and the run's wall time (s)."""

    out: Path
    rows: list[dict[str, Any]]
    done: int
    failed: int
    resumed_steps: int
    run_steps: int
    seconds: float
    csv: Path
    parquet: Path
    workers: int
    scheduler: str
    summary: dict[str, Any] = field(default_factory=dict)


class _Progress:
    """Subjects done / failed / to go, the rate and the ETA, one line per finished subject."""

    def __init__(self, total: int, stream: TextIO | None, already: int = 0) -> None:
        self.total, self.stream = total, stream
        self.done = self.failed = 0
        self.already = already  # finished before this run (all steps resumed)
        self.t0 = time.monotonic()

    def finished(self, subject: str, ok: bool, resumed: bool = False, why: str = "") -> None:
        if ok:
            self.done += 1
        else:
            self.failed += 1
        if resumed:
            self.already += 1
        if self.stream is None:
            return
        n = self.done + self.failed
        fresh = n - self.already
        elapsed = time.monotonic() - self.t0
        left = self.total - n
        rate = fresh / elapsed * 3600.0 if elapsed > 0 and fresh else 0.0
        eta = f"{left * elapsed / fresh:.0f} s" if fresh and left else "-"
        what = "resumed" if resumed else ("done" if ok else f"FAILED ({why})" if why else "FAILED")
        self.stream.write(f"intus batch: {subject} {what}; {self.done} done, {self.failed} failed, "
                          f"{left} to go of {self.total}; {rate:.0f} subjects/h; ETA {eta}\n")
        self.stream.flush()


def _ensure_cache_local(stream: TextIO | None) -> None:
    from ..body.cache import ensure_cache_job

    def report(f: float, msg: str) -> None:
        if stream is not None and f < 1.0:
            stream.write(f"\rintus batch: Anny cache: {msg[:60]:<60}")
            stream.flush()

    ensure_cache_job().run(report)


def ensure_cache_task() -> str:
    """Build (or find) the Anny cache on the worker this runs on; returns its folder."""
    from ..body.cache import ensure_cache_job

    return str(ensure_cache_job().run(None))


def run_batch(subjects: Sequence[Subject], steps: str | Sequence[str], out: str | Path, *,
              params: Mapping[str, Mapping[str, Any]] | None = None, workers: int | None = None,
              scheduler: str | None = None, client: Any = None, resume: bool = False,
              threads_per_worker: int = 1, log_stream: TextIO | None = sys.stderr,
              table_every_s: float = 2.0) -> BatchResult:
    """Run ``steps`` for every subject into ``out`` (module docstring); returns the result.

    ``params``: per-step settings (``{"fit": {"stage2_iterations": 60}}``, see
    :func:`parse_params`); ``resume``: skip the steps that are complete and valid.
    """
    t_start = time.monotonic()
    if workers is not None and workers < 0:
        raise InputError(f"--workers must be 0 (this process) or more, got {workers}")
    step_list = parse_steps(steps)
    params = {k: dict(v) for k, v in (params or {}).items()}
    unknown = sorted(set(params) - {s.name for s in step_list})
    if unknown:
        raise InputError(f"--param names step(s) not in --steps: {', '.join(unknown)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = [s.name for s in step_list]
    fps = {s.id: s.fingerprint() for s in subjects}
    records: dict[str, dict[str, dict[str, Any]]] = {s.id: {} for s in subjects}
    if resume:
        for s in subjects:
            records[s.id] = valid_records(s, fps[s.id], step_list, out, params)
    todo = [(s, st) for s in subjects for st in step_list if st.name not in records[s.id]]
    resumed_steps = sum(len(r) for r in records.values())
    mode = "serial" if workers == 0 and client is None and scheduler is None else \
        (scheduler or ("client" if client is not None else "local"))
    n_workers = 0 if mode == "serial" else (workers or default_workers())
    run_id = uuid.uuid4().hex[:8]
    write_text_atomic(out / "batch.json", json.dumps({
        "format": "intus-batch", "version": 1, "run": run_id, "steps": names, "params": params,
        "subjects": [s.to_dict() for s in subjects], "scheduler": mode, "resume": resume,
        "started": time.time()}, indent=1, default=str))

    prog = _Progress(len(subjects), log_stream)
    last_write = [0.0]

    def rows() -> list[dict[str, Any]]:
        return [subject_row(s, step_list, records[s.id]) for s in subjects]

    def flush(force: bool = False) -> None:
        now = time.monotonic()
        if force or now - last_write[0] >= table_every_s:
            write_table(rows(), out)
            last_write[0] = now

    def finished(sid: str) -> bool:
        recs = records[sid]
        return len(recs) == len(step_list) or any(r.get("status") != "done" for r in recs.values())

    for s in subjects:  # complete from an earlier run
        if len(records[s.id]) == len(step_list):
            prog.finished(s.id, True, resumed=True)
    flush(force=True)

    def deliver(sid: str, step: str, rec: dict[str, Any]) -> None:
        was = finished(sid)
        records[sid][step] = rec
        if not was and finished(sid):
            ok = all(records[sid].get(n, {}).get("status") == "done" for n in names)
            bad = next((r for r in records[sid].values() if r.get("status") == "failed"), None)
            prog.finished(sid, ok, why="" if bad is None else f"{bad.get('step')}: {bad.get('error_type')}")
        flush()

    if any(st.needs_body_model for _, st in todo) and mode in ("serial", "local"):
        _ensure_cache_local(log_stream)

    cluster = own_client = None
    try:
        if mode == "serial":
            for s, st in todo:
                ups = [records[s.id][u.name] for u in upstream_steps(step_list, st)]
                deliver(s.id, st.name, run_step(s.to_dict(), st.name, names, str(out), params.get(st.name, {}),
                                                fps[s.id], threads_per_worker, *ups))
        elif todo:
            from distributed import Client, as_completed

            if client is None:
                if mode == "local":
                    cluster = _local_cluster(n_workers, threads_per_worker)
                    own_client = Client(cluster)
                else:
                    try:
                        own_client = Client(scheduler, timeout="30s")
                    except (OSError, TimeoutError, ValueError) as e:
                        raise InputError(f"cannot reach the Dask scheduler at {scheduler} ({e}); start it with "
                                         "'dask scheduler' and its workers with 'dask worker ADDRESS'") from e
                client = own_client
                if mode != "local" and any(st.needs_body_model for _, st in todo):
                    client.submit(ensure_cache_task, key=f"anny-cache-{run_id}", pure=False).result()
            n_workers = len(client.scheduler_info().get("workers", {})) or n_workers
            futures: dict[Any, tuple[str, str]] = {}
            pending: dict[tuple[str, str], Any] = {}
            for s, st in todo:
                ups = [records[s.id].get(u.name) or pending[(s.id, u.name)] for u in upstream_steps(step_list, st)]
                fut = client.submit(run_step, s.to_dict(), st.name, names, str(out), params.get(st.name, {}),
                                    fps[s.id], threads_per_worker, *ups,
                                    key=f"{st.name}:{s.id}:{run_id}", pure=False)
                pending[(s.id, st.name)] = fut
                futures[fut] = (s.id, st.name)
            for fut in as_completed(list(futures)):
                sid, step = futures[fut]
                try:
                    rec = fut.result()
                except Exception as e:  # the worker died (KilledWorker), or the cluster failed
                    rec = {"subject": sid, "step": step, "status": "failed", "error_type": type(e).__name__,
                           "error": _cluster_error(e), "seconds": 0.0}
                deliver(sid, step, rec)
                fut.release()
    finally:
        flush(force=True)
        if own_client is not None:
            own_client.close()
        if cluster is not None:
            cluster.close()

    table = rows()
    done = sum(r["status"] == "done" for r in table)
    failed = sum(r["status"] == "failed" for r in table)
    csv_path, pq_path = write_table(table, out)
    seconds = time.monotonic() - t_start
    summary = {"out": str(out), "subjects": len(subjects), "done": done, "failed": failed,
               "steps": names, "run_steps": len(todo), "resumed_steps": resumed_steps,
               "workers": n_workers, "scheduler": mode, "seconds": seconds,
               "table_csv": str(csv_path), "table_parquet": str(pq_path),
               "failures": [{"subject": r["subject"], "step": r["failed_step"], "error_type": r["error_type"],
                             "error": r["error"]} for r in table if r["status"] == "failed"]}
    write_text_atomic(out / "batch.json", json.dumps({
        "format": "intus-batch", "version": 1, "run": run_id, "steps": names, "params": params,
        "subjects": [s.to_dict() for s in subjects], "scheduler": mode, "resume": resume,
        "summary": summary}, indent=1, default=str))
    return BatchResult(out, table, done, failed, resumed_steps, len(todo), seconds, csv_path, pq_path,
                       n_workers, mode, summary)


def _cluster_error(e: BaseException) -> str:
    if type(e).__name__ == "KilledWorker":
        return ("the worker running this step died every time it was tried (killed, or out of memory); "
                "see the Dask worker logs")
    return f"the Dask cluster failed to run this step: {e}"


def _local_cluster(n_workers: int, threads: int) -> Any:
    from distributed import LocalCluster

    env = {v: str(threads) for v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    return LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=None,
                        silence_logs=logging.ERROR, env=env)
