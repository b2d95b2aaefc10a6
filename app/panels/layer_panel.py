"""The layer dock: one row per layer with visibility, opacity and colour map (images) /
colour (meshes); label maps list their labels with colour swatches and a checkbox each; a
mesh group (a prediction's bones) lists its parts, a checkbox each, with a hide / show all button."""
from __future__ import annotations

from PySide6.QtCore import Qt, Signal
from PySide6.QtGui import QColor, QIcon, QPixmap
from PySide6.QtWidgets import (QColorDialog, QComboBox, QDockWidget, QHeaderView, QMenu, QPushButton, QSlider,
                               QStyle, QTreeWidget, QTreeWidgetItem)

from ..model.layers import (COLORMAPS, LABEL_STYLES, ImageLayer, LabelLayer, Layer, LayerList, MeshGroupLayer,
                            MeshLayer)

_KIND_TEXT = {"image": "image", "labels": "labels", "mesh": "mesh", "mesh_group": "meshes"}
#: item data role of a group part's row: the part's (child :class:`MeshLayer`'s) uid
PART_ROLE = Qt.UserRole + 2


def row_text(layer: Layer) -> str:
    """The layer's name, with `` *`` while a label map holds unsaved edits."""
    return layer.name + (" *" if getattr(layer, "modified", False) else "")


def layer_warnings(layer: Layer) -> list[str]:
    """What makes the layer's numbers doubtful, shown for as long as it holds: an image whose
    file stated no pixel spacing (1 mm assumed, :mod:`engine.io.spacing`); a fitted body drawn
    over a scan taken in another position (``frame_warnings``, :mod:`engine.fitting.frame`)."""
    out = list(getattr(layer, "frame_warnings", None) or [])
    image = getattr(layer, "image", None)
    if image is not None and getattr(image, "spacing_assumed", False):
        out.insert(0, "pixel spacing ASSUMED (1 mm): the file has no PixelSpacing, so sizes, areas, "
                   "volumes and fits in mm are unknown; the command line takes --spacing ROW_MM COL_MM")
    return out


def layer_tooltip(layer: Layer) -> str:
    """Name, kind and space, then the layer's warnings (:func:`layer_warnings`); for label
    maps with provenance also the method, parameters, version, time and warnings of what
    made them."""
    text = f"{layer.name} ({_KIND_TEXT.get(layer.kind, layer.kind)}, {layer.space})"
    text = "\n".join([text] + [f"warning: {w}" for w in layer_warnings(layer)])
    prov = getattr(getattr(layer, "labelmap", None), "provenance", None) or {}
    if not isinstance(prov, dict) or not prov:
        return text
    lines = [text]
    if prov.get("method"):
        lines.append(f"method: {prov['method']}")
    params = prov.get("parameters")
    if isinstance(params, dict) and params:
        lines.append("parameters: " + ", ".join(f"{k}={v}" for k, v in params.items()))
    measured = prov.get("measured")
    if isinstance(measured, dict) and measured:
        lines.append("measured: " + ", ".join(f"{k}={_short(v)}" for k, v in measured.items()))
    made = " ".join(str(prov[k]) for k in ("software", "version") if prov.get(k))
    if made or prov.get("time"):
        lines.append(f"made by {made or '?'}" + (f" at {prov['time']}" if prov.get("time") else ""))
    for k in ("source", "recovered_from", "laid_onto_grid"):
        if prov.get(k):
            lines.append(f"{k.replace('_', ' ')}: {prov[k]}")
    for w in prov.get("warnings") or []:
        lines.append(f"warning: {w}")
    return "\n".join(lines)


