"""Starting the GUI: ``run_gui(path)`` (called by ``intus gui [PATH]``).

Only Qt, VTK rendering and the light parts of ``engine`` are imported on the way to a
visible window; torch and the predictors load when a job needs them.
"""
from __future__ import annotations

import os
import sys

NO_DISPLAY_MESSAGE = "intus gui: no display: set DISPLAY or run under xvfb-run -a make run\n"
_HEADLESS_PLATFORMS = ("offscreen", "minimal", "vnc", "eglfs", "linuxfb")


def has_display(environ=None) -> bool:
    """Whether a window can be shown: always on macOS/Windows; on Linux and other X11
    systems ``DISPLAY`` or ``WAYLAND_DISPLAY`` must be set, unless ``QT_QPA_PLATFORM``
    names a platform that needs no display server."""
    env = os.environ if environ is None else environ
    if sys.platform.startswith(("win", "darwin")):
        return True
    if env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"):
        return True
    platform = env.get("QT_QPA_PLATFORM", "").split(":")[0].strip().lower()
    return platform in _HEADLESS_PLATFORMS


def create_application(argv: list[str] | None = None):
    """The ``QApplication`` (the existing one when there is one)."""
    from PySide6.QtWidgets import QApplication

    app = QApplication.instance()
    if app is None:
        app = QApplication(list(argv) if argv is not None else sys.argv[:1])
    app.setApplicationName("Intus")
    app.setOrganizationName("Intus")
    return app


def create_main_window(path: str | None = None, **kwargs):
    """The main window, shown; ``path`` is opened (as a job) once the event loop runs."""
    from PySide6.QtCore import QTimer

    from .main_window import MainWindow

    win = MainWindow(**kwargs)
    win.show()
    if path:
        QTimer.singleShot(0, lambda: win.open_path(path))
    return win


def run_gui(path: str | None = None) -> int:
    """Create the application and the main window, open ``path`` if given, run the event
    loop. Returns the exit code (2 when there is no display)."""
    if not has_display():
        sys.stderr.write(NO_DISPLAY_MESSAGE)
        return 2
    if path and not os.path.exists(path):
        sys.stderr.write(f"intus gui: error: {path}: no such file or folder\n")
        return 2
    app = create_application()
    win = create_main_window(path)  # noqa: F841  (kept alive by this frame)
    return int(app.exec())


def smoke_gui(path: str, timeout_s: float = 120.0) -> int:
    """Open ``path`` in the workbench, wait until it is shown, quit: 0 when it opened, 1 when
    opening failed, 3 on timeout (``intus gui PATH --smoke-test``: packaging/smoke.sh checks a
    built application with it)."""
    if not has_display():
        sys.stderr.write(NO_DISPLAY_MESSAGE)
        return 2
    from PySide6.QtCore import QTimer

    from .main_window import MainWindow

    app = create_application()
    win = MainWindow()
    win.show()
    code = {"rc": 3}

    def ended(handle) -> None:  # type: ignore[no-untyped-def]
        if handle.state == "finished":
            code["rc"] = 0
            sys.stderr.write(f"intus gui: smoke test: opened {path}\n")
        else:
            code["rc"] = 1
            sys.stderr.write(f"intus gui: smoke test: cannot open {path}: {handle.error}\n")
        QTimer.singleShot(200, app.quit)  # let the document's layers render once

    def start() -> None:
        handle = win.open_path(path)
        if handle is None:
            code["rc"] = 1
            app.quit()
        else:
            handle.ended.connect(ended)

    QTimer.singleShot(0, start)
    QTimer.singleShot(int(timeout_s * 1000), app.quit)
    app.exec()
    win.close()
    return code["rc"]
