"""``fit_input``: the fit that suits the input, on the demo phantom (DXA and MRI), saved and reloaded."""
from __future__ import annotations

import json

import numpy as np
import pytest

from intus.engine.dxa import DxaScan
from intus.engine.errors import InputError, JobCancelled
from intus.engine.fitting.points import point_to_surface
from intus.engine.fitting.run import body_mask, fill_body, fit_input, fit_job, input_kind, known_weights
from intus.engine.fitting.silhouette import iou, silhouette
from intus.engine.fitting.store import BodyFitResult, load_fit
from intus.engine.image import Image
from intus.engine.io.mesh import read_mesh
from intus.engine.mesh import Mesh
from intus.engine.segmentation import dxa_masks
from intus.engine.study import Study
from intus.engine.surface import mask_surface


@pytest.fixture(scope="module")
def demo():
    from intus.engine.demo import simulate

    return simulate(0)


@pytest.fixture(scope="module")
def dxa_fit(demo, anny):
    return fit_input(demo.dxa, model=anny)


@pytest.fixture(scope="module")
def mri_fit(demo, anny):
    return fit_input(demo.mri, model=anny, max_points=3000)


def test_the_demo_dxa_fit_reaches_the_iou_floor(demo, dxa_fit, anny):
    res = dxa_fit
    m = res.metrics
    print(f"\ndemo DXA: IoU {m['iou']:.4f}, outline {m['boundary_mm']:.2f} mm, {m['seconds']:.1f} s, "
          f"shape {m['shape']}")
    assert res.kind == "dxa" and m["kind"] == "dxa" and m["flagged"] is False and m["reason"] == ""
    assert m["iou"] >= 0.85  # the demo is an analytic phantom, not Anny: 0.91 measured
    assert res.source["mask"] == "dxa-osso (computed)" and res.source["sex"] == "F"
    assert res.source["height_m"] == demo.dxa.height_m
    # the IoU is that of the fitted mesh's silhouette and the OSSO skin mask, recomputed here
    skin = dxa_masks(demo.dxa).array[0] >= 1
    sil = silhouette(res.mesh.vertices, res.mesh.faces, demo.dxa.geometry, skin.shape)
    assert iou(sil, skin) == pytest.approx(m["iou"], abs=1e-12)
    assert np.array_equal(res.fit.skin_mask, skin)  # the fit keeps the mask it used
    assert iou(sil, demo.dxa_masks.array[0] >= 1) > 0.85  # and against the phantom's true outline
    assert isinstance(res.mesh, Mesh) and res.mesh.vertices.shape == (anny.num_vertices, 3)
    json.dumps(m, allow_nan=False)


def test_the_demo_mri_fit_lies_on_the_skin(demo, mri_fit):
    res = mri_fit
    m = res.metrics
    print(f"\ndemo MRI (3 x 3 x 6 mm, {res.source['points']} skin points): mean {m['mean_mm']:.2f} / p95 "
          f"{m['p95_mm']:.2f} mm (tight {m['tight_mean_mm']:.2f} / {m['tight_p95_mm']:.2f}), volume diff "
          f"{m['volume_diff_pct']:+.2f} %, {m['seconds']:.1f} s")
    assert res.kind == "mri" and res.source["mask"] == "threshold" and res.source["points"] == 3000
    assert m["mean_mm"] < 15.0 and m["p95_mm"] < 35.0 and not m["flagged"]  # 9 / 23 mm measured
    assert m["tight_mean_mm"] < 2.0 and abs(m["volume_diff_pct"]) < 2.0
    # against the phantom's true skin (its body fraction), independently of the fit's own points
    truth = mask_surface(demo.body_fraction, demo.mri.geometry, level=127.5)
    rng = np.random.default_rng(0)
    pts = truth.vertices[rng.choice(len(truth.vertices), 4000, replace=False)]
    d = point_to_surface(pts, res.mesh.vertices, res.mesh.faces)
    assert d.mean() < 15.0
    json.dumps(m, allow_nan=False)


def test_the_threshold_body_mask_matches_the_phantom(demo):
    m = body_mask(demo.mri)
    truth = demo.body_fraction > 127
    assert iou(m, truth) > 0.9
    # lungs (E inside the body) are filled
    lungs = (demo.tissues.array == 0) & truth
    assert m[lungs].mean() > 0.95
    ring = np.zeros((5, 20, 20), bool)
    ring[:, 5:15, 5:15] = True
    ring[:, 8:12, 8:12] = False
    speck = np.zeros_like(ring)
    speck[0, 0, 0] = True
    assert fill_body(ring | speck).sum() == 5 * 100


