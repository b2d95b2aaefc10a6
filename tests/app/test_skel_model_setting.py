"""The skel predictor's "SKEL model file" setting through the generic predictor door
(Predictors > … settings…): choosing, checking, clearing the published SKEL pickle, and the
skel predictor run from the app with it (a stand-in pickle of the real structure). Nothing
here is special to skel in app/: the dialog is built from the predictor's declarations."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from intus.engine.predictors import Registry
from intus.engine.study import Study
from intus.plugins.skel import SkelPredictor
from intus.plugins.skel.predictor import MODEL_FILE

KEY = "predictors/skel/model_file"  # the QSettings key: predictor name / setting key

def _standin_module():
    """tests/plugins/skel/skel_standin.py, loaded by path (test folders are separate packages)."""
    import importlib.util
    import sys

    src = Path(__file__).resolve().parents[1] / "plugins" / "skel" / "skel_standin.py"
    spec = importlib.util.spec_from_file_location("intus_test_skel_standin", src)
    if spec.name not in sys.modules:
        mod = sys.modules[spec.name] = importlib.util.module_from_spec(spec)  # its dataclasses look it up
        spec.loader.exec_module(mod)
    return sys.modules[spec.name]


def write_skel_pickle(path: Path, seed: int = 0, drop=()) -> Path:
    """A stand-in for skel_male.pkl (SKEL's keys and array layouts): a small tetrahedron of
    skin and a larger one of bone per joint (large enough to be seen in the 3-D view)."""
    _standin_module().write_tetra_standin(path, np.random.default_rng(seed), drop, bone_size=4.0, bone_offset_m=(0, 0, 0))
    return path


class SpySkel(SkelPredictor):
    """The real skel predictor, recording its inputs and settings; the Intus (Anny) path is
    not run."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[dict] = []

    def predict(self, inputs, settings, progress, cancel):
        self.seen.append({"inputs": dict(inputs), "settings": dict(settings)})
        if settings.get("model_file") is not None:
            return super().predict(inputs, settings, progress, cancel)
        return {"bone_meshes": [], "model_file": None}


def fitted_study() -> Study:
    """No images, a fitted body (all the skel predictor asks for)."""
    return Study(name="fitted", provenance={"fitted_body": {"model": "anny", "shape": {"height": 0.5}}})


@pytest.fixture
def skel_window(window):
    window._registry = Registry(predictors={"skel": SpySkel()})
    window.set_study(fitted_study())
    return window


@pytest.fixture
def dialog(monkeypatch):
    """QFileDialog.getOpenFileName answering the paths put in ``answers``; the calls are kept."""
    from PySide6.QtWidgets import QFileDialog

    state = {"answers": [], "calls": []}

    def fake(parent, caption, start, filters, *a, **k):
        state["calls"].append((caption, start, filters))
        return (str(state["answers"].pop(0)) if state["answers"] else "", "")

    monkeypatch.setattr(QFileDialog, "getOpenFileName", fake)
    return state


def settings_dialog(window):
    """Predictors > Biomechanical skeleton … settings…, opened from the menu."""
    window.predictor_actions()["skel/settings"].trigger()
    dlg = window.predictor_door.dialogs["skel"]
    assert dlg.isVisible()
    return dlg


def chosen(window):
    return window.predictor_door.value(window.registry.get("skel"), MODEL_FILE)


def choose(window, qtbot, dialog, path):
    dialog["answers"].append(path)
    n = len(window.runner.history)
    settings_dialog(window).choose_buttons["model_file"].click()
    qtbot.waitUntil(lambda: len(window.runner.history) > n and not window.runner.busy, timeout=10000)
    qtbot.wait(1)


def test_the_menu_shows_the_choice_and_a_valid_file_is_stored(skel_window, qtbot, dialog, tmp_path):
    w = skel_window
    dlg = settings_dialog(w)
    assert dlg.widgets["model_file"].text() == "Intus BSM skeleton" and not dlg.clear_buttons["model_file"].isEnabled()
    assert "Intus BSM" in w.predictor_actions()["skel"].toolTip()
    good = write_skel_pickle(tmp_path / "skel_male.pkl")
    choose(w, qtbot, dialog, good)
    assert "*.pkl" in dialog["calls"][-1][2] and dialog["calls"][-1][0] == "SKEL model file"
    assert w.settings.value(KEY) == str(good)
    assert chosen(w) == good
    assert dlg.widgets["model_file"].text() == "skel_male.pkl" and dlg.clear_buttons["model_file"].isEnabled()
    assert str(good) in dlg.widgets["model_file"].toolTip()
    assert "SKEL model file: skel_male.pkl" in w.predictor_actions()["skel"].toolTip()
    assert not [n for n in w.notifications if n[0] == "error"]
    # cancelling the dialog changes nothing
    dlg.choose_buttons["model_file"].click()
    assert chosen(w) == good and dlg.widgets["model_file"].text() == "skel_male.pkl"


def test_a_bad_file_shows_an_error_naming_it_and_keeps_the_previous_choice(skel_window, qtbot, dialog, tmp_path):
    w = skel_window
    good = write_skel_pickle(tmp_path / "skel_male.pkl")
    choose(w, qtbot, dialog, good)
    wrong = write_skel_pickle(tmp_path / "skel_female.pkl", drop=("skel_weights_rigid",))
    junk = tmp_path / "junk.pkl"
    junk.write_bytes(b"not a pickle")
    dlg = w.predictor_door.dialogs["skel"]
    for bad, words in ((wrong, "skel_weights_rigid"), (junk, "cannot read"), (tmp_path / "gone.pkl", "not found")):
        w.notifications.clear()
        choose(w, qtbot, dialog, bad)
        level, title, message = w.notifications[-1]
        assert level == "error" and str(bad) in message and words in message, message
        assert any(b.isVisible() and str(bad) in b.text() for b in w._boxes)  # a non-modal box
        assert w.settings.value(KEY) == str(good)
        assert dlg.widgets["model_file"].text() == "skel_male.pkl"
    # no previous choice: it stays the Intus skeleton
    dlg.clear_buttons["model_file"].click()
    assert chosen(w) is None and w.settings.value(KEY) is None
    choose(w, qtbot, dialog, junk)
    assert chosen(w) is None and dlg.widgets["model_file"].text() == "Intus BSM skeleton"


def test_running_skel_passes_the_file_draws_bones_and_clearing_restores_intus(skel_window, qtbot, dialog,
                                                                              tmp_path, ui):
    import body_models  # noqa: F401  (dev extra: fails, does not skip, where it is missing)

    w = skel_window
    spy = w.registry.get("skel")
    good = write_skel_pickle(tmp_path / "skel_male.pkl")
    choose(w, qtbot, dialog, good)
    before = ui.grab(w.view3d).astype(int)
    bright_before = before[..., 0] > 110  # (the orientation marker)
    n_layers = len(w.doc.layers)
    handle = w.run_predictor("skel")
    qtbot.waitUntil(lambda: handle.done, timeout=120000)  # ~35 s on 2 busy cores (SKEL surface fit)
    assert handle.state == "finished", w.notifications
    assert spy.seen[-1]["settings"]["model_file"] == good and "fitted_body" in spy.seen[-1]["inputs"]
    result, pairs = handle.result
    assert result["model_file"] == str(good)
    qtbot.waitUntil(lambda: len(w.doc.layers) > n_layers, timeout=5000)
    bones = w.doc.layers.by_name("bone meshes")  # one layer, a part per bone
    assert bones.kind == "mesh_group" and {"pelvis", "femur_r", "humerus_l"} <= set(bones.names)
    w.doc.layers.by_name("skel skin").visible = False  # only the bones now
    w.view3d.reset_camera()
    px = ui.grab(w.view3d).astype(int)
    bone = (px[..., 0] > 110) & (px[..., 0] >= px[..., 2]) & ~bright_before  # ivory, not the blue-grey background
    assert bone.mean() > 0.002, bone.mean()  # the stand-in's tetrahedra, registered to the study's body
    # clearing: the Intus skeleton again, no model file
    dlg = settings_dialog(w)
    dlg.clear_buttons["model_file"].click()
    assert w.settings.value(KEY) is None and chosen(w) is None
    assert dlg.widgets["model_file"].text() == "Intus BSM skeleton"
    handle = w.run_predictor("skel")
    qtbot.waitUntil(lambda: handle.done, timeout=10000)
    assert handle.state == "finished" and spy.seen[-1]["settings"]["model_file"] is None


def test_a_vanished_file_is_a_clear_error_and_nothing_runs(skel_window, qtbot, dialog, tmp_path):
    w = skel_window
    spy = w.registry.get("skel")
    good = write_skel_pickle(tmp_path / "skel_male.pkl")
    choose(w, qtbot, dialog, good)
    good.unlink()
    n_jobs, n_layers = len(w.runner.history), len(w.doc.layers)
    w.predictor_actions()["skel"].trigger()
    assert not w.runner.busy and len(w.runner.history) == n_jobs and len(w.doc.layers) == n_layers
    assert not spy.seen
    level, title, message = w.notifications[-1]
    assert level == "error" and "skel" in title and str(good) in message and "missing" in message
    assert "missing" in w.statusBar().currentMessage()
    assert w.predictor_door.dialogs["skel"].widgets["model_file"].text() == "skel_male.pkl (missing)"
    assert "(missing)" in w.predictor_actions()["skel"].toolTip()
    assert chosen(w) == good  # kept: the file may come back (a drive not mounted)


def test_without_body_models_the_app_says_how_to_install_it(skel_window, qtbot, dialog, tmp_path, monkeypatch):
    import intus.plugins.skel.predictor as skel_predictor

    monkeypatch.setattr(skel_predictor, "body_models_available", lambda: False)
    w = skel_window
    good = write_skel_pickle(tmp_path / "skel_female.pkl")
    choose(w, qtbot, dialog, good)
    assert chosen(w) == good  # the file is valid: kept for when body-models is there
    level, _, message = w.notifications[-1]
    assert level == "warning" and "pip install 'intus[skel-published]'" in message
    w.notifications.clear()
    assert w.run_predictor("skel") is None
    level, _, message = w.notifications[-1]
    assert level == "error" and "pip install 'intus[skel-published]'" in message and "Intus skeleton" in message
    assert not w.registry.get("skel").seen
