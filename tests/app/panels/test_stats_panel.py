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


def test_mean_sd_from_any_image_on_the_grid_and_columns_fit(window, volume_study_no_mesh, qtbot):
    from intus.engine.geometry import Geometry
    from intus.engine.image import Image
    from intus.engine.labels import LabelMap, LabelTable

    win = window
    st = volume_study_no_mesh
    mr = st.images[0]
    # a second series on a coarser grid of its own, with a label map on that grid: it is not
    # the current image (nor the reference), yet it shares the label map's grid
    g2 = Geometry(origin=mr.geometry.origin, spacing=mr.geometry.spacing * 2.0, direction=mr.geometry.direction)
    shape2 = tuple(n // 2 for n in mr.array.shape)
    rng = np.random.default_rng(1)
    t2 = rng.normal(300.0, 25.0, shape2).astype(np.float32)
    lab = np.zeros(shape2, np.uint8)
    lab[1:4, 2:6, 2:6] = 3
    st.images.append(Image(t2, g2, name="T2", modality="MR"))
    st.labels.append(LabelMap(lab, g2, LabelTable.named("tissues"), name="T2 tissues"))
    win.set_study(st)
    win.doc.layers.by_name("T2").visible = False  # hidden, it still shares the grid
    layer = win.doc.layers.by_name("T2 tissues")
    win.layer_panel.select(layer)
    assert win.current_image_layer() is not win.doc.layers.by_name("T2")
    panel = win.stats_panel
    panel.refresh(now=True)
    assert panel.source[1] is win.doc.layers.by_name("T2").image
    assert "intensities of T2" in panel.caption.text()
    vals = t2[lab == 3].astype(np.float64)
    assert float(_cell(panel, 0, 4)) == round(vals.mean(), 2)
    assert float(_cell(panel, 0, 5)) == round(vals.std(), 2)
    # every column is at least as wide as its widest cell and its header: nothing is cut
    panel.raise_()
    qtbot.wait(10)
    head = panel.table.horizontalHeader()
    for c in range(panel.table.columnCount()):
        need = max(panel.table.sizeHintForColumn(c), head.sectionSizeHint(c))
        assert panel.table.columnWidth(c) >= need, panel.table.horizontalHeaderItem(c).text()
    win.layer_panel.raise_()
