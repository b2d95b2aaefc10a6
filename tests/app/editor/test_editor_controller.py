"""The segment editor driven through the GUI: real mouse strokes and keys on the slice views
of a main window; expected voxels computed independently in world coordinates (LPS mm)."""
from __future__ import annotations

import numpy as np
import pytest
from PySide6.QtCore import QPoint, QPointF, Qt
from scipy import ndimage

MARKER = (0, 220, 0)  # a pure colour that no gray pixel has


@pytest.fixture
def ed(window, volume_study, qtbot):
    """The module's window with the synthetic study open and editor settings reset."""
    window.set_study(volume_study)
    ctl = window.editor
    ctl.set_tool("navigate")
    ctl.set_threshold(on=False, preview=True)
    ctl.set_radius(4.0)
    ctl.set_sphere(False)
    ctl.set_fill_3d(False)
    ctl.set_overwrite(True)
    window.activateWindow()
    qtbot.wait(5)
    yield window
    for s in list(ctl.sessions.values()):  # nothing unsaved left: no prompt when the window resets
        if s.autosaver is not None:
            s.autosaver.discard()
        s.editor.mark_saved()
    ctl.drop_sessions()


def new_map(win):
    """A new tissue label map being edited, with a green marker label active, opaque."""
    layer = win.editor.new_labelmap("tissues")
    win.editor.add_label("marker", MARKER)
    layer.opacity = 1.0
    return layer


def voxel_world(lm):
    """World position (LPS mm) of every voxel centre, shape (nk, nj, ni, 3)."""
    kk, jj, ii = np.indices(lm.shape)
    ijk = np.stack([ii, jj, kk], -1).reshape(-1, 3)
    return lm.geometry.index_to_world(ijk).reshape(lm.shape + (3,))


def in_slice(win, view, lm):
    """Mask of the label-map voxels on ``view``'s current slice."""
    sc = view.scene
    axis = sc.view.axes[view.axis]
    zyx = np.array(sc.cursor, dtype=float)
    zyx[view.axis] = view.index
    idx = int(round(sc.view.canonical_to_ijk(zyx, sc.shape)[::-1][axis]))
    return np.indices(lm.shape)[axis] == idx


def world_at(view, pos: QPoint):
    """World point under a widget position (the view's own mapping)."""
    return view.scene.canonical_to_world(view.canonical_at(QPointF(pos)))


def point_segment_distance(w, a, b):
    d = b - a
    dd = float(d @ d)
    t = np.zeros(w.shape[:-1]) if dd == 0 else np.clip(((w - a) @ d) / dd, 0.0, 1.0)
    return np.linalg.norm(w - (a + t[..., None] * d), axis=-1)


def compare_masks(changed, expect, dist, r):
    """Equal except voxels within 1e-6 mm of the brush edge (either side is right there)."""
    edge = np.abs(dist - r) < 1e-6
    np.testing.assert_array_equal(changed & ~edge, expect & ~edge)
    assert expect.sum() > 5


def inside_pos(view, offset=(0.3, 0.2), voxels=(0.0, 0.0, 0.0)):
    """An integer widget position near the centre of the body on ``view``'s slice, moved by
    ``voxels`` (canonical z, y, x) and then ``offset`` screen pixels."""
    sc = view.scene
    zyx = (np.array(sc.shape_c, dtype=float) - 1) / 2 + np.asarray(voxels, dtype=float)
    zyx[view.axis] = view.index
    p = view.widget_pos(zyx) + QPointF(*offset)
    return QPoint(int(round(p.x())), int(round(p.y())))


