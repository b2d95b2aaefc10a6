"""The main window on a synthetic study: what each view draws, slicing, window/level,
layer visibility, the linked crosshair, the status bar, opening files and errors."""
from __future__ import annotations

import logging
import sys
import types
from pathlib import Path

import numpy as np
import pytest
from PySide6.QtCore import QMimeData, QPoint, QPointF, Qt, QUrl
from PySide6.QtGui import QDropEvent

from intus.app.main_window import format_lps
from intus.engine.geometry import Geometry
from intus.engine.image import Image
from intus.engine.labels import Label, LabelMap, LabelTable
from intus.engine.study import Study

LT_COLOR = LabelTable.named("tissues").by_value(2).color


def organ_centre_zyx(window):
    """Canonical index of the organ label's centre voxel (from the data, not the view)."""
    sc = window.doc.volume
    k, j, i = np.nonzero(window.doc.study.labels[0].array == 2)
    ijk = np.array([np.median(i), np.median(j), np.median(k)])
    return sc.view.ijk_to_canonical(ijk, sc.shape)


def in_organ_off_lines(window):
    """A voxel inside the organ but off the crosshair lines through the organ's centre."""
    return organ_centre_zyx(window) + 2.0


def test_every_view_draws_image_labels_and_mesh(window, volume_study, ui):
    window.set_study(volume_study)
    window.doc.volume.set_cursor(organ_centre_zyx(window))
    centre = organ_centre_zyx(window)
    for view in window.slice_views:
        px = ui.grab(view)
        assert (px.max(axis=2) > 40).mean() > 0.05, view.orientation  # the body is drawn
        c = ui.pixel(view, view.widget_pos(in_organ_off_lines(window)))
        # label colour blended at 50 % over the gray image: red dominates like LT's colour
        assert c[0] - c[2] > 0.25 * (LT_COLOR[0] - LT_COLOR[2]), (view.orientation, c)
        body = view.widget_pos(centre + _off_organ(view.orientation))
        assert ui.is_gray(ui.pixel(view, body)), view.orientation
    px3 = ui.grab(window.view3d).astype(int)
    mesh_color = volume_study.meshes[0].color  # orange: red > green > blue
    orange = (px3[..., 0] - px3[..., 2] > 80) & (px3[..., 0] > 100)
    assert orange.mean() > 0.03 and mesh_color[0] > mesh_color[2]


def _off_organ(orientation):
    """A step inside the body but outside the organ, in the plane of ``orientation``."""
    return {"axial": np.array([0, 6.0, 6.0]), "coronal": np.array([5.0, 0, 6.0]),
            "sagittal": np.array([5.0, 6.0, 0])}[orientation]


def test_radiological_orientation_of_a_marker_at_left_anterior_superior(window, ui):
    """A marker at the patient's left-anterior-superior: axial shows it right/top,
    coronal right/top, sagittal left/top (world positions computed from the geometry)."""
    g = Geometry(origin=(10.0, -5.0, 3.0), spacing=(1.2, 0.8, 2.5), direction=np.diag([-1.0, -1.0, 1.0]))
    shape = (24, 30, 28)
    vol = np.full(shape, 200, dtype=np.int16)
    # voxel indices whose world position is left (+x), anterior (-y), superior (+z) of centre
    centre_w = g.index_to_world((np.array(shape[::-1]) - 1) / 2)
    marker = np.zeros(shape, dtype=np.uint8)
    kji = np.indices(shape).reshape(3, -1).T
    w = g.index_to_world(kji[:, ::-1])
    d = w - centre_w
    near = (d[:, 0] > 6) & (d[:, 0] < 12) & (d[:, 1] < -5) & (d[:, 1] > -10) & (d[:, 2] > 15) & (d[:, 2] < 25)
    marker.reshape(-1)[near] = 1
    st = Study(name="marker", images=[Image(vol, g, name="flat")],
               labels=[LabelMap(marker, g, LabelTable([Label(1, "marker", (0, 255, 0))]), name="marker")])
    window.set_study(st)
    window.doc.layers.by_name("marker").opacity = 1.0
    window.doc.volume.set_cursor_world(w[near].mean(axis=0))
    for view, (right, top) in zip(window.slice_views, [(True, True), (True, True), (False, True)]):
        px = ui.grab(view).astype(int)
        green = (px[..., 1] > 200) & (px[..., 0] < 60) & (px[..., 2] < 60)
        assert green.sum() > 3, view.orientation
        rows, cols = np.nonzero(green)
        # the slice is drawn centred in the view (camera reset): compare with the view centre
        assert (cols.mean() > px.shape[1] / 2) == right, view.orientation
        assert (rows.mean() < px.shape[0] / 2) == top, view.orientation


