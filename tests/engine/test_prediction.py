"""A predictor's result saved with the study (:mod:`engine.prediction`) and read back exactly."""
from __future__ import annotations

import json

import numpy as np
import pytest

from intus.engine.errors import InputError
from intus.engine.geometry import Geometry
from intus.engine.image import Image
from intus.engine.labels import LabelMap, LabelTable
from intus.engine.mesh import Mesh
from intus.engine.prediction import Prediction
from intus.engine.study import Study


class Internal:
    """Stands for a predictor's own object that has no file form."""


def _result():
    rng = np.random.default_rng(3)
    g = Geometry(origin=(5.0, -2.0, 7.5), spacing=(1.5, 2.0, 3.0), direction=np.diag([-1.0, -1.0, 1.0]))
    tet = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])
    bones = [Mesh(rng.normal(size=(4, 3)) * 30, tet, name=f"bone {n}", color=(200, 180, 140 + n)) for n in range(3)]
    lab = LabelMap(rng.integers(0, 3, size=(4, 5, 6)).astype(np.uint8), g, LabelTable.named("tissues"), "field")
    img = Image(rng.normal(size=(4, 5, 6)).astype(np.float32), g, name="prob", modality="OT")
    return {"bone_meshes": bones, "joint_centres": {"hip_r": rng.normal(size=3), "knee_r": rng.normal(size=3)},
            "pose": {"hip_flexion_r": 0.25}, "q": rng.normal(size=46), "tissue": lab, "prob": [img],
            "metrics": {"mean_mm": np.float64(1.5), "stages": [{"stage": "root", "energy": 1e-6}]},
            "skeleton": Internal()}


def test_a_prediction_round_trips_through_a_study(tmp_path):
    res = _result()
    pred = Prediction.of("demo", res, {"skeleton": "learned", "model_file": None},
                         {"fitted_body": Mesh(np.zeros((3, 3)), np.array([[0, 1, 2]]), name="body fit")})
    assert pred.provenance["inputs"] == {"fitted_body": "body fit"} and pred.provenance["intus_version"]
    assert len(pred.objects()) == 5
    Study(name="s", predictions=[pred]).save(tmp_path / "st")
    [back] = Study.load(tmp_path / "st").predictions
    assert back.name == "demo" and back.predictor == "demo" and back.source == tmp_path / "st" / "predictions" / "demo"
    assert back.settings == {"skeleton": "learned", "model_file": None} and back.provenance == pred.provenance
    r = back.result
    for a, b in zip(res["bone_meshes"], r["bone_meshes"]):
        assert (b.name, tuple(b.color)) == (a.name, tuple(a.color))
        np.testing.assert_allclose(b.vertices, a.vertices, atol=1e-4)
        np.testing.assert_array_equal(b.faces, a.faces)
    for k, v in res["joint_centres"].items():
        np.testing.assert_array_equal(r["joint_centres"][k], v)
    np.testing.assert_array_equal(r["q"], res["q"])
    assert r["pose"] == res["pose"] and r["metrics"] == {"mean_mm": 1.5, "stages": [{"stage": "root", "energy": 1e-6}]}
    np.testing.assert_array_equal(r["tissue"].array, res["tissue"].array)
    assert r["tissue"].geometry.isclose(res["tissue"].geometry)
    assert [x.name for x in r["tissue"].table] == [x.name for x in res["tissue"].table]
    np.testing.assert_array_equal(r["prob"][0].array, res["prob"][0].array)
    assert r["prob"][0].modality == "OT"
    assert "skeleton" not in r and back.unsaved == ["skeleton (Internal)"]  # listed, never pickled


def test_keep_leaves_out_the_meshes_a_user_removed(tmp_path):
    res = _result()
    gone = res["bone_meshes"][1]
    pred = Prediction.of("demo", res)
    pred.save(tmp_path / "p", keep=lambda obj: obj is not gone)
    back = Prediction.load(tmp_path / "p")
    assert [m.name for m in back.result["bone_meshes"]] == ["bone 0", "bone 2"]


def test_a_damaged_prediction_file_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="no prediction.json"):
        Prediction.load(tmp_path)
    (tmp_path / "prediction.json").write_text("{not json")
    with pytest.raises(InputError, match="unreadable"):
        Prediction.load(tmp_path)
    (tmp_path / "prediction.json").write_text(json.dumps({"format": "intus-prediction",
                                                          "result": {"m": {"$mesh": "../../etc/passwd"}}}))
    with pytest.raises(InputError, match="outside the study folder"):
        Prediction.load(tmp_path)
