"""Automatic segmentation: DXA masks (OSSO), MRI tissues (classical), nnU-Net models.

Every method is a plain function returning a :class:`~engine.labels.LabelMap` with a
provenance dict (method, parameters, measured values, warnings, version, time), and has
a :class:`~engine.jobs.Job` factory. :data:`METHODS` registers them by name for
``intus segment PATH --out LABELS [--method NAME]``; :func:`segment` picks one by input
kind (a DXA scan -> ``dxa-osso``, a 3-D volume -> ``mri-classic``).
"""
from __future__ import annotations

import inspect
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from ..dxa import DxaScan
from ..errors import InputError
from ..image import Image
from ..jobs import CancelToken, Job, Progress, no_progress
from ..labels import LabelMap
from ..study import Study
from .dxa import dxa_masks, dxa_masks_job
from .mri import MriSegParams, segment_mri, segment_mri_job
from .nnunet import NnunetModel, label_table_from_dataset, load_model_folder, nnunet_job, predict_nnunet
from .provenance import make_provenance

__all__ = [
    "METHODS", "SegmentationMethod", "segment", "segment_job", "default_method", "resolve_input",
    "dxa_masks", "dxa_masks_job", "MriSegParams", "segment_mri", "segment_mri_job",
    "NnunetModel", "label_table_from_dataset", "load_model_folder", "predict_nnunet", "nnunet_job",
    "make_provenance",
]


@dataclass(frozen=True)
class SegmentationMethod:
    """A registered method: ``run(input, progress, cancel, params) -> LabelMap``.

    ``input_kind`` (:mod:`engine.kinds`) is ``"dxa"`` (a :class:`DxaScan`), ``"mri"`` (a 3-D
    :class:`Image`) or ``"image"`` (any :class:`Image`).
    """

    name: str
    title: str
    input_kind: str
    run: Callable[[Any, Progress, CancelToken, dict[str, Any]], LabelMap]
    parameters: tuple[str, ...] = ()


def _check_params(method: str, params: dict[str, Any], allowed: tuple[str, ...]) -> None:
    bad = sorted(set(params) - set(allowed))
    if bad:
        raise InputError(f"unknown parameter(s) for {method}: {', '.join(bad)}; "
                         f"known: {', '.join(sorted(allowed))}")


_DXA_PARAMS = tuple(p for p in inspect.signature(dxa_masks).parameters
                    if p not in ("dxa", "progress", "cancel"))
_MRI_PARAMS = tuple(f for f in MriSegParams.__dataclass_fields__)
_NNUNET_PARAMS = tuple(p for p in inspect.signature(predict_nnunet).parameters
                       if p not in ("image", "progress", "cancel"))


def _run_dxa(dxa: DxaScan, progress: Progress, cancel: CancelToken, params: dict[str, Any]) -> LabelMap:
    _check_params("dxa-osso", params, _DXA_PARAMS)
    return dxa_masks(dxa, progress=progress, cancel=cancel, **params)


def _run_mri(image: Image, progress: Progress, cancel: CancelToken, params: dict[str, Any]) -> LabelMap:
    return segment_mri(image, MriSegParams.from_dict(params), progress, cancel)


def _run_nnunet(image: Image, progress: Progress, cancel: CancelToken, params: dict[str, Any]) -> LabelMap:
    _check_params("nnunet", params, _NNUNET_PARAMS)
    p = dict(params)
    folder = p.pop("model_folder", None)
    if folder is None:
        raise InputError("the nnunet method needs model_folder=PATH (an nnU-Net v2 model folder)")
    return predict_nnunet(image, folder, progress=progress, cancel=cancel, **p)


