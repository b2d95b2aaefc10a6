import json
import sys

import numpy as np
import pytest

from intus.engine.errors import InputError, ModelError
from intus.engine.geometry import Geometry
from intus.engine.image import Image
from intus.engine.labels import LabelTable
from intus.engine.segmentation import segment
from intus.engine.segmentation.nnunet import (_ras_reorient, label_table_from_dataset, load_model_folder,
                                        nnunet_job, predict_nnunet)

DATASET = {
    "channel_names": {"0": "T1"},
    "labels": {"background": 0, "BT": 1, "LT": 2, "SAT": 3, "liver": 7},
    "numTraining": 3,
    "file_ending": ".nii.gz",
    "name": "Dataset901_Tissues",
}
PLANS = {"dataset_name": "Dataset901_Tissues", "image_reader_writer": "SimpleITKIO", "configurations": {}}


def write_model(folder, dataset=DATASET, plans=PLANS, folds=("0",), checkpoint="checkpoint_final.pth"):
    folder.mkdir(parents=True, exist_ok=True)
    if dataset is not None:
        (folder / "dataset.json").write_text(json.dumps(dataset))
    if plans is not None:
        (folder / "plans.json").write_text(json.dumps(plans))
    for f in folds:
        (folder / f"fold_{f}").mkdir(exist_ok=True)
        (folder / f"fold_{f}" / checkpoint).write_bytes(b"not a real checkpoint")
    return folder


def small_image():
    return Image(np.random.default_rng(0).random((4, 5, 6)).astype(np.float32),
                 Geometry(spacing=(1.0, 2.0, 3.0)), "small")


def test_label_table_v2_names_values_colours():
    t = label_table_from_dataset(DATASET)
    assert [(l.value, l.name) for l in t] == [(1, "BT"), (2, "LT"), (3, "SAT"), (7, "liver")]
    tissues = LabelTable.named("tissues")
    assert t.by_value(1).color == tissues.by_name("BT").color
    assert t.by_value(3).color == tissues.by_name("SAT").color
    assert t.by_value(7).color is not None


def test_label_table_v1_and_regions():
    v1 = label_table_from_dataset({"labels": {"0": "background", "1": "liver", "2": "tumour"}})
    assert [(l.value, l.name) for l in v1] == [(1, "liver"), (2, "tumour")]
    reg = label_table_from_dataset({"labels": {"background": 0, "whole": [1, 2, 3], "core": [2, 3],
                                               "enhancing": 3}, "regions_class_order": [1, 2, 3]})
    assert [(l.value, l.name) for l in reg] == [(1, "whole"), (2, "core"), (3, "enhancing")]
    with pytest.raises(InputError, match="regions_class_order"):
        label_table_from_dataset({"labels": {"background": 0, "whole": [1, 2]}})
    with pytest.raises(InputError, match="1..255"):
        label_table_from_dataset({"labels": {"background": 0, "big": 300}})
    with pytest.raises(InputError, match="labels"):
        label_table_from_dataset({"channel_names": {"0": "T1"}})
    with pytest.raises(InputError, match="integer"):
        label_table_from_dataset({"labels": {"background": 0, "x": None}})


def test_model_folder_validation(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="dataset.json and plans.json missing") as e:
        load_model_folder(empty)
    assert str(empty) in str(e.value)
    with pytest.raises(InputError, match="plans.json missing"):
        load_model_folder(write_model(tmp_path / "noplans", plans=None))
    with pytest.raises(InputError, match="dataset.json missing"):
        load_model_folder(write_model(tmp_path / "nodataset", dataset=None))
    with pytest.raises(InputError, match="no trained fold"):
        load_model_folder(write_model(tmp_path / "nofold", folds=()))
    with pytest.raises(InputError, match="does not exist"):
        load_model_folder(tmp_path / "absent")
    bad = write_model(tmp_path / "badjson")
    (bad / "plans.json").write_text("{not json")
    with pytest.raises(InputError, match="plans.json"):
        load_model_folder(bad)

    good = write_model(tmp_path / "Dataset901_Tissues" / "nnUNetTrainer__nnUNetPlans__3d_fullres",
                       folds=("0", "1"))
    m = load_model_folder(good)
    assert m.folds == ["0", "1"] and m.checkpoint == "checkpoint_final.pth"
    assert m.channels == ["T1"] and m.reader == "SimpleITKIO"
    assert [l.name for l in m.table] == ["BT", "LT", "SAT", "liver"]
    # the dataset folder above one configuration is accepted
    assert load_model_folder(tmp_path / "Dataset901_Tissues").folder == good
    write_model(tmp_path / "Dataset901_Tissues" / "nnUNetTrainer__nnUNetPlans__2d")
    with pytest.raises(InputError, match="several nnU-Net configurations"):
        load_model_folder(tmp_path / "Dataset901_Tissues")
    # best checkpoint when there is no final one
    best = load_model_folder(write_model(tmp_path / "best", checkpoint="checkpoint_best.pth"))
    assert best.checkpoint == "checkpoint_best.pth"


@pytest.fixture
def no_nnunet(monkeypatch):
    """Make ``import nnunetv2`` fail as it does where the package is not installed."""
    for name in ("nnunetv2", "nnunetv2.inference", "nnunetv2.inference.predict_from_raw_data"):
        monkeypatch.setitem(sys.modules, name, None)


def test_missing_package_says_how_to_install(tmp_path, no_nnunet):
    folder = write_model(tmp_path / "model")
    with pytest.raises(ModelError, match=r"pip install 'intus\[nnunet\]'"):
        predict_nnunet(small_image(), folder)
    with pytest.raises(ModelError, match="nnunetv2"):
        nnunet_job(small_image(), folder).run()
    with pytest.raises(ModelError, match="not installed"):
        segment(small_image(), "nnunet", model_folder=folder)
    # a bad folder is reported before the missing package
    with pytest.raises(InputError):
        predict_nnunet(small_image(), tmp_path / "absent")


def test_registry_needs_a_model_folder():
    with pytest.raises(InputError, match="model_folder"):
        segment(small_image(), "nnunet")
    with pytest.raises(InputError, match="unknown parameter"):
        segment(small_image(), "nnunet", model_folder="x", colour="red")


def test_ras_reorientation_round_trip():
    rng = np.random.default_rng(2)
    a = rng.random((4, 5, 6)).astype(np.float32)
    d = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # a rotated grid
    img = Image(a, Geometry(origin=(5, 6, 7), spacing=(1.0, 2.0, 3.0), direction=d), "rot")
    arr, spacing, inverse = _ras_reorient(img)
    assert arr.size == a.size and sorted(arr.shape) == sorted(a.shape)
    assert np.array_equal(inverse(arr), a)
    # in RAS order (axes increase towards Right, Anterior, Superior) the first voxel is the
    # most left, posterior, inferior one: largest LPS x and y, smallest z
    ijk = np.argwhere(a == arr[0, 0, 0])[0][::-1]
    w = img.geometry.index_to_world(ijk)  # LPS
    corners = img.geometry.index_to_world(np.array(np.meshgrid([0, 5], [0, 4], [0, 3])).reshape(3, -1).T)
    assert np.allclose(w, [corners[:, 0].max(), corners[:, 1].max(), corners[:, 2].min()])
    assert sorted(spacing) == [1.0, 2.0, 3.0]
