"""A slice view on its own: one reused RGBA buffer, coalesced renders, clean shutdown."""
from __future__ import annotations

import numpy as np

from intus.app.model.layers import ImageLayer, LabelLayer, LayerList
from intus.app.model.scene import GridScene
from intus.app.views.slice_view import SliceView


def shown_view(qtbot, study, orientation: str):
    """A 300x300 slice view of the study's image and labels, shown: (layers, scene, view)."""
    layers = LayerList([ImageLayer(study.images[0]), LabelLayer(study.labels[0])])
    scene = GridScene(layers, "volume")
    view = SliceView(orientation, scene)
    qtbot.addWidget(view)
    view.resize(300, 300)
    view.show()
    qtbot.waitExposed(view)
    return layers, scene, view


def test_slice_changes_reuse_the_vtk_buffer_and_renders_coalesce(qtbot, volume_study, ui):
    layers, scene, view = shown_view(qtbot, volume_study, "coronal")
    qtbot.wait(10)
    array, buffer = view._vtk_array, view._rgba
    seen = set()
    for _ in range(5):
        view.step(1)
        seen.add(view.index)
        assert view._vtk_array is array and view._rgba is buffer  # nothing re-allocated
    assert len(seen) == 5
    n = view.render_count
    qtbot.wait(20)
    assert view.render_count == n + 1  # five changes, one render
    # the buffer holds exactly the composed slice shown on screen
    expected = scene.plane("coronal").extract(scene.canonical(layers[0]), view.index)
    lo, hi = layers[0].limits
    assert view._rgba.shape[:2] == expected.shape
    gray = np.clip((expected - lo) * 255.0 / (hi - lo), 0, 255).astype(np.uint8)
    outside_label = scene.plane("coronal").extract(scene.canonical(layers[1]), view.index) == 0
    assert np.abs(view._rgba[..., 0][outside_label].astype(int) - gray[outside_label]).max() <= 1
    view.shutdown()
    assert not view.alive
    view.step(1)  # a dead view ignores changes instead of crashing
    view.repaint()


def _composed_from_volume(view, scene, layers):
    """The RGBA the view should hold, composed from slices of the volumes themselves."""
    from intus.app.model.render.compose import ImagePlane, LabelPlane, colormap_lut, compose

    pl = scene.plane(view.orientation)
    img, lab = layers
    lo, hi = img.limits
    planes = [ImagePlane(pl.extract(scene.canonical(img), view.index), lo, hi, colormap_lut(img.colormap), img.opacity),
              LabelPlane(pl.extract(scene.canonical(lab), view.index), lab.colors(), lab.alphas())]
    return compose(planes, np.empty_like(view._rgba))


def test_sagittal_slices_come_from_a_contiguous_copy_that_follows_edits(qtbot, volume_study):
    layers, scene, view = shown_view(qtbot, volume_study, "sagittal")
    view.slice_cache.wait()
    assert all(view.slice_cache.ready(l.uid) for l in layers)
    for n in (1, 1, -3):
        view.step(n)
        np.testing.assert_array_equal(view._rgba, _composed_from_volume(view, scene, layers))
    # an edit on this slice, reported with its box (as the editor does): the copy follows
    lab = layers[1]
    zyx = scene.cursor.copy()
    ijk = np.rint(scene.view.canonical_to_ijk(zyx, scene.shape)).astype(int)
    box = tuple(slice(max(int(c) - 2, 0), int(c) + 3) for c in ijk[::-1])
    lab.array[box] = 2
    scene.data_changed(lab, box)
    np.testing.assert_array_equal(view._rgba, _composed_from_volume(view, scene, layers))
    view.step(1)
    view.step(-1)
    np.testing.assert_array_equal(view._rgba, _composed_from_volume(view, scene, layers))
    # an edit anywhere (no box): the copy is dropped, slices still right
    lab.array[...] = 0
    scene.data_changed(lab, None)
    np.testing.assert_array_equal(view._rgba, _composed_from_volume(view, scene, layers))
    view.shutdown()
