"""`intus fit` writes the fitted body's landmarks beside the fit (landmarks.json and .csv):
the same files, point for point, as the GUI's Export landmarks of that fit."""
from __future__ import annotations

import numpy as np

from intus.app import cli
from intus.engine.skeleton.export import read_points

SHAPE = {"gender": 0.3, "height": 0.6, "weight": 0.4}


def test_fit_landmarks_files_match_the_gui_export(window, qtbot, tmp_path, anny_point_fit, volume_study):
    from intus.app import exports
    from intus.app.model.fitting.layers import fit_layers

    fit = anny_point_fit(SHAPE)
    folder = tmp_path / "fit"
    fit.save(folder)
    written = cli._write_fit_landmarks(fit, folder)
    assert written == [str(folder / "landmarks.json"), str(folder / "landmarks.csv")]
    win = window
    win.set_study(volume_study)
    body = fit_layers(fit, win.doc.study)[0]
    gui = tmp_path / "gui_landmarks.json"
    assert exports.export_landmarks(win, body, gui) is not None
    qtbot.waitUntil(lambda: not win.runner.active and gui.exists(), timeout=30000)
    want = read_points(gui)
    assert len(want) >= 10 and "pelvis" in want
    for p in written:
        got = read_points(p)
        assert list(got) == list(want)
        assert all(np.allclose(got[k], want[k], atol=1e-3) for k in want)
    assert (folder / "landmarks.json").read_text() == gui.read_text()  # byte for byte


def test_a_fit_without_landmarks_writes_none_and_says_so(tmp_path, capsys, anny_point_fit):
    fit = anny_point_fit(SHAPE)
    fit.fit.joints = np.zeros((3, 3))  # not the body model's joints
    assert cli._write_fit_landmarks(fit, tmp_path) == []
    assert "no landmarks file" in capsys.readouterr().err and not list(tmp_path.iterdir())
