"""A human-shaped stand-in for the published SKEL pickle, built from Anny and the Intus BSM rig.

The licensed ``skel_male.pkl`` is never in the repository; tests of the published path need a
file with its structure that body-models loads and whose forward is a human body. This one
has the real key names, array ranks and sparse types (scipy sparse where body-models calls
``.toarray()``), with other vertex counts:

* ``skin_template_v`` / ``skin_template_f``: Anny's rest surface (adult template shape, its
  zero pose: arms down and out) without its eyes and teeth, decimated to about SKEL's vertex
  count (so that an Anny body has *another* topology), OpenSim frame (m);
* ``shapedirs`` (V, 3, 10): the first 10 principal directions of Anny's rest surfaces over
  random adult phenotypes, scaled so that each beta has unit variance (SMPL-style);
* ``posedirs`` (V, 3, 207): zeros (no pose correctives); ``J_regressor`` (24, V): the joint
  regressor again (body-models reads only its row count);
* ``skin_weights`` (V, 24): the rig's weights (Anny's carried onto the BSM bodies; patellae
  merged into the tibiae);
* ``J_regressor_osim`` (24, V): per SKEL joint, non-negative weights summing to one on the
  200 vertices nearest the BSM joint, least-squares fitted so that they regress the rig's
  joint centres of three body shapes;
* ``skel_template_v`` / ``skel_template_f``: the rig's BSM bone meshes in its rest pose;
  ``skel_weights_rigid`` one bone per vertex; ``skel_weights`` the same but interpolated on
  the vertebrae (weight ``f`` on the segment's bone, ``1 - f`` on its parent, ``f`` the
  vertebra's height fraction in its segment), as SKEL's spine;
* ``osim_kintree_table``, ``bone_names``: BSM's 24 bones in SKEL's order;
* ``apose_rel_transfo`` / ``per_joint_rot``: set so that body-models' SKEL axes (Rajagopal's
  joint axes) act in each BSM body frame of the rig's rest pose: body-models rotates joint
  ``k`` by ``F Rp F^T`` with ``F = Rk Ra^T`` (``Ra`` the rotation of ``apose_rel_transfo``,
  ``Rk`` its bone alignment from ``per_joint_rot`` and ``apose_rel_transfo``'s translations);
  translations = the template's parent-relative joint offsets, ``per_joint_rot`` = the
  rotation making ``Rk`` the identity at the template shape, ``Ra = F^T Rk``.
"""
from __future__ import annotations

import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import scipy.sparse as sp
import torch
from numpy.typing import NDArray
from scipy.optimize import nnls
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from intus.engine.skeleton.bsm import BSM_BONES, POSE_DOF
from intus.engine.skeleton.placement import rotation_between

#: the template's phenotype (an adult: Anny's adult ages are 0.77-0.83)
TEMPLATE_SHAPE = {"gender": 0.5, "age": 0.8, "muscle": 0.5, "weight": 0.5, "height": 0.5, "proportions": 0.5}
#: extra shapes whose rig joints the regressor is fitted to
REGRESSOR_SHAPES = (
    {"gender": 1.0, "age": 0.8, "muscle": 0.7, "weight": 0.7, "height": 0.85, "proportions": 0.6},
    {"gender": 0.0, "age": 0.78, "muscle": 0.3, "weight": 0.3, "height": 0.15, "proportions": 0.4},
)
_MERGE = {"patella_r": "tibia_r", "patella_l": "tibia_l"}
_NUM_BETAS = 10


@dataclass
class Standin:
    """The written pickle and what tests need to drive it: ``betas_for(shape)`` projects an
    Anny phenotype onto the stand-in's shape space."""

    path: Path
    data: dict[str, Any]
    vertex_map: NDArray[np.int64]  # stand-in skin vertex -> nearest Anny vertex
    anny: Any

    def anny_rest_m(self, shape: Mapping[str, float]) -> NDArray[np.float64]:
        """Anny's rest surface of ``shape`` (OpenSim m, all its vertices)."""
        return _anny_rest_m(self.anny, [shape])[0]

    def betas_for(self, shape: Mapping[str, float]) -> NDArray[np.float64]:
        """Least-squares betas of an Anny phenotype (its rest-surface displacement)."""
        d = (self.anny_rest_m(shape) - _anny_rest_m(self.anny, [TEMPLATE_SHAPE])[0])[self.vertex_map]
        a = self.data["shapedirs"].reshape(-1, _NUM_BETAS)
        return np.linalg.lstsq(a, d.reshape(-1), rcond=None)[0]


