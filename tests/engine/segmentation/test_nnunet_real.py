"""The nnU-Net slot against the real ``nnunetv2`` package.

``scripts/bootstrap.sh`` installs nnunetv2 for ``make test`` without timm and torchvision
(``scripts/requirements-nnunet.txt``: torchvision's PyPI build would replace the CPU torch),
so this test runs everywhere ``make test`` does and fails, not skips, where nnunetv2 is
missing. It also checks that the U-Net path never imports timm or torchvision, and that a
model whose network needs timm (Primus) fails with a clear error when timm is absent.

A genuine nnU-Net v2 model folder is built in ``tmp_path``: ``dataset.json``, a 3d_fullres
``plans.json`` (2-stage PlainConvUNet, no norm, no nonlinearity) and a checkpoint whose
weights make the network the voxel-wise linear map ``logits = (0.5, z, -z)`` of the
z-scored intensity ``z``. So nnU-Net must give label 1 where ``z > 0.5``, label 2 where
``z < -0.5`` and background elsewhere — exact only when the wrapper hands nnU-Net the
array and spacing in its order (the plans use a non-trivial ``transpose_forward`` and the
image's own spacing, so a wrong spacing would resample and blur the boundaries).
"""
import json
import sys

import numpy as np
import torch

from intus.engine.geometry import Geometry
from intus.engine.image import Image
from intus.engine.labels import LabelMap
from intus.engine.segmentation import segment
from intus.engine.segmentation.nnunet import nnunet_job

import pytest

from intus.engine.errors import ModelError

from .nnunet_tiny import DATASET, PRIMUS, SHAPE, SPACING_IJK, expected_labels, plans, write_model

@pytest.fixture
def one_torch_thread():
    """One torch thread for this test, restored after (other tests' float results depend on it)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_real_nnunet_model_segments_on_the_image_grid(tmp_path, one_torch_thread):
    model = write_model(tmp_path / "Dataset990_Tiny" / "nnUNetTrainer__nnUNetPlans__3d_fullres")
    k, j, i = np.meshgrid(*(np.arange(n) for n in SHAPE), indexing="ij")
    a = (1.5 + 0.4 * np.sin(i / 3.0) * np.cos(j / 5.0) + 0.02 * k).astype(np.float32)  # > 0: no crop
    d = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])
    geo = Geometry(origin=(10.0, -20.0, 30.0), spacing=SPACING_IJK, direction=d)
    img = Image(a, geo, "tiny")

    lm = segment(img, "nnunet", model_folder=tmp_path / "Dataset990_Tiny", device="cpu")
    assert isinstance(lm, LabelMap) and lm.array.dtype == np.uint8
    assert lm.array.shape == img.shape and lm.geometry.isclose(geo)
    assert [(lab.value, lab.name) for lab in lm.table] == [(1, "SAT"), (2, "liver")]

    expected, sure = expected_labels(a)
    # nnU-Net accumulates Gaussian-weighted tiles in float16: on the image's outer faces every
    # tile's weight underflows, the logits shrink towards 0 and the 0.5 background bias may win
    # there. Inside, the map is exact; on the faces only a few voxels differ, towards background.
    inner = np.zeros(SHAPE, bool)
    inner[1:-1, 1:-1, 1:-1] = True
    assert sure.mean() > 0.98
    assert np.array_equal(lm.array[sure & inner], expected[sure & inner])
    off = sure & (lm.array != expected)
    assert off.sum() < 0.01 * off.size and not lm.array[off].any()
    assert {0, 1, 2} <= set(np.unique(lm.array).tolist())

    # the job wrapper gives the same map; one fold named explicitly, without mirroring
    job_lm = nnunet_job(img, model, folds=["0"], device="cpu", use_mirroring=False).run()
    assert np.array_equal(job_lm.array[sure & inner], expected[sure & inner])
    assert job_lm.geometry.isclose(geo) and job_lm.provenance is not None
    assert "timm" not in sys.modules and "torchvision" not in sys.modules


def test_model_needing_timm_fails_clearly_without_it(tmp_path, monkeypatch):
    folder = tmp_path / "Dataset991_Primus" / "nnUNetTrainer__nnUNetPlans__3d_fullres"
    (folder / "fold_0").mkdir(parents=True)
    (folder / "dataset.json").write_text(json.dumps(DATASET))
    (folder / "plans.json").write_text(json.dumps(plans(PRIMUS)))
    torch.save({"network_weights": {}, "trainer_name": "nnUNetTrainer",
                "init_args": {"plans": plans(PRIMUS), "configuration": "3d_fullres", "fold": 0,
                              "dataset_json": DATASET},
                "inference_allowed_mirroring_axes": (0, 1, 2)}, folder / "fold_0" / "checkpoint_final.pth")
    for name in [m for m in sys.modules if m.startswith("dynamic_network_architectures.architectures.primus")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "timm", None)  # import timm raises ImportError, installed or not
    img = Image(np.ones(SHAPE, np.float32), Geometry(spacing=SPACING_IJK), "tiny")
    with pytest.raises(ModelError, match="needs the Python package 'timm'") as err:
        segment(img, "nnunet", model_folder=folder, device="cpu")
    assert str(folder) in str(err.value)


def _tiny_image():
    k, j, i = np.meshgrid(*(np.arange(n) for n in SHAPE), indexing="ij")
    a = (1.5 + 0.4 * np.sin(i / 3.0) * np.cos(j / 5.0) + 0.02 * k).astype(np.float32)
    return Image(a, Geometry(spacing=SPACING_IJK), "tiny")


class _Payload:
    """Unpickles as os.system(...): what a crafted checkpoint runs under weights_only=False."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os

        return os.system, (f"touch '{self.marker}'",)


