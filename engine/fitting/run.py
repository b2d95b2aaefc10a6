"""Run the body fit that suits an input: a DXA scan, an MRI volume or a surface mesh.

:func:`fit_input` is what ``intus fit PATH --out DIR [--json]`` and the GUI's fit panel call::

    result = fit_input(path_or_study, progress=..., cancel=...)
    result.save(out_dir)           # fit.json, fit.npz, metrics.json, body.ply, result.json
    print(json.dumps(result.metrics))

* **DXA** (a :class:`~engine.dxa.DxaScan`): the skin mask M_S is the last DXA mask label map
  on the scan's grid in the study (value >= 1, ``LabelTable.named("dxa")``), else
  :func:`engine.segmentation.dxa_masks`; then :func:`~engine.fitting.dxa.fit_dxa` with the
  scan's sex and height.
* **MRI** (a 3-D :class:`~engine.image.Image`): the body mask is the last tissue label map on
  the volume's grid in the study (any label > 0, e.g. from ``segment_mri``), else a
  threshold (smoothing, the first multi-Otsu threshold, the largest component); holes are
  filled (lungs) in 3-D and per axial slice; then
  :func:`~engine.fitting.points.skin_points` -> :func:`~engine.fitting.points.fit_points`
  (supine: table normal anterior; sex from the DICOM header or the study's DXA).
* **mesh** (a :class:`~engine.mesh.Mesh`): :func:`~engine.fitting.mesh.fit_mesh`.

Keyword arguments beyond the named ones are the fit's weights and options (the fields of
:class:`DxaFitOptions`, :class:`PointFitOptions` or :class:`MeshFitOptions`) and a few
per-kind settings (``sex``, ``height_m``, ``landmarks``, ``table_normal``, ``free_form``,
``units``, ``frame``, ``start_pose``); unknown names raise :class:`InputError` listing the
known ones.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage as ndi

from ..dxa import DxaScan
from ..errors import InputError
from ..image import Image, require_grayscale
from ..jobs import CancelToken, Job, Progress, no_progress
from ..labels import LabelMap
from ..mesh import Mesh
from ..study import Study
from .store import BodyFitResult

#: per-kind settings that are not fields of the kind's options dataclass
_EXTRA = {
    "dxa": ("sex", "height_m", "landmarks", "use_study_masks"),
    "mri": ("sex", "table_normal", "use_study_masks", "smoothing_mm", "threshold", "channel"),
    "mesh": ("sex", "free_form", "units", "frame", "start_pose"),
}


def options_class(kind: str) -> type:
    """The options dataclass of a fit kind (``"dxa"``, ``"mri"``, ``"mesh"``): its fields are
    the weights and schedule :func:`fit_input` accepts."""
    if kind == "dxa":
        from .dxa import DxaFitOptions

        return DxaFitOptions
    if kind == "mri":
        from .points import PointFitOptions

        return PointFitOptions
    from .mesh import MeshFitOptions

    return MeshFitOptions


def known_weights(kind: str) -> tuple[str, ...]:
    """The keyword names :func:`fit_input` accepts for ``kind`` (options fields + settings)."""
    if kind not in _EXTRA:
        raise InputError(f"unknown fit kind {kind!r}; known: dxa, mri, mesh")
    return tuple(f.name for f in dataclasses.fields(options_class(kind))) + _EXTRA[kind]


def _split(kind: str, weights: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
    cls = options_class(kind)
    fields = {f.name for f in dataclasses.fields(cls)}
    bad = sorted(set(weights) - fields - set(_EXTRA[kind]))
    if bad:
        raise InputError(f"unknown setting(s) for the {kind} fit: {', '.join(bad)}; "
                         f"known: {', '.join(sorted(known_weights(kind)))}")
    opts = cls(**{k: v for k, v in weights.items() if k in fields})
    return opts, {k: v for k, v in weights.items() if k not in fields}


def _as_progress(progress: Progress | Callable[[float, str], None] | None) -> Progress:
    if progress is None:
        return no_progress()
    return progress if isinstance(progress, Progress) else Progress(progress)


# -- what to fit ----------------------------------------------------------------------------------

def input_kind(obj: Study | DxaScan | Image | Mesh) -> str:
    """The fit for an input: a 3-D volume (or a study with one) -> ``"mri"``; a DXA scan (or a
    study with one and no volume) -> ``"dxa"``; a mesh (or a study with only meshes) -> ``"mesh"``."""
    if isinstance(obj, DxaScan):
        return "dxa"
    if isinstance(obj, Mesh):
        return "mesh"
    if isinstance(obj, Image):
        if obj.is_2d:
            raise InputError(f"{obj.name!r} is a single 2-D image: a DXA fit needs the DXA scan "
                             "(soft-tissue and bone images)")
        return "mri"
    if isinstance(obj, Study):
        if any(not im.is_2d for im in obj.images):
            return "mri"
        if obj.dxa is not None:
            return "dxa"
        if obj.meshes:
            return "mesh"
        raise InputError(f"study {obj.name!r} has no DXA scan, 3-D volume or mesh to fit a body to")
    raise InputError(f"cannot fit a body to a {type(obj).__name__}")


def _pick(items: list[Any], item: str | None, what: str, study: Study) -> Any:
    if item is not None:
        for x in items:
            if x.name == item:
                return x
        raise InputError(f"study {study.name!r} has no {what} named {item!r}; it has: "
                         f"{', '.join(repr(x.name) for x in items) or 'none'}")
    if not items:
        raise InputError(f"study {study.name!r} has no {what} to fit")
    return items[0]


def _same_grid(lab: LabelMap, image: Image) -> bool:
    return lab.shape == image.shape and lab.geometry.isclose(image.geometry)


def study_dxa_mask(study: Study | None, dxa: DxaScan) -> LabelMap | None:
    """The last DXA mask label map (a ``Body`` label) on the scan's grid, if any."""
    if study is None:
        return None
    found = [lab for lab in study.labels if _same_grid(lab, dxa.soft)
             and any(x.name.lower() == "body" for x in lab.table)]
    return found[-1] if found else None