def _anny_rest_m(model: Any, shapes: list[Mapping[str, float]]) -> NDArray[np.float64]:
    from intus.engine.skeleton.geometry import lps_to_opensim

    s = torch.cat([model.shape_from_dict(dict(x)) for x in shapes])
    with torch.no_grad():
        v = model(s, model.zero_pose(len(shapes))).vertices.double().numpy()
    return lps_to_opensim(v)


def _main_component(v: NDArray, f: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """The largest connected part (Anny's body, without its eyes and teeth): vertices,
    triangles, indices of the vertices kept."""
    n = len(v)
    a = sp.coo_matrix((np.ones(f.size), (f.ravel(), np.roll(f, 1, 1).ravel())), shape=(n, n))
    _, lab = connected_components(a, directed=False)
    keep = lab == np.bincount(lab).argmax()
    idx = np.flatnonzero(keep)
    remap = np.full(n, -1)
    remap[idx] = np.arange(len(idx))
    ff = remap[f[keep[f].all(1)]]
    return v[idx], ff, idx


def _joint_regressor(template: NDArray, rests: list[NDArray], joints: list[NDArray], k: int = 200,
                     ridge: float = 1e-3) -> sp.csr_matrix:
    """Per joint: non-negative weights summing to one on its ``k`` nearest template vertices,
    least squares over the (rest surface, joints) pairs with a small ridge (spreads them)."""
    tree = cKDTree(template)
    rows, cols, vals = [], [], []
    for j in range(joints[0].shape[0]):
        _, nn = tree.query(joints[0][j], k=k)
        a = np.concatenate([r[nn].T for r in rests] + [1e3 * np.ones((1, k)), np.sqrt(ridge) * np.eye(k)])
        b = np.concatenate([jj[j] for jj in joints] + [[1e3], np.zeros(k)])
        w, _ = nnls(a, b, maxiter=50 * k)
        w /= w.sum()
        rows += [j] * k
        cols += list(nn)
        vals += list(w)
    return sp.csr_matrix((vals, (rows, cols)), shape=(joints[0].shape[0], len(template)))


def build_standin(model: Any, path: Path, *, samples: int = 48, reduction: float = 0.5, seed: int = 0) -> Standin:
    """Write the stand-in pickle to ``path`` (see the module docstring); a few seconds."""
    from intus.engine.skeleton.kinematics import fk
    from intus.engine.skeleton.rig import build_rig
    from intus.engine.surface import _decimate

    rng = np.random.default_rng(seed)
    # the stand-in's own bones sit inside its own skin, as the published SKEL's do: the rule
    # skeleton (the learned one follows real ANSUR forearms, longer than Anny's)
    rigs = [build_rig(model, s, skeleton="rules") for s in (TEMPLATE_SHAPE, *REGRESSOR_SHAPES)]
    rig = rigs[0]
    world = rig.skeleton.world
    anny_v = world.inverse_np(rig.rest_vertices_mm)
    v_main, f_main, main_idx = _main_component(anny_v, np.asarray(model.faces, np.int64))
    skin_v, skin_f = _decimate(v_main, f_main, reduction)
    vmap = main_idx[cKDTree(v_main).query(skin_v)[1]]

    # shape space: principal directions of random adult phenotypes' rest surfaces
    lo = {"age": (0.77, 0.85), "gender": (0.0, 1.0)}
    shapes = [{n: float(rng.uniform(*lo.get(n, (0.1, 0.9)))) for n in TEMPLATE_SHAPE} for _ in range(samples)]
    disp = (_anny_rest_m(model, shapes) - anny_v[None])[:, vmap].reshape(samples, -1)
    _, sv, vt = np.linalg.svd(disp, full_matrices=False)
    shapedirs = (vt[:_NUM_BETAS] * (sv[:_NUM_BETAS, None] / np.sqrt(samples))).T.reshape(-1, 3, _NUM_BETAS)

    # bones: BSM order, the rig's bodies (patellae merged)
    tree = rig.skeleton.tree
    body_of = {b: BSM_BONES.index(_MERGE.get(b, b)) for b in tree.body_names}
    bone_body = [tree.body_names.index(b) for b in BSM_BONES]
    parents = [-1 if tree.parents[i] < 0 else body_of[tree.body_names[tree.parents[i]]] for i in bone_body]
    n = len(BSM_BONES)

    def rest_joints(r: Any) -> NDArray[np.float64]:
        res = fk(r.skeleton.tree, torch.as_tensor(r.q_rest[None]))
        return res.joint_centres[0].numpy()[bone_body]  # model frame = OpenSim (m): world is a pure rotation

    joints = [rest_joints(r) for r in rigs]
    rests = [skin_v] + [skin_v + (world.inverse_np(r.rest_vertices_mm) - anny_v)[vmap] for r in rigs[1:]]
    regressor = _joint_regressor(skin_v, rests, joints)

    w = np.zeros((len(skin_v), n))
    np.add.at(w.T, [body_of[b] for b in tree.body_names], rig.weights[vmap].T)
    skin_w = sp.csc_matrix(w / w.sum(1, keepdims=True))

    bsm = rig.skeleton.model
    q = torch.as_tensor(rig.q_rest[None])
    posed = bsm.pose_meshes(q[:, :len(POSE_DOF)], q[:, len(POSE_DOF):])
    verts, faces, wr, ws, off = [], [], [], [], 0
    for m, pv in zip(bsm.meshes, posed):
        b = body_of[m.body]
        nv = len(m.vertices)
        verts.append(pv[0].numpy())
        faces.append(np.asarray(m.faces) + off)
        one = np.zeros((nv, n))
        one[:, b] = 1.0
        wr.append(one.copy())
        if m.segment is not None:  # a vertebra: between its segment's bone and the parent
            f = bsm.spine[m.segment].fraction(int(m.level))
            one[:, b] = f
            one[:, body_of[bsm.spine[m.segment].parent]] = 1.0 - f
        ws.append(one)
        off += nv

    # body-models' axes (Rajagopal's, about bone frames aligned with the ground in OpenSim's
    # default pose) act in each BSM body frame of the rest pose
    frames = fk(tree, q).transforms[0].numpy()[bone_body, :3, :3]
    j0 = regressor @ skin_v
    rel = j0 - j0[np.maximum(parents, 0)]
    rel[0] = j0[0]
    child = [next((c for c in range(n) if parents[c] == k), 0) for k in range(n)]
    bone_vec = rel[child].copy()
    apose_vec = rel[child].copy()
    for k, c in ((16, 17), (21, 22)):  # body-models' forearm: ulna -> hand
        bone_vec[k] = rel[child[k]] + rel[child[c]]
        apose_vec[k] = bone_vec[k]
    bone_vec[12] = rel[child[11]]  # body-models orients the thorax along lumbar -> thorax
    fixed = (0, 5, 10, 13, 18, 23)
    per_joint_rot = np.tile(np.eye(3), (n, 1, 1))
    for k in range(n):
        if k not in fixed:
            per_joint_rot[k] = rotation_between(apose_vec[k], bone_vec[k])
    apose = np.tile(np.eye(4), (n, 1, 1))
    apose[:, :3, :3] = np.transpose(frames, (0, 2, 1)) @ per_joint_rot
    apose[:, :3, 3] = rel

    data = {
        "skin_template_v": skin_v.astype(np.float64), "skin_template_f": skin_f.astype(np.uint32),
        "shapedirs": shapedirs, "posedirs": np.zeros((len(skin_v), 3, 207), np.float32),
        "skin_weights": skin_w, "J_regressor_osim": regressor, "J_regressor": regressor.copy(),
        "osim_kintree_table": np.array([parents, list(range(n))], np.int64),
        "skel_template_v": np.concatenate(verts), "skel_template_f": np.concatenate(faces).astype(np.uint32),
        "skel_weights": sp.csc_matrix(np.concatenate(ws)), "skel_weights_rigid": sp.csc_matrix(np.concatenate(wr)),
        "apose_rel_transfo": apose, "per_joint_rot": per_joint_rot, "bone_names": list(BSM_BONES),
    }
    path = Path(path)
    with open(path, "wb") as fh:
        pickle.dump(data, fh)
    return Standin(path, data, vmap, model)


# --- the small stand-in: a tetrahedron of skin and one of bone per joint ---------------------
TETRA_PARENTS = [-1, 0, 1, 2, 3, 4, 0, 6, 7, 8, 9, 0, 11, 12, 12, 14, 15, 16, 17, 12, 19, 20, 21, 22]
#: its joint positions, OpenSim frame (m): +X anterior, +Y up, +Z right
TETRA_JOINTS = np.array([
    [0, 0.95, 0], [0, 0.88, 0.08], [0, 0.50, 0.09], [0, 0.10, 0.09], [-0.02, 0.05, 0.09], [0.15, 0.02, 0.09],
    [0, 0.88, -0.08], [0, 0.50, -0.09], [0, 0.10, -0.09], [-0.02, 0.05, -0.09], [0.15, 0.02, -0.09],
    [0, 1.05, 0], [0, 1.20, 0], [0, 1.55, 0],
    [-0.05, 1.40, 0.15], [0, 1.42, 0.20], [0, 1.12, 0.22], [0.01, 1.10, 0.23], [0, 0.85, 0.24],
    [-0.05, 1.40, -0.15], [0, 1.42, -0.20], [0, 1.12, -0.22], [0.01, 1.10, -0.23], [0, 0.85, -0.24],
])
_TET = np.array([[0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.01], [-0.01, -0.01, -0.01]])
_TET_F = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])


