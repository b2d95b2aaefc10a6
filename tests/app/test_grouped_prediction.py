"""A prediction with many bone meshes (the skel predictor makes 107) becomes ONE layer with a
part per bone, added through the one path from job results to layers
(:meth:`MainWindow.run_layer_job`, :meth:`Document.prepare`) without stalling the GUI thread;
hiding a part hides that bone in the 3-D view and its outline on the slices."""
from __future__ import annotations

import numpy as np
import trimesh
from PySide6.QtCore import QElapsedTimer, Qt

from intus.app.model.layers import MeshGroupLayer
from intus.engine.mesh import Mesh
from intus.engine.predictors import Registry

N_BONES = 107
GREEN = (0, 255, 0)
#: the bone that is hidden: world LPS mm, on the axial slice k = 10 (S = -25 + 3 k = 5 mm)
TARGET = (20.0, 4.0, 5.0)
#: GUI-thread time to add the group: measured 12-41 ms on 2 shared, busy cores (107 separate
#: layers before: about 950 ms)
GUI_BOUND_MS = 100.0


def bone_meshes() -> list[Mesh]:
    """107 icospheres (1280 triangles each, radius 1.4 mm) on a grid in the synthetic volume's
    coronal plane y = 4 mm; the one at :data:`TARGET` is green, the others bone white."""
    unit = trimesh.creation.icosphere(subdivisions=3, radius=1.4)
    xs, zs = np.arange(2.0, 38.0, 4.0), np.arange(-19.0, 30.0, 4.0)  # 9 x 13 places
    places = [(float(x), TARGET[1], float(z)) for z in zs for x in xs]
    centres = [c for c in places if np.linalg.norm(np.subtract(c, TARGET)) > 3.0][:N_BONES - 1] + [TARGET]
    assert len(centres) == N_BONES
    return [Mesh(np.asarray(unit.vertices) + c, np.asarray(unit.faces), name=f"bone {n:03d}",
                 color=GREEN if c == TARGET else (235, 230, 215)) for n, c in enumerate(centres)]


class ManyBones:
    """A real predictor in the shape of skel's result: ``bone_meshes`` (a list of meshes)."""

    name = "bones"
    title = "Many bones (test)"
    inputs = ("mri",)
    outputs = ("bone_meshes",)

    def predict(self, inputs, progress, cancel):
        progress(0.5, "bones")
        return {"bone_meshes": bone_meshes(), "pose": np.zeros(3)}


def green_fraction(px: np.ndarray) -> float:
    p = px.astype(int)
    return float((p[..., 1] - np.maximum(p[..., 0], p[..., 2]) > 80).mean())


def test_a_prediction_of_many_bones_is_one_group_layer_added_quickly_with_parts_that_hide(
        window, volume_study_no_mesh, qtbot, ui):
    window._registry = Registry(predictors={"bones": ManyBones()})
    window.set_study(volume_study_no_mesh)
    window.act_slices3d.setChecked(False)  # the bones alone in the 3-D view
    n_before = len(window.doc.layers)
    gui_ms: list[float] = []
    add_layer = window.add_layer

    def timed_add(layer, prepared=None):  # the GUI-thread part of run_layer_job
        t = QElapsedTimer()
        t.start()
        out = add_layer(layer, prepared)
        gui_ms.append(t.nsecsElapsed() / 1e6)
        print(f"GUI-thread add: {gui_ms[-1]:.1f} ms")
        return out

    window.add_layer = timed_add
    try:
        window.predictor_actions()["bones"].trigger()
        qtbot.waitUntil(lambda: len(window.doc.layers) == n_before + 1, timeout=20000)
    finally:
        del window.add_layer
    group = window.doc.layers[len(window.doc.layers) - 1]
    t = QElapsedTimer()
    t.start()
    for v in [window.view3d] + window.slice_views:  # the first draw: actors, outline cuts
        v.render_now()
    print(f"first render of the 3-D and slice views: {t.nsecsElapsed() / 1e6:.1f} ms")
    assert isinstance(group, MeshGroupLayer) and len(group.children) == N_BONES
    assert group.name == "bone meshes" and all(c.outline for c in group.children)
    assert len(gui_ms) == 1 and gui_ms[0] < GUI_BOUND_MS, gui_ms
    # the polydata were built in the job, not on the GUI thread
    assert all("polydata" in c.cache for c in group.children)
    # saved generically: the prediction holds the meshes, with their names
    pred = window.doc.study.predictions[-1]
    held = {id(o) for o in pred.objects()}
    assert all(id(m) in held for m in group.meshes)
    # the layer panel: one row with a row per bone under it
    panel = window.layer_panel
    row = panel.items[group.uid]
    assert row.childCount() == N_BONES and row.child(N_BONES - 1).text(0) == f"bone {N_BONES - 1:03d}"
    target = group.children[-1]
    assert {v.orientation: v for v in window.slice_views}  # all three slice views shown
    axial = next(v for v in window.slice_views if v.orientation == "axial")
    axial.set_slice(10)  # S = 5 mm: through the target bone's centre
    px3d = ui.grab(window.view3d)
    assert green_fraction(px3d) > 0.0005
    ui.grab(axial)
    seg = axial.mesh_outlines.segments(target)
    assert len(seg) > 4
    # hide that bone from its row: gone from the 3-D view and from the slice outline
    panel.items[target.uid].setCheckState(0, Qt.Unchecked)
    assert not target.visible and group.visible
    assert green_fraction(ui.grab(window.view3d)) == 0.0
    ui.grab(axial)
    assert len(axial.mesh_outlines.segments(target)) == 0
    others = group.children[:-1]
    assert any(len(axial.mesh_outlines.segments(c)) for c in others)  # the neighbours still drawn
    # hide all / show all (the group's button)
    panel.editors[group.uid].click()
    assert not any(group.visibility) and panel.editors[group.uid].text() == "Show all"
    ui.grab(axial)
    assert not any(len(axial.mesh_outlines.segments(c)) for c in group.children)
    assert all(not window.view3d.mesh_actors[c.uid].GetVisibility() for c in group.children)
    panel.editors[group.uid].click()
    assert all(group.visibility) and panel.items[target.uid].checkState(0) == Qt.Checked
    assert green_fraction(ui.grab(window.view3d)) > 0.0005
    ui.grab(axial)
    assert len(axial.mesh_outlines.segments(target)) > 4
    # the group's own checkbox hides every bone and keeps their own flags
    panel.items[group.uid].setCheckState(0, Qt.Unchecked)
    assert not group.visible and all(group.visibility)
    assert green_fraction(ui.grab(window.view3d)) == 0.0