def test_wheel_and_keys_scroll_slices_and_change_pixels(window, volume_study, ui, qtbot):
    window.set_study(volume_study)
    ax = window.axial
    i0 = ax.index
    before = ui.grab(ax)
    centre = QPointF(ax.width() / 2, ax.height() / 2)
    ui.wheel(ax, centre, 120)
    assert ax.index == i0 + 1
    ui.wheel(ax, centre, -240)
    assert ax.index == i0 - 1
    qtbot.keyClick(ax, Qt.Key_Up)
    qtbot.keyClick(ax, Qt.Key_Up)
    assert ax.index == i0 + 1
    qtbot.keyClick(ax, Qt.Key_PageUp)
    assert ax.index == min(i0 + 11, ax.n_slices - 1)
    qtbot.keyClick(ax, Qt.Key_PageDown)
    qtbot.keyClick(ax, Qt.Key_PageDown)
    assert ax.index == max(min(i0 + 11, ax.n_slices - 1) - 20, 0)
    after = ui.grab(ax)
    assert np.abs(after.astype(int) - before).sum() > 0  # another slice of the ellipsoid
    # the other views follow the cursor: their crosshair moved but their slice did not
    assert window.coronal.index == window.doc.volume.slice_index(1)
    # Ctrl+wheel zooms instead of slicing
    scale = ax.renderer.GetActiveCamera().GetParallelScale()
    idx = ax.index
    ui.wheel(ax, centre, 120, Qt.ControlModifier)
    assert ax.index == idx and ax.renderer.GetActiveCamera().GetParallelScale() < scale


def test_window_level_drag_changes_intensities_in_the_expected_direction(window, volume_study, ui):
    window.set_study(volume_study)
    ax = window.axial
    layer = ax.active_image()
    window.doc.layers.by_name("tissues").visible = False
    cursor = window.doc.volume.cursor.copy()
    px0 = ui.grab(ax).astype(int)[..., 0]
    body = px0 > 0
    c = QPointF(ax.width() / 2, ax.height() / 2)
    ui.drag(ax, c, c + QPointF(0, -60), Qt.LeftButton)  # up: brighter (lower level)
    px1 = ui.grab(ax).astype(int)[..., 0]
    assert layer.level < layer.auto_window[1]
    assert px1[body].mean() > px0[body].mean() + 5
    np.testing.assert_array_equal(window.doc.volume.cursor, cursor)  # a drag is not a click
    assert window.preset_combo.currentText() == "Custom"  # a drag leaves every preset
    w1 = layer.window
    ui.drag(ax, c, c + QPointF(80, 0), Qt.LeftButton)  # right: wider window, less contrast
    px2 = ui.grab(ax).astype(int)[..., 0]
    assert layer.window > w1
    assert np.ptp(px2[body & (px2 < 255) & (px2 > 0)]) < np.ptp(px1[body & (px1 < 255) & (px1 > 0)])
    assert window.wl_label.text().split() == ["W", f"{layer.window:.4g}", "L", f"{layer.level:.4g}"]
    # presets and reset
    window.apply_preset("Full range")
    lo, hi = layer.value_range
    assert layer.limits == pytest.approx((lo, hi))
    assert window.preset_combo.currentText() == "Full range"
    assert window.wl_label.text().split() == ["W", f"{hi - lo:.4g}", "L", f"{(hi + lo) / 2:.4g}"]
    window.act_reset.trigger()
    assert layer.limits == pytest.approx(layer.auto_window[1] + np.array([-0.5, 0.5]) * layer.auto_window[0])
    assert window.preset_combo.currentText().startswith("Auto")
    names = [window.preset_combo.itemText(i) for i in range(window.preset_combo.count())]
    assert names == ["Auto (1–99 %)", "Full range", "T1 body", "Fat"]  # MR: no Hounsfield presets
    body_vals = layer.array[layer.array > 0]
    window.apply_preset("Fat")  # the bright half of the intensities
    assert layer.limits[0] == pytest.approx(np.percentile(layer.array, 50.0))
    assert layer.limits[1] == pytest.approx(np.percentile(layer.array, 99.9))
    assert layer.limits[1] <= body_vals.max() and window.preset_combo.currentText() == "Fat"


