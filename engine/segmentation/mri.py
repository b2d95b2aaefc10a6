"""Classical tissue segmentation of T1-weighted whole-body MRI (fat bright).

Output classes (``LabelTable.named("tissues")``, HIT chapter 5): 0 = E (outside, lungs,
cavities), 1 = BT (HIT's bones, :data:`BT_BONES`: the long bones -- femur, tibia, fibula,
humerus, radius, ulna -- and the hip bones; not the spine, ribs, skull, hands or feet),
2 = LT (muscle, organs, brain, skin, marrow of the bones BT leaves out), 3 = SAT
(subcutaneous fat), 4 = IMVAT (intra-muscular and visceral fat). Value 5 (Skin) is not produced: the skin
falls to LT or SAT by its intensity.

Pipeline (:func:`segment_mri`), on the volume viewed in S-P-L ``[z, y, x]`` order so that
"axial slice" means ``[z]`` whatever the file's orientation:

1. bias field: N4 (SimpleITK) on a block-averaged copy (about ``n4_shrink_mm`` voxels)
   inside a rough body mask; the B-spline field is evaluated on the full grid and divided out;
2. body mask: Gaussian smoothing, threshold (first of three multi-Otsu classes unless given),
   components under ``body_min_component_ml`` dropped, holes filled per axial slice;
   holes that are large in 3-D (``cavity_min_volume_ml``) and thick (an inscribed ball of
   radius ``cavity_min_radius_mm``) are cavities (lungs, gas) and stay E;
3. fat vs lean: 2-class fuzzy c-means on the intensities of the body (histogram-weighted);
   fat where its membership exceeds ``fat_membership``;
3b. head: the narrowest axial section ``head_min_mm`` .. ``head_max_mm`` below the top of the
   body, between a wider head and wider shoulders (``neck_head_ratio``,
   ``neck_shoulder_ratio``), is the neck; no bone search above it, and there fat deeper than
   ``head_scalp_mm`` under the surface (or inside the lean envelope) is brain / skull marrow
   and labelled LT (scalp and face fat stay SAT). Volumes without such a neck get no head rule;
4. bones: per axial slice below the neck, (a) bright regions (mean above lean +
   ``marrow_level`` x (fat - lean)) of marrow size enclosed by a ring of dark voxels (the
   cortex: darker than ``cortex_level`` x lean, or a thin valley deeper than ``cortex_valley``
   x lean below its grey closing; gaps bridged by a closing of ``cortex_gap_mm``), and (b)
   bright regions split at those voxels whose one-voxel rim is at least
   ``marrow_rim_fraction`` darker than ``cortex_rim_level`` x lean and at most
   ``marrow_rim_outside`` outside the body (a partial-volume cortex); bone = marrow, the
   clearly dark voxels within ``cortex_max_mm`` and the valleys and darker-than-lean voxels
   within ``cortex_rim_mm``, holes filled. Regions within ``spine_exclusion_mm`` of the body's
   midline (spine, sacrum) and 3-D components shorter than ``bone_min_length_mm`` along z
   (slices up to ``bone_gap_mm`` apart linked) are not BT: their marrow is labelled LT;
5. SAT vs IMVAT: the lean-tissue envelope per axial slice (lean deeper than ``skin_mm``
   under the surface, small islands dropped, closed with a disk of ``envelope_closing_mm``
   and hole-filled): fat outside it is SAT, inside it IMVAT.

Measured on 10 anatomical phantoms: ``benchmarks/segmentation_phantoms.py``
(``benchmarks/results/mri_segmentation_phantoms.json``).
"""
from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage as ndi

from ..errors import InputError
from ..geometry import CanonicalView, canonical_view
from ..image import Image, require_grayscale
from ..jobs import CancelToken, Job, Progress, no_progress
from ..labels import LabelMap, LabelTable
from .provenance import make_provenance

log = logging.getLogger(__name__)

METHOD = "mri-classic"
E, BT, LT, SAT, IMVAT = 0, 1, 2, 3, 4
#: what BT covers (HIT's BT, thesis section 5.3): the long bones and the hip bones
BT_BONES = ("long bones (femur, tibia, fibula, humerus, radius, ulna) and hip bones (os coxae), both "
            "sides; not BT: sacrum, spine, ribs, scapulae, patellae, skull, hands, feet (spine marrow "
            "and head tissue are labelled LT)")
