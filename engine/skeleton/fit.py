"""Fit the rig's pose ``q`` to a posed body mesh (SKEL's skeleton fit, thesis section 4.6.3).

The unknowns are BSM's 49 coordinates (46 pose DOF and the root translation; the pelvis DOF
and the translation are the global transform). The energy, in units of (10 mm)^2::

    E(q) = w_v mean_i |v_i(q) - v*_i|^2 + w_j mean_k |J_k(q) - J*_k|^2
           + w_prior |q - q_0|^2 + w_limits |outside the joint ranges|^2

* same topology as the rig (a fitted body of the same model): vertex correspondence on a
  spread subset of the vertices (:func:`~engine.skeleton.rig.rig_vertex_subset`), and
  joint targets ``J*`` either given (e.g. the rig's own posed joints) or regressed from the
  target mesh with the rig's landmarks (hips from the pelvis frame, knees, ankles, elbows,
  wrists from landmark midpoints, see :func:`~engine.skeleton.placement.joint_centres`);
* any other topology: a symmetric nearest-point (chamfer) term between the posed skin and
  the target points replaces the vertex term (no joint term unless joints are given); the
  root stage pulls only the trunk's vertices onto their nearest target points.

It is minimised in stages -- the root (pelvis rotation and translation) on the trunk's
vertices, then the trunk and the proximal limb DOF, then every DOF -- starting from ``q_0``
(the rig's rest pose with the root moved to the target, or a previous frame's result:
:func:`fit_sequence` warm-starts each frame from the last and runs only the last stage).

Solver (``FitOptions.solver``): ``"lm"`` (default), Levenberg-Marquardt
(:func:`engine.skeleton.lm.levenberg_marquardt`, shared with the rest-pose inverse kinematics
of the skeleton's placement) on the energy written as a sum of squares
(:meth:`_Problem.residuals`) with the joint-limit term kept exact in each step's model (it is quadratic in pieces), and a forward-difference Jacobian: one batched rig
evaluation per iteration poses ``q`` and its ``len(free)`` neighbours together (float64).
It converges in about 20 evaluations where LBFGS took about 110 and ends lower; the former
``"lbfgs"`` (torch LBFGS, strong-Wolfe line search, autograd) is kept as the baseline.
Reported: mean and max vertex distance (mm) over all vertices (correspondence) or from every
target point to the posed skin (chamfer).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from ..errors import InputError, JobCancelled
from ..jobs import CancelToken, Progress
from ..mesh import Mesh
from .bsm import POSE_DOF, ROOT_TRANSLATION
from .lm import levenberg_marquardt
from .placement import joint_centres
from .rig import N_Q, Rig, rig_vertex_subset

COORDS: tuple[str, ...] = tuple(POSE_DOF) + tuple(ROOT_TRANSLATION)
ROOT_DOF = ("pelvis_tilt", "pelvis_list", "pelvis_rotation") + tuple(ROOT_TRANSLATION)
LIMB_DOF = ROOT_DOF + tuple(
    n for n in POSE_DOF
    if n.startswith(("lumbar_", "thorax_", "hip_", "knee_", "shoulder_", "elbow_")))
#: joints regressed from a posed target of the rig's topology (robust to the pose)
POSE_ROBUST_JOINTS = tuple(f"{j}_{s}" for s in "rl" for j in ("hip", "walker_knee", "ankle", "elbow", "radius_hand"))
_TRUNK_BODIES = ("pelvis",)
_UNIT_MM = 10.0
_LM_FTOL = 1e-7  # LM stops when an accepted step lowers the energy by less than this fraction
_LM_FTOL_CHAMFER = 1e-5  # the same in the nearest-point mode


@dataclass
class FitOptions:
    """Weights and schedule of :func:`fit_to_mesh` (energies in (10 mm)^2)."""

    solver: str = "lm"  # "lm" (Levenberg-Marquardt) | "lbfgs" (the former solver)
    stage_iterations: tuple[int, int, int] = (10, 15, 25)  # LM iterations at most: root, limbs, all
    warm_iterations: int = 20  # LM all-DOF iterations (at most) of a warm-started frame
    lbfgs_stage_iterations: tuple[int, int, int] = (10, 30, 60)  # solver "lbfgs"
    lbfgs_warm_iterations: int = 40
    fd_step: float = 1e-6  # finite-difference step of the LM Jacobian (rad, m)
    vertex_count: int = 1000  # vertices used in the energy
    chamfer_points: int = 2000  # target points used in the nearest-point term
    w_vertices: float = 1.0
    w_joints: float = 1.0
    w_prior: float = 1e-4  # rad^2 (m^2 for the translation) toward q_0
    w_limits: float = 1e3
    dtype: torch.dtype = torch.float64  # of the LBFGS solver (LM: always float64)
    threads: int = 1  # torch threads during the fit (small tensors; two spinning threads on a
    #                   shared 2-core machine made it several times slower)


@dataclass
class SkeletonFit:
    """One fitted frame: ``q`` (49,) BSM coordinates, ``pose`` by name, the vertex distance
    (mm, see the module docstring), the posed joint centres (world LPS mm)."""

    q: NDArray[np.float64]
    mean_mm: float
    max_mm: float
    joints_mm: dict[str, NDArray[np.float64]]
    seconds: float  # the whole call: joint regression, set-up, stages, distances
    evaluations: int  # energy evaluations (LM: batched rig evaluations, one per iteration)
    mode: str  # "correspondence" | "chamfer"
    stages: list[dict[str, float]] = field(default_factory=list)

    @property
    def pose(self) -> dict[str, float]:
        return {n: float(v) for n, v in zip(COORDS, self.q)}

    def metrics(self) -> dict[str, Any]:
        return {"mean_vertex_mm": self.mean_mm, "max_vertex_mm": self.max_mm, "seconds": self.seconds,
                "evaluations": self.evaluations, "mode": self.mode, "stages": self.stages}


def _target_array(target: Any) -> NDArray[np.float64]:
    v = target.vertices if isinstance(target, Mesh) else target
    v = np.asarray(v, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 10:
        raise InputError(f"the target body must be (N, 3) points in mm, got shape {v.shape}")
    if not np.isfinite(v).all():
        raise InputError("the target body has non-finite vertex coordinates")
    return v


#: the proximal joint of the segment that ends at each pose-robust joint (None: the pelvis)
_SEGMENT_PARENT = {**{f"hip_{s}": None for s in "rl"}, **{f"walker_knee_{s}": f"hip_{s}" for s in "rl"},
                   **{f"ankle_{s}": f"walker_knee_{s}" for s in "rl"}, **{f"elbow_{s}": f"acromial_{s}" for s in "rl"},
                   **{f"radius_hand_{s}": f"elbow_{s}" for s in "rl"}}


def regressed_joints(rig: Rig, target_vertices_mm: NDArray) -> dict[str, NDArray[np.float64]]:
    """Pose-robust joint centres (world LPS mm) of a target mesh of the rig's topology.

    For a learned skeleton (:mod:`engine.skeleton.learned`), whose joints sit off the rule
    centres regressed on its rest body by its shape correction, each joint takes that rest
    offset, turned as its segment turned (the proximal joint -> joint direction; the ISB
    pelvis frame for the hips), so that the targets stay the skeleton's own joints."""
    if rig.landmarks is None:
        return {}
    sk = rig.skeleton
    t_mm = sk.world.translation_mm
    jc = joint_centres(rig.landmarks.as_dict(target_vertices_mm), translation_mm=t_mm)
    if getattr(sk, "placement", "rules") == "rules":
        world = jc.world_mm(t_mm)
        return {k: world[k] for k in POSE_ROBUST_JOINTS}
    from .geometry import opensim_to_lps
    from .geometry import rotation_between

    own = sk.rest_frames()[1]  # the skeleton's rest joints (model frame, m)
    rest = sk.centres.joints  # the rule centres of its rest body
    turn_pelvis = jc.pelvis[:3, :3] @ sk.centres.pelvis[:3, :3].T
    out = {}
    for k in POSE_ROBUST_JOINTS:
        parent = _SEGMENT_PARENT[k]
        turn = turn_pelvis if parent is None else rotation_between(rest[k] - rest[parent], jc.joints[k] - jc.joints[parent])
        out[k] = opensim_to_lps(jc.joints[k] + turn @ (own[k] - rest[k]), t_mm)
    return out