def test_brush_click_paints_the_disk_the_engine_should_and_undo_redo_are_exact(ed, qtbot, ui):
    win = ed
    view = win.axial
    layer = new_map(win)
    lm = layer.labelmap
    qtbot.keyClick(view, Qt.Key_B)
    assert win.editor.tool == "paint" and win.editor.tool_actions["paint"].isChecked()
    before = lm.array.copy()
    pos = inside_pos(view)
    px_before = ui.grab(view)[pos.y(), pos.x()].astype(int)
    qtbot.mousePress(view, Qt.LeftButton, pos=pos)
    qtbot.mouseRelease(view, Qt.LeftButton, pos=pos)
    changed = lm.array != before
    r = win.editor.radius_mm
    dist = np.linalg.norm(voxel_world(lm) - world_at(view, pos), axis=-1)
    expect = in_slice(win, view, lm) & (dist <= r)
    compare_masks(changed, expect, dist, r)
    assert np.all(lm.array[changed] == win.editor.active_value)
    px = ui.grab(view)[pos.y(), pos.x()].astype(int)
    assert np.abs(px - MARKER).max() <= 2, px  # the painted label's colour is on screen
    assert win.editor.act_undo.text() == "&Undo paint"
    assert win.windowTitle().endswith(" *") and layer.modified
    assert win.layer_panel.items[layer.uid].text(0).endswith(" *")
    painted = lm.array.copy()
    qtbot.keyClick(view, Qt.Key_Z, Qt.ControlModifier)
    np.testing.assert_array_equal(lm.array, before)  # bit for bit
    px = ui.grab(view)[pos.y(), pos.x()].astype(int)
    assert np.abs(px - px_before).max() <= 1  # the colour is gone again
    assert win.editor.act_redo.text() == "&Redo paint"
    qtbot.keyClick(view, Qt.Key_Z, Qt.ControlModifier | Qt.ShiftModifier)
    np.testing.assert_array_equal(lm.array, painted)
    win.editor.undo()
    qtbot.keyClick(view, Qt.Key_Y, Qt.ControlModifier)  # Ctrl+Y redoes as well
    np.testing.assert_array_equal(lm.array, painted)


def test_drag_paints_a_swept_disk_in_the_coronal_view_and_shift_drag_keeps_window_level(ed, qtbot):
    win = ed
    view = win.coronal
    lm = new_map(win).labelmap
    win.editor.set_tool("paint")
    win.editor.set_radius(3.0)
    start = inside_pos(view, (-9.0, -4.0))
    stops = [start + QPoint(4 * n, 2 * n) for n in range(1, 6)]
    before = lm.array.copy()
    qtbot.mousePress(view, Qt.LeftButton, pos=start)
    for p in stops:
        qtbot.mouseMove(view, p)
    qtbot.mouseRelease(view, Qt.LeftButton, pos=stops[-1])
    assert len(win.editor.active.editor.undo_stack) == 1  # one stroke, one undo step
    w = voxel_world(lm)
    pts = [world_at(view, p) for p in [start] + stops]
    dist = np.min([point_segment_distance(w, a, b) for a, b in zip(pts[:-1], pts[1:])], axis=0)
    compare_masks(lm.array != before, in_slice(win, view, lm) & (dist <= 3.0), dist, 3.0)
    # Shift + left drag is the viewer's window/level again, and paints nothing
    img = win.doc.layers.by_name("MRI")
    wl = (img.window, img.level)
    painted = lm.array.copy()
    qtbot.mousePress(view, Qt.LeftButton, Qt.ShiftModifier, pos=start)
    for p in stops:
        qtbot.mouseMove(view, p)
    qtbot.mouseRelease(view, Qt.LeftButton, Qt.ShiftModifier, pos=stops[-1])
    np.testing.assert_array_equal(lm.array, painted)
    assert (img.window, img.level) != wl