#: the phantom's (Rajagopal 2015) mesh names of those bones, for scoring against phantom truth
LONG_BONE_NAMES = frozenset({"r_femur", "l_femur", "r_tibia", "l_tibia", "r_fibula", "l_fibula",
                             "humerus_rv", "humerus_lv", "ulna_rv", "ulna_lv", "radius_rv", "radius_lv"})
HIP_BONE_NAMES = frozenset({"r_pelvis", "l_pelvis"})


@dataclass
class MriSegParams:
    """Parameters of :func:`segment_mri` (lengths in mm, volumes in ml, areas in mm²)."""

    #: N4 bias-field correction (SimpleITK); skipped with a provenance warning if unavailable
    bias_correction: bool = True
    #: voxel size (mm) of the block-averaged copy N4 runs on
    n4_shrink_mm: float = 12.0
    #: N4 iterations per fitting level (the number of entries is the number of levels)
    n4_iterations: tuple[int, ...] = (50, 40, 30)
    #: B-spline control points per axis at the coarsest N4 level
    n4_control_points: int = 4
    #: Gaussian smoothing (mm, sigma) before thresholds and classification; 0 = none
    smoothing_mm: float = 1.0
    #: absolute body threshold (after bias correction); None = multi-Otsu
    body_threshold: float | None = None
    #: body components smaller than this are dropped (ml)
    body_min_component_ml: float = 20.0
    #: enclosed dark regions at least this large (ml) ...
    cavity_min_volume_ml: float = 10.0
    #: ... and at least this thick (radius of the largest inscribed ball, mm) are E
    cavity_min_radius_mm: float = 6.0
    #: fuzzy c-means fuzzifier
    fcm_m: float = 2.0
    #: fat where the fat membership exceeds this
    fat_membership: float = 0.5
    #: detect BT: long bones and hip bones (cortical ring around fatty marrow)
    bones: bool = True
    #: voxels darker than this fraction of the lean (muscle) intensity are cortex candidates
    cortex_level: float = 0.55
    #: ... and so are thin dark valleys: grey closing (disk of ``cortex_max_mm``) minus the
    #: image above this fraction of the lean intensity (partial-volumed cortex)
    cortex_valley: float = 0.2
    #: marrow: the mean intensity enclosed by the cortex exceeds lean + this x (fat - lean)
    marrow_level: float = 0.25
    #: marrow cross-section limits per axial slice (mm²)
    marrow_min_area_mm2: float = 15.0
    marrow_max_area_mm2: float = 3000.0
    #: thickest cortex counted with the marrow (mm): clearly dark voxels this close to it
    cortex_max_mm: float = 6.0
    #: marrow whose cortex ring is incomplete: a bright region whose one-voxel rim is at
    #: least this fraction dark (below ``cortex_rim_level`` x lean); 1 = off
    marrow_rim_fraction: float = 0.25
    cortex_rim_level: float = 0.9
    #: ... and at most this fraction outside the body (a bone just under the skin; SAT's rim
    #: is largely outside)
    marrow_rim_outside: float = 0.1
    #: gaps in the cortex ring up to about twice this (mm) are bridged (closing radius); 0 = off
    cortex_gap_mm: float = 4.0
    #: valley voxels and voxels darker than lean within this distance of the marrow are
    #: cortex too (partial volume, mm)
    cortex_rim_mm: float = 3.0
    #: bone components shorter than this along the body axis are dropped (mm) ...
    bone_min_length_mm: float = 40.0
    #: ... counting slices up to this far apart (mm) as connected (a joint end missed in a slice)
    bone_gap_mm: float = 20.0
    #: bright rimmed regions this close (mm, left-right) to the body's midline are the spine
    #: and sacrum, not long bones; 0 = keep them
    spine_exclusion_mm: float = 35.0
    #: lean within this depth under the body surface is skin, not muscle, for the envelope
    skin_mm: float = 3.0
    #: per-slice lean islands smaller than this do not shape the envelope (mm²)
    envelope_min_area_mm2: float = 150.0
    #: closing radius (mm) bridging gaps in the muscle wall
    envelope_closing_mm: float = 8.0
    #: find the head (above the narrowest neck section) and label its deep tissue LT
    head: bool = True
    #: the neck is searched this far below the top of the head (mm) ...
    head_min_mm: float = 120.0
    head_max_mm: float = 320.0
    #: ... as the narrowest axial section, at most this fraction of the widest head section
    #: and of the widest section within ``head_shoulder_mm`` below it
    neck_head_ratio: float = 0.75
    neck_shoulder_ratio: float = 0.5
    head_shoulder_mm: float = 250.0
    #: in the head, fat deeper than this under the surface (per axial slice) is not SAT but
    #: brain / skull marrow, labelled LT (the scalp and face fat stay SAT)
    head_scalp_mm: float = 10.0

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "MriSegParams":
        """Parameters from a dict; unknown names raise :class:`InputError`."""
        names = {f.name for f in fields(cls)}
        bad = sorted(set(d) - names)
        if bad:
            raise InputError(f"unknown MRI segmentation parameter(s) {', '.join(bad)}; "
                             f"known: {', '.join(sorted(names))}")
        return cls(**d)


