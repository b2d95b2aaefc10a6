"""The refined OSSO skeleton as a kinematic model: a subject skeleton whose bodies carry the
refinement's per-group in-plane similarities, for the ``.osim`` + ``.mot`` exports.

The refinement (:mod:`.refine`) moves each bone group ``g`` by a similarity ``T_g`` (world
LPS mm: a rotation about the A-P axis, an in-plane translation and a uniform scale about the
group's pivot; for the forearms and hands then a 3-D turn out of the image plane,
:func:`.refine.forearm_depth`). A kinematic model cannot take that as it is -- the groups
no longer meet exactly at their joints (the stitches are a soft term) -- so :func:`moved_skeleton` builds a
new :class:`~engine.skeleton.placement.SubjectSkeleton` on the same tree, with:

* **bone scales**: every body of group ``g`` is scaled by ``k_g`` about its frame origin
  (its bone meshes, bony landmarks (markers), scale factors, the spine segment's arc length);
* **the pose** ``q'`` (the ``.mot``): the coordinates that turn each joint's motion
  ``X_FM(q')`` closest (least squares over rotation matrices, and translations in metres;
  within the coordinate ranges, widened to hold ``q``) to what the moved bodies need with
  the original joint offsets -- a femur turned in the frontal plane is hip adduction, the
  root's rotation and translation carry the whole body;
* **joint offsets**: the joint frame ``M`` on each child sits at the target joint centre
  (default: the refined joint centres, :func:`.refine.moved_joints`: a stitch at the mean of
  its two groups' images), and the parent offset is solved so that the child body lands
  exactly on its moved frame: ``X_P(q') @ PO' @ X_FM(q') @ inv(CO') = Z_child`` (what no
  joint motion can take -- a tibia turned in the frontal plane against a 1-DoF knee, the gap
  left between two groups -- goes into the offset frames).

The new model's frame is the DXA's patient frame in OpenSim axes: ``world = 1000 *
OPENSIM_TO_LPS @ model`` with no translation (the root coordinates carry the placement), so
the written ``.osim`` posed by the ``.mot`` lands on the refined bones in LPS mm. At ``q'``
every body frame, bone mesh and marker is exact (float64); the joint centres equal the
targets. The written ``.osim`` adds the writer's own approximations
(:mod:`engine.skeleton.export`: the spine's and scapulae's translation splines; vertebrae
riding their segment's end body): joint centres read back 0.15 mm off on known moves of
every group (tests/engine/osso/test_kinematic.py), 0.004 mm (our reader) and 0.014 mm
(OpenSim 4.6) on the demo study. The pose solve takes about 1 s. Limits: vertebrae between a spine segment's ends follow the segment's bend
(constant curvature) instead of their group's rigid move; ellipsoid (scapulothoracic) and
knee joint motions keep their unscaled shapes (exact at ``q'``, shifted by the offsets
elsewhere); ``centres`` (the regressed joint centres) and ``q_rest`` are those of the
skeleton as placed.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError
from .groups import group_of
from .refine import GroupTransform, moved_joints

#: weight of a joint motion's translation error (per m^2) against its rotation matrix error
_TRANSLATION_WEIGHT = 1.0


def body_groups(skeleton: Any) -> dict[str, str]:
    """``{body: group}`` of a subject skeleton: the refinement group of each body's bone
    meshes (:func:`.groups.group_of`); bodies without a grouped mesh are left out.
    :class:`InputError` if a body's meshes fall in two groups."""
    out: dict[str, str] = {}
    for m in skeleton.model.meshes:
        g = group_of(m.name)
        if g is None:
            continue
        if out.setdefault(m.body, g) != g:
            raise InputError(f"body {m.body!r} holds bones of two refinement groups ({out[m.body]}, {g})")
    return out


def _similarity_world(t: GroupTransform) -> NDArray[np.float64]:
    """4x4 of a group transform (world LPS mm)."""
    c, s, k = np.cos(t.theta_rad), np.sin(t.theta_rad), t.scale
    r = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])
    m = np.eye(4)
    m[:3, :3] = k * r
    m[:3, 3] = t.pivot_mm + np.array([t.translation_mm[0], 0.0, t.translation_mm[1]]) - k * r @ t.pivot_mm
    return m if t.post is None else np.asarray(t.post, float) @ m


