"""The body-fit dock: weights form, the fit job (cache first, weights passed), metrics and
parameters, flagged fits, the fit's layers (outline, 3-D, DXA agreement map), cancel.

``fit_input`` is replaced by one returning a precomputed real fit object (a DxaFit / PointFit
holding a box as its surface), so the GUI test does not run a minute-long optimisation; the
fits themselves are tested in ``tests/engine/fitting``.
"""
from __future__ import annotations

import time

import numpy as np
import pytest
from PySide6.QtCore import Qt

from intus.app.model.document import available_inputs, build_document
from intus.app.model.fitting.layers import FIT_COLOR, FIT_OPACITY, FLAGGED_COLOR, is_fit_layer
from intus.engine.jobs import Job
from intus.engine.mesh import Mesh


def box(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[x, y, z] for z in (lo[2], hi[2]) for y in (lo[1], hi[1]) for x in (lo[0], hi[0])])
    f = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                  [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
    return v, f


#: on the conftest DXA grid (columns 1.5 mm from L = -30, rows 2 mm down from S = 60): columns
#: 10..25 and rows 30..50; the study's skin mask covers rows 40..55, columns 5..14
DXA_BOX = ((-15.2, -60.0, -40.2), (7.6, 60.0, 0.2))
SHAPE = {"gender": 0.8, "height": 0.45, "weight": 0.6}


def dxa_result(flagged=False, reason=""):
    from intus.engine.body.model import WorldTransform
    from intus.engine.fitting.dxa import DxaFit
    from intus.engine.fitting.store import BodyFitResult

    v, f = box(*DXA_BOX)
    fit = DxaFit("anny", dict(SHAPE), np.zeros((1, 3)), np.zeros(3), WorldTransform(), v, np.zeros((1, 3)), f,
                 flagged, reason, {"boundary_mm": 2.5, "seconds": 4.0}, iou=0.31 if flagged else 0.93)
    return BodyFitResult.of(fit, source={"item": "DXA soft tissue", "mask": "study label map 'masks'"})


def mri_result():
    from intus.engine.body.model import WorldTransform
    from intus.engine.fitting.points import PointFit
    from intus.engine.fitting.store import BodyFitResult

    v, f = box((5.0, 0.0, -10.0), (30.0, 20.0, 15.0))  # inside the conftest volume
    fit = PointFit("anny", dict(SHAPE), np.zeros((1, 3)), np.zeros(3), WorldTransform(), v,
                   np.zeros((1, 3)), f, metrics={"mean_mm": 3.2, "p95_mm": 8.0, "volume_diff_pct": 1.5},
                   tight_vertices=v.copy())
    return BodyFitResult.of(fit, source={"item": "MRI", "mask": "threshold"})


class FakeFit:
    """Stands in for the (slow) optimisation: records the calls, reports progress, can be
    cancelled, returns the next precomputed result."""

    def __init__(self, monkeypatch, results, steps=1):
        from intus.engine.body import cache
        from intus.engine.fitting import run

        self.calls, self.results, self.steps = [], list(results), steps
        monkeypatch.setattr(run, "fit_input", self)
        monkeypatch.setattr(cache, "ensure_cache_job", self.cache_job)

    def cache_job(self, local_changes="none"):
        return Job("cache", lambda progress, cancel: self.calls.append(("cache",)))

    def __call__(self, study, *, kind=None, item=None, progress=None, cancel=None, **weights):
        self.calls.append(("fit", kind, item, weights))
        for i in range(self.steps):
            cancel.raise_if_cancelled()
            progress(i / self.steps, "fitting")
            if self.steps > 1:
                time.sleep(0.01)
        return self.results.pop(0)


@pytest.fixture
def panel(window, qtbot):
    p = window.fit_panel
    p.raise_()
    qtbot.waitUntil(lambda: p.specs is not None, timeout=15000)  # imports the fit modules once
    return p


def colour_at(ui, view, world):
    return ui.pixel(view, view.widget_pos_at_world(world))


def test_the_weights_form_lists_the_fit_options_with_their_defaults(window, panel, dxa_study):
    from intus.engine.fitting.dxa import DxaFitOptions
    from intus.engine.fitting.run import known_weights

    window.set_study(dxa_study)
    assert panel.resolved_kind() == "dxa" and panel.item_combo.currentText() == "DXA scan"
    names = set(panel.fields["dxa"])
    assert names == set(known_weights("dxa")) - {"landmarks"}  # 2-D landmarks come from OSSO
    assert panel.fields["dxa"]["w_out"].text() == repr(DxaFitOptions().w_out)
    assert panel.fields["dxa"]["stage2_iterations"].text() == str(DxaFitOptions().stage2_iterations)
    assert panel.weights() == {}
    panel.set_weight("w_out", "2.5")
    panel.set_weight("point_to_line", False)
    panel.set_weight("sex", "M")
    assert panel.weights() == {"w_out": 2.5, "point_to_line": False, "sex": "M"}
    panel.set_weight("stage1_iterations", "many")
    with pytest.raises(ValueError, match="stage1_iterations must be a whole number"):
        panel.weights()
    panel.reset_weights()
    assert panel.weights() == {}
    panel.kind_combo.setCurrentIndex(panel.kind_combo.findData("mri"))  # this study has no volume
    assert not panel.run_button.isEnabled()
    panel.kind_combo.setCurrentIndex(0)
    assert panel.run_button.isEnabled()


def test_options_and_metrics_are_shown_by_their_human_names_with_units(window, panel, dxa_study,
                                                                     volume_study_no_mesh, qtbot, monkeypatch):
    from intus.app.model.fitting.names import DISPLAY_NAMES, display_name
    from intus.engine.fitting.run import known_weights

    window.set_study(dxa_study)
    form = panel.weights_form
    shown = {form.labelForField(w).text(): name for name, w in panel.fields["dxa"].items()}
    assert shown["Shape learning rate"] == "lr_shape"  # the key behind the label is unchanged
    assert shown["Working pixel size (mm)"] == "work_spacing_mm"
    assert form.labelForField(panel.fields["dxa"]["lr_shape"]).toolTip() == "lr_shape"
    assert set(shown.values()) == set(panel.fields["dxa"])
    for kind in ("dxa", "mri", "mesh"):  # every option of every fit has a name in the one table
        assert set(known_weights(kind)) <= set(DISPLAY_NAMES), kind
    assert len(set(DISPLAY_NAMES.values())) == len(DISPLAY_NAMES)  # no two keys look alike
    assert display_name("new_gap_mm") == "New gap (mm)" and display_name("spread_pct") == "Spread (%)"
    FakeFit(monkeypatch, [mri_result()])
    window.set_study(volume_study_no_mesh)
    handle = panel.run_fit()
    qtbot.waitUntil(lambda: handle.done, timeout=10000)
    t = panel.metrics_table
    titles = {t.item(r, 0).data(Qt.UserRole): t.item(r, 0).text() for r in range(t.rowCount())}
    assert titles["mean_mm"] == "Mean surface distance (mm)"
    assert titles["p95_mm"] == "95th percentile surface distance (mm)"
    assert panel.metric_rows()["mean_mm"] == "3.2"  # keys unchanged for copies and tests


def test_a_dxa_fit_runs_as_a_job_and_shows_metrics_outline_and_agreement(window, panel, dxa_study, qtbot,
                                                                      ui, monkeypatch):
    fake = FakeFit(monkeypatch, [dxa_result(), dxa_result(True, "IoU 0.31 is below 0.85")])
    window.set_study(dxa_study)
    study = window.doc.study
    panel.set_weight("w_out", "2.5")
    panel.set_weight("stage1_iterations", "nine")
    assert panel.run_fit() is None and not study.fits  # a bad number stops the run
    assert "stage1_iterations must be a whole number" in window.notifications[-1][2]
    panel.set_weight("stage1_iterations", "40")
    panel.run_button.click()
    qtbot.waitUntil(lambda: len(study.fits) == 1 and panel.handle is None, timeout=10000)
    assert fake.calls == [("cache",), ("fit", "dxa", None, {"w_out": 2.5})]  # the cache job runs first
    result = study.fits[0]
    assert available_inputs(study)["fitted_body"] is result.fit  # the Predictors menu sees it
    # metrics and parameters
    rows = panel.metric_rows()
    assert rows["kind"] == "dxa" and rows["iou"] == "0.93" and rows["flagged"] == "False"
    params = panel.param_rows()
    assert params["shape: height"] == "0.45" and params["weight: w_out"] == "2.5"
    assert panel.run_button.text() == "Re-run fit" and not panel.flag_label.isVisible()
    # the body: outlined, semi-transparent in 3-D; the agreement map on the DXA grid
    fits = [l for l in window.doc.layers if is_fit_layer(l)]
    body = next(l for l in fits if l.kind == "mesh")
    agree = next(l for l in fits if l.kind == "labels")
    assert body.outline and body.opacity == FIT_OPACITY and tuple(body.color) == FIT_COLOR
    actor = window.view3d.mesh_actors[body.uid]
    assert actor.GetProperty().GetOpacity() == pytest.approx(FIT_OPACITY) and actor.GetVisibility()
    assert agree.space == "dxa" and [x.name for x in agree.table] == ["Model only", "Mask only", "Both"]
    assert all(m is not body.mesh for m in study.meshes)  # views of the fit, not study items
    assert all(lab is not agree.labelmap for lab in study.labels)
    bv = window.dxa_view.bone_view
    agree.opacity = 1.0
    g = dxa_study.dxa.geometry
    expect = {(12, 45): (40, 200, 70), (20, 35): (40, 110, 255), (7, 53): (235, 45, 35)}  # both / model / mask
    for (col, row), rgb in expect.items():
        got = colour_at(ui, bv, g.index_to_world((col, row, 0)))
        assert np.abs(got - rgb).max() <= 8, ((col, row), got)
    agree.visible = False
    assert ui.is_gray(colour_at(ui, bv, g.index_to_world((20, 35, 0))))
    qtbot.waitUntil(lambda: not bv.mesh_outlines.pending, timeout=5000)
    bv.render_now()
    assert len(bv.mesh_outlines.segments(body)) > 0  # the projected body contour
    px = ui.grab(bv)
    edge = bv.widget_pos_at_world(g.index_to_world((9.5, 40, 0)))  # the box's left edge
    win = px[int(edge.y()) - 4:int(edge.y()) + 5, int(edge.x()) - 4:int(edge.x()) + 5].astype(int)
    assert (np.abs(win - FIT_COLOR).max(axis=2) <= 40).any()
    # re-run: a flagged fit joins the first one, side by side under its own name, shown in red;
    # only the newest agreement map stays shown (overlaid they would mix)
    agree.visible = True
    panel.run_button.click()
    qtbot.waitUntil(lambda: len(study.fits) == 2 and panel.handle is None, timeout=10000)
    assert fake.calls[-1] == ("fit", "dxa", None, {"w_out": 2.5})
    fits = [l for l in window.doc.layers if is_fit_layer(l)]
    assert len(fits) == 4 and body in fits and agree in fits
    assert [r.name for r in study.fits] == ["DXA body fit", "DXA body fit 2"]
    assert [l.name for l in fits] == ["DXA body fit", "DXA body fit agreement", "DXA body fit 2",
                                      "DXA body fit 2 agreement"]
    assert body.visible and not agree.visible and fits[3].visible
    assert tuple(fits[2].color) == FLAGGED_COLOR and tuple(body.color) == FIT_COLOR
    assert panel.flag_label.isVisible() and "IoU 0.31 is below 0.85" in panel.flag_label.text()
    t = panel.metrics_table
    r = next(i for i in range(t.rowCount()) if t.item(i, 0).data(Qt.UserRole) == "flagged")
    assert t.item(r, 0).text() == "Flagged"
    assert t.item(r, 1).text() == "True" and t.item(r, 1).foreground().color().red() > 200


def test_an_mri_fit_is_outlined_on_the_slices_and_semi_transparent_in_3d(window, panel, volume_study_no_mesh,
                                                                       qtbot, ui, monkeypatch):
    FakeFit(monkeypatch, [mri_result()])
    window.set_study(volume_study_no_mesh)
    assert panel.resolved_kind() == "mri" and panel.item_combo.currentText() == "MRI"
    handle = panel.run_fit()
    qtbot.waitUntil(lambda: handle.done, timeout=10000)
    body = next(l for l in window.doc.layers if is_fit_layer(l))
    assert body.kind == "mesh" and not [l for l in window.doc.layers if l.kind == "labels" and is_fit_layer(l)]
    window.doc.volume.set_cursor_world((17.0, 10.0, 2.0))  # inside the box
    for v in window.slice_views:
        px = ui.grab(v)
        assert (np.abs(px.astype(int) - FIT_COLOR).max(axis=2) <= 40).mean() > 0.001, v.orientation
    assert window.view3d.mesh_actors[body.uid].GetProperty().GetOpacity() == pytest.approx(0.4)
    assert panel.metric_rows()["mean_mm"] == "3.2"


def test_a_running_fit_can_be_cancelled(window, panel, dxa_study, qtbot, monkeypatch):
    FakeFit(monkeypatch, [dxa_result()], steps=500)
    window.set_study(dxa_study)
    handle = panel.run_fit()
    assert handle is not None and panel.cancel_button.isEnabled() and not panel.run_button.isEnabled()
    qtbot.waitUntil(lambda: window.progress_bar.isVisible() and handle.fraction > 0.1, timeout=10000)
    panel.cancel_button.click()
    qtbot.waitUntil(lambda: handle.done, timeout=10000)
    assert handle.state == "cancelled" and not window.doc.study.fits
    assert panel.status.text() == "cancelled" and panel.run_button.isEnabled()
    assert not [l for l in window.doc.layers if is_fit_layer(l)]


def test_a_study_with_fits_opens_with_every_fit_and_the_latest_agreement_shown(dxa_study):
    old, new = dxa_result(True, "old"), dxa_result()
    new.name = "DXA body fit 2"
    dxa_study.fits.extend([old, new])
    doc = build_document(dxa_study)
    fits = [l for l in doc.layers if is_fit_layer(l)]
    assert [l.kind for l in fits] == ["mesh", "labels", "mesh", "labels"]
    assert [l.fit_result for l in fits] == [old, old, new, new]
    assert [l.visible for l in fits] == [True, False, True, True]
    fits = fits[2:]
    assert available_inputs(dxa_study)["fitted_body"] is dxa_study.fits[-1].fit
    counts = np.bincount(fits[1].array.ravel(), minlength=4)
    assert counts[1] and counts[2] and counts[3]  # model only, mask only and both are all there
    assert isinstance(fits[0].mesh, Mesh) and all(m is not fits[0].mesh for m in dxa_study.meshes)
