"""Every result leaves the GUI (app/exports.py): the fitted body, the predicted bones (per bone
and merged), the scaled .osim + .mot, the joint centres (JSON / CSV) and screenshots, from a
layer's context menu and from File > Export; each file is read back."""
from __future__ import annotations

import json
import struct
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from PySide6.QtGui import QImage
from PySide6.QtWidgets import QFileDialog, QInputDialog

SHAPE = {"gender": 0.8, "height": 0.45, "weight": 0.6}


def _wait(win, qtbot, timeout=60000):
    qtbot.waitUntil(lambda: not win.runner.active, timeout=timeout)
    errors = [n for n in win.notifications if n[0] == "error"]
    assert not errors, errors


def _trigger(menu, starts: str) -> None:
    [action] = [a for a in menu.actions() if a.text().startswith(starts)]
    action.trigger()


def _glb_vertex_count(path) -> int:
    data = path.read_bytes()
    assert data[:4] == b"glTF"
    n = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + n])
    return sum(doc["accessors"][p["attributes"]["POSITION"]]["count"] for m in doc["meshes"] for p in m["primitives"])


@pytest.fixture(scope="module")
def demo_folder(tmp_path_factory):
    from intus.engine.demo import make_demo_study

    folder = tmp_path_factory.mktemp("demo")
    make_demo_study(folder, seed=0)
    return folder


def test_every_result_is_exported_from_the_layer_menu_and_file_export(window, qtbot, tmp_path, monkeypatch,
                                                                      demo_folder, anny_point_fit):
    from intus.app.model.fitting.layers import fit_layers
    from intus.engine.io.mesh import read_mesh
    from intus.engine.predictors import Registry
    from intus.engine.skeleton.export import read_mot, read_points
    from intus.engine.study import Study
    from intus.plugins.skel.predictor import SkelPredictor

    win = window
    win.set_study(Study.load(demo_folder))
    fit = anny_point_fit(SHAPE)
    win.doc.study.fits.append(fit)
    body = fit_layers(fit, win.doc.study)[0]
    win.add_layer(body)
    win._registry = Registry(predictors={"skel": SkelPredictor()})
    win.run_predictor("skel")
    _wait(win, qtbot, timeout=120000)
    [bones] = [l for l in win.doc.layers if getattr(l, "children", None)]
    result = bones.prediction.result
    saved: list = []

    def save_to(path):
        saved.append(path)
        monkeypatch.setattr(QFileDialog, "getSaveFileName", lambda *a, **k: (str(path), ""))

    # the fitted body from its row's context menu, in each format; vertex counts read back
    n = len(body.mesh.vertices)
    for ext in ("ply", "obj", "stl", "glb"):
        save_to(tmp_path / f"body.{ext}")
        _trigger(win.layer_panel.context_menu(body), f"Export {body.name}")
        _wait(win, qtbot)
        got = _glb_vertex_count(saved[-1]) if ext == "glb" else len(read_mesh(saved[-1]).vertices)
        if ext == "stl":  # STL stores triangles: as many faces, vertices welded on reading
            assert len(read_mesh(saved[-1]).faces) == len(body.mesh.faces)
        else:
            assert got == n, ext

    # its landmarks (the body model's landmark joints), JSON and CSV
    from intus.engine.body.anny_model import anny_model

    landmarks = anny_model().landmarks
    for ext in ("json", "csv"):
        save_to(tmp_path / f"landmarks.{ext}")
        _trigger(win.layer_panel.context_menu(body), "Export landmarks")
        _wait(win, qtbot)
        got = read_points(saved[-1])
        assert set(got) == set(landmarks) and {"pelvis", "knee.L"} <= set(got)
        for k, i in landmarks.items():
            np.testing.assert_allclose(got[k], fit.fit.joints[i], atol=5e-4)

    # the bones, one file per bone, from the context menu
    monkeypatch.setattr(QInputDialog, "getItem", lambda *a, **k: ("ply", True))
    monkeypatch.setattr(QFileDialog, "getExistingDirectory", lambda *a, **k: str(tmp_path / "bones"))
    _trigger(win.layer_panel.context_menu(bones), f"Export {bones.name}, one file per part")
    _wait(win, qtbot)
    files = sorted((tmp_path / "bones").glob("*.ply"))
    assert len(files) == len(bones.children) > 20
    counts = {f.stem: len(read_mesh(f).vertices) for f in files}
    assert sorted(counts.values()) == sorted(len(m.vertices) for m in bones.meshes)
    # ... and merged into one file
    save_to(tmp_path / "all bones.ply")
    _trigger(win.layer_panel.context_menu(bones), f"Export {bones.name} as one file")
    _wait(win, qtbot)
    merged = read_mesh(saved[-1])
    assert len(merged.vertices) == sum(len(m.vertices) for m in bones.meshes)
    assert len(merged.faces) == sum(len(m.faces) for m in bones.meshes)

    # File > Export with the bones current: the scaled OpenSim model and the joint centres
    win.layer_panel.select(bones)
    menu = win.export_menu
    menu.aboutToShow.emit()
    monkeypatch.setattr(QFileDialog, "getExistingDirectory", lambda *a, **k: str(tmp_path / "osim"))
    _trigger(menu, "Export scaled OpenSim model")
    _wait(win, qtbot)
    root = ET.parse(tmp_path / "osim" / "skel.osim").getroot()
    bodies = [b.get("name") for b in root.iter("Body")]
    skeleton = result["skeleton"]
    assert set(skeleton.tree.body_names) <= set(bodies) and len(bodies) > 20
    names, _, q = read_mot(tmp_path / "osim" / "skel.mot")
    assert len(names) == q.shape[1] and len(q) == 1
    for ext in ("json", "csv"):
        save_to(tmp_path / f"joints.{ext}")
        menu.aboutToShow.emit()
        _trigger(menu, "Export joint centres")
        _wait(win, qtbot)
        got = read_points(saved[-1])
        assert set(got) == set(result["joint_centres"]) and len(got) > 20
        for k, v in result["joint_centres"].items():
            np.testing.assert_allclose(got[k], v, atol=5e-4)

    # a screenshot of the 3-D view at twice its size: the file has that size and is not blank
    view = win.view3d
    answers = iter(["3-D", "2x"])
    monkeypatch.setattr(QInputDialog, "getItem", lambda *a, **k: (next(answers), True))
    save_to(tmp_path / "view.png")
    menu.aboutToShow.emit()
    _trigger(menu, "Screenshot")
    img = QImage(str(saved[-1]))
    w, h = view.GetRenderWindow().GetSize()
    assert (img.width(), img.height()) == (2 * w, 2 * h)
    px = np.array([img.pixel(x, y) & 0xFFFFFF for x in range(0, img.width(), 7) for y in range(0, img.height(), 7)])
    assert len(np.unique(px)) > 10  # the body and bones drawn, not one colour
