"""The skel predictor through the predictor registry: a posed, shaped Anny body in, bones out."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from intus.engine.body.model import WorldTransform
from intus.engine.errors import InputError, JobCancelled, ModelError
from intus.engine.jobs import CancelToken, Progress
from intus.engine.predictors import Predictor, Registry, _validate
from intus.engine.skeleton.osim import load_osim
from intus.plugins.skel import SkelPredictor, export_result
from intus.engine.mesh import winding_numbers

from .conftest import BODY_SHAPE as SHAPE



@pytest.fixture(scope="module")
def registry():
    reg = Registry()
    reg.predictors["skel"] = _validate("skel", SkelPredictor())
    return reg


def test_the_predictor_satisfies_the_protocol():
    p = SkelPredictor()
    assert isinstance(p, Predictor)
    assert p.name == "skel" and p.inputs == ("fitted_body",)
    assert p.outputs == ("bone_meshes", "joint_centres", "pose")


def test_skel_predicts_bones_joints_and_pose_inside_the_body(anny, posed, registry, tmp_path):
    pose, verts = posed
    seen = []
    job = registry.job("skel", {"fitted_body": {"model": "anny", "shape": SHAPE, "vertices": verts}})
    res = job.run(lambda f, m: seen.append(f))
    assert set(registry.get("skel").outputs) <= set(res)
    assert seen[-1] == pytest.approx(1.0) and all(b >= a - 1e-9 for a, b in zip(seen, seen[1:]))
    assert res["metrics"]["mean_vertex_mm"] < 10.0  # published SKEL fits: 9-11 mm
    # the anatomical pose shows through: right knee and hip flexed, left knee straight
    q = res["pose"]
    assert q["knee_angle_r"] > 0.6 and q["hip_flexion_r"] > 0.3 and q["knee_angle_l"] < 0.25
    joints = res["joint_centres"]
    names = [k for k in joints if k.split("_")[0] in ("hip", "walker", "ankle", "elbow", "acromial")]
    w = winding_numbers(np.array([joints[k] for k in names]), verts, np.asarray(anny.faces))
    assert (w > 0.5).all(), [k for k, x in zip(names, w) if x <= 0.5]
    bones = res["bone_meshes"]
    assert len(bones) > 100 and {"r_femur", "l_tibia", "hat_skull", "scapula_r"} <= {b.name for b in bones}
    paths = export_result(res, tmp_path / "out", formats=("ply", "glb"))
    model = load_osim(paths["osim"])
    assert "knee_angle_r" in model.coordinate_names and not model.warnings
    assert json.loads(paths["joints"].read_text())["frame"] == "LPS mm"
    from intus.engine.skeleton.export import read_points

    csv_joints = read_points(paths["joints_csv"])  # the same joints as CSV (what `intus predict` writes)
    assert set(csv_joints) == set(joints)
    for k, v in joints.items():
        np.testing.assert_allclose(csv_joints[k], v, atol=5e-4)
    assert (tmp_path / "out" / "skel.mot").is_file()


def test_a_body_given_by_pose_and_transform_is_accepted(anny, posed, registry):
    pose, verts = posed
    body = {"model": "anny", "shape": SHAPE, "pose": pose, "transform": WorldTransform(np.eye(3), np.zeros(3), 1000.0),
            "translation_mm": np.array([15.0, -30.0, 920.0])}
    res = registry.job("skel", {"fitted_body": body}).run()
    assert res["metrics"]["mean_vertex_mm"] < 10.0 and res["pose"]["knee_angle_r"] > 0.6


def test_a_body_fit_is_read_by_its_type_not_guessed(tmp_path):
    """The engine's BodyFit (any kind), a BodyFitResult around it, or its saved folder give
    the predictor the fit's own fields; other objects are refused."""
    from intus.engine.fitting.mesh import MeshFit
    from intus.engine.fitting.store import BodyFitResult
    from intus.plugins.skel.predictor import as_fitted_body

    v = np.random.default_rng(0).normal(size=(12, 3)) * 100
    f = np.array([[0, 1, 2], [2, 3, 4]])
    fit = MeshFit("anny", dict(SHAPE), np.full((3, 3), 0.1), np.array([1.0, 2.0, 3.0]), WorldTransform(), v,
                  np.zeros((3, 3)), f, registered_vertices=v + 1.0)
    BodyFitResult.of(fit).save(tmp_path / "fit")
    for given in (fit, BodyFitResult.of(fit), tmp_path / "fit"):
        body = as_fitted_body(given)
        assert body.model == "anny" and body.shape == pytest.approx(SHAPE)
        assert np.array_equal(body.vertices, v) and np.array_equal(body.faces, f)
        assert np.array_equal(body.pose, fit.pose) and np.array_equal(body.translation_mm, [1.0, 2.0, 3.0])

    class LooksLikeAFit:  # duck-typed objects are no longer guessed at
        model_name, shape, vertices = "anny", dict(SHAPE), v

    with pytest.raises(InputError, match="LooksLikeAFit"):
        as_fitted_body(LooksLikeAFit())


