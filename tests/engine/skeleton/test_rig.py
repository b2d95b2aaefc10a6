"""One rig for skin and bones: skinning carried over from Anny, poses of skin, bones and joints."""
from __future__ import annotations

import numpy as np
import torch

from intus.engine.skeleton.bsm import POSE_DOF
from intus.engine.skeleton.kinematics import CompiledTree, fk
from intus.engine.skeleton.rig import N_Q, rig_vertex_subset


def _posed(rig, values):
    q = rig.q(values)
    with torch.no_grad():
        out = rig(q)
    return q, out.vertices[0].numpy(), out.joints[0].numpy()


def test_rest_pose_reproduces_the_body_and_weights_are_a_partition(rig):
    _, v, j = _posed(rig, {})
    np.testing.assert_allclose(v, rig.rest_vertices_mm, atol=1e-9)
    np.testing.assert_allclose(rig.weights.sum(1), 1.0, atol=1e-9)
    assert rig.weights.min() >= 0
    names = rig.body_names
    # carried over from Anny's bones: every skeleton body that moves skin owns some vertices
    owned = set(np.array(names)[np.unique(rig.weights.argmax(1))])
    for b in ("pelvis", "femur_r", "tibia_l", "calcn_r", "toes_l", "thorax", "head", "humerus_l",
              "ulna_r", "radius_r", "hand_l", "lumbar_body"):
        assert b in owned, b
    assert rig.weights[:, names.index("talus_r")].max() == 0  # Anny's foot goes to the calcaneus
    # the rest joints are the skeleton's (the rule skeleton's: the regressed joint centres; the
    # learned correction moves them on purpose, test_placement checks the rules')
    target = rig.skeleton.joint_centres_mm()
    for k, p in target.items():
        if k in rig.joint_names:
            np.testing.assert_allclose(j[rig.joint_names.index(k)], p, atol=1e-6)


def test_compiled_fk_equals_fk_on_random_poses(rig):
    tree = rig.skeleton.tree
    rng = np.random.default_rng(11)
    q = rng.uniform(tree.ranges[:, 0], tree.ranges[:, 1], size=(64, N_Q))
    q[:, len(POSE_DOF):] = rng.normal(scale=0.2, size=(64, 3))
    q[0, POSE_DOF.index("knee_angle_r")] = 2.6  # beyond the spline knots: linear extrapolation
    q[1, POSE_DOF.index("knee_angle_l")] = -0.2
    qt = torch.as_tensor(q)
    ref = fk(tree, qt)
    t, c = CompiledTree(tree)(qt)
    assert float((ref.transforms - t).abs().max()) < 1e-12
    assert float((ref.joint_centres - c).abs().max()) < 1e-12
    x = qt[:2].clone().requires_grad_(True)
    t2, _ = CompiledTree(tree)(x)
    (g,) = torch.autograd.grad(t2[:, :, :3, 3].sum(), x)
    x2 = qt[:2].clone().requires_grad_(True)
    (g2,) = torch.autograd.grad(fk(tree, x2).transforms[:, :, :3, 3].sum(), x2)
    np.testing.assert_allclose(g.numpy(), g2.numpy(), atol=1e-10)


def test_knee_and_forearm_dofs_move_skin_bones_and_joints_together(rig):
    names = rig.body_names
    w = rig.weights
    _, v0, j0 = _posed(rig, {})
    q_rest = rig.q_rest
    knee = POSE_DOF.index("knee_angle_r")
    _, v1, j1 = _posed(rig, {"knee_angle_r": q_rest[knee] + 1.2})
    below = [names.index(b) for b in ("tibia_r", "patella_r", "talus_r", "calcn_r", "toes_r")]
    still = w[:, below].sum(1) == 0
    moved = np.linalg.norm(v1 - v0, axis=1)
    assert moved[still].max() < 1e-9  # one DOF: only the shank and foot skin move
    assert moved[w[:, names.index("calcn_r")] > 0.99].min() > 100  # the foot swings back
    ji = rig.joint_names
    assert np.linalg.norm(j1[ji.index("walker_knee_r")] - j0[ji.index("walker_knee_r")]) < 10  # Walker knee glides
    assert np.linalg.norm(j1[ji.index("ankle_r")] - j0[ji.index("ankle_r")]) > 200
    # skin rigidly bound to a bone keeps its distance to the bone's vertices
    tib = next(m for m in rig.bone_meshes(rig.q()) if m.name == "r_tibia")
    tib1 = next(m for m in rig.bone_meshes(rig.q({"knee_angle_r": q_rest[knee] + 1.2})) if m.name == "r_tibia")
    rigid = np.flatnonzero(w[:, names.index("tibia_r")] > 0.999)
    d0 = np.linalg.norm(v0[rigid, None] - tib.vertices[None, ::10], axis=-1)
    d1 = np.linalg.norm(v1[rigid, None] - tib1.vertices[None, ::10], axis=-1)
    np.testing.assert_allclose(d0, d1, atol=1e-6)
    # pronation / supination turns the distal forearm and the hand, not the elbow
    ps = POSE_DOF.index("pro_sup_l")
    _, v2, j2 = _posed(rig, {"pro_sup_l": q_rest[ps] - 0.8})
    moved = np.linalg.norm(v2 - v0, axis=1)
    hand = w[:, names.index("hand_l")] > 0.99
    upper = (w[:, names.index("humerus_l")] > 0.99)
    assert moved[upper].max() < 1e-9 and moved[hand].mean() > 20
    assert np.linalg.norm(j2[ji.index("elbow_l")] - j0[ji.index("elbow_l")]) < 1e-9


def test_vertex_subset_spreads_over_the_body(rig):
    idx = rig_vertex_subset(rig, 800)
    assert 600 < len(idx) < 1200 and len(np.unique(idx)) == len(idx)
    owners = set(rig.weights[idx].argmax(1))
    assert owners == set(rig.weights.argmax(1))
    with torch.no_grad():
        full = rig(rig.q()).vertices[0]
        part = rig(rig.q(), idx).vertices[0]
    np.testing.assert_allclose(part.numpy(), full[idx].numpy())
