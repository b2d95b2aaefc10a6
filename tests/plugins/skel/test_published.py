"""The published SKEL path, on a stand-in pickle with the structure of skel_male.pkl (tiny
vertex counts, real key names, scipy sparse matrices), loaded through body-models."""
from __future__ import annotations

import pickle

import numpy as np
import pytest
import scipy.sparse as sp

import torch  # noqa: E402
import body_models  # noqa: F401,E402  (in the dev extra: fails, does not skip, where it is missing)

from engine.errors import InputError  # noqa: E402
from engine.jobs import CancelToken, Progress  # noqa: E402
from engine.skeleton.bsm import BSM_BONES, POSE_DOF  # noqa: E402
from engine.skeleton.geometry import opensim_to_lps  # noqa: E402
from plugins.skel import SkelPredictor  # noqa: E402
from plugins.skel.published import AXIS_END, WIDTH_PAIR, PublishedSkel, pose_vector, validate_pickle  # noqa: E402

PARENTS = [-1, 0, 1, 2, 3, 4, 0, 6, 7, 8, 9, 0, 11, 12, 12, 14, 15, 16, 17, 12, 19, 20, 21, 22]
# joint positions, OpenSim frame (m): +X anterior, +Y up, +Z right
JOINTS = np.array([
    [0, 0.95, 0], [0, 0.88, 0.08], [0, 0.50, 0.09], [0, 0.10, 0.09], [-0.02, 0.05, 0.09], [0.15, 0.02, 0.09],
    [0, 0.88, -0.08], [0, 0.50, -0.09], [0, 0.10, -0.09], [-0.02, 0.05, -0.09], [0.15, 0.02, -0.09],
    [0, 1.05, 0], [0, 1.20, 0], [0, 1.55, 0],
    [-0.05, 1.40, 0.15], [0, 1.42, 0.20], [0, 1.12, 0.22], [0.01, 1.10, 0.23], [0, 0.85, 0.24],
    [-0.05, 1.40, -0.15], [0, 1.42, -0.20], [0, 1.12, -0.22], [0.01, 1.10, -0.23], [0, 0.85, -0.24],
])
TET = np.array([[0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.01], [-0.01, -0.01, -0.01]])
TET_F = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])


def write_standin(path, rng, drop=()):
    """A SKEL pickle: a tetrahedron of skin and one of bone per joint, rigidly weighted."""
    n = len(PARENTS)
    skin_v = (JOINTS[:, None] + TET[None]).reshape(-1, 3)
    owner = np.repeat(np.arange(n), 4)
    faces = (TET_F[None] + 4 * np.arange(n)[:, None, None]).reshape(-1, 3)
    onehot = sp.csc_matrix((np.ones(4 * n), (np.arange(4 * n), owner)), shape=(4 * n, n))
    regressor = sp.csr_matrix((np.full(4 * n, 0.25), (owner, np.arange(4 * n))), shape=(n, 4 * n))
    bone_v = (JOINTS[:, None] + 2 * TET[None] + np.array([0.0, -0.03, 0.0])).reshape(-1, 3)
    rel = JOINTS - JOINTS[np.maximum(PARENTS, 0)]
    rel[0] = JOINTS[0]
    apose = np.tile(np.eye(4), (n, 1, 1))
    apose[:, :3, 3] = rel
    data = {
        "skin_template_v": skin_v, "skin_template_f": faces.astype(np.uint32),
        "shapedirs": rng.normal(0, 0.01, (4 * n, 3, 16)), "posedirs": rng.normal(0, 0.01, (4 * n, 3, 207)),
        "skin_weights": onehot, "J_regressor_osim": regressor, "J_regressor": regressor,
        "osim_kintree_table": np.array([PARENTS, list(range(n))], np.int64),
        "skel_template_v": bone_v, "skel_template_f": faces.astype(np.uint32),
        "skel_weights": onehot, "skel_weights_rigid": onehot,
        "apose_rel_transfo": apose, "per_joint_rot": np.tile(np.eye(3), (n, 1, 1)), "bone_names": list(BSM_BONES),
    }
    for k in drop:
        del data[k]
    with open(path, "wb") as f:
        pickle.dump(data, f)
    return data


