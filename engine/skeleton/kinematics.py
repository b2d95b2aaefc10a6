"""Batched, differentiable forward kinematics of skeleton models, in torch.

A model (an :class:`~engine.skeleton.osim.OsimModel` or a BSM model from
:mod:`engine.skeleton.bsm`) is compiled once into a :class:`KinematicTree`: one joint per
body, in tree order, each joint moving its child body relative to its parent::

    X_ground_child = X_ground_parent @ parent_offset @ X_FM(q) @ inv(child_offset)

``parent_offset`` places the joint frame ``F`` on the parent, ``child_offset`` the frame ``M``
on the child, ``X_FM(q)`` is the joint's motion. Joint motions:

* :class:`SpatialJoint` -- OpenSim's ``CustomJoint`` ``SpatialTransform`` (every standard
  OpenSim joint is one): three rotations applied in order as body-fixed rotations about their
  (possibly non-orthogonal) unit axes, ``R = R(a1, f1) @ R(a2, f2) @ R(a3, f3)``, and a
  translation ``p = f4 a4 + f5 a5 + f6 a6`` expressed in ``F``; ``X_FM = [R, p]``; each
  ``fi`` is the axis' function of its coordinate (the Walker knee's spline-coupled rotations
  and translations included). This is Simbody's ``MobilizedBody::FunctionBased``, which
  OpenSim's ``CustomJoint`` builds.
* :class:`ConstantCurvatureJoint` -- a spine segment of arc length ``L`` bending with
  constant curvature (BSM / SKEL): X-Z-Y body-fixed rotation ``(qx, qz, qy)`` and the end of
  an arc of length ``L`` that leaves ``F`` along +Y and ends tangent to the rotated Y axis.
* :class:`EllipsoidJoint` -- the scapulothoracic joint (Seth et al. 2016, Simbody
  ``MobilizedBody::Ellipsoid``): X-Y-Z body-fixed rotation of ``M`` and its origin on an
  ellipsoid surface at the point whose outward normal is ``M``'s z axis.

Coordinates: ``q`` holds the tree's independent coordinates (``tree.coordinate_names``);
coupled coordinates (OpenSim ``CoordinateCouplerConstraint``, e.g. the Rajagopal patella's
``knee_angle_r_beta``) are computed from them. Coordinates are not clamped to their ranges
or held at locked values: what you pass is what is posed.

Units: metres and radians in the model frame (OpenSim ground; for Rajagopal +X anterior,
+Y up, +Z right). dtype follows ``q``: float64 for reference comparisons, float32 for
fitting. :class:`CompiledTree` is the same forward kinematics vectorised over joints, for
fitting.
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import torch
from numpy.typing import NDArray

from ..errors import ModelError
from .functions import Function
from .osim import OsimModel, axis_rotation

Tensor = torch.Tensor


# -- torch helpers -------------------------------------------------------------------------
def _skew(a: NDArray) -> NDArray:
    return np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]], dtype=np.float64)


def rotation_about(axis_k: Tensor, axis_k2: Tensor, angle: Tensor) -> Tensor:
    """Rodrigues: ``I + sin(a) K + (1 - cos(a)) K^2`` for angles ``(B,)`` -> ``(B, 3, 3)``;
    ``axis_k`` / ``axis_k2`` are the axis' skew matrix and its square."""
    eye = torch.eye(3, dtype=angle.dtype, device=angle.device)
    s = torch.sin(angle)[:, None, None]
    c = (1 - torch.cos(angle))[:, None, None]
    return eye + s * axis_k + c * axis_k2


def homogeneous(r: Tensor, t: Tensor) -> Tensor:
    """``(B, 3, 3)``, ``(B, 3)`` -> ``(B, 4, 4)``."""
    bottom = torch.zeros(r.shape[0], 1, 4, dtype=r.dtype, device=r.device)
    bottom[..., 3] = 1
    return torch.cat([torch.cat([r, t[..., None]], dim=-1), bottom], dim=-2)


