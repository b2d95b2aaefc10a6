"""The label statistics dock: numbers from the data, refreshed after edits, copied as CSV."""
from __future__ import annotations

import numpy as np
from PySide6.QtCore import Qt
from PySide6.QtWidgets import QApplication

from intus.engine.stats import label_stats, to_csv


def _cell(panel, row, col):
    return panel.table.item(row, col).text()


def test_stats_follow_edits_and_copy_as_csv(window, volume_study_no_mesh, qtbot):
    win = window
    win.set_study(volume_study_no_mesh)
    panel = win.stats_panel
    panel.raise_()
    organ = win.doc.layers.by_name("tissues")
    ctl = win.editor
    try:
        ctl.activate(organ)
        with qtbot.waitSignal(panel.refreshed, timeout=5000):
            panel.schedule()
        lm, img = organ.labelmap, win.doc.study.images[0]
        # independently: voxel count, volume (ml), % body, mean and SD of the image
        a, x = organ.array, img.array.astype(np.float64)
        n2 = int(np.count_nonzero(a == 2))
        ml = n2 * float(np.prod(img.geometry.spacing)) / 1000.0
        assert _cell(panel, 0, 0) == "LT (2)" and _cell(panel, 0, 1) == str(n2)
        assert float(_cell(panel, 0, 2)) == round(ml, 3)
        assert float(_cell(panel, 0, 3)) == 100.0
        assert float(_cell(panel, 0, 4)) == round(x[a == 2].mean(), 2)
        assert float(_cell(panel, 0, 5)) == round(x[a == 2].std(), 2)
        assert panel.table.horizontalHeaderItem(2).text() == "Volume (ml)"
        # an edit refreshes the table once the edits pause
        ctl.set_active_value(1)
        with qtbot.waitSignal(panel.refreshed, timeout=5000):
            ctl.active.editor.paint_at((3.0, 4.0, 5.0))
        n1 = int(np.count_nonzero(organ.array == 1))
        assert n1 > 0 and _cell(panel, 0, 0) == "BT (1)" and _cell(panel, 0, 1) == str(n1)
        assert float(_cell(panel, 1, 3)) == round(100.0 * n2 / (n1 + n2), 1)
        expected = to_csv(label_stats(lm, img, total=True))
        QApplication.clipboard().clear()
        panel.copy_button.click()
        assert QApplication.clipboard().text() == expected
        QApplication.clipboard().clear()
        win.activateWindow()
        panel.table.setFocus()
        qtbot.keyClick(panel.table, Qt.Key_C, Qt.ControlModifier)
        assert QApplication.clipboard().text() == expected
    finally:
        ctl.active.editor.mark_saved()
        ctl.active.autosaver.discard()
        ctl.drop_sessions()
        win.layer_panel.raise_()


def test_dxa_masks_report_areas(window, dxa_study, qtbot):
    win = window
    win.set_study(dxa_study)
    layer = win.doc.layers.by_name("masks")
    win.layer_panel.select(layer)
    panel = win.stats_panel
    panel.refresh(now=True)
    sp = layer.geometry.spacing
    n = int(np.count_nonzero(layer.array == 1))
    assert panel.table.horizontalHeaderItem(2).text() == "Area (cm²)"
    assert _cell(panel, 0, 1) == str(n)
    assert float(_cell(panel, 0, 2)) == round(n * sp[0] * sp[1] / 100.0, 3)
    bone = dxa_study.dxa.bone.array[0]
    assert float(_cell(panel, 0, 4)) == round(float(bone[layer.array[0] == 1].mean()), 2)  # the bone image


def test_caption_says_which_bones_bt_covers(window, volume_study_no_mesh, qtbot):
    from intus.engine.segmentation.mri import BT_BONES

    win = window
    win.set_study(volume_study_no_mesh)
    layer = win.doc.layers.by_name("tissues")
    old = layer.labelmap.provenance
    layer.labelmap.provenance = {**(old or {}), "method": "mri-classic", "bt_covers": BT_BONES}
    try:
        win.layer_panel.select(layer)
        win.stats_panel.refresh(now=True)
        assert "BT covers: long bones (femur" in win.stats_panel.caption.text()
    finally:
        layer.labelmap.provenance = old
