"""The steps of a cohort run, one task per subject and step, and their records on disk.

Steps, always run in this order whatever order they are given in:

* ``segment``: the input's automatic segmentation (``intus segment``: DXA -> ``dxa-osso``,
  a 3-D volume -> ``mri-classic``); writes ``labels.nii.gz`` and ``stats.json``; the table
  gets each label's area (cm², DXA) or volume (ml, MRI);
* ``fit``: the body fit (``intus fit``, :func:`engine.fitting.run.fit_input`) on the input
  and, when ``segment`` ran, its label map (the fit uses it as its mask); the manifest's sex
  and height are passed to the fit; writes the fit folder (``fit.json``, ``fit.npz``,
  ``body.ply``, ``metrics.json``, ``result.json``); the table gets the fit quality (IoU,
  boundary / surface distances, flagged), the body's volume (l), stature (mm) and shape;
* ``predict:NAME``: a registered predictor (``intus predict NAME``,
  :func:`engine.predictors.predict_to_folder`) on the fit folder (a ``body_fit`` input) or
  the subject's input (``dxa`` / ``mri`` / ``mesh`` / ``image``), with the step's
  ``--param predict:NAME.KEY=VALUE`` as the predictor's settings; the table gets its numeric
  metrics and, when it gives joint centres, bone lengths between them (mm);
* ``report``: the subject's report (:func:`engine.report.export_report`, de-identified) with
  what the earlier steps of the run made: the segmentation, the fit and the predictions;
  writes ``report.pdf`` and ``report.html``; the table gets the number of sections.

A step that names a predictor not installed (``predict:osso``, ``predict:hit`` until they
exist) stops the run before anything starts, with a :class:`~engine.errors.ModelError`
saying it is not available.

Each step of a subject writes ``OUT/SUBJECT/FOLDER/`` (``segment``, ``fit``,
``predict_NAME``) atomically (:func:`engine.atomic.atomic_dir`), its record ``step.json``
last inside: status, metrics, timings, the worker, the SHA-256 of every file written, the
*fingerprint* (inputs: paths, sizes and modification times; the step's settings; the digests
of the steps it used) and a *digest* of its outputs. A step is **complete and valid** when
its ``step.json`` reads, every listed file is there with its SHA-256, and its fingerprint
is what the same step would get now; ``--resume`` skips exactly those. A failing step writes
``OUT/SUBJECT/FOLDER.error.json`` (typed error, message, traceback) and the steps after it
are skipped for that subject; nothing stops the other subjects.
"""
from __future__ import annotations

import hashlib
import json
import os
import socket
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..atomic import atomic_dir, remove_partial_dirs, sha256_file, write_text_atomic
from ..errors import InputError, ModelError
from .inputs import Subject

STEP_JSON = "step.json"
RECORD_FORMAT = "intus-batch-step"
KINDS = ("segment", "fit", "predict", "report")

#: bone lengths (mm) reported from a predictor's joint centres: name -> (joint, joint)
LENGTHS = {
    "femur_r": ("hip_r", "walker_knee_r"), "femur_l": ("hip_l", "walker_knee_l"),
    "tibia_r": ("walker_knee_r", "ankle_r"), "tibia_l": ("walker_knee_l", "ankle_l"),
    "humerus_r": ("acromial_r", "elbow_r"), "humerus_l": ("acromial_l", "elbow_l"),
    "forearm_r": ("elbow_r", "radius_hand_r"), "forearm_l": ("elbow_l", "radius_hand_l"),
    "hip_width": ("hip_r", "hip_l"),
}


@dataclass(frozen=True)
class Step:
    """One step: ``name`` as given (``"predict:skel"``), its ``kind`` and predictor."""

    name: str
    kind: str
    predictor: str | None = None

    @property
    def folder(self) -> str:
        """The subject's sub-folder the step writes (``predict:skel`` -> ``predict_skel``)."""
        return self.name.replace(":", "_")

    @property
    def prefix(self) -> str:
        """Prefix of the step's columns in the results table (``fit_``, ``skel_``)."""
        return f"{self.predictor or self.kind}_"

    @property
    def needs_body_model(self) -> bool:
        return self.kind in ("fit", "predict")


def _available_predictors() -> tuple[Any, list[str]]:
    from ..predictors import discover

    reg = discover()
    return reg, reg.names()


