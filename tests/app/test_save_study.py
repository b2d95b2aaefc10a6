"""File > Save study / Save study as: every layer kind saved with the study and restored
exactly in a new window; the unsaved state (``*``) for any change; the close prompt (save /
discard / cancel) and the question when something else is opened (add / close).

The questions are answered by patching ``QMessageBox.exec`` (the real boxes are built).
The round trip runs on the analytic demo study, with a DXA segmentation (dxa-osso), an
editor stroke, a fitted body and a skel prediction. The fit is a real
:class:`~engine.fitting.points.PointFit` holding the Anny body of a shape (not optimised
here: a fit takes a minute; the fits themselves are tested in tests/engine/fitting).
"""
from __future__ import annotations

import numpy as np
import pytest
from PySide6.QtCore import QSettings
from PySide6.QtWidgets import QMessageBox

from intus.app.model.fitting.layers import is_fit_layer
from intus.engine.study import Study

SHAPE = {"gender": 0.8, "height": 0.45, "weight": 0.6}


def _own_window(qtbot, tmp_path):
    from intus.app.main_window import MainWindow
    from intus.engine.predictors import Registry

    settings = QSettings(str(tmp_path / "settings.ini"), QSettings.IniFormat)
    win = MainWindow(registry=Registry(), settings=settings, recovery_dir=tmp_path / "recovery")
    win.resize(900, 700)
    win.show()
    qtbot.waitExposed(win)
    return win


def _answer(monkeypatch, *answers):
    """``QMessageBox.exec`` returns ``answers`` in turn; returns the texts of the boxes asked."""
    asked, todo = [], list(answers)

    def exec_(box):
        asked.append(box.text())
        return todo.pop(0)

    monkeypatch.setattr(QMessageBox, "exec", exec_)
    return asked


def _wait_idle(win, qtbot, timeout=60000):
    qtbot.waitUntil(lambda: not win.runner.active, timeout=timeout)
    errors = [n for n in win.notifications if n[0] == "error"]
    assert not errors, errors


def _meshes_shown(win) -> int:
    return sum(len(getattr(l, "children", None) or [l]) for l in win.doc.layers if "mesh" in l.kind)


def _layers(win) -> dict[tuple[str, str], object]:
    out = {}
    for layer in win.doc.layers:
        key = (layer.kind, layer.name)
        assert key not in out, f"two {layer.kind} layers named {layer.name!r}"
        out[key] = layer
    return out


