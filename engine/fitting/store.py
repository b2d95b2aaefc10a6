"""Fitted bodies on disk, and one small interface over the three kinds of fit.

A fit folder holds (every file written atomically, ``fit.json`` last)::

    fit.json       parameters: kind, model, shape {name: value}, transform, translation_mm, ...
    fit.npz        arrays: pose (J, 3), vertices (N, 3), joints (J, 3), faces (F, 3), ...
    metrics.json   the fit's own metrics
    body.ply       the fitted body (LPS mm); some fits add more meshes (``skin_tight.ply``)
    result.json    written by :meth:`BodyFitResult.save`: input kind, name, source and the
                   unified metrics (what ``intus fit --json`` prints)

:class:`BodyFitResult` wraps a :class:`~engine.fitting.dxa.DxaFit`,
:class:`~engine.fitting.points.PointFit` or :class:`~engine.fitting.mesh.MeshFit` (their own
``save``/``load`` write and read the folder) and gives ``kind``, JSON-able ``metrics``
(``flagged`` + ``reason`` for every kind) and ``mesh``. This module imports neither torch
nor the fit modules at import time (the study imports it); loading a fit does.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from ..atomic import write_text_atomic, write_with
from ..errors import InputError
from ..mesh import Mesh

FIT_JSON = "fit.json"
FIT_NPZ = "fit.npz"
METRICS_JSON = "metrics.json"
RESULT_JSON = "result.json"

#: input kinds of :class:`BodyFitResult` and the ``fit.json`` kind of the fit behind each
KINDS = {"dxa": "dxa", "mri": "points", "mesh": "mesh"}


# -- the fit folder (shared by DxaFit, PointFit and MeshFit) ------------------------------------

def write_fit_folder(folder: str | Path, params: dict[str, Any], arrays: dict[str, NDArray],
                     meshes: dict[str, Mesh], metrics: dict[str, Any]) -> Path:
    """Write a fit folder: ``fit.npz`` (``arrays``), ``NAME`` for each mesh of ``meshes``
    (``{"body.ply": mesh}``), ``metrics.json``, then ``fit.json`` (``params``). Atomic per file."""
    from ..io.mesh import write_mesh

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)

    def npz(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)

    write_with(folder / FIT_NPZ, npz)
    for name, mesh in meshes.items():
        write_mesh(mesh, folder / name)
    write_text_atomic(folder / METRICS_JSON, json.dumps(metrics, indent=2))
    write_text_atomic(folder / FIT_JSON, json.dumps(params, indent=2))
    return folder


def base_params(fit: Any, kind: str) -> dict[str, Any]:
    """The ``fit.json`` entries every body fit has (:class:`BodyFit`), under ``kind``."""
    return {"kind": kind, "model": fit.model_name, "shape": fit.shape, "transform": fit.transform.to_dict(),
            "translation_mm": fit.translation_mm.tolist(), "flagged": fit.flagged, "reason": fit.reason}


def base_arrays(fit: Any) -> dict[str, NDArray]:
    """The ``fit.npz`` arrays every body fit has: pose, vertices, joints, faces."""
    return dict(pose=fit.pose, vertices=fit.vertices, joints=fit.joints, faces=fit.faces)


def base_fields(params: dict[str, Any], arrays: dict[str, NDArray]) -> dict[str, Any]:
    """Keyword arguments of a fit's constructor read back from :func:`base_params` /
    :func:`base_arrays` (``flagged`` / ``reason`` are left to each kind)."""
    from ..body.model import WorldTransform

    return dict(model_name=params["model"], shape={k: float(v) for k, v in params["shape"].items()},
                pose=arrays["pose"], translation_mm=np.asarray(params["translation_mm"], float),
                transform=WorldTransform.from_dict(params["transform"]), vertices=arrays["vertices"],
                joints=arrays["joints"], faces=arrays["faces"].astype(np.int64))


def read_fit_folder(folder: str | Path, what: str) -> tuple[dict[str, Any], dict[str, NDArray], dict[str, Any]]:
    """(params, arrays, metrics) of a fit folder; :class:`InputError` naming ``what`` (e.g.
    "the DXA fit") and the folder when a file is missing or unreadable."""
    folder = Path(folder)
    try:
        params = json.loads((folder / FIT_JSON).read_text())
        metrics = json.loads((folder / METRICS_JSON).read_text())
        with np.load(folder / FIT_NPZ, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(f"cannot read {what} ({exc})", folder) from exc
    return params, arrays, metrics


def fit_kind(folder: str | Path) -> str:
    """The ``fit.json`` kind (``dxa``, ``points``, ``mesh``) of a fit folder."""
    p = Path(folder) / FIT_JSON
    try:
        return str(json.loads(p.read_text())["kind"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"not a body-fit folder ({exc})", Path(folder)) from exc


def load_fit(folder: str | Path) -> Any:
    """The :class:`DxaFit`, :class:`PointFit` or :class:`MeshFit` saved in ``folder``."""
    kind = fit_kind(folder)
    if kind == "dxa":
        from .dxa import DxaFit

        return DxaFit.load(folder)
    if kind == "points":
        from .points import PointFit

        return PointFit.load(folder)
    if kind == "mesh":
        from .mesh import MeshFit

        return MeshFit.load(folder)
    raise InputError(f"unknown body-fit kind {kind!r} in fit.json", Path(folder))


# -- one interface over the fits ----------------------------------------------------------------

@runtime_checkable
class BodyFit(Protocol):
    """What every fit offers: the fitted model's parameters and surface (LPS mm), ``metrics``,
    ``flagged`` / ``reason``, ``mesh()`` and ``save(folder)``."""

    model_name: str
    shape: dict[str, float]
    pose: NDArray[np.float64]
    translation_mm: NDArray[np.float64]
    vertices: NDArray[np.float64]
    joints: NDArray[np.float64]
    faces: NDArray[np.int64]
    flagged: bool
    reason: str
    metrics: dict[str, Any]

    def mesh(self, name: str = ...) -> Mesh: ...

    def save(self, folder: str | Path) -> None: ...


def _kind_of_fit(fit: Any) -> str:
    name = type(fit).__name__
    kinds = {"DxaFit": "dxa", "PointFit": "mri", "MeshFit": "mesh"}
    if name not in kinds:
        raise InputError(f"not a body fit: {name}")
    return kinds[name]


#: headline metrics per kind, first in the unified dict (the rest follow as the fit has them)
_HEADLINE = {
    "dxa": ("iou", "boundary_mm"),
    "mri": ("mean_mm", "p95_mm", "volume_diff_pct"),
    "mesh": ("mean_mm", "p95_mm", "fit_to_scan_mean_mm", "fit_to_scan_p95_mm", "volume_diff_pct"),
}


@dataclass
class BodyFitResult:
    """A fitted body of any kind, as the CLI, the GUI and the study use it.

    ``kind``: the input that was fitted (``"dxa"``, ``"mri"`` or ``"mesh"``); ``fit``: the
    fit object (:class:`DxaFit`, :class:`PointFit`, :class:`MeshFit`); ``name``: its name in
    a study; ``source``: a JSON-able description of what was fitted (item, mask, points...).
    """

    kind: str
    fit: Any
    name: str = "body fit"
    source: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise InputError(f"unknown body-fit kind {self.kind!r}; known: {', '.join(KINDS)}")

    @classmethod
    def of(cls, fit: Any, name: str | None = None, source: dict[str, Any] | None = None) -> "BodyFitResult":
        """Wrap a fit object (its kind from its class)."""
        kind = _kind_of_fit(fit)
        default = {"dxa": "DXA body fit", "mri": "MRI body fit", "mesh": "mesh body fit"}[kind]
        return cls(kind, fit, name or default, dict(source or {}))

    # -- what every fit offers ----------------------------------------------------------------
    @property
    def flagged(self) -> bool:
        return bool(getattr(self.fit, "flagged", False))

    @property
    def reason(self) -> str:
        return str(getattr(self.fit, "reason", ""))

    @property
    def metrics(self) -> dict[str, Any]:
        """JSON-able metrics: ``kind``, ``flagged``, ``reason``, then the kind's headline
        metrics (DXA: ``iou``, ``boundary_mm``; MRI: ``mean_mm``, ``p95_mm`` point-to-surface,
        ``volume_diff_pct``; mesh: ``mean_mm``/``p95_mm`` scan -> fit and
        ``fit_to_scan_mean_mm``/``_p95_mm``, ``volume_diff_pct``), then the rest of the
        fit's metrics and ``model``/``shape``. Non-finite numbers become ``None``."""
        from ..segmentation.provenance import jsonable

        own = dict(self.fit.metrics)
        if self.kind == "dxa":
            own["iou"] = float(self.fit.iou)
        out: dict[str, Any] = {"kind": self.kind, "flagged": self.flagged, "reason": self.reason}
        for k in _HEADLINE[self.kind]:
            if k in own:
                out[k] = own.pop(k)
        out.update(own)
        out["model"] = self.fit.model_name
        out["shape"] = dict(self.fit.shape)
        return jsonable(out)

    @property
    def mesh(self) -> Mesh:
        """The fitted body model's surface (LPS mm, the model's topology)."""
        return self.fit.mesh(self.name)

    @property
    def shape(self) -> dict[str, float]:
        return self.fit.shape

    # -- persistence --------------------------------------------------------------------------
    def save(self, folder: str | Path) -> Path:
        """The fit's own files (``fit.json``, ``fit.npz``, ``metrics.json``, ``body.ply``...)
        then ``result.json`` (kind, name, source, unified metrics); every write atomic."""
        from ..segmentation.provenance import jsonable

        folder = Path(folder)
        self.fit.save(folder)
        rec = {"format": "intus-body-fit", "version": 1, "kind": self.kind, "name": self.name,
               "source": jsonable(self.source), "metrics": self.metrics}
        write_text_atomic(folder / RESULT_JSON, json.dumps(rec, indent=2))
        return folder

    @classmethod
    def load(cls, folder: str | Path) -> "BodyFitResult":
        """Read a folder written by :meth:`save` (or a bare fit folder written by a fit's own
        ``save``: then name and source are defaults)."""
        folder = Path(folder)
        if not folder.is_dir():
            raise InputError("no body-fit folder here", folder)
        fit = load_fit(folder)
        rec: dict[str, Any] = {}
        if (folder / RESULT_JSON).is_file():
            try:
                rec = json.loads((folder / RESULT_JSON).read_text())
            except (OSError, ValueError) as exc:
                raise InputError(f"cannot read the body-fit record ({exc})", folder / RESULT_JSON) from exc
        kind = rec.get("kind") or _kind_of_fit(fit)
        if KINDS.get(kind) != fit_kind(folder):
            raise InputError(f"result.json says {kind!r} but fit.json holds a {fit_kind(folder)!r} fit", folder)
        res = cls.of(fit, rec.get("name"), rec.get("source"))
        res.kind = kind
        return res


def load_result(folder: str | Path) -> BodyFitResult:
    """:meth:`BodyFitResult.load`."""
    return BodyFitResult.load(folder)