def parse_steps(steps: str | Sequence[str], check_available: bool = True) -> list[Step]:
    """Steps from ``"segment,fit,predict:skel"`` (or a list), in run order.

    :class:`InputError` for an unknown or repeated step, or a predictor step that needs a fit
    without ``fit``; :class:`ModelError` for a step that is not available in this
    installation (a predictor that is not installed, ``report``).
    """
    names = [s.strip() for s in (steps.split(",") if isinstance(steps, str) else steps) if s.strip()]
    if not names:
        raise InputError("no steps given; choose from segment, fit, predict:NAME (e.g. predict:skel)")
    out: list[Step] = []
    for n in names:
        kind, _, arg = n.partition(":")
        if kind not in KINDS or (kind == "predict") != bool(arg):
            raise InputError(f"unknown step {n!r}; steps are segment, fit, predict:NAME (e.g. predict:skel), report")
        if any(s.name == n for s in out):
            raise InputError(f"step {n!r} is given twice")
        out.append(Step(n, kind, arg or None))
    order = {k: i for i, k in enumerate(KINDS)}
    out.sort(key=lambda s: order[s.kind])
    if check_available:
        check_steps(out)
    return out


def check_steps(steps: Sequence[Step]) -> None:
    """Fail before anything runs when a step cannot run in this installation."""
    names = [s.name for s in steps]
    for s in steps:
        if s.kind == "predict":
            reg, known = _available_predictors()
            if s.predictor not in reg.predictors:
                why = f" (it failed to load: {reg.errors[s.predictor]})" if s.predictor in reg.errors else ""
                raise ModelError(f"step {s.name!r} is not available: no predictor {s.predictor!r} is "
                                 f"installed{why}; installed: {', '.join(known) or 'none'}")
            if _needs_fit(reg.predictors[s.predictor]) and "fit" not in names:
                raise InputError(f"step {s.name!r} needs a fitted body: add 'fit' to the steps")


def _needs_fit(predictor: Any) -> bool:
    from ..predictors import input_specs

    return any(i.kind in ("body_fit", "fitted_body") and not i.optional for i in input_specs(predictor))


# -- fingerprints and records -------------------------------------------------------------------