def test_ct_images_get_the_hounsfield_presets(window, volume_study):
    mr = volume_study.images[0]
    volume_study.images[0] = Image(mr.array.astype(np.int16) - 1000, mr.geometry, name="CT", modality="CT")
    window.set_study(volume_study)
    names = [window.preset_combo.itemText(i) for i in range(window.preset_combo.count())]
    assert names == ["Auto (1–99 %)", "Full range", "Soft tissue 400/40", "Lung 1500/-600",
                     "Bone 2000/300", "Brain 80/40"]
    layer = window.axial.active_image()
    window.preset_combo.activated.emit(names.index("Lung 1500/-600"))  # the user picks lung
    assert (layer.window, layer.level) == (1500.0, -600.0)
    assert window.preset_combo.currentText() == "Lung 1500/-600"
    assert window.wl_label.text().split() == ["W", "1500", "L", "-600"]
    layer.set_window_level(1500.0, -500.0)  # as the view's drag does
    assert window.preset_combo.currentText() == "Custom"


def test_right_drag_zooms_middle_drag_pans_and_reset(window, volume_study, ui):
    window.set_study(volume_study)
    ax = window.axial
    cam = ax.renderer.GetActiveCamera()
    s0, f0 = cam.GetParallelScale(), cam.GetFocalPoint()
    c = QPointF(ax.width() / 2, ax.height() / 2)
    ui.drag(ax, c, c + QPointF(0, -50), Qt.RightButton)
    assert cam.GetParallelScale() < s0
    ui.drag(ax, c, c + QPointF(40, 0), Qt.MiddleButton)
    assert cam.GetFocalPoint()[0] < f0[0]  # the image follows the mouse to the right
    window.act_reset.trigger()
    assert cam.GetParallelScale() == pytest.approx(s0) and cam.GetFocalPoint() == pytest.approx(f0)


def test_hiding_a_layer_removes_its_colour(window, volume_study, ui):
    window.set_study(volume_study)
    ax = window.axial
    window.doc.volume.set_cursor(organ_centre_zyx(window))
    pos = ax.widget_pos(in_organ_off_lines(window))
    assert not ui.is_gray(ui.pixel(ax, pos))
    item = window.layer_panel.items[window.doc.layers.by_name("tissues").uid]
    item.setCheckState(0, Qt.Unchecked)  # the user unticks the layer
    assert window.doc.layers.by_name("tissues").visible is False
    assert ui.is_gray(ui.pixel(ax, pos))
    item.setCheckState(0, Qt.Checked)
    lab_item = window.layer_panel.label_item(window.doc.layers.by_name("tissues"), 2)
    lab_item.setCheckState(0, Qt.Unchecked)  # one label hidden
    assert ui.is_gray(ui.pixel(ax, pos))


