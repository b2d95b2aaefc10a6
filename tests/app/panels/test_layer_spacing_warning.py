"""A layer whose file stated no pixel spacing carries a persistent warning in the layer panel."""
import numpy as np
import pydicom

from intus.app.model.layers import ImageLayer, LayerList
from intus.app.panels.layer_panel import LayerPanel, layer_warnings
from intus.engine.geometry import Geometry
from intus.engine.image import Image
from intus.engine.io.dicom_write import write_series


def _series_without_spacing(folder):
    img = Image(np.arange(4 * 12 * 10, dtype=np.int16).reshape(4, 12, 10), Geometry(spacing=(0.8, 0.8, 3.0)),
                name="T1", modality="MR")
    paths = write_series(img, folder, description="T1 no spacing")
    for p in paths:
        ds = pydicom.dcmread(p)
        del ds.PixelSpacing
        ds.save_as(p)
    return folder


def test_opened_dicom_without_pixel_spacing_shows_a_warning_on_its_layer(window, tmp_path, qtbot):
    folder = _series_without_spacing(tmp_path / "bare")
    window.open_path(folder)
    qtbot.waitUntil(lambda: any(isinstance(l, ImageLayer) for l in window.doc.layers), timeout=20000)
    layer = next(l for l in window.doc.layers if isinstance(l, ImageLayer))
    item = window.layer_panel.items[layer.uid]
    assert not item.icon(0).isNull()
    assert "pixel spacing ASSUMED" in item.toolTip(0) and "--spacing" in item.toolTip(0)
    layer.name = "renamed"  # the row is rebuilt: the warning stays
    assert "pixel spacing ASSUMED" in item.toolTip(0) and not item.icon(0).isNull()


def test_an_image_with_a_stated_spacing_has_no_warning(qtbot, volume_study):
    panel = LayerPanel()
    qtbot.addWidget(panel)
    img = ImageLayer(volume_study.images[0])
    panel.set_layers(LayerList([img]))
    assert layer_warnings(img) == [] and panel.items[img.uid].icon(0).isNull()
    assert "ASSUMED" not in panel.items[img.uid].toolTip(0)
