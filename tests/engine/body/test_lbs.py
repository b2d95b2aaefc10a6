"""Rodrigues, forward kinematics and skinning against independent numpy / scipy computations."""
from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from intus.engine.body.lbs import kinematic_levels, quaternion_features, rigid_transforms, rodrigues, rotmat_to_rotvec, skin


def test_rodrigues_matches_scipy_and_is_smooth_at_zero():
    rng = np.random.default_rng(1)
    r = rng.normal(0, 1.2, (50, 3))
    r[0] = 0.0
    r[1] = [1e-7, -2e-7, 0.0]
    got = rodrigues(torch.as_tensor(r)).numpy()
    want = Rotation.from_rotvec(r).as_matrix()
    assert np.abs(got - want).max() < 1e-9
    x = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    rodrigues(x)[0, 1].backward()  # d R01 / d r at 0 is -e_z: finite, exact
    assert torch.allclose(x.grad, torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64))
    back = rotmat_to_rotvec(torch.as_tensor(want[2:])).numpy()
    assert np.abs(Rotation.from_rotvec(back).as_matrix() - want[2:]).max() < 1e-8


def test_quaternion_features_are_star_convention():
    r = np.array([[0.3, -0.2, 0.9]])
    q = Rotation.from_rotvec(r).as_quat()  # x, y, z, w
    got = quaternion_features(torch.as_tensor(r)).numpy()
    assert np.allclose(got[0, :3], q[0, :3], atol=1e-12) and np.isclose(got[0, 3], q[0, 3] - 1.0)


def test_forward_kinematics_chain_matches_manual_composition():
    parents = [-1, 0, 1, 1]
    joints = np.array([[0, 0, 0], [0, 1, 0], [0, 2, 0], [1, 1, 0]], float)
    rots = Rotation.from_rotvec([[0, 0, 0.3], [0.4, 0, 0], [0, 0.2, 0], [0, 0, 0]])
    posed, t = rigid_transforms(torch.as_tensor(rots.as_matrix())[None], torch.as_tensor(joints)[None], parents)
    # world rotation of joint k = product of local rotations from the root
    g0 = rots[0]
    g1 = g0 * rots[1]
    p1 = g0.apply(joints[1] - joints[0]) + joints[0]
    p2 = g1.apply(joints[2] - joints[1]) + p1
    p3 = g1.apply(joints[3] - joints[1]) + p1
    assert np.allclose(posed[0].numpy(), [joints[0], p1, p2, p3], atol=1e-12)
    # a rest point attached to joint 2 follows joint 2's rigid motion
    x = np.array([0.5, 2.5, 0.1])
    want = (g1 * rots[2]).apply(x - joints[2]) + p2
    got = (t[0, 2, :3, :3].numpy() @ x) + t[0, 2, :3, 3].numpy()
    assert np.allclose(got, want, atol=1e-12)
    assert kinematic_levels(parents) == [[0], [1], [2, 3]]


def test_skin_blends_transforms_linearly():
    v = torch.tensor([[[1.0, 0, 0], [0, 1.0, 0]]], dtype=torch.float64)
    t = torch.eye(4, dtype=torch.float64).repeat(1, 2, 1, 1)
    t[0, 1, :3, 3] = torch.tensor([0.0, 0.0, 2.0])
    w = torch.tensor([[1.0, 0.0], [0.5, 0.5]], dtype=torch.float64)
    out = skin(v, w, t)
    assert torch.allclose(out, torch.tensor([[[1.0, 0, 0], [0, 1.0, 1.0]]], dtype=torch.float64))
