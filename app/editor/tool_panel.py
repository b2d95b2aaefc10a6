"""The Segment Editor dock: the label map being edited, its labels, the tools and their
settings. Every widget calls the :class:`~app.editor.controller.EditorController`; the
panel redraws itself from the controller's ``state_changed``."""
from __future__ import annotations

import math

from PySide6.QtCore import Qt
from PySide6.QtWidgets import (QCheckBox, QComboBox, QDockWidget, QDoubleSpinBox, QFormLayout, QGridLayout,
                               QGroupBox, QHBoxLayout, QLabel, QListWidget, QListWidgetItem, QMenu,
                               QPushButton, QScrollArea, QSlider, QSpinBox, QToolButton, QVBoxLayout, QWidget)

from ..model.layers import LabelLayer, LayerList
from ..panels.layer_panel import swatch
from .controller import BRUSH_MAX_MM, BRUSH_MIN_MM, NEW_TABLES, EditorController

SLIDER_STEPS = 1000
SMOOTHING_METHODS = {"median": "Median (majority)", "open": "Open (remove specks)",
                     "close": "Close (fill gaps)", "close_open": "Close, then open"}


def radius_to_slider(r: float) -> int:
    t = math.log(max(r, BRUSH_MIN_MM) / BRUSH_MIN_MM) / math.log(BRUSH_MAX_MM / BRUSH_MIN_MM)
    return int(round(min(max(t, 0.0), 1.0) * SLIDER_STEPS))


def slider_to_radius(v: int) -> float:
    return BRUSH_MIN_MM * (BRUSH_MAX_MM / BRUSH_MIN_MM) ** (v / SLIDER_STEPS)


