"""The published SKEL path, on a stand-in pickle with the structure of skel_male.pkl (tiny
vertex counts, real key names, scipy sparse matrices), loaded through body-models."""
from __future__ import annotations

import numpy as np
import pytest

import torch  # noqa: E402
import body_models  # noqa: F401,E402  (in the dev extra: fails, does not skip, where it is missing)

from intus.engine.errors import InputError  # noqa: E402
from intus.engine.jobs import CancelToken, Progress  # noqa: E402
from intus.engine.skeleton.bsm import BSM_BONES, POSE_DOF  # noqa: E402
from intus.engine.skeleton.geometry import opensim_to_lps  # noqa: E402
from intus.plugins.skel import SkelPredictor  # noqa: E402
from intus.plugins.skel.published import AXIS_END, WIDTH_PAIR, PublishedSkel, pose_vector, validate_pickle  # noqa: E402

from .skel_standin import TETRA_JOINTS, write_tetra_standin  # noqa: E402

JOINTS = TETRA_JOINTS


@pytest.fixture(scope="module")
def standin(tmp_path_factory):
    path = tmp_path_factory.mktemp("skel") / "skel_male.pkl"
    data = write_tetra_standin(path, np.random.default_rng(0))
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
    write_tetra_standin(path, np.random.default_rng(1), drop=("skel_weights_rigid", "per_joint_rot"))
    with pytest.raises(InputError, match="skel_weights_rigid") as err:
        validate_pickle(path)
    assert str(path) in str(err.value)
    with pytest.raises(InputError, match="not found"):
        PublishedSkel(tmp_path / "nothing.pkl")
    (tmp_path / "junk.pkl").write_bytes(b"not a pickle")
    with pytest.raises(InputError, match="junk.pkl"):
        PublishedSkel(tmp_path / "junk.pkl")


def test_a_crafted_skel_pickle_runs_no_code(tmp_path):
    """A well-keyed SKEL pickle with an os.system payload (the reproduced attack): refused by
    the check and by PublishedSkel, before any code of the file runs."""
    import os
    import pickle

    from intus.engine.errors import UnsupportedFormatError

    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            return os.system, (f"touch '{marker}'",)

    data = write_tetra_standin(tmp_path / "skel_male.pkl", np.random.default_rng(2))
    path = tmp_path / "evil" / "skel_male.pkl"
    path.parent.mkdir()
    path.write_bytes(pickle.dumps({**data, "bone_names": [Evil()] + data["bone_names"][1:]}))
    for load in (validate_pickle, PublishedSkel):
        with pytest.raises(UnsupportedFormatError, match="refusing to load posix.system") as err:
            load(path)
        assert str(path) in str(err.value)
        assert not marker.exists()


def test_body_models_never_unpickles_the_file(tmp_path, monkeypatch):
    """body-models reads the SKEL file with a plain pickle.load: PublishedSkel hands it the
    safely read dict instead (pickle.load made to fail here), and restores body-models after."""
    import pickle

    from body_models.skel import _io

    path = tmp_path / "skel_female.pkl"
    data = write_tetra_standin(path, np.random.default_rng(3))

    def refuse(*args, **kwargs):
        raise AssertionError("plain pickle.load called on a user's file")

    monkeypatch.setattr(pickle, "load", refuse)
    model = PublishedSkel(path)
    assert model.num_skin_vertices == len(data["skin_template_v"])
    np.testing.assert_allclose(model.model.rest_vertices.numpy(), data["skin_template_v"], atol=1e-6)
    assert _io.pickle is pickle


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
    from intus.plugins.skel.published import fit_to_vertices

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
