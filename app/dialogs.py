"""Small dialogs: the DICOM series chooser; which grayscale image of a colour image a
grayscale method should use (:func:`ask_channel`, :func:`grayscale_for`)."""
from __future__ import annotations

from typing import Any

from PySide6.QtCore import Qt
from PySide6.QtWidgets import (QAbstractItemView, QDialog, QDialogButtonBox, QLabel, QTableWidget,
                               QTableWidgetItem, QVBoxLayout)

SERIES_COLUMNS = (("number", "#"), ("description", "Description"), ("modality", "Modality"),
                  ("files", "Files"), ("frames", "Frames"), ("size", "Size"))


class SeriesDialog(QDialog):
    """Lists DICOM series (``SeriesInfo.summary()`` dicts) and returns the chosen uid."""

    def __init__(self, folder: str, summaries: list[dict[str, Any]], parent=None) -> None:
        super().__init__(parent)
        self.setWindowTitle("Choose a DICOM series")
        self.summaries = summaries
        lay = QVBoxLayout(self)
        lay.addWidget(QLabel(f"{folder} holds {len(summaries)} series. Which one should be opened?"))
        self.table = QTableWidget(len(summaries), len(SERIES_COLUMNS), self)
        self.table.setHorizontalHeaderLabels([t for _, t in SERIES_COLUMNS])
        self.table.setSelectionBehavior(QAbstractItemView.SelectRows)
        self.table.setSelectionMode(QAbstractItemView.SingleSelection)
        self.table.setEditTriggers(QAbstractItemView.NoEditTriggers)
        for r, s in enumerate(summaries):
            for c, (key, _) in enumerate(SERIES_COLUMNS):
                v = s.get(key, "")
                if isinstance(v, (list, tuple)):
                    v = " x ".join(str(x) for x in v)
                item = QTableWidgetItem("" if v is None else str(v))
                item.setToolTip(str(s.get("uid", "")))
                self.table.setItem(r, c, item)
        self.table.resizeColumnsToContents()
        self.table.horizontalHeader().setStretchLastSection(True)
        largest = max(range(len(summaries)), key=lambda i: _int(summaries[i].get("files")), default=0)
        self.table.selectRow(largest)
        self.table.doubleClicked.connect(lambda _i: self.accept())
        lay.addWidget(self.table)
        buttons = QDialogButtonBox(QDialogButtonBox.Open | QDialogButtonBox.Cancel, Qt.Horizontal, self)
        buttons.accepted.connect(self.accept)
        buttons.rejected.connect(self.reject)
        lay.addWidget(buttons)
        self.resize(640, 320)

    def selected_uid(self) -> str | None:
        rows = self.table.selectionModel().selectedRows()
        if not rows:
            return None
        return str(self.summaries[rows[0].row()].get("uid"))


def _int(v: Any) -> int:
    try:
        return int(v)
    except (TypeError, ValueError):
        return 0


#: the grayscale images of a colour image a method can use (engine ``Image.grayscale``)
CHANNEL_CHOICES = (("luminance", "Luminance (0.299 R + 0.587 G + 0.114 B)"), ("r", "Red channel"),
                   ("g", "Green channel"), ("b", "Blue channel"))


def ask_channel(parent, image_name: str, method: str) -> str | None:
    """Ask which grayscale image of colour image ``image_name`` ``method`` should run on:
    ``"luminance"``, ``"r"``, ``"g"``, ``"b"``, or ``None`` (cancelled). Tests replace this."""
    from PySide6.QtWidgets import QInputDialog

    titles = [t for _, t in CHANNEL_CHOICES]
    text, ok = QInputDialog.getItem(
        parent, "Colour image", f"{method} needs a grayscale image; {image_name!r} is a colour (RGB) "
        "image.\nRun it on:", titles, 0, False)
    if not ok:
        return None
    return next((k for k, t in CHANNEL_CHOICES if t == text), None)



#: shown while "Identify the subject" is ticked in the report dialog
IDENTIFY_WARNING = ("The report will name the subject (patient name, ID and birth date from the scans). "
                    "Keep it only where identifiable patient data may be kept.")


class ReportDialog(QDialog):
    """File > Export report: where to write the PDF, whether to write HTML beside it, and
    whether to identify the subject (off by default; a warning while on)."""

    def __init__(self, default_path: str, parent=None) -> None:
        from PySide6.QtWidgets import QCheckBox, QFileDialog, QHBoxLayout, QLineEdit, QPushButton

        super().__init__(parent)
        self.setWindowTitle("Export report")
        lay = QVBoxLayout(self)
        lay.addWidget(QLabel("PDF file:"))
        row = QHBoxLayout()
        self.path_edit = QLineEdit(default_path)
        browse = QPushButton("Browse…")

        def pick() -> None:
            p, _ = QFileDialog.getSaveFileName(self, "Export report", self.path_edit.text(), "PDF (*.pdf)")
            if p:
                self.path_edit.setText(p)

        browse.clicked.connect(pick)
        row.addWidget(self.path_edit, 1)
        row.addWidget(browse)
        lay.addLayout(row)
        self.html_box = QCheckBox("Also write HTML beside the PDF")
        self.identify_box = QCheckBox("Identify the subject (name, ID, birth date)")
        self.identify_box.setChecked(False)
        self.warning = QLabel(IDENTIFY_WARNING)
        self.warning.setWordWrap(True)
        self.warning.setStyleSheet("color: #d33; font-weight: bold")
        self.warning.setVisible(False)
        self.identify_box.toggled.connect(self.warning.setVisible)
        for w in (self.html_box, self.identify_box, self.warning):
            lay.addWidget(w)
        self.buttons = QDialogButtonBox(QDialogButtonBox.Save | QDialogButtonBox.Cancel, Qt.Horizontal, self)
        self.buttons.accepted.connect(self.accept)
        self.buttons.rejected.connect(self.reject)
        lay.addWidget(self.buttons)
        self.path_edit.textChanged.connect(
            lambda t: self.buttons.button(QDialogButtonBox.Save).setEnabled(bool(t.strip())))

    def options(self) -> dict[str, Any]:
        """``{"path": PDF path (``.pdf`` added when missing), "html": bool, "identify": bool}``."""
        p = self.path_edit.text().strip()
        if p and not p.lower().endswith(".pdf"):
            p += ".pdf"
        return {"path": p, "html": self.html_box.isChecked(), "identify": self.identify_box.isChecked()}


def ask_report_options(parent, default_path: str) -> dict[str, Any] | None:
    """:meth:`ReportDialog.options` once accepted, ``None`` when cancelled (tests replace
    ``ReportDialog.exec``)."""
    d = ReportDialog(default_path, parent)
    if d.exec() != QDialog.Accepted:
        return None
    opts = d.options()
    return opts if opts["path"] else None