@pytest.fixture(scope="module")
def standin(tmp_path_factory):
    path = tmp_path_factory.mktemp("skel") / "skel_male.pkl"
    data = write_standin(path, np.random.default_rng(0))
    return path, data, PublishedSkel(path)


def test_zero_pose_is_template_plus_shape_blend(standin):
    path, data, skel = standin
    betas = np.linspace(-2, 2, 10)
    out = skel.forward(betas)
    shaped = data["skin_template_v"] + data["shapedirs"][:, :, :10] @ betas
    np.testing.assert_allclose(out.skin.vertices, opensim_to_lps(shaped), atol=1e-3)  # mm (float32 model)
    joints = data["J_regressor_osim"] @ shaped
    for i, name in enumerate(BSM_BONES):
        np.testing.assert_allclose(out.joint_centres[name], opensim_to_lps(joints[i]), atol=1e-3)
    assert [m.name for m in out.bone_meshes] == list(BSM_BONES)
    assert list(out.pose) == list(POSE_DOF) and not any(out.pose.values())
    # mean shape, zero pose: exactly the bone template, unscaled
    zero = skel.forward()
    bones0 = np.concatenate([m.vertices for m in zero.bone_meshes])
    np.testing.assert_allclose(bones0, opensim_to_lps(data["skel_template_v"]), atol=1e-3)
    assert all(np.allclose(s, 1.0) for s in zero.bone_scales.values())


def test_bones_are_scaled_per_bone_and_stay_on_their_joints(standin):
    """Eq. 4.8: each bone scaled by its limb length ratio in its unposed frame, then posed;
    both of a limb bone's joints stay on the shaped, posed joints."""
    _, data, skel = standin
    betas = np.linspace(-0.6, 0.6, 10)
    pose = {"knee_angle_r": -0.5, "elbow_flexion_l": 0.7, "lumbar_extension": 0.2}
    out = skel.forward(betas, pose)
    rest = skel.forward(betas)
    j0 = data["J_regressor_osim"] @ data["skin_template_v"]
    args = (torch.as_tensor(betas), torch.as_tensor(pose_vector(pose)), torch.zeros(3))
    m = skel.bone_transforms(*args)[0].double().numpy()
    index = {n: i for i, n in enumerate(BSM_BONES)}
    for k, name in enumerate(BSM_BONES):
        at = opensim_to_lps(m[k, :3, :3] @ j0[k] + m[k, :3, 3])
        np.testing.assert_allclose(at, out.joint_centres[name], atol=1e-3)  # attached at its joint
        end = AXIS_END.get(name)
        if end and name not in WIDTH_PAIR:  # a limb bone: its far end on the shaped far joint
            far = opensim_to_lps(m[k, :3, :3] @ j0[index[end[0]]] + m[k, :3, 3])
            np.testing.assert_allclose(far, out.joint_centres[end[0]], atol=1e-3)
            r = (np.linalg.norm(rest.joint_centres[end[0]] - rest.joint_centres[name])
                 / (1000 * np.linalg.norm(j0[index[end[0]]] - j0[k])))
            np.testing.assert_allclose(out.bone_scales[name], r, rtol=1e-4)
    # isotropic for a long bone: distances to its joint scale by its factor, under any pose
    femur = {mm.name: mm for mm in out.bone_meshes}["femur_r"].vertices
    femur0 = opensim_to_lps(data["skel_template_v"][4 * index["femur_r"]:4 * index["femur_r"] + 4])
    d = np.linalg.norm(femur - out.joint_centres["femur_r"], axis=1)
    d0 = np.linalg.norm(femur0 - opensim_to_lps(j0[index["femur_r"]]), axis=1)
    np.testing.assert_allclose(d, out.bone_scales["femur_r"][0] * d0, rtol=1e-4)
    # leaf bones take their parent's mean factor; the pelvis is scaled across by the hip width
    np.testing.assert_allclose(out.bone_scales["toes_r"], out.bone_scales["calcn_r"].mean(), rtol=1e-5)
    w = (np.linalg.norm(rest.joint_centres["femur_r"] - rest.joint_centres["femur_l"])
         / (1000 * np.linalg.norm(j0[index["femur_r"]] - j0[index["femur_l"]])))
    assert out.bone_scales["pelvis"][1] == pytest.approx(w, rel=1e-4)