def test_click_sets_the_crosshair_and_the_other_views_jump_to_its_slices(window, volume_study, ui):
    window.set_study(volume_study)
    sc = window.doc.volume
    ax, co, sa = window.slice_views
    z = ax.index
    target = np.array([z, 7.0, 22.0])
    ui.click(ax, ax.widget_pos(target))
    assert ax.index == z
    assert co.index == 7 and sa.index == 22
    np.testing.assert_allclose(sc.cursor, target)
    # a click in the sagittal view moves the axial and coronal slices
    ui.click(sa, sa.widget_pos(np.array([3.0, 12.0, sa.index])))
    assert ax.index == 3 and co.index == 12 and sa.index == 22


def test_status_bar_shows_value_and_lps_position_under_the_mouse(window, volume_study, ui):
    window.set_study(volume_study)
    img = volume_study.images[0]
    ax = window.axial
    k = int(img.geometry.world_to_index(window.doc.volume.cursor_world())[2].round())
    ijk = (20, 11, k)
    world = img.geometry.index_to_world(ijk)
    ui.mouse(ax, "move", ax.widget_pos_at_world(world))
    text = window.hover_label.text()
    assert format_lps(world) in text
    assert f"MRI: {int(img.array[k, 11, 20])}" in text
    assert text.startswith("L ") and "  P " in text and "  S " in text


def test_open_nifti_as_a_job_and_recent_files(window, tmp_path, qtbot, volume_study):
    from intus.engine.io.nifti import write_image

    path = tmp_path / "scan.nii.gz"
    write_image(volume_study.images[0], path)
    handle = window.open_path(path)
    qtbot.waitUntil(lambda: handle.done, timeout=10000)
    assert handle.state == "finished", handle.error
    assert window.doc.study.images and not window.doc.volume.empty
    assert window.doc.volume.shape == volume_study.images[0].shape
    assert window.recent_paths()[0] == str(path.resolve())
    window._fill_recent_menu()
    assert str(path.resolve()) in [a.text() for a in window.recent_menu.actions()]


def test_bad_files_show_an_error_and_the_window_keeps_working(window, tmp_path, qtbot, volume_study, ui):
    missing = tmp_path / "nothing_here.nii"
    h = window.open_path(missing)
    qtbot.waitUntil(lambda: h.done, timeout=10000)
    assert h.state == "failed"
    level, title, message = window.notifications[-1]
    assert level == "error" and "nothing_here.nii" in message
    bad = tmp_path / "broken.nii.gz"
    bad.write_bytes(b"this is not a NIfTI file at all" * 10)
    h = window.open_path(bad)
    qtbot.waitUntil(lambda: h.done, timeout=10000)
    assert h.state == "failed" and len(window.notifications) == 2
    assert window.recent_paths() == []  # only files that opened are remembered
    qtbot.waitUntil(lambda: any(lvl >= logging.ERROR and "broken.nii.gz" in t
                                for lvl, t in window.log_panel.lines), timeout=3000)
    window.set_study(volume_study)
    assert (ui.grab(window.axial).max(axis=2) > 40).mean() > 0.05


def test_drop_opens_the_dropped_path_and_layout_keys(window, tmp_path, monkeypatch):
    opened = []
    monkeypatch.setattr(window, "open_path", lambda p, *a: opened.append(Path(p)))
    mime = QMimeData()
    mime.setUrls([QUrl.fromLocalFile(str(tmp_path))])
    ev = QDropEvent(QPointF(10, 10), Qt.CopyAction, mime, Qt.LeftButton, Qt.NoModifier)
    window.dropEvent(ev)
    assert opened == [tmp_path]
    assert [a.shortcut().toString() for a in window.act_layouts] == ["1", "2", "3", "4"]
    window.act_layouts[1].trigger()
    assert [w.isVisible() for w in window.quad] == [False, True, False, False]
    window.act_layouts[1].trigger()
    assert all(w.isVisible() for w in window.quad)
    assert window.act_open.shortcut().matches(Qt.CTRL | Qt.Key_O)
    assert window.act_open_folder.shortcut().toString() == "Ctrl+Shift+O"
    assert window.act_quit.shortcut().toString() == "Ctrl+Q"
    assert window.act_reset.shortcut().toString() == "R"


