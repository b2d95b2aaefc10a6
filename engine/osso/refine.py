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
  ``prior_translation_mm``, ``prior_log_scale`` (``prior_log_scale_groups`` per group).

**The bone region** (``bone_region``: R_B of :mod:`.region`, the bone image above a low
threshold): M_B is only the brightest X % of the bone image and leaves out most of the long
bones' shafts (on the phantoms the tibial shaft but for the line where the fibula overlaps
it, the forearms, the hands), so that a bone slid along its axis or shrunk keeps M_B
covered: on M_B alone a tibia's known displacement and scale (the refinement test's) was
recovered by 5-75 % on three phantoms, its scale hardly at all on one. Given R_B, E_cover
pulls the bones towards the uncovered pixels of R_B (it holds M_B) and E_out samples R_B's
distance transform with the firmer ``w_out_region``: the bones' outlines are fitted to the
whole bone the image shows (the same three phantoms: 64-90 % of the displacement recovered,
the scale within a tenth of its error; on 8 posed phantoms, seed 1313, the chain's inputs
the same: 3-D landmarks 15.4 -> 14.2 mm, in plane 9.0 -> 7.1 mm, the knee's 11-13 -> 6-7 mm).
The chain (:mod:`plugins.osso`) gives it; the metrics stay those of M_B.

A round (the assignment of uncovered pixels fixed) ends when L-BFGS converges or after
``lbfgs_iterations``; the refinement stops (converged) when the objective -- the energy at
a round's start with that configuration's own assignment -- has not fallen by
``tol_energy`` (or ``tol_energy_rel`` of itself) for ``patience`` rounds, or after
``max_rounds``, and keeps the parameters of the round with the lowest objective. A round
that raised the objective (its assignment went stale as the bones moved) is undone: the
next starts from the best configuration with half the L-BFGS iterations. (It used to judge
by the share of M_B uncovered, which a round may raise on its way to a better fit: on one
phantom the refinement stopped after its first round with nothing moved.)
:func:`refine_skeleton` returns the moved bones and joints.

**The forearms' depth** (:func:`forearm_depth`, ``RefineOptions.forearm_depth_weight``): the
one out-of-plane movement of a supine arm is the elbow's flexion, which lifts the forearm
and hand towards the viewer (anterior, -y) and shows in the projection only as a shorter
forearm. After the in-plane fit each forearm turns about its refined elbow so that its
elbow -> wrist rise is ``weight`` of the way from the body fit's rise to the rise its
foreshortening asks for (a forearm of the placed skeleton's 3-D length seen with its
refined projected length: ``sqrt(L^2 - L_p^2)``, when that is the higher one); its
projection is kept (a similarity about the elbow), and the hand moves with the wrist. Both
estimates are poor alone (the body fit leaves the forearm near the coronal plane, the
foreshortening confuses a turned bone with a shorter one); on 8 posed phantoms (seed 1313)
the mean of the two lowered the wrist landmarks' error (radial / ulnar styloids, MCP3) by
3-9 mm.

**Superficial bones** (:func:`superficial_depth`, ``RefineOptions.superficial_depth``, off by
default): where bone lies just under the skin -- the anterior tibial crest, the patella, the
olecranon -- the group moves along A-P so that the site lies within a soft-tissue band
(:data:`SUPERFICIAL_SITES`, mm) under the fitted body's skin (``skin_surface``: its mesh,
world LPS mm), measured along the A-P ray through the site. Off by default because the
benchmark's phantoms cannot confirm it: their true patellae lie 38 +- 8 mm in front of their
skin and their tibial crests 6 +- 4 mm (the learned skeleton's knee in the Anny body), and
the fitted arms' skin lies 15-20 mm anterior of the true arms', so on them the term moves
the bones away from the truth (8 posed phantoms, seed 1313: landmarks 16.6 -> 20.5 mm with
it on, the femora 13-19 mm and the forearms up to 34 mm moved).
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
    #: E_out's weight when a bone region R_B is given (its distance transform then; R_B holds
    #: nearly all of the bones' projection, so the bones may be held to it firmly)
    w_out_region: float = 0.5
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
    #: ``prior_log_scale`` of particular groups (the head: its skull's outline is clear in the
    #: image, but a head turned about the body axis -- which no in-plane move undoes -- made
    #: the group grow to cover its jaw and neck, by up to 19 %: skull top 20 mm on 8 posed
    #: phantoms, 13.5 mm with this; 14.7 mm fitted to M_B alone)
    prior_log_scale_groups: Mapping[str, float] = field(default_factory=lambda: {"head": 0.015})
    #: the cover term per this area of uncovered mask (mm^2): its weight does not depend on the pixel size
    cover_area_mm2: float = 100.0
    max_rounds: int = 25
    lbfgs_iterations: int = 15
    #: stop when the objective (the energy at a round's start, with that configuration's own
    #: assignment of uncovered pixels) has not fallen by ``tol_energy`` (absolute) or by
    #: ``tol_energy_rel`` of itself, whichever is more, for ``patience`` rounds
    tol_energy: float = 1e-3
    tol_energy_rel: float = 0.01
    patience: int = 2
    #: a group's projection is rasterised again only when it moved by more than this (mm, at its rim)
    reraster_mm: float = 0.25
    #: vertices per group in E_out and E_skin (a fixed stride through the group's vertices)
    vertex_points: int = 300
    #: groups that may move (None: all present); the others stay as placed
    groups: tuple[str, ...] | None = None
    #: the forearms' rise out of the image plane: this share of the way from the body fit's
    #: to the one their foreshortening asks for (:func:`forearm_depth`; 0: depth kept)
    forearm_depth_weight: float = 0.5
    #: move superficial bones into their soft-tissue band under the skin surface given to
    #: :func:`refine_skeleton` (:func:`superficial_depth`; module docstring: off by default)
    superficial_depth: bool = False


@dataclass
class GroupTransform:
    """One group's in-plane similarity (module docstring): ``theta_rad`` about the A-P axis
    (from +x Left towards +z Superior), ``translation_mm`` (x, z), ``log_scale``, about
    ``pivot_mm`` (x, y, z; world LPS); then ``post`` (4x4, world LPS mm, a rotation times a
    uniform scale plus a translation; ``None``: none), the 3-D turn of a forearm or hand out
    of the image plane (:func:`forearm_depth`)."""

    theta_rad: float
    translation_mm: NDArray[np.float64]
    log_scale: float
    pivot_mm: NDArray[np.float64]
    post: NDArray[np.float64] | None = None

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
        if self.post is not None:
            out = out @ self.post[:3, :3].T + self.post[:3, 3]
        return out

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"rotation_deg": float(np.degrees(self.theta_rad)),
                               "translation_mm": [float(v) for v in self.translation_mm], "scale": self.scale,
                               "pivot_mm": [float(v) for v in self.pivot_mm]}
        if self.post is not None:
            out["post_mm"] = [[float(v) for v in row] for row in self.post]
        return out


