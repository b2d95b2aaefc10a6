"""Predictors > SKEL model file…: the user's published SKEL pickle (``skel_male.pkl`` /
``skel_female.pkl``; licensed, never shipped), kept in the window's ``QSettings`` under
:data:`SETTING` and handed to the ``skel`` predictor as ``inputs["skel_model"]``. Without
it the predictor runs Intus's own BSM skeleton. Checking the file is the plugin's
(:func:`plugins.skel.published.validate_pickle`); running it needs the optional
``body-models`` package."""
from __future__ import annotations

import importlib.util
import logging
from pathlib import Path
from typing import Any

from PySide6.QtCore import QObject, Signal
from PySide6.QtGui import QAction
from PySide6.QtWidgets import QFileDialog

from intus.engine.errors import InputError, ModelError
from intus.engine.jobs import Job

log = logging.getLogger(__name__)

#: settings key of the published SKEL pickle (absolute path; absent: the Intus skeleton)
SETTING = "predictors/skel_model"
#: the predictor that reads it, and the input it goes to
PREDICTOR = "skel"
INPUT = "skel_model"
FILE_FILTER = "SKEL model (*.pkl);;All files (*)"
MENU_PATH = "Predictors > SKEL model file…"


def install_hint() -> str:
    from intus.plugins.skel.published import INSTALL_HINT

    return INSTALL_HINT


def body_models_available() -> bool:
    """Whether the ``body-models`` package (needed to *run* a published SKEL) is installed."""
    return importlib.util.find_spec("body_models") is not None


class SkelModelChoice(QObject):
    """The two menu actions (:attr:`act_choose`, :attr:`act_intus`) and the setting behind
    them. ``changed(path or None)`` after the choice changed."""

    changed = Signal(object)

    def __init__(self, window: Any) -> None:
        super().__init__(window)
        self.window = window
        self.act_choose = QAction("SKEL model file…", window, checkable=True)
        self.act_choose.triggered.connect(lambda _c=False: self.choose())
        self.act_intus = QAction("Use Intus skeleton (clear SKEL file)", window, checkable=True)
        self.act_intus.triggered.connect(lambda _c=False: self.clear())
        self.sync()

    # -- the setting ----------------------------------------------------------------------------
    def path(self) -> Path | None:
        """The published SKEL pickle chosen, or ``None`` (the Intus skeleton)."""
        v = self.window.settings.value(SETTING, "")
        return Path(str(v)) if v else None

    def describe(self) -> str:
        p = self.path()
        if p is None:
            return "skeleton: Intus BSM"
        return f"skeleton: published SKEL {p.name}" + ("" if p.is_file() else " (file missing)")

    def sync(self) -> None:
        """Action texts, checked states and tips from the setting."""
        p = self.path()
        self.act_choose.setChecked(p is not None)
        self.act_intus.setChecked(p is None)
        if p is None:
            self.act_choose.setText("SKEL model file…")
            tip = "Choose a published SKEL pickle (skel_male.pkl / skel_female.pkl) for the skel predictor"
        else:
            missing = not p.is_file()
            self.act_choose.setText(f"SKEL model file: {p.name}{' (missing)' if missing else ''}…")
            tip = (f"The skel predictor runs the published SKEL of {p}"
                   + (" (the file is missing: choose it again)" if missing else "") + "; choose another file")
        self.act_choose.setStatusTip(tip)
        self.act_choose.setToolTip(tip)
        itip = "The skel predictor runs Intus's own BSM skeleton" + ("" if p is None else f" instead of {p.name}")
        self.act_intus.setStatusTip(itip)
        self.act_intus.setToolTip(itip)

    # -- choosing and clearing -------------------------------------------------------------------
    def ask_path(self) -> str | None:
        p = self.path()
        start = str(p.parent) if p is not None and p.parent.is_dir() else self.window._last_dir()
        path, _ = QFileDialog.getOpenFileName(
            self.window, "Published SKEL model (skel_male.pkl / skel_female.pkl)", start, FILE_FILTER)
        return path or None

    def choose(self, path: str | Path | None = None):
        """Check ``path`` (asked with a file dialog when ``None``) in a job and, when it is a
        SKEL pickle, store it; otherwise an error names the file and the setting stays.
        Returns the job's handle (``None`` when the dialog was cancelled)."""
        if path is None:
            path = self.ask_path()
            if path is None:
                self.sync()
                return None
        p = Path(path).expanduser().absolute()

        def fn(progress, cancel):
            from intus.plugins.skel.published import validate_pickle

            progress(0.1, f"reading {p.name}")
            validate_pickle(p)
            progress(1.0, f"{p.name} is a SKEL model")
            return p

        handle = self.window.run_job(Job("check SKEL model", fn), self._accept, "SKEL model file not used")
        handle.ended.connect(lambda _h: self.sync())
        return handle

    def _accept(self, p: Path) -> None:
        self.window.settings.setValue(SETTING, str(p))
        self.window.settings.sync()
        self.sync()
        log.info("skel predictor: published SKEL model %s", p)
        if body_models_available():
            self.window.statusBar().showMessage(f"skel predictor: published SKEL model {p.name}", 6000)
        else:
            msg = (f"{p.name} is set as the SKEL model, but running it needs the body-models package: "
                   f"{install_hint()}")
            log.warning(msg)
            self.window.notify("SKEL model file", msg, "warning")
        self.changed.emit(p)

    def clear(self) -> None:
        """Back to the Intus skeleton."""
        had = self.path()
        self.window.settings.remove(SETTING)
        self.window.settings.sync()
        self.sync()
        if had is not None:
            log.info("skel predictor: Intus skeleton (SKEL model file %s no longer used)", had)
        self.window.statusBar().showMessage("skel predictor: Intus skeleton", 6000)
        self.changed.emit(None)

    # -- running ---------------------------------------------------------------------------------
    def inputs_for(self, name: str) -> dict[str, Any]:
        """Extra inputs of predictor ``name``: ``{"skel_model": path}`` for ``skel`` when a
        file is set. ``InputError`` when it vanished, ``ModelError`` when body-models is
        missing (both say what to do)."""
        p = self.path()
        if name != PREDICTOR or p is None:
            return {}
        if not p.is_file():
            self.sync()
            raise InputError(f"the SKEL model file is missing; choose it again ({MENU_PATH}) "
                             "or use the Intus skeleton", p)
        if not body_models_available():
            raise ModelError(f"running the published SKEL ({p.name}) needs the body-models package: "
                             f"{install_hint()}; or choose Predictors > Use Intus skeleton")
        return {INPUT: str(p)}
