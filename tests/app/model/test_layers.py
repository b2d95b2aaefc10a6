import numpy as np

from intus.app.model.layers import (ImageLayer, LabelLayer, LayerList, MeshGroupLayer, MeshLayer, Signal, layers_from_result,
                        layers_from_study)
from intus.engine.geometry import Geometry
from intus.engine.image import Image
from intus.engine.labels import Label, LabelMap, LabelTable
from intus.engine.mesh import Mesh


def test_signal_connect_emit_disconnect():
    s, got = Signal(), []
    fn = s.connect(lambda *a: got.append(a))
    s.emit(1, "x")
    s.disconnect(fn)
    s.emit(2, "y")
    assert got == [(1, "x")]


def test_layer_attribute_changes_are_observed_once_and_forwarded_by_the_list():
    img = Image(np.arange(1000, dtype=np.float32).reshape(10, 10, 10), name="ramp")
    layer = ImageLayer(img)
    layers = LayerList([layer])
    seen, forwarded = [], []
    layer.changed.connect(lambda l, a: seen.append(a))
    layers.layer_changed.connect(lambda l, a: forwarded.append((l.name, a)))
    layer.visible = False
    layer.visible = False  # unchanged: no event
    layer.set_window_level(10, 20)
    assert seen == ["visible", "window", "level"]
    assert forwarded[0] == ("ramp", "visible")


def test_image_auto_window_is_the_1_99_percentile_range():
    a = np.random.default_rng(0).normal(50, 10, size=(8, 16, 16)).astype(np.float32)
    layer = ImageLayer(Image(a))
    p1, p99 = np.percentile(a, [1, 99])
    lo, hi = layer.limits
    np.testing.assert_allclose([lo, hi], [p1, p99], rtol=1e-5)
    assert layer.value_range == (float(a.min()), float(a.max()))
    layer.set_window_level(1, 2)
    layer.reset_window()
    np.testing.assert_allclose(layer.limits, [p1, p99], rtol=1e-5)


def test_label_layer_alphas_hidden_values_and_missing_table_entries():
    arr = np.zeros((2, 3, 4), dtype=np.uint8)
    arr[0, 0, 0], arr[1, 2, 3] = 1, 7
    table = LabelTable([Label(1, "one", (255, 0, 0))])
    layer = LabelLayer(LabelMap(arr, Geometry(), table, name="lab"), opacity=0.5)
    assert layer.present == {1, 7}
    assert layer.table.by_value(7) is not None  # a colour was made up for the unlisted value
    a = layer.alphas()
    assert a[0] == 0 and a[1] == 128 and a[7] == 128 and a[2] == 0
    layer.set_label_visible(7, False)
    assert layer.alphas()[7] == 0 and layer.hidden == {7}
    assert tuple(layer.colors()[1]) == (255, 0, 0)
    assert layer.space == "volume"
    flat = LabelLayer(LabelMap(arr[:1], Geometry(), table))
    assert flat.space == "dxa"


def test_layers_from_study_and_from_nested_results(volume_study, dxa_study):
    layers = layers_from_study(volume_study)
    assert [l.kind for l in layers] == ["image", "labels", "mesh"]
    d = layers_from_study(dxa_study)
    assert [(l.kind, getattr(l, "role", "")) for l in d] == [("image", "dxa_bone"), ("image", "dxa_soft"),
                                                            ("labels", "")]
    m = Mesh(np.eye(3), [[0, 1, 2]], name="tri")
    found = layers_from_result({"bone_meshes": [m, m], "pose": np.zeros(3), "x": {"y": (m,)}})
    assert [type(l) for l in found] == [MeshGroupLayer, MeshLayer]  # several meshes: one group
    assert found[0].name == "bone meshes" and found[0].meshes == [m, m]
    assert all(c.outline for c in found[0].children)  # bones: outlined


def test_a_group_layer_has_parts_with_their_own_visibility_and_forwards_their_changes():
    meshes = [Mesh(np.eye(3) + i, [[0, 1, 2]], name=f"bone {i}", color=(10 * i, 0, 0)) for i in range(5)]
    group = MeshGroupLayer("bones", meshes)
    layers = LayerList([group])
    seen = []
    layers.layer_changed.connect(lambda l, a: seen.append((l, a)))
    assert len(layers) == 1 and len(layers.meshes()) == 5 and group.names == [m.name for m in meshes]
    part = group.child("bone 2")
    assert part.group is group and part.color == (20, 0, 0) and part.drawn
    part.visible = False
    assert seen == [(part, "visible")] and group.visibility == [True, True, False, True, True]
    group.visible = False  # the whole group: every part undrawn, their own flags kept
    assert not any(c.drawn for c in group.children) and group.visibility[0]
    group.hide_all()
    assert group.visibility == [False] * 5
    group.show_all()
    assert group.visible and all(c.drawn for c in group.children)
    group.opacity = 0.5
    part.opacity = 0.5
    assert part.drawn_opacity == 0.25
    group.visibility = [True, False, True, False, True]
    assert [c.visible for c in group.children] == [True, False, True, False, True]