def _world_matrix(world: Any) -> NDArray[np.float64]:
    m = np.eye(4)
    m[:3, :3] = world.scale * np.asarray(world.rotation, float)
    m[:3, 3] = world.translation_mm
    return m


def group_transforms_from_dicts(groups: Mapping[str, Mapping[str, Any]]) -> dict[str, GroupTransform]:
    """Group transforms from their :meth:`GroupTransform.to_dict` form (a prediction's
    ``metrics["refinement"]["groups"]``)."""
    return {g: GroupTransform(float(np.radians(d["rotation_deg"])), np.asarray(d["translation_mm"], float),
                              float(np.log(d["scale"])), np.asarray(d["pivot_mm"], float),
                              None if d.get("post_mm") is None else np.asarray(d["post_mm"], float))
            for g, d in groups.items()}


def moved_skeleton(skeleton: Any, q: Any, body_moves: Mapping[str, NDArray],
                   joint_centres_mm: Mapping[str, Any] | None = None) -> tuple[Any, NDArray[np.float64]]:
    """The skeleton ``skeleton`` (a :class:`~engine.skeleton.placement.SubjectSkeleton`) at
    tree coordinates ``q`` (49,) with each body ``b`` moved by the similarity
    ``body_moves[b]`` (4x4, world LPS mm, a rotation times a uniform scale plus a
    translation; bodies not named keep their place), as a new skeleton and its pose ``q'``
    (module docstring). ``joint_centres_mm``: where the new joint centres go (``{joint:
    (3,)}``, LPS mm; joints not named: their child body's image). The new skeleton's world
    is ``1000 * OPENSIM_TO_LPS`` with no translation."""
    import torch

    from ..body.model import WorldTransform
    from ..skeleton.geometry import OPENSIM_TO_LPS
    from ..skeleton.kinematics import ConstantCurvatureJoint, fk

    tree = skeleton.tree
    q = np.asarray(q, float).reshape(-1)
    if q.shape != (tree.n_coordinates,):
        raise InputError(f"the skeleton's pose must have {tree.n_coordinates} coordinates, got {q.size}")
    world0 = WorldTransform(OPENSIM_TO_LPS, np.zeros(3), 1000.0)
    w, w0_inv = _world_matrix(skeleton.world), np.linalg.inv(_world_matrix(world0))
    n = len(tree.body_names)
    a = np.empty((n, 4, 4))  # per body: old model frame -> new model frame (similarity, m)
    k = np.ones(n)
    for i, b in enumerate(tree.body_names):
        m = np.asarray(body_moves.get(b, np.eye(4)), float)
        a[i] = w0_inv @ m @ w
        k[i] = float(np.cbrt(np.linalg.det(a[i][:3, :3])))
        if not k[i] > 0 or not np.allclose(a[i][:3, :3] @ a[i][:3, :3].T, k[i] ** 2 * np.eye(3), atol=1e-8):
            raise InputError(f"the move of body {b!r} is not a rotation with a uniform scale")
    with torch.no_grad():
        x = fk(tree, torch.as_tensor(q[None])).transforms[0].numpy()
    z = a @ x  # moved body frames, scaled; make them rigid (the scale goes to the geometry)
    z[:, :3, :3] /= k[:, None, None]

    joints = [ConstantCurvatureJoint(j.indices, j.length * k[i]) if isinstance(j, ConstantCurvatureJoint) else j
              for i, j in enumerate(tree.joints)]
    co = tree.child_offsets.copy()
    co[:, :3, 3] *= k[:, None]
    targets = joint_centres_mm or {}
    for i, jn in enumerate(tree.joint_names):
        if jn in targets:
            p = (w0_inv @ np.append(np.asarray(targets[jn], float), 1.0))[:3]
            co[i, :3, 3] = np.linalg.solve(z[i][:3, :3], p - z[i][:3, 3])
    # what each joint's motion must be with the original parent offsets
    z_parent = np.stack([np.eye(4) if p < 0 else z[p] for p in tree.parents])
    want = np.linalg.inv(tree.parent_offsets) @ np.linalg.inv(z_parent) @ z @ co
    q_new = _fit_pose(tree, joints, want, q)
    kw = {"dtype": torch.float64}
    with torch.no_grad():
        qf = tree.expand(torch.as_tensor(q_new[None], **kw))
        xfm = np.stack([j.transform(qf)[0].numpy() for j in joints])
    po = np.linalg.inv(z_parent) @ z @ co @ np.linalg.inv(xfm)
    new_tree = dataclasses.replace(tree, parent_offsets=po, child_offsets=co, joints=joints, _cache={})

    kb = dict(zip(tree.body_names, k))
    model = skeleton.model
    meshes = [dataclasses.replace(m, vertices=np.asarray(m.vertices, float) * kb[m.body]) for m in model.meshes]
    spine = {s: dataclasses.replace(seg, length=seg.length * kb[seg.body]) for s, seg in model.spine.items()}
    new_model = dataclasses.replace(model, tree=new_tree, meshes=meshes, spine=spine, _cache={})
    new = dataclasses.replace(
        skeleton, model=new_model, world=world0,
        scales={b: np.asarray(s, float) * kb.get(b, 1.0) for b, s in skeleton.scales.items()},
        bony={name: (b, np.asarray(p, float) * kb.get(b, 1.0)) for name, (b, p) in skeleton.bony.items()})
    return new, q_new


