"""HIT's products on constructed predictions: uncertainty overlay, DXA thickness, exports,
and the Dice / volume comparison of two label maps (engine.stats.compare_labels)."""
from __future__ import annotations

import csv
import io
import json

import numpy as np
import pytest

from intus.engine.dxa import DxaScan, coronal_geometry
from intus.engine.errors import InputError
from intus.engine.geometry import Geometry
from intus.engine.hit.prediction import CLASSES, TissuePrediction, volumes_and_fractions
from intus.engine.hit.products import (UNCERTAINTY_LEVELS, extras, uncertainty, uncertainty_overlay,
                                       write_products)
from intus.engine.hit.thickness import projected_thickness
from intus.engine.image import Image
from intus.engine.labels import LabelMap, LabelTable
from intus.engine.stats import compare_labels

SPACING = (2.0, 3.0, 5.0)  # x, y (A-P), z mm
SHAPE = (12, 30, 20)  # (z, y, x)


def make_prediction(seed: int = 0) -> TissuePrediction:
    """A box body: SAT shell, LT inside, a BT rod, and probabilities whose top two classes
    are known per voxel (random margins)."""
    g = Geometry(origin=(-20.0, -45.0, 100.0), spacing=SPACING)
    lab = np.zeros(SHAPE, np.uint8)
    lab[2:10, 5:25, 3:17] = 3
    lab[3:9, 8:22, 5:15] = 2
    lab[3:9, 12:18, 9:11] = 1
    rng = np.random.default_rng(seed)
    top = rng.uniform(0.4, 1.0, SHAPE).astype(np.float32)
    second = ((1.0 - top) * rng.uniform(0.5, 1.0, SHAPE)).astype(np.float32)
    probs = np.zeros((len(CLASSES), *SHAPE), np.float32)
    k, j, i = np.indices(SHAPE)
    probs[lab, k, j, i] = top
    other = (lab + 1) % len(CLASSES)
    probs[other, k, j, i] = second
    rest = (lab + 2) % len(CLASSES)
    probs[rest, k, j, i] += 1.0 - top - second
    labels = LabelMap(lab, g, LabelTable.named("tissues"), name="HIT tissues")
    vols, fr = volumes_and_fractions(lab, float(np.prod(SPACING)))
    return TissuePrediction(labels, probs, CLASSES, vols, fr)


def test_uncertainty_overlay_grades_the_two_likeliest_classes():
    pred = make_prediction()
    p = pred.probabilities
    s = np.sort(p, axis=0)
    u_ref = 1.0 - (s[-1] - s[-2])
    assert np.allclose(uncertainty(p), u_ref, atol=1e-6)
    assert np.allclose(uncertainty(p), pred.uncertainty(), atol=1e-6)
    ov = uncertainty_overlay(pred)
    assert ov.geometry.isclose(pred.geometry) and ov.shape == pred.labels.shape
    expect = np.zeros(SHAPE, np.uint8)
    for n, lo in enumerate(UNCERTAINTY_LEVELS, start=1):
        expect[u_ref >= lo] = n
    assert np.array_equal(ov.array, expect)
    assert 0 < np.count_nonzero(ov.array == 0) < ov.array.size  # sure voxels stay transparent
    assert [lab.value for lab in ov.table] == [1, 2, 3, 4] and ov.provenance["overlay"]


def test_projected_thickness_sums_each_tissue_along_ap():
    pred = make_prediction()
    lab = pred.labels
    # a DXA grid of 1 mm pixels covering the body (rows run from the top down)
    x0, z_top = -20.0, 100.0 + 5.0 * (SHAPE[0] - 1)
    rows, cols = 60, 40
    g = coronal_geometry((1.0, 1.0), origin=(x0, 0.0, z_top))
    t = projected_thickness(lab, g, (1, rows, cols), {"BT": 1, "LT": 2, "SAT": 3})
    # at the DXA pixel over voxel column (x index 10, z index 5): count the voxels per class
    xi, zk = 10, 5
    col, row = int(round((-20.0 + 2.0 * xi - x0) / 1.0)), int(round((z_top - (100.0 + 5.0 * zk)) / 1.0))
    column = lab.array[zk, :, xi]
    for name, v in (("BT", 1), ("LT", 2), ("SAT", 3)):
        assert t[name][row, col] == pytest.approx(3.0 * np.count_nonzero(column == v), abs=1e-4)
    assert t["body"][row, col] == pytest.approx(3.0 * np.count_nonzero(column), abs=1e-4)
    assert t["body"][0, 0] == 0.0 and t["SAT"].max() == pytest.approx(3.0 * 20)
    # total tissue volume is conserved by the projection (mm of thickness x pixel area)
    full = projected_thickness(lab, coronal_geometry((0.5, 0.5), origin=(x0, 0.0, z_top)), (1, 130, 90))
    vol_ml = float(full["body"].sum()) * 0.25 / 1000.0
    assert vol_ml == pytest.approx(np.count_nonzero(lab.array) * np.prod(SPACING) / 1000.0, rel=0.08)
    oblique = LabelMap(lab.array, Geometry(lab.geometry.origin, lab.geometry.spacing,
                                           [[1, 0, 0], [0, 0.8, 0.6], [0, -0.6, 0.8]]), lab.table)
    with pytest.raises(InputError):
        projected_thickness(oblique, g, (1, rows, cols))


