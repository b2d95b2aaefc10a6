"""File > Generate phantom…: a dialog (seed, sex, output folder) and the job that writes one
anatomical phantom subject (:func:`engine.phantom.generate.make_phantom_study`) and opens it."""
from __future__ import annotations

from pathlib import Path

from PySide6.QtWidgets import (QComboBox, QDialog, QDialogButtonBox, QFileDialog, QFormLayout, QHBoxLayout,
                               QLineEdit, QPushButton, QSpinBox, QWidget)

from .jobs import phantom_job

SEXES = (("random (from ANSUR II)", None), ("female", "female"), ("male", "male"))


class PhantomDialog(QDialog):
    """Seed, sex and the folder the phantom study is written to."""

    def __init__(self, parent=None, folder: str = "") -> None:
        super().__init__(parent)
        self.setWindowTitle("Generate phantom")
        form = QFormLayout(self)
        self.seed = QSpinBox()
        self.seed.setRange(0, 2**31 - 1)
        self.seed.setToolTip("the same seed gives the same subject")
        self.sex = QComboBox()
        for text, value in SEXES:
            self.sex.addItem(text, value)
        self.folder = QLineEdit(folder)
        self.folder.setPlaceholderText("an empty folder for the study")
        browse = QPushButton("Browse…")
        browse.clicked.connect(lambda _c=False: self._browse())
        row = QWidget()
        hl = QHBoxLayout(row)
        hl.setContentsMargins(0, 0, 0, 0)
        hl.addWidget(self.folder, 1)
        hl.addWidget(browse)
        form.addRow("Seed", self.seed)
        form.addRow("Sex", self.sex)
        form.addRow("Folder", row)
        buttons = QDialogButtonBox(QDialogButtonBox.Ok | QDialogButtonBox.Cancel)
        buttons.accepted.connect(self.accept)
        buttons.rejected.connect(self.reject)
        self.ok_button = buttons.button(QDialogButtonBox.Ok)
        self.folder.textChanged.connect(lambda t: self.ok_button.setEnabled(bool(t.strip())))
        self.ok_button.setEnabled(bool(folder))
        form.addRow(buttons)

    def _browse(self) -> None:
        d = QFileDialog.getExistingDirectory(self, "Folder for the phantom study", self.folder.text())
        if d:
            self.folder.setText(d)

    def values(self) -> tuple[str, int, str | None]:
        """(folder, seed, sex) as chosen (sex ``"female"``, ``"male"`` or None)."""
        return self.folder.text().strip(), int(self.seed.value()), self.sex.currentData()


def generate_phantom(window, folder: str | Path | None = None, seed: int | None = None,
                     sex: str | None = None):
    """Write a phantom subject into ``folder`` as a job and open it in ``window``; without
    ``folder`` the dialog asks (``window.ask_phantom`` when the window has it, for tests).
    Returns the job handle, or None when the user cancelled."""
    if folder is None:
        ask = getattr(window, "ask_phantom", None)
        if ask is not None:
            got = ask()
        else:
            dlg = PhantomDialog(window, window._last_dir() if hasattr(window, "_last_dir") else "")
            got = dlg.values() if dlg.exec() else None
        if not got:
            return None
        folder, seed, sex = got
    how = window.resolve_unsaved_study() if hasattr(window, "resolve_unsaved_study") else "new"
    if how is None:  # the open study's unsaved changes: cancelled
        return None
    out = Path(folder)
    job = phantom_job(out, 0 if seed is None else int(seed), sex)

    def done(doc) -> None:
        doc.source_path = out
        if hasattr(window, "_add_recent"):
            window._add_recent(out)
        if how == "discard":
            window.discard_unsaved()
        window.set_document(doc)

    return window.run_job(job, done, "Cannot generate the phantom")