def _initial_q(rig: Rig, target: NDArray, correspondence: bool) -> NDArray[np.float64]:
    """The rest pose with the root translated onto the target (trunk centroid)."""
    q = rig.q_rest.copy()
    rest = rig.rest_vertices_mm
    if correspondence:
        trunk = np.isin(rig.weights.argmax(1), [rig.body_names.index(b) for b in _TRUNK_BODIES])
        shift = target[trunk].mean(0) - rest[trunk].mean(0)
    else:
        shift = target.mean(0) - rest.mean(0)
    q[len(POSE_DOF):] += rig.skeleton.world.rotation.T @ shift / rig.skeleton.world.scale
    return q


class _Problem:
    """The energy of one frame as a function of the free DOF."""

    def __init__(self, rig: Rig, target: NDArray, joints: Mapping[str, NDArray], q0: NDArray,
                 opts: FitOptions, correspondence: bool, dtype: torch.dtype | None = None) -> None:
        dt = dtype or opts.dtype
        self.dtype = dt
        self.rig, self.opts, self.correspondence = rig, opts, correspondence
        self.q0 = torch.as_tensor(q0, dtype=dt)
        self.subset = rig_vertex_subset(rig, opts.vertex_count)
        owner = rig.weights.argmax(1)
        trunk_ids = [rig.body_names.index(b) for b in _TRUNK_BODIES]
        self.trunk = np.flatnonzero(np.isin(owner[self.subset], trunk_ids))
        if correspondence:
            self.target = torch.as_tensor(target[self.subset], dtype=dt)
        else:
            rng = np.random.default_rng(1)
            k = min(len(target), opts.chamfer_points)
            self.target_np = target[rng.choice(len(target), k, replace=False)]
            self.target = torch.as_tensor(self.target_np, dtype=dt)
            self.target_tree = cKDTree(self.target_np)
        names = rig.joint_names
        known = [k for k in joints if k in names]
        self.j_index = torch.as_tensor([names.index(k) for k in known], dtype=torch.long)
        self.j_target = torch.as_tensor(np.array([joints[k] for k in known]).reshape(-1, 3), dtype=dt)
        self.j_trunk = torch.as_tensor([i for i, k in enumerate(known) if k.startswith("hip_")], dtype=torch.long)
        self.lo = torch.as_tensor(rig.skeleton.tree.ranges[:, 0], dtype=dt)
        self.hi = torch.as_tensor(rig.skeleton.tree.ranges[:, 1], dtype=dt)
        self.n_pose = len(POSE_DOF)
        self.evaluations = 0
        self._curvature: NDArray[np.float64] | None = None
        self._skin: dict[bool, torch.Tensor] = {}

    @property
    def curvature(self) -> NDArray[np.float64]:
        """LBFGS preconditioner (see :func:`sensitivity`)."""
        if self._curvature is None:
            self._curvature = sensitivity(self.rig, self.subset) * self.opts.w_vertices
        return self._curvature

    def _skin_matrix(self, trunk: bool) -> torch.Tensor:
        if trunk not in self._skin:
            idx = self.subset[self.trunk] if trunk else self.subset
            self._skin[trunk] = self.rig.skin_matrix(idx, self.dtype)
        return self._skin[trunk]

    def residuals(self, q: torch.Tensor, trunk_only: bool = False, limits: bool = True) -> torch.Tensor:
        """The energy as a sum of squares: ``(B, M)`` residuals of the poses ``q`` (B, 49),
        ``energy(q[b]) == (residuals(q)[b] ** 2).sum()``; ``limits=False`` leaves out the
        joint-limit rows (the last ``n_pose``; LM keeps that term exact). In the chamfer mode
        the nearest points are those of ``q[0]`` (the finite-difference rows share them)."""
        o, rig = self.opts, self.rig
        self.evaluations += 1
        b = q.shape[0]
        trunk = trunk_only and len(self.trunk) > 0
        transforms, centres = rig.compiled_fk(q)
        v = rig.skin(self._skin_matrix(trunk), transforms, world=True)  # (B, n, 3) world mm
        s = np.sqrt(o.w_vertices) / _UNIT_MM
        n = v.shape[1]
        if self.correspondence:
            tgt = self.target[self.trunk] if trunk else self.target
            parts = [(v - tgt).reshape(b, -1) * (s / np.sqrt(n))]
        else:
            vn = v[0].numpy()
            to_target = torch.as_tensor(self.target_tree.query(vn)[1], dtype=torch.long)
            near = (v - self.target[to_target]).reshape(b, -1)
            if trunk_only:
                parts = [near * (s / np.sqrt(n))]
            else:
                to_rig = torch.as_tensor(cKDTree(vn).query(self.target_np)[1], dtype=torch.long)
                far = (self.target - v[:, to_rig]).reshape(b, -1)
                parts = [near * (s * np.sqrt(0.5 / n)), far * (s * np.sqrt(0.5 / len(self.target)))]
        ji, jt = self.j_index, self.j_target
        if len(ji) and trunk_only:
            jt, ji = jt[self.j_trunk], ji[self.j_trunk]
        if len(ji):
            jw = rig.to_world(centres[:, ji])
            parts.append((jw - jt).reshape(b, -1) * (np.sqrt(o.w_joints) / _UNIT_MM / np.sqrt(len(ji))))
        parts.append(np.sqrt(o.w_prior) * (q - self.q0))
        if limits:
            pose = q[:, : self.n_pose]
            parts.append(np.sqrt(o.w_limits) * (torch.relu(pose - self.hi[: self.n_pose])
                                                + torch.relu(self.lo[: self.n_pose] - pose)))
        return torch.cat(parts, 1)

    def energy(self, q: torch.Tensor, trunk_only: bool = False) -> torch.Tensor:
        self.evaluations += 1
        o = self.opts
        out = self.rig.forward(q[None], self.subset)
        v = out.vertices[0]
        scale = 1.0 / _UNIT_MM ** 2
        if self.correspondence:
            d2 = ((v - self.target) ** 2).sum(-1)
            if trunk_only and len(self.trunk):
                d2 = d2[self.trunk]
            e = o.w_vertices * scale * d2.mean()
        else:  # nearest points (found with k-d trees, outside autograd; same gradient as chamfer)
            pts = v[self.trunk] if trunk_only and len(self.trunk) else v
            vn = pts.detach().numpy()
            to_target = torch.as_tensor(self.target_tree.query(vn)[1], dtype=torch.long)
            e = ((pts - self.target[to_target]) ** 2).sum(-1).mean()
            if not trunk_only:  # root stage: only the trunk onto its nearest target points
                to_rig = torch.as_tensor(cKDTree(vn).query(self.target_np)[1], dtype=torch.long)
                e = 0.5 * (e + ((self.target - pts[to_rig]) ** 2).sum(-1).mean())
            e = o.w_vertices * scale * e
        if len(self.j_index):
            jt = self.j_target
            ji = self.j_index
            if trunk_only:
                jt, ji = jt[self.j_trunk], ji[self.j_trunk]
            if len(ji):
                e = e + o.w_joints * scale * ((out.joints[0, ji] - jt) ** 2).sum(-1).mean()
        dq = q - self.q0
        e = e + o.w_prior * (dq ** 2).sum()
        pose = q[: self.n_pose]
        out_of = torch.relu(pose - self.hi[: self.n_pose]) + torch.relu(self.lo[: self.n_pose] - pose)
        return e + o.w_limits * (out_of ** 2).sum()


