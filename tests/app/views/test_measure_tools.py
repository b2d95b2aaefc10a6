"""The measurement tools with real mouse events: the ruler on the DXA (mm from the image's
spacing, the line read back from the screen), the angle of a known triangle on an
anisotropic axial slice, landmarks saved with the study, reopened and exported; moving a
point and undo / redo; Esc ends a tool."""
from __future__ import annotations

import numpy as np
from PySide6.QtCore import QPointF, Qt
from PySide6.QtTest import QTest

from intus.engine import colours
from intus.engine.skeleton.export import read_points
from intus.engine.study import Study


def _pos(view, ijk) -> QPointF:
    """Widget position of voxel index ``ijk`` of the view's reference grid."""
    sc = view.scene
    return view.widget_pos(sc.view.ijk_to_canonical(np.asarray(ijk, float), sc.shape))


def _is_measure_color(rgb) -> bool:
    """Near :data:`engine.colours.MEASUREMENT` (lime; no gray image pixel is)."""
    return int(np.abs(np.asarray(rgb, int) - np.array(colours.MEASUREMENT)).max()) <= 40


def _shown(win, qtbot, view):
    win.activateWindow()  # shortcuts reach an active window
    qtbot.waitUntil(lambda: view.isVisible() and view.plane is not None, timeout=5000)
    qtbot.wait(30)
    view.render_now()


def test_ruler_on_the_dxa_measures_mm_and_draws_its_line(window, qtbot, dxa_study, ui):
    win = window
    win.set_study(dxa_study)
    view = win.dxa_view.bone_view
    _shown(win, qtbot, view)
    sp = dxa_study.dxa.bone.geometry.spacing  # (i, j, k) mm: columns, rows of the DXA image
    a_ijk, b_ijk = (5, 10, 0), (30, 45, 0)
    expected = float(np.hypot((b_ijk[0] - a_ijk[0]) * sp[0], (b_ijk[1] - a_ijk[1]) * sp[1]))
    a, b = _pos(view, a_ijk), _pos(view, b_ijk)
    quarter = a + (b - a) * 0.25
    before = ui.grab(view)
    assert [win.tools.actions[n].shortcut().toString() for n in ("ruler", "angle", "fiducial")] == ["M", "A", "L"]
    view.setFocus()
    QTest.keyClick(view, Qt.Key_M)  # the ruler's shortcut
    assert win.tools.active.name == "ruler" and win.tools.actions["ruler"].isChecked()
    file_menu = win.menuBar().actions()[0].menu()
    assert win.act_export_measurements in file_menu.actions()
    assert not win.act_export_measurements.isEnabled()  # nothing to export yet
    ui.drag(view, a, b, Qt.LeftButton, steps=6)
    ms = list(win.doc.measurements)
    assert len(ms) == 1 and ms[0].kind == "distance" and ms[0].space == "dxa"
    assert abs(ms[0].value - expected) < 0.05, (ms[0].value, expected)
    assert win.windowTitle().endswith("*")
    # the line is on screen: lime pixels a quarter of the way along it, none there before
    after = ui.grab(view)
    y, x = int(round(quarter.y())), int(round(quarter.x()))
    near = after[y - 1:y + 2, x - 1:x + 2].reshape(-1, 3)
    assert any(_is_measure_color(p) for p in near), near
    assert not any(_is_measure_color(p) for p in before[y - 1:y + 2, x - 1:x + 2].reshape(-1, 3))
    # the panel lists it with its value
    panel = win.measurements_panel
    assert panel.table.rowCount() == 1 and panel.table.item(0, 2).text() == f"{expected:.1f} mm"
    assert win.act_export_measurements.isEnabled() and win.act_measure_undo.isEnabled()
    # drag its far end onto the near one's column: one undo step restores the length
    c_ijk = (5, 45, 0)
    ui.drag(view, b, _pos(view, c_ijk), Qt.LeftButton, steps=4)
    assert len(win.doc.measurements) == 1
    assert abs(ms[0].value - (c_ijk[1] - a_ijk[1]) * sp[1]) < 0.05
    view.setFocus()
    QTest.keyClick(view, Qt.Key_Z, Qt.ControlModifier)  # while measuring: measurement undo
    assert abs(ms[0].value - expected) < 0.05
    QTest.keyClick(view, Qt.Key_Z, Qt.ControlModifier)  # the ruler's creation
    assert len(win.doc.measurements) == 0
    QTest.keyClick(view, Qt.Key_Z, Qt.ControlModifier | Qt.ShiftModifier)
    assert len(win.doc.measurements) == 1
    # Esc during a drag puts the point back (no undo step) and ends the tool; a click then
    # moves the cursor again and adds nothing
    ui.mouse(view, "press", b, Qt.LeftButton)
    for t in (0.3, 0.6, 1.0):
        ui.mouse(view, "move", b + (_pos(view, c_ijk) - b) * t, buttons=Qt.LeftButton)
    assert abs(ms[0].value - expected) > 1.0  # following the mouse
    QTest.keyClick(view, Qt.Key_Escape)
    ui.mouse(view, "release", _pos(view, c_ijk), Qt.LeftButton)
    assert abs(ms[0].value - expected) < 0.05
    win.measure.undo()
    assert len(win.doc.measurements) == 0  # the last step was the redone creation, not a move
    win.measure.redo()
    assert win.tools.active is None and not win.tools.actions["ruler"].isChecked()
    ui.click(view, quarter)
    assert len(win.doc.measurements) == 1


