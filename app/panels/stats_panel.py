"""The label statistics dock: per label voxel count, volume (ml) or area (cm², 2-D maps such
as DXA masks), % of the body and mean / SD of the image, from :func:`engine.stats.label_stats`;
refreshed (debounced) after edits, copied as CSV (:func:`engine.stats.to_csv`) by a button
or Ctrl+C."""
from __future__ import annotations

from PySide6.QtCore import Qt, QTimer, Signal
from PySide6.QtGui import QKeySequence, QShortcut
from PySide6.QtWidgets import (QApplication, QDockWidget, QHBoxLayout, QHeaderView, QLabel, QPushButton,
                               QTableWidget, QTableWidgetItem, QVBoxLayout, QWidget)

from intus.engine.jobs import Job
from intus.engine.stats import LabelStats, label_stats, to_csv

#: refresh this long after the last edit
DEBOUNCE_MS = 400
#: label maps larger than this are measured in a job (on a snapshot), smaller ones at once
SYNC_VOXELS = 4_000_000

_COLUMNS = ("Label", "Voxels", "Volume (ml)", "% body", "Mean", "SD")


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
            self._fill(None, None)
            return
        lm = layer.labelmap
        image = img.image if img is not None else None
        if now or lm.array.size <= SYNC_VOXELS:
            self._show(label_stats(lm, image, total=True), layer, img)
            return
        from intus.engine.labels import LabelMap

        snap = LabelMap(lm.array.copy(), lm.geometry, lm.table, name=lm.name)

        def fn(progress, cancel):
            progress(0.0, "label statistics")
            return label_stats(snap, image, total=True)

        self._job = self.win.run_job(Job(f"statistics of {layer.name}", fn),
                                     lambda rows: self._show(rows, layer, img), "Cannot compute statistics")

    def _show(self, rows: list[LabelStats], layer, img) -> None:
        self.rows = list(rows)
        self.source = (layer.labelmap, img.image if img is not None else None)
        self._fill(layer, img)
        self.refreshed.emit()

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
