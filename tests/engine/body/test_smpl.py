"""SMPL-family files: chumpy-free loading of .pkl / .npz stand-ins, posing, placement in LPS."""
from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from intus.engine.body.smpl import SMPL_TO_LPS, SmplModel, load_smpl_file
from intus.engine.errors import InputError, ModelError, UnsupportedFormatError

from .smpl_standin import SMPL_PARENTS, _FakeChumpy, standin_arrays, write_npz, write_pkl


def _subtree(root: int) -> set[int]:
    out = {root}
    for j, p in enumerate(SMPL_PARENTS):
        if p in out:
            out.add(j)
    return out


@pytest.mark.parametrize("fmt", ["npz", "pkl"])
def test_standin_loads_with_the_same_arrays(tmp_path, fmt):
    a = standin_arrays()
    path = (write_npz if fmt == "npz" else write_pkl)(tmp_path / f"model.{fmt}", a)
    d = load_smpl_file(path)
    assert d.parents == SMPL_PARENTS
    for key, got in [("v_template", d.v_template), ("shapedirs", d.shapedirs), ("posedirs", d.posedirs),
                     ("J_regressor", d.j_regressor), ("weights", d.weights), ("f", d.faces)]:
        assert np.array_equal(got, a[key]), key
    assert d.pose_kind == "rotmat"
    assert "chumpy" not in __import__("sys").modules  # nothing imported a real chumpy


def test_zero_pose_is_template_plus_shape_blend(tmp_path):
    a = standin_arrays()
    model = SmplModel(write_pkl(tmp_path / "m.pkl", a))
    betas = np.random.default_rng(3).normal(0, 1, (2, 10))
    out = model(torch.as_tensor(betas, dtype=torch.float32), model.zero_pose(2))
    shaped = a["v_template"][None] + np.einsum("nks,bs->bnk", a["shapedirs"], betas)
    world = 1000.0 * shaped @ SMPL_TO_LPS.T
    assert np.abs(out.vertices.numpy() - world).max() < 1e-2  # mm, float32
    assert np.abs(out.rest_vertices.numpy() - world).max() < 1e-2
    joints = np.einsum("jn,bnk->bjk", a["J_regressor"], shaped)
    assert np.abs(out.joints.numpy() - 1000.0 * joints @ SMPL_TO_LPS.T).max() < 1e-2


def _elbow_case(tmp_path, posedirs_scale):
    a = standin_arrays(posedirs_scale=posedirs_scale)
    model = SmplModel(write_npz(tmp_path / "m.npz", a))
    elbow = model.joint_index("left_elbow")
    pose = model.zero_pose()
    axis_angle = np.array([0.0, 0.0, np.pi / 2])  # 90 degrees about the native +z (A-P) axis
    pose[0, elbow] = torch.as_tensor(axis_angle)
    with torch.no_grad():
        out = model(None, pose)
        rest = model(None, model.zero_pose())
    return a, model, elbow, axis_angle, out, rest


def test_elbow_rotation_moves_only_the_forearm_subtree(tmp_path):
    a, model, elbow, axis_angle, out, rest = _elbow_case(tmp_path, posedirs_scale=0.0)
    v = a["v_template"]
    centre = a["J_regressor"][elbow] @ v
    r = Rotation.from_rotvec(axis_angle)
    sub = sorted(_subtree(elbow))
    w_sub = a["weights"][:, sub].sum(1)
    expected = v + w_sub[:, None] * (r.apply(v - centre) + centre - v)
    got = model.native_transform.inverse_np(out.vertices[0].double().numpy())
    assert np.abs(got - expected).max() < 2e-6  # metres
    moved = (out.vertices[0] - rest.vertices[0]).norm(dim=1).numpy()  # mm
    off_axis = np.linalg.norm((v - centre)[:, :2], axis=1) > 0.01  # the axis is native +z
    assert moved[w_sub == 0].max() < 1e-3
    assert moved[(w_sub > 0) & off_axis].min() > 5.0
    # the wrist swings 90 degrees about the elbow: from +x (left) to +y (up) in the native frame
    wrist = model.joint_index("left_wrist")
    jn = model.native_transform.inverse_np(out.joints[0].double().numpy())
    assert np.allclose(jn[wrist] - jn[elbow], [0.0, 0.25, 0.0], atol=1e-6)


def test_pose_blend_shapes_follow_smpl_features(tmp_path):
    a, model, elbow, axis_angle, out, rest = _elbow_case(tmp_path, posedirs_scale=1e-3)
    v = a["v_template"]
    feats = np.zeros((23, 3, 3))
    feats[elbow - 1] = Rotation.from_rotvec(axis_angle).as_matrix() - np.eye(3)
    v_posed = v + a["posedirs"] @ feats.ravel()
    centre = a["J_regressor"][elbow] @ v
    r = Rotation.from_rotvec(axis_angle)
    w_sub = a["weights"][:, sorted(_subtree(elbow))].sum(1)
    expected = v_posed + w_sub[:, None] * (r.apply(v_posed - centre) + centre - v_posed)
    got = model.native_transform.inverse_np(out.vertices[0].double().numpy())
    assert np.abs(got - expected).max() < 2e-6


