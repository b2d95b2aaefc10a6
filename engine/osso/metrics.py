"""The projection of a skeleton onto a DXA grid and how it agrees with the bone mask M_B.

All masks are ``(ny, nx)`` bool on the DXA grid (:func:`engine.dxa.coronal_geometry`: the
orthographic projection along A-P; rows inferior, columns patient Left). Distances are in
pixels and in mm (``spacing_rc`` = (row, column) pixel spacing, mm).

Metrics of thesis section 3.5, for a projection P of the predicted skeleton and M_B:

* ``intersection_ratio`` ∩R = 100 |P ∩ M_B| / |M_B| (%): the share of the bone mask the
  projection covers;
* ``hd_px`` / ``hd_mm``: the directed Hausdorff distance from M_B to P (the largest distance
  of a bone-mask pixel to the nearest projection pixel);

and, because both reward a projection that grows, ``dice`` (2 |P ∩ M_B| / (|P| + |M_B|)),
``inside_percent`` (100 |P ∩ M_B| / |P|, the share of the projection inside M_B) and the
symmetric Hausdorff distance ``hd_sym_px`` / ``hd_sym_mm``. Distances are between pixel
centres (a pixel's distance to a set holding it is 0).
"""
from __future__ import annotations

from typing import Any, Iterable, Sequence

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from ..errors import InputError
from ..geometry import Geometry
from ..mesh import Mesh
from ..mesh_slicing import projected_silhouette

#: agreement values (``resources/labels/osso_agreement.json``; the thesis's colours)
NEITHER, PREDICTION_ONLY, MASK_ONLY, BOTH = 0, 1, 2, 3
#: the label table of the agreement map
AGREEMENT_TABLE = "osso_agreement"


def projection_mask(meshes: Iterable[Mesh], geometry: Geometry, shape: tuple[int, int]) -> NDArray[np.bool_]:
    """``(ny, nx)``: pixels covered by the A-P projection of any of ``meshes`` (world LPS mm)."""
    out = np.zeros(shape, bool)
    for m in meshes:
        out |= projected_silhouette(m.vertices, m.faces, geometry, shape)
    return out


def as_mask2d(a: Any, name: str, shape: tuple[int, int] | None = None) -> NDArray[np.bool_]:
    """``a`` (``(ny, nx)`` or ``(1, ny, nx)``) as a 2-D bool mask; ``InputError`` naming the
    ``name`` when it is not one (or not of ``shape``)."""
    m = np.asarray(a)
    if m.ndim == 3 and m.shape[0] == 1:
        m = m[0]
    if m.ndim != 2 or (shape is not None and m.shape != tuple(shape)):
        want = f" {tuple(shape)}" if shape is not None else ""
        raise InputError(f"the {name} must be a 2-D mask on the DXA grid{want}, got shape {m.shape}")
    return m.astype(bool)


def agreement_classes(prediction: Any, bone_mask: Any) -> NDArray[np.uint8]:
    """``(ny, nx)`` uint8: 1 prediction only (green), 2 bone mask only (orange), 3 both
    (white), 0 neither."""
    p, m = as_mask2d(prediction, "projection"), as_mask2d(bone_mask, "bone mask")
    if p.shape != m.shape:
        raise InputError(f"the projection {p.shape} and the bone mask {m.shape} are on different grids")
    return (p.astype(np.uint8) + 2 * m.astype(np.uint8)).astype(np.uint8)


def _directed_hd(a: NDArray[np.bool_], b: NDArray[np.bool_], spacing_rc: Sequence[float]) -> tuple[float, float]:
    """(pixels, mm): max over pixels of ``a`` of the distance to the nearest pixel of ``b``
    (in pixel units on the grid, and in mm with ``spacing_rc``); 0 when ``a`` is empty, inf
    when only ``b`` is."""
    if not a.any():
        return 0.0, 0.0
    if not b.any():
        return float("inf"), float("inf")
    px = ndimage.distance_transform_edt(~b)
    mm = ndimage.distance_transform_edt(~b, sampling=tuple(float(s) for s in spacing_rc))
    return float(px[a].max()), float(mm[a].max())


def projection_metrics(prediction: Any, bone_mask: Any, spacing_rc: Sequence[float] = (1.0, 1.0)
                       ) -> dict[str, float]:
    """The metrics of the module docstring for a projection ``prediction`` against
    ``bone_mask`` (both ``(ny, nx)`` bool; ``spacing_rc`` (row, column) mm): ∩R, HD (M_B -> P)
    px and mm, Dice, inside share, symmetric HD px and mm, and the pixel counts."""
    p, m = as_mask2d(prediction, "projection"), as_mask2d(bone_mask, "bone mask")
    if p.shape != m.shape:
        raise InputError(f"the projection {p.shape} and the bone mask {m.shape} are on different grids")
    inter = int(np.count_nonzero(p & m))
    n_p, n_m = int(np.count_nonzero(p)), int(np.count_nonzero(m))
    hd_px, hd_mm = _directed_hd(m, p, spacing_rc)
    back_px, back_mm = _directed_hd(p, m, spacing_rc)
    return {"intersection_ratio": 100.0 * inter / n_m if n_m else 100.0,
            "hd_px": hd_px, "hd_mm": hd_mm,
            "dice": 2.0 * inter / (n_p + n_m) if n_p + n_m else 1.0,
            "inside_percent": 100.0 * inter / n_p if n_p else 100.0,
            "hd_sym_px": max(hd_px, back_px), "hd_sym_mm": max(hd_mm, back_mm),
            "projection_px": n_p, "bone_mask_px": n_m, "both_px": inter}


def skeleton_metrics(meshes: Iterable[Mesh], bone_mask: Any, geometry: Geometry) -> dict[str, float]:
    """:func:`projection_metrics` of the A-P projection of ``meshes`` on ``geometry``'s grid."""
    m = as_mask2d(bone_mask, "bone mask")
    sp = np.asarray(geometry.spacing, float)
    return projection_metrics(projection_mask(meshes, geometry, m.shape), m, (sp[1], sp[0]))


def agreement_labelmap(prediction: Any, bone_mask: Any, geometry: Geometry, name: str = "OSSO agreement",
                       provenance: dict[str, Any] | None = None):  # type: ignore[no-untyped-def]
    """The agreement map as a :class:`~engine.labels.LabelMap` ``(1, ny, nx)`` on the DXA
    grid with the ``osso_agreement`` table (green prediction only, orange mask only, white
    both)."""
    from ..labels import LabelMap, LabelTable

    arr = agreement_classes(prediction, bone_mask)
    return LabelMap(arr[None], geometry, LabelTable.named(AGREEMENT_TABLE), name=name,
                    provenance=dict(provenance or {}))