@dataclass
class RefineResult:
    """``bones`` (the refined meshes, same order and names; world LPS mm), ``joint_centres``
    (``{joint: (3,) mm}``), ``transforms`` (``{group: GroupTransform}``), ``history`` (the
    energy after each round), ``terms`` (the final energy terms), ``rounds``, ``converged``,
    ``seconds``, ``uncovered`` (the share of M_B left uncovered after each round),
    ``forearms`` (:func:`forearm_depth`'s report per side), ``superficial``
    (:func:`superficial_depth`'s report per group; empty when off), ``objective`` (the
    objective at the start of each round: the stop rule's measure)."""

    bones: list[Mesh]
    joint_centres: dict[str, NDArray[np.float64]]
    transforms: dict[str, GroupTransform]
    history: list[float] = field(default_factory=list)
    terms: dict[str, float] = field(default_factory=dict)
    rounds: int = 0
    converged: bool = False
    seconds: float = 0.0
    uncovered: list[float] = field(default_factory=list)
    forearms: dict[str, dict[str, float]] = field(default_factory=dict)
    superficial: dict[str, dict[str, float]] = field(default_factory=dict)
    objective: list[float] = field(default_factory=list)

    def metrics(self) -> dict[str, Any]:
        return {"rounds": self.rounds, "converged": self.converged, "seconds": self.seconds,
                "energy": self.history[-1] if self.history else float("nan"), "terms": dict(self.terms),
                "uncovered_share": self.uncovered[-1] if self.uncovered else float("nan"),
                "groups": {g: t.to_dict() for g, t in self.transforms.items()}, "forearms": dict(self.forearms),
                "superficial": dict(self.superficial)}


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
                    progress: Progress | None = None, cancel: CancelToken | None = None,
                    skin_surface: Mesh | None = None, bone_region: Any = None) -> RefineResult:
    """Refine posed ``bones`` (world LPS mm; BSM mesh names, see :mod:`.groups`) and their
    ``joint_centres`` (``{BSM joint: (3,) mm}``) to the bone mask ``bone_mask`` ``(ny, nx)`` on
    the DXA grid ``geometry``; ``skin_mask`` (M_S, same grid) keeps the bones inside the
    body; ``skin_surface`` (the fitted body's mesh, world LPS mm) is the skin of
    ``RefineOptions.superficial_depth``; ``bone_region`` (R_B of :mod:`.region`, same grid;
    ``None``: M_B alone) is the mask the bones' outlines are fitted to (module docstring). CPU, one torch thread, deterministic; 3-15 s
    measured on 2 shared cores for the 106 BSM bones on a 2 mm DXA grid (see the module
    docstring)."""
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

    # the mask the bones are fitted to: the bone region R_B where one is given (it holds M_B),
    # else M_B; its pixel positions (world x, z) and distance maps (mm)
    target = mb if bone_region is None else as_mask2d(bone_region, "bone region", shape) | mb
    rows, cols = np.nonzero(target)
    in_mb = mb[rows, cols]
    mpix = np.asarray(geometry.index_to_world(np.stack([cols, rows, np.zeros(len(rows))], 1)), float)
    m_xz = mpix[:, [0, 2]]
    dt_mb = ndimage.distance_transform_edt(~target, sampling=spacing_rc)
    w_out = opts.w_out if bone_region is None else opts.w_out_region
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
        scale_sigma = torch.as_tensor([opts.prior_log_scale_groups.get(g, opts.prior_log_scale) for g in moving],
                                      dtype=dt)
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
            terms["out"] = w_out * (cauchy(sample_map(dt_mb_t, px) ** 2, opts.out_sigma_mm)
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
                              + (prm[:, 3] / scale_sigma) ** 2).sum()
            return terms

        def current_meshes(prm: NDArray) -> list[Mesh]:
            return moved_meshes(bones, _transforms(prm, pivots, moving))

        history: list[float] = []
        uncovered: list[float] = []
        converged = False
        last_terms: dict[str, float] = {}
        rounds = 0
        objective: list[float] = []
        best: tuple[float, NDArray, dict[str, float], NDArray] | None = None  # (objective, params, terms, raw)
        cache: dict[str, tuple[NDArray, NDArray]] = {}  # group -> (raw parameters, its projection)
        fixed_proj = projection_mask([m for i, m in enumerate(bones)
                                      if not any(i in members[g] for g in moving)], geometry, shape)
        stalled = 0
        iterations, returned = opts.lbfgs_iterations, False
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
            uncovered.append(float(open_[in_mb].mean()))
            with torch.no_grad():
                dcur = transform(D0t, DGt, params * unit).numpy()
            tree = cKDTree(dcur[:, [0, 2]])
            dist, idx = tree.query(m_xz[open_], distance_upper_bound=opts.cover_radius_mm)
            ok = np.isfinite(dist)
            cover_idx = torch.as_tensor(idx[ok], dtype=torch.long)
            cover_xz = torch.as_tensor(m_xz[open_][ok], dtype=dt)
            # the objective at this configuration (its own assignment): what the stop rule and
            # the choice of the returned round compare (the uncovered share is a poor judge: a
            # round may cover less of M_B on its way to a better fit elsewhere)
            with torch.no_grad():
                now = {k: float(v) for k, v in energy(params, cover_idx, cover_xz).items()}
            objective.append(float(sum(now.values())))
            improved = best is None or objective[-1] < best[0] - max(opts.tol_energy, opts.tol_energy_rel * abs(best[0]))
            if improved:
                best, stalled = (objective[-1], prm_np, now, raw_np), 0
            elif not returned:  # (the best round evaluated again after a return is no new round)
                stalled += 1
                if objective[-1] < best[0]:
                    best = (objective[-1], prm_np, now, raw_np)
            if stalled >= opts.patience:
                converged = True
                break
            if rounds > opts.max_rounds:
                break
            if not improved and not returned and objective[-1] > best[0]:
                # the round overshot (its assignment went stale as the bones moved): go back
                # to the best configuration and take shorter L-BFGS rounds from there
                with torch.no_grad():
                    params.copy_(torch.as_tensor(best[3], dtype=dt))
                iterations, returned = max(2, iterations // 2), True
                continue
            returned = False
            opt = torch.optim.LBFGS([params], lr=1.0, max_iter=iterations, tolerance_grad=1e-9,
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
    forearms = forearm_depth(transforms, jc, opts.forearm_depth_weight) if opts.forearm_depth_weight > 0 else {}
    superficial = (superficial_depth(transforms, bones, skin_surface)
                   if opts.superficial_depth and skin_surface is not None else {})
    out_bones = moved_meshes(bones, transforms)
    joints = moved_joints(jc, transforms)
    progress(1.0, "skeleton refined to the bone mask")
    return RefineResult(out_bones, joints, transforms, history, last_terms, rounds, converged,
                        time.monotonic() - t0, uncovered, forearms, superficial, objective)


#: superficial bone sites: group stem -> (mesh stem, where on it, skin side, soft-tissue band
#: (min, max) mm under the skin); "{s}" is the side. The anterior tibial crest (the most
#: anterior tibia vertex of the middle 40 % of its length), the patella's most anterior
#: vertex and the olecranon (the ulna's most posterior vertex among its 15 % nearest the
#: elbow); bands from the usual soft-tissue thickness over them (a few mm to ~1 cm)
SUPERFICIAL_SITES: dict[str, tuple[str, str, str, tuple[float, float]]] = {
    "tibia_{s}": ("{s}_tibia", "crest", "anterior", (3.0, 10.0)),
    "femur_{s}": ("{s}_patella", "front", "anterior", (3.0, 12.0)),
    "forearm_{s}": ("ulna_{s}v", "olecranon", "posterior", (3.0, 12.0)),
}


def _superficial_site(v: NDArray, where: str, elbow: NDArray | None) -> NDArray[np.float64]:
    """The site (3,) on a bone's vertices ``v`` (module docstring, :data:`SUPERFICIAL_SITES`)."""
    if where == "crest":
        z = v[:, 2]
        lo, hi = z.min(), z.max()
        band = np.flatnonzero((z > lo + 0.3 * (hi - lo)) & (z < lo + 0.7 * (hi - lo)))
        band = band if len(band) else np.arange(len(v))  # a coarse mesh: no vertex mid-shaft
        return v[band[np.argmin(v[band, 1])]]
    if where == "front":
        return v[np.argmin(v[:, 1])]
    d = np.linalg.norm(v - (v.mean(0) if elbow is None else elbow), axis=1)
    near = np.flatnonzero(d <= np.quantile(d, 0.15))
    return v[near[np.argmax(v[near, 1])]]


def superficial_depth(transforms: dict[str, GroupTransform], bones: Sequence[Mesh], skin: Mesh,
                      sites: Mapping[str, tuple[str, str, str, tuple[float, float]]] | None = None
                      ) -> dict[str, dict[str, float]]:
    """Move each group with a superficial site (:data:`SUPERFICIAL_SITES`) along A-P so that
    the site of its bones (``bones``: the unrefined meshes; the site is found on them moved
    by ``transforms``) lies within its soft-tissue band under ``skin`` (a closed mesh, world
    LPS mm), measured along the A-P ray through the site to the skin on the site's side (the
    inside interval of the ray holding the site, or the nearest one). In place: composes an
    A-P translation into the group's ``post``. Returns ``{group: {"depth_mm", "moved_mm"}}``
    (depth before the move, + under the skin; the move, + posterior); groups whose site's
    ray misses the skin are left out."""
    from ..phantom.voxelize import intervals

    by_name = {m.name: m for m in bones}
    report: dict[str, dict[str, float]] = {}
    for s in ("r", "l"):
        for gk, (mesh_k, where, side, (lo, hi)) in (sites or SUPERFICIAL_SITES).items():
            g, name = gk.format(s=s), mesh_k.format(s=s)
            if g not in transforms or name not in by_name:
                continue
            t = transforms[g]
            v = t.apply(np.asarray(by_name[name].vertices, float))
            elbow = None
            if where == "olecranon" and f"humerus_{s}v" in by_name:
                hum = by_name[f"humerus_{s}v"].vertices
                ht = transforms.get(f"humerus_{s}")
                hv = ht.apply(np.asarray(hum, float)) if ht is not None else np.asarray(hum, float)
                elbow = hv[np.argmin(np.linalg.norm(hv - v.mean(0), axis=1))]
            p = _superficial_site(v, where, elbow)
            iv = intervals(skin.vertices, skin.faces, [p[0]], [p[2]])
            if len(iv.y_in) == 0:
                continue
            gap = np.maximum(iv.y_in - p[1], 0.0) + np.maximum(p[1] - iv.y_out, 0.0)
            j = int(np.argmin(gap))
            depth = float(p[1] - iv.y_in[j]) if side == "anterior" else float(iv.y_out[j] - p[1])
            move = float(np.clip(depth, lo, hi) - depth)  # + deeper
            dy = move if side == "anterior" else -move
            shift = np.eye(4)
            shift[1, 3] = dy
            t.post = shift if t.post is None else shift @ t.post
            report[g] = {"depth_mm": depth, "moved_mm": dy}
    return report


def moved_meshes(bones: Sequence[Mesh], transforms: Mapping[str, GroupTransform]) -> list[Mesh]:
    """``bones`` (same order and names) with each grouped mesh moved by its group's transform
    (meshes of no group in ``transforms`` are kept as they are)."""
    from .groups import group_of

    out = []
    for m in bones:
        t = transforms.get(group_of(m.name) or "")
        out.append(m if t is None else Mesh(t.apply(m.vertices), m.faces, name=m.name, color=m.color))
    return out


def _similarity_about(centre: NDArray, linear: NDArray, to: NDArray | None = None) -> NDArray[np.float64]:
    """4x4 of ``x -> to + linear (x - centre)`` (``to`` defaults to ``centre``)."""
    m = np.eye(4)
    m[:3, :3] = linear
    m[:3, 3] = (centre if to is None else to) - linear @ centre
    return m


def forearm_depth(transforms: dict[str, GroupTransform], joint_centres: Mapping[str, NDArray],
                  weight: float = 0.5) -> dict[str, dict[str, float]]:
    """Turn each refined forearm out of the image plane about its elbow (module docstring),
    in place: sets ``post`` of ``forearm_{s}`` (a similarity about the refined elbow that
    keeps the forearm's projection: its elbow -> wrist vector gets the new A-P rise and its
    in-plane part unchanged) and of ``hand_{s}`` (the same rotation, about the refined wrist,
    carried to the new wrist). ``joint_centres``: the placed (unrefined) joints ``{joint:
    (3,) mm}``, whose elbow -> wrist distance is the forearm's 3-D length. Returns per side
    ``{"rise_mm", "fit_rise_mm", "foreshortening_rise_mm"}`` (anterior positive, mm)."""
    from ..skeleton.geometry import rotation_between

    moved = moved_joints(joint_centres, transforms)
    report: dict[str, dict[str, float]] = {}
    for s in ("r", "l"):
        fg, hg, ek, wk = f"forearm_{s}", f"hand_{s}", f"elbow_{s}", f"radius_hand_{s}"
        if fg not in transforms or ek not in moved or wk not in moved:
            continue
        e, w = moved[ek], moved[wk]
        d = w - e
        length = float(np.linalg.norm(np.asarray(joint_centres[wk], float) - np.asarray(joint_centres[ek], float)))
        proj = float(np.hypot(d[0], d[2]))
        if proj < 1e-6:
            continue
        rise = -float(np.sqrt(max(length ** 2 - proj ** 2, 0.0)))  # -y: anterior, towards the viewer
        dy = float(d[1] + weight * (min(float(d[1]), rise) - d[1]))
        new = np.array([d[0], dy, d[2]])
        r = rotation_between(d, new)
        transforms[fg].post = _similarity_about(e, float(np.linalg.norm(new) / np.linalg.norm(d)) * r)
        if hg in transforms:
            transforms[hg].post = _similarity_about(w, r, e + new)
        report[s] = {"rise_mm": -dy, "fit_rise_mm": -float(d[1]), "foreshortening_rise_mm": -rise}
    return report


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