def euler_matrix(angles: Tensor, order: str) -> Tensor:
    """Body-fixed Euler rotation ``(B, 3)`` rad -> ``(B, 3, 3)``, e.g. ``order='XZY'`` is
    ``Rx(a0) @ Rz(a1) @ Ry(a2)``."""
    out = None
    for i, ax in enumerate(order):
        c, s = torch.cos(angles[:, i]), torch.sin(angles[:, i])
        one, zero = torch.ones_like(c), torch.zeros_like(c)
        if ax == "X":
            m = torch.stack([one, zero, zero, zero, c, -s, zero, s, c], -1)
        elif ax == "Y":
            m = torch.stack([c, zero, s, zero, one, zero, -s, zero, c], -1)
        else:
            m = torch.stack([c, -s, zero, s, c, zero, zero, zero, one], -1)
        m = m.reshape(-1, 3, 3)
        out = m if out is None else out @ m
    assert out is not None
    return out


# -- joint motions -------------------------------------------------------------------------
class JointMotion:
    """``X_FM(q_full)`` of one joint; ``q_full`` is ``(B, n_full)``."""

    #: indices (into the full coordinate vector) this joint reads
    coordinate_indices: tuple[int, ...] = ()

    def transform(self, qf: Tensor) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError


@dataclass(eq=False)
class _Axis:
    rotation: bool
    axis: NDArray[np.float64]
    index: int  # into q_full, -1 for none
    function: Function


class SpatialJoint(JointMotion):
    """OpenSim spatial transform (see module docstring). ``axes``: 3 rotation then 3
    translation axes as ``(rotation, unit axis, full-coordinate index or -1, function)``."""

    def __init__(self, axes: Sequence[tuple[bool, NDArray, int, Function]]) -> None:
        if len(axes) != 6 or [a[0] for a in axes] != [True] * 3 + [False] * 3:
            raise ModelError("a spatial joint needs 3 rotation axes followed by 3 translation axes")
        self.axes = [_Axis(bool(r), np.asarray(a, float) / np.linalg.norm(a), int(i), f) for r, a, i, f in axes]
        self.coordinate_indices = tuple(sorted({a.index for a in self.axes if a.index >= 0}))
        # constant parts, precomputed in float64
        self._static_r = []
        for a in self.axes[:3]:
            if a.index < 0 or a.function.is_constant:
                val = float(a.function(np.zeros(1))[0])
                self._static_r.append(axis_rotation(a.axis, val))
            else:
                self._static_r.append(None)
        self._static_t = np.zeros(3)
        for a in self.axes[3:]:
            if a.index < 0 or a.function.is_constant:
                self._static_t += float(a.function(np.zeros(1))[0]) * a.axis
        self._cache: dict[Any, Any] = {}

    def _consts(self, dtype: torch.dtype, device: torch.device) -> Any:
        key = (dtype, device)
        if key not in self._cache:
            kw = {"dtype": dtype, "device": device}
            rot = []
            for a, sr in zip(self.axes[:3], self._static_r):
                if sr is not None:
                    rot.append(("static", torch.as_tensor(sr, **kw)))
                else:
                    k = _skew(a.axis)
                    rot.append(("dyn", torch.as_tensor(k, **kw), torch.as_tensor(k @ k, **kw)))
            tra = [torch.as_tensor(a.axis, **kw) for a in self.axes[3:]]
            self._cache[key] = (rot, tra, torch.as_tensor(self._static_t, **kw))
        return self._cache[key]

    def transform(self, qf: Tensor) -> Tensor:
        rot, tra, t0 = self._consts(qf.dtype, qf.device)
        b = qf.shape[0]
        r = None
        for a, spec in zip(self.axes[:3], rot):
            if spec[0] == "static":
                m = spec[1].expand(b, 3, 3)
            else:
                m = rotation_about(spec[1], spec[2], a.function.torch(qf[:, a.index]))
            r = m if r is None else r @ m
        assert r is not None
        t = t0.expand(b, 3)
        for a, ax in zip(self.axes[3:], tra):
            if a.index >= 0 and not a.function.is_constant:
                t = t + a.function.torch(qf[:, a.index])[:, None] * ax
        return homogeneous(r, t)