class SegmentEditorPanel(QDockWidget):
    """Dock of the segment editor of ``controller`` (its window provides the surfaces
    commands)."""

    def __init__(self, controller: EditorController, parent=None) -> None:
        super().__init__("Segment Editor", parent)
        self.setObjectName("segment_editor")
        self.ctl = controller
        self.layers: LayerList | None = None
        self._updating = False
        body = QWidget()
        lay = QVBoxLayout(body)
        lay.setContentsMargins(4, 4, 4, 4)
        lay.addWidget(self._build_map_box())
        lay.addWidget(self._build_labels_box())
        lay.addWidget(self._build_tools_box())
        lay.addWidget(self._build_ops_box())
        lay.addWidget(self._build_files_box())
        lay.addStretch(1)
        scroll = QScrollArea()
        scroll.setWidgetResizable(True)
        scroll.setHorizontalScrollBarPolicy(Qt.ScrollBarAlwaysOff)
        scroll.setWidget(body)
        self.setWidget(scroll)
        controller.state_changed.connect(self.refresh)
        self.refresh()

    # -- building -------------------------------------------------------------------------------
    def _build_map_box(self) -> QGroupBox:
        box = QGroupBox("Label map")
        row = QHBoxLayout(box)
        self.map_combo = QComboBox()
        self.map_combo.setToolTip("The label map being edited")
        self.map_combo.activated.connect(self._on_map_chosen)
        row.addWidget(self.map_combo, 1)
        self.new_button = QToolButton()
        self.new_button.setText("New")
        self.new_button.setToolTip("A new empty label map on the current image's grid")
        self.new_button.setPopupMode(QToolButton.InstantPopup)
        menu = QMenu(self.new_button)
        for key, title in NEW_TABLES.items():
            menu.addAction(title, lambda k=key: self._new_map(k))
        self.new_button.setMenu(menu)
        row.addWidget(self.new_button)
        return box

    def _build_labels_box(self) -> QGroupBox:
        box = QGroupBox("Active label")
        v = QVBoxLayout(box)
        self.label_list = QListWidget()
        self.label_list.setMaximumHeight(130)
        self.label_list.setToolTip("Paint with the selected label; double-click to rename")
        self.label_list.currentItemChanged.connect(self._on_label_chosen)
        self.label_list.itemChanged.connect(self._on_label_renamed)
        v.addWidget(self.label_list)
        row = QHBoxLayout()
        self.add_label_button = QPushButton("Add label")
        self.add_label_button.clicked.connect(lambda: self._call(self.ctl.add_label))
        self.rename_button = QPushButton("Rename")
        self.rename_button.clicked.connect(self._rename_current)
        row.addWidget(self.add_label_button)
        row.addWidget(self.rename_button)
        v.addLayout(row)
        return box

    def _build_tools_box(self) -> QGroupBox:
        box = QGroupBox("Tools")
        v = QVBoxLayout(box)
        row = QHBoxLayout()
        self.tool_buttons: dict[str, QToolButton] = {}
        for name, action in self.ctl.tool_actions.items():
            b = QToolButton()
            b.setDefaultAction(action)
            b.setToolButtonStyle(Qt.ToolButtonTextOnly)
            b.setToolTip(f"{action.toolTip()} ({action.shortcut().toString()})")
            row.addWidget(b)
            self.tool_buttons[name] = b
        v.addLayout(row)
        form = QFormLayout()
        size_row = QHBoxLayout()
        self.size_slider = QSlider(Qt.Horizontal)
        self.size_slider.setRange(0, SLIDER_STEPS)
        self.size_slider.setToolTip("Brush radius ([ smaller, ] bigger)")
        self.size_slider.valueChanged.connect(lambda v: self._set(lambda: self.ctl.set_radius(slider_to_radius(v))))
        self.size_spin = QDoubleSpinBox()
        self.size_spin.setRange(BRUSH_MIN_MM, BRUSH_MAX_MM)
        self.size_spin.setDecimals(1)
        self.size_spin.setSuffix(" mm")
        self.size_spin.valueChanged.connect(lambda r: self._set(lambda: self.ctl.set_radius(r)))
        size_row.addWidget(self.size_slider, 1)
        size_row.addWidget(self.size_spin)
        form.addRow("Brush radius", size_row)
        self.sphere_check = QCheckBox("Sphere (3-D)")
        self.sphere_check.setToolTip("Paint / erase a ball through the neighbouring slices too")
        self.sphere_check.toggled.connect(lambda on: self._set(lambda: self.ctl.set_sphere(on)))
        self.overwrite_check = QCheckBox("Overwrite other labels")
        self.overwrite_check.toggled.connect(lambda on: self._set(lambda: self.ctl.set_overwrite(on)))
        form.addRow(self.sphere_check)
        form.addRow(self.overwrite_check)
        self.threshold_check = QCheckBox("Only intensities in")
        self.threshold_check.setToolTip("Brush and fill change only voxels whose image value is in the range")
        self.threshold_check.toggled.connect(lambda on: self._set(lambda: self.ctl.set_threshold(on=on)))
        self.low_spin, self.high_spin = QDoubleSpinBox(), QDoubleSpinBox()
        for sp, key in ((self.low_spin, "low"), (self.high_spin, "high")):
            sp.setDecimals(1)
            sp.setRange(-1e9, 1e9)
            sp.setKeyboardTracking(False)
            sp.valueChanged.connect(lambda val, k=key: self._set(lambda: self.ctl.set_threshold(**{k: val})))
        self.preview_check = QCheckBox("Preview")
        self.preview_check.setToolTip("Show the voxels in range over the slices")
        self.preview_check.toggled.connect(lambda on: self._set(lambda: self.ctl.set_threshold(preview=on)))
        th = QGridLayout()
        th.addWidget(self.threshold_check, 0, 0, 1, 3)
        th.addWidget(self.low_spin, 1, 0)
        th.addWidget(QLabel("to"), 1, 1)
        th.addWidget(self.high_spin, 1, 2)
        th.addWidget(self.preview_check, 2, 0, 1, 3)
        form.addRow(th)
        self.fill3d_check = QCheckBox("Fill in 3-D (else in the slice)")
        self.fill3d_check.toggled.connect(lambda on: self._set(lambda: self.ctl.set_fill_3d(on)))
        form.addRow(self.fill3d_check)
        v.addLayout(form)
        return box

    def _build_ops_box(self) -> QGroupBox:
        box = QGroupBox("Clean up")
        g = QGridLayout(box)
        self.keep_largest_button = QPushButton("Keep largest island")
        self.keep_largest_button.clicked.connect(lambda: self._call(lambda: self.ctl.remove_islands(keep_largest=True)))
        g.addWidget(self.keep_largest_button, 0, 0, 1, 3)
        self.min_voxels_spin = QSpinBox()
        self.min_voxels_spin.setRange(1, 10_000_000)
        self.min_voxels_spin.setValue(100)
        self.min_voxels_spin.setSuffix(" voxels")
        self.remove_small_button = QPushButton("Remove islands under")
        self.remove_small_button.clicked.connect(
            lambda: self._call(lambda: self.ctl.remove_islands(min_voxels=self.min_voxels_spin.value())))
        g.addWidget(self.remove_small_button, 1, 0, 1, 2)
        g.addWidget(self.min_voxels_spin, 1, 2)
        self.smooth_combo = QComboBox()
        for key, title in SMOOTHING_METHODS.items():
            self.smooth_combo.addItem(title, key)
        self.smooth_radius = QDoubleSpinBox()
        self.smooth_radius.setRange(0.1, 50.0)
        self.smooth_radius.setValue(2.0)
        self.smooth_radius.setSuffix(" mm")
        self.smooth_slice_check = QCheckBox("in slice")
        self.smooth_button = QPushButton("Smooth")
        self.smooth_button.clicked.connect(lambda: self._call(lambda: self.ctl.smooth(
            self.smooth_combo.currentData(), self.smooth_radius.value(), self.smooth_slice_check.isChecked())))
        g.addWidget(self.smooth_combo, 2, 0, 1, 3)
        g.addWidget(self.smooth_radius, 3, 0)
        g.addWidget(self.smooth_slice_check, 3, 1)
        g.addWidget(self.smooth_button, 3, 2)
        self.fill_between_button = QPushButton("Fill between slices")
        self.fill_between_button.setToolTip("Interpolate the active label across the empty slices between "
                                            "painted ones (along the view last painted in)")
        self.fill_between_button.clicked.connect(lambda: self._call(self.ctl.fill_between_slices))
        g.addWidget(self.fill_between_button, 4, 0, 1, 3)
        self.undo_button, self.redo_button = QToolButton(), QToolButton()
        self.undo_button.setDefaultAction(self.ctl.act_undo)
        self.redo_button.setDefaultAction(self.ctl.act_redo)
        g.addWidget(self.undo_button, 5, 0)
        g.addWidget(self.redo_button, 5, 1)
        return box

    def _build_files_box(self) -> QGroupBox:
        box = QGroupBox("Files and surfaces")
        g = QGridLayout(box)
        self.save_button = QPushButton("Save")
        self.save_button.clicked.connect(lambda: self._call(self.ctl.save))
        self.save_as_button = QPushButton("Save As…")
        self.save_as_button.clicked.connect(lambda: self._call(self.ctl.save_as))
        self.open_button = QPushButton("Open…")
        self.open_button.setToolTip("Open a label map into the current study (laid onto the image grid)")
        self.open_button.clicked.connect(lambda: self._call(self.ctl.open_labelmap))
        g.addWidget(self.save_button, 0, 0)
        g.addWidget(self.save_as_button, 0, 1)
        g.addWidget(self.open_button, 0, 2)
        self.surface_smoothing = QSpinBox()
        self.surface_smoothing.setRange(0, 200)
        self.surface_smoothing.setValue(15)
        self.surface_smoothing.setPrefix("smoothing ")
        self.surface_decimate = QDoubleSpinBox()
        self.surface_decimate.setRange(0.0, 0.95)
        self.surface_decimate.setSingleStep(0.1)
        self.surface_decimate.setValue(0.0)
        self.surface_decimate.setPrefix("decimate ")
        g.addWidget(self.surface_smoothing, 1, 0, 1, 2)
        g.addWidget(self.surface_decimate, 1, 2)
        self.surface_button = QPushButton("Make surfaces")
        self.surface_button.setToolTip("Meshes of every label of the active map, shown in the 3-D view")
        self.surface_button.clicked.connect(lambda: self._call(self._window().make_surfaces))
        self.export_button = QPushButton("Export surfaces…")
        self.export_button.clicked.connect(lambda: self._call(self._window().export_surfaces))
        g.addWidget(self.surface_button, 2, 0, 1, 2)
        g.addWidget(self.export_button, 2, 2)
        return box

    def _window(self):
        return self.ctl.win

    def surface_options(self) -> dict:
        return {"smoothing": int(self.surface_smoothing.value()), "decimate": float(self.surface_decimate.value())}

    # -- model ----------------------------------------------------------------------------------
    def set_layers(self, layers: LayerList) -> None:
        if self.layers is not None:
            self.layers.added.disconnect(self._on_layers)
            self.layers.removed.disconnect(self._on_layers)
        self.layers = layers
        layers.added.connect(self._on_layers)
        layers.removed.connect(self._on_layers)
        self.refresh()

    def _on_layers(self, *_args) -> None:
        self.refresh()

    def _call(self, fn):
        from intus.engine.errors import IntusError

        try:
            return fn()
        except IntusError as e:
            self.ctl.win.report_error("Segment Editor", e)
            return None

    def _set(self, fn) -> None:
        if not self._updating:
            self._call(fn)

    def _new_map(self, table: str) -> None:
        self._call(lambda: self.ctl.new_labelmap(table))

    def _on_map_chosen(self, index: int) -> None:
        uid = self.map_combo.itemData(index)
        layer = next((l for l in self.ctl.label_layers if l.uid == uid), None)
        self._call(lambda: self.ctl.activate(layer))
        self.refresh()

    def _on_label_chosen(self, cur: QListWidgetItem | None, _prev) -> None:
        if cur is not None and not self._updating:
            self.ctl.set_active_value(int(cur.data(Qt.UserRole)))

    def _on_label_renamed(self, item: QListWidgetItem) -> None:
        if not self._updating:
            self._call(lambda: self.ctl.rename_label(int(item.data(Qt.UserRole)), item.text()))

    def _rename_current(self) -> None:
        item = self.label_list.currentItem()
        if item is not None:
            self.label_list.editItem(item)

    # -- view -----------------------------------------------------------------------------------
    def refresh(self) -> None:
        self._updating = True
        try:
            ctl, s = self.ctl, self.ctl.active
            self.map_combo.clear()
            self.map_combo.addItem("(none)", None)
            for layer in ctl.label_layers:
                why = ctl.can_edit(layer)
                self.map_combo.addItem(layer.name + (" *" if layer.modified else "") + (" (other grid)" if why else ""),
                                       layer.uid)
                if why:
                    self.map_combo.setItemData(self.map_combo.count() - 1, why, Qt.ToolTipRole)
            if s is not None:
                self.map_combo.setCurrentIndex(max(self.map_combo.findData(s.layer.uid), 0))
            self.label_list.clear()
            if s is not None:
                layer: LabelLayer = s.layer
                for lab in layer.table:
                    it = QListWidgetItem(swatch(lab.color, 14), lab.name)
                    it.setData(Qt.UserRole, lab.value)
                    it.setToolTip(f"value {lab.value}")
                    it.setFlags(it.flags() | Qt.ItemIsEditable)
                    self.label_list.addItem(it)
                    if lab.value == s.editor.active_value:
                        self.label_list.setCurrentItem(it)
            on = s is not None
            for w in (self.label_list, self.add_label_button, self.rename_button, self.keep_largest_button,
                      self.remove_small_button, self.smooth_button, self.fill_between_button, self.save_button,
                      self.save_as_button):
                w.setEnabled(on)
            three_d = on and s.labelmap.shape[0] > 1
            self.surface_button.setEnabled(three_d)
            self.export_button.setEnabled(three_d)
            self.size_slider.setValue(radius_to_slider(ctl.radius_mm))
            self.size_spin.setValue(ctl.radius_mm)
            self.sphere_check.setChecked(ctl.sphere)
            self.overwrite_check.setChecked(ctl.overwrite)
            self.threshold_check.setChecked(ctl.threshold_on)
            has_image = on and s.image_layer is not None
            self.threshold_check.setEnabled(has_image)
            if has_image:
                lo, hi = s.image_layer.value_range
                for sp in (self.low_spin, self.high_spin):
                    sp.setRange(lo, hi)
                    sp.setSingleStep(max((hi - lo) / 100.0, 1e-3))
            self.low_spin.setValue(ctl.threshold[0])
            self.high_spin.setValue(ctl.threshold[1])
            self.preview_check.setChecked(ctl.preview)
            self.fill3d_check.setChecked(ctl.fill_3d)
        finally:
            self._updating = False