# -- helpers -----------------------------------------------------------------------------
def _to_canonical(array: NDArray, view: CanonicalView) -> NDArray:
    return np.ascontiguousarray(view.apply(array))


def _from_canonical(array: NDArray, view: CanonicalView) -> NDArray:
    sl = tuple(slice(None, None, -1) if f else slice(None) for f in view.flips)
    return np.ascontiguousarray(np.transpose(array[sl], np.argsort(view.axes)))


def _ball(radius_mm: float, sp: NDArray) -> NDArray[np.bool_]:
    """Offsets (a 3-D structure) closer than ``radius_mm`` on a grid of spacing ``sp`` (z, y, x)."""
    r = [int(np.floor(radius_mm / s)) for s in sp]
    g = np.mgrid[-r[0]:r[0] + 1, -r[1]:r[1] + 1, -r[2]:r[2] + 1].astype(np.float64)
    d2 = sum((g[a] * sp[a]) ** 2 for a in range(3))
    return d2 <= radius_mm ** 2 + 1e-9


def _disk(radius_px_yx: tuple[float, float]) -> NDArray[np.bool_]:
    ry, rx = (max(float(r), 0.5) for r in radius_px_yx)
    ny, nx = int(np.floor(ry)), int(np.floor(rx))
    y, x = np.mgrid[-ny:ny + 1, -nx:nx + 1]
    return (y / ry) ** 2 + (x / rx) ** 2 <= 1.0 + 1e-9


def fuzzy_cmeans_1d(values: NDArray, n_classes: int = 2, m: float = 2.0, bins: int = 512,
                    iterations: int = 100, tol: float = 1e-6) -> NDArray[np.float64]:
    """Fuzzy c-means centres (ascending) of 1-D ``values``, computed on their histogram."""
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    if v.size < n_classes:
        raise InputError("too few voxels to classify tissues")
    lo, hi = np.percentile(v, [0.1, 99.9])
    if hi <= lo:
        return np.full(n_classes, lo)
    h, edges = np.histogram(v, bins=bins, range=(lo, hi))
    x = 0.5 * (edges[:-1] + edges[1:])
    w = h.astype(np.float64)
    c = np.percentile(v, np.linspace(25, 90, n_classes))
    p = 2.0 / (m - 1.0)
    for _ in range(iterations):
        d = np.abs(x[:, None] - c[None, :]) + 1e-12
        u = 1.0 / np.sum((d[:, :, None] / d[:, None, :]) ** p, axis=2)
        um = (u ** m) * w[:, None]
        c_new = (um * x[:, None]).sum(0) / np.maximum(um.sum(0), 1e-12)
        if np.max(np.abs(c_new - c)) < tol * (hi - lo):
            c = c_new
            break
        c = c_new
    return np.sort(c)