def step_fingerprint(subject_fp: str, step: Step, params: Mapping[str, Any], upstream_digests: Sequence[str]) -> str:
    """What a step's outputs depend on: the subject's inputs, the step and its settings, the
    outputs of the steps it used."""
    blob = json.dumps({"subject": subject_fp, "step": step.name, "params": params,
                       "upstream": list(upstream_digests)}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def upstream_steps(steps: Sequence[Step], step: Step) -> list[Step]:
    """The steps whose outputs ``step`` reads: fit <- segment; predict <- fit."""
    want = {"fit": ("segment",), "predict": ("fit",), "report": ("segment", "fit", "predict")}.get(step.kind, ())
    return [s for s in steps if s.kind in want]


def read_record(subject_dir: Path, step: Step) -> dict[str, Any] | None:
    """The step's record if it is complete (files present with their SHA-256), else None."""
    folder = subject_dir / step.folder
    try:
        rec = json.loads((folder / STEP_JSON).read_text())
    except (OSError, ValueError):
        return None
    if rec.get("format") != RECORD_FORMAT or rec.get("status") != "done" or rec.get("step") != step.name:
        return None
    for rel, sha in (rec.get("files") or {}).items():
        f = folder / rel
        if not f.is_file() or sha256_file(f) != sha:
            return None
    return rec


def valid_records(subject: Subject, subject_fp: str, steps: Sequence[Step], out: Path,
                  params: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """The steps of ``subject`` that are complete and valid (module docstring), by name; a
    step whose upstream must be redone is not valid."""
    found: dict[str, dict[str, Any]] = {}
    sdir = out / subject.id
    for s in steps:
        ups = upstream_steps(steps, s)
        if any(u.name not in found for u in ups):
            continue
        rec = read_record(sdir, s)
        if rec is None:
            continue
        fp = step_fingerprint(subject_fp, s, params.get(s.name, {}), [found[u.name]["digest"] for u in ups])
        if rec.get("fingerprint") == fp:
            found[s.name] = {**rec, "resumed": True}
    return found


def worker_id() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _flat_numbers(d: Mapping[str, Any], prefix: str, skip: Sequence[str] = ()) -> dict[str, Any]:
    """Scalar entries of ``d`` (numbers, bools, short strings) as ``prefix + key``."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if k in skip:
            continue
        if isinstance(v, (bool, np.bool_)):
            out[prefix + k] = bool(v)
        elif isinstance(v, (int, float, np.integer, np.floating)):
            f = float(v)
            out[prefix + k] = (int(v) if isinstance(v, (int, np.integer)) else f) if np.isfinite(f) else None
        elif isinstance(v, str) and len(v) <= 200:
            out[prefix + k] = v
    return out


def _slug(name: str) -> str:
    """A metric-column key: lower case, ``_`` for anything not alphanumeric (``"Left arm"`` ->
    ``left_arm``). Not :func:`engine.manifest.slug`, which names files and keeps case."""
    return "".join(c if c.isalnum() else "_" for c in name.lower()).strip("_")


# -- the steps ------------------------------------------------------------------------------------

def load_subject(subject: Subject) -> Any:
    """The subject's inputs as one :class:`~engine.study.Study` (several paths are merged)."""
    from ..io import open_path

    studies = [open_path(p) for p in subject.paths]
    st = studies[0]
    for other in studies[1:]:
        st.images += other.images
        st.labels += other.labels
        st.meshes += other.meshes
        if other.dxa is not None:
            if st.dxa is not None:
                raise InputError(f"subject {subject.id!r} has two DXA scans ({', '.join(subject.paths)})")
            st.dxa = other.dxa
    return st


def _study_with_segmentation(subject: Subject, sdir: Path, steps: Sequence[Step]) -> Any:
    """The subject's study with the run's ``segment`` output (when the run has one) added."""
    from ..io.labels import read_labels_any

    study = load_subject(subject)
    seg = next((s for s in steps if s.kind == "segment"), None)
    if seg is not None:
        study.labels.append(read_labels_any(sdir / seg.folder / "labels.nii.gz"))
    return study


def _run_segment(subject: Subject, step: Step, sdir: Path, tmp: Path, params: dict[str, Any],
                 steps: Sequence[Step]) -> dict[str, Any]:
    from ..io.labels import write_labels_any
    from ..segmentation import default_method, segment
    from ..stats import label_stats, to_dicts

    from ..io.spacing import require_stated_spacing

    study = load_subject(subject)
    require_stated_spacing(study, "segment and measure areas and volumes")
    params = dict(params)
    method = params.pop("method", None) or default_method(study)
    labels = segment(study, method, **params)
    write_labels_any(labels, tmp / "labels.nii.gz")
    candidates = study.images + ([study.dxa.soft] if study.dxa is not None else [])
    image = next((im for im in candidates if im.shape == labels.shape), None)
    rows = to_dicts(label_stats(labels, image, total=True))
    write_text_atomic(tmp / "stats.json", json.dumps({"method": method, "labels": rows}, indent=1, default=float))
    metrics: dict[str, Any] = {"method": method}
    for r in rows:
        name = "body_all" if r["value"] is None else _slug(r["name"])
        if r.get("volume_ml") is not None:
            metrics[f"{name}_ml"] = float(r["volume_ml"])
        elif r.get("area_cm2") is not None:
            metrics[f"{name}_cm2"] = float(r["area_cm2"])
    return metrics


def _run_fit(subject: Subject, step: Step, sdir: Path, tmp: Path, params: dict[str, Any],
             steps: Sequence[Step]) -> dict[str, Any]:
    from ..body.measure import stature_mm, volume_mm3
    from ..fitting.run import fit_input, input_kind, known_weights

    study = _study_with_segmentation(subject, sdir, steps)
    params = dict(params)
    kind = params.pop("kind", None) or input_kind(study)
    if kind != "mesh":
        from ..io.spacing import require_stated_spacing

        require_stated_spacing(study, "fit the body model")
    known = known_weights(kind)
    if subject.sex and "sex" in known:
        params.setdefault("sex", subject.sex)
    if subject.height_m and "height_m" in known:
        params.setdefault("height_m", subject.height_m)
    result = fit_input(study, kind=kind, **params)
    result.save(tmp)
    m = result.metrics
    metrics = _flat_numbers(m, "", skip=("seconds",))
    metrics.update(_flat_numbers(m.get("shape") or {}, "shape_"))
    mesh = result.mesh
    metrics["body_volume_l"] = volume_mm3(mesh.vertices, mesh.faces) / 1e6
    metrics["stature_mm"] = stature_mm(mesh.vertices)
    return metrics


def _run_predict(subject: Subject, step: Step, sdir: Path, tmp: Path, params: dict[str, Any],
                 steps: Sequence[Step]) -> dict[str, Any]:
    from ..predictors import discover, input_specs, predict_to_folder

    reg = discover()
    predictor = reg.get(step.predictor or "")
    fit = next((s for s in steps if s.kind == "fit"), None)
    inputs: dict[str, Any] = {}
    for spec in input_specs(predictor):
        if spec.kind in ("body_fit", "fitted_body"):
            if fit is None:
                raise InputError(f"{step.name} needs a fitted body: add 'fit' to the steps")
            inputs[spec.key] = str(sdir / fit.folder)
        else:
            inputs[spec.key] = subject.paths[0]
    result, _ = predict_to_folder(predictor.name, inputs, tmp, registry=reg, settings=params)
    metrics = _flat_numbers(result.get("metrics") or {}, "", skip=("seconds",))
    for key, unit in (("volumes_l", "l"), ("fractions", "fraction")):  # a tissue predictor's (hit) per class
        for name, v in (result.get(key) or {}).items():
            if isinstance(v, (int, float, np.integer, np.floating)):
                metrics[f"{_slug(str(name))}_{unit}"] = float(v)
    joints = result.get("joint_centres") or {}
    for name, (a, b) in LENGTHS.items():
        if a in joints and b in joints:
            metrics[f"{name}_mm"] = float(np.linalg.norm(np.asarray(joints[a], float) - np.asarray(joints[b], float)))
    return metrics


def _run_report(subject: Subject, step: Step, sdir: Path, tmp: Path, params: dict[str, Any],
                steps: Sequence[Step]) -> dict[str, Any]:
    from ..fitting.store import load_result
    from ..report import export_report

    study = _study_with_segmentation(subject, sdir, steps)
    fit = next((s for s in steps if s.kind == "fit"), None)
    if fit is not None:
        study.fits.append(load_result(sdir / fit.folder))
    predictions = [sdir / s.folder for s in steps
                   if s.kind == "predict" and (sdir / s.folder / "joints.json").is_file()]  # skeletons
    written = export_report(study, tmp / "report.pdf", html=True, predictions=predictions,
                            identify=bool(params.get("identify", False)))
    return {"report_pdf_bytes": float(Path(written["pdf"]).stat().st_size)}


_RUNNERS = {"segment": _run_segment, "fit": _run_fit, "predict": _run_predict, "report": _run_report}


def _set_threads(step: Step, threads: int) -> None:
    if step.needs_body_model:
        import torch

        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)


def run_step(subject_d: Mapping[str, Any], step_name: str, steps: Sequence[str], out: str,
             params: Mapping[str, Any], subject_fp: str, threads: int = 1,
             *upstream: Mapping[str, Any]) -> dict[str, Any]:
    """The task of one subject and step (runs on a Dask worker, or in-line for a serial run).

    ``upstream`` are the records of the steps this one reads (same order as in ``steps``).
    Never raises for a subject's failure: returns its record, ``status`` ``"done"``,
    ``"failed"`` (``error_type``, ``error``) or ``"skipped"`` (an upstream step did not
    complete). Arguments are plain data so the task travels to any worker.
    """
    t0 = time.perf_counter()
    started = time.time()
    subject = Subject.from_dict(dict(subject_d))
    all_steps = parse_steps(list(steps), check_available=False)
    step = next(s for s in all_steps if s.name == step_name)
    sdir = Path(out) / subject.id
    base = {"format": RECORD_FORMAT, "version": 1, "subject": subject.id, "step": step.name,
            "worker": worker_id(), "started": started}
    bad = [u for u in upstream if u.get("status") != "done"]
    if bad:
        return {**base, "status": "skipped", "error_type": "", "seconds": 0.0,
                "error": f"not run: step {bad[0].get('step')!r} did not complete"}
    fp = step_fingerprint(subject_fp, step, params, [u["digest"] for u in upstream])
    error_file = sdir / f"{step.folder}.error.json"
    try:
        sdir.mkdir(parents=True, exist_ok=True)
        remove_partial_dirs(sdir, step.folder)
        _set_threads(step, threads)
        with atomic_dir(sdir / step.folder) as tmp:
            metrics = _RUNNERS[step.kind](subject, step, sdir, tmp, dict(params), all_steps)
            files = {str(f.relative_to(tmp)): sha256_file(f) for f in sorted(tmp.rglob("*")) if f.is_file()}
            digest = hashlib.sha256(json.dumps([fp, files], sort_keys=True).encode()).hexdigest()
            record = {**base, "status": "done", "error_type": "", "error": "", "fingerprint": fp,
                      "digest": digest, "files": files, "metrics": metrics,
                      "seconds": time.perf_counter() - t0, "finished": time.time()}
            write_text_atomic(tmp / STEP_JSON, json.dumps(record, indent=1, default=float))
        if error_file.exists():
            error_file.unlink()
        return record
    except Exception as e:  # a subject's failure is recorded, never raised
        record = {**base, "status": "failed", "error_type": type(e).__name__, "error": str(e),
                  "seconds": time.perf_counter() - t0, "finished": time.time()}
        try:
            write_text_atomic(error_file, json.dumps({**record, "traceback": traceback.format_exc()}, indent=1))
        except OSError:
            pass
        return record
