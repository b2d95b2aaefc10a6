"""A dock showing the Python ``logging`` records of the ``intus`` loggers (``intus.engine``, ``intus.app``, ``intus.plugins``)
(thread-safe: records from worker threads are queued to the GUI thread)."""
from __future__ import annotations

import html
import logging

from PySide6.QtCore import QObject, Qt, Signal, Slot
from PySide6.QtWidgets import QDockWidget, QPlainTextEdit

LOGGERS = ("intus",)
_COLORS = {logging.ERROR: "#e04040", logging.WARNING: "#d08000", logging.INFO: "#c8c8c8",
           logging.DEBUG: "#808080"}


class _Bridge(QObject):
    record = Signal(int, str)


class QtLogHandler(logging.Handler):
    """A logging handler that forwards formatted records through a Qt signal."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.bridge = _Bridge()
        self.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s", "%H:%M:%S"))

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.bridge.record.emit(record.levelno, self.format(record))
        except RuntimeError:  # the panel is gone
            pass


class LogPanel(QDockWidget):
    """The log dock; :attr:`lines` keeps (level, text) of what it shows."""

    def __init__(self, parent=None, max_lines: int = 5000) -> None:
        super().__init__("Log", parent)
        self.setObjectName("log_panel")
        self.text = QPlainTextEdit(self)
        self.text.setReadOnly(True)
        self.text.setMaximumBlockCount(max_lines)
        self.text.setStyleSheet("QPlainTextEdit { background: #1e1f22; font-family: monospace; }")
        self.setWidget(self.text)
        self.lines: list[tuple[int, str]] = []
        self.handler = QtLogHandler()
        self.handler.bridge.record.connect(self._append, Qt.QueuedConnection)
        self._loggers: list[logging.Logger] = []
        for name in LOGGERS:
            lg = logging.getLogger(name)
            if lg.level == logging.NOTSET or lg.level > logging.INFO:
                lg.setLevel(logging.INFO)
            lg.addHandler(self.handler)
            self._loggers.append(lg)

    @Slot(int, str)
    def _append(self, level: int, text: str) -> None:
        self.lines.append((level, text))
        del self.lines[:-5000]
        color = _COLORS.get(level, "#e04040" if level > logging.ERROR else "#c8c8c8")
        weight = "bold" if level >= logging.ERROR else "normal"
        self.text.appendHtml(f'<span style="color:{color}; font-weight:{weight}">{html.escape(text)}</span>')

    def detach(self) -> None:
        """Stop receiving records (call before the window goes away)."""
        for lg in self._loggers:
            lg.removeHandler(self.handler)
        self._loggers.clear()