def _short(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def swatch(rgb, size: int = 12) -> QIcon:
    pm = QPixmap(size, size)
    pm.fill(QColor(*[int(c) for c in rgb]))
    return QIcon(pm)


class LayerPanel(QDockWidget):
    """Shows a :class:`LayerList`; ``current_changed(layer | None)`` on selection."""

    current_changed = Signal(object)

    def __init__(self, parent=None) -> None:
        super().__init__("Layers", parent)
        self.setObjectName("layer_panel")
        self.tree = QTreeWidget(self)
        self.tree.setColumnCount(3)
        self.tree.setHeaderLabels(["Layer", "Opacity", "Display"])
        self.tree.header().setSectionResizeMode(0, QHeaderView.Stretch)
        self.tree.header().setSectionResizeMode(1, QHeaderView.Fixed)
        self.tree.header().setSectionResizeMode(2, QHeaderView.ResizeToContents)
        self.tree.header().resizeSection(1, 70)
        self.tree.header().setStretchLastSection(False)
        self.setWidget(self.tree)
        self.layers: LayerList | None = None
        self.items: dict[int, QTreeWidgetItem] = {}
        self.sliders: dict[int, QSlider] = {}
        self.editors: dict[int, QComboBox | QPushButton] = {}
        self._updating = False
        self.tree.itemChanged.connect(self._on_item_changed)
        self.tree.currentItemChanged.connect(self._on_current)
        #: ``fn(menu, layer)`` that fills a row's context menu (the window's exports, app/exports.py)
        self.menu_filler = None
        self.tree.setContextMenuPolicy(Qt.CustomContextMenu)
        self.tree.customContextMenuRequested.connect(self._on_context_menu)

    # -- model ------------------------------------------------------------------------------
    def set_layers(self, layers: LayerList) -> None:
        if self.layers is not None:
            self.layers.added.disconnect(self._on_added)
            self.layers.removed.disconnect(self._on_removed)
            self.layers.layer_changed.disconnect(self._on_layer_changed)
        self.layers = layers
        self.tree.clear()
        self.items.clear()
        self.sliders.clear()
        self.editors.clear()
        layers.added.connect(self._on_added)
        layers.removed.connect(self._on_removed)
        layers.layer_changed.connect(self._on_layer_changed)
        for layer in layers:
            self._add_row(layer)

    def layer_of(self, item: QTreeWidgetItem | None) -> Layer | None:
        if item is None:
            return None
        while item.parent() is not None:
            item = item.parent()
        uid = item.data(0, Qt.UserRole)
        return next((l for l in (self.layers or []) if l.uid == uid), None)

    def current_layer(self) -> Layer | None:
        return self.layer_of(self.tree.currentItem())

    def select(self, layer: Layer) -> None:
        self.tree.setCurrentItem(self.items[layer.uid])

    def context_menu(self, layer: Layer) -> QMenu:
        """The context menu of ``layer``'s row (filled by :attr:`menu_filler`)."""
        menu = QMenu(self.tree)
        if self.menu_filler is not None:
            self.menu_filler(menu, layer)
        return menu

    def _on_context_menu(self, pos) -> None:
        layer = self.layer_of(self.tree.itemAt(pos))
        if layer is None:
            return
        menu = self.context_menu(layer)
        if menu.actions():
            menu.exec(self.tree.viewport().mapToGlobal(pos))
        menu.deleteLater()

    # -- rows -------------------------------------------------------------------------------
    def _add_row(self, layer: Layer) -> None:
        self._updating = True
        try:
            item = QTreeWidgetItem([row_text(layer), "", ""])
            item.setData(0, Qt.UserRole, layer.uid)
            item.setFlags(item.flags() | Qt.ItemIsUserCheckable)
            item.setCheckState(0, Qt.Checked if layer.visible else Qt.Unchecked)
            item.setToolTip(0, layer_tooltip(layer))
            if layer_warnings(layer):
                item.setIcon(0, self.style().standardIcon(QStyle.SP_MessageBoxWarning))
            self.tree.addTopLevelItem(item)
            self.items[layer.uid] = item
            slider = QSlider(Qt.Horizontal)
            slider.setRange(0, 100)
            slider.setValue(int(round(layer.opacity * 100)))
            slider.setToolTip("opacity")
            slider.valueChanged.connect(lambda v, l=layer: self._set_opacity(l, v))
            self.tree.setItemWidget(item, 1, slider)
            self.sliders[layer.uid] = slider
            if isinstance(layer, ImageLayer):
                self._add_choice(item, layer, "colormap", COLORMAPS, "colour map")
            elif isinstance(layer, MeshLayer):
                btn = QPushButton()
                btn.setIcon(swatch(layer.color, 14))
                btn.setToolTip("mesh colour")
                btn.setFixedWidth(40)
                btn.clicked.connect(lambda _=False, l=layer: self._pick_color(l))
                self.tree.setItemWidget(item, 2, btn)
                self.editors[layer.uid] = btn
                item.setIcon(0, swatch(layer.color))
                child = QTreeWidgetItem(["outline in slices", "", ""])  # MeshLayer.outline
                child.setFlags(child.flags() | Qt.ItemIsUserCheckable)
                child.setCheckState(0, Qt.Checked if layer.outline else Qt.Unchecked)
                child.setToolTip(0, "draw the mesh's contour on the slice views and its projected outline on DXA")
                item.addChild(child)
            elif isinstance(layer, LabelLayer):  # LabelLayer.style: filled, or each label's outline only
                self._add_choice(item, layer, "style", LABEL_STYLES, "draw the labels filled, or their outlines only")
                self._fill_label_rows(item, layer, only_present=True)
                item.setExpanded(len(layer.table) <= 8)
            elif isinstance(layer, MeshGroupLayer):
                self._fill_group_rows(item, layer)
        finally:
            self._updating = False

    def _add_choice(self, item: QTreeWidgetItem, layer: Layer, attr: str, choices, tip: str) -> None:
        """A combo box in the row's third column that sets ``layer.<attr>`` to one of ``choices``."""
        combo = QComboBox()
        combo.addItems(list(choices))
        combo.setCurrentText(getattr(layer, attr))
        combo.setToolTip(tip)
        combo.currentTextChanged.connect(lambda t, l=layer: setattr(l, attr, t))
        self.tree.setItemWidget(item, 2, combo)
        self.editors[layer.uid] = combo

    def _fill_label_rows(self, item: QTreeWidgetItem, layer: LabelLayer, only_present: bool) -> None:
        """One child row per label (only those present, when asked and some are)."""
        item.takeChildren()
        for lab in layer.table:
            if only_present and layer.present and lab.value not in layer.present:
                continue
            child = QTreeWidgetItem([f"{lab.name} ({lab.value})", "", ""])
            child.setIcon(0, swatch(lab.color))
            child.setData(0, Qt.UserRole + 1, lab.value)
            child.setFlags(child.flags() | Qt.ItemIsUserCheckable)
            child.setCheckState(0, Qt.Unchecked if lab.value in layer.hidden else Qt.Checked)
            item.addChild(child)

    def _fill_group_rows(self, item: QTreeWidgetItem, layer: MeshGroupLayer) -> None:
        """One checkable row per part (no widgets: cheap for a hundred bones) and a
        "Hide all" / "Show all" button."""
        btn = QPushButton()
        btn.setToolTip("hide or show every part")
        btn.clicked.connect(lambda _=False, l=layer: self.toggle_all(l))
        self.tree.setItemWidget(item, 2, btn)
        self.editors[layer.uid] = btn
        rows = []
        for c in layer.children:
            child = QTreeWidgetItem([c.name, "", ""])
            child.setIcon(0, swatch(c.color))
            child.setData(0, PART_ROLE, c.uid)
            child.setFlags(child.flags() | Qt.ItemIsUserCheckable)
            child.setCheckState(0, Qt.Checked if c.visible else Qt.Unchecked)
            self.items[c.uid] = child
            rows.append(child)
        item.addChildren(rows)
        self._update_all_button(layer)

    def toggle_all(self, layer: MeshGroupLayer) -> None:
        """Hide every part when any is shown, else show them all (the group's button)."""
        layer.set_all_visible(not any(layer.visibility))

    def _update_all_button(self, layer: MeshGroupLayer) -> None:
        btn = self.editors.get(layer.uid)
        if isinstance(btn, QPushButton):
            btn.setText("Hide all" if any(layer.visibility) else "Show all")

    def label_item(self, layer: LabelLayer, value: int) -> QTreeWidgetItem:
        item = self.items[layer.uid]
        for n in range(item.childCount()):
            if item.child(n).data(0, Qt.UserRole + 1) == value:
                return item.child(n)
        raise KeyError(value)

    def _set_opacity(self, layer: Layer, v: int) -> None:
        if not self._updating:
            layer.opacity = v / 100.0

    def _pick_color(self, layer: MeshLayer) -> None:
        c = QColorDialog.getColor(QColor(*layer.color), self, f"Colour of {layer.name}")
        if c.isValid():
            layer.color = (c.red(), c.green(), c.blue())

    def _on_item_changed(self, item: QTreeWidgetItem, column: int) -> None:
        if self._updating or column != 0:
            return
        layer = self.layer_of(item)
        if layer is None:
            return
        checked = item.checkState(0) == Qt.Checked
        if item.parent() is None:
            layer.visible = checked
        elif isinstance(layer, LabelLayer):
            layer.set_label_visible(int(item.data(0, Qt.UserRole + 1)), checked)
        elif isinstance(layer, MeshGroupLayer):
            uid = item.data(0, PART_ROLE)
            part = next((c for c in layer.children if c.uid == uid), None)
            if part is not None:
                part.visible = checked
        elif isinstance(layer, MeshLayer):
            layer.outline = checked

    def _on_current(self, cur, prev) -> None:
        self.current_changed.emit(self.layer_of(cur))

    # -- model -> view -------------------------------------------------------------------------
    def _on_added(self, layer: Layer, index: int) -> None:
        self._add_row(layer)

    def _on_removed(self, layer: Layer) -> None:
        item = self.items.pop(layer.uid, None)
        self.sliders.pop(layer.uid, None)
        self.editors.pop(layer.uid, None)
        for c in getattr(layer, "children", ()):
            self.items.pop(c.uid, None)
        if item is not None:
            self.tree.takeTopLevelItem(self.tree.indexOfTopLevelItem(item))

    def _on_layer_changed(self, layer: Layer, attr: str) -> None:
        item = self.items.get(layer.uid)
        if item is None:
            return
        self._updating = True
        try:
            if attr == "visible":
                item.setCheckState(0, Qt.Checked if layer.visible else Qt.Unchecked)
                if getattr(layer, "group", None) is not None:
                    self._update_all_button(layer.group)
            elif attr == "opacity" and layer.uid in self.sliders:
                self.sliders[layer.uid].setValue(int(round(layer.opacity * 100)))
            elif attr in ("name", "modified"):
                item.setText(0, row_text(layer))
                item.setToolTip(0, layer_tooltip(layer))
            elif attr in ("colormap", "style") and isinstance(self.editors.get(layer.uid), QComboBox):
                self.editors[layer.uid].setCurrentText(getattr(layer, attr))  # type: ignore[attr-defined]
            elif attr == "color" and isinstance(layer, MeshLayer):
                item.setIcon(0, swatch(layer.color))
                btn = self.editors.get(layer.uid)
                if isinstance(btn, QPushButton):
                    btn.setIcon(swatch(layer.color, 14))
            elif attr == "outline" and isinstance(layer, MeshLayer) and item.childCount():
                item.child(0).setCheckState(0, Qt.Checked if layer.outline else Qt.Unchecked)
            elif attr == "table" and isinstance(layer, LabelLayer):
                self._fill_label_rows(item, layer, only_present=False)  # an edited table: all of it
            elif attr == "hidden" and isinstance(layer, LabelLayer):
                for n in range(item.childCount()):
                    ch = item.child(n)
                    v = int(ch.data(0, Qt.UserRole + 1))
                    ch.setCheckState(0, Qt.Unchecked if v in layer.hidden else Qt.Checked)
        finally:
            self._updating = False
