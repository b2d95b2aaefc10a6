"""Correcting a predicted skeleton by hand: point constraints on its joint centres and bony
landmarks, the pose and the learned shape re-solved around them.

A user moves one of the skel predictor's joint centres (``{BSM joint: (3,) mm}``, e.g.
``walker_knee_r``) or bony landmarks (:mod:`engine.skeleton.bony`, e.g. ``acromion_r``) to
where the image shows it; :class:`SkeletonCorrector` re-solves the skeleton with every
constraint given so far. The unknowns are the 49 tree coordinates ``q`` (46 pose DOF, rad,
and the root translation, m, model frame) and a change ``dv`` of the learned skeleton shape
vector's log factors (:data:`engine.skeleton.learned.VECTOR`'s first six: femur, tibia, humerus,
forearm, bi-acromial and bicristal; its height shifts stay as predicted:
:func:`~engine.skeleton.learned.apply_vector` of the predicted skeleton, so ``dv = 0`` is the prediction). The energy, a sum of squares, in
world LPS mm::

    E = sum_c |P_c(q, dv) - T_c|^2 / s_c^2                      the constraints (s_c = 1 mm)
      + sum_k |J_k(q, dv) - J_k^0|^2 / s_hold^2                the other joint centres stay
      + |(q - q^0) / s_q|^2 + |dv / s_v|^2 + joint limits       where the prediction put them

``J^0``, ``q^0``: the prediction's joints and pose (the solve always starts from the
prediction, so a list of constraints has one answer whatever order they came in; each
solve is warm-started from the previous one). ``s_hold`` (10 mm) lets the neighbours of a
moved point follow it a little (a knee moved down lengthens the femur, shortens the tibia
and keeps the ankle); ``s_q`` (0.35 rad, 50 mm for the translation) holds the DOF no point
sees (hand and toe rotations); ``s_v`` is the learned skeleton's own prior s.d.
(:data:`~engine.skeleton.learned.PRIOR_SD`).

Solver: Gauss-Newton / Levenberg-Marquardt (:func:`engine.skeleton.lm.levenberg_marquardt`,
forward-difference Jacobian, one batched forward kinematics per iteration, the joint-limit
term exact), with the shape's effect on the points linearised (``P(q, dv) ~ P_k(q) + S (dv -
dv_k)``, ``S`` by forward differences once per corrector) around the skeleton actually
stretched to ``dv_k``; the outer loop re-stretches until the linear model and the real
skeleton agree (:attr:`CorrectionOptions.agree_mm`). Each solve runs on one torch thread
(the result does not depend on the caller's thread count).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from numpy.typing import NDArray

from ..errors import InputError, ModelError
from ..mesh import Mesh
from .bsm import POSE_DOF
from .kinematics import CompiledTree
from .lm import levenberg_marquardt, torch_threads

#: key of a corrected prediction's result holding its corrections (``[PointConstraint.to_dict()]``)
CORRECTIONS_KEY = "corrections"
#: a bone whose vertices all moved less than this (mm) keeps its vertex array (:func:`apply_correction`):
#: what is shown and saved is then within this distance of the solve's meshes, and the views
#: redraw only the bones that moved (during a drag about half of them)
MOVED_MM = 0.05


def utc_now() -> str:
    """The time a correction is made: ISO 8601, UTC, seconds."""
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


@dataclass(frozen=True)
class PointConstraint:
    """One correction: the joint centre or bony landmark ``name`` moved to ``target_mm``
    (world LPS mm) at ``time`` (ISO 8601 UTC); ``from_mm``: where the prediction had it."""

    name: str
    target_mm: tuple[float, float, float]
    time: str = ""
    from_mm: tuple[float, float, float] | None = None

    @classmethod
    def at(cls, name: str, target_mm: Any, from_mm: Any = None, time: str | None = None) -> "PointConstraint":
        t = np.asarray(target_mm, float).reshape(3)
        if not np.isfinite(t).all():
            raise InputError(f"the corrected position of {name} is not a finite point")
        f = None if from_mm is None else tuple(float(x) for x in np.asarray(from_mm, float).reshape(3))
        return cls(str(name), (float(t[0]), float(t[1]), float(t[2])), time or utc_now(), f)

    def to_dict(self) -> dict[str, Any]:
        """JSON: name, target_mm, time (and from_mm)."""
        out: dict[str, Any] = {"name": self.name, "target_mm": [round(v, 3) for v in self.target_mm],
                               "time": self.time}
        if self.from_mm is not None:
            out["from_mm"] = [round(v, 3) for v in self.from_mm]
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "PointConstraint":
        try:
            return cls.at(str(d["name"]), d["target_mm"], d.get("from_mm"), str(d.get("time") or ""))
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"a saved skeleton correction is malformed ({e}): {dict(d)!r}") from None


def merge_constraints(constraints: Sequence[PointConstraint]) -> list[PointConstraint]:
    """One constraint per point, the last given winning (a point moved twice keeps its first
    ``from_mm``), in the order the points were first moved."""
    out: dict[str, PointConstraint] = {}
    for c in constraints:
        old = out.get(c.name)
        out[c.name] = c if old is None or old.from_mm is None else PointConstraint(c.name, c.target_mm, c.time, old.from_mm)
    return list(out.values())


@dataclass
class CorrectionOptions:
    """Weights of the correction energy (see the module docstring) and the solver's stops."""

    constraint_mm: float = 1.0   # s_c
    hold_mm: float = 10.0        # s_hold
    pose_sd_rad: float = 0.35    # s_q of the rotations
    translation_sd_m: float = 0.05  # s_q of the root translation (model frame, m)
    shape: bool = True           # solve the learned shape too (else the pose only)
    shape_sd: float | None = None  # s_v (default: the learned skeleton's PRIOR_SD)
    w_limits: float = 1e4        # joint-limit penalty (per rad^2 beyond a range)
    fd_shape: float = 1e-3       # forward-difference step of the shape Jacobian (log units)
    iterations: int = 40         # LM iterations at most per outer step (a safeguard: it stops on ptol)
    ptol: float = 1e-9           # LM stops before a step predicted to gain <= ptol * E
    agree_mm: float = 0.05       # the outer loop stops when the linear shape model is this close
    outer: int = 4               # outer steps at most (a safeguard)


