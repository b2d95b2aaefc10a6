"""The predictor door of the GUI: the Predictors menu, each predictor's settings dialog and
the choice of its inputs, built from what a predictor declares
(:mod:`engine.predictors`: ``inputs``, ``settings``) and nothing else. No predictor is
known here by name.

Setting values are kept in the window's ``QSettings`` under ``predictors/<name>/<key>``; a
file setting is checked by its validator (in a job) when it is chosen and stays as it was
when the check fails (the error names the file). Which study item goes to an input is asked
in the settings dialog when the study has several (the default: the latest fit, the first
volume, mesh...).
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from PySide6.QtCore import QObject, Signal
from PySide6.QtWidgets import (QCheckBox, QComboBox, QDialog, QDialogButtonBox, QDoubleSpinBox, QFileDialog,
                               QFormLayout, QHBoxLayout, QLabel, QPushButton, QVBoxLayout, QWidget)

from intus.engine.errors import IntusError
from intus.engine.jobs import Job
from intus.engine.predictors import (BoolSetting, ChoiceSetting, FileSetting, NumberSetting, Setting,
                                     input_specs, settings_of)

from .model.document import input_candidates

log = logging.getLogger(__name__)

#: the ``QSettings`` group of predictor settings
GROUP = "predictors"


def settings_key(name: str, key: str) -> str:
    return f"{GROUP}/{name}/{key}"


class PredictorDoor(QObject):
    """Everything the main window does with predictors. ``changed(name)`` after a setting of
    predictor ``name`` changed."""

    changed = Signal(str)

    def __init__(self, window: Any) -> None:
        super().__init__(window)
        self.window = window
        self.dialogs: dict[str, SettingsDialog] = {}
        self.picks: dict[str, dict[str, str]] = {}  # predictor -> input key -> chosen item label

    # -- settings ----------------------------------------------------------------------------------
    def value(self, pred: Any, setting: Setting) -> Any:
        """The stored value (parsed), or the setting's default."""
        raw = self.window.settings.value(settings_key(pred.name, setting.key), None)
        if raw in (None, ""):
            return setting.default
        try:
            return setting.parse(raw)
        except (TypeError, ValueError):
            return setting.default

    def values(self, pred: Any) -> dict[str, Any]:
        return {s.key: self.value(pred, s) for s in settings_of(pred)}

    def store(self, pred: Any, setting: Setting, value: Any) -> None:
        """Keep ``value`` (``None``: back to the default)."""
        k = settings_key(pred.name, setting.key)
        if value is None:
            self.window.settings.remove(k)
        else:
            self.window.settings.setValue(k, str(value) if isinstance(value, Path) else value)
        self.window.settings.sync()
        log.info("%s: %s", pred.name, setting.describe(self.value(pred, setting)))
        self.changed.emit(pred.name)

    def describe(self, pred: Any) -> str:
        """One line per setting: its label and value (files by name, "(missing)" when gone)."""
        return "; ".join(s.describe(self.value(pred, s)) for s in settings_of(pred))

    def choose_file(self, pred: Any, setting: FileSetting, path: str | Path | None = None):
        """Check ``path`` (asked with a file dialog when ``None``) with the setting's validator
        in a job and keep it when it passes; otherwise an error names the file and the value
        stays. Returns the job's handle (``None`` when the dialog was cancelled)."""
        if path is None:
            old = self.value(pred, setting)
            start = str(old.parent) if old is not None and old.parent.is_dir() else self.window._last_dir()
            path, _ = QFileDialog.getOpenFileName(self.window, setting.label, start, setting.filter)
            if not path:
                self.changed.emit(pred.name)
                return None
        p = Path(path).expanduser().absolute()

        def fn(progress, cancel):
            progress(0.1, f"reading {p.name}")
            warning = setting.validate(p)
            progress(1.0, f"{p.name} checked")
            return warning

        def accept(warning: str | None) -> None:
            self.store(pred, setting, p)
            if warning:
                log.warning(warning)
                self.window.notify(setting.label, warning, "warning")
            else:
                self.window.statusBar().showMessage(f"{pred.name}: {setting.describe(p)}", 6000)

        handle = self.window.run_job(Job(f"check {setting.label}", fn), accept, f"{setting.label} not used")
        handle.ended.connect(lambda _h: self.changed.emit(pred.name))
        return handle

    def set_value(self, pred: Any, setting: Setting, value: Any) -> bool:
        """Check and keep a (non-file) value; an error says what is wrong and keeps the old one."""
        try:
            checked = setting.check(value)
        except IntusError as e:
            self.window.report_error(f"{setting.label} not used", e)
            self.changed.emit(pred.name)
            return False
        self.store(pred, setting, checked)
        return True

    # -- inputs ------------------------------------------------------------------------------------
    def candidates(self, pred: Any) -> dict[str, list[tuple[str, Any]]]:
        """Input key -> the study's items that can be it (:func:`app.model.document.input_candidates`)."""
        study = self.window.doc.study
        return {i.key: input_candidates(study, i.kind) for i in input_specs(pred)}

    def missing(self, pred: Any) -> list[str]:
        """The required inputs the study lacks, in words."""
        cands = self.candidates(pred)
        return [i.key for i in input_specs(pred) if not i.optional and not cands[i.key]]

    def inputs(self, pred: Any) -> dict[str, Any]:
        """The input values: for each input the item picked in the settings dialog, else the
        default (first) candidate."""
        out = {}
        for key, found in self.candidates(pred).items():
            if not found:
                continue
            want = self.picks.get(pred.name, {}).get(key)
            out[key] = next((v for label, v in found if label == want), found[0][1])
        return out

    def has_dialog(self, pred: Any) -> bool:
        return bool(settings_of(pred)) or any(len(c) > 1 for c in self.candidates(pred).values())

    # -- the menu ------------------------------------------------------------------------------------
    def fill_menu(self, menu: Any, registry: Any) -> None:
        """One action per predictor (disabled, saying what is missing, when the study lacks an
        input; its tip lists the settings), then a "settings…" action for each predictor
        with settings or a choice of inputs; predictors that failed to load, disabled."""
        menu.clear()
        settings_actions = []
        for name in registry.names():
            pred = registry.get(name)
            title = getattr(pred, "title", "") or name
            a = menu.addAction(title)
            a.setData(name)
            missing = self.missing(pred)
            a.setEnabled(not missing)
            keys = [i.key for i in input_specs(pred)]
            tip = f"needs {', '.join(missing)}" if missing else f"{name}: {', '.join(keys)} -> {', '.join(pred.outputs)}"
            if settings_of(pred):
                tip += f" ({self.describe(pred)})"
            a.setToolTip(tip)
            a.setStatusTip(tip)
            a.triggered.connect(lambda _c=False, n=name: self.window.run_predictor(n))
            if self.has_dialog(pred):
                settings_actions.append((name, title))
        for name, err in getattr(registry, "errors", {}).items():
            a = menu.addAction(f"{name} (failed to load)")
            a.setEnabled(False)
            a.setToolTip(err)
        if menu.isEmpty():
            menu.addAction("(no predictors installed)").setEnabled(False)
        if settings_actions:
            menu.addSeparator()
        for name, title in settings_actions:
            a = menu.addAction(f"{title} settings…")
            a.setData(f"{name}/settings")
            a.triggered.connect(lambda _c=False, n=name: self.open_dialog(n))

    def open_dialog(self, name: str) -> "SettingsDialog":
        """The (non-modal) settings dialog of predictor ``name``, shown."""
        pred = self.window.registry.get(name)
        dlg = self.dialogs.get(name)
        if dlg is None or dlg.pred is not pred:
            dlg = self.dialogs[name] = SettingsDialog(self, pred, self.window)
        dlg.refresh()
        dlg.show()
        dlg.raise_()
        return dlg


