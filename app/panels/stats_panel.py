"""The label statistics dock: per label voxel count, volume (ml) or area (cm², 2-D maps such
as DXA masks), % of the body and mean / SD of the image, from :func:`engine.stats.label_stats`;
refreshed (debounced) after edits, copied as CSV (:func:`engine.stats.to_csv`) by a button
or Ctrl+C. Below, when the study holds another label map of the same labels (a HIT tissue
prediction and the scan's segmentation), the agreement of the two: Dice and volumes per
label (:func:`engine.stats.compare_labels`)."""
from __future__ import annotations

from PySide6.QtCore import Qt, QTimer, Signal
from PySide6.QtGui import QKeySequence, QShortcut
from PySide6.QtWidgets import (QApplication, QDockWidget, QHBoxLayout, QHeaderView, QLabel, QPushButton,
                               QTableWidget, QTableWidgetItem, QVBoxLayout, QWidget)

from intus.engine.jobs import Job
from intus.engine.stats import LabelAgreement, LabelStats, compare_labels, label_stats, to_csv

#: refresh this long after the last edit
DEBOUNCE_MS = 400
#: label maps larger than this are measured in a job (on a snapshot), smaller ones at once
SYNC_VOXELS = 4_000_000

_COLUMNS = ("Label", "Voxels", "Volume (ml)", "% body", "Mean", "SD")
_COMPARE_COLUMNS = ("Label", "Dice", "Here (ml)", "Reference (ml)", "Difference (%)")


class _StatsTable(QTableWidget):
    """The table; Ctrl+C copies the whole table as CSV (not just the current cell)."""

    def __init__(self, rows: int, cols: int, on_copy) -> None:
        super().__init__(rows, cols)
        self._on_copy = on_copy

    def keyPressEvent(self, ev) -> None:
        if ev.matches(QKeySequence.Copy):
            self._on_copy()
            ev.accept()
            return
        super().keyPressEvent(ev)


def _fmt(v, digits: int = 2) -> str:
    if v is None:
        return ""
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


