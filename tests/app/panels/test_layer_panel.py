from PySide6.QtCore import Qt

from intus.app.model.layers import ImageLayer, LabelLayer, LayerList, MeshLayer
from intus.app.panels.layer_panel import LayerPanel


def test_panel_mirrors_the_model_both_ways(qtbot, volume_study):
    panel = LayerPanel()
    qtbot.addWidget(panel)
    img, lab, mesh = (ImageLayer(volume_study.images[0]), LabelLayer(volume_study.labels[0]),
                      MeshLayer(volume_study.meshes[0]))
    layers = LayerList([img, lab])
    panel.set_layers(layers)
    layers.append(mesh)
    assert panel.tree.topLevelItemCount() == 3
    # label colours listed under the label map, with the table's names
    item = panel.items[lab.uid]
    assert item.childCount() == 1 and item.child(0).text(0) == "LT (2)"
    # view -> model
    panel.sliders[img.uid].setValue(30)
    assert img.opacity == 0.3
    panel.editors[img.uid].setCurrentText("hot")
    assert img.colormap == "hot"
    panel.items[mesh.uid].setCheckState(0, Qt.Unchecked)
    assert mesh.visible is False
    # model -> view
    lab.opacity = 0.8
    assert panel.sliders[lab.uid].value() == 80
    img.visible = False
    assert panel.items[img.uid].checkState(0) == Qt.Unchecked
    lab.set_label_visible(2, False)
    assert panel.label_item(lab, 2).checkState(0) == Qt.Unchecked
    panel.select(mesh)
    assert panel.current_layer() is mesh
    layers.remove(mesh)
    assert panel.tree.topLevelItemCount() == 2 and mesh.uid not in panel.items