class Scanned:
    """A scanned series as the window sees it (``summary()``)."""

    def __init__(self, summary):
        self._summary = summary

    def summary(self):
        return self._summary


def test_several_dicom_series_ask_which_one(window, tmp_path, monkeypatch):
    started = []
    monkeypatch.setattr(window, "_start_load", lambda p, uid, scanned=None, **_kw: started.append((p, uid)))
    monkeypatch.setattr(window, "choose_series", lambda folder, s: s[1]["uid"])
    summaries = [Scanned({"uid": "1.2.3", "number": 1, "files": 3}), Scanned({"uid": "1.2.4", "number": 2, "files": 9})]
    window._on_series(tmp_path, summaries)
    window._on_series(tmp_path, summaries[:1])
    assert started == [(tmp_path, "1.2.4"), (tmp_path, "1.2.3")]
    window._on_series(tmp_path, [])
    assert "no DICOM series" in window.notifications[-1][2]
    # a DXA pair (soft tissue + bone series) is one choice: opened without asking
    started.clear()
    dxa = [Scanned({"uid": "9.1", "description": "DXA soft tissue", "is_dxa": True, "files": 1}),
           Scanned({"uid": "9.2", "description": "DXA bone", "is_dxa": True, "files": 1})]
    window._on_series(tmp_path, dxa)
    assert started == [(tmp_path, "9.1")]
    asked = []
    monkeypatch.setattr(window, "choose_series", lambda folder, s: asked.append(s) or None)
    window._on_series(tmp_path, summaries + dxa)
    assert asked[0][-1]["description"] == "DXA scan (DXA soft tissue + DXA bone)"
    assert len(asked[0]) == 3 and started == [(tmp_path, "9.1")]  # cancelled: nothing opened


def test_a_dicom_folder_opened_from_the_gui_is_scanned_once(window, tmp_path, qtbot, monkeypatch):
    """The scan that lists the series for the choice is passed on to the load."""
    from intus.engine.geometry import Geometry
    from intus.engine.image import Image
    from intus.engine.io import dicom
    from intus.engine.io.dicom_write import write_series

    g = Geometry(spacing=(1.0, 1.0, 2.0))
    write_series(Image(np.zeros((3, 8, 8), np.int16), g), tmp_path, description="T1 AX", series_number=1)
    write_series(Image(np.ones((5, 8, 8), np.int16) * 7, g), tmp_path, description="T2 AX", series_number=2)
    scans = []
    real_scan = dicom.scan
    monkeypatch.setattr(dicom, "scan", lambda *a, **k: scans.append(a[0]) or real_scan(*a, **k))
    monkeypatch.setattr(window, "choose_series", lambda folder, s: next(x["uid"] for x in s if x["description"] == "T1 AX"))
    window.open_path(tmp_path)
    qtbot.waitUntil(lambda: bool(window.doc.study.images) and not window.runner.busy, timeout=20000)
    assert scans == [tmp_path]
    assert window.doc.study.images[0].shape == (3, 8, 8)


def test_generate_demo_runs_as_a_job_and_opens_the_study(window, tmp_path, qtbot, monkeypatch, volume_study):
    calls = []

    def make_demo_study(folder, seed=0, progress=None, cancel=None):
        """Stands in for engine.demo (owned elsewhere): writes a real study folder."""
        calls.append((Path(folder), seed))
        progress(0.5, "writing")
        cancel.raise_if_cancelled()
        volume_study.save(folder)
        return Study.load(folder)

    monkeypatch.setitem(sys.modules, "intus.engine.demo", types.SimpleNamespace(make_demo_study=make_demo_study))
    h = window.generate_demo(tmp_path / "demo")
    qtbot.waitUntil(lambda: h.done, timeout=10000)
    assert h.state == "finished", h.error
    assert calls == [(tmp_path / "demo", 0)]
    assert window.doc.study.root == tmp_path / "demo" and len(window.doc.layers) == 3
    assert window.recent_paths()[0] == str((tmp_path / "demo").resolve())