def test_sphere_brush_eraser_size_keys_and_cursor_circle(ed, qtbot, ui):
    win = ed
    view = win.sagittal
    lm = new_map(win).labelmap
    ctl = win.editor
    qtbot.keyClick(view, Qt.Key_B)
    ctl.set_sphere(True)
    qtbot.keyClick(view, Qt.Key_BracketRight)
    assert ctl.radius_mm == pytest.approx(5.0)
    qtbot.keyClick(view, Qt.Key_BracketLeft)
    qtbot.keyClick(view, Qt.Key_BracketLeft)
    assert ctl.radius_mm == pytest.approx(3.2)
    ctl.set_radius(4.5)
    pos = inside_pos(view)
    qtbot.mouseMove(view, pos)
    cur = ctl.cursor_of(view)
    assert cur.visible and cur.radius_mm == pytest.approx(4.5)
    assert cur.center == pytest.approx(view.plane_point(QPointF(pos)))
    # the circle is drawn: its yellow pixels lie on a ring of the brush radius around the pointer
    px = ui.grab(view).astype(int)
    ring = (px[..., 0] > 200) & (px[..., 1] > 190) & (px[..., 2] < 140)
    rows, cols = np.nonzero(ring)
    edge = view.widget_pos(view.canonical_at(QPointF(pos)) + np.array([0.0, 0.0, 0.0]))
    scale = abs((view.widget_pos(view.canonical_at(QPointF(pos)) + np.array([1.0, 0, 0])) - edge).y()) / \
        view.plane.pixel_spacing[1]  # screen pixels per mm along the view's y (canonical z)
    radii = np.hypot(cols - pos.x(), rows - pos.y()) / scale
    assert ring.sum() > 20 and np.median(radii) == pytest.approx(4.5, abs=0.7)
    # a sphere: voxels within the radius in 3-D, on several slices
    before = lm.array.copy()
    qtbot.mousePress(view, Qt.LeftButton, pos=pos)
    qtbot.mouseRelease(view, Qt.LeftButton, pos=pos)
    dist = np.linalg.norm(voxel_world(lm) - world_at(view, pos), axis=-1)
    compare_masks(lm.array != before, dist <= 4.5, dist, 4.5)
    assert len(np.unique(np.nonzero(lm.array)[2])) > 1  # through neighbouring sagittal slices
    # the eraser (E) clears a disk of the current slice only
    qtbot.keyClick(view, Qt.Key_E)
    assert ctl.tool == "erase"
    ctl.set_sphere(False)
    ctl.set_radius(3.0)
    qtbot.mouseMove(view, pos)
    full = lm.array.copy()
    qtbot.mousePress(view, Qt.LeftButton, pos=pos)
    qtbot.mouseRelease(view, Qt.LeftButton, pos=pos)
    d2 = np.linalg.norm(voxel_world(lm) - world_at(view, pos), axis=-1)
    erased = (full != 0) & (lm.array == 0)
    compare_masks(erased, in_slice(win, view, lm) & (d2 <= 3.0) & (full != 0), d2, 3.0)
    qtbot.keyClick(view, Qt.Key_Escape)
    assert ctl.tool == "navigate" and not cur.visible


def test_threshold_paint_changes_only_voxels_in_range_and_previews_the_range(ed, qtbot, ui):
    win = ed
    view = win.axial
    lm = new_map(win).labelmap
    ctl = win.editor
    image = win.doc.layers.by_name("MRI").array
    pos = inside_pos(view)
    centre_value = float(image[tuple(np.rint(win.doc.volume.view.canonical_to_ijk(
        view.canonical_at(QPointF(pos)), win.doc.volume.shape)[::-1]).astype(int))])
    lo, hi = centre_value - 3.0, centre_value + 40.0  # cuts through the brush disk
    ctl.set_tool("paint")
    ctl.set_radius(6.0)
    win.doc.layers.by_name("tissues").visible = False  # only the image under the preview
    assert ui.is_gray(ui.grab(view)[pos.y(), pos.x()])
    ctl.set_threshold(on=True, low=lo, high=hi)
    assert win.editor_panel.low_spin.value() == pytest.approx(lo, abs=0.1)
    # the preview tints in-range pixels yellow; out of range (outside the body: 0) stays gray
    px = ui.grab(view).astype(int)
    tinted = px[pos.y(), pos.x()]
    assert tinted[2] < tinted[1] - 20 and tinted[0] > tinted[2] + 20, tinted
    corner = view.widget_pos(np.array([view.index, 0.0, 0.0]))
    assert ui.is_gray(px[int(round(corner.y())), int(round(corner.x()))])
    ctl.set_threshold(preview=False)
    assert ui.is_gray(ui.grab(view)[pos.y(), pos.x()])  # no preview: the plain gray image
    ctl.set_threshold(preview=True)
    before = lm.array.copy()
    qtbot.mousePress(view, Qt.LeftButton, pos=pos)
    qtbot.mouseRelease(view, Qt.LeftButton, pos=pos)
    dist = np.linalg.norm(voxel_world(lm) - world_at(view, pos), axis=-1)
    in_range = (image >= lo) & (image <= hi)
    expect = in_slice(win, view, lm) & (dist <= 6.0) & in_range
    changed = lm.array != before
    compare_masks(changed, expect, dist, 6.0)
    assert (in_slice(win, view, lm) & (dist <= 6.0) & ~in_range).any()  # the range did cut the disk
    ctl.set_threshold(on=False)
    assert ctl.active.editor.intensity_range is None