def test_star_quaternion_pose_features(tmp_path):
    a = standin_arrays(pose_features="star", posedirs_scale=1e-3)
    model = SmplModel(write_npz(tmp_path / "star.npz", a))
    assert model.data.pose_kind == "quat"
    betas = np.zeros((1, 10))
    betas[0, 1] = 0.7
    pose = np.zeros((24, 3))
    pose[4] = [0.5, 0.0, 0.0]  # left knee
    with torch.no_grad():
        out = model(torch.as_tensor(betas, dtype=torch.float32), torch.as_tensor(pose, dtype=torch.float32)[None])
    q = Rotation.from_rotvec(pose[1:]).as_quat()  # x y z w
    feat = np.concatenate([np.concatenate([q[:, :3], q[:, 3:] - 1.0], 1).ravel(), [betas[0, 1]]])
    shaped = a["v_template"] + a["shapedirs"] @ betas[0]
    v_posed = shaped + a["posedirs"] @ feat
    centre = a["J_regressor"][4] @ shaped
    w_sub = a["weights"][:, sorted(_subtree(4))].sum(1)
    r = Rotation.from_rotvec(pose[4])
    expected = v_posed + w_sub[:, None] * (r.apply(v_posed - centre) + centre - v_posed)
    got = model.native_transform.inverse_np(out.vertices[0].double().numpy())
    assert np.abs(got - expected).max() < 2e-6


def test_smpl_frame_parts_and_gradients(tmp_path):
    model = SmplModel(write_npz(tmp_path / "m.npz", standin_arrays()))
    out = model()
    j = out.joints[0].numpy()
    head, pelvis = j[model.joint_index("head")], j[model.joint_index("pelvis")]
    lw, rw = j[model.joint_index("left_wrist")], j[model.joint_index("right_wrist")]
    assert head[2] > pelvis[2] + 500 and lw[0] > 500 > -500 > rw[0]  # +z superior, +x left (LPS, mm)
    labels = model.part_labels
    assert set(labels[model.skinning_weights[:, model.joint_index("left_elbow")].numpy() == 1]) == {"forearm.L"}
    assert set(labels) <= set(__import__("intus.engine.body", fromlist=["BODY_PARTS"]).BODY_PARTS)
    betas = torch.zeros(1, 10, requires_grad=True)
    pose = torch.zeros(1, 24, 3, requires_grad=True)
    model(betas, pose).vertices.square().sum().backward()
    assert betas.grad.abs().sum() > 0 and pose.grad.abs().sum() > 0


def test_bad_files_are_refused_with_clear_errors(tmp_path):
    class Evil:
        def __reduce__(self):
            import os
            return (os.system, ("echo pwned",))

    evil = tmp_path / "evil.pkl"
    evil.write_bytes(pickle.dumps({"v_template": Evil()}))
    with pytest.raises(UnsupportedFormatError, match="refusing"):
        load_smpl_file(evil)
    a = standin_arrays()
    del a["J_regressor"]
    with pytest.raises(ModelError, match="missing"):
        load_smpl_file(write_npz(tmp_path / "partial.npz", a))
    a = standin_arrays()
    a["weights"] = a["weights"][:, :10]
    with pytest.raises(ModelError, match="weights"):
        load_smpl_file(write_npz(tmp_path / "badw.npz", a))
    with pytest.raises(InputError, match="not found"):
        load_smpl_file(tmp_path / "nope.pkl")
    (tmp_path / "m.obj").write_text("v 0 0 0\n")
    with pytest.raises(UnsupportedFormatError):
        load_smpl_file(tmp_path / "m.obj")


def test_numpy_and_chumpy_paths_run_no_code(tmp_path):
    """The hole of the old unpickler (any ``numpy.*`` global): numpy's test helper
    ``runstring`` exec()s its argument. Refused before it runs, wherever it sits in the file;
    a cyclic chumpy graph is refused too (no unbounded recursion)."""
    from numpy.testing._private.utils import runstring

    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            return runstring, (f"open({str(marker)!r}, 'w').close()", {})

    a = standin_arrays()
    good = write_pkl(tmp_path / "good.pkl", a)
    for protocol in (0, 2, 5):
        path = tmp_path / f"evil{protocol}.pkl"
        path.write_bytes(pickle.dumps({**a, "posedirs": [Evil()]}, protocol=protocol))
        with pytest.raises(UnsupportedFormatError, match="numpy.testing._private.utils.runstring") as err:
            load_smpl_file(path)
        assert str(path) in str(err.value)
        assert not marker.exists()
    assert load_smpl_file(good).parents == SMPL_PARENTS  # the same arrays, legitimately pickled
    with _FakeChumpy() as (Ch, _):
        node = Ch(None)
        node.x = node  # pickled through the memo: a node that is its own value
        cyclic = tmp_path / "cyclic.pkl"
        cyclic.write_bytes(pickle.dumps({**a, "shapedirs": node}, protocol=2))
    with pytest.raises(UnsupportedFormatError, match="nested too deeply"):
        load_smpl_file(cyclic)
