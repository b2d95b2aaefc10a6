"""Correcting a skel prediction in the GUI (app/views/tools/handles.py): its joint centres are
handles on the DXA view and the slices; dragging one with the mouse re-solves the skeleton
(the joint lands where it was dropped, the bones follow in the 3-D view and in the outlines),
Ctrl+Z restores the prediction exactly and Redo brings the correction back; the corrected
prediction is saved with the study (corrections in its result and provenance) and the report
lists them."""
from __future__ import annotations

import numpy as np
import pytest
from PySide6.QtCore import QPointF, Qt

SHAPE = {"gender": 0.8, "height": 0.45, "weight": 0.6}
#: the GUI-thread solve of a drag: measured 0.1-0.3 s on 2 shared, busy cores (target 0.3 s);
#: the bound leaves room for a loaded machine
SOLVE_BOUND_S = 1.5


def _wait(win, qtbot, timeout=60000):
    qtbot.waitUntil(lambda: not win.runner.active, timeout=timeout)
    errors = [n for n in win.notifications if n[0] == "error"]
    assert not errors, errors


@pytest.fixture(scope="module")
def demo_folder(tmp_path_factory):
    from intus.engine.demo import make_demo_study

    folder = tmp_path_factory.mktemp("demo")
    make_demo_study(folder, seed=0)
    return folder


def _world_at(view, pos) -> np.ndarray:
    zyx = view.canonical_at(QPointF(pos))
    zyx[view.axis] = view.index
    return view.scene.canonical_to_world(zyx)


def _outline(view, layer) -> np.ndarray:
    view.render_now()
    return view.mesh_outlines.segments(layer).copy()


