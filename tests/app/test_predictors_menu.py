"""The Predictors menu with a registry injected into the window."""
from __future__ import annotations

import numpy as np

from intus.engine.predictors import Registry
from intus.engine.surface import mask_surface


class OrganSurface:
    """A real predictor: the surface of the brightest voxels of the MRI (marching cubes)."""

    name = "organ"
    title = "Organ surface (test)"
    inputs = ("mri",)
    outputs = ("meshes",)

    def predict(self, inputs, progress, cancel):
        img = inputs["mri"]
        progress(0.3, "thresholding")
        cancel.raise_if_cancelled()
        mask = img.array > np.percentile(img.array[img.array > 0], 80)
        progress(0.7, "surface")
        return {"meshes": [mask_surface(mask, img.geometry, name="predicted", color=(30, 60, 250))]}


class NeedsDxa:
    name = "bones"
    title = "Bones from DXA (test)"
    inputs = ("dxa",)
    outputs = ("bone_meshes",)

    def predict(self, inputs, progress, cancel):
        raise AssertionError("must not run without a DXA scan")


def test_menu_lists_predictors_disables_missing_inputs_and_runs_one_as_a_job(window, volume_study, qtbot, ui):
    reg = Registry()
    reg.predictors["organ"] = OrganSurface()
    reg.predictors["bones"] = NeedsDxa()
    reg.errors["broken"] = "ImportError: no module named broken_plugin"
    window._registry = reg
    window.set_study(volume_study)
    acts = window.predictor_actions()
    assert acts["organ"].text() == "Organ surface (test)" and acts["organ"].isEnabled()
    assert not acts["bones"].isEnabled() and acts["bones"].toolTip() == "needs dxa"
    texts = [a.text() for a in window.predictors_menu.actions()]
    assert "broken (failed to load)" in texts
    n_layers = len(window.doc.layers)
    acts["organ"].trigger()
    qtbot.waitUntil(lambda: len(window.doc.layers) == n_layers + 1, timeout=10000)
    layer = window.doc.layers.by_name("predicted")
    assert layer.kind == "mesh" and layer.uid in window.view3d.mesh_actors
    assert layer.mesh in window.doc.study.predictions[-1].objects()  # saved with the prediction
    assert window.layer_panel.items[layer.uid].text(0) == "predicted"
    window.doc.layers.by_name("body").visible = False  # the body surface hides the organ
    px = ui.grab(window.view3d).astype(int)
    assert ((px[..., 2] - px[..., 0]) > 100).mean() > 0.005  # the predicted (blue) mesh is drawn


def test_without_predictors_the_menu_says_so(window):
    window._registry = Registry()
    window.fill_predictors_menu()
    acts = window.predictors_menu.actions()
    assert len(acts) == 1 and not acts[0].isEnabled() and "no predictors" in acts[0].text()
    window.run_predictor("missing")
    assert "no predictor named 'missing'" in window.notifications[-1][2]