def test_checkpoints_are_read_without_running_code(tmp_path, one_torch_thread):
    """Intus reads checkpoints with weights_only=True and hands them to nnU-Net: a checkpoint
    with a payload is refused (ModelError naming file and global, no marker written); one
    with nnU-Net's numpy training log still segments; nnU-Net's torch is restored."""
    from nnunetv2.inference import predict_from_raw_data

    from intus.engine.segmentation.nnunet import load_checkpoint

    model = write_model(tmp_path / "Dataset990_Tiny" / "nnUNetTrainer__nnUNetPlans__3d_fullres")
    ck_path = model / "fold_0" / "checkpoint_final.pth"
    ck = torch.load(ck_path, weights_only=True)
    marker = tmp_path / "ran"
    evil = {**ck, "logging": {"payload": _Payload(marker)}}
    torch.save(evil, ck_path)
    img = _tiny_image()
    with pytest.raises(ModelError, match="refusing to load posix.system") as err:
        segment(img, "nnunet", model_folder=model, device="cpu")
    assert str(ck_path) in str(err.value) and not marker.exists()
    with pytest.raises(ModelError, match="refusing"):
        load_checkpoint(ck_path)
    assert not marker.exists()

    # what nnU-Net's trainer saves besides the weights: numpy scalars / lists in the log
    torch.save({**ck, "logging": {"ema_fg_dice": [np.float64(0.5), np.float64(0.7)],
                                  "dice_per_class_or_region": [[np.float32(0.4), np.float32(0.6)]]},
                "_best_ema": np.float64(0.7), "current_epoch": 3, "optimizer_state": {"state": {}, "param_groups": []}},
               ck_path)
    lm = segment(img, "nnunet", model_folder=model, device="cpu")
    expected, sure = expected_labels(img.array)
    inner = np.zeros(SHAPE, bool)
    inner[1:-1, 1:-1, 1:-1] = True
    assert np.array_equal(lm.array[sure & inner], expected[sure & inner])
    assert predict_from_raw_data.torch is torch


@pytest.mark.parametrize("field, name, why", [
    ("network_class_name", "subprocess.Popen", "outside"),
    ("nonlin", "os.system", "outside"),
    ("conv_op", "torch.nn.functional.conv3d", "not a class"),
])
def test_plans_naming_other_code_are_refused(tmp_path, field, name, why):
    """plans.json names the classes nnU-Net imports and calls: only nnU-Net's network
    packages and torch.nn classes pass."""
    model = write_model(tmp_path / "Dataset990_Tiny" / "nnUNetTrainer__nnUNetPlans__3d_fullres")
    p = json.loads((model / "plans.json").read_text())
    arch = p["configurations"]["3d_fullres"]["architecture"]
    if field == "network_class_name":
        arch[field] = name
    else:
        arch["arch_kwargs"][field] = name
    (model / "plans.json").write_text(json.dumps(p))
    with pytest.raises(ModelError, match=why) as err:
        segment(_tiny_image(), "nnunet", model_folder=model, device="cpu")
    assert name in str(err.value) and str(model) in str(err.value)
