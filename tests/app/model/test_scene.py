import numpy as np

from intus.app.model.layers import ImageLayer, LabelLayer, LayerList
from intus.app.model.scene import CursorMoved, DataChanged, GridScene, LayerChanged, LayersChanged
from intus.engine.geometry import Geometry
from intus.engine.image import Image
from intus.engine.labels import LabelMap, LabelTable


def _scene(volume_study):
    layers = LayerList([ImageLayer(volume_study.images[0]), LabelLayer(volume_study.labels[0])])
    return layers, GridScene(layers, "volume")


def test_canonical_axes_point_to_superior_posterior_left(volume_study):
    _, sc = _scene(volume_study)
    o = sc.canonical_to_world([0, 0, 0])
    dz = sc.canonical_to_world([1, 0, 0]) - o
    dy = sc.canonical_to_world([0, 1, 0]) - o
    dx = sc.canonical_to_world([0, 0, 1]) - o
    sp = volume_study.images[0].geometry.spacing  # (i, j, k)
    np.testing.assert_allclose(dz, [0, 0, sp[2]])
    np.testing.assert_allclose(dy, [0, sp[1], 0])
    np.testing.assert_allclose(dx, [sp[0], 0, 0])
    assert sc.shape_c == tuple(np.array(volume_study.images[0].shape))  # no permutation, flips only
    # the canonical volume holds the same values as the original at the same world point
    img = volume_study.images[0]
    zyx = np.array([3, 7, 11])
    w = sc.canonical_to_world(zyx)
    assert sc.canonical(sc.reference)[tuple(zyx)] == img.value_at_world(w)


def test_cursor_world_round_trip_step_and_clamp(volume_study):
    _, sc = _scene(volume_study)
    events = []
    sc.changed.connect(events.append)
    target = sc.canonical_to_world([4, 5, 6])
    sc.set_cursor_world(target)
    np.testing.assert_allclose(sc.cursor, [4, 5, 6], atol=1e-9)
    np.testing.assert_allclose(sc.cursor_world(), target)
    sc.step(0, 3)
    assert sc.slice_index(0) == 7
    sc.step(0, -100)
    assert sc.slice_index(0) == 0
    assert [type(e) for e in events] == [CursorMoved] * 3
    assert events[-1].cursor == tuple(sc.cursor)


def test_changes_are_typed_events_carrying_what_changed(volume_study):
    """A data change carries its canonical box and the view it came from; nothing is left on
    the scene for listeners to read afterwards."""
    layers, sc = _scene(volume_study)
    events = []
    sc.changed.connect(events.append)
    lab = layers.of_kind("labels")[0]
    origin = object()
    sc.data_changed(lab, (slice(2, 5), slice(0, 4), slice(1, 3)), origin=origin)
    ev = events[-1]
    assert isinstance(ev, DataChanged) and ev.layer is lab and ev.origin is origin
    assert ev.box == sc.box_to_canonical((slice(2, 5), slice(0, 4), slice(1, 3)))
    assert not hasattr(sc, "last_box") and not hasattr(sc, "last_origin")
    sc.data_changed(lab)
    assert events[-1].box is None and events[-1].origin is None
    lab.opacity = 0.25
    assert events[-1] == LayerChanged(lab, "opacity")
    layers.remove(lab)
    assert events[-1] == LayersChanged(lab)


def test_plane_matrix_places_display_points_in_the_world(volume_study):
    _, sc = _scene(volume_study)
    for o in ("axial", "coronal", "sagittal"):
        pl = sc.plane(o)
        m = sc.plane_matrix(o, 5)
        for X, Y in [(0.0, 0.0), (4.5, 3.0), (10.0, 21.0)]:
            expect = sc.canonical_to_world(pl.to_canonical(X, Y, 5))
            np.testing.assert_allclose((m @ [X, Y, 0, 1])[:3], expect, atol=1e-9)


def test_off_grid_label_map_is_resampled_and_values_come_from_original_data():
    g = Geometry(spacing=(1.0, 1.0, 1.0))
    img = Image(np.arange(4 * 5 * 6, dtype=np.float32).reshape(4, 5, 6), g, name="img")
    lab = np.zeros((2, 3, 3), dtype=np.uint8)
    lab[1, 1, 1] = 3
    coarse = Geometry(origin=(0.5, 0.5, 0.5), spacing=(2.0, 2.0, 2.0))
    layers = LayerList([ImageLayer(img), LabelLayer(LabelMap(lab, coarse, LabelTable()))])
    sc = GridScene(layers, "volume")
    assert sc.reference is layers[0]
    res = sc.canonical(layers[1])
    assert res.shape == (4, 5, 6)
    world_of_label = coarse.index_to_world([1, 1, 1])  # (2.5, 2.5, 2.5)
    # nearest resampling: the voxels whose centres are nearest to the labelled coarse voxel
    k, j, i = np.nonzero(res == 3)
    centres = g.index_to_world(np.stack([i, j, k], 1))
    assert np.all(np.abs(centres - world_of_label) <= 1.0 + 1e-9)
    vals = dict((l.name, v) for l, v in sc.values_at([1, 2, 3]))
    assert vals["img"] == img.array[1, 2, 3]


def test_reference_follows_layer_removal():
    g = Geometry()
    a = ImageLayer(Image(np.zeros((2, 3, 4)), g, name="a"))
    b = ImageLayer(Image(np.ones((5, 3, 4)), g, name="b"))
    layers = LayerList([a, b])
    sc = GridScene(layers, "volume")
    assert sc.reference is a
    layers.remove(a)
    assert sc.reference is b and sc.shape_c == (5, 3, 4)
    layers.remove(b)
    assert sc.empty
