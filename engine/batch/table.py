"""The results table of a cohort run: one row per subject, as CSV and Parquet.

Columns: ``subject``, ``status`` (``done``: every step complete; ``failed``: a step failed
or could not run; ``pending``: not finished yet), ``failed_step``, ``error_type``,
``error``, ``input`` (the subject's paths, ``;``-separated), ``sex``, ``height_m``,
``weight_kg`` (the manifest's), ``seconds`` (the subject's steps added up), then per step,
prefixed ``segment_`` / ``fit_`` / ``PREDICTOR_`` (e.g. ``skel_``): ``status`` (``done``,
``resumed``: complete from an earlier run, ``failed``, ``skipped``, ``pending``), ``s``
(seconds), ``worker`` (host:pid) and the step's metrics (areas in cm², volumes in ml or l,
lengths and distances in mm; see :mod:`engine.batch.steps`). Both files are rewritten
atomically, so a reader never sees half a table.
"""
from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any, Mapping, Sequence

from ..atomic import atomic_path, write_text_atomic
from .inputs import Subject
from .steps import Step

CSV_NAME = "results.csv"
PARQUET_NAME = "results.parquet"
BASE_COLUMNS = ("subject", "status", "failed_step", "error_type", "error", "input", "sex", "height_m",
                "weight_kg", "seconds")


def subject_row(subject: Subject, steps: Sequence[Step], records: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The table row of one subject from its step records (by step name)."""
    row: dict[str, Any] = {"subject": subject.id, "status": "pending", "failed_step": None, "error_type": None,
                           "error": None, "input": ";".join(subject.paths), "sex": subject.sex,
                           "height_m": subject.height_m, "weight_kg": subject.weight_kg, "seconds": 0.0}
    statuses = []
    for s in steps:
        rec = records.get(s.name)
        p = s.prefix
        if rec is None:
            row[p + "status"] = "pending"
            statuses.append("pending")
            continue
        st = rec.get("status", "failed")
        row[p + "status"] = "resumed" if st == "done" and rec.get("resumed") else st
        row[p + "s"] = float(rec.get("seconds") or 0.0)
        row[p + "worker"] = rec.get("worker")
        row["seconds"] += row[p + "s"]
        statuses.append(st)
        if st == "failed" and row["failed_step"] is None:
            row.update(failed_step=s.name, error_type=rec.get("error_type"), error=rec.get("error"))
        for k, v in (rec.get("metrics") or {}).items():
            row[p + k] = v
    if "failed" in statuses or ("skipped" in statuses and "pending" not in statuses):
        row["status"] = "failed"
    elif all(x == "done" for x in statuses):
        row["status"] = "done"
    return row


def columns(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """The base columns, then every other column in order of first appearance."""
    cols = list(BASE_COLUMNS)
    seen = set(cols)
    for r in rows:
        for k in r:
            if k not in seen:
                seen.add(k)
                cols.append(k)
    return cols


def to_csv(rows: Sequence[Mapping[str, Any]]) -> str:
    cols = columns(rows)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow(["" if r.get(c) is None else repr(r[c]) if isinstance(r[c], float) else r[c] for c in cols])
    return buf.getvalue()


def to_arrow(rows: Sequence[Mapping[str, Any]]) -> Any:
    """The rows as a ``pyarrow.Table`` (a column of mixed types falls back to text)."""
    import pyarrow as pa

    data = {}
    for c in columns(rows):
        values = [r.get(c) for r in rows]
        try:
            data[c] = pa.array(values)
        except (pa.ArrowInvalid, pa.ArrowTypeError):
            data[c] = pa.array([None if v is None else str(v) for v in values], pa.string())
    return pa.table(data)


def write_table(rows: Sequence[Mapping[str, Any]], out: str | Path) -> tuple[Path, Path]:
    """Write ``results.csv`` and ``results.parquet`` into ``out`` (atomically); returns both."""
    import pyarrow.parquet as pq

    out = Path(out)
    csv_path, pq_path = out / CSV_NAME, out / PARQUET_NAME
    write_text_atomic(csv_path, to_csv(rows))
    table = to_arrow(rows)
    with atomic_path(pq_path) as tmp:
        pq.write_table(table, tmp)
    return csv_path, pq_path
