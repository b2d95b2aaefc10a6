"""The agreement map of a fitted body with a DXA skin mask (model only / mask only / both)."""
from __future__ import annotations

import numpy as np

from intus.engine.dxa import DxaScan, coronal_geometry
from intus.engine.fitting.agreement import BOTH, MASK_ONLY, MODEL_ONLY, agreement_labelmap, dxa_skin_mask
from intus.engine.image import Image
from intus.engine.labels import LabelMap, LabelTable
from intus.engine.study import Study


def box_mesh(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[x, y, z] for z in (lo[2], hi[2]) for y in (lo[1], hi[1]) for x in (lo[0], hi[0])])
    f = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                  [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
    return v, f


def box_dxa_fit(v, f):
    """A real DxaFit object holding a box as the fitted surface (no optimisation run)."""
    from intus.engine.body.model import WorldTransform
    from intus.engine.fitting.dxa import DxaFit
    from intus.engine.fitting.store import BodyFitResult

    fit = DxaFit("anny", {"height": 0.5}, np.zeros((1, 3)), np.zeros(3), WorldTransform(), v,
                 np.zeros((1, 3)), f, False, "", {"boundary_mm": 0.0}, iou=0.0)
    return BodyFitResult.of(fit, source={"mask": "study label map 'masks'"})


def scan():
    ny, nx = 50, 40
    g = coronal_geometry((2.0, 1.5), origin=(-30.0, 0.0, 60.0))
    rows, cols = np.indices((ny, nx))
    soft = np.where(((rows - 25) / 20.0) ** 2 + ((cols - 20) / 14.0) ** 2 <= 1, 800.0, 50.0)[None]
    return DxaScan(Image(soft, g, name="soft"), Image(soft.copy(), g, name="bone"), sex="F")


def test_the_three_classes_fall_where_model_and_mask_differ():
    dxa = scan()
    g = dxa.geometry
    mask = np.zeros((50, 40), bool)
    mask[10:30, 5:20] = True
    v, f = box_mesh((-21.0, -50.0, 10.0), (0.0, 50.0, 45.0))  # x (L) -21..0 mm, z (S) 10..45 mm
    res = box_dxa_fit(v, f)
    lab = agreement_labelmap(res, dxa, mask)
    assert lab.shape == (1, 50, 40) and lab.geometry.isclose(g)
    assert [x.name for x in lab.table] == ["Model only", "Mask only", "Both"]
    rows, cols = np.indices((50, 40))
    w = g.index_to_world(np.stack([cols.ravel(), rows.ravel(), np.zeros(cols.size)], 1)).reshape(50, 40, 3)
    model = (w[..., 0] >= -21) & (w[..., 0] <= 0) & (w[..., 2] >= 10) & (w[..., 2] <= 45)
    a = lab.array[0]
    assert np.array_equal(a == BOTH, model & mask)
    assert np.array_equal(a == MODEL_ONLY, model & ~mask)
    assert np.array_equal(a == MASK_ONLY, mask & ~model)
    assert (a == MODEL_ONLY).any() and (a == MASK_ONLY).any() and (a == BOTH).any()
    assert np.array_equal(a, res.fit.agreement(mask, g))  # the DXA fit's own map
    m = lab.provenance["measured"]
    assert m["iou"] == (model & mask).sum() / (model | mask).sum()


def test_the_skin_mask_comes_from_the_study_or_is_computed():
    dxa = scan()
    masks = np.zeros((1, 50, 40), np.uint8)
    masks[0, 5:15, 5:15] = 1
    st = Study(dxa=dxa)
    st.labels.append(LabelMap(masks, dxa.geometry, LabelTable.named("dxa"), name="masks"))
    got, source = dxa_skin_mask(dxa, st)
    assert np.array_equal(got, masks[0] == 1) and "masks" in source
    computed, source = dxa_skin_mask(dxa, st, use_study_masks=False)
    assert source.startswith("dxa-osso")
    assert np.array_equal(computed, dxa.soft.array[0] > 400)  # the ellipse of the soft image
    # a fit that computed its mask gets the computed one back
    v, f = box_mesh((-21.0, -50.0, 10.0), (0.0, 50.0, 45.0))
    res = box_dxa_fit(v, f)
    res.source["mask"] = "dxa-osso (computed)"
    lab = agreement_labelmap(res, dxa, study=st)
    assert np.array_equal(lab.array[0] >= 2, computed) and lab.provenance["source"].startswith("dxa-osso")


def test_the_map_uses_the_mask_the_fit_kept_saved_with_it(tmp_path):
    """A fit keeps its skin mask and IoU (also in its folder): the agreement map reads them,
    whatever label maps the study has now; no mask is looked up or computed again."""
    from intus.engine.fitting.store import BodyFitResult

    dxa = scan()
    used = np.zeros((50, 40), bool)
    used[20:40, 10:30] = True
    v, f = box_mesh((-21.0, -50.0, 10.0), (0.0, 50.0, 45.0))
    res = box_dxa_fit(v, f)
    res.fit.skin_mask, res.fit.iou = used, 0.42
    res.save(tmp_path / "fit")
    back = BodyFitResult.load(tmp_path / "fit")
    assert np.array_equal(back.fit.skin_mask, used) and back.fit.iou == 0.42 and back.kind == "dxa"
    other = np.zeros((1, 50, 40), np.uint8)
    other[0, 5:15, 5:15] = 1  # a Body label map the fit never saw
    st = Study(dxa=dxa)
    st.labels.append(LabelMap(other, dxa.geometry, LabelTable.named("dxa"), name="later masks"))
    lab = agreement_labelmap(back, dxa, study=st)
    assert np.array_equal(lab.array[0] >= 2, used)
    assert lab.provenance["fit_iou"] == 0.42 and lab.provenance["source"] == "study label map 'masks'"


def test_old_fit_folders_read_in_the_one_vocabulary(tmp_path):
    """Fit folders written before the kinds were unified (an MRI fit's fit.json said
    ``points``) load as kind ``mri``; new ones say ``mri``."""
    import json

    from intus.engine.body.model import WorldTransform
    from intus.engine.fitting.points import PointFit
    from intus.engine.fitting.store import BodyFitResult, load_fit

    v, f = box_mesh((0.0, 0.0, 0.0), (10.0, 20.0, 30.0))
    fit = PointFit("anny", {"height": 0.5}, np.zeros((1, 3)), np.zeros(3), WorldTransform(), v, np.zeros((1, 3)), f,
                   metrics={"mean_mm": 1.0, "p95_mm": 2.0}, tight_vertices=v + 1.0)
    BodyFitResult.of(fit).save(tmp_path / "new")
    assert json.loads((tmp_path / "new" / "fit.json").read_text())["kind"] == "mri"
    params = json.loads((tmp_path / "new" / "fit.json").read_text())
    params["kind"] = "points"
    (tmp_path / "new" / "fit.json").write_text(json.dumps(params))
    old = load_fit(tmp_path / "new")
    assert isinstance(old, PointFit) and old.kind == "mri"
    np.testing.assert_allclose(old.compression_mm, 1.0)
    assert BodyFitResult.load(tmp_path / "new").kind == "mri"
