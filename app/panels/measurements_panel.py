"""The Measurements dock: the study's rulers, angles and landmark points (name, kind, value,
scan), the tools that make them, delete, undo / redo and export (CSV / JSON, LPS mm).
Renaming: edit the name cell. A double click moves the linked cursor to the measurement."""
from __future__ import annotations

import numpy as np
from PySide6.QtCore import Qt
from PySide6.QtWidgets import (QAbstractItemView, QDockWidget, QFileDialog, QHBoxLayout, QHeaderView,
                               QTableWidget, QTableWidgetItem, QToolButton, QVBoxLayout, QWidget)

from intus.engine.errors import IntusError

_COLUMNS = ("Name", "Type", "Value", "Scan")
_KIND_TITLES = {"distance": "Distance", "angle": "Angle", "point": "Landmark"}
_SPACE_TITLES = {"volume": "Volume", "dxa": "DXA"}


def _button(text: str, tip: str) -> QToolButton:
    b = QToolButton()
    b.setText(text)
    b.setToolTip(tip)
    return b


class MeasurementsPanel(QDockWidget):
    """Lists ``window.measure`` (a :class:`~app.views.tools.measure.MeasureController`)."""

    def __init__(self, window, parent=None) -> None:
        super().__init__("Measurements", parent or window)
        self.setObjectName("measurements_panel")
        self.win = window
        self.ctl = window.measure
        body = QWidget()
        v = QVBoxLayout(body)
        v.setContentsMargins(4, 4, 4, 4)
        tools = QHBoxLayout()
        for a in window.tools.actions.values():
            b = QToolButton()
            b.setDefaultAction(a)
            tools.addWidget(b)
        tools.addStretch(1)
        v.addLayout(tools)
        self.table = QTableWidget(0, len(_COLUMNS))
        self.table.setHorizontalHeaderLabels(_COLUMNS)
        self.table.setSelectionBehavior(QAbstractItemView.SelectRows)
        self.table.setSelectionMode(QAbstractItemView.SingleSelection)
        self.table.verticalHeader().setVisible(False)
        self.table.horizontalHeader().setSectionResizeMode(0, QHeaderView.Stretch)
        for c in range(1, len(_COLUMNS)):
            self.table.horizontalHeader().setSectionResizeMode(c, QHeaderView.ResizeToContents)
        self.table.itemSelectionChanged.connect(self._on_selection)
        self.table.itemChanged.connect(self._on_item_changed)
        self.table.cellDoubleClicked.connect(lambda r, _c: self.go_to(r))
        v.addWidget(self.table, 1)
        row = QHBoxLayout()
        self.delete_button = _button("Delete", "Delete the selected measurement (Delete key while measuring)")
        self.delete_button.clicked.connect(self.ctl.remove_selected)
        self.undo_button = _button("Undo", "Undo the last measurement change (Ctrl+Z while measuring)")
        self.undo_button.clicked.connect(self.ctl.undo)
        self.redo_button = _button("Redo", "Redo (Ctrl+Shift+Z while measuring)")
        self.redo_button.clicked.connect(self.ctl.redo)
        self.export_button = _button("Export…", "")
        self.export_button.setToolTip("Write the measurements' points (LPS mm) and values as CSV or JSON")
        self.export_button.clicked.connect(lambda: self.export_dialog())
        for b in (self.delete_button, self.undo_button, self.redo_button, self.export_button):
            row.addWidget(b)
        row.addStretch(1)
        v.addLayout(row)
        self.setWidget(body)
        self._filling = False
        self.ctl.changed.connect(self.refresh)
        self.refresh()

    def measurements(self) -> list:
        return list(self.ctl.model) if self.ctl.model is not None else []

    def refresh(self) -> None:
        ms = self.measurements()
        self._filling = True
        try:
            self.table.setRowCount(len(ms))
            sel_row = -1
            for r, m in enumerate(ms):
                name = QTableWidgetItem(m.name)
                name.setData(Qt.UserRole, m.uid)
                self.table.setItem(r, 0, name)
                value = "" if m.kind == "point" else m.text()
                if m.kind == "point":
                    value = "L {:.1f}  P {:.1f}  S {:.1f}".format(*(m.points[0] + 0.0))
                for c, text in enumerate((_KIND_TITLES[m.kind], value, _SPACE_TITLES.get(m.space, m.space)), 1):
                    it = QTableWidgetItem(text)
                    it.setFlags(it.flags() & ~Qt.ItemIsEditable)
                    self.table.setItem(r, c, it)
                if m is self.ctl.selected:
                    sel_row = r
            if sel_row >= 0:
                self.table.selectRow(sel_row)
            else:
                self.table.clearSelection()
        finally:
            self._filling = False
        model = self.ctl.model
        self.delete_button.setEnabled(self.ctl.selected is not None)
        self.undo_button.setEnabled(model is not None and model.can_undo)
        self.redo_button.setEnabled(model is not None and model.can_redo)
        self.export_button.setEnabled(bool(ms))

    def _row_measurement(self, row: int):
        it = self.table.item(row, 0)
        return None if it is None or self.ctl.model is None else self.ctl.model.by_uid(it.data(Qt.UserRole))

    def _on_selection(self) -> None:
        if self._filling:
            return
        rows = {i.row() for i in self.table.selectedItems()}
        self.ctl.select(self._row_measurement(min(rows)) if rows else None)

    def _on_item_changed(self, item: QTableWidgetItem) -> None:
        if self._filling or item.column() != 0:
            return
        m, text = self._row_measurement(item.row()), item.text()
        if m is not None and self.ctl.model is not None:
            self.ctl.model.rename(m, text)  # refills the table: ``item`` is gone after this
            if not text.strip():
                self.refresh()  # an empty name is refused: show the old one again

    def go_to(self, row: int) -> None:
        """Move the linked cursor of the measurement's scan to its centre (the views show its slice)."""
        m = self._row_measurement(row)
        if m is None:
            return
        scene = self.win.doc.volume if m.space == "volume" else self.win.doc.dxa
        if not scene.empty:
            scene.set_cursor(np.rint(scene.clamp(scene.world_to_canonical(m.points.mean(axis=0)))))

    def export_dialog(self, path: str | None = None) -> None:
        if path is None:
            path, _ = QFileDialog.getSaveFileName(self, "Export measurements", "measurements.csv",
                                                  "CSV (*.csv);;JSON (*.json)")
            if not path:
                return
        try:
            out = self.ctl.export(path)
        except IntusError as e:
            self.win.report_error("Export measurements", e)
            return
        self.win.statusBar().showMessage(f"Measurements written to {out}", 5000)
