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
    assert (tmp_path / "out" / "skel.mot").is_file()


def test_a_fit_object_with_pose_and_transform_is_accepted(anny, posed, registry):
    pose, verts = posed

    class Fit:  # what engine.fitting.dxa.DxaFit offers
        model_name = "anny"
        shape = SHAPE
        transform = WorldTransform(np.eye(3), np.zeros(3), 1000.0)
        translation_mm = np.array([15.0, -30.0, 920.0])
        vertices = None

    Fit.pose = pose
    res = registry.job("skel", {"fitted_body": Fit()}).run()
    assert res["metrics"]["mean_vertex_mm"] < 10.0 and res["pose"]["knee_angle_r"] > 0.6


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