def write_tetra_standin(path: Path, rng: np.random.Generator, drop: tuple[str, ...] = (), bone_size: float = 2.0,
                        bone_offset_m: tuple[float, float, float] = (0.0, -0.03, 0.0)) -> dict[str, Any]:
    """A tiny SKEL pickle (real key names, scipy sparse weights and regressors): per joint a
    1 cm tetrahedron of skin and one ``bone_size`` times larger of bone, shifted by
    ``bone_offset_m``, rigidly weighted; random shape and pose blend shapes. ``drop``: keys to
    leave out. Returns the dict written."""
    n = len(TETRA_PARENTS)
    skin_v = (TETRA_JOINTS[:, None] + _TET[None]).reshape(-1, 3)
    owner = np.repeat(np.arange(n), 4)
    faces = (_TET_F[None] + 4 * np.arange(n)[:, None, None]).reshape(-1, 3)
    onehot = sp.csc_matrix((np.ones(4 * n), (np.arange(4 * n), owner)), shape=(4 * n, n))
    regressor = sp.csr_matrix((np.full(4 * n, 0.25), (owner, np.arange(4 * n))), shape=(n, 4 * n))
    bone_v = (TETRA_JOINTS[:, None] + bone_size * _TET[None] + np.asarray(bone_offset_m)).reshape(-1, 3)
    rel = TETRA_JOINTS - TETRA_JOINTS[np.maximum(TETRA_PARENTS, 0)]
    rel[0] = TETRA_JOINTS[0]
    apose = np.tile(np.eye(4), (n, 1, 1))
    apose[:, :3, 3] = rel
    data = {
        "skin_template_v": skin_v, "skin_template_f": faces.astype(np.uint32),
        "shapedirs": rng.normal(0, 0.01, (4 * n, 3, 16)), "posedirs": rng.normal(0, 0.01, (4 * n, 3, 207)),
        "skin_weights": onehot, "J_regressor_osim": regressor, "J_regressor": regressor,
        "osim_kintree_table": np.array([TETRA_PARENTS, list(range(n))], np.int64),
        "skel_template_v": bone_v, "skel_template_f": faces.astype(np.uint32),
        "skel_weights": onehot, "skel_weights_rigid": onehot,
        "apose_rel_transfo": apose, "per_joint_rot": np.tile(np.eye(3), (n, 1, 1)), "bone_names": list(BSM_BONES),
    }
    for k in drop:
        del data[k]
    with open(path, "wb") as f:
        pickle.dump(data, f)
    return data