def _study_body_labels(study: Study | None, image: Image) -> LabelMap | None:
    """The last 3-D label map on the volume's grid, if any (a tissue segmentation)."""
    if study is None:
        return None
    found = [lab for lab in study.labels if not lab.shape[0] == 1 and _same_grid(lab, image)]
    return found[-1] if found else None


def _axial_axis(image: Image) -> int:
    """The array axis (of ``[k, j, i]``) closest to the patient's S axis."""
    d = np.abs(np.asarray(image.geometry.direction, float)[2])  # z component of the i, j, k columns
    return 2 - int(np.argmax(d))


def fill_body(mask: NDArray, axial_axis: int = 0) -> NDArray[np.bool_]:
    """Largest connected component of ``mask``, holes filled in 3-D then per axial slice."""
    m = np.asarray(mask, bool)
    lab, n = ndi.label(m)
    if n == 0:
        return m
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    m = lab == int(np.argmax(sizes))
    m = ndi.binary_fill_holes(m)
    m = np.moveaxis(m, axial_axis, 0).copy()
    for z in range(m.shape[0]):
        m[z] = ndi.binary_fill_holes(m[z])
    return np.moveaxis(m, 0, axial_axis)


def body_mask(image: Image, smoothing_mm: float = 2.0, threshold: float | None = None, *,
              channel: str | None = None) -> NDArray[np.bool_]:
    """A body mask of an MRI volume by threshold: Gaussian smoothing (``smoothing_mm``
    sigma), ``threshold`` (default: the first of three multi-Otsu classes, as
    ``segment_mri``), the largest component, holes filled (:func:`fill_body`). A colour
    image needs ``channel`` (``"luminance"``, ``"r"``, ``"g"``, ``"b"``)."""
    image = require_grayscale(image, "the body mask", channel)
    from ..segmentation.mri import _threshold_multiotsu

    a = np.nan_to_num(np.asarray(image.array, np.float32))
    sp = np.asarray(image.geometry.spacing, float)[::-1]  # (k, j, i)
    sm = ndi.gaussian_filter(a, sigma=smoothing_mm / sp) if smoothing_mm > 0 else a
    thr = _threshold_multiotsu(sm) if threshold is None else float(threshold)
    m = sm > thr
    if not m.any():
        raise InputError(f"no body found in {image.name!r}: nothing above the threshold {thr:.4g}")
    return fill_body(m, _axial_axis(image))