def test_flood_fill_in_the_slice_and_in_3d(ed, qtbot):
    win = ed
    view = win.axial
    ctl = win.editor
    organ = win.doc.layers.by_name("tissues")
    ctl.activate(organ)
    organ_mask = organ.array == 2
    sc = win.doc.volume
    zyx = np.array([np.median(x) for x in np.nonzero(sc.canonical(organ) == 2)])
    sc.set_cursor(zyx)
    ctl.set_active_value(3)
    qtbot.keyClick(view, Qt.Key_F)
    assert ctl.tool == "fill"
    pos = view.widget_pos(zyx)
    pos = QPoint(int(round(pos.x())), int(round(pos.y())))
    qtbot.mouseClick(view, Qt.LeftButton, pos=pos)
    expect = organ_mask & in_slice(win, view, organ.labelmap)
    np.testing.assert_array_equal(organ.array == 3, expect)
    ctl.undo()
    ctl.set_fill_3d(True)
    qtbot.mouseClick(view, Qt.LeftButton, pos=pos)
    np.testing.assert_array_equal(organ.array == 3, organ_mask)
    np.testing.assert_array_equal(organ.array == 2, np.zeros_like(organ_mask))


def _click(qtbot, view, pos):
    qtbot.mousePress(view, Qt.LeftButton, pos=pos)
    qtbot.mouseRelease(view, Qt.LeftButton, pos=pos)


def test_island_removal_and_smoothing_from_the_panel(ed, qtbot):
    win = ed
    view = win.axial
    lm = new_map(win).labelmap
    ctl, panel = win.editor, win.editor_panel
    ctl.set_tool("paint")
    ctl.set_radius(5.0)
    _click(qtbot, view, inside_pos(view, voxels=(0, -8, -6)))
    ctl.set_radius(1.0)
    _click(qtbot, view, inside_pos(view, voxels=(0, 8, 7)))
    ctl.set_radius(2.0)
    _click(qtbot, view, inside_pos(view, voxels=(0, 10, -7)))
    value = ctl.active_value
    cc, n = ndimage.label(lm.array == value)
    sizes = np.bincount(cc.ravel())[1:]
    assert n == 3 and sorted(sizes)[-1] > sorted(sizes)[-2]
    before = lm.array.copy()
    panel.min_voxels_spin.setValue(int(sorted(sizes)[-2]) + 1)
    panel.remove_small_button.click()
    keep = sizes >= sorted(sizes)[-2] + 1
    expect = np.isin(cc, np.flatnonzero(keep) + 1)
    np.testing.assert_array_equal(lm.array == value, expect)
    ctl.undo()
    np.testing.assert_array_equal(lm.array, before)
    panel.keep_largest_button.click()
    np.testing.assert_array_equal(lm.array == value, cc == (np.argmax(sizes) + 1))
    assert ctl.act_undo.text() == "&Undo islands"
    # median smoothing in the slice leaves the big disk's voxels, removes nothing else
    panel.smooth_combo.setCurrentIndex(panel.smooth_combo.findData("median"))
    panel.smooth_radius.setValue(1.0)
    panel.smooth_slice_check.setChecked(True)
    big = lm.array.copy()
    panel.smooth_button.click()
    assert ctl.act_undo.text() in ("&Undo smooth", "&Undo islands")
    assert np.all(lm.array[big == 0] == 0)


def test_fill_between_slices_from_the_panel(ed, qtbot):
    win = ed
    view = win.axial
    lm = new_map(win).labelmap
    ctl = win.editor
    ctl.set_tool("paint")
    ctl.set_radius(4.0)
    pos = inside_pos(view)
    k0 = view.index
    _click(qtbot, view, pos)
    for _ in range(4):
        qtbot.keyClick(view, Qt.Key_Up)
    k1 = view.index
    assert abs(k1 - k0) == 4
    _click(qtbot, view, pos)
    value = ctl.active_value
    axis = win.doc.volume.view.axes[view.axis]
    a = np.moveaxis(lm.array == value, axis, 0)
    s0, s1 = sorted(np.flatnonzero(a.any(axis=(1, 2))))
    np.testing.assert_array_equal(a[s0], a[s1])  # the same disk at both key slices
    win.editor_panel.fill_between_button.click()
    b = np.moveaxis(lm.array == value, axis, 0)
    for s in range(s0 + 1, s1):
        np.testing.assert_array_equal(b[s], a[s0])  # identical keys: the same shape between
    assert not b[:s0].any() and not b[s1 + 1:].any()
    assert ctl.act_undo.text() == "&Undo fill between slices"


