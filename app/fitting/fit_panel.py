"""The body-fit dock: choose the fit (automatic / DXA / MRI / mesh and the study item), edit
its weights, run it as a job (status-bar progress, Cancel), read its metrics (a flagged fit
in red with the reason) and parameters, re-run with changed weights.

A finished fit is appended to ``study.fits``; its layers (:mod:`app.model.fitting.layers`: the body
mesh, outlined on the slice views and semi-transparent in 3-D, and for a DXA fit the
agreement map) join those of the earlier fits, side by side under their own names ("DXA body
fit 2"; only the newest agreement map stays shown). A body fitted in another position than a
scan it is drawn on (supine DXA, prone MRI) is flagged: a warning on its layer and in the log.
The weights form is filled from
:func:`app.model.fitting.weights.all_weight_specs` in a job the first time the dock is shown (it
imports torch).
"""
from __future__ import annotations

import logging
from typing import Any

from PySide6.QtCore import Qt, QTimer, Signal
from PySide6.QtGui import QBrush, QColor
from PySide6.QtWidgets import (QCheckBox, QComboBox, QDockWidget, QFormLayout, QGroupBox, QHBoxLayout,
                               QHeaderView, QLabel, QLineEdit, QPushButton, QScrollArea, QTableWidget,
                               QTableWidgetItem, QVBoxLayout, QWidget)

from intus.engine.jobs import Job

from ..model.fitting.layers import show_latest_agreement
from ..model.fitting.names import display_name
from ..model.fitting.weights import CHOICE_TEXT, WeightSpec, all_weight_specs, changed

log = logging.getLogger(__name__)

KINDS = (("Automatic", None), ("DXA silhouette", "dxa"), ("MRI skin", "mri"), ("Surface mesh", "mesh"))
FLAG_RED = QColor(210, 40, 40)


def _fmt(v: Any) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt(x) for x in v)
    return str(v)