@dataclass(eq=False)
class CorrectedSkeleton:
    """A solve's answer: the skeleton (the prediction's, stretched by ``shape_delta``), its
    pose ``q`` (49,), the joint centres and bony landmarks (world LPS mm), the posed bone
    meshes (world LPS mm, as the predictor makes them), each constraint's distance from its
    target (mm), the time the solve took (s) and the LM iterations."""

    skeleton: Any
    q: NDArray[np.float64]
    shape_delta: NDArray[np.float64]
    joints_mm: dict[str, NDArray[np.float64]]
    landmarks_mm: dict[str, NDArray[np.float64]]
    bone_meshes: list[Mesh]
    residual_mm: dict[str, float]
    constraints: list[PointConstraint]
    seconds: float = 0.0
    iterations: int = 0
    outer: int = 0
    #: CPU seconds of the solving thread (``seconds`` is wall time: on a busy machine it is longer)
    cpu_seconds: float = 0.0

    @property
    def points_mm(self) -> dict[str, NDArray[np.float64]]:
        """Joints and landmarks together (the names a constraint can take)."""
        return {**self.joints_mm, **self.landmarks_mm}

    @property
    def pose(self) -> dict[str, float]:
        from .fit import COORDS

        return {n: float(v) for n, v in zip(COORDS, self.q)}

    def summary(self) -> dict[str, Any]:
        """JSON for the provenance: the corrections, the shape change, the residuals."""
        from .learned import VECTOR

        return {"corrections": [c.to_dict() for c in self.constraints],
                "shape_delta": {k: round(float(v), 6) for k, v in zip(VECTOR, self.shape_delta)},
                "residual_mm": {k: round(v, 3) for k, v in self.residual_mm.items()},
                "seconds": round(self.seconds, 4), "cpu_seconds": round(self.cpu_seconds, 4),
                "iterations": self.iterations}


