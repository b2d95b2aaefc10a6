"""Register the body model to any surface mesh (fit 3): scans, other body models' outputs.

The target is any triangle mesh in world LPS mm (OBJ/PLY/STL read by
:func:`engine.io.mesh.read_mesh`), of any topology and resolution, possibly with holes or
clutter. It is seen only through ``samples`` area-uniform points with face normals, so
nothing depends on its vertex count or connectivity. Three stages, all in LPS mm:

1. **placement**: the start pose (the model's rest pose or the lying reference pose,
   whichever lies nearer the target after matching stature and bounding-box centres), then
   translation, root rotation and stature fitted;
2. **shape and pose**: phenotypes, the rotations of the landmark joints (root free, the
   others under a broad Gaussian prior ``pose_sigma_rad`` around the start) and the
   translation, on symmetric distances (target points -> model surface and model vertices ->
   target, point-to-plane plus ``point_weight`` point-to-point) with robust Geman-McClure
   weights whose scale shrinks from ``robust_start_mm`` to ``robust_end_mm``;
3. **free-form** (optional): per-vertex offsets with Laplacian regularisation on the model
   fit (:func:`engine.fitting.points.free_form_fit`), giving a mesh of the model's topology
   that follows the target closely (``registered_vertices``; ``offsets_mm`` per vertex).

So predictors that need the body model's topology accept meshes of any topology. Metrics
(area-uniform samples both ways, exact point-to-triangle distances): ``mean_mm`` / ``p95_mm``
target -> fitted model, ``fit_to_scan_mean_mm`` / ``fit_to_scan_p95_mm`` fitted model ->
target, the same for the free-form fit (``registered_*``), and ``volume_diff_pct`` =
(V(fit) - V(target)) / V(target) (``None`` when the target is not closed).

Meshes from outside Intus may use other units or axes: ``units`` (``"mm"``, ``"m"``,
``"cm"``, ``"auto"``: a body less than 10 units tall is in metres, less than 300 in cm) and
``frame`` (``"lps"``, or ``"y-up"``: +Y up, +Z the subject's front, +X the subject's left, as
SMPL and most graphics tools) map the target into LPS mm first; the map is stored as
``input_transform`` and everything reported is in LPS mm.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from ..errors import InputError
from ..jobs import CancelToken, Job, Progress, no_progress
from ..mesh import Mesh
from ..body.model import BodyModel, WorldTransform, cpu_fit_mode
from .common import Convergence, lying_pose, shape_prior
from .points import SurfaceTerms, distance_flag, free_form_fit, point_to_surface, surface_samples
from .base import BodyFit, read_fit_folder, write_fit_folder

#: +Y up, +Z front, +X the subject's left (SMPL, glTF, most graphics tools) -> LPS
Y_UP_TO_LPS = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


@dataclass
class MeshFitOptions:
    """Schedule and weights of :func:`fit_mesh`."""

    samples: int = 4000  # target points the fit sees
    placement_iterations: int = 20
    pose_iterations: int = 100
    free_iterations: int = 60  # 0: no free-form stage
    lr_shape: float = 0.02
    lr_pose: float = 0.03
    lr_translation_mm: float = 3.0
    lr_offsets_mm: float = 1.0
    w_model_to_scan: float = 1.0  # symmetric distances: both directions count alike
    w_shape: float = 0.02
    w_pose: float = 0.02
    pose_sigma_rad: float = 0.6  # broad: any pose (standing, lying, sitting)
    distal_sigma_rad: float = 0.2  # wrists and ankles: hands and feet follow the limbs
    point_weight: float = 0.1  # point-to-point share of the residual (stops sliding)
    robust_start_mm: float = 60.0
    robust_end_mm: float = 15.0
    max_pair_mm: float = 150.0
    max_normal_angle_deg: float | None = 60.0  # pairs whose normals differ more are ignored
    normal_refresh: int = 8
    w_laplacian: float = 5.0
    w_tangential: float = 0.2
    metric_samples: int = 10000
    flag_mean_mm: float = 15.0
    flag_p95_mm: float = 40.0


@dataclass
class MeshFit(BodyFit):
    """The body model registered to a surface mesh (:class:`BodyFit`, kind ``"mesh"``);
    geometry in world LPS mm.

    ``vertices``: the model fit (shape + pose); ``registered_vertices``: the free-form fit on
    it (the model's topology, following the target; equal to ``vertices`` without the
    free-form stage); ``offsets_mm`` their difference (N, 3); ``input_transform``: the map
    applied to the target's coordinates before fitting (identity for LPS mm meshes).
    """

    kind = "mesh"

    registered_vertices: NDArray[np.float64] = field(kw_only=True)
    input_transform: WorldTransform = field(default_factory=lambda: WorldTransform(scale=1.0), kw_only=True)

    @property
    def offsets_mm(self) -> NDArray[np.float64]:
        return self.registered_vertices - self.vertices

    def registered_mesh(self, name: str = "registered surface") -> Mesh:
        return Mesh(self.registered_vertices, self.faces, name=name)

    def save(self, folder: str | Path) -> None:
        params = dict(self.base_params(), input_transform=self.input_transform.to_dict())
        arrays = dict(self.base_arrays(), registered_vertices=self.registered_vertices)
        write_fit_folder(folder, params, arrays,
                         {"body.ply": self.mesh(), "registered.ply": self.registered_mesh()}, self.metrics)

    @classmethod
    def load(cls, folder: str | Path) -> "MeshFit":
        params, a, metrics = read_fit_folder(folder, "the mesh fit")
        try:
            return cls(**cls.base_fields(params, a), registered_vertices=a["registered_vertices"], metrics=metrics,
                       input_transform=WorldTransform.from_dict(params["input_transform"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"cannot read the mesh fit ({exc})", Path(folder)) from exc


# -- the target ---------------------------------------------------------------------------------

def input_transform(vertices: NDArray, units: str = "auto", frame: str = "lps") -> WorldTransform:
    """The map of a mesh's coordinates into LPS mm (see the module docstring)."""
    v = np.asarray(vertices, float)
    if frame == "lps":
        rot = np.eye(3)
    elif frame == "y-up":
        rot = Y_UP_TO_LPS
    else:
        raise InputError(f"unknown mesh frame {frame!r}: 'lps' (Intus world) or 'y-up' (+Y up, +Z front)")
    scales = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
    if units == "auto":
        extent = float(np.ptp(v, axis=0).max()) if len(v) else 0.0
        scale = 1000.0 if extent < 10.0 else 10.0 if extent < 300.0 else 1.0
    elif units in scales:
        scale = scales[units]
    else:
        raise InputError(f"unknown mesh units {units!r}: mm, cm, m or auto")
    return WorldTransform(rot, np.zeros(3), scale)