def test_bad_inputs_and_cancel(registry):
    with pytest.raises(ModelError, match="needs fitted_body"):
        registry.job("skel", {})
    with pytest.raises(InputError, match="shape"):
        registry.job("skel", {"fitted_body": {"model": "anny", "vertices": np.zeros((10, 3))}}).run()
    with pytest.raises(ModelError, match="Anny"):
        registry.job("skel", {"fitted_body": {"model": "smpl", "shape": {}, "vertices": np.zeros((10, 3))}}).run()
    token = CancelToken()
    token.cancel()
    with pytest.raises(JobCancelled):
        SkelPredictor().predict({"fitted_body": {"model": "anny", "shape": SHAPE, "vertices": np.zeros((10, 3))}},
                                Progress(), token)


def test_a_trained_learned_skeleton_is_chosen_by_the_model_setting(anny, posed, registry, tmp_path):
    """``--model`` / the "Learned skeleton model" setting: weights written like
    ``intus train skeleton``'s (here the shipped model with forearms predicted 10 % longer)
    place the skeleton; a file that is not such weights is refused, naming it."""
    from dataclasses import replace

    from intus.engine.errors import IntusError
    from intus.engine.skeleton.learned import TARGETS, VECTOR, learned_model
    from intus.plugins.skel.predictor import LEARNED_MODEL

    shipped = learned_model()
    d = np.zeros(len(VECTOR))
    d[VECTOR.index("log_forearm")] = np.log(1.1)  # shift the vectors' PCA centre with it: no clipping
    f = np.ones(len(TARGETS))
    f[TARGETS.index("forearm")] = 1.1  # the predicted forearm 10 % longer, with the body's measurements or not

    def longer_forearm(m):
        return replace(m, coef=m.coef * f, intercept=m.intercept * f, v_mean=m.v_mean + d)

    path = tmp_path / "learned_skeleton.npz"
    replace(longer_forearm(shipped), surface=longer_forearm(shipped.surface)).save(path)
    assert LEARNED_MODEL.validate(path) is None
    pose, verts = posed
    body = {"model": "anny", "shape": SHAPE, "vertices": verts}
    base = registry.job("skel", {"fitted_body": body}).run()
    longer = registry.job("skel", {"fitted_body": body}, {"model": str(path)}).run()

    def forearm(res):
        j = res["joint_centres"]
        return float(np.linalg.norm(np.asarray(j["radius_hand_r"]) - np.asarray(j["elbow_r"])))

    assert forearm(longer) / forearm(base) == pytest.approx(1.1, abs=0.02)
    bad = tmp_path / "not_weights.npz"
    np.savez(bad, x=np.zeros(3))
    with pytest.raises(IntusError, match="not_weights"):
        LEARNED_MODEL.validate(bad)
