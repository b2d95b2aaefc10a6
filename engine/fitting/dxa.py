"""Fit a body model's shape and pose to a DXA skin mask M_S (OSSO, thesis section 3.3.3).

The DXA image is an orthographic projection along +P (``engine.dxa.coronal_geometry``:
columns -> +L, rows -> inferior). We minimise, over shape (phenotypes), the pose of the
limbs and trunk, and a world translation::

    E = w_out E_out + w_in E_in + w_lm E_lm + w_shape E_shape + w_pose E_pose + w_hand E_hand
        (+ w_height E_height when the subject's height is known)

* ``E_out`` (model -> mask): every projected vertex samples the distance transform of the
  mask's outside (0 inside), bilinearly (``grid_sample``); squared, in units of 10 mm;
* ``E_in`` (mask -> model): every mask boundary point is pulled to the nearest projected
  silhouette-contour vertex (vertices whose normal is nearly perpendicular to the A-P
  direction, refreshed during the fit); squared, units of 10 mm;
* ``E_lm``: optional 2-D landmarks (joint name -> pixel) against projected joints;
* ``E_shape``: Gaussian prior on the phenotypes (age near adult, gender near the DXA's
  recorded sex when known); ``E_pose``: Gaussian prior around the reference pose the fit
  also starts from: by default the pose estimated from the silhouette
  (:func:`engine.fitting.dxa_pose.estimate_dxa_pose`: arm, forearm, thigh and shank angles
  and the head tilt in the coronal plane, so that arms away from the trunk, legs apart or a
  tilted head start in the right basin), with ``DxaFitOptions(pose_init=False)`` (or when no
  estimate is found) a fixed lying pose (arms along the body, hands a little away from the
  thighs, legs straight); ``E_hand``: the hand centres do not sink behind the coronal plane
  of the mid-thighs (the table side, 20 mm) but may rise in front of it (an elbow flexed out
  of the plane, seen only as a foreshortened forearm; ``hand_anterior_mm``) and, with the
  fixed lying pose only, stay near the mid-thigh height.

Depth: the projection cannot see the body's A-P position. The fit puts the body where the
DXA geometry says the image plane is (:mod:`engine.dxa`): the fitted skin's A-P extent is
centred on the plane through ``geometry.origin`` normal to the projection (after the fit, a
pure A-P translation: the silhouette and every energy term are unchanged). The phantom
renderer (:func:`engine.phantom.generate.render_dxa`) puts that plane through the supine
body's mid-depth, so the two conventions agree; a scanner file's origin carries no table
height, and there the depth is only defined up to this convention.

Two Adam stages (placement + limbs + height first, then everything) on the mask resampled
to ``work_spacing_mm``; each stage's rates ramp up over ``warmup_steps`` and it stops once
its energy is flat (``converge_tol``; the iteration counts are caps). The metric is the IoU
of the rasterised projected body against M_S at full resolution; fits below ``flag_below_iou`` are returned flagged with a reason
(published STAR fits reach 0.94-0.95 mean IoU on cohort DXA).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from scipy import ndimage
from scipy.spatial import cKDTree

from ..errors import InputError
from ..geometry import Geometry
from ..jobs import CancelToken, Job, Progress, no_progress
from ..body.model import BodyModel, cpu_fit_mode
from .common import POSE_SIGMA, Convergence, lying_pose, pose_sigma_native, shape_prior, vertex_normals
from .silhouette import (agreement_map, boundary_pixels, iou, outside_distance, project,
                         project_np, rasterize, sample_map)
from .base import BodyFit, read_fit_folder, write_fit_folder

#: joints moved in the first (placement) stage
STAGE1_JOINTS = ("pelvis", "shoulder.L", "shoulder.R", "elbow.L", "elbow.R", "hip.L", "hip.R")


@dataclass
class DxaFitOptions:
    """Weights and schedule of :func:`fit_dxa` (defaults tuned on synthetic Anny renders)."""

    stage1_iterations: int = 40
    stage2_iterations: int = 100
    lr_shape: float = 0.02
    lr_pose: float = 0.03
    lr_translation_mm: float = 3.0
    w_out: float = 1.0
    w_in: float = 1.0
    w_landmarks: float = 0.5
    w_shape: float = 0.02
    w_pose: float = 0.02
    w_hand: float = 0.05
    w_height: float = 0.2
    work_spacing_mm: float = 3.0
    boundary_points: int = 2000
    point_to_line: bool = True
    contour_refresh: int = 10
    flag_below_iou: float = 0.85
    arm_abduction_deg: float = 8.0
    forearm_abduction_deg: float = 12.0
    leg_abduction_deg: float = 4.0
    #: start (and centre the pose prior) at the pose estimated from the silhouette
    #: (:func:`engine.fitting.dxa_pose.estimate_dxa_pose`) instead of the fixed lying pose
    pose_init: bool = True
    #: each stage's learning rates ramp up linearly over this many steps (a fresh Adam's
    #: first steps move every parameter by its full rate, sign of the gradient: without the
    #: ramp stage 2's first step threw the stage-1 fit off, its energy 5 to 65 times higher,
    #: and it spent ~50 steps coming back)
    warmup_steps: int = 10
    #: a stage stops once the mean energy of its last 10 steps lies less than this (relative)
    #: below the mean of the 10 before (:class:`engine.fitting.common.Convergence`); the
    #: iteration counts stay the caps
    converge_tol: float = 1e-3
    #: the hand prior's spread (mm) for a hand anterior of the mid-thigh plane (posterior of
    #: it, the table side: 20 mm). Wide by default, so that the silhouette decides: an elbow
    #: flexed out of the coronal plane foreshortens the forearm in the projection, and the fit
    #: lifts the hand to match (OSSO on 8 posed phantoms, seed 1313: the 3-D landmark error
    #: 33 mm with the symmetric 20 mm of before, 20 mm with this)
    hand_anterior_mm: float = 1000.0


@dataclass
class DxaFit(BodyFit):
    """A body fitted to a DXA silhouette (:class:`BodyFit`, kind ``"dxa"``); geometry in world
    LPS mm.

    ``iou``: the rasterised projected body against the skin mask at full resolution;
    ``skin_mask`` ``(ny, nx)`` bool: the mask M_S the fit used, on the DXA grid (``None`` for
    fits saved before it was kept); ``metrics``: ``boundary_mm`` (mean symmetric distance
    between the silhouette outlines), ``seconds``, ``iterations``, final loss terms;
    ``history``: the loss per step.
    """

    kind = "dxa"

    iou: float = field(default=float("nan"), kw_only=True)
    history: list[float] = field(default_factory=list, kw_only=True)
    skin_mask: NDArray[np.bool_] | None = field(default=None, kw_only=True)

    def silhouette(self, geometry: Geometry, shape: tuple[int, int]) -> NDArray[np.bool_]:
        return rasterize(project_np(self.vertices, geometry), self.faces, shape)

    def agreement(self, mask: NDArray, geometry: Geometry) -> NDArray[np.uint8]:
        """0 neither, 1 model only, 2 mask only, 3 both."""
        m = _as_mask(mask)
        return agreement_map(self.silhouette(geometry, m.shape), m)

    # -- persistence (params JSON + arrays NPZ + mesh PLY + metrics JSON) --------------------
    def save(self, folder: str | Path) -> None:
        arrays = dict(self.base_arrays(), history=np.asarray(self.history, float))
        if self.skin_mask is not None:
            arrays["skin_mask"] = np.asarray(self.skin_mask, bool)
        write_fit_folder(folder, self.base_params(), arrays, {"body.ply": self.mesh()}, {"iou": self.iou, **self.metrics})

    @classmethod
    def load(cls, folder: str | Path) -> "DxaFit":
        params, arrays, metrics = read_fit_folder(folder, "the DXA fit")
        try:
            score = float(metrics.pop("iou"))
            mask = arrays.get("skin_mask")
            return cls(**cls.base_fields(params, arrays), iou=score, metrics=metrics, history=arrays["history"].tolist(),
                       skin_mask=None if mask is None else mask.astype(bool))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"cannot read the DXA fit ({exc})", Path(folder)) from exc


def _as_mask(mask: NDArray) -> NDArray[np.bool_]:
    m = np.asarray(mask)
    if m.ndim == 3 and m.shape[0] == 1:
        m = m[0]
    if m.ndim != 2:
        raise InputError(f"DXA skin mask must be 2-D (or (1, ny, nx)), got shape {m.shape}")
    return m.astype(bool)


def threshold_skin_mask(soft: NDArray, threshold: float | None = None) -> NDArray[np.bool_]:
    """A simple skin mask M_S from a DXA soft-tissue image: Otsu threshold, holes filled,
    the largest connected component kept (the segmentation module's mask is preferred)."""
    from skimage.filters import threshold_otsu

    a = np.asarray(soft, float)
    a = a[0] if a.ndim == 3 else a
    t = threshold_otsu(a) if threshold is None else threshold
    m = ndimage.binary_fill_holes(a > t)
    lab, n = ndimage.label(m)
    if n > 1:
        sizes = ndimage.sum(m, lab, range(1, n + 1))
        m = lab == (1 + int(np.argmax(sizes)))
    return m


# -- the fit ------------------------------------------------------------------------------------

def _work_grid(mask: NDArray, geometry: Geometry, spacing_mm: float) -> tuple[NDArray, Geometry, int]:
    """Block-downsample the mask (any-coverage > 50 %) so pixels are near ``spacing_mm``."""
    sp = np.asarray(geometry.spacing, float)
    k = max(1, int(np.floor(spacing_mm / max(min(sp[0], sp[1]), 1e-6))))
    if k == 1:
        return mask, geometry, 1
    ny, nx = (mask.shape[0] // k) * k, (mask.shape[1] // k) * k
    small = mask[:ny, :nx].reshape(ny // k, k, nx // k, k).mean((1, 3)) > 0.5
    # the centre of block (0, 0) is at index (k - 1) / 2 of the full grid
    origin = geometry.index_to_world([(k - 1) / 2, (k - 1) / 2, 0.0])
    g = Geometry(origin=origin, spacing=(sp[0] * k, sp[1] * k, sp[2]), direction=geometry.direction)
    return small, g, k


def fit_dxa(mask: NDArray, geometry: Geometry, model: BodyModel | None = None,
            landmarks: dict[str, tuple[float, float]] | None = None, sex: str | None = None,
            height_m: float | None = None, options: DxaFitOptions | None = None,
            progress: Progress | None = None, cancel: CancelToken | None = None) -> DxaFit:
    """Fit ``model`` (default: the shared Anny model) to the skin mask ``mask`` (ny, nx).

    ``geometry``: the DXA grid (``engine.dxa.coronal_geometry``); ``landmarks``: optional
    {landmark name (``engine.body.LANDMARK_NAMES``): (row, column) pixel}; ``sex`` 'F'/'M'
    and ``height_m`` from the DXA header when known. Runs on the CPU in a few seconds.
    """
    with cpu_fit_mode(threads=1):
        return _fit_dxa(mask, geometry, model, landmarks, sex, height_m, options, progress, cancel)


def _fit_dxa(mask, geometry, model, landmarks, sex, height_m, options, progress, cancel) -> DxaFit:  # type: ignore[no-untyped-def]
    t0 = time.monotonic()
    opts = options or DxaFitOptions()
    progress = progress or no_progress()
    cancel = cancel or CancelToken()
    full_mask = _as_mask(mask)
    if full_mask.sum() < 100:
        raise InputError(f"the DXA skin mask has only {int(full_mask.sum())} pixels: no body to fit")
    if model is None:
        from ..body.anny_model import anny_model

        model = anny_model()
    if landmarks:
        unknown = set(landmarks) - set(model.landmarks)
        if unknown:
            raise InputError(f"unknown DXA landmarks {sorted(unknown)}; known: {sorted(model.landmarks)}")

    work, wgeom, _ = _work_grid(full_mask, geometry, opts.work_spacing_mm)
    wsp = np.asarray(wgeom.spacing, float)  # (col, row, normal) mm
    pix_mm = float(np.sqrt(wsp[0] * wsp[1]))
    dt_out = torch.as_tensor(outside_distance(work, (wsp[1], wsp[0])), dtype=torch.float32)
    bpts = boundary_pixels(work)
    rng = np.random.default_rng(0)
    if len(bpts) > opts.boundary_points:
        bpts = bpts[rng.choice(len(bpts), opts.boundary_points, replace=False)]
    bpts_t = torch.as_tensor(bpts, dtype=torch.float32)
    scale_px = torch.as_tensor([wsp[0], wsp[1]], dtype=torch.float32)  # pixel -> mm per axis
    tau = 10.0  # mm

    # -- parameters and priors ---------------------------------------------------------------
    names = model.shape_names
    s0, prior_mu, prior_sigma = shape_prior(model, sex)
    lo = torch.as_tensor(model.shape_ranges[:, 0], dtype=torch.float32)
    hi = torch.as_tensor(model.shape_ranges[:, 1], dtype=torch.float32)
    sigma_span = (hi - lo)[None]

    pose_estimate, pose_note = None, ""
    if opts.pose_init:
        from .dxa_pose import estimate_dxa_pose

        try:
            pose_estimate = estimate_dxa_pose(full_mask, geometry, height_m)
        except InputError as exc:  # no head / trunk where a body has them: the fixed lying pose
            pose_note = f"no pose estimate ({exc}); started from the lying pose"
    if pose_estimate is not None:
        ref_pose = pose_estimate.anny_pose(model, s0)
    else:
        ref_pose = lying_pose(model, s0, opts.arm_abduction_deg, opts.forearm_abduction_deg, opts.leg_abduction_deg)
    pose_joints = [model.landmarks[k] for k in POSE_SIGMA if k in model.landmarks]
    pose_sig = pose_sigma_native(model, pose_joints_names := [k for k in POSE_SIGMA if k in model.landmarks])
    stage1_idx = [i for i, k in enumerate(pose_joints_names) if k in STAGE1_JOINTS]
    transform = model.native_transform
    mask_rows = np.nonzero(work.any(1))[0]
    mask_extent_mm = (mask_rows[-1] - mask_rows[0] + 1) * wsp[1]
    target_stature = height_m * 1000.0 if height_m else None

    def posed(shape: torch.Tensor, dpose: torch.Tensor, trans: torch.Tensor):
        pose = ref_pose.clone()
        pose[0, pose_joints] = pose[0, pose_joints] + dpose
        return model(shape.clamp(lo, hi), pose, transform, trans[None])

    # -- initialisation: height from the mask's extent, then placement ------------------------
    hname = "height" if "height" in names else None
    with torch.no_grad():
        def extent(shape: torch.Tensor) -> tuple[float, NDArray]:
            out = posed(shape, torch.zeros(len(pose_joints), 3), torch.zeros(3))
            pix = project(out.vertices[0], wgeom).numpy()
            return float((pix[:, 1].max() - pix[:, 1].min()) * wsp[1]), pix

        if hname is not None:
            hi_idx = names.index(hname)
            target = target_stature if target_stature else mask_extent_mm
            a, b = float(lo[hi_idx]), float(hi[hi_idx])
            for _ in range(12):
                mid = 0.5 * (a + b)
                s0[0, hi_idx] = mid
                if extent(s0)[0] < target:
                    a = mid
                else:
                    b = mid
            s0[0, hi_idx] = 0.5 * (a + b)
            prior_mu[0, hi_idx] = s0[0, hi_idx]
        _, pix = extent(s0)
        a_mat = np.asarray(wgeom.direction, float) @ np.diag(wsp)
        # rows: match the head tops; columns: bounding-box centres, then silhouette centroids
        mask_c = np.nonzero(work)[1]
        dr = mask_rows[0] - pix[:, 1].min()
        dc = 0.5 * (mask_c.min() + mask_c.max()) - 0.5 * (pix[:, 0].min() + pix[:, 0].max())
        pix = pix + [dc, dr]
        sil = rasterize(pix, model.faces, work.shape)
        if sil.any():
            dc += mask_c.mean() - np.nonzero(sil)[1].mean()
        shift = a_mat @ np.array([dc, dr, 0.0])
        # put the body's root joint in the DXA plane's A-P position
        out0 = posed(s0, torch.zeros(len(pose_joints), 3), torch.zeros(3))
        ap = (np.asarray(geometry.origin, float) - out0.joints[0, 0].double().numpy())
        normal = np.asarray(geometry.direction, float)[:, 2]
        shift = shift + (ap @ normal) * normal

    shape_p = s0.clone().requires_grad_(True)
    dpose = torch.zeros(len(pose_joints), 3, requires_grad=True)
    trans = torch.as_tensor(shift, dtype=torch.float32).requires_grad_(True)
    normal_t = torch.as_tensor(np.asarray(geometry.direction, float)[:, 2], dtype=torch.float32)

    hand_v = {s: torch.as_tensor(model.part_vertices(f"hand.{s}")) for s in ("L", "R")}
    lm_items = [(model.landmarks[k], torch.as_tensor([c, r], dtype=torch.float32) * 1.0)
                for k, (r, c) in (landmarks or {}).items()]
    # landmarks are given on the full-resolution grid: convert to work-grid pixels
    if lm_items:
        full_to_work = np.linalg.inv(np.asarray(wgeom.direction) @ np.diag(wsp)) @ (
            np.asarray(geometry.direction) @ np.diag(np.asarray(geometry.spacing, float)))
        off = project_np(np.asarray(geometry.origin, float)[None], wgeom)[0]
        lm_items = [(j, torch.as_tensor(full_to_work[:2, :2] @ p.numpy() + off, dtype=torch.float32))
                    for j, p in lm_items]

    faces = model.faces
    contour_idx = torch.arange(model.num_vertices)
    contour_n = torch.zeros(model.num_vertices, 2)
    direction = np.asarray(geometry.direction, float)
    history: list[float] = []
    terms: dict[str, float] = {}

    def energy(it: int, stage_mask: torch.Tensor | None):
        nonlocal contour_idx, contour_n
        dp = dpose if stage_mask is None else dpose * stage_mask
        out = posed(shape_p, dp, trans)
        v = out.vertices[0]
        pix = project(v, wgeom)
        if it % opts.contour_refresh == 0:
            vn = vertex_normals(v.detach().double().numpy(), faces)
            nd = np.abs(vn @ normal_t.double().numpy())
            sel = np.flatnonzero(nd < 0.35)
            contour_idx = torch.as_tensor(sel)
            n2 = (vn[sel] @ direction)[:, :2]  # outward normals in the image plane (mm axes)
            contour_n = torch.as_tensor(n2 / np.maximum(np.linalg.norm(n2, axis=1, keepdims=True), 1e-9),
                                        dtype=torch.float32)
        cpix = pix[contour_idx]
        tree = cKDTree(cpix.detach().numpy())
        _, nn = tree.query(bpts)
        nn = torch.as_tensor(nn)
        delta = (bpts_t - cpix[nn]) * scale_px
        if opts.point_to_line:  # distance to the contour's tangent line at the nearest vertex
            d_in = (delta * contour_n[nn]).sum(1)
        else:
            d_in = delta.norm(dim=1)
        d_out = sample_map(dt_out, pix)
        e_out = ((d_out / tau) ** 2).mean()
        e_in = ((d_in / tau) ** 2).mean()
        e = {"out": opts.w_out * e_out, "in": opts.w_in * e_in}
        s = shape_p
        e["shape"] = opts.w_shape * (((s - prior_mu) / (prior_sigma * sigma_span)) ** 2).sum()
        e["shape"] = e["shape"] + 100.0 * ((s - s.clamp(lo, hi)) ** 2).sum()
        e["pose"] = opts.w_pose * ((dp / pose_sig) ** 2).sum()
        j = out.joints[0]
        lmj = model.landmarks
        eh = v.new_zeros(())
        for side in ("L", "R"):
            if f"hip.{side}" in lmj and f"knee.{side}" in lmj and len(hand_v[side]):
                mid = 0.5 * (j[lmj[f"hip.{side}"]] + j[lmj[f"knee.{side}"]])
                hand = v[hand_v[side]].mean(0)
                d = hand - mid
                depth = d @ normal_t  # + posterior (the projection runs along +P)
                eh = eh + (depth.clamp(min=0.0) / 20.0) ** 2 + (
                    depth.clamp(max=0.0) / opts.hand_anterior_mm) ** 2
                if pose_estimate is None:  # the fixed lying pose: the hands also near mid-thigh height
                    eh = eh + ((d - depth * normal_t).norm() / 300.0) ** 2
        e["hand"] = opts.w_hand * eh
        if lm_items:
            el = sum((((project(j[k][None], wgeom)[0] - p) * scale_px).norm() / tau) ** 2 for k, p in lm_items)
            e["landmarks"] = opts.w_landmarks * el / len(lm_items)
        if target_stature is not None:
            rv = out.rest_vertices[0]
            up = torch.as_tensor([0.0, 0.0, 1.0])
            h = rv @ up
            e["height"] = opts.w_height * (((h.max() - h.min()) - target_stature) / tau) ** 2
        total = sum(e.values())
        return total, e

    n1, n2 = opts.stage1_iterations, opts.stage2_iterations
    total_it = n1 + n2
    stage1_mask = torch.zeros(len(pose_joints), 1)
    stage1_mask[stage1_idx] = 1.0
    it = 0
    stages: list[dict[str, Any]] = []
    for stage, n in ((1, n1), (2, n2)):
        conv = Convergence(tol=opts.converge_tol)  # stops the stage once flat; n stays the cap
        groups = [{"params": [dpose], "lr": opts.lr_pose},
                  {"params": [trans], "lr": opts.lr_translation_mm},
                  {"params": [shape_p], "lr": opts.lr_shape}]
        opt = torch.optim.Adam(groups)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, _rate_schedule(max(n, 1), opts.warmup_steps))
        shape_grad_mask = torch.zeros_like(shape_p)
        if hname is not None:
            shape_grad_mask[0, names.index(hname)] = 1.0
        for k in range(n):
            cancel.raise_if_cancelled()
            opt.zero_grad()
            total, e = energy(k, stage1_mask if stage == 1 else None)
            total.backward()
            if stage == 1 and shape_p.grad is not None:
                shape_p.grad.mul_(shape_grad_mask)  # only the height moves in stage 1
            opt.step()
            sched.step()
            history.append(float(total.detach()))
            it += 1
            if it % 5 == 0 or it == total_it:
                progress(0.95 * it / total_it, f"stage {stage}: energy {history[-1]:.3f}")
            if conv(history[-1]):
                break
        stages.append({"stage": stage, "iterations": conv.steps, "converged": conv.converged})
        if n:
            terms = {k: float(x.detach()) for k, x in e.items()}

    # -- result ---------------------------------------------------------------------------------
    with torch.no_grad():
        # depth (A-P), which the projection cannot see: the body's mid-depth in the DXA plane
        # (the skin's A-P extent centred on the plane through the origin; module docstring)
        v_n = posed(shape_p, dpose, trans).vertices[0] @ normal_t
        plane = float(np.asarray(geometry.origin, float) @ np.asarray(geometry.direction, float)[:, 2])
        trans += (plane - 0.5 * float(v_n.min() + v_n.max())) * normal_t
        out = posed(shape_p, dpose, trans)
        pose = ref_pose.clone()
        pose[0, pose_joints] += dpose
    verts = out.vertices[0].double().numpy()
    joints = out.joints[0].double().numpy()
    progress(0.97, "scoring the fit")
    sil_full = rasterize(project_np(verts, geometry), faces, full_mask.shape)
    score = iou(sil_full, full_mask)
    bmm = _boundary_distance_mm(sil_full, full_mask, geometry)
    flagged = score < opts.flag_below_iou
    reason = (f"IoU {score:.3f} below {opts.flag_below_iou:.2f}: the body model does not match "
              "the DXA silhouette (check the skin mask, the pose or an unusual body shape)") if flagged else ""
    shape_final = shape_p.detach().clamp(lo, hi)
    metrics = {"boundary_mm": bmm, "seconds": time.monotonic() - t0, "iterations": it,
               "converged": all(x["converged"] for x in stages if x["iterations"]), "stages": stages,
               "energy": terms, "work_spacing_mm": pix_mm}
    if pose_estimate is not None:
        metrics["pose_estimate"] = {"angles_deg": pose_estimate.angles, "limbs": pose_estimate.limbs}
    elif pose_note:
        metrics["pose_estimate"] = {"note": pose_note}
    progress(1.0, f"IoU {score:.3f}")
    return DxaFit(model.name, model.shape_to_dict(shape_final), pose[0].double().numpy(),
                  trans.detach().double().numpy(), transform, verts, joints, np.asarray(faces, np.int64),
                  flagged, reason, metrics, iou=score, history=history, skin_mask=full_mask)


def _rate_schedule(n: int, warmup: int):  # type: ignore[no-untyped-def]
    """The learning-rate factor at step ``k`` of a stage of ``n`` steps: a linear ramp over
    ``warmup`` steps times a cosine from 1 down to 0.1 at ``n``."""
    def factor(k: int) -> float:
        ramp = min(1.0, (k + 1) / warmup) if warmup > 0 else 1.0
        return ramp * (0.1 + 0.45 * (1.0 + np.cos(np.pi * min(k, n) / n)))
    return factor


def _boundary_distance_mm(a: NDArray, b: NDArray, geometry: Geometry) -> float:
    """Mean symmetric distance (mm) between the outlines of two masks."""
    if not a.any() or not b.any():
        return float("inf")
    sp = np.asarray(geometry.spacing, float)
    rc = (sp[1], sp[0])
    ba, bb = boundary_pixels(a).astype(int), boundary_pixels(b).astype(int)
    da = ndimage.distance_transform_edt(~_outline(b), sampling=rc)
    db = ndimage.distance_transform_edt(~_outline(a), sampling=rc)
    return float(0.5 * (da[ba[:, 1], ba[:, 0]].mean() + db[bb[:, 1], bb[:, 0]].mean()))


def _outline(m: NDArray) -> NDArray[np.bool_]:
    inner = ndimage.binary_erosion(m, structure=ndimage.generate_binary_structure(2, 1), border_value=0)
    return m & ~inner


def fit_dxa_job(mask: NDArray, geometry: Geometry, **kwargs: Any) -> Job[DxaFit]:
    """:func:`fit_dxa` as a job (progress + cancel)."""
    return Job("Fit the body to the DXA silhouette",
               lambda progress, cancel: fit_dxa(mask, geometry, progress=progress, cancel=cancel, **kwargs))