def sensitivity(rig: Rig, subset: NDArray, step: float = 1e-4) -> NDArray[np.float64]:
    """Per-coordinate diagonal of the Gauss-Newton matrix of the vertex term at the rest
    pose: ``mean_v |dv/dq_i|^2 / (10 mm)^2`` (central differences, one batched rig call);
    cached on the rig. Used to precondition LBFGS (each coordinate scaled to unit curvature)."""
    key = ("sensitivity", len(subset), int(np.asarray(subset).sum()))
    if key not in rig._cache:
        q = np.tile(rig.q_rest, (2 * N_Q, 1))
        for i in range(N_Q):
            q[2 * i, i] += step
            q[2 * i + 1, i] -= step
        with torch.no_grad():
            v = rig.forward(torch.as_tensor(q), subset).vertices.numpy()
        d = (v[0::2] - v[1::2]) / (2 * step)  # (49, N', 3)
        rig._cache[key] = (d ** 2).sum(-1).mean(-1) / _UNIT_MM ** 2
    return rig._cache[key]


def _run_stage(problem: _Problem, q: torch.Tensor, free: Sequence[str], iterations: int,
               trunk_only: bool, cancel: CancelToken | None) -> tuple[torch.Tensor, float]:
    mask = torch.zeros(N_Q, dtype=torch.bool)
    mask[[COORDS.index(n) for n in free]] = True
    base = q.detach().clone()
    h = torch.as_tensor(problem.curvature, dtype=q.dtype)[mask]
    scale = 1.0 / torch.sqrt(h + problem.opts.w_prior + 1e-6)  # coordinate units per unit of x
    x = torch.zeros(int(mask.sum()), dtype=q.dtype, requires_grad=True)
    opt = torch.optim.LBFGS([x], lr=1.0, max_iter=iterations, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-10, tolerance_change=1e-14, history_size=20)

    def full(xx: torch.Tensor) -> torch.Tensor:
        qq = base.clone()
        qq[mask] = base[mask] + scale * xx
        return qq

    def closure() -> torch.Tensor:
        if cancel is not None:
            cancel.raise_if_cancelled()
        opt.zero_grad()
        e = problem.energy(full(x), trunk_only)
        e.backward()
        return e

    opt.step(closure)
    with torch.no_grad():
        qf = full(x.detach())
        e = float(problem.energy(qf, trunk_only))
    return qf, e