def test_a_study_with_every_layer_kind_is_saved_and_reopened_exactly(window, qtbot, tmp_path, monkeypatch, real_questions,
                                                                    anny_point_fit):
    from intus.engine.demo import make_demo_study
    from intus.engine.predictors import Registry
    from intus.plugins.skel.predictor import SkelPredictor

    win = window
    win.set_study(make_demo_study(tmp_path / "demo", seed=0))
    assert not win.study_modified() and not win.windowTitle().endswith("*")
    # a segmentation, then an editor stroke in it
    n = len(win.doc.layers)
    win.run_segmentation("dxa-osso")
    _wait_idle(win, qtbot)
    assert len(win.doc.layers) == n + 1 and win.windowTitle().endswith(" *")
    seg = win.doc.layers[n]
    win.doc.mark_saved(win.doc.revision)
    assert not win.windowTitle().endswith("*")
    s = win.editor.activate(seg)
    before = seg.array.copy()
    win.editor.set_radius(6.0)
    s.editor.paint_at((8.0, 8.0, 0.0))  # (i, j, k): in a corner, outside the body
    assert (seg.array != before).any() and win.windowTitle().endswith(" *")
    # a fit (its layers) and a skel prediction on it
    fit = anny_point_fit(SHAPE)
    win.doc.study.fits.append(fit)
    from intus.app.model.fitting.layers import fit_layers

    for layer in fit_layers(fit, win.doc.study):
        win.add_layer(layer)
    win._registry = Registry(predictors={"skel": SkelPredictor()})
    n = _meshes_shown(win)
    win.run_predictor("skel")
    _wait_idle(win, qtbot, timeout=120000)
    assert _meshes_shown(win) > n + 100 and len(win.doc.study.predictions) == 1
    groups = [l for l in win.doc.layers if getattr(l, "children", None)]
    if groups:  # the bones as one layer with per-part visibility: hide one part
        groups[0].children[3].visible = False
    # a rename and a recolour are changes too; display settings are not
    mesh = next(l for l in win.doc.layers if l.kind == "mesh" and l.name == "Skin")
    mesh.name, mesh.color = "Skin surface", (10, 200, 30)
    # how the layers are shown is kept too
    mri = next(l for l in win.doc.layers if l.kind == "image" and l.role == "volume")
    mri.colormap, mri.window, mri.level, seg.opacity = "hot", 321.0, 55.5, 0.8
    seg.set_label_visible(1, False)
    mesh.visible, mesh.outline = False, True
    # Save study: the demo's own folder; the title loses its "*"
    manifest = win.save_study(wait=True)
    assert manifest == tmp_path / "demo" / "study.json" and not win.study_modified()
    assert not win.windowTitle().endswith("*") and not s.modified
    pred = win.doc.study.predictions[0]
    folder = tmp_path / "demo" / "predictions" / "skel"
    assert (folder / "prediction.json").is_file() and any((folder / "export").glob("*.osim"))
    assert any("skeleton" in u for u in pred.unsaved)  # the rig object: in the .osim, not the JSON
    saved = _layers(win)

    other = _own_window(qtbot, tmp_path / "w2")
    try:
        other.open_path(tmp_path / "demo")
        _wait_idle(other, qtbot, timeout=120000)
        assert not other.study_modified()
        got = _layers(other)
        assert list(got) == list(saved)  # the same layers in the same order
        for key, a in saved.items():
            b = got[key]
            assert type(a) is type(b) and a.space == b.space, key
            if a.kind == "image":
                np.testing.assert_array_equal(a.array, b.array)
                assert a.geometry.isclose(b.geometry)
            elif a.kind == "labels":
                np.testing.assert_array_equal(a.array, b.array)
                assert a.geometry.isclose(b.geometry)
                assert [(x.value, x.name) for x in a.table] == [(x.value, x.name) for x in b.table]
            elif getattr(a, "children", None):
                assert [c.name for c in b.children] == [c.name for c in a.children]
                assert list(b.visibility) == list(a.visibility)
                for ca, cb in zip(a.children, b.children):
                    np.testing.assert_allclose(cb.mesh.vertices, ca.mesh.vertices, atol=1e-4)
                    np.testing.assert_array_equal(cb.mesh.faces, ca.mesh.faces)
            else:
                np.testing.assert_allclose(b.mesh.vertices, a.mesh.vertices, atol=1e-4)
                np.testing.assert_array_equal(b.mesh.faces, a.mesh.faces)
                assert tuple(b.color) == tuple(a.color)
            assert is_fit_layer(a) == is_fit_layer(b)
            assert (getattr(a, "prediction", None) is None) == (getattr(b, "prediction", None) is None)
        np.testing.assert_array_equal(got[("labels", seg.name)].array, seg.array)  # with the stroke
        for key, a in saved.items():
            b = got[key]
            assert (b.visible, b.opacity) == (a.visible, a.opacity), key
        m2 = got[("image", mri.name)]
        assert (m2.colormap, m2.window, m2.level) == ("hot", 321.0, 55.5)
        assert got[("labels", seg.name)].hidden == {1} and got[("labels", seg.name)].opacity == 0.8
        assert not got[("mesh", "Skin surface")].visible and got[("mesh", "Skin surface")].outline
        assert ("mesh", "Skin surface") in got and tuple(got[("mesh", "Skin surface")].color) == (10, 200, 30)
        st = other.doc.study
        [fit2] = st.fits
        assert fit2.shape == fit.shape and fit2.kind == fit.kind and fit2.metrics == fit.metrics
        np.testing.assert_allclose(fit2.fit.vertices, fit.fit.vertices)
        np.testing.assert_allclose(fit2.fit.pose, fit.fit.pose)
        [pred2] = st.predictions
        assert pred2.predictor == "skel" and pred2.settings == pred.settings
        assert pred2.provenance == pred.provenance and pred2.provenance["inputs"]["fitted_body"]
        assert pred2.result["metrics"] == pred.result["metrics"]
        assert pred2.result["pose"] == pytest.approx(pred.result["pose"])
        np.testing.assert_array_equal(pred2.result["q"], pred.result["q"])
        for j, xyz in pred.result["joint_centres"].items():
            np.testing.assert_array_equal(pred2.result["joint_centres"][j], xyz)
        assert "skeleton" not in pred2.result
        # saving the reopened study again keeps the exported .osim (made from the rig object)
        assert other.save_study(wait=True) is not None
        assert any((tmp_path / "demo" / "predictions" / "skel" / "export").glob("*.osim"))
        assert Study.load(tmp_path / "demo").predictions[0].provenance == pred.provenance
    finally:
        other.close()
        other.deleteLater()
    win.doc.mark_saved(win.doc.revision)