class SettingsDialog(QDialog):
    """A predictor's settings and input choices, one row each, built from its declarations.
    Every change is checked and kept at once (``QSettings``); ``widgets[key]`` is the row's
    editor, ``choose_buttons`` / ``clear_buttons`` those of file settings,
    ``input_combos[key]`` the choice of an input the study has several of."""

    def __init__(self, door: PredictorDoor, pred: Any, parent: Any = None) -> None:
        super().__init__(parent)
        self.door, self.pred = door, pred
        self.setWindowTitle(f"{getattr(pred, 'title', '') or pred.name} — settings")
        self.setModal(False)
        lay = QVBoxLayout(self)
        self.form = QFormLayout()
        lay.addLayout(self.form)
        self.widgets: dict[str, QWidget] = {}
        self.choose_buttons: dict[str, QPushButton] = {}
        self.clear_buttons: dict[str, QPushButton] = {}
        self.input_combos: dict[str, QComboBox] = {}
        self._filling = False
        for spec in input_specs(pred):
            combo = QComboBox(self)
            combo.setToolTip(spec.help or f"which {spec.label} the predictor gets")
            combo.currentTextChanged.connect(lambda text, k=spec.key: self._pick(k, text))
            self.input_combos[spec.key] = combo
            self.form.addRow(spec.label[:1].upper() + spec.label[1:], combo)
        for s in settings_of(pred):
            self.form.addRow(s.label, self._editor(s))
        buttons = QDialogButtonBox(QDialogButtonBox.Close, self)
        buttons.rejected.connect(self.close)
        lay.addWidget(buttons)
        door.changed.connect(lambda n: self.refresh() if n == pred.name else None)

    def _editor(self, s: Setting) -> QWidget:
        if isinstance(s, FileSetting):
            row = QWidget(self)
            h = QHBoxLayout(row)
            h.setContentsMargins(0, 0, 0, 0)
            label = QLabel(row)
            choose = QPushButton("Choose…", row)
            clear = QPushButton("Clear", row)
            choose.clicked.connect(lambda _c=False: self.door.choose_file(self.pred, s))
            clear.clicked.connect(lambda _c=False: self.door.store(self.pred, s, None))
            clear.setToolTip(f"no file: {s.empty}")
            for w in (label, choose, clear):
                h.addWidget(w)
            h.setStretch(0, 1)
            self.widgets[s.key], self.choose_buttons[s.key], self.clear_buttons[s.key] = label, choose, clear
        elif isinstance(s, ChoiceSetting):
            w = QComboBox(self)
            for value, text in s.choices:
                w.addItem(text, value)
            w.currentIndexChanged.connect(lambda i, w=w: self._set(s, w.itemData(i)))
            self.widgets[s.key] = w
        elif isinstance(s, NumberSetting):
            w = QDoubleSpinBox(self)
            w.setDecimals(0 if s.integer else s.decimals)
            w.setRange(max(s.minimum, -1e12), min(s.maximum, 1e12))
            if s.unit:
                w.setSuffix(f" {s.unit}")
            w.editingFinished.connect(lambda w=w: self._set(s, w.value()))
            self.widgets[s.key] = w
        elif isinstance(s, BoolSetting):
            w = QCheckBox(self)
            w.toggled.connect(lambda on: self._set(s, on))
            self.widgets[s.key] = w
        else:
            w = QLabel(f"({type(s).__name__} cannot be edited here)", self)
            self.widgets[s.key] = w
        self.widgets[s.key].setToolTip(s.help)
        return self.widgets[s.key].parentWidget() if isinstance(s, FileSetting) else self.widgets[s.key]

    def _set(self, s: Setting, value: Any) -> None:
        if not self._filling and value != self.door.value(self.pred, s):
            self.door.set_value(self.pred, s, value)

    def _pick(self, key: str, text: str) -> None:
        if not self._filling and text:
            self.door.picks.setdefault(self.pred.name, {})[key] = text

    def refresh(self) -> None:
        """Show the stored values and the study's current candidates."""
        self._filling = True
        try:
            cands = self.door.candidates(self.pred)
            for key, combo in self.input_combos.items():
                combo.clear()
                labels = [label for label, _ in cands[key]]
                combo.addItems(labels or ["(none in the study)"])
                combo.setEnabled(len(labels) > 1)
                want = self.door.picks.get(self.pred.name, {}).get(key)
                if want in labels:
                    combo.setCurrentIndex(labels.index(want))
            for s in settings_of(self.pred):
                v = self.door.value(self.pred, s)
                w = self.widgets[s.key]
                if isinstance(s, FileSetting):
                    w.setText(s.describe(v).split(": ", 1)[-1])
                    w.setToolTip(str(v) if v is not None else f"no file: {s.empty}")
                    self.clear_buttons[s.key].setEnabled(v is not None)
                elif isinstance(s, ChoiceSetting):
                    i = w.findData(v)
                    w.setCurrentIndex(max(i, 0))
                elif isinstance(s, NumberSetting):
                    w.setValue(float(v))
                elif isinstance(s, BoolSetting):
                    w.setChecked(bool(v))
        finally:
            self._filling = False