def _lm_stage(problem: _Problem, q: torch.Tensor, free: Sequence[str], iterations: int,
              trunk_only: bool, cancel: CancelToken | None) -> tuple[torch.Tensor, float]:
    """Levenberg-Marquardt on the ``free`` coordinates (:func:`~engine.skeleton.lm.
    levenberg_marquardt`: forward-difference Jacobian, one batched rig evaluation per
    iteration, the joint-limit term exact in each step's model). Stops after ``iterations``
    steps, or when an accepted step lowers the energy by less than ``_LM_FTOL`` (chamfer:
    ``_LM_FTOL_CHAMFER``) of it. Returns (q, energy)."""
    n = problem.n_pose
    lo, hi = np.full(N_Q, -np.inf), np.full(N_Q, np.inf)
    lo[:n], hi[:n] = problem.lo[:n].numpy(), problem.hi[:n].numpy()
    # nearest points: each step also re-pairs them (ICP-like, linear convergence), so stop sooner
    ftol = _LM_FTOL if problem.correspondence else _LM_FTOL_CHAMFER
    res = levenberg_marquardt(lambda qb: problem.residuals(qb, trunk_only, limits=False), q,
                              [COORDS.index(k) for k in free], lo, hi, problem.opts.w_limits,
                              iterations, problem.opts.fd_step, ftol=ftol, cancel=cancel)
    return res.x, res.energy


