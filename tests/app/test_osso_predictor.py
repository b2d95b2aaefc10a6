"""Predictors > OSSO on the analytic demo study's DXA: the job runs the whole chain (masks,
body fit, skeleton, refinement), the agreement map and the projected skeleton become layers
on the DXA view (the agreement's three colours read back from the view's pixels), the
refined bones one group layer, outlined on the DXA view and drawn in 3-D."""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from intus.app.model.layers import LabelLayer, MeshGroupLayer
from intus.engine.osso.metrics import BOTH, MASK_ONLY, PREDICTION_ONLY
from intus.engine.predictors import Registry


def interior_pixel(classes, value, margin=3):
    """(column, row) of a pixel of ``value`` whose (2 margin + 1)^2 neighbourhood is all
    ``value`` (away from class borders and the outlines drawn on them), nearest the class's
    centre."""
    for k in range(margin, 0, -1):  # thin classes (mask-only slivers): the widest margin they allow
        rows, cols = np.nonzero(ndimage.binary_erosion(classes == value, iterations=k))
        if len(rows):
            break
    assert len(rows), f"no interior pixel of class {value}"
    r0, c0 = np.argwhere(classes == value).mean(0)
    k = int(np.argmin((rows - r0) ** 2 + (cols - c0) ** 2))
    return int(cols[k]), int(rows[k])


def colour_near(ui, view, pos):
    """The median colour of the 3 x 3 view pixels around ``pos`` (the crosshair, one pixel
    wide, may cross it)."""
    px = ui.grab(view)
    x, y = int(round(pos.x())), int(round(pos.y()))
    return np.median(px[y - 1:y + 2, x - 1:x + 2].reshape(-1, 3).astype(int), axis=0)


def test_predictors_osso_on_the_demo_dxa_adds_the_agreement_map_projection_and_bones(window, qtbot, ui, tmp_path):
    from intus.engine.demo import make_demo_study
    from intus.plugins.osso import OssoPredictor

    window._registry = Registry(predictors={"osso": OssoPredictor()})
    study = make_demo_study(tmp_path / "demo", seed=0)
    window.set_study(study)
    actions = window.predictor_actions()
    assert actions["osso"].isEnabled() and actions["osso"].text().startswith("OSSO")
    n = len(window.doc.layers)
    actions["osso"].trigger()
    qtbot.waitUntil(lambda: not window.runner.active and len(window.doc.layers) > n, timeout=600000)
    assert not [x for x in window.notifications if x[0] == "error"], window.notifications
    new = window.doc.layers[n:]
    agree = next(x for x in new if isinstance(x, LabelLayer) and x.name == "OSSO agreement")
    proj = next(x for x in new if isinstance(x, LabelLayer) and x.name == "OSSO skeleton projection")
    bones = next(x for x in new if isinstance(x, MeshGroupLayer))
    assert agree.space == proj.space == "dxa" and bones.space == "world"
    assert len(bones.children) > 100 and all(c.outline for c in bones.children)
    assert [x.name for x in agree.table] == ["Prediction only", "Bone mask only", "Both"]
    pred = window.doc.study.predictions[-1]
    assert pred.predictor == "osso" and pred.result["metrics"]["refined"]
    # the bones: outlined on the DXA view and drawn in 3-D
    window.tabs.setCurrentWidget(window.dxa_view)  # the demo opens on the MRI views
    qtbot.wait(50)
    bv = window.dxa_view.bone_view
    bv.render_now()  # asks for the projected outlines (computed off the GUI thread)
    qtbot.waitUntil(lambda: not bv.mesh_outlines.pending, timeout=60000)
    bv.render_now()
    femur = next(c for c in bones.children if c.name == "r_femur")
    assert len(bv.mesh_outlines.segments(femur)) > 4
    assert window.view3d.mesh_actors[femur.uid].GetVisibility()
    # the agreement map's colours read back from the view (projection and bones hidden over it)
    proj.visible = False
    for layer in window.doc.layers:  # the bones and the demo's own meshes are outlined over it
        if layer.kind in ("mesh", "mesh_group"):
            layer.visible = False
    agree.opacity = 1.0
    classes = agree.labelmap.array[0]
    g = study.dxa.geometry
    colours = {x.value: np.array(x.color) for x in agree.table}
    for value in (PREDICTION_ONLY, MASK_ONLY, BOTH):
        col, row = interior_pixel(classes, value)
        got = colour_near(ui, bv, bv.widget_pos_at_world(g.index_to_world((col, row, 0))))
        assert np.abs(got - colours[value]).max() <= 10, (value, (col, row), got)
    agree.visible = False
    col, row = interior_pixel(classes, PREDICTION_ONLY)
    assert ui.is_gray(colour_near(ui, bv, bv.widget_pos_at_world(g.index_to_world((col, row, 0)))))

    # Export scaled OpenSim model on the bones: the refined skeleton (the predictor's
    # opensim()), the same pose as the prediction folder's osso.mot
    from intus.app.exports import export_model
    from intus.engine.skeleton.export import read_mot
    from intus.plugins.osso import refined_kinematic_skeleton

    export_model(window, bones, folder=tmp_path / "osim")
    qtbot.waitUntil(lambda: not window.runner.active, timeout=120000)
    assert not [x for x in window.notifications if x[0] == "error"], window.notifications
    names, _, q = read_mot(tmp_path / "osim" / "osso.mot")
    _, q_refined = refined_kinematic_skeleton(pred.result)
    np.testing.assert_allclose(q[0], q_refined, atol=1e-5)
    assert (tmp_path / "osim" / "osso.osim").is_file() and len(names) == q.shape[1]
    unrefined = np.asarray(pred.result["q"], float).reshape(-1)
    assert not np.allclose(q_refined, unrefined)  # the refinement moved joints