def _image_sex(image: Image, study: Study | None) -> str | None:
    md = image.metadata or {}
    for k in ("patient_sex", "sex"):
        if md.get(k) in ("F", "M"):
            return str(md[k])
    if study is not None and study.dxa is not None and study.dxa.sex in ("F", "M"):
        return study.dxa.sex
    return None


# -- the fits -------------------------------------------------------------------------------------

def _fit_dxa(dxa: DxaScan, study: Study | None, opts: Any, extra: dict[str, Any], model: Any,
             progress: Progress, cancel: CancelToken) -> tuple[Any, dict[str, Any]]:
    from .dxa import fit_dxa

    lab = study_dxa_mask(study, dxa) if extra.get("use_study_masks", True) else None
    if lab is not None:
        mask_src = f"study label map {lab.name!r}"
    else:
        from ..segmentation.dxa import dxa_masks

        lab = dxa_masks(dxa, progress=progress.sub(0.0, 0.05), cancel=cancel)
        mask_src = "dxa-osso (computed)"
    skin = lab.array[0] >= 1
    sex = extra.get("sex", dxa.sex if dxa.sex in ("F", "M") else None)
    height = extra.get("height_m", dxa.height_m)
    fit = fit_dxa(skin, dxa.geometry, model, landmarks=extra.get("landmarks"), sex=sex, height_m=height,
                  options=opts, progress=progress.sub(0.05, 1.0), cancel=cancel)
    return fit, {"item": dxa.soft.name, "mask": mask_src, "mask_px": int(skin.sum()), "sex": sex,
                 "height_m": height}


def _fit_mri(image: Image, study: Study | None, opts: Any, extra: dict[str, Any], model: Any,
             progress: Progress, cancel: CancelToken) -> tuple[Any, dict[str, Any]]:
    from .points import fit_points, skin_points

    if image.is_2d:
        raise InputError(f"an MRI body fit needs a 3-D volume; {image.name!r} is 2-D")
    progress(0.0, "body mask")
    lab = _study_body_labels(study, image) if extra.get("use_study_masks", True) else None
    if lab is not None:
        mask = fill_body(lab.array > 0, _axial_axis(image))
        mask_src = f"study label map {lab.name!r}"
    else:
        mask = body_mask(image, float(extra.get("smoothing_mm", 2.0)), extra.get("threshold"),
                         channel=extra.get("channel"))
        mask_src = "threshold"
    cancel.raise_if_cancelled()
    progress(0.05, "skin points")
    pts, nrm = skin_points(mask, image.geometry, max_points=opts.max_points)
    cancel.raise_if_cancelled()
    sex = extra.get("sex", _image_sex(image, study))
    table = tuple(extra.get("table_normal", (0.0, -1.0, 0.0)))
    fit = fit_points(pts, nrm, model, sex=sex, table_normal=table, options=opts,
                     progress=progress.sub(0.1, 1.0), cancel=cancel)
    voxel_ml = float(np.prod(image.geometry.spacing)) / 1000.0
    return fit, {"item": image.name, "mask": mask_src, "mask_ml": float(mask.sum() * voxel_ml),
                 "points": int(len(pts)), "sex": sex, "table_normal": list(table)}


def _fit_mesh(mesh: Mesh, study: Study | None, opts: Any, extra: dict[str, Any], model: Any,
              progress: Progress, cancel: CancelToken) -> tuple[Any, dict[str, Any]]:
    from .mesh import fit_mesh

    sex = extra.get("sex")
    if sex is None and study is not None and study.dxa is not None and study.dxa.sex in ("F", "M"):
        sex = study.dxa.sex
    fit = fit_mesh(mesh, model, sex=sex, free_form=bool(extra.get("free_form", True)),
                   units=extra.get("units", "auto"), frame=extra.get("frame", "lps"),
                   start_pose=extra.get("start_pose", "auto"), options=opts, progress=progress, cancel=cancel)
    return fit, {"item": mesh.name, "vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces)),
                 "sex": sex, "units": extra.get("units", "auto"), "frame": extra.get("frame", "lps")}