def test_one_dof_moves_only_its_bones(standin):
    _, _, skel = standin
    rest = skel.forward()
    bent = skel.forward(pose={"knee_angle_r": -0.8})
    moving = {"tibia_r", "talus_r", "calcn_r", "toes_r"}
    knee = rest.joint_centres["tibia_r"]
    np.testing.assert_allclose(bent.joint_centres["tibia_r"], knee, atol=1e-3)
    for a, b in zip(rest.bone_meshes, bent.bone_meshes):
        d = np.linalg.norm(a.vertices - b.vertices, axis=1).max()
        if a.name in moving:
            assert d > 5.0, a.name  # mm
            # rigid about the knee: distances to the knee kept
            np.testing.assert_allclose(np.linalg.norm(b.vertices - knee, axis=1),
                                       np.linalg.norm(a.vertices - knee, axis=1), atol=1e-3)
        else:
            assert d < 1e-3, a.name
    assert bent.pose["knee_angle_r"] == pytest.approx(-0.8)


def test_bad_files_name_the_file(tmp_path):
    path = tmp_path / "skel_female.pkl"
    write_standin(path, np.random.default_rng(1), drop=("skel_weights_rigid", "per_joint_rot"))
    with pytest.raises(InputError, match="skel_weights_rigid") as err:
        validate_pickle(path)
    assert str(path) in str(err.value)
    with pytest.raises(InputError, match="not found"):
        PublishedSkel(tmp_path / "nothing.pkl")
    (tmp_path / "junk.pkl").write_bytes(b"not a pickle")
    with pytest.raises(InputError, match="junk.pkl"):
        PublishedSkel(tmp_path / "junk.pkl")


def test_predictor_runs_the_published_model(standin):
    path, _, skel = standin
    pose = {"elbow_flexion_l": 1.0, "pelvis_tilt": 0.2}
    res = SkelPredictor(published_model=path).predict({"skel_pose": pose}, Progress(), CancelToken())
    ref = skel.forward(pose=pose)
    assert set(res) >= {"bone_meshes", "joint_centres", "pose"}
    for a, b in zip(res["bone_meshes"], ref.bone_meshes):
        np.testing.assert_allclose(a.vertices, b.vertices)
    res2 = SkelPredictor().predict({"skel_model": str(path), "skel_pose": pose}, Progress(), CancelToken())
    np.testing.assert_allclose(res2["joint_centres"]["hand_l"], ref.joint_centres["hand_l"])
    with pytest.raises(InputError, match="unknown SKEL pose DOF"):
        SkelPredictor(published_model=path).predict({"skel_pose": {"knee": 1.0}}, Progress(), CancelToken())


def test_fit_recovers_a_posed_shaped_body(standin):
    from plugins.skel.published import fit_to_vertices

    _, _, skel = standin
    pose = {"knee_angle_r": -0.5, "hip_flexion_l": 0.4, "elbow_flexion_r": 0.7, "lumbar_extension": 0.1}
    truth = skel.forward(np.linspace(-1, 1, 10), pose, translation_m=(0.02, 0.01, -0.03), rotation=(0, 0.2, 0))
    fit = fit_to_vertices(skel, truth.skin.vertices)  # same topology: correspondence
    assert fit.mean_mm < 1.0
    got = skel.forward(fit.betas, fit.pose, translation_m=fit.translation_m, rotation=fit.rotation)
    np.testing.assert_allclose(got.joint_centres["tibia_r"], truth.joint_centres["tibia_r"], atol=2.0)
    # through the predictor; other topologies are refused with a clear message
    res = SkelPredictor(published_model=standin[0]).predict({"skel_vertices": truth.skin.vertices},
                                                             Progress(), CancelToken())
    assert res["metrics"]["mean_mm"] < 1.0
    np.testing.assert_allclose(res["joint_centres"]["hand_r"], truth.joint_centres["hand_r"], atol=2.0)
    with pytest.raises(InputError, match="register"):
        fit_to_vertices(skel, truth.skin.vertices[:80])