class FitPanel(QDockWidget):
    """The fit dock of ``window`` (a :class:`~app.main_window.MainWindow`: ``doc``,
    ``run_job``, ``notify``). ``fitted(result)`` after a fit was added to the study."""

    fitted = Signal(object)

    def __init__(self, window, parent=None) -> None:
        super().__init__("Body fit", parent or window)
        self.setObjectName("fit_panel")
        self.main = window
        self.specs: dict[str, list[WeightSpec]] | None = None
        self.fields: dict[str, dict[str, QWidget]] = {}
        self.handle = None
        self.result = None
        self._loading = None
        self._doc = None
        self._kept: dict[str, dict[str, Any]] = {}  # form values of the kinds not shown

        body = QWidget()
        lay = QVBoxLayout(body)
        top = QFormLayout()
        self.kind_combo = QComboBox()
        for text, kind in KINDS:
            self.kind_combo.addItem(text, kind)
        self.kind_combo.setToolTip("which fit to run (automatic: a volume -> MRI, else the DXA scan, else a mesh)")
        self.item_combo = QComboBox()
        self.item_combo.setToolTip("the study item the body is fitted to")
        top.addRow("Fit", self.kind_combo)
        top.addRow("Input", self.item_combo)
        lay.addLayout(top)

        self.weights_box = QGroupBox("Weights and options")
        self.weights_form = QFormLayout(self.weights_box)
        self.weights_note = QLabel("loading the fit options…")
        self.weights_form.addRow(self.weights_note)
        scroll = QScrollArea()
        scroll.setWidgetResizable(True)
        scroll.setWidget(self.weights_box)
        lay.addWidget(scroll, 2)

        row = QHBoxLayout()
        self.run_button = QPushButton("Run fit")
        self.run_button.setToolTip("fit the body model with these weights (a job: progress in the status bar)")
        self.run_button.clicked.connect(lambda _c=False: self.run_fit())
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setEnabled(False)
        self.cancel_button.clicked.connect(lambda _c=False: self.cancel())
        self.defaults_button = QPushButton("Defaults")
        self.defaults_button.setToolTip("reset the weights of this fit to their defaults")
        self.defaults_button.clicked.connect(lambda _c=False: self.reset_weights())
        for b in (self.run_button, self.cancel_button, self.defaults_button):
            row.addWidget(b)
        lay.addLayout(row)
        self.status = QLabel("")
        self.status.setWordWrap(True)
        lay.addWidget(self.status)

        self.flag_label = QLabel("")
        self.flag_label.setWordWrap(True)
        self.flag_label.setStyleSheet("color: rgb(210, 40, 40); font-weight: bold;")
        self.flag_label.setVisible(False)
        lay.addWidget(self.flag_label)
        self.metrics_table = self._table(("Metric", "Value"))
        lay.addWidget(QLabel("Metrics"))
        lay.addWidget(self.metrics_table, 2)
        self.params_table = self._table(("Parameter", "Value"))
        lay.addWidget(QLabel("Parameters"))
        lay.addWidget(self.params_table, 2)
        self.setWidget(body)
        self.kind_combo.currentIndexChanged.connect(lambda _i: self._on_kind())
        self.visibilityChanged.connect(self._on_visibility)
        self._on_kind()

    @staticmethod
    def _table(headers: tuple[str, str]) -> QTableWidget:
        t = QTableWidget(0, 2)
        t.setHorizontalHeaderLabels(list(headers))
        t.horizontalHeader().setSectionResizeMode(0, QHeaderView.ResizeToContents)
        t.horizontalHeader().setSectionResizeMode(1, QHeaderView.Stretch)
        t.verticalHeader().setVisible(False)
        t.setEditTriggers(QTableWidget.NoEditTriggers)
        return t

    # -- document -----------------------------------------------------------------------------
    @property
    def study(self):
        return self.main.doc.study

    def set_document(self, doc) -> None:
        """Follow the window's new document (its items; its latest fit, if it has one)."""
        self._doc = doc
        self._on_kind()
        fits = getattr(doc.study, "fits", [])
        self.show_result(fits[-1] if fits else None)

    def resolved_kind(self) -> str | None:
        """The chosen kind, or for *Automatic* the one :func:`engine.fitting.run.input_kind`
        picks for the study (``None`` when it has nothing to fit)."""
        kind = self.kind_combo.currentData()
        if kind is not None:
            return kind
        from intus.engine.errors import IntusError
        from intus.engine.fitting.run import input_kind

        try:
            return input_kind(self.study)
        except IntusError:
            return None

    def _items(self, kind: str | None) -> list[str]:
        st = self.study
        if kind == "mri":
            return [im.name for im in st.images if not im.is_2d]
        if kind == "mesh":
            return [m.name for m in st.meshes]
        if kind == "dxa":
            return ["DXA scan"] if st.dxa is not None else []
        return []

    def _on_kind(self) -> None:
        kind = self.resolved_kind()
        self.item_combo.clear()
        items = self._items(kind)
        for name in items:
            self.item_combo.addItem(name)
        self.item_combo.setEnabled(kind in ("mri", "mesh") and len(items) > 1)
        if kind == "mesh" and items:  # as fit_input: the outermost surface by default
            st = self.study
            import numpy as np

            sizes = [float(np.linalg.norm(np.ptp(m.vertices, axis=0))) if len(m.vertices) else 0.0 for m in st.meshes]
            self.item_combo.setCurrentIndex(int(np.argmax(sizes)))
        self.run_button.setEnabled(bool(items) and self.handle is None)
        self.run_button.setToolTip("fit the body model with these weights" if items else
                                   "the study has nothing this fit can use")
        self._show_form(kind)

    # -- weights form -------------------------------------------------------------------------------
    def _on_visibility(self, visible: bool) -> None:
        if visible and self.specs is None:  # a dock behind another tab is "visible" too: check later
            QTimer.singleShot(50, self._load_if_shown)

    def _load_if_shown(self) -> None:
        if self.isVisible() and not self.visibleRegion().isEmpty():
            self.load_specs()

    def load_specs(self):
        """Load the weights of every fit kind in a job (once); returns its handle or None."""
        if self.specs is not None or self._loading is not None:
            return self._loading
        self._loading = self.main.run_job(Job("fit options", lambda p, c: all_weight_specs()),
                                          self._on_specs, "Cannot list the fit options")
        self._loading.ended.connect(lambda _h: setattr(self, "_loading", None))
        return self._loading

    def _on_specs(self, specs: dict[str, list[WeightSpec]]) -> None:
        self.specs = specs
        self._show_form(self.resolved_kind())

    def _show_form(self, kind: str | None) -> None:
        values = {k: {name: self._value_of(w) for name, w in f.items()} for k, f in self.fields.items()}
        while self.weights_form.rowCount():  # deletes the fields' widgets
            self.weights_form.removeRow(0)
        self.fields.clear()
        self.weights_note = None
        if kind is None:
            self.weights_form.addRow(QLabel("nothing to fit in this study"))
            return
        if self.specs is None:
            self.weights_note = QLabel("loading the fit options…")
            self.weights_form.addRow(self.weights_note)
            return
        kept = {**self._kept.get(kind, {}), **values.get(kind, {})}  # what the user typed before
        self._kept.update(values)
        self.fields[kind] = {}
        for spec in self.specs.get(kind, []):
            w = self._field(spec)
            self.fields[kind][spec.name] = w
            if spec.name in kept:
                self._set_value(spec, w, kept[spec.name])
            self.weights_form.addRow(display_name(spec.name), w)
            self.weights_form.labelForField(w).setToolTip(spec.name)  # the engine's key
        self.weights_box.setTitle(f"Weights and options ({kind})")

    @staticmethod
    def _field(spec: WeightSpec) -> QWidget:
        if spec.type == "bool":
            w: QWidget = QCheckBox()
            w.setChecked(bool(spec.default))
        elif spec.type == "choice":
            w = QComboBox()
            for c in spec.choices:
                w.addItem(CHOICE_TEXT.get(c, str(c)), c)
            w.setCurrentIndex(list(spec.choices).index(spec.default))
        else:
            w = QLineEdit(spec.text(spec.default))
            w.setPlaceholderText("(none)" if spec.type == "optional_float" else "")
        w.setToolTip(spec.tip or f"default {spec.text(spec.default) or 'none'}")
        w.setProperty("spec_name", spec.name)
        return w

    @staticmethod
    def _value_of(w: QWidget) -> Any:
        if isinstance(w, QCheckBox):
            return w.isChecked()
        if isinstance(w, QComboBox):
            return w.currentData()
        return w.text()  # parsed by the spec

    @staticmethod
    def _set_value(spec: WeightSpec, w: QWidget, value: Any) -> None:
        if isinstance(w, QCheckBox):
            w.setChecked(bool(value))
        elif isinstance(w, QComboBox):
            i = w.findData(value)
            w.setCurrentIndex(max(i, 0))
        elif isinstance(w, QLineEdit):
            w.setText(value if isinstance(value, str) else spec.text(value))

    def set_weight(self, name: str, value: Any, kind: str | None = None) -> None:
        """Set the form field ``name`` of ``kind`` (default: the chosen one) to ``value``."""
        kind = kind or self.resolved_kind()
        spec = next(s for s in (self.specs or {}).get(kind, []) if s.name == name)  # type: ignore[arg-type]
        self._set_value(spec, self.fields[kind][name], value)  # type: ignore[index]

    def weights(self, kind: str | None = None) -> dict[str, Any]:
        """The form's values that differ from the defaults (``ValueError`` for a bad number)."""
        kind = kind or self.resolved_kind()
        if self.specs is None or kind not in self.fields:
            return {}
        specs = self.specs.get(kind, [])
        values: dict[str, Any] = {}
        bad = []
        for spec in specs:
            w = self.fields[kind][spec.name]
            v = self._value_of(w)
            if isinstance(w, QLineEdit):
                try:
                    v = spec.parse(v)
                    w.setStyleSheet("")
                except ValueError as e:
                    w.setStyleSheet("background: rgb(255, 210, 210);")
                    bad.append(str(e))
                    continue
            values[spec.name] = v
        if bad:
            raise ValueError("; ".join(bad))
        return changed(specs, values)

    def reset_weights(self) -> None:
        kind = self.resolved_kind()
        for spec in (self.specs or {}).get(kind or "", []):
            w = self.fields.get(kind or "", {}).get(spec.name)
            if w is not None:
                self._set_value(spec, w, spec.default)
                w.setStyleSheet("")

    # -- running --------------------------------------------------------------------------------------
    def run_fit(self):
        """Run the chosen fit with the form's weights as a job; returns its handle (or None)."""
        from intus.engine.errors import InputError

        from .jobs import fit_study_job

        if self.handle is not None:
            return None
        kind = self.resolved_kind()
        items = self._items(kind)
        if kind is None or not items:
            self.main.notify("Cannot fit", "the study has no DXA scan, 3-D volume or mesh to fit a body to", "warning")
            return None
        try:
            weights = self.weights(kind)
        except ValueError as e:
            self.main.report_error("Cannot fit", InputError(str(e)))
            return None
        item = self.item_combo.currentText() if kind in ("mri", "mesh") else None
        image = next((im for im in self.main.doc.study.images if im.name == item), None) if kind == "mri" else None
        if getattr(image, "rgb", False) and "channel" not in weights:  # a colour volume: which grayscale
            from .. import dialogs

            ch = dialogs.ask_channel(self.main, image.name, "The MRI body fit")
            if ch is None:
                return None
            weights["channel"] = ch
        job = fit_study_job(self.main.doc.study, kind, item, weights)
        self.status.setText(f"{job.name}…")
        self.handle = self.main.run_layer_job(job.name, job.fn, f"{job.name} failed",
                                              on_added=lambda result, layers: self._on_fitted(result, layers))
        self.handle.progress.connect(self._on_progress)
        self.handle.ended.connect(self._on_ended)
        self.run_button.setEnabled(False)
        self.cancel_button.setEnabled(True)
        return self.handle

    def cancel(self) -> None:
        if self.handle is not None:
            self.handle.cancel()

    def _on_progress(self, fraction: float, message: str) -> None:
        self.status.setText(f"{int(round(fraction * 100))} %  {message}")

    def _on_ended(self, handle) -> None:
        if handle is not self.handle:
            return
        self.handle = None
        self.cancel_button.setEnabled(False)
        self.run_button.setEnabled(bool(self._items(self.resolved_kind())))
        if handle.state == "cancelled":
            self.status.setText("cancelled")
        elif handle.state == "failed":
            self.status.setText(f"failed: {handle.error}")

    def _on_fitted(self, result, layers=()) -> None:
        """The fit's layers were added beside the earlier fits' (:meth:`MainWindow.run_layer_job`):
        keep the fit in the study, show its numbers, say where its posture differs from a scan's."""
        self.main.doc.study.fits.append(result)
        show_latest_agreement(self.main.doc.layers)
        for layer in layers:
            for warning in getattr(layer, "frame_warnings", []):
                log.warning("%s", warning)
        self.main.tabs.setTabVisible(0, True)  # the 3-D view shows the body
        m = result.metrics
        head = ", ".join(f"{k} {_fmt(m[k])}" for k in ("iou", "mean_mm", "p95_mm", "volume_diff_pct") if k in m)
        log.info("%s: %s%s", result.name, head, f" — flagged: {result.reason}" if result.flagged else "")
        self.status.setText(f"done: {head}")
        self.show_result(result)
        self.fitted.emit(result)

    # -- results ------------------------------------------------------------------------------------------
    def show_result(self, result) -> None:
        """Fill the metrics and parameters tables from ``result`` (or clear them)."""
        self.result = result
        self.run_button.setText("Re-run fit" if result is not None else "Run fit")
        for t in (self.metrics_table, self.params_table):
            t.setRowCount(0)
        self.flag_label.setVisible(False)
        if result is None:
            return
        m = dict(result.metrics)
        shape = m.pop("shape", None) or dict(getattr(result, "shape", {}) or {})
        flagged = bool(m.get("flagged"))
        rows = [(k, v) for k, v in m.items() if not isinstance(v, dict)]
        self._fill(self.metrics_table, rows, red=flagged)
        if flagged:
            self.flag_label.setText(f"Flagged: {m.get('reason') or 'the fit is unreliable'}")
            self.flag_label.setVisible(True)
        params = [(f"shape: {k}", v) for k, v in shape.items()]
        params += [(f"input: {k}", v) for k, v in (result.source or {}).items() if not isinstance(v, dict)]
        params += [(f"weight: {k}", v) for k, v in (result.source or {}).get("weights", {}).items()]
        self._fill(self.params_table, params)

    @staticmethod
    def row_title(key: str) -> str:
        """What a metrics / parameters row shows for ``key`` (``"weight: lr_shape"`` ->
        ``"Shape learning rate"``, ``"mean_mm"`` -> ``"Mean surface distance (mm)"``)."""
        head, sep, name = key.partition(": ")
        if not sep:
            return display_name(key)
        if head == "weight":
            return display_name(name)
        return f"{head.capitalize()}: {name if head == 'shape' else display_name(name)}"

    @staticmethod
    def _fill(table: QTableWidget, rows: list[tuple[str, Any]], red: bool = False) -> None:
        table.setRowCount(len(rows))
        for r, (k, v) in enumerate(rows):
            a, b = QTableWidgetItem(FitPanel.row_title(str(k))), QTableWidgetItem(_fmt(v))
            a.setData(Qt.UserRole, str(k))  # the engine's key
            a.setToolTip(str(k))
            if red and k in ("flagged", "reason"):
                for it in (a, b):
                    it.setForeground(QBrush(FLAG_RED))
            elif red:
                b.setForeground(QBrush(FLAG_RED))
            table.setItem(r, 0, a)
            table.setItem(r, 1, b)

    def metric_rows(self) -> dict[str, str]:
        """The metrics table as ``{metric key: shown value}`` (tests, copy)."""
        t = self.metrics_table
        return {t.item(r, 0).data(Qt.UserRole): t.item(r, 1).text() for r in range(t.rowCount())}

    def param_rows(self) -> dict[str, str]:
        """The parameters table as ``{"shape: k" / "input: k" / "weight: k": shown value}``."""
        t = self.params_table
        return {t.item(r, 0).data(Qt.UserRole): t.item(r, 1).text() for r in range(t.rowCount())}
