"""The registry over the fit kinds: :func:`load_fit` and :class:`BodyFitResult`.

The fit folder format and the :class:`~engine.fitting.base.BodyFit` every fit is live in
:mod:`.base`; this module knows the kinds (:class:`~engine.fitting.dxa.DxaFit`,
:class:`~engine.fitting.points.PointFit`, :class:`~engine.fitting.mesh.MeshFit`, imported when
a fit is loaded) and adds to a fit folder::

    result.json    written by :meth:`BodyFitResult.save`: input kind, name, source (what was
                   fitted: the item, the skin mask's provenance...) and the unified metrics
                   (what ``intus fit --json`` prints)

:class:`BodyFitResult` wraps a fit and gives ``kind``, JSON-able ``metrics`` (``flagged`` +
``reason`` for every kind) and ``mesh``. This module imports neither torch nor the fit
modules at import time (the study imports it); loading a fit does.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..atomic import write_text_atomic
from ..errors import InputError
from ..kinds import FIT_KINDS, canonical
from ..mesh import Mesh
from .base import FIT_JSON, FIT_NPZ, METRICS_JSON, BodyFit, fit_kind, read_fit_folder, write_fit_folder  # noqa: F401

RESULT_JSON = "result.json"

#: input kinds of :class:`BodyFitResult` (the fit's own kind)
KINDS = FIT_KINDS


def load_fit(folder: str | Path) -> BodyFit:
    """The :class:`DxaFit`, :class:`PointFit` or :class:`MeshFit` saved in ``folder``."""
    kind = fit_kind(folder)
    if kind == "dxa":
        from .dxa import DxaFit

        return DxaFit.load(folder)
    if kind == "mri":
        from .points import PointFit

        return PointFit.load(folder)
    from .mesh import MeshFit

    return MeshFit.load(folder)


def _kind_of_fit(fit: Any) -> str:
    if not isinstance(fit, BodyFit) or fit.kind not in KINDS:
        raise InputError(f"not a body fit: {type(fit).__name__}")
    return fit.kind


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
    fit: BodyFit
    name: str = "body fit"
    source: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.kind = canonical(self.kind, KINDS)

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
        kind = canonical(rec.get("kind") or fit.kind, KINDS)
        if kind != fit.kind:
            raise InputError(f"result.json says {kind!r} but fit.json holds a {fit.kind!r} fit", folder)
        return cls.of(fit, rec.get("name"), rec.get("source"))


def load_result(folder: str | Path) -> BodyFitResult:
    """:meth:`BodyFitResult.load`."""
    return BodyFitResult.load(folder)