def fcm_membership(values: NDArray, centres: NDArray, m: float = 2.0) -> NDArray[np.float32]:
    """Membership of each value in the last (brightest) class of ``centres``."""
    v = np.asarray(values, dtype=np.float32)
    p = 2.0 / (m - 1.0)
    d = [np.abs(v - np.float32(c)) + np.float32(1e-6) for c in centres]
    s = np.zeros_like(v)
    for dj in d:
        s += (d[-1] / dj) ** p
    return (1.0 / s).astype(np.float32)


def _threshold_multiotsu(values: NDArray) -> float:
    from skimage.filters import threshold_multiotsu

    rng = np.random.default_rng(0)
    v = values.ravel()
    if v.size > 2_000_000:
        v = v[rng.integers(0, v.size, 2_000_000)]
    return float(threshold_multiotsu(v, classes=3)[0])


def n4_bias_field(vol: NDArray[np.float32], spacing_zyx: NDArray, mask: NDArray[np.bool_],
                  params: MriSegParams, progress: Progress | None = None,
                  cancel: CancelToken | None = None) -> NDArray[np.float32]:
    """Multiplicative bias field (mean 1 inside ``mask``) of ``vol`` ``[z, y, x]`` by N4.

    N4 runs on a block-averaged copy with voxels of about ``params.n4_shrink_mm``; the
    fitted B-spline log-field is evaluated on the full grid. ``cancel`` aborts N4 between
    its iterations (raising :class:`~engine.errors.JobCancelled`).
    """
    import SimpleITK as sitk

    sp_xyz = tuple(float(s) for s in spacing_zyx[::-1])
    full = sitk.GetImageFromArray(np.maximum(vol, 0).astype(np.float32) + 1e-3)
    full.SetSpacing(sp_xyz)
    factors = [max(1, int(round(params.n4_shrink_mm / s))) for s in sp_xyz]
    small = sitk.BinShrink(full, factors)
    msk = sitk.GetImageFromArray(mask.astype(np.uint8))
    msk.CopyInformation(full)
    small_mask = sitk.BinShrink(sitk.Cast(msk, sitk.sitkFloat32), factors) > 0.5
    corr = sitk.N4BiasFieldCorrectionImageFilter()
    corr.SetMaximumNumberOfIterations([int(i) for i in params.n4_iterations])
    corr.SetNumberOfControlPoints([max(4, int(params.n4_control_points))] * 3)
    cancelled = []

    def on_iteration() -> None:
        if progress is not None:
            progress(corr.GetProgress(), "bias field (N4)")
        if cancel is not None and cancel.cancelled:
            cancelled.append(True)
            corr.Abort()

    corr.AddCommand(sitk.sitkIterationEvent, on_iteration)
    try:
        corr.Execute(small, sitk.Cast(small_mask, sitk.sitkUInt8))
    except RuntimeError:
        if not cancelled:
            raise
    if cancelled and cancel is not None:
        cancel.raise_if_cancelled()
    corr.RemoveAllCommands()
    log_field = sitk.GetArrayFromImage(corr.GetLogBiasFieldAsImage(full)).astype(np.float32)
    field = np.exp(log_field - np.float32(log_field[mask].mean() if mask.any() else 0.0))
    return field


