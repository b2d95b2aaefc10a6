"""A third-party predictor package (tests/plugins/thirdparty_pkg: its own pyproject.toml and
entry point, written only against the documented protocol) registered in this test session:
it appears in the Predictors menu with a settings dialog built from its declarations, its
settings are checked and kept, its input is picked, and it runs, with nothing in app/ that
knows it."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from intus.engine.image import Image
from intus.engine.predictors import ENTRY_POINT_GROUP, discover

PKG = Path(__file__).resolve().parents[1] / "plugins" / "thirdparty_pkg"


@pytest.fixture
def installed(tmp_path, monkeypatch):
    """The package as pip would leave it: importable, with a dist-info folder whose
    entry_points.txt is the one its pyproject.toml declares (importlib.metadata finds it)."""
    import tomllib

    meta = tomllib.loads((PKG / "pyproject.toml").read_text())
    project = meta["project"]
    eps = project["entry-points"][ENTRY_POINT_GROUP]
    dist = tmp_path / f"{project['name'].replace('-', '_')}-{project['version']}.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {project['name']}\nVersion: {project['version']}\n")
    (dist / "entry_points.txt").write_text(f"[{ENTRY_POINT_GROUP}]\n" + "".join(f"{k} = {v}\n" for k, v in eps.items()))
    monkeypatch.syspath_prepend(str(PKG / "src"))
    monkeypatch.syspath_prepend(str(tmp_path))
    yield eps
    sys.modules.pop("intus_shell_demo", None)


@pytest.fixture
def file_dialog(monkeypatch):
    from PySide6.QtWidgets import QFileDialog

    answers: list[Path] = []
    monkeypatch.setattr(QFileDialog, "getOpenFileName",
                        lambda *a, **k: (str(answers.pop(0)) if answers else "", ""))
    return answers


def wait_jobs(window, qtbot, n):
    qtbot.waitUntil(lambda: len(window.runner.history) > n and not window.runner.busy, timeout=20000)
    qtbot.wait(1)


def test_a_third_party_predictor_appears_with_its_settings_and_runs(installed, window, volume_study, qtbot,
                                                                    file_dialog, tmp_path):
    assert installed == {"shell": "intus_shell_demo:ShellPredictor"}
    window._registry = discover()  # what the app does at first use of the menu
    assert "shell" in window.registry.names(), window.registry.errors
    mri = volume_study.images[0]
    inverted = Image(np.where(mri.array > 0, 400 - mri.array, 0).astype(np.int16), mri.geometry, name="MRI inverted")
    volume_study.images.append(inverted)
    window.set_study(volume_study)

    acts = window.predictor_actions()
    run = acts["shell"]
    assert run.text() == "Bright shell (third-party example)" and run.isEnabled()
    assert "Brightness percentile: 80.0 %" in run.toolTip() and "Label file: named 'shell'" in run.toolTip()

    # the settings dialog, built from the declarations
    acts["shell/settings"].trigger()
    dlg = window.predictor_door.dialogs["shell"]
    assert dlg.isVisible()
    spin = dlg.widgets["percentile"]
    assert (spin.minimum(), spin.maximum(), spin.value(), spin.suffix()) == (50.0, 99.0, 80.0, " %")
    assert [dlg.widgets["colour"].itemText(i) for i in range(2)] == ["Blue", "Red"]
    assert dlg.input_combos["volume"].isEnabled()  # two volumes: the user picks one
    assert [dlg.input_combos["volume"].itemText(i) for i in range(2)] == ["MRI", "MRI inverted"]
    spin.setValue(95.0)
    spin.editingFinished.emit()
    dlg.widgets["colour"].setCurrentIndex(1)
    dlg.widgets["largest_only"].setChecked(True)
    dlg.input_combos["volume"].setCurrentIndex(1)
    # a bad label file: an error naming it, nothing kept; then a good one
    bad = tmp_path / "two_lines.txt"
    bad.write_text("liver\nspleen\n")
    good = tmp_path / "name.txt"
    good.write_text("bright shell\n")
    for path in (bad, good):
        file_dialog.append(path)
        n = len(window.runner.history)
        dlg.choose_buttons["label_file"].click()
        wait_jobs(window, qtbot, n)
    errors = [m for level, _t, m in window.notifications if level == "error"]
    assert len(errors) == 1 and str(bad) in errors[0] and "one line" in errors[0]
    pred = window.registry.get("shell")
    assert window.predictor_door.values(pred) == {"percentile": 95.0, "colour": "red", "largest_only": True,
                                                  "label_file": good}
    assert window.settings.value("predictors/shell/colour") == "red"  # kept under the predictor's name
    assert dlg.widgets["label_file"].text() == "name.txt"
    assert "Brightness percentile: 95.0 %" in window.predictor_actions()["shell"].toolTip()

    # it runs from the menu, on the picked volume, with the settings
    n_layers, n = len(window.doc.layers), len(window.runner.history)
    window.predictor_actions()["shell"].trigger()
    wait_jobs(window, qtbot, n)
    handle = window.runner.history[-1]
    assert handle.state == "finished", window.notifications
    result, pairs = handle.result
    a = inverted.array.astype(float)
    mask = a > np.percentile(a[a > 0], 95.0)
    lab, count = ndimage.label(mask)
    assert count >= 1 and result["voxels"] == int(np.bincount(lab.ravel())[1:].max())
    assert len(window.doc.layers) == n_layers + 1
    layer = window.doc.layers.by_name("bright shell")
    assert layer.kind == "mesh" and tuple(layer.mesh.color) == (250, 40, 30) and layer.uid in window.view3d.mesh_actors
    # the shell lies where the picked volume is bright, not where the other one is
    b = mri.array.astype(float)

    def centre(m):
        kji = np.argwhere(m).mean(0)
        return inverted.geometry.index_to_world(kji[::-1][None])[0]

    here = layer.mesh.vertices.mean(0)
    assert np.linalg.norm(here - centre(lab == 1 + np.argmax(np.bincount(lab.ravel())[1:]))) < \
        np.linalg.norm(here - centre(b > np.percentile(b[b > 0], 95.0)))


def test_a_setting_out_of_range_is_refused_and_the_old_value_kept(installed, window, volume_study):
    window._registry = discover()
    window.set_study(volume_study)
    pred = window.registry.get("shell")
    setting = next(s for s in pred.settings if s.key == "percentile")
    door = window.predictor_door
    assert door.set_value(pred, setting, 90.0) and door.values(pred)["percentile"] == 90.0
    assert not door.set_value(pred, setting, 120.0)
    assert "outside 50.0..99.0" in window.notifications[-1][2]
    assert door.values(pred)["percentile"] == 90.0
