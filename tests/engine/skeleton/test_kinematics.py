"""Forward kinematics against nimblephysics' own, and its torch behaviour."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from intus.engine.errors import ModelError
from intus.engine.skeleton.data import rajagopal_osim_path
from intus.engine.skeleton.kinematics import as_tree, fk, marker_positions


def _random_poses(tree, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo, hi = tree.ranges[:, 0], tree.ranges[:, 1]
    q = lo + (hi - lo) * rng.random((n, len(lo)))
    for name in ("pelvis_tx", "pelvis_ty", "pelvis_tz"):  # in range, but no need to fly 5 m away
        q[:, tree.coordinate_index(name)] = rng.uniform(-1.0, 1.0, n)
    return q


def test_fk_matches_nimblephysics_on_200_random_poses(rajagopal):
    import nimblephysics as nimble

    tree = as_tree(rajagopal)
    osf = nimble.biomechanics.OpenSimParser.parseOsim(str(rajagopal_osim_path()))
    sk = osf.skeleton
    dofs = [d.getName() for d in sk.getDofs()]
    order = [tree.coordinate_index(d) for d in dofs]  # nimble's DOF order, by name
    joints = [sk.getJoint(i) for i in range(sk.getNumJoints())]
    bodies = [sk.getBodyNode(i).getName() for i in range(sk.getNumBodyNodes())]
    assert len(joints) == 20 and set(bodies) == set(rajagopal.body_names) - {"patella_r", "patella_l"}
    q = _random_poses(tree, 200, seed=7)
    ours = fk(rajagopal, torch.tensor(q, dtype=torch.float64))
    worst_joint = worst_rot = 0.0
    for k in range(len(q)):
        for i, j in enumerate(order):  # nimble's array setters crash under numpy 2; set one by one
            sk.setPosition(i, float(q[k, j]))
        theirs = sk.getJointWorldPositions(joints).reshape(-1, 3)
        for jt, p in zip(joints, theirs):
            worst_joint = max(worst_joint, float(np.abs(ours.joint(jt.getName())[k].numpy() - p).max()))
        for b in bodies:
            ref = sk.getBodyNode(b).getWorldTransform().matrix()
            mine = ours.body(b)[k].numpy()
            worst_joint = max(worst_joint, float(np.abs(mine[:3, 3] - ref[:3, 3]).max()))
            worst_rot = max(worst_rot, float(np.abs(mine[:3, :3] - ref[:3, :3]).max()))
    assert worst_joint < 1e-5  # metres
    assert worst_rot < 1e-6


def test_walker_knee_couples_translation_and_patella(rajagopal):
    tree = as_tree(rajagopal)
    q = np.tile(rajagopal.default_q(), (3, 1))
    k = tree.coordinate_index("knee_angle_r")
    q[:, k] = [0.0, 1.0, 2.0]
    res = fk(rajagopal, torch.tensor(q))
    femur, tibia, patella = (res.body(n).numpy() for n in ("femur_r", "tibia_r", "patella_r"))
    rel = [np.linalg.inv(f) @ t for f, t in zip(femur, tibia)]
    # the knee centre (M origin) moves with the spline translations of the Walker knee
    wk = rajagopal.joint("walker_knee_r")
    centre = [np.linalg.inv(f) @ np.r_[c, 1.0] for f, c in zip(femur, res.joint("walker_knee_r").numpy())]
    p1, p2 = (wk.axes[3].function, wk.axes[4].function)
    for angle, c in zip([0.0, 1.0, 2.0], centre):
        local = np.linalg.inv(wk.parent_offset) @ c
        expect = p1(np.array([angle]))[0] * wk.axes[3].axis + p2(np.array([angle]))[0] * wk.axes[4].axis
        assert np.allclose(local[:3], expect, atol=1e-12)
    assert not np.allclose(rel[0], rel[1])
    # the patella follows knee_angle_r through the coupler (beta = knee angle)
    pf = rajagopal.joint("patellofemoral_r")
    for angle, f, p in zip([0.0, 1.0, 2.0], femur, patella):
        local = np.linalg.inv(f) @ p
        tx = pf.axes[3].function(np.array([angle]))[0]
        ty = pf.axes[4].function(np.array([angle]))[0]
        assert np.allclose(local[:3, 3], pf.parent_offset[:3, 3] + [tx, ty, 0.00275], atol=1e-12)


def test_dtype_batch_and_gradients(rajagopal):
    tree = as_tree(rajagopal)
    q = torch.tensor(_random_poses(tree, 4, seed=2))
    r64 = fk(rajagopal, q)
    r32 = fk(rajagopal, q.float())
    assert r32.transforms.dtype == torch.float32
    assert torch.allclose(r32.joint_centres.double(), r64.joint_centres, atol=1e-5)
    one = fk(rajagopal, q[0])  # (n,) is a batch of one
    assert one.transforms.shape == (1, 22, 4, 4)
    assert torch.allclose(one.transforms[0], r64.transforms[0])
    with pytest.raises(ModelError, match="37"):
        fk(rajagopal, torch.zeros(2, 36))
    qq = q[:1].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: fk(rajagopal, x).joint_centres, (qq,), eps=1e-6, atol=1e-6)


def test_markers_follow_their_bodies(rajagopal):
    tree = as_tree(rajagopal)
    q = torch.tensor(_random_poses(tree, 2, seed=4))
    res = fk(rajagopal, q)
    names, pos = marker_positions(rajagopal, res)
    assert len(names) == len(rajagopal.markers) and pos.shape == (2, len(names), 3)
    i = names.index("RACR")
    t = res.body("torso").numpy()
    loc = [m for m in rajagopal.markers if m.name == "RACR"][0].location
    assert np.allclose(pos[:, i].numpy(), (t[:, :3, :3] @ loc) + t[:, :3, 3])