METHODS: dict[str, SegmentationMethod] = {
    "dxa-osso": SegmentationMethod("dxa-osso", "DXA skin and bone masks (OSSO)", "dxa", _run_dxa,
                                   _DXA_PARAMS),
    "mri-classic": SegmentationMethod("mri-classic", "T1 MRI tissues: N4, fuzzy c-means, fascia split",
                                      "mri", _run_mri, _MRI_PARAMS),
    "nnunet": SegmentationMethod("nnunet", "nnU-Net v2 model folder (optional nnunetv2)", "image",
                                 _run_nnunet, _NNUNET_PARAMS),
}


def _as_study(obj: Any) -> Any:
    if isinstance(obj, (str, Path)):
        from ..io import open_path

        return open_path(obj)
    return obj


def default_method(obj: Study | DxaScan | Image) -> str:
    """The method for an input: a 3-D volume (or a study with one) -> ``mri-classic``,
    a DXA scan (or a study with one and no volume) -> ``dxa-osso``."""
    if isinstance(obj, DxaScan):
        return "dxa-osso"
    if isinstance(obj, Image):
        if obj.is_2d:
            raise InputError(f"{obj.name!r} is a single 2-D image: DXA masks need a soft-tissue and "
                             "a bone image; give the DXA scan, or choose --method nnunet")
        return "mri-classic"
    if isinstance(obj, Study):
        if any(not im.is_2d for im in obj.images):
            return "mri-classic"
        if obj.dxa is not None:
            return "dxa-osso"
        raise InputError(f"study {obj.name!r} has neither a 3-D volume nor a DXA scan to segment")
    raise InputError(f"cannot segment a {type(obj).__name__}")


def resolve_input(obj: Study | DxaScan | Image, method: str) -> DxaScan | Image:
    """The item of ``obj`` that ``method`` segments (a study's DXA scan or first 3-D volume)."""
    m = METHODS[method]
    if isinstance(obj, Study):
        if m.input_kind == "dxa":
            if obj.dxa is None:
                raise InputError(f"study {obj.name!r} has no DXA scan for {method}")
            return obj.dxa
        vols = [im for im in obj.images if not im.is_2d]
        if m.input_kind == "mri" and not vols:
            raise InputError(f"study {obj.name!r} has no 3-D volume for {method}")
        pick = vols or obj.images
        if not pick:
            raise InputError(f"study {obj.name!r} has no image for {method}")
        return pick[0]
    if m.input_kind == "dxa" and not isinstance(obj, DxaScan):
        raise InputError(f"{method} needs a DXA scan (soft-tissue and bone images)")
    if m.input_kind in ("mri", "image") and not isinstance(obj, Image):
        raise InputError(f"{method} needs an image volume, not a {type(obj).__name__}")
    if m.input_kind == "mri" and obj.is_2d:  # type: ignore[union-attr]
        raise InputError(f"{method} needs a 3-D volume; {obj.name!r} is 2-D")  # type: ignore[union-attr]
    return obj


def segment(study_or_image: Study | DxaScan | Image | str | Path, method: str | None = None,
            progress: Progress | None = None, cancel: CancelToken | None = None,
            **params: Any) -> LabelMap:
    """Segment a study, DXA scan, image or path with ``method`` (default by input kind).

    ``params`` are the method's parameters (see ``METHODS[name].parameters``); unknown
    names raise :class:`InputError`. The label map lies on the input's grid.
    """
    obj = _as_study(study_or_image)
    name = method or default_method(obj)
    if name not in METHODS:
        raise InputError(f"unknown segmentation method {name!r}; known: {', '.join(METHODS)}")
    item = resolve_input(obj, name)
    return METHODS[name].run(item, progress or no_progress(), cancel or CancelToken(), params)


def segment_job(study_or_image: Study | DxaScan | Image | str | Path, method: str | None = None,
                **params: Any) -> Job[LabelMap]:
    """A :class:`~engine.jobs.Job` running :func:`segment` with these arguments."""
    title = METHODS[method].title if method in METHODS else "segmentation"
    return Job(title, lambda progress, cancel: segment(study_or_image, method, progress, cancel, **params))
