"""Anny behind the BodyModel interface: world frame, batching, gradients, parts, placement."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from intus.engine.body import BODY_PARTS, LANDMARK_NAMES, WorldTransform
from intus.engine.body.anny_model import anny_age_from_years, years_from_anny_age
from intus.engine.errors import ModelError


def test_native_frame_is_lps(anny):
    out = anny()
    v, j = out.vertices[0].numpy(), out.joints[0].numpy()
    assert out.vertices.dtype == torch.float32 and v.shape == (13718, 3) and anny.faces.shape[1] == 3
    name = anny.joint_index
    head, root = j[name("head")], j[name("root")]
    assert head[2] > root[2] + 400  # +z superior, mm
    assert j[name("eye.L")][1] < head[1] - 50  # the face looks anterior (-y)
    assert j[name("eye.L")][0] > 0 > j[name("eye.R")][0]  # the subject's left is +x
    assert j[name("wrist.L")][0] > 300 and j[name("foot.L")][0] > 0
    assert 1400 < v[:, 2].max() - v[:, 2].min() < 2000  # stature in mm
    assert set(anny.landmarks) == set(LANDMARK_NAMES)


def test_batched_forward_equals_single_runs_and_is_differentiable(anny):
    shapes = torch.tensor([[0.0, 0.8, 0.5, 0.5, 0.5, 0.5], [1.0, 0.78, 0.3, 0.8, 0.2, 0.6]])
    pose = anny.zero_pose(2)
    pose[1, anny.landmarks["elbow.L"]] = torch.tensor([0.5, 0.0, 0.0])
    out = anny(shapes, pose)
    assert out.vertices.shape == (2, anny.num_vertices, 3) and out.joints.shape == (2, anny.num_joints, 3)
    for b in range(2):
        single = anny(shapes[b:b + 1], pose[b:b + 1])
        assert torch.allclose(out.vertices[b], single.vertices[0], atol=1e-3)
    s = shapes[:1].clone().requires_grad_(True)
    p = anny.zero_pose(1).requires_grad_(True)
    anny(s, p).vertices[0, :, 2].max().backward()
    assert s.grad[0, anny.shape_names.index("height")] > 0  # taller -> the top of the head rises
    assert torch.isfinite(p.grad).all()


def test_pose_rotates_about_the_joint_in_native_axes(anny):
    pose = anny.zero_pose()
    sh, el, wr = (anny.landmarks[k] for k in ("shoulder.L", "elbow.L", "wrist.L"))
    pose[0, sh] = torch.tensor([0.0, 0.6, 0.0])  # about +y (posterior): the left arm goes down
    a, b = anny(), anny(pose=pose)
    ja, jb = a.joints[0].double().numpy(), b.joints[0].double().numpy()
    assert np.allclose(ja[sh], jb[sh], atol=1e-3)  # the pivot stays
    assert jb[wr][2] < ja[wr][2] - 100 and jb[wr][0] < ja[wr][0]
    rot = Rotation.from_rotvec([0.0, 0.6, 0.0])
    for k in (el, wr):  # the arm turned rigidly by 0.6 rad about +y through the shoulder
        assert np.abs(rot.apply(ja[k] - ja[sh]) - (jb[k] - jb[sh])).max() < 0.5  # mm
    # the other side did not move
    assert np.allclose(ja[anny.landmarks["wrist.R"]], jb[anny.landmarks["wrist.R"]], atol=1e-3)


def test_world_transform_places_the_body(anny):
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 deg about z
    tr = WorldTransform(rot, np.array([10.0, -20.0, 300.0]))
    a, b = anny(), anny(transform=tr, translation_mm=torch.tensor([[0.0, 0.0, 5.0]]))
    want = a.vertices[0].double().numpy() @ rot.T + [10.0, -20.0, 305.0]
    assert np.abs(b.vertices[0].double().numpy() - want).max() < 1e-2
    assert np.allclose(tr.inverse_np(tr.apply_np([[1.0, 2.0, 3.0]])), [[1.0, 2.0, 3.0]])
    back = WorldTransform.from_dict(tr.to_dict())
    assert np.allclose(back.rotation, rot) and np.allclose(back.translation_mm, tr.translation_mm)
    with pytest.raises(ModelError):
        WorldTransform(np.diag([1.0, 1.0, -1.0]))  # a reflection is not a placement


def test_part_labels_cover_the_body_symmetrically(anny):
    labels = anny.part_labels
    assert labels.shape == (anny.num_vertices,) and set(labels) == set(BODY_PARTS)
    v = anny().vertices[0].numpy()
    for part in ("hand", "forearm", "upper_arm", "thigh", "shank", "foot"):
        left, right = anny.part_vertices(f"{part}.L"), anny.part_vertices(f"{part}.R")
        assert len(left) == len(right) > 50
        assert (v[left, 0] > 0).mean() > 0.95 and (v[right, 0] < 0).mean() > 0.95
    head = anny.part_vertices("head")
    assert v[head, 2].min() > v[anny.part_vertices("pelvis"), 2].max()


def test_shape_helpers_and_age_calibration(anny):
    s = anny.shape_from_dict({"gender": 1.0, "weight": 0.2})
    assert anny.shape_to_dict(s)["gender"] == 1.0 and anny.shape_to_dict(s)["age"] == 0.5
    with pytest.raises(ModelError, match="unknown shape"):
        anny.shape_from_dict({"bogus": 1.0})
    with pytest.raises(ModelError, match="shape must be"):
        anny(torch.zeros(1, 3))
    assert 0.77 <= anny_age_from_years(30) <= 0.83
    assert years_from_anny_age(anny_age_from_years(45.0)) == pytest.approx(45.0)
