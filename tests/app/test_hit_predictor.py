"""Predictors > HIT on a small phantom study (its MRI, truth tissues and known body fit): the
job adds the tissue label map, the uncertainty overlay and the tissue meshes (drawn in 3-D);
the label map's colours read back from the axial view."""
from __future__ import annotations

import numpy as np
import pytest

from intus.app.model.layers import LabelLayer, MeshGroupLayer
from intus.engine.predictors import Registry


@pytest.fixture(scope="module")
def hit_study(tmp_path_factory):
    from intus.engine.fitting.store import BodyFitResult
    from intus.engine.hit.data import phantom_example
    from intus.engine.study import Study

    ex = phantom_example(7, 10, cache=tmp_path_factory.mktemp("hit_gui"), mri_spacing=(6.0, 6.0, 20.0),
                         mri_supersample=(1, 2), table_grid_mm=10.0)
    return Study(name="HIT phantom", images=[ex.mri], labels=[], fits=[BodyFitResult.of(ex.fit)])


def test_predictors_hit_adds_tissue_labels_overlay_and_meshes(window, qtbot, ui, hit_study):
    from intus.plugins.hit import HitPredictor

    window._registry = Registry(predictors={"hit": HitPredictor()})
    window.set_study(hit_study)
    actions = window.predictor_actions()
    assert actions["hit"].isEnabled()
    n = len(window.doc.layers)
    actions["hit"].trigger()
    qtbot.waitUntil(lambda: not window.runner.active and len(window.doc.layers) > n, timeout=600000)
    assert not [x for x in window.notifications if x[0] == "error"], window.notifications
    new = window.doc.layers[n:]
    tissues = next(x for x in new if isinstance(x, LabelLayer) and x.name == "HIT tissues")
    assert any(isinstance(x, LabelLayer) and x.name == "HIT uncertainty" for x in new)
    meshes = next(x for x in new if isinstance(x, MeshGroupLayer))
    names = sorted(c.name for c in meshes.children)
    assert {"HIT LT", "HIT SAT"} <= set(names)
    for c in meshes.children:
        assert window.view3d.mesh_actors[c.uid].GetVisibility()
    pred = window.doc.study.predictions[-1]
    assert pred.predictor == "hit" and pred.result["fractions"]["LT"] > 0.3
    lab = tissues.labelmap.array
    assert tissues.labelmap.shape == hit_study.images[0].shape and set(np.unique(lab)) >= {0, 2, 3}

    # the label map's colours over the MRI: SAT drawn yellowish, outside the body left gray
    tissues.opacity = 1.0
    plane, rgba = ui.slice_pixels(window, qtbot, tissues, int(np.argmax((lab == 3).sum(axis=(1, 2)))))
    sat, out = plane == 3, plane == 0
    assert sat.sum() > 10 and out.sum() > 10
    r, g, b = rgba[..., 0], rgba[..., 1], rgba[..., 2]
    assert np.median(r[sat] - b[sat]) > 60 and np.median(g[sat] - b[sat]) > 60  # (230, 220, 70)
    assert np.all(np.abs(r[out] - g[out]) <= 1) and np.all(np.abs(g[out] - b[out]) <= 1)