def is_closed(faces: NDArray) -> bool:
    """Every edge shared by exactly two triangles (a closed surface, whose volume is defined)."""
    f = np.asarray(faces, np.int64)
    if not len(f):
        return False
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return bool(np.all(counts == 2))


def _signed_volume(v: NDArray, f: NDArray) -> float:
    from ..surface import signed_volume

    return float(signed_volume(np.asarray(v, float), np.asarray(f, np.int64)))


def surface_distances(a_vertices: NDArray, a_faces: NDArray, b_vertices: NDArray, b_faces: NDArray,
                      samples: int = 10000, seed: int = 0) -> dict[str, float]:
    """Distances (mm) between two surfaces from area-uniform samples, both ways:
    ``a_to_b_mean``, ``a_to_b_p95``, ``b_to_a_mean``, ``b_to_a_p95``."""
    pa, _ = surface_samples(a_vertices, a_faces, samples, seed)
    pb, _ = surface_samples(b_vertices, b_faces, samples, seed + 1)
    dab = point_to_surface(pa, b_vertices, b_faces)
    dba = point_to_surface(pb, a_vertices, a_faces)
    return {"a_to_b_mean": float(dab.mean()), "a_to_b_p95": float(np.percentile(dab, 95)),
            "b_to_a_mean": float(dba.mean()), "b_to_a_p95": float(np.percentile(dba, 95))}


# -- the fit ------------------------------------------------------------------------------------