class ConstantCurvatureJoint(JointMotion):
    """Spine segment bending with constant curvature over arc length ``length`` (m).

    Coordinates ``(bending, extension, twist)`` are the X-Z-Y body-fixed angles
    ``(qx, qz, qy)`` of the end frame in ``F`` (``R = Rx(qx) Rz(qz) Ry(qy)``). The end point
    lies on the circular arc of length ``L`` that leaves ``F``'s origin along +Y and ends
    tangent to ``R @ y``: with ``l = R @ y`` and bend angle ``a = angle(l, y)``::

        p = L * ((1 - cos a) / (a sin a) * (l_x, 0, l_z) + (0, sin a / a, 0))

    (the ``r (1 - cos a)`` horizontal and ``r sin a`` vertical offsets of an arc of radius
    ``r = L / a``, thesis eq. 4.1); ``p -> (0, L, 0)`` smoothly as ``a -> 0``.
    ``transform(qf, fraction=t)`` gives the frame at arc fraction ``t`` for the angles
    ``t * q`` (vertebral level ``t`` of the segment: each of ``n`` evenly spaced levels
    turns ``q / n`` relative to the one below).
    """

    def __init__(self, indices: tuple[int, int, int], length: float) -> None:
        self.indices = tuple(int(i) for i in indices)  # (bending=x, extension=z, twist=y)
        self.coordinate_indices = tuple(sorted(self.indices))
        self.length = float(length)

    def angles(self, qf: Tensor) -> Tensor:
        """``(B, 3)`` X-Z-Y angles."""
        return qf[:, list(self.indices)]

    def transform(self, qf: Tensor, fraction: float = 1.0) -> Tensor:
        ang = self.angles(qf) * fraction
        r = euler_matrix(ang, "XZY")
        ly = r[:, :, 1]  # rotated y axis
        s2 = ly[:, 0] ** 2 + ly[:, 2] ** 2
        small = s2 < 1e-12
        s = torch.sqrt(torch.where(small, torch.ones_like(s2), s2))
        a = torch.atan2(s, ly[:, 1])
        a_safe = torch.where(small, torch.ones_like(a), a)
        g = torch.where(small, 0.5 + s2 / 24.0, (1 - torch.cos(a_safe)) / (a_safe * s))  # s = sin a
        sinc = torch.where(small, 1 - s2 / 6.0, s / a_safe)
        length = self.length * fraction
        t = torch.stack([length * g * ly[:, 0], length * sinc, length * g * ly[:, 2]], dim=-1)
        return homogeneous(r, t)


