"""What every fitted body is (:class:`BodyFit`), and the fit folder it is saved as.

A fit folder holds (every file written atomically, ``fit.json`` last)::

    fit.json       parameters: kind, model, shape {name: value}, transform, translation_mm, ...
    fit.npz        arrays: pose (J, 3), vertices (N, 3), joints (J, 3), faces (F, 3), ...
    metrics.json   the fit's own metrics
    body.ply       the fitted body (LPS mm); some fits add more meshes (``skin_tight.ply``)

``kind`` is one of :data:`engine.kinds.FIT_KINDS` (``"dxa"``, ``"mri"``, ``"mesh"``); folders
written before the vocabulary was unified say ``"points"`` for an MRI fit and are read as
``"mri"``. This module knows no fit kind's class (:mod:`.store` is the registry over them)
and imports neither torch nor the fit modules.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from ..atomic import write_text_atomic, write_with
from ..errors import InputError
from ..kinds import FIT_KINDS, canonical
from ..mesh import Mesh

if TYPE_CHECKING:
    from ..body.model import WorldTransform

FIT_JSON = "fit.json"
FIT_NPZ = "fit.npz"
METRICS_JSON = "metrics.json"


@dataclass
class BodyFit:
    """A body model fitted to a scan; geometry in world LPS mm.

    The fields every fit has: ``model_name`` (``"anny"``), ``shape`` (phenotype name ->
    value), ``pose`` (J, 3) axis-angle in the model's native axes, ``translation_mm`` (3,)
    world translation added after ``transform`` (the model's placement), ``vertices`` (N, 3)
    the fitted surface, ``joints`` (J, 3), ``faces`` (F, 3) the model's triangles; then
    ``flagged`` / ``reason`` (a fit that did not match, and why) and ``metrics``. ``kind``
    (class attribute) is what it was fitted to: ``"dxa"``, ``"mri"`` or ``"mesh"``. The
    kinds add their own fields (:class:`~engine.fitting.dxa.DxaFit`,
    :class:`~engine.fitting.points.PointFit`, :class:`~engine.fitting.mesh.MeshFit`).
    """

    kind: ClassVar[str] = ""

    model_name: str
    shape: dict[str, float]
    pose: NDArray[np.float64]
    translation_mm: NDArray[np.float64]
    transform: "WorldTransform"
    vertices: NDArray[np.float64]
    joints: NDArray[np.float64]
    faces: NDArray[np.int64]
    flagged: bool = False
    reason: str = ""
    metrics: dict[str, Any] = field(default_factory=dict)

    def mesh(self, name: str = "body fit") -> Mesh:
        """The fitted surface as a mesh (LPS mm, the model's topology)."""
        return Mesh(self.vertices, self.faces, name=name)

    def save(self, folder: str | Path) -> None:  # pragma: no cover - every kind has its own
        raise NotImplementedError

    # -- the shared part of the folder ------------------------------------------------------
    def base_params(self) -> dict[str, Any]:
        """The ``fit.json`` entries every body fit has, under its ``kind``."""
        return {"kind": self.kind, "model": self.model_name, "shape": self.shape,
                "transform": self.transform.to_dict(), "translation_mm": np.asarray(self.translation_mm).tolist(),
                "flagged": self.flagged, "reason": self.reason}

    def base_arrays(self) -> dict[str, NDArray]:
        """The ``fit.npz`` arrays every body fit has: pose, vertices, joints, faces."""
        return dict(pose=self.pose, vertices=self.vertices, joints=self.joints, faces=self.faces)

    @staticmethod
    def base_fields(params: dict[str, Any], arrays: dict[str, NDArray]) -> dict[str, Any]:
        """Keyword arguments of a fit's constructor read back from :meth:`base_params` /
        :meth:`base_arrays` (``flagged``, ``reason`` included, defaulting to a good fit)."""
        from ..body.model import WorldTransform

        return dict(model_name=params["model"], shape={k: float(v) for k, v in params["shape"].items()},
                    pose=arrays["pose"], translation_mm=np.asarray(params["translation_mm"], float),
                    transform=WorldTransform.from_dict(params["transform"]), vertices=arrays["vertices"],
                    joints=arrays["joints"], faces=arrays["faces"].astype(np.int64),
                    flagged=bool(params.get("flagged", False)), reason=str(params.get("reason", "")))


def fit_landmarks(fit: BodyFit) -> dict[str, NDArray[np.float64]]:
    """The fitted body's landmark joints (the body model's ``landmarks``: pelvis, hips, knees,
    ...) at the fit: ``{name: (3,) world LPS mm}`` from ``fit.joints``. ``ModelError`` for a
    body model other than Anny; ``InputError`` when the fit does not carry the model's joints."""
    from ..errors import ModelError

    if fit.model_name != "anny":
        raise ModelError(f"landmarks are known for the Anny body model, not {fit.model_name!r}")
    from ..body.anny_model import anny_model

    model = anny_model()
    joints = np.asarray(fit.joints, float)
    if joints.shape != (model.num_joints, 3):
        raise InputError(f"this fit carries {len(joints)} joints, not the body model's {model.num_joints}: "
                         "fit the body again to export its landmarks")
    return {name: joints[i].copy() for name, i in model.landmarks.items()}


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
    """The kind (``"dxa"``, ``"mri"``, ``"mesh"``) of the fit in a folder (old names read as
    these)."""
    p = Path(folder) / FIT_JSON
    try:
        kind = str(json.loads(p.read_text())["kind"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"not a body-fit folder ({exc})", Path(folder)) from exc
    try:
        return canonical(kind, FIT_KINDS)
    except InputError:
        raise InputError(f"unknown body-fit kind {kind!r} in fit.json", Path(folder)) from None
