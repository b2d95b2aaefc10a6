"""An RGB DICOM opened in the main window is drawn in its colours (pixels read back from
the slice view), labels still overlay it, the window applies to every channel alike and
the value readout gives R,G,B."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from intus.app.main_window import MainWindow
from intus.app.model.layers import LabelLayer
from intus.engine.labels import LabelMap, LabelTable

SC_RGB = Path(importlib.util.find_spec("data_store").origin).parent / "data" / "SC_rgb.dcm"  # pydicom-data
#: SC_rgb.dcm: ten horizontal bands, 10 rows each, of these colours (top to bottom)
BANDS = [(255, 0, 0), (255, 128, 128), (0, 255, 0), (128, 255, 128), (0, 0, 255),
         (128, 128, 255), (0, 0, 0), (64, 64, 64), (192, 192, 192), (255, 255, 255)]


def _voxel_to_widget(view, j: int, i: int):
    """Widget pixel of voxel (row j, column i) of the 2-D image, through the view's own
    world -> widget mapping (checked back through ``canonical_at``)."""
    sc = view.scene
    world = sc.reference.geometry.index_to_world([i, j, 0])
    pos = view.widget_pos_at_world(world)
    back = view.canonical_at(pos)
    assert back is not None
    in_plane = [a for a in range(3) if a != view.axis]
    assert np.abs(np.asarray(back)[in_plane] - sc.world_to_canonical(world)[in_plane]).max() < 0.5
    return pos


@pytest.fixture
def rgb_window(window: MainWindow, qtbot):
    window.resize(1000, 800)
    window.show()
    qtbot.waitExposed(window)
    h = window.open_path(SC_RGB)
    qtbot.waitUntil(lambda: h.done, timeout=10000)
    assert h.state == "finished", h.error
    img = window.doc.study.images[0]
    assert img.rgb and img.array.shape == (1, 100, 100, 3)
    view = window.axial
    view.resize(400, 400)
    qtbot.wait(10)
    return window, view


def test_rgb_dicom_is_drawn_in_colour(rgb_window, ui):
    window, view = rgb_window
    px = ui.grab(view)
    pos = [_voxel_to_widget(view, 5 + 10 * n, 50) for n in range(10)]
    got = [px[int(round(p.y())), int(round(p.x()))].astype(int) for p in pos]
    for rgb, want in zip(got, BANDS):
        assert np.abs(rgb - np.array(want)).max() <= 3, (rgb, want)

    # the window/level applies to all channels alike (contrast limits, as napari)
    layer = next(l for l in window.doc.layers if l.kind == "image")
    assert layer.limits == (0.0, 255.0)
    layer.window, layer.level = 127.5, 63.75  # 0..127.5 -> 0..255
    px = ui.grab(view)
    got = px[int(round(pos[1].y())), int(round(pos[1].x()))].astype(int)  # (255, 128, 128)
    assert np.abs(got - np.array([255, 255, 255])).max() <= 3
    got = px[int(round(pos[7].y())), int(round(pos[7].x()))].astype(int)  # (64, 64, 64)
    assert np.abs(got - np.array([128, 128, 128])).max() <= 3
    layer.window, layer.level = layer.auto_window

    # the value readout shows R,G,B
    info = view.hover_info(pos[0])
    text = MainWindow.hover_text(info)
    assert "R,G,B 255,0,0" in text


def test_labels_overlay_an_rgb_layer(rgb_window, ui, qtbot):
    window, view = rgb_window
    img = window.doc.study.images[0]
    data = np.zeros(img.shape, np.uint8)
    data[:, 60:70, :] = 1  # the dark band (0, 0, 0) labelled
    lm = LabelMap(data, img.geometry, LabelTable.default_for(data), name="mark")
    layer = window.doc.add(LabelLayer(lm, space="volume"))  # a 2-D map defaults to the DXA space
    qtbot.waitUntil(lambda: view.index >= 0 and layer in view.members(), timeout=3000)
    qtbot.wait(20)
    px = ui.grab(view)
    over = _voxel_to_widget(view, 65, 50)
    label_rgb = px[int(round(over.y())), int(round(over.x()))].astype(int)
    a = float(layer.alphas()[1]) / 255.0
    want = np.array(layer.colors()[1], dtype=float) * a  # the label over the black band
    assert a > 0.1 and np.abs(label_rgb - want).max() <= 4, (label_rgb, want)
    red = _voxel_to_widget(view, 5, 50)
    assert np.abs(px[int(round(red.y())), int(round(red.x()))].astype(int) - [255, 0, 0]).max() <= 3
    window.doc.layers.remove(layer)


def test_volume_rendering_of_an_rgb_layer_uses_its_luminance(rgb_window, ui):
    window, view = rgb_window
    window.view3d.set_volume_rendering(True)
    try:
        vol = window.view3d._volume
        assert vol is not None and window.view3d.volume_layer.image.rgb
        scalars = vol.GetMapper().GetInput().GetPointData().GetScalars()
        assert scalars.GetNumberOfComponents() == 1  # luminance, not 3 interleaved channels
        assert scalars.GetRange()[1] == pytest.approx(255.0, abs=0.01)
        ui.grab(window.view3d)
    finally:
        window.view3d.set_volume_rendering(False)


def test_the_dxa_view_draws_an_rgb_layer_in_colour(qtbot, ui):
    from intus.app.model.layers import ImageLayer, LayerList
    from intus.app.model.scene import GridScene
    from intus.app.views.dxa_view import DxaView
    from intus.engine.geometry import Geometry
    from intus.engine.image import Image
    from intus.engine.io import dicom

    src = dicom.read_file(SC_RGB)  # as a DXA export saved as a screen image: a coronal plane
    coronal = Geometry(spacing=np.array([0.5, 0.5, 1.0]),
                       direction=np.column_stack([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]))
    img = Image(src.array, coronal, name="DXA screen export", rgb=True)
    layers = LayerList([ImageLayer(img, space="dxa")])
    view = DxaView(GridScene(layers, "dxa"))
    qtbot.addWidget(view)
    view.resize(400, 400)
    view.show()
    qtbot.waitExposed(view)
    try:
        bone = view.bone_view
        qtbot.waitExposed(bone)
        qtbot.waitUntil(lambda: bone.width() > 100 and bone.height() > 100, timeout=3000)
        bone.reset_camera()
        px = ui.grab(bone)
        for n in (0, 2, 4, 7):
            p = _voxel_to_widget(bone, 5 + 10 * n, 50)
            got = px[int(round(p.y())), int(round(p.x()))].astype(int)
            assert np.abs(got - np.array(BANDS[n])).max() <= 3, (n, got)
    finally:
        for v in view.views:
            v.shutdown()
