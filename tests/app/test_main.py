import subprocess
import sys
from pathlib import Path

from intus.app.main import has_display, run_gui

ROOT = Path(__file__).resolve().parents[2]


def test_has_display_rules():
    if sys.platform.startswith(("win", "darwin")):
        return
    assert not has_display({})
    assert has_display({"DISPLAY": ":0"}) and has_display({"WAYLAND_DISPLAY": "wayland-0"})
    assert has_display({"QT_QPA_PLATFORM": "offscreen"})
    assert not has_display({"QT_QPA_PLATFORM": "xcb"})


def test_run_gui_without_a_display_explains_and_returns_2(monkeypatch, capsys):
    if sys.platform.startswith(("win", "darwin")):
        return
    for k in ("DISPLAY", "WAYLAND_DISPLAY", "QT_QPA_PLATFORM"):
        monkeypatch.delenv(k, raising=False)
    assert run_gui(None) == 2
    err = capsys.readouterr().err
    assert "no display" in err and "xvfb-run -a make run" in err


def test_the_gui_start_up_path_does_not_import_torch():
    code = ("import sys; import app.main, app.main_window; "
            "print('torch' in sys.modules, 'skimage' in sys.modules, 'anny' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "False", "False"]