# -- the pipeline ------------------------------------------------------------------------
def segment_mri(image: Image, params: MriSegParams | None = None,
                progress: Progress | None = None, cancel: CancelToken | None = None, *,
                channel: str | None = None) -> LabelMap:
    """Tissue label map (BT, LT, SAT, IMVAT; 0 = E) of a T1-weighted volume, on its grid.

    See the module docstring for the steps; ``params`` defaults to :class:`MriSegParams`.
    Provenance records the parameters, the thresholds and class centres found, and
    warnings (e.g. N4 unavailable). A colour image needs ``channel`` (``"luminance"``,
    ``"r"``, ``"g"``, ``"b"``; see :func:`~engine.image.require_grayscale`).
    """
    image = require_grayscale(image, "MRI tissue segmentation", channel)
    params = params or MriSegParams()
    progress = progress or no_progress()
    cancel = cancel or CancelToken()
    if image.is_2d:
        raise InputError(f"MRI tissue segmentation needs a 3-D volume; {image.name!r} is a 2-D image")
    warnings: list[str] = []
    measured: dict[str, Any] = {}
    view = canonical_view(image.geometry)
    sp = view.spacing(image.geometry)  # (z, y, x) mm
    vol = np.nan_to_num(_to_canonical(image.array, view).astype(np.float32))

    def smooth(a: NDArray) -> NDArray[np.float32]:
        if params.smoothing_mm <= 0:
            return a.astype(np.float32)
        return ndi.gaussian_filter(a.astype(np.float32), sigma=params.smoothing_mm / sp)

    # 1. bias field --------------------------------------------------------------------
    progress(0.0, "bias field")
    sm = smooth(vol)
    thr0 = _threshold_multiotsu(sm) if params.body_threshold is None else float(params.body_threshold)
    measured["body_threshold_raw"] = thr0
    field_range = None
    if params.bias_correction:
        try:
            rough = ndi.binary_fill_holes(sm > thr0)
            field = n4_bias_field(vol, sp, rough, params, progress.sub(0.0, 0.35), cancel)
            vol = vol / field
            sm = smooth(vol)
            field_range = [float(field[rough].min()), float(field[rough].max())] if rough.any() else None
        except ImportError:
            warnings.append("SimpleITK is not installed: bias-field correction skipped")
    measured["bias_field_range"] = field_range
    cancel.raise_if_cancelled()
    out = _tissues(sm, sp, params, progress, cancel, measured, warnings, image.name)
    for w in warnings:
        log.warning("%s: %s", image.name, w)
    progress(1.0, "tissues done")
    return LabelMap(_from_canonical(out, view), image.geometry, LabelTable.named("tissues"),
                    name=f"{image.name} tissues",
                    provenance=make_provenance(METHOD, asdict(params), measured=measured,
                                               warnings=warnings, input=image.name, bt_covers=BT_BONES))