def test_every_change_marks_the_study_unsaved(window, volume_study):
    win = window
    win.set_study(volume_study)
    assert not win.study_modified() and not win.windowTitle().endswith("*")
    layer = win.doc.layers[0]
    layer.opacity = 0.3  # display settings are not part of the study
    layer.visible = False
    assert not win.study_modified()
    layer.name = "T1"  # a rename
    assert win.study_modified() and win.windowTitle().endswith(" *")
    win.doc.mark_saved(win.doc.revision)
    assert not win.windowTitle().endswith("*")
    mesh = win.doc.layers.of_kind("mesh")[0]
    win.doc.layers.remove(mesh)  # a removed layer
    assert win.windowTitle().endswith(" *")
    assert mesh.mesh not in win.doc.snapshot().meshes  # ... is not saved
    win.doc.mark_saved(win.doc.revision)
    win.add_layer(mesh)  # a new layer
    assert win.windowTitle().endswith(" *")
    win.doc.mark_saved(win.doc.revision)


def test_close_asks_to_save_discard_or_cancel(qtbot, tmp_path, monkeypatch, real_questions, volume_study):
    win = _own_window(qtbot, tmp_path / "w")
    win.set_study(volume_study)
    assert win.close()  # nothing changed: no question
    win = _own_window(qtbot, tmp_path / "w2")
    win.set_study(volume_study)
    win.doc.layers[0].name = "renamed"
    asked = _answer(monkeypatch, QMessageBox.Cancel, QMessageBox.Save)
    assert not win.close() and win.isVisible()  # Cancel: the window stays
    assert "unsaved changes" in asked[0]
    win.ask_study_folder = lambda: str(tmp_path / "saved")  # a study never saved: Save asks where
    assert win.close()
    assert len(asked) == 2 and [im.name for im in Study.load(tmp_path / "saved").images] == ["renamed"]
    win.deleteLater()
    win = _own_window(qtbot, tmp_path / "w3")
    win.set_study(volume_study)
    win.doc.layers[0].name = "dropped"
    _answer(monkeypatch, QMessageBox.Discard)
    assert win.close()  # Discard: closes, nothing written
    win.deleteLater()


def test_opening_another_file_asks_to_add_it_or_close_the_study(window, qtbot, tmp_path, monkeypatch, real_questions,
                                                                 volume_study, dxa_study):
    from intus.engine.io.mesh import write_mesh

    win = window
    ply = tmp_path / "extra.ply"
    write_mesh(volume_study.meshes[0], ply)
    win.set_study(dxa_study)
    n = len(win.doc.layers)
    asked = _answer(monkeypatch, QMessageBox.Cancel)
    assert win.open_path(ply) is None and len(win.doc.layers) == n  # Cancel: nothing happens
    assert "Add extra.ply to the open study" in asked[0]
    _answer(monkeypatch, QMessageBox.Yes)  # Add to this study
    doc = win.doc
    win.open_path(ply)
    _wait_idle(win, qtbot)
    assert win.doc is doc and len(doc.layers) == n + 1 and doc.layers[n].kind == "mesh"
    assert doc.layers[n].mesh in doc.study.meshes and win.windowTitle().endswith(" *")
    # Close this study: its unsaved change is asked about first (Cancel: it stays open)
    asked = _answer(monkeypatch, QMessageBox.No, QMessageBox.Cancel)
    assert win.open_path(ply) is None and win.doc is doc and len(asked) == 2
    asked = _answer(monkeypatch, QMessageBox.No, QMessageBox.Discard)
    win.open_path(ply)
    _wait_idle(win, qtbot)
    assert win.doc is not doc and [l.kind for l in win.doc.layers] == ["mesh"]
    assert not win.study_modified()