class _Points:
    """World positions (LPS mm) of a skeleton's joint centres and bony landmarks for a batch
    of poses, by the vectorised forward kinematics."""

    def __init__(self, skeleton: Any) -> None:
        self.skeleton = skeleton
        tree = skeleton.tree
        self.fk = CompiledTree(tree)
        self.joint_names = list(tree.joint_names)
        self.bony_names = sorted(skeleton.bony)
        index = {n: i for i, n in enumerate(tree.body_names)}
        self.bony_body = torch.as_tensor([index[skeleton.bony[k][0]] for k in self.bony_names], dtype=torch.long)
        self.bony_local = torch.as_tensor(np.array([skeleton.bony[k][1] for k in self.bony_names]), dtype=torch.float64)
        w = skeleton.world
        self.rot = torch.as_tensor(np.asarray(w.rotation, float) * float(w.scale), dtype=torch.float64)
        self.trans = torch.as_tensor(np.asarray(w.translation_mm, float), dtype=torch.float64)

    @property
    def names(self) -> list[str]:
        return self.joint_names + self.bony_names

    def __call__(self, q: torch.Tensor) -> torch.Tensor:
        """``q`` (B, 49) -> (B, n_joints + n_bony, 3) world mm."""
        tr, centres = self.fk(q)
        bt = tr[:, self.bony_body]
        bony = (bt[..., :3, :3] @ self.bony_local[..., None])[..., 0] + bt[..., :3, 3]
        return torch.cat([centres, bony], 1) @ self.rot.T + self.trans