def test_angle_of_a_known_triangle_on_an_anisotropic_slice(window, qtbot, volume_study, ui):
    win = window
    win.set_study(volume_study)
    view = win.axial
    _shown(win, qtbot, view)
    sp = volume_study.images[0].geometry.spacing  # 1.5 mm along i, 1.0 mm along j
    sc = view.scene
    k_index = int(round(sc.view.canonical_to_ijk(sc.cursor, sc.shape)[2]))
    vertex, arm1, arm2 = (10, 12, k_index), (14, 12, k_index), (14, 18, k_index)
    # arms in mm: (4 * 1.5, 0) and (4 * 1.5, 6 * 1.0): 45 degrees in mm (56.3 in pixels)
    d1 = np.array([(arm1[0] - vertex[0]) * sp[0], (arm1[1] - vertex[1]) * sp[1]])
    d2 = np.array([(arm2[0] - vertex[0]) * sp[0], (arm2[1] - vertex[1]) * sp[1]])
    expected = float(np.degrees(np.arccos(d1 @ d2 / np.linalg.norm(d1) / np.linalg.norm(d2))))
    win.tools.actions["angle"].trigger()
    ui.click(view, _pos(view, arm1))
    ui.click(view, _pos(view, vertex))
    assert len(win.doc.measurements) == 0  # two of three points
    assert win.measure.preview is not None and win.measure.preview_view is view  # the third follows the mouse
    ui.mouse(view, "move", _pos(view, arm2))
    ui.click(view, _pos(view, arm2))
    ms = list(win.doc.measurements)
    assert len(ms) == 1 and ms[0].kind == "angle" and ms[0].space == "volume"
    assert abs(ms[0].value - expected) < 0.1, (ms[0].value, expected)
    assert abs(expected - 45.0) < 1e-9  # the triangle chosen (not the 56.3 degrees of the pixels)
    # the coronal view's slice does not hold the three points: nothing drawn there
    assert win.measure.overlay(win.coronal).drawn == {}
    assert ms[0].uid in win.measure.overlay(view).drawn
    # drawn over the vertex->arm1 segment, a third of the way along
    a, v = _pos(view, arm1), _pos(view, vertex)
    p = v + (a - v) * (1 / 3)
    px = ui.grab(view)
    y, x = int(round(p.y())), int(round(p.x()))
    assert any(_is_measure_color(c) for c in px[y - 1:y + 2, x - 1:x + 2].reshape(-1, 3))
    # one tool at a time with the segment editor: the brush ends the angle tool, and back
    ed = win.editor
    ed.activate(win.doc.layers.by_name("tissues"))
    ed.set_tool("paint")
    assert win.tools.active is None and not win.tools.actions["angle"].isChecked()
    win.tools.set_tool("ruler")
    assert ed.tool == "navigate" and win.tools.active.name == "ruler"
    win.tools.set_tool(None)


