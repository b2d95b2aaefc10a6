"""Readers and writers. :func:`open_path` turns any supported path into a :class:`Study`.

Supported: Intus study folders (``study.json``), DICOM files and folders (series listed,
DXA pairs and two-frame DXA recognised), NIfTI (``.nii``, ``.nii.gz``), PNG/TIFF images
(with a pixel spacing), meshes (PLY, OBJ, STL), label maps (NRRD, Slicer ``.seg.nrrd``).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from ..errors import InputError
from ..jobs import CancelToken, Progress, no_progress
from ..study import Study, is_study_folder

NIFTI_SUFFIXES = (".nii", ".nii.gz")
RASTER_SUFFIXES = (".png", ".tif", ".tiff")
MESH_SUFFIXES = (".ply", ".obj", ".stl")
LABEL_SUFFIXES = (".nrrd", ".seg.nrrd")


def kind_of(path: str | Path) -> str:
    """``"study"``, ``"dicom"``, ``"nifti"``, ``"raster"``, ``"mesh"`` or ``"labels"`` (NRRD)."""
    p = Path(path)
    if not p.exists():
        raise InputError("no such file or folder", p)
    if is_study_folder(p):
        return "study"
    if p.is_dir():
        return "dicom"
    name = p.name.lower()
    if name.endswith(NIFTI_SUFFIXES):
        return "nifti"
    if name.endswith(RASTER_SUFFIXES):
        return "raster"
    if name.endswith(MESH_SUFFIXES):
        return "mesh"
    if name.endswith(LABEL_SUFFIXES):
        return "labels"
    return "dicom"


def open_path(path: str | Path, *, series_uid: str | None = None,
              spacing: tuple[float, float] | None = None,
              progress: Progress | None = None, cancel: CancelToken | None = None,
              scanned: list | None = None) -> Study:
    """Load ``path`` as a study.

    ``series_uid`` picks one series of a DICOM folder holding several (default: the
    largest); ``scanned``: the folder's series as :func:`.dicom.scan` returned them (when
    the caller scanned it already, e.g. to let the user choose: it is not scanned again);
    ``spacing`` (row, column mm) is needed for PNG/TIFF images, and gives the
    pixel spacing of DICOM images and DXA scans whose file has none
    (:func:`.spacing.apply_pixel_spacing`; an error for files that state theirs).
    """
    progress = progress or no_progress()
    cancel = cancel or CancelToken()
    p = Path(path)
    kind = kind_of(p)
    if kind == "study":
        st = Study.load(p)
        if spacing is not None:
            from .spacing import apply_pixel_spacing

            apply_pixel_spacing(st, spacing)
        return st
    st = Study(name=p.name.split(".")[0] or "study", root=None)
    if kind == "nifti":
        from .nifti import read_image

        st.images.append(read_image(p))
    elif kind == "raster":
        from .raster import read_raster

        if spacing is None:
            raise InputError("a PNG/TIFF image needs a pixel spacing (row, column in mm)", p)
        st.images.append(read_raster(p, spacing))
    elif kind == "mesh":
        from .mesh import read_mesh

        st.meshes.append(read_mesh(p))
    elif kind == "labels":
        from .labels import read_labels_any

        st.labels.append(read_labels_any(p))
    else:
        from . import dicom

        series = scanned if scanned is not None else dicom.scan(p, progress=progress.sub(0, 0.3), cancel=cancel)
        _add_dicom(st, series, series_uid, progress.sub(0.3, 1.0), cancel)
    if kind in ("nifti", "raster"):
        st.warnings.extend(st.images[-1].metadata.get("warnings", []))
    if spacing is not None and kind != "raster":
        from .spacing import apply_pixel_spacing

        apply_pixel_spacing(st, spacing)
    progress(1.0, "loaded")
    return st


def _add_dicom(st: Study, series: list, series_uid: str | None, progress: Progress | None = None,
               cancel: CancelToken | None = None) -> None:
    """Load one series (or the DXA scan) of scanned ``series`` into ``st``."""
    from . import dicom

    loaded = dicom.load(series, series_uid=series_uid, progress=progress, cancel=cancel)
    if isinstance(loaded, dicom.DxaScan):
        st.dxa = loaded
    else:
        st.images.append(loaded)
    st.warnings.extend(loaded.metadata.get("warnings", []))


def info(path: str | Path, *, series_uid: str | None = None,
         spacing: tuple[float, float] | None = None) -> dict[str, Any]:
    """Facts about ``path`` for ``intus info``: kind, shape, spacing, origin, direction,
    value range, and the DICOM series found (with descriptions)."""
    p = Path(path)
    kind = kind_of(p)
    out: dict[str, Any] = {"path": str(p)}
    series_list: list[dict[str, Any]] = []
    if kind == "dicom":
        from . import dicom

        series = dicom.scan(p)
        series_list = [s.summary() for s in series]
        st = Study(name=p.name)
        _add_dicom(st, series, series_uid)
        if spacing is not None:
            from .spacing import apply_pixel_spacing

            apply_pixel_spacing(st, spacing)
    else:
        st = open_path(p, spacing=spacing)
    if st.images:
        img = st.images[0]
        out["kind"] = "volume"
    elif st.dxa is not None:
        img = st.dxa.soft
        out["kind"] = "dxa"
        out["sex"], out["height_m"], out["weight_kg"] = st.dxa.sex, st.dxa.height_m, st.dxa.weight_kg
        out["bone_value_range"] = list(st.dxa.bone.value_range())
    elif st.labels:
        img = st.labels[0]
        out["kind"] = "labels"
        out["labels"] = [{"value": l.value, "name": l.name} for l in img.table]
    elif st.meshes:
        m = st.meshes[0]
        out.update(kind="mesh", vertices=len(m.vertices), faces=len(m.faces),
                   bounds=m.bounds().tolist())
        return out
    else:
        raise InputError("nothing to show: no image, DXA scan or mesh found", p)
    g = img.geometry
    out.update(
        shape=list(img.shape[::-1]) if img.shape[0] > 1 else [img.shape[2], img.shape[1]],
        array_shape=list(img.shape),
        spacing=g.spacing.tolist(),
        origin=g.origin.tolist(),
        direction=g.direction.tolist(),
        value_range=[float(img.array.min()), float(img.array.max())] if img.array.size else [0.0, 0.0],
        modality=getattr(img, "modality", ""),
    )
    if kind == "study":
        out["kind"] = "study"
        out["study"] = {"name": st.name, "images": [i.name for i in st.images],
                        "labels": [l.name for l in st.labels], "meshes": [m.name for m in st.meshes],
                        "dxa": st.dxa is not None}
    from .spacing import assumed_spacing_items

    if assumed_spacing_items(st):
        out["spacing_assumed"] = True
    if series_list:
        out["series"] = series_list
    if st.warnings:
        out["warnings"] = st.warnings
    return out