class EllipsoidJoint(JointMotion):
    """Frame ``M`` sliding on an ellipsoid (scapulothoracic joint).

    The ellipsoid has centre at ``F``'s origin and semi-axes ``radii`` (m) along ``F``'s
    axes. ``frame`` (3x3) orients the mobiliser frame ``E`` in ``F``; the coordinates
    ``(q0, q1, q2)`` times ``signs`` are X-Y-Z body-fixed angles of ``M`` in ``E``
    (abduction about ``E``'s x, elevation about its y, upward rotation about the normal);
    ``M``'s origin is the surface point whose outward normal is ``M``'s z axis, so
    ``M`` always sits on the surface with z along the normal and rotation about z only
    turns it in place.
    """

    def __init__(self, indices: tuple[int, int, int], radii: NDArray, frame: NDArray,
                 signs: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> None:
        self.indices = tuple(int(i) for i in indices)
        self.coordinate_indices = tuple(sorted(self.indices))
        self.radii = np.asarray(radii, dtype=np.float64).reshape(3)
        self.frame = np.asarray(frame, dtype=np.float64).reshape(3, 3)
        self.signs = np.asarray(signs, dtype=np.float64).reshape(3)
        if np.any(self.radii <= 0):
            raise ModelError(f"ellipsoid radii must be positive, got {self.radii}")

    def transform(self, qf: Tensor) -> Tensor:
        kw = {"dtype": qf.dtype, "device": qf.device}
        ang = qf[:, list(self.indices)] * torch.as_tensor(self.signs, **kw)
        r = torch.as_tensor(self.frame, **kw) @ euler_matrix(ang, "XYZ")
        n = r[:, :, 2]
        d2 = torch.as_tensor(self.radii ** 2, **kw)
        p = d2 * n / torch.sqrt((d2 * n * n).sum(-1, keepdim=True))
        return homogeneous(r, p)


# -- the tree ------------------------------------------------------------------------------
@dataclass(eq=False)
class KinematicTree:
    """A compiled kinematic tree (see module docstring); index ``i`` is body ``i`` and the
    joint that moves it; ``parents[i] == -1`` means the model's ground."""

    name: str
    body_names: list[str]
    joint_names: list[str]
    parents: list[int]
    parent_offsets: NDArray[np.float64]  # (n_bodies, 4, 4)
    child_offsets: NDArray[np.float64]   # (n_bodies, 4, 4)
    joints: list[JointMotion]
    coordinate_names: list[str]          # independent coordinates: the q of fk
    ranges: NDArray[np.float64]          # (n, 2)
    defaults: NDArray[np.float64]        # (n,)
    dependent_names: list[str] = field(default_factory=list)
    #: (independent index in q, function, scale) per dependent coordinate
    dependent: list[tuple[int, Function, float]] = field(default_factory=list)
    _cache: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        n = len(self.body_names)
        if not (len(self.joint_names) == len(self.parents) == len(self.joints) == n
                and self.parent_offsets.shape == (n, 4, 4) and self.child_offsets.shape == (n, 4, 4)):
            raise ModelError(f"kinematic tree {self.name!r}: inconsistent sizes")
        for i, p in enumerate(self.parents):
            if p >= i:
                raise ModelError(f"kinematic tree {self.name!r}: body {self.body_names[i]!r} comes before its parent")

    @property
    def full_coordinate_names(self) -> list[str]:
        return self.coordinate_names + self.dependent_names

    @property
    def n_coordinates(self) -> int:
        return len(self.coordinate_names)

    def body_index(self, name: str) -> int:
        try:
            return self.body_names.index(name)
        except ValueError:
            raise ModelError(f"{self.name!r} has no body {name!r}") from None

    def coordinate_index(self, name: str) -> int:
        try:
            return self.coordinate_names.index(name)
        except ValueError:
            raise ModelError(f"{self.name!r} has no independent coordinate {name!r}") from None

    def expand(self, q: Tensor) -> Tensor:
        """``(B, n)`` independent coordinates -> ``(B, n_full)`` with the coupled ones appended."""
        if not self.dependent:
            return q
        extra = [s * f.torch(q[:, i]) for i, f, s in self.dependent]
        return torch.cat([q, torch.stack(extra, dim=-1)], dim=-1)

    def constants(self, dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor]:
        key = (dtype, device)
        if key not in self._cache:
            kw = {"dtype": dtype, "device": device}
            self._cache[key] = (torch.as_tensor(self.parent_offsets, **kw),
                                torch.as_tensor(np.linalg.inv(self.child_offsets), **kw))
        return self._cache[key]


_TREES: "weakref.WeakKeyDictionary[OsimModel, KinematicTree]" = weakref.WeakKeyDictionary()


def tree_from_osim(model: OsimModel) -> KinematicTree:
    """Compile an :class:`OsimModel` (cached per model object)."""
    if model in _TREES:
        return _TREES[model]
    indep = model.independent_coordinates
    dep_names = [c.dependent for c in model.couplers]
    full = indep + dep_names
    index = {n: i for i, n in enumerate(full)}
    bidx = {b: i for i, b in enumerate(model.body_names)}
    joints: list[JointMotion] = []
    for j in model.joints:
        axes = []
        for ax in j.axes:
            i = index[ax.coordinates[0]] if ax.coordinates else -1  # -1: value f(0), fixed
            axes.append((ax.rotation, ax.axis, i, ax.function))
        joints.append(SpatialJoint(axes))
    dependent = [(index[c.independent[0]], c.function, c.scale_factor) for c in model.couplers]
    tree = KinematicTree(
        name=model.name,
        body_names=model.body_names,
        joint_names=[j.name for j in model.joints],
        parents=[bidx.get(j.parent, -1) for j in model.joints],
        parent_offsets=np.stack([j.parent_offset for j in model.joints]),
        child_offsets=np.stack([j.child_offset for j in model.joints]),
        joints=joints,
        coordinate_names=indep,
        ranges=model.ranges(),
        defaults=model.default_q(),
        dependent_names=dep_names,
        dependent=dependent,
    )
    _TREES[model] = tree
    return tree


def as_tree(model: Any) -> KinematicTree:
    """The :class:`KinematicTree` of an OsimModel, a BSM model (``.tree``) or a tree."""
    if isinstance(model, KinematicTree):
        return model
    if isinstance(model, OsimModel):
        return tree_from_osim(model)
    tree = getattr(model, "tree", None)
    if isinstance(tree, KinematicTree):
        return tree
    raise ModelError(f"cannot pose a {type(model).__name__}: not a skeleton model")


@dataclass
class FKResult:
    """Posed skeleton. ``transforms[b, i]``: body ``i``'s frame -> model ground (4x4, m);
    ``joint_centres[b, i]``: origin of joint ``i``'s child-side frame ``M`` in ground (m);
    joint ``i`` is the one that moves body ``i``."""

    transforms: Tensor
    joint_centres: Tensor
    body_names: list[str]
    joint_names: list[str]

    def body(self, name: str) -> Tensor:
        return self.transforms[:, self.body_names.index(name)]

    def joint(self, name: str) -> Tensor:
        return self.joint_centres[:, self.joint_names.index(name)]


def coerce_q(q: Any, n: int, name: str) -> Tensor:
    """``q`` (tensor, array or list; ``(B, n)`` or ``(n,)``) -> floating ``(B, n)`` tensor."""
    t = q if isinstance(q, torch.Tensor) else torch.as_tensor(np.asarray(q, dtype=np.float64))
    if t.ndim == 1:
        t = t[None]
    if t.ndim != 2 or t.shape[1] != n:
        raise ModelError(f"{name}: q must be (B, {n}) (its coordinates), got {tuple(t.shape)}")
    if not t.is_floating_point():
        t = t.to(torch.float64)
    return t


def fk(model: Any, q: Any) -> FKResult:
    """Forward kinematics: ``q`` ``(B, n)`` (or ``(n,)``) in ``tree.coordinate_names`` order
    -> :class:`FKResult` with ``transforms`` ``(B, n_bodies, 4, 4)`` and ``joint_centres``
    ``(B, n_bodies, 3)`` in the model frame (m). Differentiable in ``q``."""
    tree = as_tree(model)
    qt = coerce_q(q, tree.n_coordinates, tree.name)
    qf = tree.expand(qt)
    x_pf, x_cm_inv = tree.constants(qt.dtype, qt.device)
    world: list[Tensor] = []
    centres: list[Tensor] = []
    for i, joint in enumerate(tree.joints):
        p = tree.parents[i]
        xf = x_pf[i] if p < 0 else world[p] @ x_pf[i]
        xm = xf @ joint.transform(qf)
        world.append(xm @ x_cm_inv[i])
        centres.append(xm[:, :3, 3])
    return FKResult(torch.stack(world, 1), torch.stack(centres, 1), tree.body_names, tree.joint_names)


forward_kinematics = fk


def marker_positions(model: OsimModel, result: FKResult) -> tuple[list[str], Tensor]:
    """World positions ``(B, n_markers, 3)`` (m) of the model's markers for a posed result."""
    names, locs, idx = [], [], []
    for m in model.markers:
        if m.body in result.body_names:
            names.append(m.name)
            locs.append(m.location)
            idx.append(result.body_names.index(m.body))
    t = result.transforms[:, idx]  # (B, M, 4, 4)
    loc = torch.as_tensor(np.array(locs), dtype=t.dtype, device=t.device)
    return names, (t[..., :3, :3] @ loc[..., None])[..., 0] + t[..., :3, 3]


# -- fast forward kinematics ---------------------------------------------------------------
def _reduce(fn: Any, scale: float = 1.0) -> tuple:
    """A coordinate function as ('const', v) | ('lin', slope, intercept) |
    ('spline', xs, ys, b, c, d, scale) | ('call', fn, scale)."""
    from .functions import (Constant, LinearFunction, MultiplierFunction, NaturalCubicSpline,
                            PiecewiseLinearFunction, SimmSpline)
    if isinstance(fn, MultiplierFunction):
        return _reduce(fn.function, scale * float(fn.scale))
    if isinstance(fn, Constant):
        return ("const", scale * float(fn.value))
    if isinstance(fn, LinearFunction):
        return ("lin", scale * float(fn.slope), scale * float(fn.intercept))
    if isinstance(fn, (SimmSpline, NaturalCubicSpline, PiecewiseLinearFunction)):
        return ("spline", *fn._coef, scale)  # type: ignore[attr-defined]
    return ("call", fn, scale)


class CompiledTree:
    """Forward kinematics of a :class:`KinematicTree`, vectorised
    over joints: the same result as :func:`fk` (transforms and
    joint centres, model frame, m) in a fraction of the time, for fitting. Spatial joints'
    rotations and translations are evaluated for all joints at once (linear functions and
    splines each in one batched call), the tree is composed level by level; the spine and
    scapula joints use their own motion."""

    def __init__(self, tree: Any) -> None:
        self.tree = tree
        n = len(tree.body_names)
        self.spatial = [i for i, j in enumerate(tree.joints) if isinstance(j, SpatialJoint)]
        self.other = [i for i in range(n) if i not in self.spatial]
        slots_static = np.tile(np.eye(3), (3 * len(self.spatial), 1, 1))
        lin, spl, calls = [], [], []  # rotation slots: (slot, coord, slope, intercept) ...
        t_static = np.zeros((len(self.spatial), 3))
        t_lin, t_spl, t_calls = [], [], []
        splines: list[tuple] = []
        for k, i in enumerate(self.spatial):
            joint = tree.joints[i]
            for r, a in enumerate(joint.axes[:3]):
                slot = 3 * k + r
                red = _reduce(a.function)
                if a.index < 0 or red[0] == "const":
                    slots_static[slot] = joint._static_r[r]
                elif red[0] == "lin":
                    lin.append((slot, a.index, red[1], red[2], a.axis))
                elif red[0] == "spline":
                    spl.append((slot, a.index, len(splines), a.axis))
                    splines.append(red[1:])
                else:
                    calls.append((slot, a.index, red[1], red[2], a.axis))
            t_static[k] = joint._static_t
            for a in joint.axes[3:]:
                red = _reduce(a.function)
                if a.index < 0 or red[0] == "const":
                    continue
                if red[0] == "lin":
                    t_lin.append((k, a.index, red[1], red[2], a.axis))
                elif red[0] == "spline":
                    t_spl.append((k, a.index, len(splines), a.axis))
                    splines.append(red[1:])
                else:
                    t_calls.append((k, a.index, red[1], red[2], a.axis))
        self._np = dict(slots_static=slots_static, lin=lin, spl=spl, calls=calls, t_static=t_static,
                        t_lin=t_lin, t_spl=t_spl, t_calls=t_calls, splines=splines)
        self._skew = _skew
        depth: list[int] = []
        for p in tree.parents:
            depth.append(0 if p < 0 else depth[p] + 1)
        self.levels = [[i for i in range(n) if depth[i] == d] for d in range(max(depth) + 1)]
        self._cache: dict = {}

    def _consts(self, dtype: torch.dtype) -> dict[str, Any]:
        if dtype in self._cache:
            return self._cache[dtype]
        kw = {"dtype": dtype}
        d = self._np
        sk = self._skew

        def axes(rows: list, col: int) -> tuple[torch.Tensor, torch.Tensor]:
            k = np.array([sk(r[col]) for r in rows]).reshape(-1, 3, 3)
            return torch.as_tensor(k, **kw), torch.as_tensor(k @ k, **kw)

        c: dict[str, Any] = {"R0": torch.as_tensor(d["slots_static"], **kw), "t0": torch.as_tensor(d["t_static"], **kw)}
        lin = d["lin"]
        c["lin_slot"] = torch.as_tensor([r[0] for r in lin], dtype=torch.long)
        c["lin_q"] = torch.as_tensor([r[1] for r in lin], dtype=torch.long)
        c["lin_a"] = torch.as_tensor([r[2] for r in lin], **kw)
        c["lin_b"] = torch.as_tensor([r[3] for r in lin], **kw)
        c["lin_K"], c["lin_K2"] = axes(lin, 4)
        spl = d["spl"]
        c["spl_slot"] = torch.as_tensor([r[0] for r in spl], dtype=torch.long)
        c["spl_q"] = torch.as_tensor([r[1] for r in spl], dtype=torch.long)
        c["spl_id"] = torch.as_tensor([r[2] for r in spl], dtype=torch.long)
        c["spl_K"], c["spl_K2"] = axes(spl, 3)
        for key in ("t_lin", "t_spl"):
            rows = d[key]
            c[key + "_joint"] = torch.as_tensor([r[0] for r in rows], dtype=torch.long)
            c[key + "_q"] = torch.as_tensor([r[1] for r in rows], dtype=torch.long)
            c[key + "_axis"] = torch.as_tensor(np.array([r[-1] for r in rows]).reshape(-1, 3), **kw)
        c["t_lin_a"] = torch.as_tensor([r[2] for r in d["t_lin"]], **kw)
        c["t_lin_b"] = torch.as_tensor([r[3] for r in d["t_lin"]], **kw)
        c["t_spl_id"] = torch.as_tensor([r[2] for r in d["t_spl"]], dtype=torch.long)
        # spline table, padded with knots that continue the end line
        sp = d["splines"]
        if sp:
            m = max(len(s[0]) for s in sp) + 1
            tab = np.zeros((5, len(sp), m))
            scales = np.zeros(len(sp))
            for j, (xs, ys, b, cc, dd, scale) in enumerate(sp):
                k = len(xs)
                tab[0, j, :k], tab[1, j, :k], tab[2, j, :k], tab[3, j, :k], tab[4, j, :k] = xs, ys, b, cc, dd
                extra = xs[-1] + 1e6 * np.arange(1, m - k + 1)
                tab[0, j, k:] = extra
                tab[1, j, k:] = ys[-1] + b[-1] * (extra - xs[-1])
                tab[2, j, k:] = b[-1]
                tab[2, j, k - 1] = b[-1]  # beyond the last knot: the end slope, linear
                tab[3, j, k - 1] = tab[4, j, k - 1] = 0.0
                scales[j] = scale
            c["tab"] = torch.as_tensor(tab, **kw)
            c["tab_scale"] = torch.as_tensor(scales, **kw)
            c["tab_x0"] = c["tab"][0, :, 0]
            c["tab_b0"] = c["tab"][2, :, 0]
            c["tab_y0"] = c["tab"][1, :, 0]
        t = self.tree
        c["P"] = torch.as_tensor(t.parent_offsets, **kw)
        c["Cinv"] = torch.as_tensor(np.linalg.inv(t.child_offsets), **kw)
        c["C_t"] = torch.as_tensor(t.child_offsets[:, :3, 3], **kw)
        c["spatial"] = torch.as_tensor(self.spatial, dtype=torch.long)
        self._cache[dtype] = c
        return c

    def _splines(self, c: dict, x: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        """Evaluate splines ``ids`` at ``x`` (B, len(ids))."""
        tab = c["tab"][:, ids]  # (5, S, m)
        xs = tab[0]
        k = torch.searchsorted(xs, x.detach().T.contiguous(), right=True).T - 1  # (B, S)
        k = k.clamp(0, xs.shape[1] - 2)
        g = lambda row: torch.gather(row.expand(x.shape[0], -1, -1), 2, k[..., None])[..., 0]  # noqa: E731
        dx = x - g(tab[0])
        inside = g(tab[1]) + dx * (g(tab[2]) + dx * (g(tab[3]) + dx * g(tab[4])))
        x0 = c["tab_x0"][ids]
        below = c["tab_y0"][ids] + (x - x0) * c["tab_b0"][ids]
        return c["tab_scale"][ids] * torch.where(x < x0, below, inside)

    def __call__(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``q`` (B, n) -> (transforms (B, n_bodies, 4, 4), joint centres (B, n_bodies, 3))."""
        tree = self.tree
        c = self._consts(q.dtype)
        d = self._np
        qf = tree.expand(q)
        b = q.shape[0]
        eye = torch.eye(3, dtype=q.dtype)
        rot = c["R0"].expand(b, -1, -1, -1).clone()
        if len(c["lin_slot"]):
            ang = qf[:, c["lin_q"]] * c["lin_a"] + c["lin_b"]
            s, co = torch.sin(ang)[..., None, None], (1 - torch.cos(ang))[..., None, None]
            rot[:, c["lin_slot"]] = eye + s * c["lin_K"] + co * c["lin_K2"]
        if len(c["spl_slot"]):
            ang = self._splines(c, qf[:, c["spl_q"]], c["spl_id"])
            s, co = torch.sin(ang)[..., None, None], (1 - torch.cos(ang))[..., None, None]
            rot[:, c["spl_slot"]] = eye + s * c["spl_K"] + co * c["spl_K2"]
        for slot, qi, fn, scale, axis in d["calls"]:
            ang = scale * fn.torch(qf[:, qi])
            k = torch.as_tensor(self._skew(axis), dtype=q.dtype)
            rot[:, slot] = eye + torch.sin(ang)[:, None, None] * k + (1 - torch.cos(ang))[:, None, None] * (k @ k)
        r = rot[:, 0::3] @ rot[:, 1::3] @ rot[:, 2::3]  # (B, n_spatial, 3, 3)
        t = c["t0"].expand(b, -1, -1)
        terms = []
        if len(c["t_lin_joint"]):
            val = qf[:, c["t_lin_q"]] * c["t_lin_a"] + c["t_lin_b"]
            terms.append((c["t_lin_joint"], val[..., None] * c["t_lin_axis"]))
        if len(c["t_spl_joint"]):
            val = self._splines(c, qf[:, c["t_spl_q"]], c["t_spl_id"])
            terms.append((c["t_spl_joint"], val[..., None] * c["t_spl_axis"]))
        for k, qi, fn, scale, axis in d["t_calls"]:
            terms.append((torch.as_tensor([k]), (scale * fn.torch(qf[:, qi]))[:, None, None]
                          * torch.as_tensor(axis, dtype=q.dtype)))
        for idx, val in terms:
            t = t.index_add(1, idx, val)
        xj_sp = homogeneous(r.reshape(-1, 3, 3), t.reshape(-1, 3)).reshape(b, -1, 4, 4)
        n = len(tree.body_names)
        xj = torch.zeros(b, n, 4, 4, dtype=q.dtype)
        xj = xj.index_copy(1, c["spatial"], xj_sp)
        for i in self.other:
            xj = xj.index_copy(1, torch.as_tensor([i]), tree.joints[i].transform(qf)[:, None])
        local = c["P"] @ xj @ c["Cinv"]  # (B, n, 4, 4)
        world: list[torch.Tensor | None] = [None] * n
        for lv in self.levels:
            roots = [i for i in lv if tree.parents[i] < 0]
            kids = [i for i in lv if tree.parents[i] >= 0]
            for i in roots:
                world[i] = local[:, i]
            if kids:
                par = torch.stack([world[tree.parents[i]] for i in kids], 1)  # type: ignore[misc]
                w = par @ local[:, kids]
                for k, i in enumerate(kids):
                    world[i] = w[:, k]
        tw = torch.stack(world, 1)  # type: ignore[arg-type]
        centres = (tw[..., :3, :3] @ c["C_t"][..., None])[..., 0] + tw[..., :3, 3]
        return tw, centres
