"""Cohorts: ``intus batch`` runs steps (segment, fit, predict:NAME) for many subjects on Dask.

* :mod:`engine.batch.inputs`: the subjects (folders, DICOM folders, DXA pairs, CSV manifests);
* :mod:`engine.batch.steps`: the steps, one task per subject and step, records and --resume;
* :mod:`engine.batch.table`: the results table (CSV + Parquet), one row per subject;
* :mod:`engine.batch.run`: :func:`run_batch` on a LocalCluster, an existing cluster or serially.

Qt-free; Dask is imported only when a run uses it.
"""
from .inputs import Subject, discover_subjects, read_manifest
from .run import BatchResult, default_workers, parse_params, run_batch
from .steps import Step, parse_steps

__all__ = ["Subject", "discover_subjects", "read_manifest", "BatchResult", "default_workers", "parse_params",
           "run_batch", "Step", "parse_steps"]