class SkeletonCorrector:
    """Re-solves a predicted skeleton (``skeleton``: the skel predictor's
    :class:`~engine.skeleton.placement.SubjectSkeleton`, ``q``: its pose (49,)) under point
    constraints (see the module docstring); :meth:`solve` is warm-started from the last one.
    Not thread-safe: one corrector per prediction, used from one thread at a time."""

    def __init__(self, skeleton: Any, q: Any, options: CorrectionOptions | None = None) -> None:
        from .learned import N_LOG, PRIOR_SD

        if skeleton is None or not hasattr(skeleton, "bony"):
            raise ModelError("this prediction has no Intus skeleton to correct (a published SKEL, or a "
                             "prediction reopened from a study): run the skel predictor again to correct it")
        self.options = options or CorrectionOptions()
        self.skeleton = skeleton
        self.q0 = np.asarray(q, float).reshape(-1).copy()
        n = skeleton.tree.n_coordinates
        if self.q0.shape != (n,):
            raise InputError(f"the skeleton's pose has {self.q0.size} coordinates, not {n}")
        self.n_q = n
        # the lengths and breadths (log factors); the vector's height shifts stay as predicted
        self.n_v = N_LOG if self.options.shape else 0
        self.shape_sd = float(self.options.shape_sd or PRIOR_SD)
        self._base = _Points(skeleton)
        self.names = self._base.names
        self._index = {k: i for i, k in enumerate(self.names)}
        with torch.no_grad(), torch_threads(1):
            self.points0 = self._base(torch.as_tensor(self.q0[None]))[0].numpy().copy()
        self._shape_jac: NDArray[np.float64] | None = None  # (n_points * 3, n_v) world mm per log unit
        self._x = np.concatenate([self.q0, np.zeros(self.n_v)])  # the warm start
        self._stretched: tuple[bytes, Any, _Points] | None = None
        self._original: CorrectedSkeleton | None = None
        #: seconds the last :meth:`solve` with constraints took (None before the first)
        self.last_seconds: float | None = None

    @property
    def original(self) -> CorrectedSkeleton:
        """The prediction itself (no constraints), its bone meshes posed again (made once)."""
        if self._original is None:
            self._original = self._answer(self.skeleton, self._base, self.q0, np.zeros(6), [], 0.0, 0, 0)
        return self._original

    # -- what can be moved --------------------------------------------------------------------
    def points_mm(self) -> dict[str, NDArray[np.float64]]:
        """The prediction's joint centres and bony landmarks (world LPS mm) by name."""
        return {k: self.points0[i].copy() for k, i in self._index.items()}

    def is_point(self, name: str) -> bool:
        return name in self._index

    # -- shape ------------------------------------------------------------------------------------
    def _stretch(self, dv: NDArray, meshes: bool = True) -> tuple[Any, _Points]:
        """The prediction's skeleton changed by ``dv`` (cached for the last ``dv``)."""
        from .learned import VECTOR, apply_vector

        if not dv.any():
            return self.skeleton, self._base
        key = dv.tobytes()
        if self._stretched is not None and self._stretched[0] == key:
            return self._stretched[1], self._stretched[2]
        sk = apply_vector(self.skeleton, np.r_[dv, np.zeros(len(VECTOR) - len(dv))], meshes)
        pts = _Points(sk)
        if meshes:
            self._stretched = (key, sk, pts)
        return sk, pts

    def shape_jacobian(self) -> NDArray[np.float64]:
        """``dP / dv`` (n_points * 3, 6), world mm per log unit, at the prediction's pose
        (forward differences, computed once)."""
        if self._shape_jac is None:
            h = self.options.fd_shape
            q = torch.as_tensor(self.q0[None])
            cols = []
            with torch.no_grad():
                for j in range(self.n_v):
                    e = np.zeros(self.n_v)
                    e[j] = h
                    _, pts = self._stretch(e, meshes=False)
                    cols.append((pts(q)[0].numpy() - self.points0).reshape(-1) / h)
            self._shape_jac = np.stack(cols, 1) if cols else np.zeros((3 * len(self.names), 0))
        return self._shape_jac

    # -- solving ----------------------------------------------------------------------------------
    def solve(self, constraints: Sequence[PointConstraint]) -> CorrectedSkeleton:
        """The skeleton under ``constraints`` (:func:`merge_constraints` first; none: the
        prediction itself). ``InputError`` for a name that is neither a joint nor a landmark."""
        t0, c0 = time.perf_counter(), time.thread_time()
        cons = merge_constraints(constraints)
        for c in cons:
            if c.name not in self._index:
                raise InputError(f"{c.name!r} is neither a joint centre nor a bony landmark of this skeleton")
        if not cons:
            self._x = np.concatenate([self.q0, np.zeros(self.n_v)])
            return self.original
        o = self.options
        with torch_threads(1), torch.no_grad():
            jac = self.shape_jacobian() if self.n_v else None
            c_idx = np.array([self._index[c.name] for c in cons])
            targets = np.array([c.target_mm for c in cons])
            held = [i for i, k in enumerate(self._base.joint_names) if i not in set(c_idx)]
            x = self._x.copy()
            total_it, outer = 0, 0
            n_q, n_v = self.n_q, self.n_v
            n_pose = len(POSE_DOF)
            lo = np.full(n_q + n_v, -np.inf)
            hi = np.full(n_q + n_v, np.inf)
            ranges = self.skeleton.tree.ranges
            lo[:n_pose], hi[:n_pose] = ranges[:n_pose, 0], ranges[:n_pose, 1]
            q_sd = np.r_[np.full(n_pose, o.pose_sd_rad), np.full(n_q - n_pose, o.translation_sd_m)]
            t_c = torch.as_tensor(targets)
            t_h = torch.as_tensor(self.points0[held])
            q0 = torch.as_tensor(self.q0)
            w_q = torch.as_tensor(1.0 / q_sd)
            ci, hi_t = torch.as_tensor(c_idx), torch.as_tensor(held, dtype=torch.long)
            while True:
                outer += 1
                dv_k = x[n_q:].copy()
                sk, pts = self._stretch(dv_k) if n_v else (self.skeleton, self._base)
                s_t = None if jac is None else torch.as_tensor(jac)
                dv_k_t = torch.as_tensor(dv_k)

                def points(xb: torch.Tensor, pts=pts, s_t=s_t, dv_k_t=dv_k_t) -> torch.Tensor:
                    p = pts(xb[:, :n_q])
                    if s_t is not None:
                        p = p + ((xb[:, n_q:] - dv_k_t) @ s_t.T).reshape(p.shape)
                    return p

                def residuals(xb: torch.Tensor, points=points) -> torch.Tensor:
                    p = points(xb)
                    b = xb.shape[0]
                    parts = [((p[:, ci] - t_c) / o.constraint_mm).reshape(b, -1),
                             ((p[:, hi_t] - t_h) / o.hold_mm).reshape(b, -1),
                             (xb[:, :n_q] - q0) * w_q]
                    if n_v:
                        parts.append(xb[:, n_q:] / self.shape_sd)
                    return torch.cat(parts, 1)

                res = levenberg_marquardt(residuals, torch.as_tensor(x), range(n_q + n_v), lo, hi, o.w_limits,
                                          o.iterations, ptol=o.ptol)
                total_it += res.iterations
                x = res.x.numpy().copy()
                if not n_v:
                    break
                lin = points(res.x[None])[0].numpy()
                sk, pts = self._stretch(x[n_q:])
                real = pts(res.x[None, :n_q])[0].numpy()
                if float(np.abs(real - lin).max()) <= o.agree_mm or outer >= o.outer:
                    break
        self._x = x
        dv = np.zeros(6) if not n_v else x[n_q:]
        out = self._answer(sk, pts, x[:n_q], dv, cons, t0, total_it, outer)
        out.cpu_seconds = time.thread_time() - c0
        self.last_seconds = out.seconds
        return out

    def _answer(self, sk: Any, pts: _Points, q: NDArray, dv: NDArray, cons: list[PointConstraint], t0: float,
                iterations: int, outer: int) -> CorrectedSkeleton:
        with torch.no_grad(), torch_threads(1):
            p = pts(torch.as_tensor(np.asarray(q, float)[None]))[0].numpy()
            bones = sk.bone_meshes(q)
        nj = len(pts.joint_names)
        joints = {k: p[i].copy() for i, k in enumerate(pts.joint_names)}
        bony = {k: p[nj + i].copy() for i, k in enumerate(pts.bony_names)}
        allp = {**joints, **bony}
        resid = {c.name: float(np.linalg.norm(allp[c.name] - np.asarray(c.target_mm))) for c in cons}
        return CorrectedSkeleton(sk, np.asarray(q, float).copy(), np.asarray(dv, float).copy(), joints, bony, bones,
                                 resid, list(cons), time.perf_counter() - t0 if t0 else 0.0, iterations, outer)