def test_dragging_a_joint_handle_corrects_the_skeleton_and_ctrl_z_restores_it(window, qtbot, ui, tmp_path,
                                                                            demo_folder, anny_point_fit):
    from intus.app.model.fitting.layers import fit_layers
    from intus.engine.predictors import Registry
    from intus.engine.report import build_report
    from intus.engine.study import Study
    from intus.plugins.skel.predictor import SkelPredictor

    win = window
    win.set_study(Study.load(demo_folder))
    fit = anny_point_fit(SHAPE)
    off = np.array([0.0, 0.0, 20.0 - fit.fit.vertices[:, 2].min()])  # standing on the demo's scan table
    for a in ("vertices", "tight_vertices", "joints", "translation_mm"):
        setattr(fit.fit, a, getattr(fit.fit, a) + off)
    win.doc.study.fits.append(fit)
    for layer in fit_layers(fit, win.doc.study):
        win.add_layer(layer)
    win._registry = Registry(predictors={"skel": SkelPredictor()})
    win.run_predictor("skel")
    _wait(win, qtbot, timeout=120000)
    [bones] = [l for l in win.doc.layers if getattr(l, "children", None)]
    pred = bones.prediction
    res = pred.result
    tool = win.handles
    assert tool.layer() is bones
    joints0 = {k: np.asarray(v).copy() for k, v in res["joint_centres"].items()}
    arrays0 = [m.vertices for m in res["bone_meshes"]]
    q0 = res["q"].copy()

    # on the DXA view: every joint and landmark is a handle
    win.tabs.setCurrentWidget(win.dxa_view)
    view = win.dxa_view.bone_view
    qtbot.waitUntil(lambda: view.isVisible() and view.scene is win.doc.dxa)
    femur = bones.child("r_femur")
    qtbot.waitUntil(lambda: len(_outline(view, femur)) > 0, timeout=30000)
    outline0 = _outline(view, femur)
    start = tool.widget_pos_of(view, "walker_knee_r")
    assert start is not None and tool.widget_pos_of(view, "acromion_r") is not None
    assert tool.handle_at(view, start) == "walker_knee_r"
    px = ui.pixel(view, start)
    assert np.abs(px - np.array([51, 230, 255])).max() < 60, px  # a joint handle is drawn there (cyan)
    win.act_skeleton_handles.setChecked(False)  # Edit > Skeleton handles: hidden, and no press takes them
    assert tool.widget_pos_of(view, "walker_knee_r") is None and tool.handle_at(view, start) is None
    win.act_skeleton_handles.setChecked(True)
    ui.click(view, start)  # a click on a handle (no drag) corrects nothing
    assert "corrections" not in res and not tool.undo_stack
    assert all(m.vertices is v for m, v in zip(res["bone_meshes"], arrays0))
    assert tool.handle_at(view, QPointF(start.x() + 3 * 8, start.y() + 3 * 8)) is None  # away from every handle
    n_before = len(win.doc.layers)
    # drag the right knee 12 px down the screen (inferior), with real mouse events
    end = QPointF(start.x(), start.y() + 12)
    wanted = joints0["walker_knee_r"] + (_world_at(view, end) - _world_at(view, start))
    assert np.linalg.norm(wanted - joints0["walker_knee_r"]) > 10.0  # a real correction (mm)
    revision = win.doc.revision
    ui.mouse(view, "press", start, Qt.LeftButton)
    for k in range(1, 5):  # the mouse moves, the events are handled between moves: live solves
        ui.mouse(view, "move", QPointF(start.x(), start.y() + 3 * k), buttons=Qt.LeftButton)
        qtbot.wait(20)
    ui.mouse(view, "release", end, Qt.LeftButton, buttons=Qt.NoButton)
    _wait(win, qtbot)  # the last solve ran on the GUI thread, or in a job when solves were slower than 0.3 s
    print(f"solves: {', '.join(f'{s:.3f}' for s in tool.solve_seconds)} s wall, "
          f"{', '.join(f'{s:.3f}' for s in tool.solve_cpu_seconds)} s CPU; last on the {tool.last_path} thread; "
          f"bones moved {tool.moved_bones}, shown in {', '.join(f'{s:.3f}' for s in tool.refresh_seconds)} s")
    assert len(tool.solve_seconds) >= 2 and max(tool.solve_seconds) < SOLVE_BOUND_S  # the bones followed the mouse
    assert tool.last_path == ("gui" if max(tool.solve_seconds[:-1]) < 0.3 else tool.last_path)
    # the joint is where it was dropped, the others followed plausibly
    knee = res["joint_centres"]["walker_knee_r"]
    assert np.linalg.norm(knee - wanted) < 2.0
    assert np.linalg.norm(res["joint_centres"]["head_spine"] - joints0["head_spine"]) < 3.0
    assert len(win.doc.layers) == n_before and win.doc.revision > revision and win.study_modified()
    [c] = res["corrections"]
    assert c["name"] == "walker_knee_r" and np.allclose(c["target_mm"], wanted, atol=0.01) and c["time"]
    assert pred.provenance["corrections"] == res["corrections"]
    # the bones follow: new vertex arrays, in the 3-D view's actor and the DXA outline
    i_femur = next(i for i, m in enumerate(res["bone_meshes"]) if m is femur.mesh)
    assert femur.mesh.vertices is not arrays0[i_femur]
    assert femur.mesh.vertices[:, 2].min() < arrays0[i_femur][:, 2].min() - 8.0
    actor = win.view3d.mesh_actors[femur.uid]
    from vtkmodules.util.numpy_support import vtk_to_numpy

    pts = vtk_to_numpy(actor.GetMapper().GetInput().GetPoints().GetData())
    np.testing.assert_allclose(pts, femur.mesh.vertices, atol=1e-3)
    qtbot.waitUntil(lambda: len(_outline(view, femur)) > 0, timeout=30000)  # projected again, off the GUI thread
    outline1 = _outline(view, femur)
    assert len(outline1) and outline1[:, :, 1].min() < outline0[:, :, 1].min() - 5.0  # lower on screen (display Y up)
    corrected = {k: np.asarray(v).copy() for k, v in res["joint_centres"].items()}
    corrected_arrays = [m.vertices for m in res["bone_meshes"]]

    # Ctrl+Z restores the prediction exactly (the same arrays), Redo brings the correction back
    assert win.editor.act_undo.isEnabled() and "walker_knee_r" in win.editor.act_undo.text()
    from PySide6.QtWidgets import QApplication

    print("active window before Ctrl+Z:", QApplication.activeWindow())
    win.raise_()
    win.activateWindow()
    qtbot.waitUntil(win.isActiveWindow, timeout=5000)  # shortcuts go to the active window
    view.setFocus()
    qtbot.keyClick(view, Qt.Key_Z, Qt.ControlModifier)
    qtbot.waitUntil(lambda: "corrections" not in res, timeout=5000)
    for k, v in joints0.items():
        np.testing.assert_array_equal(res["joint_centres"][k], v)
    assert all(m.vertices is a for m, a in zip(res["bone_meshes"], arrays0))
    np.testing.assert_array_equal(res["q"], q0)
    assert "corrections" not in pred.provenance
    pts = vtk_to_numpy(win.view3d.mesh_actors[femur.uid].GetMapper().GetInput().GetPoints().GetData())
    np.testing.assert_allclose(pts, arrays0[i_femur], atol=1e-3)
    win.editor.act_redo.trigger()
    assert all(m.vertices is a for m, a in zip(res["bone_meshes"], corrected_arrays))
    np.testing.assert_array_equal(res["joint_centres"]["walker_knee_r"], corrected["walker_knee_r"])
    assert res["corrections"][0]["name"] == "walker_knee_r"

    # Undo / Redo take the newest step of either history: a brush stroke after the correction is
    # undone first, then the correction; Redo brings the correction back first
    [lab] = [l for l in win.doc.layers if l.kind == "labels" and l.space == "dxa"][:1]
    win.editor.activate(lab)
    win.editor.set_tool("paint")
    lab0 = lab.array.copy()
    centre = QPointF(view.width() / 2, view.height() / 3)
    ui.drag(view, centre, QPointF(centre.x() + 20, centre.y()), Qt.LeftButton)
    painted = lab.array.copy()
    assert (painted != lab0).any()
    win.editor.set_tool("navigate")
    assert win.editor.act_undo.text() == "&Undo paint"
    qtbot.keyClick(view, Qt.Key_Z, Qt.ControlModifier)
    np.testing.assert_array_equal(lab.array, lab0)
    assert res["corrections"][0]["name"] == "walker_knee_r"  # the correction stays
    assert "walker_knee_r" in win.editor.act_undo.text()
    qtbot.keyClick(view, Qt.Key_Z, Qt.ControlModifier)
    assert "corrections" not in res and all(m.vertices is a for m, a in zip(res["bone_meshes"], arrays0))
    qtbot.keyClick(view, Qt.Key_Z, Qt.ControlModifier | Qt.ShiftModifier)
    assert res["corrections"][0]["name"] == "walker_knee_r"
    np.testing.assert_array_equal(lab.array, lab0)  # the stroke is still undone
    qtbot.keyClick(view, Qt.Key_Z, Qt.ControlModifier | Qt.ShiftModifier)
    np.testing.assert_array_equal(lab.array, painted)
    assert all(m.vertices is a for m, a in zip(res["bone_meshes"], corrected_arrays))
    win.editor.activate(None)

    # a drag ended by Esc (the host closes it) leaves everything as it was
    elbow = tool.widget_pos_of(view, "elbow_l")
    assert elbow is not None
    ui.mouse(view, "press", elbow, Qt.LeftButton)
    ui.mouse(view, "move", QPointF(elbow.x() + 10, elbow.y()), buttons=Qt.LeftButton)
    qtbot.wait(20)
    assert tool.dragging == "elbow_l"
    qtbot.keyClick(view, Qt.Key_Escape)
    assert tool.dragging is None
    ui.mouse(view, "release", QPointF(elbow.x() + 10, elbow.y()), Qt.LeftButton, buttons=Qt.NoButton)
    assert all(m.vertices is a for m, a in zip(res["bone_meshes"], corrected_arrays))
    np.testing.assert_array_equal(res["joint_centres"]["elbow_l"], corrected["elbow_l"])
    assert [c["name"] for c in res["corrections"]] == ["walker_knee_r"] and len(tool.undo_stack) == 1

    # a slice view shows the handles near its slice: the knee on the coronal slice through it
    win.tabs.setCurrentWidget(win.volume_page)
    win.doc.volume.set_cursor_world(corrected["walker_knee_r"])
    qtbot.wait(50)
    assert tool.widget_pos_of(win.coronal, "walker_knee_r") is not None
    assert tool.widget_pos_of(win.coronal, "head_spine") is None or abs(
        corrected["head_spine"][1] - corrected["walker_knee_r"][1]) < 8.0

    # saved with the study and reopened: the correction is kept, listed in the provenance and the report
    manifest = win.save_study_as(tmp_path / "study", wait=True)
    assert manifest is not None and not win.study_modified()
    st = Study.load(tmp_path / "study")
    [p2] = st.predictions
    assert p2.result["corrections"][0]["name"] == "walker_knee_r"
    assert p2.provenance["corrections"][0]["name"] == "walker_knee_r"
    np.testing.assert_allclose(p2.result["joint_centres"]["walker_knee_r"], corrected["walker_knee_r"], atol=1e-9)
    by_name = {m.name: m for m in p2.result["bone_meshes"]}
    np.testing.assert_allclose(by_name["r_femur"].vertices, femur.mesh.vertices, atol=1e-4)
    rep = build_report(st, figures=False)
    rows = [r for t in rep.section("skeleton").tables if t.title.endswith("corrections") for r in t.rows]
    assert [r[0] for r in rows] == ["walker_knee_r"]

    # reopened, it can be corrected further: the first press places the skeleton again (a job; the
    # skeleton object is not saved) and solves the saved correction on it, then handles drag again
    win.set_study(st)
    [bones2] = [l for l in win.doc.layers if getattr(l, "children", None)]
    res2 = bones2.prediction.result
    assert "skeleton" not in res2 and tool.layer() is bones2
    win.tabs.setCurrentWidget(win.dxa_view)
    qtbot.waitUntil(lambda: tool.widget_pos_of(view, "elbow_r") is not None)
    p = tool.widget_pos_of(view, "elbow_r")
    ui.click(view, p)
    _wait(win, qtbot, timeout=120000)
    assert res2["skeleton"] is not None and res2["uncorrected"]["skeleton"] is not None
    np.testing.assert_allclose(res2["joint_centres"]["walker_knee_r"], corrected["walker_knee_r"], atol=0.5)
    by_name = {m.name: m for m in res2["bone_meshes"]}
    np.testing.assert_allclose(by_name["r_femur"].vertices, femur.mesh.vertices, atol=0.5)
    p = tool.widget_pos_of(view, "elbow_r")
    ui.drag(view, p, QPointF(p.x() - 8, p.y()), Qt.LeftButton, steps=2)
    _wait(win, qtbot)
    assert [c["name"] for c in res2["corrections"]] == ["walker_knee_r", "elbow_r"]
    assert np.linalg.norm(res2["joint_centres"]["walker_knee_r"] - corrected["walker_knee_r"]) < 2.0