def _tissues(sm: NDArray[np.float32], sp: NDArray, params: MriSegParams, progress: Progress,
             cancel: CancelToken, measured: dict[str, Any], warnings: list[str], name: str
             ) -> NDArray[np.uint8]:
    """Steps 2-5 on the bias-corrected, smoothed volume ``sm`` (canonical ``[z, y, x]``, spacing
    ``sp`` mm): the label array in the same order; fills ``measured`` and ``warnings``."""
    voxel_ml = float(np.prod(sp)) / 1000.0
    nz = sm.shape[0]

    # 2. body mask ---------------------------------------------------------------------
    progress(0.35, "body mask")
    thr = _threshold_multiotsu(sm) if params.body_threshold is None else float(params.body_threshold)
    measured["body_threshold"] = thr
    bright = sm > thr
    lab, n = ndi.label(bright)
    if n == 0:
        raise InputError(f"no body found in {name!r}: nothing above the threshold {thr:.4g}")
    vols = np.bincount(lab.ravel(), minlength=n + 1)
    vols[0] = 0
    keep = vols * voxel_ml >= params.body_min_component_ml
    keep[int(np.argmax(vols))] = True
    keep[0] = False
    bright = keep[lab]
    del lab
    filled = np.empty_like(bright)
    for z in range(nz):
        filled[z] = ndi.binary_fill_holes(bright[z])
    holes = filled & ~bright
    cavity = np.zeros_like(holes)
    lab, n = ndi.label(holes)
    measured["cavities"], measured["cavity_ml"] = 0, 0.0
    if n:
        size = np.bincount(lab.ravel(), minlength=n + 1) * voxel_ml
        big = size >= params.cavity_min_volume_ml
        big[0] = False
        if big.any():
            # thick: an inscribed ball of the radius (distance to the nearest non-hole voxel)
            cand = big[lab]
            box = ndi.find_objects(cand.astype(np.uint8))[0]
            edt = ndi.distance_transform_edt(np.pad(cand[box], 1), sampling=sp)[1:-1, 1:-1, 1:-1]
            thick = np.zeros(n + 1, dtype=bool)
            thick[np.unique(lab[box][edt >= params.cavity_min_radius_mm])] = True
            is_cav = big & thick
            cavity = is_cav[lab]
            measured["cavities"] = int(is_cav.sum())
            measured["cavity_ml"] = float(cavity.sum() * voxel_ml)
            del edt, cand
    del lab
    body = filled & ~cavity
    measured["body_ml"] = float(body.sum() * voxel_ml)
    cancel.raise_if_cancelled()

    # 3. fat vs lean -------------------------------------------------------------------
    progress(0.5, "fat vs lean")
    tissue_vals = sm[body & bright]
    centres = fuzzy_cmeans_1d(tissue_vals, 2, params.fcm_m)
    measured["lean_centre"], measured["fat_centre"] = float(centres[0]), float(centres[1])
    if centres[1] < 1.3 * centres[0]:
        warnings.append(f"fat and lean intensities barely differ ({centres[0]:.4g} vs {centres[1]:.4g}): "
                        "is this a T1-weighted image with bright fat?")
    u_fat = fcm_membership(sm, centres, params.fcm_m)
    fat = body & (u_fat > params.fat_membership)
    cancel.raise_if_cancelled()

    # 3b. the head ----------------------------------------------------------------------
    head = _neck_index(filled, sp, params) if params.head else None
    measured["neck_index"] = head
    bone_zone = np.ones(nz, dtype=bool)
    if head is not None:
        bone_zone[head + 1:] = False

    # 4. long bones --------------------------------------------------------------------
    bone = np.zeros_like(body)
    other_bone = np.zeros_like(body)
    if params.bones:
        progress(0.6, "long bones")
        bone, other_bone = _long_bones(sm, body & bone_zone[:, None, None], filled, float(centres[0]), float(centres[1]), sp, params, cancel)
        measured["bone_ml"] = float(bone.sum() * voxel_ml)
    cancel.raise_if_cancelled()

    # 5. SAT vs IMVAT at the lean envelope ---------------------------------------------
    progress(0.8, "SAT vs IMVAT")
    fat &= ~other_bone
    lean = body & ~fat & ~bone
    core = ndi.binary_erosion(filled, structure=_ball(params.skin_mm, sp), border_value=1)
    deep = (lean & core) | bone | cavity
    inside = _envelope(deep, sp, params, cancel)
    out = np.zeros(sm.shape, dtype=np.uint8)
    out[lean] = LT
    out[fat & ~bone & ~inside] = SAT
    out[fat & ~bone & inside] = IMVAT
    out[bone] = BT
    if head is not None:
        k = head + 1
        brain = np.zeros_like(fat[k:])
        for z in range(brain.shape[0]):
            depth = ndi.distance_transform_edt(np.pad(filled[k + z], 1), sampling=sp[1:])[1:-1, 1:-1]
            brain[z] = fat[k + z] & ((depth > params.head_scalp_mm) | inside[k + z])
        out[k:][brain] = LT
        measured["head_relabelled_ml"] = float(brain.sum() * voxel_ml)
    counts = np.bincount(out.ravel(), minlength=5)
    measured["volumes_ml"] = {n_: float(counts[v] * voxel_ml) for v, n_ in
                              ((BT, "BT"), (LT, "LT"), (SAT, "SAT"), (IMVAT, "IMVAT"))}
    return out


def _neck_index(filled: NDArray[np.bool_], sp: NDArray, params: MriSegParams) -> int | None:
    """Canonical z index of the narrowest neck section (the head lies above it), or None
    when the volume shows no head: no section narrow enough at ``head_min_mm`` ..
    ``head_max_mm`` below the top, between a wider head and wider shoulders, or a neck or
    head section in more than one piece (arms raised above the head)."""
    area = filled.sum(axis=(1, 2)) * float(sp[1] * sp[2])  # mm² per axial slice
    occupied = np.flatnonzero(area >= 2000.0)  # 20 cm²: more than a slice through the crown
    if occupied.size == 0:
        return None
    top = int(occupied[-1])
    lo = top - int(round(params.head_max_mm / sp[0]))
    hi = top - int(round(params.head_min_mm / sp[0]))
    if lo < 1 or hi <= lo:
        return None
    band = area[lo:hi + 1]
    near = np.flatnonzero(band <= 1.1 * band.min())
    k = lo + int(near[-1])  # the highest of the narrowest sections
    below = area[max(0, k - int(round(params.head_shoulder_mm / sp[0]))):k]
    if below.size == 0 or area[k] > params.neck_head_ratio * area[k:top + 1].max() \
            or area[k] > params.neck_shoulder_ratio * below.max():
        return None
    # one neck and one head, not two raised arms and hands
    widest = k + int(np.argmax(area[k:top + 1]))
    for z in (k, widest):
        lab, n = ndi.label(filled[z])
        sizes = np.bincount(lab.ravel())[1:] * float(sp[1] * sp[2])
        if np.count_nonzero(sizes >= 0.2 * area[z]) != 1:
            return None
    return k