def test_landmarks_are_saved_reopened_and_exported(window, qtbot, dxa_study, volume_study, ui, tmp_path):
    win = window
    win.set_study(dxa_study)
    view = win.dxa_view.bone_view
    _shown(win, qtbot, view)
    win.tools.actions["fiducial"].trigger()
    spots = [(8, 12, 0), (20, 30, 0), (33, 50, 0)]
    for ijk in spots:
        ui.click(view, _pos(view, ijk))
    ms = list(win.doc.measurements)
    assert [m.name for m in ms] == ["F-1", "F-2", "F-3"] and all(m.kind == "point" for m in ms)
    g = dxa_study.dxa.bone.geometry
    for m, ijk in zip(ms, spots):
        assert np.allclose(m.points[0], g.index_to_world(np.array(ijk, float)), atol=0.05)
    panel = win.measurements_panel
    panel.table.item(1, 0).setText("xiphoid")  # renamed in the panel
    assert ms[1].name == "xiphoid"
    panel.go_to(2)  # the cursor goes to the landmark
    assert np.allclose(win.doc.dxa.canonical_to_world(win.doc.dxa.cursor), ms[2].points[0], atol=2.0)
    # Delete removes the selected one (the last placed), undo brings it back
    win.measure.select(ms[2])
    view.setFocus()
    QTest.keyClick(view, Qt.Key_Delete)
    assert [m.name for m in win.doc.measurements] == ["F-1", "xiphoid"]
    win.measure.undo()
    assert [m.name for m in win.doc.measurements] == ["F-1", "xiphoid", "F-3"]
    folder = tmp_path / "study"
    assert win.save_study(folder, wait=True) is not None
    st = Study.load(folder)
    assert [m.name for m in st.measurements] == ["F-1", "xiphoid", "F-3"]
    for a, b in zip(st.measurements, ms):
        assert np.allclose(a.points, b.points, atol=1e-3) and a.space == "dxa"
    # reopened in the window: listed and drawn again
    win.tools.set_tool(None)
    win.open_path(folder, how="close")
    qtbot.waitUntil(lambda: len(win.doc.measurements) == 3, timeout=30000)
    assert win.measurements_panel.table.rowCount() == 3
    assert win.measurements_panel.table.item(1, 0).text() == "xiphoid"
    view = win.dxa_view.bone_view
    _shown(win, qtbot, view)
    assert len(win.measure.overlay(view).drawn) == 3
    # exported as CSV and JSON, read back
    for suffix in (".csv", ".json"):
        out = tmp_path / f"landmarks{suffix}"
        win.measurements_panel.export_dialog(str(out))
        pts = read_points(out)
        assert list(pts) == ["F-1", "xiphoid", "F-3"]
        for m in win.doc.measurements:
            assert np.allclose(pts[m.name], m.points[0], atol=1e-3)
    # added to another study (one without a DXA scan): its DXA comes along with its landmarks
    win.set_study(volume_study)
    win.open_path(folder, how="add")
    qtbot.waitUntil(lambda: not win.runner.active and len(win.doc.measurements) == 3, timeout=30000)
    assert [m.name for m in win.doc.measurements] == ["F-1", "xiphoid", "F-3"]
    assert win.doc.study.dxa is not None
    win.doc.mark_saved(win.doc.revision)