class StatsPanel(QDockWidget):
    """Statistics of the label map being edited (else the current label layer) against the
    image on its grid. ``refreshed()`` after the table was filled."""

    refreshed = Signal()

    def __init__(self, window, parent=None) -> None:
        super().__init__("Label statistics", parent or window)
        self.setObjectName("stats_panel")
        self.win = window
        self.rows: list[LabelStats] = []
        self.source: tuple | None = None  # (labelmap, image or None) of the rows
        self._job = None
        body = QWidget()
        v = QVBoxLayout(body)
        v.setContentsMargins(4, 4, 4, 4)
        self.caption = QLabel("No label map")
        self.caption.setWordWrap(True)
        v.addWidget(self.caption)
        self.table = _StatsTable(0, len(_COLUMNS), self.copy_csv)
        self.table.setHorizontalHeaderLabels(list(_COLUMNS))
        self.table.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeToContents)
        self.table.setEditTriggers(QTableWidget.NoEditTriggers)
        self.table.verticalHeader().setVisible(False)
        v.addWidget(self.table, 1)
        # the agreement with another label map of the same labels (a prediction against the
        # scan's segmentation): Dice and volumes, engine.stats.compare_labels
        self.comparison: list[LabelAgreement] = []
        self.reference = None  # the label layer compared with
        self.compare_caption = QLabel("")
        self.compare_caption.setWordWrap(True)
        v.addWidget(self.compare_caption)
        self.compare_table = QTableWidget(0, len(_COMPARE_COLUMNS))
        self.compare_table.setHorizontalHeaderLabels(list(_COMPARE_COLUMNS))
        self.compare_table.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeToContents)
        self.compare_table.setEditTriggers(QTableWidget.NoEditTriggers)
        self.compare_table.verticalHeader().setVisible(False)
        v.addWidget(self.compare_table, 1)
        self.compare_caption.hide()
        self.compare_table.hide()
        row = QHBoxLayout()
        self.refresh_button = QPushButton("Refresh")
        self.refresh_button.clicked.connect(lambda: self.refresh(now=True))
        self.copy_button = QPushButton("Copy CSV")
        self.copy_button.setToolTip("Copy the statistics as CSV (Ctrl+C)")
        self.copy_button.clicked.connect(self.copy_csv)
        row.addStretch(1)
        row.addWidget(self.refresh_button)
        row.addWidget(self.copy_button)
        v.addLayout(row)
        self.setWidget(body)
        self.copy_shortcut = QShortcut(QKeySequence.Copy, self, self.copy_csv)
        self.copy_shortcut.setContext(Qt.WidgetWithChildrenShortcut)
        self.timer = QTimer(self)
        self.timer.setSingleShot(True)
        self.timer.setInterval(DEBOUNCE_MS)
        self.timer.timeout.connect(lambda: self.refresh(now=False))
        self._stale = True
        self.visibilityChanged.connect(self._on_visibility)

    # -- what to measure ------------------------------------------------------------------------
    def target(self):
        """(label layer, image layer or None): the map being edited, else the current layer."""
        from ..model.layers import ImageLayer, LabelLayer

        ctl = getattr(self.win, "editor", None)
        if ctl is not None and ctl.active is not None:
            layer, img = ctl.active.layer, ctl.active.image_layer
        else:
            layer, img = self.win.layer_panel.current_layer(), None
        if not isinstance(layer, LabelLayer):
            return None, None
        if img is None:  # any image on the map's grid: the current one first, then the top one
            cur = self.win.current_image_layer()
            imgs = [l for l in self.win.doc.layers if isinstance(l, ImageLayer)][::-1]
            img = next((c for c in ([cur] if cur is not None else []) + imgs
                        if c.array.shape == layer.array.shape and c.geometry.isclose(layer.geometry, tol=1e-3)), None)
        return layer, img

    def reference_layer(self, layer):
        """The label layer to compare ``layer`` with: another label map of the same
        dimension sharing at least two label names with it (tissues: a HIT prediction and the
        scan's segmentation), not an overlay; a prediction is compared first with what is not
        one (and the other way round), then with the rest, ground truth last. None if none."""
        from ..model.layers import LabelLayer, is_truth

        names = {lab.name for lab in layer.table}
        two_d = layer.labelmap.shape[0] == 1
        study = self.win.doc.study
        mine = getattr(layer, "prediction", None) is not None
        found = []
        for i, other in enumerate(self.win.doc.layers):
            if other is layer or not isinstance(other, LabelLayer):
                continue
            lm = other.labelmap
            if (lm.shape[0] == 1) != two_d or (lm.provenance or {}).get("overlay"):
                continue
            if len(names & {lab.name for lab in other.table}) < 2:
                continue
            theirs = getattr(other, "prediction", None) is not None
            found.append(((is_truth(other, study), theirs == mine, -i), other))
        return min(found, key=lambda t: t[0])[1] if found else None

    def schedule(self) -> None:
        """Refresh once edits pause (debounced); while hidden, when shown next."""
        if self.isVisible():
            self.timer.start()
        else:
            self._stale = True

    def _on_visibility(self, visible: bool) -> None:
        if visible and self._stale:
            self.timer.start()

    # -- computing ------------------------------------------------------------------------------
    def refresh(self, now: bool = True) -> None:
        """Recompute: at once (``now`` or a small map), else as a job on a snapshot."""
        self.timer.stop()
        self._stale = False
        layer, img = self.target()
        if layer is None:
            self.rows, self.source = [], None
            self.comparison, self.reference = [], None
            self._fill(None, None)
            self._fill_comparison(None)
            return
        lm = layer.labelmap
        image = img.image if img is not None else None
        ref = self.reference_layer(layer)
        ref_lm = ref.labelmap if ref is not None else None

        def measure(labels, reference):
            rows = label_stats(labels, image, total=True)
            return rows, (compare_labels(labels, reference)[0] if reference is not None else [])

        if now or lm.array.size <= SYNC_VOXELS:
            self._show(*measure(lm, ref_lm), layer, img, ref)
            return
        from intus.engine.labels import LabelMap

        snap = LabelMap(lm.array.copy(), lm.geometry, lm.table, name=lm.name)
        ref_snap = None if ref_lm is None else LabelMap(ref_lm.array.copy(), ref_lm.geometry, ref_lm.table,
                                                        name=ref_lm.name)

        def fn(progress, cancel):
            progress(0.0, "label statistics")
            return measure(snap, ref_snap)

        self._job = self.win.run_job(Job(f"statistics of {layer.name}", fn),
                                     lambda out: self._show(*out, layer, img, ref), "Cannot compute statistics")

    def _show(self, rows: list[LabelStats], comparison: list[LabelAgreement], layer, img, ref=None) -> None:
        self.rows = list(rows)
        self.comparison, self.reference = list(comparison), ref
        self.source = (layer.labelmap, img.image if img is not None else None)
        self._fill(layer, img)
        self._fill_comparison(layer)
        self.refreshed.emit()

    def _fill_comparison(self, layer) -> None:
        ref = self.reference
        shown = ref is not None and bool(self.comparison)
        self.compare_caption.setVisible(shown)
        self.compare_table.setVisible(shown)
        self.compare_table.setRowCount(len(self.comparison) if shown else 0)
        if not shown:
            return
        two_d = layer.labelmap.shape[0] == 1
        unit = "cm²" if two_d else "ml"
        for c, title in ((2, f"Here ({unit})"), (3, f"Reference ({unit})")):
            self.compare_table.setHorizontalHeaderItem(c, QTableWidgetItem(title))
        self.compare_caption.setText(f"Agreement of {layer.name} with {ref.name} (Dice, volumes)")
        for r, a in enumerate(self.comparison):
            cells = [f"{a.name} ({a.value})", _fmt(a.dice, 3), _fmt(a.volume_ml, 1), _fmt(a.reference_ml, 1),
                     _fmt(a.difference_percent, 1)]
            for c, text in enumerate(cells):
                it = QTableWidgetItem(text)
                if c:
                    it.setTextAlignment(Qt.AlignRight | Qt.AlignVCenter)
                self.compare_table.setItem(r, c, it)

    def _fill(self, layer, img) -> None:
        two_d = layer is not None and layer.labelmap.shape[0] == 1
        self.table.setHorizontalHeaderItem(2, QTableWidgetItem("Area (cm²)" if two_d else "Volume (ml)"))
        if layer is None:
            self.caption.setText("No label map: choose one in the layer list or the Segment Editor")
        else:
            covers = (getattr(layer.labelmap, "provenance", None) or {}).get("bt_covers")
            self.caption.setText(f"{layer.name}" + (f" — intensities of {img.name}" if img is not None else
                                                    " — no image on this grid (no mean / SD)")
                                 + (f"\nBT covers: {covers}" if covers else ""))
        self.table.setRowCount(len(self.rows))
        for r, st in enumerate(self.rows):
            size = st.area_cm2 if two_d else st.volume_ml
            cells = [st.name if st.value is None else f"{st.name} ({st.value})", _fmt(st.voxels), _fmt(size, 3),
                     _fmt(st.percent_body, 1), _fmt(st.mean), _fmt(st.sd)]
            for c, text in enumerate(cells):
                it = QTableWidgetItem(text)
                if c:
                    it.setTextAlignment(Qt.AlignRight | Qt.AlignVCenter)
                self.table.setItem(r, c, it)

    # -- export ---------------------------------------------------------------------------------
    def csv_text(self) -> str:
        return to_csv(self.rows)

    def copy_csv(self) -> str:
        """Put the statistics as CSV on the clipboard; returns the text."""
        text = self.csv_text()
        QApplication.clipboard().setText(text)
        self.win.statusBar().showMessage(f"Copied statistics of {len(self.rows)} row(s) as CSV", 3000)
        return text