def _fit_pose(tree: Any, joints: list, want: NDArray, q0: NDArray) -> NDArray[np.float64]:
    """Tree coordinates whose joint motions ``joints[i].transform`` come closest to
    ``want[i]`` (4x4; rotation matrices and translations in m), from ``q0``, within the
    coordinate ranges widened to hold ``q0`` (L-BFGS-B on the exact gradient)."""
    import torch
    from scipy.optimize import minimize

    kw = {"dtype": torch.float64}
    want_t = torch.as_tensor(want, **kw)
    lo = np.minimum(tree.ranges[:, 0], q0)
    hi = np.maximum(tree.ranges[:, 1], q0)

    def energy(v: NDArray) -> tuple[float, NDArray]:
        qt = torch.as_tensor(v[None], **kw).requires_grad_(True)
        qf = tree.expand(qt)
        xfm = torch.stack([j.transform(qf)[0] for j in joints])
        e = ((xfm[:, :3, :3] - want_t[:, :3, :3]) ** 2).sum() + _TRANSLATION_WEIGHT * (
            (xfm[:, :3, 3] - want_t[:, :3, 3]) ** 2).sum()
        e.backward()
        return float(e.detach()), qt.grad[0].numpy().copy()

    res = minimize(energy, np.clip(q0, lo, hi), jac=True, method="L-BFGS-B", bounds=list(zip(lo, hi)),
                   options={"maxiter": 2000, "ftol": 1e-15, "gtol": 1e-12})
    return np.asarray(res.x, float)


def refined_skeleton(skeleton: Any, q: Any, transforms: Mapping[str, Any],
                     joint_centres_mm: Mapping[str, Any] | None = None) -> tuple[Any, NDArray[np.float64]]:
    """The OSSO skeleton after the refinement as a kinematic skeleton and its pose
    (:func:`moved_skeleton`): ``skeleton`` placed at tree coordinates ``q`` (49,), each body
    moved by its group's ``transforms[group]`` (:class:`~.refine.GroupTransform` or its
    ``to_dict`` form). ``joint_centres_mm``: the refined joint centres (default: computed
    from the transforms as the refinement does)."""
    tr = {g: t if isinstance(t, GroupTransform) else group_transforms_from_dicts({g: t})[g]
          for g, t in transforms.items()}
    groups = body_groups(skeleton)
    moves = {b: _similarity_world(tr[g]) for b, g in groups.items() if g in tr}
    if joint_centres_mm is None:
        joint_centres_mm = moved_joints(skeleton.joint_centres_mm(q), tr)
    return moved_skeleton(skeleton, q, moves, joint_centres_mm)