def fit_input(study_or_path: Study | DxaScan | Image | Mesh | str | Path, *, kind: str | None = None,
              item: str | None = None, model: Any = None,
              progress: Progress | Callable[[float, str], None] | None = None,
              cancel: CancelToken | None = None, **weights: Any) -> BodyFitResult:
    """Fit the body model (default Anny) to a study, scan, volume, mesh or path.

    ``kind``: ``"dxa"``, ``"mri"`` or ``"mesh"`` (default: :func:`input_kind`); ``item``:
    the name of the study's volume or mesh to fit (default: the first); ``model``: a
    :class:`~engine.body.model.BodyModel`; ``progress``: a :class:`Progress` or a
    ``callback(fraction, message)``; ``weights``: options and settings of the fit (module
    docstring). Returns a :class:`BodyFitResult` (``.metrics``, ``.mesh``, ``.save``).
    """
    progress = _as_progress(progress)
    cancel = cancel or CancelToken()
    label = str(study_or_path)
    obj: Any = study_or_path
    if isinstance(obj, (str, Path)):
        from ..io import open_path

        progress(0.0, f"reading {Path(obj).name}")
        obj = open_path(obj, progress=progress.sub(0.0, 0.05), cancel=cancel)
    elif isinstance(obj, Study):
        label = obj.name
    elif isinstance(obj, DxaScan):
        label = f"DXA scan ({obj.soft.name})"
    elif isinstance(obj, (Image, Mesh)):
        label = obj.name
    k = kind or input_kind(obj)
    if k not in _EXTRA:
        raise InputError(f"unknown fit kind {k!r}; known: dxa, mri, mesh")
    opts, extra = _split(k, weights)
    study = obj if isinstance(obj, Study) else None
    if k == "dxa":
        target = obj.dxa if study is not None else obj
        if not isinstance(target, DxaScan):
            raise InputError(f"{label}: a DXA fit needs a DXA scan (soft-tissue and bone images)")
        run = _fit_dxa
    elif k == "mri":
        target = _pick([im for im in obj.images if not im.is_2d], item, "3-D volume", obj) if study is not None else obj
        if not isinstance(target, Image):
            raise InputError(f"{label}: an MRI fit needs a 3-D image volume, not a {type(target).__name__}")
        run = _fit_mri
    else:
        if study is not None:
            meshes = list(obj.meshes)
            if item is None:  # the outermost surface (skin rather than bones): the largest box
                meshes.sort(key=lambda m: -float(np.linalg.norm(np.ptp(m.vertices, axis=0))) if len(m.vertices) else 0.0)
            target = _pick(meshes, item, "mesh", obj)
        else:
            target = obj
        if not isinstance(target, Mesh):
            raise InputError(f"{label}: a mesh fit needs a surface mesh, not a {type(target).__name__}")
        run = _fit_mesh
    fit, source = run(target, study, opts, extra, model, progress.sub(0.05, 1.0), cancel)
    source = {"input": label, "kind": k, **source}
    from .frame import position_of

    if position_of(target) is not None:  # the fitted body's posture (engine.fitting.frame)
        source["position"] = position_of(target)
    return BodyFitResult.of(fit, source=source)


def fit_job(study_or_path: Study | DxaScan | Image | Mesh | str | Path, *, kind: str | None = None,
            **kwargs: Any) -> Job[BodyFitResult]:
    """:func:`fit_input` as a :class:`~engine.jobs.Job` (progress + cancel) for the GUI."""
    title = {"dxa": "Fit the body to the DXA scan", "mri": "Fit the body to the MRI skin",
             "mesh": "Register the body model to the mesh"}.get(kind or "", "Fit the body model")
    return Job(title, lambda progress, cancel: fit_input(study_or_path, kind=kind, progress=progress,
                                                          cancel=cancel, **kwargs))