def test_labels_are_added_renamed_and_picked_in_the_panel(ed, qtbot):
    win = ed
    layer = win.editor.new_labelmap("tissues")
    panel = win.editor_panel
    n = panel.label_list.count()
    panel.add_label_button.click()
    assert panel.label_list.count() == n + 1
    item = panel.label_list.currentItem()
    value = int(item.data(Qt.UserRole))
    assert win.editor.active_value == value and layer.table.by_value(value) is not None
    item.setText("tumour")
    assert layer.table.by_value(value).name == "tumour"
    assert layer.labelmap.table.by_value(value).name == "tumour"  # what gets saved
    panel.label_list.setCurrentRow(0)
    assert win.editor.active_value == layer.table.labels[0].value
    children = [win.layer_panel.items[layer.uid].child(i).text(0) for i in
                range(win.layer_panel.items[layer.uid].childCount())]
    assert f"tumour ({value})" in children


def test_paint_mode_ends_on_esc_anywhere_and_when_another_tool_is_chosen(ed, qtbot):
    win = ed
    ctl, view = win.editor, win.axial
    new_map(win)
    pos = inside_pos(view)
    cur = ctl.cursor_of(view)
    ctl.set_tool("paint")
    qtbot.mouseMove(view, pos)
    assert cur.visible
    win.editor_panel.tool_buttons["fill"].click()  # another tool: the brush is put away
    assert ctl.tool == "fill" and not cur.visible
    assert [n for n, a in ctl.tool_actions.items() if a.isChecked()] == ["fill"]
    for focus in (view, win.layer_panel.tree):  # Esc from the view and from a dock
        ctl.set_tool("paint")
        focus.setFocus()
        qtbot.keyClick(focus, Qt.Key_Escape)
        assert ctl.tool == "navigate" and not cur.visible


def test_the_editor_edits_the_label_map_selected_in_the_layers_panel(ed, qtbot):
    win = ed
    ctl = win.editor
    first = new_map(win)
    second = new_map(win)
    assert ctl.active.layer is second
    win.layer_panel.tree.setCurrentItem(win.layer_panel.items[first.uid])
    assert ctl.active.layer is first
    assert win.editor_panel.map_combo.currentData() == first.uid
    image = win.doc.layers.by_name("MRI")
    win.layer_panel.tree.setCurrentItem(win.layer_panel.items[image.uid])  # an image: map kept
    assert ctl.active.layer is first and ctl.active.image_layer is image
    view = win.axial
    pos = inside_pos(view)
    ctl.set_tool("paint")
    qtbot.mousePress(view, Qt.LeftButton, pos=pos)
    qtbot.mouseRelease(view, Qt.LeftButton, pos=pos)
    assert first.labelmap.array.any() and not second.labelmap.array.any()


def test_b_paints_while_editing_and_cycles_dxa_images_otherwise(window, dxa_study, qtbot):
    win = window
    win.set_study(dxa_study)
    win.activateWindow()
    assert win.act_dxa_cycle.shortcut().toString() == "B"
    layer = win.editor.new_labelmap("dxa")
    assert layer.space == "dxa" and layer.array.shape == dxa_study.dxa.bone.array.shape
    assert win.act_dxa_cycle.shortcut().toString() == ""
    assert win.editor.tool_actions["paint"].shortcut().toString() == "B"
    view = win.dxa_view.bone_view
    win.editor.set_tool("navigate")
    qtbot.keyClick(view, Qt.Key_B)
    assert win.editor.tool == "paint"
    pos = inside_pos(view)
    _click(qtbot, view, pos)
    assert layer.array.any() and layer.array.shape[0] == 1
    win.editor.active.editor.mark_saved()
    win.editor.activate(None)
    assert win.act_dxa_cycle.shortcut().toString() == "B"
    mode = win.dxa_view.mode
    qtbot.keyClick(view, Qt.Key_B)
    assert win.dxa_view.mode != mode
    win.editor.drop_sessions()
