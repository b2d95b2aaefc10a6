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


def test_a_group_layer_is_one_row_with_a_checkable_row_per_part_and_hide_all(qtbot, volume_study):
    import numpy as np

    from intus.app.model.layers import MeshGroupLayer
    from intus.engine.mesh import Mesh

    panel = LayerPanel()
    qtbot.addWidget(panel)
    meshes = [Mesh(np.eye(3) + i, [[0, 1, 2]], name=f"rib {i}") for i in range(12)]
    group = MeshGroupLayer("bones", meshes)
    layers = LayerList([ImageLayer(volume_study.images[0])])
    panel.set_layers(layers)
    layers.append(group)
    assert panel.tree.topLevelItemCount() == 2
    row = panel.items[group.uid]
    assert row.childCount() == 12 and row.child(3).text(0) == "rib 3" and not row.isExpanded()
    # view -> model: a part's checkbox, the group's checkbox, the hide / show all button
    part = group.children[3]
    panel.items[part.uid].setCheckState(0, Qt.Unchecked)
    assert not part.visible and group.visible and sum(group.visibility) == 11
    panel.tree.setCurrentItem(panel.items[part.uid])
    assert panel.current_layer() is group
    button = panel.editors[group.uid]
    assert button.text() == "Hide all"
    button.click()
    assert not any(group.visibility) and button.text() == "Show all"
    assert all(row.child(n).checkState(0) == Qt.Unchecked for n in range(12))
    button.click()
    assert all(group.visibility) and button.text() == "Hide all"
    row.setCheckState(0, Qt.Unchecked)
    assert not group.visible
    # model -> view
    group.children[5].visible = False
    assert panel.items[group.children[5].uid].checkState(0) == Qt.Unchecked
    group.children[5].color = (1, 2, 3)  # the swatch follows (no error for a part)
    layers.remove(group)
    assert panel.tree.topLevelItemCount() == 1 and part.uid not in panel.items
