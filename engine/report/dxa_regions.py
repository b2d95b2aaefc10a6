"""Whole-body DXA regions from a fitted body, and the vendor-style region table.

Regions (arms, legs left/right, trunk, head) come from the fitted body's parts projected on
the DXA: every vertex of the fitted body carries the body model's part label
(:attr:`engine.body.model.BodyModel.part_labels`), the vertices are projected A-P on the
scan's grid (:func:`engine.fitting.silhouette.project_np`), and each pixel of the skin mask
M_S takes the region of the nearest projected vertex (in the image plane). Parts map to
regions as: head = head + neck; trunk = torso + pelvis; arm = upper arm + forearm + hand;
leg = thigh + shank + foot (``.L`` / ``.R`` = the patient's left / right).

Each pixel takes the majority region of its ``K_NEAREST`` nearest projected vertices (front
and back of the body overlap in the projection: one nearest vertex flips between them); the
labels are smoothed (each region's indicator blurred with a Gaussian of ``SMOOTH_MM``, then the
largest wins) so the region lines follow the body's joints rather than single vertices, and
each region keeps only its largest connected piece (islands go to the region around them).

The region lines drawn on the report's figure (:attr:`DxaRegions.lines`) are sub-pixel
contours of the same smoothed field (where a region's score equals the best other one's),
clipped to the body, with pieces shorter than ``MIN_LINE_MM`` dropped: smooth lines between
regions rather than the staircase of pixel edges; the body outline
(:attr:`DxaRegions.outline`) is the sub-pixel contour of the lightly blurred skin mask.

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
#: Gaussian smoothing (sigma, mm) of the region labels
SMOOTH_MM = 9.0
#: projected vertices voting for a pixel's region
K_NEAREST = 8
#: region-line pieces shorter than this (mm) are not drawn (what is left of removed islands)
MIN_LINE_MM = 12.0
#: blur (sigma, pixels) of the skin mask before its outline is traced
OUTLINE_SIGMA_PX = 0.8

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
    #: the lines between regions: polylines ``(n, 2)`` of (row, column) pixel coordinates
    #: (sub-pixel; pixel centres at whole numbers), each boundary once
    lines: list[NDArray[np.float64]] = field(repr=False, default_factory=list)
    #: the body (skin mask) outline, polylines as :attr:`lines`
    outline: list[NDArray[np.float64]] = field(repr=False, default_factory=list)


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
    sp_r, sp_c = dxa.pixel_spacing_mm
    sigma = (SMOOTH_MM / sp_r, SMOOTH_MM / sp_c)
    # labels on the body and a margin around it (the lines are traced a little beyond the
    # outline, then clipped to it)
    near = ndimage.binary_dilation(m, iterations=max(2, int(np.ceil(2 * max(sigma)))))
    rows, cols = np.nonzero(near)
    k = min(K_NEAREST, len(px))
    _, idx = cKDTree(px).query(np.stack([cols, rows], 1).astype(float), k=k)
    votes = code[np.asarray(idx).reshape(len(rows), k)]
    counts = np.stack([(votes == i + 1).sum(1) for i in range(len(REGIONS))])
    raw = np.zeros(m.shape, np.uint8)
    raw[rows, cols] = counts.argmax(0) + 1
    score = np.stack([ndimage.gaussian_filter((raw == i + 1).astype(np.float32), sigma)
                      for i in range(len(REGIONS))])
    region_map = _largest_pieces(np.where(m, score.argmax(0) + 1, 0).astype(np.uint8), m)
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
    min_px = MIN_LINE_MM / float(min(sp_r, sp_c))
    return DxaRegions(masks, pelvis_row, neck_row,
                      "the fitted body's parts projected A-P; android / gynoid from its pelvis, lumbar "
                      "and neck joints",
                      region_map, region_lines(score, m, min_px), body_outline(m))


def _largest_pieces(region_map: NDArray[np.uint8], body: NDArray[np.bool_]) -> NDArray[np.uint8]:
    """``region_map`` with each region reduced to its largest connected piece; the pixels of
    its other pieces take the nearest kept region."""
    out = region_map.copy()
    for v in range(1, int(region_map.max()) + 1):
        lab, n = ndimage.label(region_map == v)
        if n > 1:
            sizes = np.bincount(lab.ravel())
            sizes[0] = 0
            out[(lab > 0) & (lab != int(sizes.argmax()))] = 0
    hole = body & (out == 0)
    if hole.any() and (out > 0).any():
        _, (ri, ci) = ndimage.distance_transform_edt(out == 0, return_indices=True)
        out[hole] = out[ri[hole], ci[hole]]
    return out


def region_lines(score: NDArray, body: NDArray[np.bool_], min_px: float = 0.0) -> list[NDArray[np.float64]]:
    """The lines between regions of the smoothed region scores ``score`` ``(R, ny, nx)``
    inside ``body``: for each region ``i`` the zero contour (sub-pixel, marching squares) of
    its margin ``score[i] - max(other scores)``, kept where the best other region ``j > i``
    (each boundary once) and the point lies on the body; pieces shorter than ``min_px``
    dropped. Polylines ``(n, 2)`` (row, column)."""
    from skimage.measure import find_contours

    score = np.asarray(score, np.float64)
    nr, (ny, nx) = score.shape[0], score.shape[1:]
    out: list[NDArray[np.float64]] = []
    for i in range(nr):
        others = np.delete(score, i, axis=0)
        margin = score[i] - others.max(0)
        if not (margin > 0).any():
            continue
        second = np.delete(np.arange(nr), i)[others.argmax(0)]
        for c in find_contours(margin, 0.0):
            r = np.clip(np.rint(c[:, 0]).astype(int), 0, ny - 1)
            q = np.clip(np.rint(c[:, 1]).astype(int), 0, nx - 1)
            keep = body[r, q] & (second[r, q] > i)
            out.extend(p for p in _runs(c, keep) if _length(p) >= max(min_px, 1e-9))
    return out


def body_outline(body: NDArray[np.bool_]) -> list[NDArray[np.float64]]:
    """The outline of ``body`` ``(ny, nx)``: sub-pixel contours of the mask blurred by
    :data:`OUTLINE_SIGMA_PX` at one half (padded: closed at the image's edges)."""
    from skimage.measure import find_contours

    f = ndimage.gaussian_filter(np.pad(np.asarray(body, np.float64), 1), OUTLINE_SIGMA_PX)
    return [c - 1.0 for c in find_contours(f, 0.5) if len(c) >= 3]


def _runs(points: NDArray, keep: NDArray[np.bool_]) -> list[NDArray[np.float64]]:
    """The runs of consecutive kept points of a polyline (a closed one's run across its end joined)."""
    if keep.all():
        return [points]
    idx = np.flatnonzero(np.diff(np.r_[0, keep.astype(np.int8), 0]))
    runs = [points[a:b] for a, b in zip(idx[::2], idx[1::2])]
    closed = np.allclose(points[0], points[-1])
    if closed and len(runs) > 1 and keep[0] and keep[-1]:
        runs = [np.vstack([runs[-1], runs[0][1:]])] + runs[1:-1]
    return [r for r in runs if len(r) >= 2]


def _length(p: NDArray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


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