def fit_mesh(target: Mesh, model: BodyModel | None = None, *, sex: str | None = None, free_form: bool = True,
             units: str = "auto", frame: str = "lps", start_pose: str = "auto",
             options: MeshFitOptions | None = None, progress: Progress | None = None,
             cancel: CancelToken | None = None) -> MeshFit:
    """Register ``model`` (default: the shared Anny model) to the surface mesh ``target``.

    ``sex`` 'F'/'M' when known (a prior on Anny's gender); ``free_form``: run the free-form
    stage; ``units`` / ``frame``: how ``target``'s coordinates map to LPS mm (module
    docstring); ``start_pose``: ``"rest"`` (the model's zero pose), ``"lying"`` (arms along
    the body) or ``"auto"`` (the nearer of the two). Runs on the CPU in seconds.
    """
    with cpu_fit_mode(threads=1):
        return _fit_mesh(target, model, sex, free_form, units, frame, start_pose, options, progress, cancel)


def _fit_mesh(target, model, sex, free_form, units, frame, start_pose, options, progress, cancel) -> MeshFit:  # type: ignore[no-untyped-def]
    t0 = time.monotonic()
    opts = options or MeshFitOptions()
    progress = progress or no_progress()
    cancel = cancel or CancelToken()
    if not isinstance(target, Mesh):
        raise InputError(f"fit_mesh needs a Mesh, not a {type(target).__name__}")
    if len(target.faces) < 20:
        raise InputError(f"mesh {target.name!r} has only {len(target.faces)} triangles: no body to fit")
    if start_pose not in ("auto", "rest", "lying"):
        raise InputError(f"start_pose must be 'auto', 'rest' or 'lying', got {start_pose!r}")
    to_world = input_transform(target.vertices, units, frame)
    tv = to_world.apply_np(target.vertices)
    tf = np.asarray(target.faces, np.int64)
    area = np.linalg.norm(np.cross(tv[tf[:, 1]] - tv[tf[:, 0]], tv[tf[:, 2]] - tv[tf[:, 0]]), axis=1)
    if not area.sum() > 0:
        raise InputError(f"mesh {target.name!r} has no surface area (degenerate triangles)")
    tf = tf[area > 0]
    if model is None:
        from ..body.anny_model import anny_model

        model = anny_model()
    pts, nrm = surface_samples(tv, tf, opts.samples, seed=0)
    if _signed_volume(tv, tf) < 0:  # faces wound inwards: turn the normals out
        nrm = -nrm
    faces = model.faces
    terms = SurfaceTerms(pts, nrm, faces, model.num_vertices, max_pair_mm=opts.max_pair_mm,
                         refresh=opts.normal_refresh, robust_mm=opts.robust_start_mm,
                         point_weight=opts.point_weight, max_normal_angle_deg=opts.max_normal_angle_deg)
    progress(0.02, f"target: {len(tv)} vertices, {len(tf)} triangles")

    # -- priors, parameters, start ------------------------------------------------------------
    names = model.shape_names
    s0, prior_mu, prior_sigma = shape_prior(model, sex)
    lo = torch.as_tensor(model.shape_ranges[:, 0], dtype=torch.float32)
    hi = torch.as_tensor(model.shape_ranges[:, 1], dtype=torch.float32)
    span = (hi - lo)[None]
    lm_names = list(model.landmarks)
    pose_joints = [model.landmarks[k] for k in lm_names]
    root = model.landmarks.get("pelvis", 0)
    distal = ("wrist.L", "wrist.R", "ankle.L", "ankle.R")
    prior_w = torch.as_tensor([0.0 if k == "pelvis" or model.landmarks[k] == root else
                               1.0 / (opts.distal_sigma_rad if k in distal else opts.pose_sigma_rad)
                               for k in lm_names])[:, None]
    transform = model.native_transform
    zero_dp = torch.zeros(len(pose_joints), 3)
    extent = np.ptp(tv, axis=0)
    centre = 0.5 * (tv.min(0) + tv.max(0))

    def posed(ref: torch.Tensor, shape: torch.Tensor, dp: torch.Tensor, trans: torch.Tensor):
        pose = ref.clone()
        pose[0, pose_joints] = pose[0, pose_joints] + dp
        return model(shape.clamp(lo, hi), pose, transform, trans[None])

    # the lying start holds the arms well out (22 / 28 degrees): arms start beside the
    # target's and close in, instead of starting in the thighs and staying caught there
    candidates = {"rest": model.zero_pose(), "lying": lying_pose(model, s0, 22.0, 28.0, 6.0)}
    if start_pose != "auto":
        candidates = {start_pose: candidates[start_pose]}
    best: tuple[float, str, torch.Tensor, torch.Tensor, NDArray] | None = None
    with torch.no_grad():
        for label, ref in candidates.items():
            s = s0.clone()
            if "height" in names:  # match the target's extent along S
                hi_idx = names.index("height")
                a, b = float(lo[hi_idx]), float(hi[hi_idx])
                for _ in range(12):
                    s[0, hi_idx] = 0.5 * (a + b)
                    vz = posed(ref, s, zero_dp, torch.zeros(3)).vertices[0, :, 2]
                    if float(vz.max() - vz.min()) < extent[2]:
                        a = float(s[0, hi_idx])
                    else:
                        b = float(s[0, hi_idx])
            v = posed(ref, s, zero_dp, torch.zeros(3)).vertices[0].double().numpy()
            shift = centre - 0.5 * (v.min(0) + v.max(0))
            d1 = terms.tree.query(v + shift)[0]
            d2 = point_to_surface(pts[:: max(1, len(pts) // 2000)], v + shift, faces, k=4)
            score = float(np.mean(np.minimum(d1, 100.0)) + np.mean(np.minimum(d2, 100.0)))
            if best is None or score < best[0]:
                best = (score, label, ref, s, shift)
    assert best is not None
    _, start_label, ref_pose, s_start, shift = best

    shape_p = s_start.clone().requires_grad_(True)
    dpose = torch.zeros(len(pose_joints), 3, requires_grad=True)
    trans = torch.as_tensor(shift, dtype=torch.float32).requires_grad_(True)
    total_steps = opts.placement_iterations + opts.pose_iterations + (opts.free_iterations if free_form else 0)
    step = [0]

    def tick(stage: str, energy: float) -> None:
        step[0] += 1
        if step[0] % 5 == 0:
            progress(0.03 + 0.9 * step[0] / max(total_steps, 1), f"{stage}: energy {energy:.3f}")

    def stage(n: int, placement: bool, label: str) -> None:
        groups = [{"params": [dpose], "lr": opts.lr_pose}, {"params": [trans], "lr": opts.lr_translation_mm},
                  {"params": [shape_p], "lr": opts.lr_shape}]
        opt = torch.optim.Adam(groups)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(n, 1), eta_min=0.1 * opts.lr_pose)
        pose_mask = torch.zeros(len(pose_joints), 1)
        pose_mask[pose_joints.index(root) if root in pose_joints else 0] = 1.0
        shape_mask = torch.zeros_like(shape_p)
        if "height" in names:
            shape_mask[0, names.index("height")] = 1.0
        terms.reset()
        # placement (fixed robust scale) stops once flat; the annealed stage runs its schedule,
        # since its objective changes with the scale until the last step
        conv = Convergence()
        for it in range(n):
            cancel.raise_if_cancelled()
            if placement:
                terms.robust_mm = opts.robust_start_mm
            else:  # anneal the robust scale
                f = it / max(n - 1, 1)
                terms.robust_mm = opts.robust_start_mm * (opts.robust_end_mm / opts.robust_start_mm) ** f
            opt.zero_grad()
            dp = dpose * pose_mask if placement else dpose
            v = posed(ref_pose, shape_p, dp, trans).vertices[0]
            e1, e2 = terms(v, it)
            s = shape_p
            e = e1 + opts.w_model_to_scan * e2
            e = e + opts.w_shape * (((s - prior_mu) / (prior_sigma * span)) ** 2).sum()
            e = e + 100.0 * ((s - s.clamp(lo, hi)) ** 2).sum()
            e = e + opts.w_pose * ((prior_w * dp) ** 2).sum()
            e.backward()
            if placement and shape_p.grad is not None:
                shape_p.grad.mul_(shape_mask)  # only the stature moves while placing
            opt.step()
            sched.step()
            tick(label, float(e.detach()))
            if placement and conv(float(e.detach())):
                break
        stages.append({"stage": label, "iterations": it + 1 if n else 0,
                       "converged": conv.converged if placement else None})  # None: ran its schedule

    stages: list[dict[str, Any]] = []
    stage(opts.placement_iterations, True, "placement")
    stage(opts.pose_iterations, False, "shape and pose")
    with torch.no_grad():
        out = posed(ref_pose, shape_p, dpose, trans)
        s_fit = out.vertices[0]
    if free_form and opts.free_iterations > 0:
        free_terms = SurfaceTerms(pts, nrm, faces, model.num_vertices, max_pair_mm=opts.max_pair_mm / 3,
                                  refresh=opts.normal_refresh, robust_mm=opts.robust_end_mm,
                                  max_normal_angle_deg=opts.max_normal_angle_deg)
        conv = Convergence()
        reg = free_form_fit(s_fit, free_terms, opts.free_iterations, lr_mm=opts.lr_offsets_mm,
                            w_model_to_scan=opts.w_model_to_scan, w_laplacian=opts.w_laplacian,
                            w_tangential=opts.w_tangential, cancel=cancel,
                            tick=lambda e: tick("free-form", e), convergence=conv)
        stages.append({"stage": "free-form", "iterations": conv.steps, "converged": conv.converged})
    else:
        reg = s_fit.clone()

    # -- metrics --------------------------------------------------------------------------------
    progress(0.95, "scoring the registration")
    sv, rv = s_fit.double().numpy(), reg.double().numpy()
    d_fit = surface_distances(tv, tf, sv, faces, opts.metric_samples)
    free = bool(free_form and opts.free_iterations > 0)
    d_reg = surface_distances(tv, tf, rv, faces, opts.metric_samples) if free else d_fit
    closed = is_closed(tf)
    v_target = abs(_signed_volume(tv, tf)) if closed else None
    v_fit, v_reg = abs(_signed_volume(sv, faces)), abs(_signed_volume(rv, faces))
    metrics: dict[str, Any] = {
        "mean_mm": d_fit["a_to_b_mean"], "p95_mm": d_fit["a_to_b_p95"],
        "fit_to_scan_mean_mm": d_fit["b_to_a_mean"], "fit_to_scan_p95_mm": d_fit["b_to_a_p95"],
        "registered_mean_mm": d_reg["a_to_b_mean"], "registered_p95_mm": d_reg["a_to_b_p95"],
        "registered_to_scan_mean_mm": d_reg["b_to_a_mean"], "registered_to_scan_p95_mm": d_reg["b_to_a_p95"],
        "volume_l": v_fit * 1e-6, "registered_volume_l": v_reg * 1e-6,
        "target_volume_l": None if v_target is None else v_target * 1e-6,
        "volume_diff_pct": None if not v_target else 100.0 * (v_fit - v_target) / v_target,
        "registered_volume_diff_pct": None if not v_target else 100.0 * (v_reg - v_target) / v_target,
        "target_closed": closed, "target_vertices": int(len(tv)), "target_faces": int(len(tf)),
        "samples": int(len(pts)), "start_pose": start_label, "free_form": free,
        "seconds": time.monotonic() - t0, "stages": stages,
    }
    flagged, reason = distance_flag(metrics["mean_mm"], metrics["p95_mm"], opts.flag_mean_mm, opts.flag_p95_mm,
                                    f"the mesh {target.name!r}")
    pose = ref_pose.clone()
    pose[0, pose_joints] += dpose.detach()
    progress(1.0, f"mean distance {metrics['mean_mm']:.1f} mm")
    return MeshFit(model.name, model.shape_to_dict(shape_p.detach().clamp(lo, hi)), pose[0].double().numpy(),
                   trans.detach().double().numpy(), transform, sv, out.joints[0].double().numpy(),
                   np.asarray(faces, np.int64), flagged, reason, metrics, registered_vertices=rv,
                   input_transform=to_world)


def fit_mesh_job(target: Mesh, **kwargs: Any) -> Job[MeshFit]:
    """:func:`fit_mesh` as a job (progress + cancel)."""
    return Job(f"Register the body model to {target.name}",
               lambda progress, cancel: fit_mesh(target, progress=progress, cancel=cancel, **kwargs))