# -- a prediction's result ----------------------------------------------------------------------
def corrections_of(result: Mapping[str, Any]) -> list[PointConstraint]:
    """The corrections saved in a skel prediction's result (none: ``[]``)."""
    return [PointConstraint.from_dict(d) for d in result.get(CORRECTIONS_KEY) or [] if isinstance(d, Mapping)]


def apply_correction(result: dict[str, Any], answer: CorrectedSkeleton) -> None:
    """Write a solve's answer into a skel prediction's ``result`` in place.

    Its bone meshes keep their :class:`~engine.mesh.Mesh` objects (names, colours) and take
    the new vertices, as new arrays, where a vertex moved by more than :data:`MOVED_MM`
    (views see a change by the array's identity; ``ModelError`` when the meshes are not the
    skeleton's); ``joint_centres``, ``landmarks_mm`` (the bony landmarks; world LPS mm),
    ``q``, ``pose`` and ``skeleton`` are replaced; ``corrections``
    (:meth:`PointConstraint.to_dict` list) and ``correction``
    (:meth:`CorrectedSkeleton.summary`) are set, or removed when there are none."""
    old = list(result.get("bone_meshes") or [])
    if len(old) != len(answer.bone_meshes) or any(a.name != b.name for a, b in zip(old, answer.bone_meshes)):
        raise ModelError("the prediction's bone meshes are not those of its skeleton: run the skel predictor again")
    for m, new in zip(old, answer.bone_meshes):
        if new.vertices.shape != m.vertices.shape:
            raise ModelError(f"bone {m.name}: {len(m.vertices)} vertices in the prediction, "
                             f"{len(new.vertices)} in its skeleton")
        if float(np.abs(m.vertices - new.vertices).max(initial=0.0)) > MOVED_MM:
            m.vertices = new.vertices
    result["joint_centres"] = {k: v.copy() for k, v in answer.joints_mm.items()}
    result["q"] = answer.q.copy()
    result["pose"] = answer.pose
    result["skeleton"] = answer.skeleton
    result["landmarks_mm"] = {k: v.copy() for k, v in answer.landmarks_mm.items()}
    if answer.constraints:
        result[CORRECTIONS_KEY] = [c.to_dict() for c in answer.constraints]
        result["correction"] = answer.summary()
    else:
        result.pop(CORRECTIONS_KEY, None)
        result.pop("correction", None)
