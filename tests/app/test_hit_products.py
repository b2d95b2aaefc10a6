"""A HIT-like tissue prediction in the workbench: its uncertainty overlay over the MRI, the
projected tissue thickness over the DXA, and the Dice / volume comparison with the scan's
segmentation in the statistics panel (pixels and cells read back)."""
from __future__ import annotations

import numpy as np

from intus.engine.hit.prediction import CLASSES, TissuePrediction, volumes_and_fractions
from intus.engine.hit.products import extras
from intus.engine.labels import LabelMap, LabelTable
from intus.engine.predictors import Registry


def _prediction(seg: LabelMap) -> TissuePrediction:
    """The segmentation with a SAT shell added and one LT corner taken away, probabilities
    sure everywhere but in one slab (k = 10) where LT and SAT tie."""
    from scipy import ndimage

    lab = seg.array.copy()
    organ = lab == 2
    shell = ndimage.binary_dilation(organ, iterations=2) & ~organ
    lab[shell] = 3
    kc, jc, ic = np.argwhere(organ).min(0)
    lab[kc:kc + 2, jc:jc + 3, ic:ic + 3] = 0
    probs = np.zeros((len(CLASSES), *lab.shape), np.float32)
    k, j, i = np.indices(lab.shape)
    probs[lab, k, j, i] = 1.0
    tie = (k == 10) & (lab > 0)
    probs[:, tie] = 0.0
    probs[2, tie] = probs[3, tie] = 0.5
    lm = LabelMap(lab, seg.geometry, LabelTable.named("tissues"), name="HIT tissues")
    vols, fr = volumes_and_fractions(lab, float(np.prod(seg.geometry.spacing)))
    return TissuePrediction(lm, probs, CLASSES, vols, fr)


class HitLike:
    """A real predictor returning what the HIT predictor adds: the tissue labels and
    :func:`engine.hit.products.extras` (uncertainty overlay, DXA thickness maps)."""

    name = "hitlike"
    title = "HIT-like tissues (test)"
    inputs = ("mri", "dxa")
    outputs = ("label_map",)

    def __init__(self, seg: LabelMap) -> None:
        self.seg = seg
        self.pred: TissuePrediction | None = None

    def predict(self, inputs, progress, cancel):
        self.pred = _prediction(self.seg)
        return {"tissues": self.pred.labels, **extras(self.pred, inputs["dxa"])}


def test_hit_overlay_thickness_and_comparison_in_the_workbench(window, volume_study_no_mesh, dxa_study, qtbot, ui):
    study = volume_study_no_mesh
    study.dxa = dxa_study.dxa
    seg = study.labels[0]
    hit = HitLike(seg)
    window._registry = Registry(predictors={"hitlike": hit})
    window.set_study(study)
    n_before = len(window.doc.layers)
    window.predictor_actions()["hitlike"].trigger()
    qtbot.waitUntil(lambda: len(window.doc.layers) == n_before + 7, timeout=20000)
    layers = window.doc.layers
    pred_layer = layers.by_name("HIT tissues")
    overlay = layers.by_name("HIT uncertainty")
    thick = [l for l in layers if l.name.endswith("thickness (mm)")]
    assert len(thick) == 5 and all(l.space == "dxa" and l.role == "dxa_overlay" for l in thick)
    assert [l.name for l in thick if l.visible] == ["HIT SAT thickness (mm)"]

    # the statistics panel compares the prediction with the scan's segmentation
    window.layer_panel.select(pred_layer)
    panel = window.stats_panel
    panel.refresh(now=True)
    assert panel.reference is layers.by_name("tissues") and panel.compare_table.isVisibleTo(panel)
    a, b = pred_layer.array, seg.array
    voxel_ml = float(np.prod(seg.geometry.spacing)) / 1000.0
    cells = {panel.compare_table.item(r, 0).text(): [panel.compare_table.item(r, c).text() for c in range(1, 5)]
             for r in range(panel.compare_table.rowCount())}
    for v, name in ((2, "LT"), (3, "SAT")):
        x, y = a == v, b == v
        dice = 2 * np.count_nonzero(x & y) / (x.sum() + y.sum())
        assert float(cells[f"{name} ({v})"][0]) == round(dice, 3)
        assert float(cells[f"{name} ({v})"][1]) == round(x.sum() * voxel_ml, 1)
        assert float(cells[f"{name} ({v})"][2]) == round(y.sum() * voxel_ml, 1)
    assert 0.5 < float(cells["LT (2)"][0]) < 1.0 and float(cells["SAT (3)"][0]) == 0.0
    assert cells["BT (1)"][0] == ""  # in neither map

    # the overlay: red over the tied slab, nothing where the prediction is sure
    ov, rgba = ui.slice_pixels(window, qtbot, overlay, 10)
    unsure, sure = ov == 4, ov == 0
    assert unsure.sum() > 20 and sure.sum() > 20
    r, g, bl = rgba[..., 0], rgba[..., 1], rgba[..., 2]
    assert np.all(r[unsure] - np.maximum(g[unsure], bl[unsure]) > 40)  # the red of the top step
    assert np.all(np.abs(r[sure] - g[sure]) <= 1) and np.all(np.abs(g[sure] - bl[sure]) <= 1)  # gray MRI

    # the SAT thickness heat map over the DXA: where SAT projects, the hot colours
    sat = layers.by_name("HIT SAT thickness (mm)")
    view = window.dxa_view.bone_view
    window.tabs.setCurrentWidget(window.dxa_view)
    qtbot.wait(50)
    view.render_now()
    dsc = view.scene
    t = dsc.plane("coronal").extract(dsc.canonical(sat), view.index)
    px = view._rgba.astype(int)
    sat.visible = False
    view.render_now()
    plain = view._rgba.astype(int)
    hot, none = t > 0.5 * t.max(), t == 0
    assert hot.sum() > 5 and none.sum() > 5
    change = np.abs(px - plain)[..., :3].max(-1)
    assert change[hot].min() > 40  # drawn where SAT projects ...
    assert (px[..., 0] - px[..., 2])[hot].max() > 100  # ... in the heat colours (red / yellow)
    tint = px[..., :3].max(-1) - px[..., :3].min(-1)
    assert tint[none].max() <= 1  # no colour where no SAT projects (the DXA's gray, dimmed)
