"""Refinement of a posed skeleton to a DXA bone mask M_B (OSSO's stitched-puppet fit,
thesis section 3.3.5, on the in-plane degrees of freedom a projection shows).

The bones (world LPS mm) are split into groups (:mod:`.groups`). Each group ``g`` gets an
in-plane similarity about its pivot ``c_g`` (the centroid of its vertices): a rotation
``theta_g`` about the A-P axis, a translation ``t_g`` = (x, z) in mm and a log-scale ``s_g``::

    (x', z') = (x_c, z_c) + exp(s) R(theta) (x - x_c, z - z_c) + t,   y' = y_c + exp(s) (y - y_c)

so the group keeps its mean depth (A-P position, from the body) and its proportions. The
energy, minimised by L-BFGS (torch, CPU, float64, deterministic) in rounds::

    E = w_cover E_cover + w_out E_out + w_skin E_skin + w_stitch E_stitch + w_sym E_sym + E_prior

* ``E_cover`` (M_B -> skeleton, the thesis's chamfer from the mask): every bone-mask pixel
  the current projection leaves uncovered pulls the nearest bone surface point (vertices and
  face centroids) of the skeleton towards it (distances in units of ``cover_noise_mm``,
  robust: Cauchy with ``cover_sigma_mm``; pixels further than ``cover_radius_mm`` from any
  bone are left alone; per ``cover_area_mm2`` of mask, whatever the pixel size); the
  assignment is refreshed every round from the rasterised projection;
* ``E_out`` (skeleton -> M_B, weak): the bone vertices sample the distance transform of M_B
  (robust, ``out_sigma_mm``); weak because M_B is only the brightest X % of the bone image
  (OSSO's rule) and the bones legitimately reach beyond it;
* ``E_skin``: the bone vertices stay inside the skin mask M_S (its outside distance, robust
  with ``skin_sigma_mm``); each group's vertex terms are its mean over its vertices;
* ``E_stitch``: at each stitch joint the two groups' images of the joint centre coincide
  (``stitch_sigma_mm``);
* ``E_sym``: left and right groups keep the same scale (``sym_sigma``);
* ``E_prior``: towards the learned skeleton (no change): ``prior_rotation_rad``,
  ``prior_translation_mm``, ``prior_log_scale``.

A round (the assignment of uncovered pixels fixed) ends when L-BFGS converges or after
``lbfgs_iterations``; the refinement stops (converged) when the share of M_B the projection
leaves uncovered has not fallen by ``tol_cover`` (or ``tol_cover_rel`` of itself) for
``patience`` rounds, or after
``max_rounds``, and keeps the parameters of the round that covered most of M_B.
:func:`refine_skeleton` returns the moved bones and joints.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError
from ..geometry import Geometry
from ..jobs import CancelToken, Progress, no_progress
from ..mesh import Mesh
from .groups import GROUPS, STITCHES, SYMMETRIC_PAIRS, grouped
from .metrics import as_mask2d, projection_mask

#: joints that are no stitch, moved with one group
JOINT_GROUP = {"ground_pelvis": "pelvis", "patellofemoral_r": "femur_r", "patellofemoral_l": "femur_l",
               "subtalar_r": "foot_r", "subtalar_l": "foot_l", "mtp_r": "foot_r", "mtp_l": "foot_l",
               "radioulnar_r": "forearm_r", "radioulnar_l": "forearm_l"}


@dataclass
class RefineOptions:
    """Weights and stopping rule of :func:`refine_skeleton` (mm, rad)."""

    w_cover: float = 1.0
    cover_sigma_mm: float = 15.0
    cover_radius_mm: float = 40.0
    #: the distance of an uncovered pixel counted in units of this (mm): the cover term's scale
    cover_noise_mm: float = 3.0
    w_out: float = 0.05
    out_sigma_mm: float = 4.0
    w_skin: float = 0.5
    skin_sigma_mm: float = 5.0
    w_stitch: float = 1.0
    stitch_sigma_mm: float = 3.0
    w_sym: float = 1.0
    sym_sigma: float = 0.02
    prior_rotation_rad: float = 0.08
    prior_translation_mm: float = 30.0
    prior_log_scale: float = 0.06
    #: the cover term per this area of uncovered mask (mm^2): its weight does not depend on the pixel size
    cover_area_mm2: float = 100.0
    max_rounds: int = 25
    lbfgs_iterations: int = 15
    #: stop when the uncovered share of M_B has not fallen by ``tol_cover`` (absolute) or by
    #: ``tol_cover_rel`` of itself, whichever is more, for ``patience`` rounds
    tol_cover: float = 2e-4
    tol_cover_rel: float = 0.02
    patience: int = 2
    #: a group's projection is rasterised again only when it moved by more than this (mm, at its rim)
    reraster_mm: float = 0.25
    #: vertices per group in E_out and E_skin (a fixed stride through the group's vertices)
    vertex_points: int = 300
    #: groups that may move (None: all present); the others stay as placed
    groups: tuple[str, ...] | None = None


@dataclass
class GroupTransform:
    """One group's in-plane similarity (module docstring): ``theta_rad`` about the A-P axis
    (from +x Left towards +z Superior), ``translation_mm`` (x, z), ``log_scale``, about
    ``pivot_mm`` (x, y, z; world LPS)."""

    theta_rad: float
    translation_mm: NDArray[np.float64]
    log_scale: float
    pivot_mm: NDArray[np.float64]

    @property
    def scale(self) -> float:
        return float(np.exp(self.log_scale))

    def apply(self, points_mm: NDArray) -> NDArray[np.float64]:
        """The transformed points ``(N, 3)`` (world LPS mm)."""
        p = np.asarray(points_mm, float)
        c, s = np.cos(self.theta_rad), np.sin(self.theta_rad)
        k = self.scale
        d = p - self.pivot_mm
        out = np.empty_like(p)
        out[..., 0] = self.pivot_mm[0] + k * (c * d[..., 0] - s * d[..., 2]) + self.translation_mm[0]
        out[..., 2] = self.pivot_mm[2] + k * (s * d[..., 0] + c * d[..., 2]) + self.translation_mm[1]
        out[..., 1] = self.pivot_mm[1] + k * d[..., 1]
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"rotation_deg": float(np.degrees(self.theta_rad)),
                "translation_mm": [float(v) for v in self.translation_mm], "scale": self.scale,
                "pivot_mm": [float(v) for v in self.pivot_mm]}


@dataclass
class RefineResult:
    """``bones`` (the refined meshes, same order and names; world LPS mm), ``joint_centres``
    (``{joint: (3,) mm}``), ``transforms`` (``{group: GroupTransform}``), ``history`` (the
    energy after each round), ``terms`` (the final energy terms), ``rounds``, ``converged``,
    ``seconds``, ``uncovered`` (the share of M_B left uncovered after each round)."""

    bones: list[Mesh]
    joint_centres: dict[str, NDArray[np.float64]]
    transforms: dict[str, GroupTransform]
    history: list[float] = field(default_factory=list)
    terms: dict[str, float] = field(default_factory=dict)
    rounds: int = 0
    converged: bool = False
    seconds: float = 0.0
    uncovered: list[float] = field(default_factory=list)

    def metrics(self) -> dict[str, Any]:
        return {"rounds": self.rounds, "converged": self.converged, "seconds": self.seconds,
                "energy": self.history[-1] if self.history else float("nan"), "terms": dict(self.terms),
                "uncovered_share": self.uncovered[-1] if self.uncovered else float("nan"),
                "groups": {g: t.to_dict() for g, t in self.transforms.items()}}


def _face_points(mesh: Mesh) -> NDArray[np.float64]:
    """The vertices and face centroids of a mesh (surface points for the cover term: dense
    enough that the nearest one to a pixel lies across the outline)."""
    v = np.asarray(mesh.vertices, float)
    f = np.asarray(mesh.faces, np.int64)
    if len(f) == 0:
        return v
    return np.concatenate([v, v[f].mean(1)])


def refine_skeleton(bones: Sequence[Mesh], joint_centres: Mapping[str, Any], bone_mask: Any, geometry: Geometry,
                    skin_mask: Any = None, options: RefineOptions | None = None,
                    progress: Progress | None = None, cancel: CancelToken | None = None) -> RefineResult:
    """Refine posed ``bones`` (world LPS mm; BSM mesh names, see :mod:`.groups`) and their
    ``joint_centres`` (``{BSM joint: (3,) mm}``) to the bone mask ``bone_mask`` ``(ny, nx)`` on
    the DXA grid ``geometry``; ``skin_mask`` (M_S, same grid) keeps the bones inside the
    body. CPU, one torch thread, deterministic; 3-15 s measured on 2 shared cores for the
    106 BSM bones on a 2 mm DXA grid (see the module docstring)."""
    import torch
    from scipy import ndimage
    from scipy.spatial import cKDTree

    from ..body.model import cpu_fit_mode
    from ..fitting.silhouette import project, sample_map

    t0 = time.monotonic()
    opts = options or RefineOptions()
    progress = progress or no_progress()
    cancel = cancel or CancelToken()
    mb = as_mask2d(bone_mask, "bone mask")
    shape = mb.shape
    ms = None if skin_mask is None else as_mask2d(skin_mask, "skin mask", shape)
    if not mb.any():
        raise InputError("the DXA bone mask is empty: there is no bone to refine the skeleton to")
    bones = list(bones)
    members = grouped([m.name for m in bones])
    moving = [g for g in GROUPS if g in members and (opts.groups is None or g in opts.groups)]
    if not moving:
        raise InputError("none of the bones belongs to a refinement group (BSM bone names expected)")
    gi = {g: i for i, g in enumerate(moving)}
    G = len(moving)
    sp = np.asarray(geometry.spacing, float)
    spacing_rc = (sp[1], sp[0])
    pixel_area = float(sp[0] * sp[1])

    # points: vertices (E_out, E_skin) and dense surface points (E_cover), with their group
    verts, vgroup, dense, dgroup = [], [], [], []
    for g in moving:
        for i in members[g]:
            verts.append(np.asarray(bones[i].vertices, float))
            vgroup.append(np.full(len(bones[i].vertices), gi[g]))
            d = _face_points(bones[i])
            dense.append(d)
            dgroup.append(np.full(len(d), gi[g]))
    V0, VG = np.concatenate(verts), np.concatenate(vgroup)
    D0, DG = np.concatenate(dense), np.concatenate(dgroup)
    pivots = np.stack([V0[VG == k].mean(0) for k in range(G)])
    # the vertex terms on at most ``vertex_points`` vertices per group (a fixed stride)
    keep = np.concatenate([np.flatnonzero(VG == k)[::max(1, int(np.ceil(np.count_nonzero(VG == k)
                                                                        / opts.vertex_points)))]
                           for k in range(G)])
    V0, VG = V0[keep], VG[keep]

    # stitches between two groups, at least one of them moving
    stitches = []
    jc = {k: np.asarray(v, float) for k, v in joint_centres.items()}
    for joint, a, b in STITCHES:
        if joint in jc and (a in gi or b in gi) and a in members and b in members:
            stitches.append((joint, gi.get(a, -1), gi.get(b, -1)))
    pairs = [(gi[a], gi[b]) for a, b in SYMMETRIC_PAIRS if a in gi and b in gi]

    # mask pixel positions (world x, z) and distance maps (mm)
    rows, cols = np.nonzero(mb)
    mpix = np.asarray(geometry.index_to_world(np.stack([cols, rows, np.zeros(len(rows))], 1)), float)
    m_xz = mpix[:, [0, 2]]
    dt_mb = ndimage.distance_transform_edt(~mb, sampling=spacing_rc)
    dt_skin = None if ms is None or not ms.any() else ndimage.distance_transform_edt(~ms, sampling=spacing_rc)

    dt = torch.float64
    with cpu_fit_mode(threads=1):
        V0t, D0t = torch.as_tensor(V0, dtype=dt), torch.as_tensor(D0, dtype=dt)
        VGt, DGt = torch.as_tensor(VG), torch.as_tensor(DG)
        Ct = torch.as_tensor(pivots, dtype=dt)
        dt_mb_t = torch.as_tensor(dt_mb, dtype=dt)
        dt_skin_t = None if dt_skin is None else torch.as_tensor(dt_skin, dtype=dt)
        # parameters in mm: the rotation and the log-scale times the group's in-plane radius
        # (the displacement they cause at its rim), so that L-BFGS sees a well-scaled problem
        radius = np.array([np.sqrt(np.mean(np.sum((V0[VG == k][:, [0, 2]] - pivots[k, [0, 2]]) ** 2, 1)))
                           for k in range(G)])
        radius = np.maximum(radius, 5.0)
        unit = torch.as_tensor(np.stack([1.0 / radius, np.ones(G), np.ones(G), 1.0 / radius], 1), dtype=dt)
        params = torch.zeros(G, 4, dtype=dt, requires_grad=True)  # (theta, tx, tz, log-scale) / unit
        # each group's vertex terms are its mean (a hand of 27 small bones weighs as a femur)
        v_weight = 1.0 / torch.bincount(VGt, minlength=G).to(dt)[VGt]

        def transform(p: torch.Tensor, g: torch.Tensor, prm: torch.Tensor) -> torch.Tensor:
            """Points (N, 3) of groups ``g`` (N,) under ``prm`` (G, 4); g = -1: unmoved."""
            moved = g >= 0
            gg = g.clamp(min=0)
            th, tx, tz, ls = (prm[gg, k] for k in range(4))
            k = torch.exp(ls)
            c = Ct[gg]
            d = p - c
            cs, sn = torch.cos(th), torch.sin(th)
            x = c[:, 0] + k * (cs * d[:, 0] - sn * d[:, 2]) + tx
            z = c[:, 2] + k * (sn * d[:, 0] + cs * d[:, 2]) + tz
            y = c[:, 1] + k * d[:, 1]
            out = torch.stack([x, y, z], 1)
            return torch.where(moved[:, None], out, p)

        def cauchy(d2: torch.Tensor, sigma: float) -> torch.Tensor:
            return sigma * sigma * torch.log1p(d2 / (sigma * sigma))

        sj_p = torch.as_tensor(np.array([jc[j] for j, _, _ in stitches]).reshape(-1, 3), dtype=dt)
        sj_a = torch.as_tensor([a for _, a, _ in stitches], dtype=torch.long)
        sj_b = torch.as_tensor([b for _, _, b in stitches], dtype=torch.long)
        sym_a = torch.as_tensor([a for a, _ in pairs], dtype=torch.long)
        sym_b = torch.as_tensor([b for _, b in pairs], dtype=torch.long)

        def energy(raw: torch.Tensor, cover_idx: torch.Tensor, cover_xz: torch.Tensor) -> dict[str, torch.Tensor]:
            prm = raw * unit
            terms: dict[str, torch.Tensor] = {}
            if len(cover_idx):
                p = transform(D0t[cover_idx], DGt[cover_idx], prm)
                d2 = (p[:, 0] - cover_xz[:, 0]) ** 2 + (p[:, 2] - cover_xz[:, 1]) ** 2
                terms["cover"] = opts.w_cover * cauchy(d2, opts.cover_sigma_mm).sum() * (
                    pixel_area / opts.cover_area_mm2) / opts.cover_noise_mm ** 2
            else:
                terms["cover"] = prm.sum() * 0.0
            v = transform(V0t, VGt, prm)
            px = project(v, geometry)
            terms["out"] = opts.w_out * (cauchy(sample_map(dt_mb_t, px) ** 2, opts.out_sigma_mm)
                                         * v_weight).sum() / opts.out_sigma_mm ** 2
            if dt_skin_t is not None:
                terms["skin"] = opts.w_skin * (cauchy(sample_map(dt_skin_t, px) ** 2, opts.skin_sigma_mm)
                                               * v_weight).sum() / opts.skin_sigma_mm ** 2
            pa, pb = transform(sj_p, sj_a, prm), transform(sj_p, sj_b, prm)
            terms["stitch"] = opts.w_stitch * ((pa[:, 0] - pb[:, 0]) ** 2 + (pa[:, 2] - pb[:, 2]) ** 2).sum() / (
                opts.stitch_sigma_mm ** 2)
            terms["symmetry"] = opts.w_sym * ((prm[sym_a, 3] - prm[sym_b, 3]) ** 2).sum() / opts.sym_sigma ** 2
            terms["prior"] = ((prm[:, 0] / opts.prior_rotation_rad) ** 2
                              + (prm[:, 1] ** 2 + prm[:, 2] ** 2) / opts.prior_translation_mm ** 2
                              + (prm[:, 3] / opts.prior_log_scale) ** 2).sum()
            return terms

        def current_meshes(prm: NDArray) -> list[Mesh]:
            tr = _transforms(prm, pivots, moving)
            out = []
            for i, m in enumerate(bones):
                g = next((g for g in moving if i in members[g]), None)
                out.append(m if g is None else Mesh(tr[g].apply(m.vertices), m.faces, name=m.name, color=m.color))
            return out

        history: list[float] = []
        uncovered: list[float] = []
        converged = False
        last_terms: dict[str, float] = {}
        rounds = 0
        best: tuple[float, NDArray, dict[str, float]] | None = None  # (uncovered, params, terms)
        cache: dict[str, tuple[NDArray, NDArray]] = {}  # group -> (raw parameters, its projection)
        fixed_proj = projection_mask([m for i, m in enumerate(bones)
                                      if not any(i in members[g] for g in moving)], geometry, shape)
        stalled = 0
        for rounds in range(1, opts.max_rounds + 2):
            cancel.raise_if_cancelled()
            raw_np = params.detach().numpy().copy()
            prm_np = raw_np * unit.numpy()
            meshes = current_meshes(prm_np)
            proj = fixed_proj.copy()
            for g in moving:  # a group moved by less than ``reraster_mm`` keeps its last projection
                k = gi[g]
                if g not in cache or np.abs(raw_np[k] - cache[g][0]).max() > opts.reraster_mm:
                    cache[g] = (raw_np[k], projection_mask([meshes[i] for i in members[g]], geometry, shape))
                proj |= cache[g][1]
            open_ = ~proj[rows, cols]
            uncovered.append(float(open_.mean()))
            if best is None or uncovered[-1] < best[0] - max(opts.tol_cover, opts.tol_cover_rel * best[0]):
                best, stalled = (uncovered[-1], prm_np, dict(last_terms)), 0
            else:
                stalled += 1
                if uncovered[-1] < best[0]:
                    best = (uncovered[-1], prm_np, dict(last_terms))
            if stalled >= opts.patience:
                converged = True
                break
            if rounds > opts.max_rounds:
                break
            with torch.no_grad():
                dcur = transform(D0t, DGt, params * unit).numpy()
            tree = cKDTree(dcur[:, [0, 2]])
            dist, idx = tree.query(m_xz[open_], distance_upper_bound=opts.cover_radius_mm)
            ok = np.isfinite(dist)
            cover_idx = torch.as_tensor(idx[ok], dtype=torch.long)
            cover_xz = torch.as_tensor(m_xz[open_][ok], dtype=dt)
            opt = torch.optim.LBFGS([params], lr=1.0, max_iter=opts.lbfgs_iterations, tolerance_grad=1e-9,
                                    tolerance_change=1e-12, history_size=20, line_search_fn="strong_wolfe")

            def closure() -> torch.Tensor:
                opt.zero_grad()
                e = sum(energy(params, cover_idx, cover_xz).values())
                e.backward()
                return e

            opt.step(closure)
            with torch.no_grad():
                terms = energy(params, cover_idx, cover_xz)
            last_terms = {k: float(v) for k, v in terms.items()}
            history.append(float(sum(last_terms.values())))
            progress(min(0.95, rounds / opts.max_rounds), f"refinement round {rounds}: {100 * uncovered[-1]:.1f} % "
                                                           "of the bone mask uncovered")
        assert best is not None
        prm_np, last_terms = best[1], best[2]
    transforms = _transforms(prm_np, pivots, moving)
    out_bones = current_meshes(prm_np)
    joints = moved_joints(jc, transforms)
    progress(1.0, "skeleton refined to the bone mask")
    return RefineResult(out_bones, joints, transforms, history, last_terms, rounds, converged,
                        time.monotonic() - t0, uncovered)


def _transforms(prm: NDArray, pivots: NDArray, moving: Sequence[str]) -> dict[str, GroupTransform]:
    return {g: GroupTransform(float(prm[k, 0]), np.array([prm[k, 1], prm[k, 2]], float), float(prm[k, 3]),
                              np.asarray(pivots[k], float)) for k, g in enumerate(moving)}


def moved_joints(jc: Mapping[str, NDArray], transforms: Mapping[str, GroupTransform]) -> dict[str, NDArray[np.float64]]:
    """Joint centres after the refinement: a stitch joint at the mean of its two groups'
    images of it, another joint with its group, the rest unchanged."""
    out = {}
    stitch = {j: (a, b) for j, a, b in STITCHES}
    for j, p in jc.items():
        p = np.asarray(p, float)
        if j in stitch:
            imgs = [transforms[g].apply(p[None])[0] if g in transforms else p for g in stitch[j]]
            out[j] = 0.5 * (imgs[0] + imgs[1])
        elif JOINT_GROUP.get(j) in transforms:
            out[j] = transforms[JOINT_GROUP[j]].apply(p[None])[0]
        else:
            out[j] = p
    return out