def _rimmed_marrow(sm: NDArray, body: NDArray, outside: NDArray, cut: NDArray, marrow_min: float,
                   lean_c: float, min_px: float, max_px: float, params: MriSegParams) -> NDArray[np.bool_]:
    """One axial slice: bright regions (above ``marrow_min``, split at the dark / valley voxels
    ``cut``) of marrow size whose one-voxel rim is at least ``marrow_rim_fraction`` dark
    (below ``cortex_rim_level`` x lean) and never outside the body: marrow in a cortex that
    partial volume has left incomplete. Fat lobules in muscle have a lean rim, SAT touches
    the skin."""
    cross = ndi.generate_binary_structure(2, 1)
    lab, n = ndi.label(body & (sm > marrow_min) & ~cut, structure=cross)
    if n == 0:
        return np.zeros_like(body)
    grown = ndi.grey_dilation(lab, footprint=cross)
    rim = (lab == 0) & (grown > 0)
    owner = grown[rim]
    total = np.bincount(owner, minlength=n + 1)
    dark = np.bincount(owner, weights=(sm[rim] < params.cortex_rim_level * lean_c), minlength=n + 1)
    out = np.bincount(owner, weights=outside[rim], minlength=n + 1)
    area = np.bincount(lab.ravel(), minlength=n + 1)
    ok = (area >= min_px) & (area <= max_px) & (out <= params.marrow_rim_outside * total) \
        & (dark - out >= params.marrow_rim_fraction * np.maximum(total, 1))
    ok[0] = False
    return ok[lab]


