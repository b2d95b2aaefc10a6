"""Mesh outlines: intersection contours on the slice views, projected outlines on the DXA view."""
from __future__ import annotations

import numpy as np
import pytest

from intus.app.model.layers import ImageLayer, LayerList, MeshLayer, dxa_layers
from intus.app.model.scene import GridScene
from intus.app.views.dxa_view import DxaView
from intus.app.views.mesh_outline import MeshOutlines, attach_mesh_outlines
from intus.app.views.slice_view import SliceView
from intus.engine.mesh import Mesh

MAGENTA = (255, 0, 255)


def box(lo, hi, name="box", color=MAGENTA) -> Mesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[x, y, z] for z in (lo[2], hi[2]) for y in (lo[1], hi[1]) for x in (lo[0], hi[0])])
    f = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                  [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
    return Mesh(v, f, name=name, color=color)


def colour_near(px: np.ndarray, pos, rgb, r: int = 2, tol: int = 40) -> bool:
    y, x = int(round(pos.y())), int(round(pos.x()))
    win = px[max(y - r, 0):y + r + 1, max(x - r, 0):x + r + 1].astype(int)
    return bool((np.abs(win - np.array(rgb)).max(axis=2) <= tol).any())


def colour_fraction(px: np.ndarray, rgb, tol: int = 40) -> float:
    return float((np.abs(px.astype(int) - np.array(rgb)).max(axis=2) <= tol).mean())


@pytest.fixture
def axial(qtbot, volume_study_no_mesh):
    layers = LayerList([ImageLayer(volume_study_no_mesh.images[0])])
    scene = GridScene(layers, "volume")
    view = SliceView("axial", scene)
    qtbot.addWidget(view)
    view.resize(320, 320)
    view.show()
    qtbot.waitExposed(view)
    outlines = MeshOutlines(view)
    yield view, scene, layers, outlines
    view.shutdown()


def test_a_box_outline_follows_the_axial_slice_and_vanishes_outside(axial, ui):
    view, scene, layers, outlines = axial
    layer = layers.append(MeshLayer(box((5.0, 0.0, -10.0), (30.0, 20.0, 15.0)), outline=True))
    view.set_slice(8)  # canonical z 8 <=> S = -25 + 3 * 8 = -1 mm: inside the box
    px = ui.grab(view)
    z = scene.canonical_to_world([view.index, 0, 0])[2]
    assert z == pytest.approx(-1.0)
    # the drawn segments are the box's section at that z, in the view's display mm
    seg = outlines.segments(layer).reshape(-1, 2)
    world = np.array([scene.canonical_to_world(view.plane.to_canonical(X, Y, view.index)) for X, Y in seg])
    assert np.allclose(world[:, 2], z)
    on_x = np.isclose(world[:, 0], 5.0) | np.isclose(world[:, 0], 30.0)
    on_y = np.isclose(world[:, 1], 0.0) | np.isclose(world[:, 1], 20.0)
    assert (on_x | on_y).all() and on_x.any() and on_y.any()
    # ... and on screen: the outline colour at the middle of each side, not inside
    for x, y in ((17.5, 0.0), (17.5, 20.0), (5.0, 10.0), (30.0, 10.0)):
        assert colour_near(px, view.widget_pos_at_world((x, y, z)), MAGENTA), (x, y)
    inside = view.widget_pos_at_world((12.0, 6.0, z))  # off the crosshair too
    assert not colour_near(px, inside, MAGENTA, r=3)
    assert ui.is_gray(px[int(round(inside.y())), int(round(inside.x()))])
    # out of the box (S = 29 mm): nothing is drawn
    view.set_slice(18)
    px = ui.grab(view)
    assert len(outlines.segments(layer)) == 0 and colour_fraction(px, MAGENTA) == 0.0
    view.set_slice(3)  # S = -16 mm: still out of it
    assert colour_fraction(ui.grab(view), MAGENTA) == 0.0
    view.set_slice(10)  # S = 5 mm: back in the box
    assert colour_fraction(ui.grab(view), MAGENTA) > 0.002


def test_a_sphere_outline_shrinks_away_from_its_centre_and_follows_the_layer(axial, ui):
    import trimesh

    view, scene, layers, outlines = axial
    s = trimesh.creation.icosphere(subdivisions=4, radius=12.0)
    centre = np.array([18.0, 12.0, -1.0])
    layer = layers.append(MeshLayer(Mesh(np.asarray(s.vertices) + centre, s.faces, name="ball", color=MAGENTA)))
    assert not layer.outline  # not a bone or a fitted body: no outline unless asked
    view.set_slice(8)  # through the centre
    assert colour_fraction(ui.grab(view), MAGENTA) == 0.0
    layer.outline = True
    for index in (8, 10):  # S = -1 (radius 12) and S = 5 (radius sqrt(144 - 36))
        view.set_slice(index)
        px = ui.grab(view)
        z = scene.canonical_to_world([index, 0, 0])[2]
        r = np.sqrt(12.0 ** 2 - (z - centre[2]) ** 2)
        for a in np.linspace(0, 2 * np.pi, 8, endpoint=False):
            p = centre + [r * np.cos(a), r * np.sin(a), z - centre[2]]
            assert colour_near(px, view.widget_pos_at_world(p), MAGENTA), (index, a)
        inner = centre + [0.6 * r, 0.0, z - centre[2]]
        assert not colour_near(px, view.widget_pos_at_world(inner), MAGENTA, r=1)
    layer.color = (0, 255, 255)
    px = ui.grab(view)
    assert colour_fraction(px, MAGENTA) == 0.0 and colour_fraction(px, (0, 255, 255)) > 0.002
    layer.visible = False
    assert colour_fraction(ui.grab(view), (0, 255, 255)) == 0.0
    layer.visible = True
    layers.remove(layer)
    assert colour_fraction(ui.grab(view), (0, 255, 255)) == 0.0 and layer.uid not in outlines.outlines


def test_every_orientation_cuts_through_the_same_box(qtbot, volume_study_no_mesh, ui):
    layers = LayerList([ImageLayer(volume_study_no_mesh.images[0])])
    scene = GridScene(layers, "volume")
    layers.append(MeshLayer(box((5.0, 0.0, -10.0), (30.0, 20.0, 15.0), name="Bones")))  # outlined by name
    views = [SliceView(o, scene) for o in ("axial", "coronal", "sagittal")]
    for v in views:
        qtbot.addWidget(v)
        v.resize(260, 260)
        v.show()
        qtbot.waitExposed(v)
    attach_mesh_outlines(views)
    scene.set_cursor_world((17.0, 10.0, 2.0))  # inside the box: every view cuts it
    try:
        for v in views:
            px = ui.grab(v)
            assert colour_fraction(px, MAGENTA) > 0.002, v.orientation
            c = scene.cursor_world()
            edge = {"axial": (5.0, c[1], c[2]), "coronal": (c[0], c[1], -10.0), "sagittal": (c[0], 20.0, c[2])}
            assert colour_near(px, v.widget_pos_at_world(edge[v.orientation]), MAGENTA), v.orientation
    finally:
        for v in views:
            v.shutdown()


def test_the_dxa_view_shows_the_projected_box_outline(qtbot, dxa_study, ui):
    layers = LayerList(dxa_layers(dxa_study.dxa))
    scene = GridScene(layers, "dxa")
    dv = DxaView(scene)
    qtbot.addWidget(dv)
    dv.resize(400, 500)
    dv.show()
    qtbot.waitExposed(dv)
    bv = dv.bone_view
    outlines = MeshOutlines(bv)
    g = dxa_study.dxa.geometry  # columns +L 1.5 mm from x = -30, rows 2 mm down from S = 60
    mesh = box((-21.0, -80.0, -40.0), (0.0, 90.0, 30.0))  # projected: x -21..0, z -40..30 (any y)
    layer = layers.append(MeshLayer(mesh, outline=True))
    try:
        bv.render_now()
        qtbot.waitUntil(lambda: not outlines.pending, timeout=5000)
        px = ui.grab(bv)
        y = g.origin[1]
        # at the box's projected edges (the outline runs half a DXA pixel outside the covered
        # pixel centres: up to 0.75 mm, about 3 screen pixels here), not inside
        for p in ((-21.0, y, -5.0), (0.0, y, -5.0), (-10.5, y, 30.0), (-10.5, y, -40.0)):
            assert colour_near(px, bv.widget_pos_at_world(p), MAGENTA, r=5), p
        assert not colour_near(px, bv.widget_pos_at_world((-10.5, y, -5.0)), MAGENTA, r=10)
        seg = outlines.segments(layer).reshape(-1, 2)
        world = np.array([scene.canonical_to_world(bv.plane.to_canonical(X, Y, bv.index)) for X, Y in seg])
        dx = np.minimum(np.abs(world[:, 0] + 21.0), np.abs(world[:, 0]))
        dz = np.minimum(np.abs(world[:, 2] + 40.0), np.abs(world[:, 2] - 30.0))
        assert (np.minimum(dx / 1.5, dz / 2.0) <= 0.5 + 1e-6).all()  # within half a pixel of the edges
        layer.outline = False
        assert colour_fraction(ui.grab(bv), MAGENTA) == 0.0
    finally:
        for v in dv.views:
            v.shutdown()


def test_outlines_default_on_for_bones_and_fits_and_toggle_in_the_layer_panel(window, volume_study, qtbot, ui):
    from PySide6.QtCore import Qt

    from intus.app.model.layers import layers_from_result

    m = box((5.0, 0.0, -10.0), (30.0, 20.0, 15.0), name="femur_r")
    assert [l.outline for l in layers_from_result({"bone_meshes": [m], "skin": m})] == [True, False]
    assert MeshLayer(box((0, 0, 0), (1, 1, 1), name="Bones (MRI)")).outline
    assert MeshLayer(box((0, 0, 0), (1, 1, 1), name="DXA body fit")).outline
    window.set_study(volume_study)
    layer = window.doc.layers.by_name("body")  # a plain surface: not outlined by default
    assert not layer.outline
    item = window.layer_panel.items[layer.uid].child(0)
    assert item.text(0) == "outline in slices" and item.checkState(0) == Qt.Unchecked
    view = window.axial
    assert view.mesh_outlines is not None and len(view.mesh_outlines.segments(layer)) == 0
    item.setCheckState(0, Qt.Checked)  # the user ticks it
    assert layer.outline
    px = ui.grab(view)
    assert len(view.mesh_outlines.segments(layer)) > 0
    assert (np.abs(px.astype(int) - layer.color).max(axis=2) <= 40).mean() > 0.002
    layer.outline = False  # the model drives the checkbox too
    assert item.checkState(0) == Qt.Unchecked
    assert len(ui.grab(view)) and len(view.mesh_outlines.segments(layer)) == 0