def test_fits_save_and_reload_identically(dxa_fit, mri_fit, tmp_path):
    for res in (dxa_fit, mri_fit):
        out = res.save(tmp_path / res.kind)
        names = {p.name for p in out.iterdir()}
        assert {"fit.json", "fit.npz", "metrics.json", "body.ply", "result.json"} <= names
        assert not [n for n in names if n.startswith(".")]  # no temporary files left
        back = BodyFitResult.load(out)
        assert back.kind == res.kind and back.name == res.name and back.source == res.source
        assert back.metrics == res.metrics and back.shape == res.shape
        for k in ("pose", "translation_mm", "vertices", "joints", "faces"):
            assert np.array_equal(getattr(back.fit, k), getattr(res.fit, k)), k
        assert np.array_equal(back.mesh.vertices, res.mesh.vertices) and np.array_equal(back.mesh.faces,
                                                                                         res.mesh.faces)
        ply = read_mesh(out / "body.ply")
        assert np.array_equal(ply.vertices, res.mesh.vertices) and np.array_equal(ply.faces, res.mesh.faces)
        record = json.loads((out / "result.json").read_text())
        assert record["metrics"] == res.metrics and record["kind"] == res.kind
        assert type(load_fit(out)) is type(res.fit)
    assert np.array_equal(BodyFitResult.load(tmp_path / "dxa").fit.skin_mask, dxa_fit.fit.skin_mask)
    assert np.array_equal(BodyFitResult.load(tmp_path / "mri").fit.compression_mm, mri_fit.fit.compression_mm)
    with pytest.raises(InputError, match="body-fit"):
        BodyFitResult.load(tmp_path / "nothing")
    (tmp_path / "dxa" / "fit.json").write_text("{broken")
    with pytest.raises(InputError):
        BodyFitResult.load(tmp_path / "dxa")


def test_paths_and_studies_are_dispatched(demo, anny, tmp_path):
    quick = dict(stage1_iterations=3, stage2_iterations=3)
    study = Study(name="dxa case", dxa=demo.dxa, labels=[demo.dxa_masks])
    study.save(tmp_path / "case")
    res = fit_input(tmp_path / "case", model=anny, **quick)
    assert res.kind == "dxa" and res.source["mask"] == "study label map 'DXA masks (truth)'"
    assert res.source["input"] == str(tmp_path / "case")
    res = fit_input(study, model=anny, use_study_masks=False, sex="M", **quick)
    assert res.source["mask"] == "dxa-osso (computed)" and res.source["sex"] == "M"
    from intus.engine.io.mesh import write_mesh

    write_mesh(demo.meshes[0], tmp_path / "skin.ply")  # the phantom's skin surface, any topology
    res = fit_input(tmp_path / "skin.ply", model=anny, samples=1000, placement_iterations=2, pose_iterations=3,
                    free_iterations=2, metric_samples=1000)
    assert res.kind == "mesh" and res.source["item"] == demo.meshes[0].name and res.source["units"] == "auto"
    assert res.fit.input_transform.scale == 1.0 and res.metrics["target_closed"] is True
    assert input_kind(Study(images=[demo.mri], dxa=demo.dxa)) == "mri"
    assert input_kind(study) == "dxa" and input_kind(demo.dxa) == "dxa"
    assert input_kind(Study(meshes=demo.meshes)) == "mesh" and input_kind(demo.meshes[0]) == "mesh"


def test_bad_inputs_and_settings_are_refused(demo, anny):
    with pytest.raises(InputError, match="unknown setting.*w_silhouette.*known:.*stage1_iterations"):
        fit_input(demo.dxa, model=anny, w_silhouette=2.0)
    with pytest.raises(InputError, match="DXA scan"):
        fit_input(demo.mri, kind="dxa", model=anny)
    with pytest.raises(InputError, match="2-D"):
        fit_input(demo.dxa.soft, model=anny)
    with pytest.raises(InputError, match="nothing|no DXA scan"):
        fit_input(Study(name="empty"), model=anny)
    with pytest.raises(InputError, match="no 3-D volume named"):
        fit_input(Study(images=[demo.mri]), item="T2", model=anny)
    with pytest.raises(InputError, match="unknown fit kind"):
        fit_input(demo.dxa, kind="ct", model=anny)
    assert "table_normal" in known_weights("mri") and "free_form" in known_weights("mesh")


def test_the_fit_job_reports_progress_and_cancels(demo, anny):
    job = fit_job(demo.dxa, kind="dxa", model=anny)
    seen = []

    def cb(fraction, message):
        seen.append(fraction)
        if len(seen) >= 3:
            job.cancel.cancel()

    with pytest.raises(JobCancelled):
        job.run(cb)
    assert seen == sorted(seen) and seen[-1] < 0.5
    assert isinstance(demo.dxa, DxaScan) and isinstance(demo.mri, Image)