def test_extras_give_layers_ready_outputs_with_a_dxa():
    pred = make_prediction()
    g = coronal_geometry((2.0, 2.0), origin=(-24.0, 0.0, 160.0))
    soft = Image(np.ones((1, 40, 30), np.float32), g, name="DXA soft tissue", modality="DXA")
    dxa = DxaScan(soft, Image(soft.array.copy(), g, name="DXA bone", modality="DXA"))
    out = extras(pred, dxa)
    assert isinstance(out["uncertainty"], LabelMap)
    th = out["dxa_thickness"]
    assert set(th) == {"BT", "LT", "SAT", "IMVAT", "body"}
    for im in th.values():
        assert im.shape == soft.shape and im.geometry.isclose(g) and im.metadata["display"]["space"] == "dxa"
    assert float(th["IMVAT"].array.max()) == 0.0 and float(th["LT"].array.max()) > 0.0


def test_exports_write_probability_maps_and_volumes(tmp_path):
    from intus.engine.io.nifti import read_image

    pred = make_prediction()
    files = write_products(pred, tmp_path)
    assert len(files["probabilities"]) == len(CLASSES) + 1
    for k, name in enumerate(CLASSES):
        im = read_image(tmp_path / f"probability_{name}.nii.gz")
        assert np.allclose(im.array, pred.probabilities[k]) and im.geometry.isclose(pred.geometry)
    u = read_image(tmp_path / "uncertainty.nii.gz")
    assert np.allclose(u.array, pred.uncertainty(), atol=1e-6)
    doc = json.loads((tmp_path / "volumes.json").read_text())
    got = {r["tissue"]: r for r in doc["tissues"]}
    voxel_l = np.prod(SPACING) / 1e6
    for v, name in enumerate(CLASSES[1:], start=1):
        assert got[name]["volume_l"] == pytest.approx(np.count_nonzero(pred.labels.array == v) * voxel_l)
    assert doc["body_l"] == pytest.approx(np.count_nonzero(pred.labels.array) * voxel_l)
    rows = list(csv.DictReader(io.StringIO((tmp_path / "volumes.csv").read_text())))
    assert [r["tissue"] for r in rows] == list(CLASSES[1:])
    assert sum(float(r["fraction"]) for r in rows) == pytest.approx(1.0, abs=1e-3)


def test_compare_labels_dice_and_volumes_also_across_grids():
    pred = make_prediction()
    a = pred.labels
    ref_arr = a.array.copy()
    ref_arr[:, :, :8][ref_arr[:, :, :8] == 3] = 2  # the reference calls part of the SAT lean
    ref = LabelMap(ref_arr, a.geometry, a.table, name="segmentation")
    rows, how = compare_labels(a, ref)
    assert how == "same"
    by = {r.name: r for r in rows}
    voxel_ml = np.prod(SPACING) / 1000.0
    for v, name in ((1, "BT"), (2, "LT"), (3, "SAT")):
        x, y = a.array == v, ref_arr == v
        assert by[name].dice == pytest.approx(2 * np.count_nonzero(x & y) / (x.sum() + y.sum()))
        assert by[name].volume_ml == pytest.approx(x.sum() * voxel_ml)
        assert by[name].reference_ml == pytest.approx(y.sum() * voxel_ml)
    assert by["BT"].dice == 1.0 and by["SAT"].dice < 1.0 and by["IMVAT"].dice is None
    assert by["SAT"].difference_percent > 0
    # a reference on a finer grid that shares the voxel centres is pasted exactly
    fine = Geometry(a.geometry.origin, (2.0, 1.5, 5.0))
    up = np.repeat(ref_arr, 2, axis=1)[:, :-1]
    rows2, how2 = compare_labels(a, LabelMap(up, fine, a.table))
    assert how2 in ("pasted", "resampled")
    assert {r.name: r.dice for r in rows2}["BT"] == pytest.approx(1.0)
