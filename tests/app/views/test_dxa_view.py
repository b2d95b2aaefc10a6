"""The DXA layout: bone / soft tissue / side by side, overlays, window/level, status bar."""
from __future__ import annotations

import numpy as np
from PySide6.QtCore import QPointF, Qt

from intus.app.main_window import format_lps


def test_dxa_switch_shows_bone_soft_and_both(window, dxa_study, ui):
    window.set_study(dxa_study)
    assert window.tabs.currentWidget() is window.dxa_view
    assert window.tabs.isTabVisible(1) and not window.tabs.isTabVisible(0)
    dv = window.dxa_view
    assert dv.bone_view.isVisible() and not dv.soft_view.isVisible()
    g = dxa_study.dxa.geometry
    in_bar = g.index_to_world((21, 12, 0))  # (column, row): inside the bone bar
    in_body = g.index_to_world((8, 35, 0))  # inside the soft-tissue body, outside the bar
    bv, sv = dv.bone_view, dv.soft_view
    assert ui.pixel(bv, bv.widget_pos_at_world(in_bar)).min() > 200
    assert ui.pixel(bv, bv.widget_pos_at_world(in_body)).max() < 60
    window.dxa_combo.setCurrentIndex(window.dxa_combo.findData("soft"))  # the toolbar switch
    assert dv.mode == "soft" and sv.isVisible() and not bv.isVisible()
    assert ui.pixel(sv, sv.widget_pos_at_world(in_body)).min() > 200
    window.act_dxa_cycle.trigger()  # the keyboard shortcut B
    assert window.act_dxa_cycle.shortcut().toString() == "B"
    assert dv.mode == "side" and dv.bone_view.isVisible() and dv.soft_view.isVisible()
    assert window.dxa_combo.currentData() == "side"
    window.act_dxa_cycle.trigger()
    assert dv.mode == "bone"


def test_dxa_overlay_window_level_and_status(window, dxa_study, ui):
    window.set_study(dxa_study)
    bv = window.dxa_view.bone_view
    sc = window.doc.dxa
    g = dxa_study.dxa.geometry
    masks = window.doc.layers.by_name("masks")
    masks.opacity = 1.0
    # a pixel of the body-outline label (rows 40..55, cols 5..14): drawn in the label's colour
    world = g.index_to_world((9, 47, 0))
    color = np.array(masks.table.by_value(1).color)
    assert np.abs(ui.pixel(bv, bv.widget_pos_at_world(world)) - color).max() <= 8
    masks.visible = False
    assert ui.is_gray(ui.pixel(bv, bv.widget_pos_at_world(world)))
    # status bar: value of the bone image and the LPS position of the pixel under the mouse
    world = g.index_to_world((20, 30, 0))
    ui.mouse(bv, "move", bv.widget_pos_at_world(world))
    text = window.hover_label.text()
    assert format_lps(world) in text and "DXA bone: 1500" in text and "DXA soft" not in text
    # left-drag changes the bone image's window/level only
    bone_layer = window.doc.layers.by_name("DXA bone")
    soft_layer = window.doc.layers.by_name("DXA soft tissue")
    wl_soft = (soft_layer.window, soft_layer.level)
    c = QPointF(bv.width() / 2, bv.height() / 2)
    before = bone_layer.level
    ui.drag(bv, c, c + QPointF(0, 40), Qt.LeftButton)  # down: darker (higher level)
    assert bone_layer.level > before and (soft_layer.window, soft_layer.level) == wl_soft
    assert sc.shape_c == (60, 1, 40)  # rows (superior up), one slice, columns (left)