def _distances(rig: Rig, q: NDArray, target: NDArray, correspondence: bool) -> tuple[float, float, dict]:
    with torch.no_grad():
        out = rig.forward(torch.as_tensor(q[None], dtype=torch.float64))
    v = out.vertices[0].numpy()
    if correspondence:
        d = np.linalg.norm(v - target, axis=1)
    else:
        d = cKDTree(v).query(target)[0]
    j = out.joints[0].numpy()
    return float(d.mean()), float(d.max()), {n: j[i] for i, n in enumerate(rig.joint_names)}


def fit_to_mesh(rig: Rig, target: Any, q_init: Any = None, target_joints: Mapping[str, Any] | None = None,
                options: FitOptions | None = None, progress: Progress | None = None,
                cancel: CancelToken | None = None, warm: bool = False,
                hold: Sequence[str] = ()) -> SkeletonFit:
    """Fit ``q`` so that the rig's posed skin matches ``target`` (a :class:`Mesh` or
    ``(N, 3)`` points, world LPS mm). ``target_joints``: ``{BSM joint name: (3,) mm}``;
    by default regressed from the target when it has the rig's topology. ``q_init`` (49,)
    starts the fit (default: rest pose moved onto the target); ``warm`` runs only the
    all-DOF stage (a good ``q_init``, e.g. the previous frame); ``hold``: coordinates
    (:data:`COORDS` names) kept at their ``q_init`` values. Raises :class:`InputError`
    for a malformed target or an unknown held coordinate and
    :class:`~engine.errors.JobCancelled` when cancelled."""
    opts = options or FitOptions()
    t0 = time.perf_counter()
    v = _target_array(target)
    correspondence = len(v) == rig.n_vertices
    if target_joints is None:
        joints = regressed_joints(rig, v) if correspondence else {}
    else:
        joints = {k: np.asarray(p, float).reshape(3) for k, p in target_joints.items()}
    q0 = _initial_q(rig, v, correspondence) if q_init is None else np.asarray(q_init, float).reshape(N_Q)
    if opts.solver not in ("lm", "lbfgs"):
        raise InputError(f"unknown skeleton fit solver {opts.solver!r} (lm, lbfgs)")
    lm = opts.solver == "lm"
    dtype = torch.float64 if lm else opts.dtype  # finite differences need float64
    problem = _Problem(rig, v, joints, q0, opts, correspondence, dtype)
    q = torch.as_tensor(q0, dtype=dtype)
    stages: list[tuple[str, Sequence[str], int, bool]]
    if warm:
        stages = [("all", COORDS, opts.warm_iterations if lm else opts.lbfgs_warm_iterations, False)]
    else:
        it = opts.stage_iterations if lm else opts.lbfgs_stage_iterations
        stages = [("root", ROOT_DOF, it[0], True), ("limbs", LIMB_DOF, it[1], False), ("all", COORDS, it[2], False)]
    unknown = set(hold) - set(COORDS)
    if unknown:
        raise InputError(f"cannot hold unknown skeleton coordinates {sorted(unknown)}")
    stages = [(name, [c for c in free if c not in hold], iters, trunk) for name, free, iters, trunk in stages]
    report = []
    run = _lm_stage if lm else _run_stage
    from ..body.model import cpu_fit_mode
    with torch.enable_grad(), cpu_fit_mode(opts.threads):
        for k, (name, free, iters, trunk_only) in enumerate(stages):
            if progress is not None:
                progress(k / len(stages), f"skeleton fit: {name}")
            q, e = run(problem, q, free, iters, trunk_only, cancel)
            report.append({"stage": name, "energy": e})
    qn = q.detach().double().numpy()
    mean, mx, jw = _distances(rig, qn, v, correspondence)
    if progress is not None:
        progress(1.0, f"skeleton fit: mean {mean:.1f} mm")
    return SkeletonFit(qn, mean, mx, jw, time.perf_counter() - t0, problem.evaluations,
                       "correspondence" if correspondence else "chamfer", report)


def fit_sequence(rig: Rig, targets: Sequence[Any], options: FitOptions | None = None,
                 target_joints: Sequence[Mapping[str, Any] | None] | None = None,
                 progress: Progress | None = None, cancel: CancelToken | None = None) -> list[SkeletonFit]:
    """Fit every frame; the first from scratch (staged), the others warm-started from the
    previous frame's ``q`` (one all-DOF stage)."""
    out: list[SkeletonFit] = []
    q = None
    for i, t in enumerate(targets):
        if cancel is not None and cancel.cancelled:
            raise JobCancelled("skeleton fit cancelled")
        sub = None if progress is None else progress.sub(i / len(targets), (i + 1) / len(targets))
        joints = None if target_joints is None else target_joints[i]
        f = fit_to_mesh(rig, t, q_init=q, target_joints=joints, options=options, progress=sub,
                        cancel=cancel, warm=q is not None)
        out.append(f)
        q = f.q
    return out
