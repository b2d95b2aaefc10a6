"""Whole-body DXA regions from a fitted body, and the vendor-style region table.

Regions (arms, legs left/right, trunk, head) come from the fitted body's parts projected on
the DXA: every vertex of the fitted body carries the body model's part label
(:attr:`engine.body.model.BodyModel.part_labels`), the vertices are projected A-P on the
scan's grid (:func:`engine.fitting.silhouette.project_np`), and each pixel of the skin mask
M_S takes the region of the nearest projected vertex (in the image plane). Parts map to
regions as: head = head + neck; trunk = torso + pelvis; arm = upper arm + forearm + hand;
leg = thigh + shank + foot (``.L`` / ``.R`` = the patient's left / right).

The nearest-vertex labels are smoothed (each region's indicator blurred with a Gaussian of
``SMOOTH_PX`` pixels, then the largest wins) so the region lines follow the body's joints
rather than single vertices.

Android and gynoid (the GE Lunar definitions, from the fitted body's joints projected on the
scan): the pelvis line (the iliac crests) is the row midway between the model's ``pelvis``
(root, at the hip joints' level) and ``spine`` (lumbar) joints, the neck line the row of its
``neck`` joint; android = the trunk pixels from the pelvis line up by 20 % of the
pelvis-to-neck distance; gynoid = the trunk and leg pixels in a band that starts 1.5 android
heights below the pelvis line and is 2 android heights tall.

Per region: area (cm², skin-mask pixels x pixel area), bone area (cm², bone-mask M_B
pixels), and where the scan carries calibrated areal densities (``units`` ``g/cm^2`` in the
scan's metadata, as the phantom and demo DXA do) BMC (g: the bone-mineral areal density
summed over the region's bone pixels x pixel area), BMD (g/cm²: BMC / bone area) and
soft-tissue mass (g: the soft-tissue areal density summed over the region's pixels x pixel
area).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.spatial import cKDTree

from ..dxa import DxaScan

#: region names (value = index + 1 in the region map)
REGIONS = ("Head", "Trunk", "Arm L", "Arm R", "Leg L", "Leg R")
#: extra (overlapping) regions, not in the region map
EXTRA_REGIONS = ("Android", "Gynoid")
#: Gaussian smoothing (pixels) of the region labels
SMOOTH_PX = 2.0

_PART_REGION = {"head": "Head", "neck": "Head", "torso": "Trunk", "pelvis": "Trunk"}
for _s in ("L", "R"):
    for _p in ("upper_arm", "forearm", "hand"):
        _PART_REGION[f"{_p}.{_s}"] = f"Arm {_s}"
    for _p in ("thigh", "shank", "foot"):
        _PART_REGION[f"{_p}.{_s}"] = f"Leg {_s}"


def calibrated(dxa: DxaScan) -> bool:
    """Whether the scan's images are areal densities in g/cm² (soft tissue, bone mineral)."""
    for md in (dxa.metadata, dxa.bone.metadata):
        if str(md.get("units", "")).replace(" ", "").lower() in ("g/cm^2", "g/cm2", "g/cm²"):
            return True
    return False


@dataclass
class DxaRegions:
    """Region masks on the DXA grid ``(ny, nx)`` (bool), by name (:data:`REGIONS` and
    :data:`EXTRA_REGIONS`), plus the lines used: ``pelvis_row``, ``neck_row`` (pixel rows)."""

    masks: dict[str, NDArray[np.bool_]]
    pelvis_row: float
    neck_row: float
    method: str
    region_map: NDArray[np.uint8] = field(repr=False, default=None)  # type: ignore[assignment]


def project_regions(vertices: NDArray, part_labels: NDArray, joints: dict[str, NDArray],
                    dxa: DxaScan, skin: NDArray) -> DxaRegions:
    """Regions of the skin mask ``skin`` ``(ny, nx)`` from a fitted body (``vertices`` (N, 3)
    LPS mm with ``part_labels`` (N,) part names; ``joints``: ``pelvis``, ``spine``, ``neck`` joint
    centres, LPS mm). See the module docstring."""
    from ..fitting.silhouette import project_np

    geom = dxa.geometry
    px = project_np(vertices, geom)  # (N, 2) column, row
    names = np.array([_PART_REGION.get(str(p), "Trunk") for p in part_labels])
    code = np.array([REGIONS.index(n) + 1 for n in names], np.uint8)
    m = np.asarray(skin, bool)
    rows, cols = np.nonzero(m)
    _, idx = cKDTree(px).query(np.stack([cols, rows], 1).astype(float))
    raw = np.zeros(m.shape, np.uint8)
    raw[rows, cols] = code[idx]
    score = np.stack([ndimage.gaussian_filter((raw == i + 1).astype(np.float32), SMOOTH_PX)
                      for i in range(len(REGIONS))])
    region_map = np.where(m, score.argmax(0) + 1, 0).astype(np.uint8)
    masks = {n: region_map == i + 1 for i, n in enumerate(REGIONS)}
    crest = 0.5 * (np.asarray(joints["pelvis"], float) + np.asarray(joints["spine"], float))
    pelvis_row = float(project_np(crest[None], geom)[0, 1])
    neck_row = float(project_np(np.asarray(joints["neck"], float)[None], geom)[0, 1])
    h = 0.2 * (pelvis_row - neck_row)  # rows run inferior: the neck has the smaller row
    r = np.arange(m.shape[0])[:, None]
    android = masks["Trunk"] & (r >= pelvis_row - h) & (r <= pelvis_row)
    top = pelvis_row + 1.5 * h
    legs_trunk = masks["Trunk"] | masks["Leg L"] | masks["Leg R"]
    gynoid = legs_trunk & (r >= top) & (r <= top + 2 * h)
    masks["Android"] = android
    masks["Gynoid"] = gynoid
    return DxaRegions(masks, pelvis_row, neck_row,
                      "the fitted body's parts projected A-P; android / gynoid from its pelvis, lumbar "
                      "and neck joints",
                      region_map)


@dataclass(frozen=True)
class RegionRow:
    """One region's figures (``None`` where the scan is not calibrated)."""

    region: str
    pixels: int
    area_cm2: float
    bone_area_cm2: float
    bmc_g: float | None
    bmd_g_cm2: float | None
    soft_g: float | None


def region_rows(dxa: DxaScan, regions: DxaRegions, skin: NDArray, bone: NDArray) -> list[RegionRow]:
    """:class:`RegionRow` per region of :data:`REGIONS`, then ``Total`` (the skin mask), then
    :data:`EXTRA_REGIONS` (module docstring for the definitions)."""
    sp_r, sp_c = dxa.pixel_spacing_mm
    px_cm2 = sp_r * sp_c / 100.0
    cal = calibrated(dxa)
    bmd_img = np.asarray(dxa.bone.array[0], np.float64)
    soft_img = np.asarray(dxa.soft.array[0], np.float64)
    skin = np.asarray(skin, bool)
    bone = np.asarray(bone, bool) & skin
    out = []
    for name in REGIONS + ("Total",) + EXTRA_REGIONS:
        m = skin if name == "Total" else regions.masks[name] & skin
        b = m & bone
        n, nb = int(m.sum()), int(b.sum())
        bmc = float(bmd_img[b].sum() * px_cm2) if cal else None
        out.append(RegionRow(name, n, n * px_cm2, nb * px_cm2, bmc,
                             (bmc / (nb * px_cm2) if nb else None) if cal else None,
                             float(soft_img[m].sum() * px_cm2) if cal else None))
    return out