def _long_bones(sm: NDArray, body: NDArray, filled: NDArray, lean_c: float, fat_c: float, sp: NDArray,
                params: MriSegParams, cancel: CancelToken) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """(long bones, other bones): cortical rings (dark) around fatty marrow per axial slice,
    long bones kept if long in z and off the midline; the rest (spine, sacrum, short
    pieces of ribs and scapulae) is returned as other bone (labelled LT: marrow is not fat)."""
    marrow_min = lean_c + params.marrow_level * (fat_c - lean_c)
    dark_abs = body & (sm < params.cortex_level * lean_c)
    px_area = float(sp[1] * sp[2])
    min_px, max_px = params.marrow_min_area_mm2 / px_area, params.marrow_max_area_mm2 / px_area
    ring_grow = _disk((params.cortex_max_mm / sp[1], params.cortex_max_mm / sp[2]))
    rim_grow = _disk((params.cortex_rim_mm / sp[1], params.cortex_rim_mm / sp[2]))
    gap_grow = _disk((params.cortex_gap_mm / sp[1], params.cortex_gap_mm / sp[2]))
    gap_pad = max(gap_grow.shape) // 2 + 1
    bone = np.zeros_like(body)
    for z in range(sm.shape[0]):
        if z % 16 == 0:
            cancel.raise_if_cancelled()
        if not body[z].any():
            continue
        valley = ndi.grey_closing(sm[z], footprint=ring_grow) - sm[z]
        d = dark_abs[z] | (body[z] & (valley > params.cortex_valley * lean_c))
        ring = ndi.binary_closing(d, iterations=1) | d
        if params.cortex_gap_mm > 0:  # bridge gaps that partial volume leaves in the cortex
            ring |= ndi.binary_closing(np.pad(d, gap_pad), structure=gap_grow)[gap_pad:-gap_pad, gap_pad:-gap_pad]
        enclosed = ndi.binary_fill_holes(ring) & ~ring
        lab, n = ndi.label(enclosed)
        marrow = np.zeros_like(enclosed)
        if n:
            idx = np.arange(1, n + 1)
            area = np.bincount(lab.ravel(), minlength=n + 1)[1:]
            mean = np.asarray(ndi.mean(sm[z], lab, idx))
            ok = np.zeros(n + 1, dtype=bool)
            ok[1:] = (area >= min_px) & (area <= max_px) & (mean > marrow_min)
            marrow = ok[lab]
        if params.marrow_rim_fraction < 1.0:
            marrow |= _rimmed_marrow(sm[z], body[z], ~filled[z], d, marrow_min, lean_c, min_px, max_px, params)
        if not marrow.any():
            continue
        # cortex: clearly dark voxels up to cortex_max_mm from the marrow, valleys and voxels
        # darker than muscle (partial volume) within cortex_rim_mm
        near = ndi.binary_dilation(marrow, structure=rim_grow)
        cortex = (ndi.binary_dilation(marrow, structure=ring_grow) & dark_abs[z]) | (near & ring)
        rim = near & body[z] & (sm[z] < lean_c)
        bone[z] = ndi.binary_fill_holes(marrow | cortex | rim)
    other = np.zeros_like(bone)
    if params.spine_exclusion_mm > 0 and bone.any():
        # the spine (and sacrum) lie on the body's midline, long bones never do
        x_mid = float(np.mean(np.nonzero(body)[2]))
        half = params.spine_exclusion_mm / float(sp[2])
        for z in np.flatnonzero(bone.any(axis=(1, 2))):
            lab, n = ndi.label(bone[z])
            cx = np.asarray(ndi.center_of_mass(bone[z], lab, np.arange(1, n + 1)))[:, 1]
            drop = np.zeros(n + 1, dtype=bool)
            drop[1:] = np.abs(cx - x_mid) < half
            other[z] |= drop[lab]
            bone[z] &= ~drop[lab]
    # long in z: 3-D components, linked across up to ``bone_gap_mm`` of slices that missed them
    gap = int(params.bone_gap_mm // sp[0])
    link = bone
    if gap > 0:
        line = np.zeros((2 * gap + 1, 1, 1), dtype=bool)
        line[:, 0, 0] = True
        link = bone | ndi.binary_closing(np.pad(bone, ((gap, gap), (0, 0), (0, 0))), structure=line)[gap:-gap]
    lab, n = ndi.label(link)
    if n:
        objs = ndi.find_objects(lab)
        keep = np.zeros(n + 1, dtype=bool)
        for i, sl in enumerate(objs, start=1):
            keep[i] = (sl[0].stop - sl[0].start) * sp[0] >= params.bone_min_length_mm
        other |= bone & ~keep[lab]
        bone &= keep[lab]
    return bone, other


def _envelope(deep: NDArray[np.bool_], sp: NDArray, params: MriSegParams,
              cancel: CancelToken) -> NDArray[np.bool_]:
    """Per axial slice: the region enclosed by the (closed, hole-filled) deep lean tissue."""
    min_px = params.envelope_min_area_mm2 / float(sp[1] * sp[2])
    r = (params.envelope_closing_mm / sp[1], params.envelope_closing_mm / sp[2])
    disk = _disk(r)
    pad = (int(np.ceil(r[0])) + 1, int(np.ceil(r[1])) + 1)
    inside = np.zeros_like(deep)
    for z in range(deep.shape[0]):
        if z % 16 == 0:
            cancel.raise_if_cancelled()
        d = deep[z]
        if not d.any():
            continue
        lab, n = ndi.label(d)
        area = np.bincount(lab.ravel(), minlength=n + 1)
        keep = area >= min_px
        keep[0] = False
        d = keep[lab]
        if not d.any():
            continue
        dp = np.pad(d, (pad[0:1] * 2, pad[1:2] * 2))
        closed = ndi.binary_closing(dp, structure=disk)
        closed = ndi.binary_fill_holes(closed)[pad[0]:-pad[0], pad[1]:-pad[1]]
        inside[z] = closed
    return inside


def segment_mri_job(image: Image, params: MriSegParams | None = None) -> Job[LabelMap]:
    """A :class:`~engine.jobs.Job` running :func:`segment_mri`."""
    return Job(f"MRI tissues ({image.name})",
               lambda progress, cancel: segment_mri(image, params, progress, cancel))
