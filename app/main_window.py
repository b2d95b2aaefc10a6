"""The Intus main window: menus, the volume (2x2) and DXA layouts, layer and log docks,
status bar with value / LPS position and job progress."""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Callable

import numpy as np

from PySide6.QtCore import QSettings, Qt, QTimer
from PySide6.QtGui import QAction, QKeySequence
from PySide6.QtWidgets import (QComboBox, QFileDialog, QGridLayout, QInputDialog, QLabel, QMainWindow,
                               QMessageBox, QProgressBar, QPushButton, QTabWidget, QToolBar, QWidget)

from intus.engine.errors import InputError, IntusError, JobCancelled, ModelError
from intus.engine.jobs import Job

from .model.document import Document, build_document
from .editor import segment_menu
from .editor.controller import EditorController
from .editor.tool_panel import SegmentEditorPanel
from .fitting.menu import install_fitting
from .jobs import JobHandle, JobRunner
from .model.layers import ImageLayer, Layer, layers_from_result, majority_space
from .panels.layer_panel import LayerPanel
from .panels.log_panel import LogPanel
from .panels.stats_panel import StatsPanel
from .predictors import PredictorDoor
from .views.dxa_view import DXA_MODE_TITLES, DXA_MODES, DxaView
from .views.slice_view import SliceView
from .views.volume_view import VolumeView

log = logging.getLogger(__name__)

MAX_RECENT = 10
#: seconds between autosaves of edited label maps (setting ``editor/autosave_s``)
AUTOSAVE_S = 5.0
#: window/level presets: name -> (window, level) in the image's units, "auto", "full" or
#: ("pct", low %, high %) (percentiles of the image's intensities: MR has no absolute scale)
WL_PRESETS: dict[str, Any] = {
    "Auto (1–99 %)": "auto",
    "Full range": "full",
    "T1 body": ("pct", 0.5, 99.5),
    "Fat": ("pct", 50.0, 99.9),
    "Soft tissue 400/40": (400.0, 40.0),
    "Lung 1500/-600": (1500.0, -600.0),
    "Bone 2000/300": (2000.0, 300.0),
    "Brain 80/40": (80.0, 40.0),
}
CT_ONLY = ("Soft tissue 400/40", "Lung 1500/-600", "Bone 2000/300", "Brain 80/40")
MR_ONLY = ("T1 body", "Fat")
#: what the preset box shows when the window/level matches none of its presets (after a drag)
CUSTOM_PRESET = "Custom"


def presets_for(modality: str) -> list[str]:
    """Names of the :data:`WL_PRESETS` that suit an image of DICOM ``modality`` ("CT": the
    Hounsfield presets; "MR": the percentile ones; others: auto and full range only)."""
    m = (modality or "").upper()
    return [n for n in WL_PRESETS
            if (n not in CT_ONLY or m == "CT") and (n not in MR_ONLY or m == "MR")]


def preset_window(layer: ImageLayer, name: str) -> tuple[float, float]:
    """(window, level) of preset ``name`` for ``layer``, in the image's intensity units."""
    p = WL_PRESETS[name]
    if p == "auto":
        return layer.auto_window
    if p == "full":
        lo, hi = layer.value_range
        return (max(hi - lo, 1e-6), (hi + lo) / 2)
    if p[0] == "pct":
        return layer.percentile_window(p[1], p[2])
    return (float(p[0]), float(p[1]))


def series_choices(summaries: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """What to offer for a DICOM folder: each volume series, and the DXA series (soft
    tissue + bone images, loaded together by picking any of them) as one entry."""
    volumes = [s for s in summaries if not s.get("is_dxa")]
    dxa = [s for s in summaries if s.get("is_dxa")]
    if dxa:
        volumes.append({**dxa[0], "description": "DXA scan (" + " + ".join(
            str(s.get("description") or s.get("number")) for s in dxa) + ")",
            "files": sum(int(s.get("files") or 0) for s in dxa)})
    return volumes


def format_lps(xyz) -> str:
    """``"L 12.3  P -40.0  S 102.5"``: signed coordinates (mm) along +L, +P, +S."""
    x, y, z = (round(float(v), 1) + 0.0 for v in xyz)  # + 0.0: no "-0.0"
    return f"L {x:.1f}  P {y:.1f}  S {z:.1f}"


def format_value(v: float | int | tuple) -> str:
    if isinstance(v, tuple):  # an RGB image
        return "R,G,B " + ",".join(str(int(x)) for x in v)
    if isinstance(v, int) or float(v).is_integer():
        return str(int(v))
    return f"{v:.5g}"


class MainWindow(QMainWindow):
    """The workbench window. ``registry`` (an :class:`engine.predictors.Registry`) is found
    through entry points on first use unless given; ``settings`` default to the user's.
    Edited label maps autosave every ``autosave_s`` seconds (default: setting
    ``editor/autosave_s``, else :data:`AUTOSAVE_S`) into ``recovery_dir`` (default
    :func:`engine.paths.recovery_dir`); on first show the window offers to restore what a
    crashed session left there."""

    def __init__(self, registry=None, settings: QSettings | None = None, parent=None, *,
                 recovery_dir: str | Path | None = None, autosave_s: float | None = None) -> None:
        super().__init__(parent)
        self.setWindowTitle("Intus")
        self._title_base = "Intus"
        self._recovery_offered = False
        self.resize(1280, 860)
        self._registry = registry
        self.settings = settings if settings is not None else QSettings("Intus", "Intus")
        self.runner = JobRunner(self)
        self.notifications: list[tuple[str, str, str]] = []  # (level, title, message)
        self._boxes: list[QMessageBox] = []
        self._maximized: int | None = None
        self._closing = False
        self.doc = Document.empty()

        self.log_panel = LogPanel(self)
        self.addDockWidget(Qt.BottomDockWidgetArea, self.log_panel)
        self.layer_panel = LayerPanel(self)
        self.addDockWidget(Qt.LeftDockWidgetArea, self.layer_panel)
        self.layer_panel.current_changed.connect(lambda _l: self._update_presets())

        self._build_central()
        self._build_status_bar()
        self._build_actions()
        self._build_editor(recovery_dir, autosave_s)
        install_fitting(self)  # fit dock, mesh outlines on the slice views, Generate phantom
        self._build_menus_and_toolbar()
        from .views.tools.install import install_tools

        install_tools(self)  # ruler, angle, landmarks (win.tools, win.measure), Measurements dock
        from .views.tools.handles import install_handles

        install_handles(self)  # drag handles on a skeleton prediction (win.handles), undo shared with the editor
        self.setAcceptDrops(True)
        self.set_document(self.doc)
        self.resizeDocks([self.layer_panel], [330], Qt.Horizontal)
        self.resizeDocks([self.log_panel], [130], Qt.Vertical)

    def _build_editor(self, recovery_dir: str | Path | None, autosave_s: float | None) -> None:
        from intus.engine.paths import recovery_dir as default_recovery_dir

        if autosave_s is None:
            try:
                autosave_s = float(self.settings.value("editor/autosave_s", AUTOSAVE_S))
            except (TypeError, ValueError):
                autosave_s = AUTOSAVE_S
        self.editor = EditorController(self, recovery_dir or default_recovery_dir(), autosave_s)
        for v in self.all_slice_views:
            self.editor.attach_view(v)
        self.editor_panel = SegmentEditorPanel(self.editor, self)
        self.addDockWidget(Qt.LeftDockWidgetArea, self.editor_panel)
        self.tabifyDockWidget(self.layer_panel, self.editor_panel)
        self.stats_panel = StatsPanel(self)
        self.addDockWidget(Qt.LeftDockWidgetArea, self.stats_panel)
        self.tabifyDockWidget(self.editor_panel, self.stats_panel)  # Layers | Segment Editor | Statistics
        self.layer_panel.raise_()
        self.editor.state_changed.connect(self._on_editor_state)
        self.editor.edited.connect(lambda _s, _b: self.stats_panel.schedule())
        self.editor.edited.connect(lambda _s, _b: self.doc.mark_modified())  # a stroke, undo or redo
        self.layer_panel.current_changed.connect(self.editor.follow_current_layer)
        self.layer_panel.current_changed.connect(lambda _l: self.stats_panel.schedule())
        self.act_open_labels = QAction("Open &label map…", self)
        self.act_open_labels.setToolTip("Open a label map into the current study (laid onto the image grid)")
        self.act_open_labels.triggered.connect(lambda _c=False: self._guarded(self.editor.files.open_labelmap))
        self.act_save_labels = QAction("&Save label map", self)  # Ctrl+S saves the study
        self.act_save_labels.triggered.connect(lambda _c=False: self._guarded(self.editor.files.save))
        self.act_save_labels_as = QAction("Save label map &as…", self)
        self.act_save_labels_as.triggered.connect(lambda _c=False: self._guarded(self.editor.files.save_as))
        self.act_deidentify_seg = QAction("De-identify DICOM-SEG", self)  # read by editor.files.save_to
        self.act_deidentify_seg.setCheckable(True)
        self.act_deidentify_seg.setChecked(True)  # exports are de-identified unless the user opts out
        self.act_deidentify_seg.setToolTip("DICOM-SEG saves (on by default): replace the patient name, ID and "
                                           "accession number copied from the source by pseudonyms and drop the "
                                           "birth date; uncheck to keep them, so that the SEG joins the "
                                           "source patient's record")
        for a in (self.act_open_labels, self.act_save_labels, self.act_save_labels_as):
            self.addAction(a)
        self._on_editor_state()

    def _on_editor_state(self) -> None:
        ed = self.editor
        has = ed.active is not None
        # B paints while a label map is being edited; otherwise it cycles the DXA images
        ed.tool_actions["paint"].setShortcut(QKeySequence("B") if has else QKeySequence())
        self.act_dxa_cycle.setShortcut(QKeySequence() if has else QKeySequence("B"))
        for a in (self.act_save_labels, self.act_save_labels_as):
            a.setEnabled(has)
        self._update_title()
        self.stats_panel.schedule()

    def _update_title(self) -> None:
        self.setWindowTitle(self._title_base + (" *" if self.study_modified() else ""))

    def study_modified(self) -> bool:
        """Whether the open study holds changes not saved (any layer added, removed, renamed,
        a fit, prediction or segmentation, an editor stroke)."""
        return self.doc.modified or bool(self.editor.modified_sessions)

    def _guarded(self, fn: Callable[[], Any]) -> Any:
        """Run ``fn``; an :class:`IntusError` becomes a notification instead of a crash."""
        try:
            return fn()
        except IntusError as e:
            self.report_error("Segment Editor", e)
            return None

    # -- layout ------------------------------------------------------------------------------
    def _build_central(self) -> None:
        self.tabs = QTabWidget(self)
        self.volume_page = QWidget()
        grid = QGridLayout(self.volume_page)
        grid.setContentsMargins(0, 0, 0, 0)
        grid.setSpacing(2)
        self.axial = SliceView("axial", parent=self.volume_page)
        self.coronal = SliceView("coronal", parent=self.volume_page)
        self.sagittal = SliceView("sagittal", parent=self.volume_page)
        self.view3d = VolumeView(self.volume_page)
        self.quad = [self.axial, self.coronal, self.sagittal, self.view3d]
        for n, w in enumerate(self.quad):
            grid.addWidget(w, n // 2, n % 2)
        for v in self.slice_views:
            self.view3d.attach_slice_view(v)
        self.dxa_view = DxaView(parent=self)
        self.tabs.addTab(self.volume_page, "Volume")
        self.tabs.addTab(self.dxa_view, "DXA")
        self.tabs.currentChanged.connect(lambda _i: self._update_presets())
        self.setCentralWidget(self.tabs)
        for v in self.all_slice_views:
            v.hovered.connect(self._on_hover)

    @property
    def slice_views(self) -> list[SliceView]:
        return [self.axial, self.coronal, self.sagittal]

    @property
    def all_slice_views(self) -> list[SliceView]:
        return self.slice_views + self.dxa_view.views

    def _build_status_bar(self) -> None:
        sb = self.statusBar()
        self.hover_label = QLabel("")
        self.hover_label.setMinimumWidth(420)
        sb.addWidget(self.hover_label, 1)
        self.job_label = QLabel("")
        self.progress_bar = QProgressBar()
        self.progress_bar.setRange(0, 1000)
        self.progress_bar.setFixedWidth(180)
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setToolTip("Cancel the running jobs")
        self.cancel_button.clicked.connect(self.runner.cancel_all)
        for w in (self.job_label, self.progress_bar, self.cancel_button):
            sb.addPermanentWidget(w)
            w.setVisible(False)
        self.runner.busy_changed.connect(self._on_busy)
        self.runner.started.connect(self._on_job_started)

    def _build_actions(self) -> None:
        def act(text: str, slot: Callable, shortcut: Any = None, tip: str = "") -> QAction:
            a = QAction(text, self)
            if shortcut is not None:
                a.setShortcut(QKeySequence(shortcut))
            if tip:
                a.setStatusTip(tip)
                a.setToolTip(tip)
            a.triggered.connect(lambda _checked=False: slot())
            self.addAction(a)
            return a

        self.act_open = act("&Open file…", self.open_file_dialog, QKeySequence.Open, "Open an image, mesh or DICOM file")
        self.act_open_folder = act("Open &folder…", self.open_folder_dialog, "Ctrl+Shift+O",
                                   "Open a study or DICOM folder")
        self.act_save_study = act("&Save study", self.save_study, QKeySequence.Save,
                                  "Save the study with every layer, fit and prediction (a study folder)")
        self.act_save_study_as = act("Save study &as…", self.save_study_as, "Ctrl+Shift+S",
                                     "Save the study into another folder")
        self.act_export_report = act("Export &report…", lambda: self.export_report(), None,
                                     "Write the study's report (PDF, optionally HTML; de-identified unless "
                                     "asked): numbers, figures, provenance")
        self.act_demo = act("Generate &demo study…", self.generate_demo, None, "Write and open the demo study")
        self.act_quit = act("&Quit", self.close, "Ctrl+Q")
        self.act_reset = act("&Reset view", self.reset_view, "R", "Reset zoom, pan and window/level")
        self.act_layouts = []
        for n, name in enumerate(("axial", "coronal", "sagittal", "3-D")):
            self.act_layouts.append(act(f"Maximise {name} (again: 2x2)", lambda n=n: self.toggle_maximize(n),
                                        str(n + 1)))
        self.act_dxa_cycle = act("Next DXA image (bone / soft / side by side)", self.cycle_dxa_mode, "B")
        self.act_volume = QAction("&Volume rendering", self, checkable=True)
        self.act_volume.setToolTip("Volume-render the current image in the 3-D view")
        self.act_volume.toggled.connect(self.view3d.set_volume_rendering)
        self.act_slices3d = QAction("&Slices in 3-D", self, checkable=True, checked=True)
        self.act_slices3d.toggled.connect(self.view3d.set_show_slices)
        # the Predictors menu, settings dialogs and input choices, from the predictors' declarations
        self.predictor_door = PredictorDoor(self)

    def _build_menus_and_toolbar(self) -> None:
        mb = self.menuBar()
        m = mb.addMenu("&File")
        m.addAction(self.act_open)
        m.addAction(self.act_open_folder)
        self.recent_menu = m.addMenu("Open &recent")
        self.recent_menu.aboutToShow.connect(self._fill_recent_menu)
        m.addAction(self.act_save_study)
        m.addAction(self.act_save_study_as)
        m.addAction(self.act_export_report)
        # File > Export: the current layer's exports and a screenshot (app/exports.py); the same
        # exports in a layer row's context menu
        from . import exports

        self.export_menu = m.addMenu("E&xport")
        self.export_menu.aboutToShow.connect(
            lambda: exports.fill_menu(self.export_menu, self, self.layer_panel.current_layer()))
        exports.fill_menu(self.export_menu, self, None)
        self.layer_panel.menu_filler = lambda menu, layer: exports.fill_menu(menu, self, layer)
        m.addSeparator()
        m.addAction(self.act_open_labels)
        m.addAction(self.act_save_labels)
        m.addAction(self.act_save_labels_as)
        m.addAction(self.act_deidentify_seg)
        m.addSeparator()
        m.addAction(self.act_demo)
        m.addAction(self.act_phantom)
        m.addSeparator()
        m.addAction(self.act_quit)
        e = mb.addMenu("&Edit")
        self.edit_menu = e
        e.addAction(self.editor.act_undo)
        e.addAction(self.editor.act_redo)
        e.addSeparator()
        for a in self.editor.tool_actions.values():
            e.addAction(a)
        e.addAction(self.editor.act_smaller)
        e.addAction(self.editor.act_bigger)
        v = mb.addMenu("&View")
        v.addAction(self.act_reset)
        for a in self.act_layouts:
            v.addAction(a)
        v.addSeparator()
        v.addAction(self.act_dxa_cycle)
        v.addAction(self.act_volume)
        v.addAction(self.act_slices3d)
        v.addSeparator()
        v.addAction(self.layer_panel.toggleViewAction())
        v.addAction(self.log_panel.toggleViewAction())
        v.addAction(self.editor_panel.toggleViewAction())
        v.addAction(self.stats_panel.toggleViewAction())
        v.addAction(self.fit_panel.toggleViewAction())
        self.segmentation_menu = mb.addMenu("&Segmentation")
        self.segmentation_menu.setToolTipsVisible(True)
        self.segmentation_menu.aboutToShow.connect(lambda: segment_menu.fill_segmentation_menu(self))
        self.predictors_menu = mb.addMenu("&Predictors")
        self.predictors_menu.setToolTipsVisible(True)
        self.predictors_menu.aboutToShow.connect(self.fill_predictors_menu)
        h = mb.addMenu("&Help")
        h.addAction("About Intus", lambda: QMessageBox.about(
            self, "About Intus", "Intus: the anatomy inside a body, from its outer shape."))

        tb = QToolBar("Main", self)
        tb.setObjectName("main_toolbar")
        self.addToolBar(tb)
        tb.addAction(self.act_open)
        tb.addAction(self.act_open_folder)
        tb.addAction(self.act_reset)
        tb.addSeparator()
        tb.addWidget(QLabel(" W/L "))
        self.preset_combo = QComboBox()
        self.preset_combo.setToolTip("Window/level preset of the current image")
        self.preset_combo.activated.connect(self._on_preset_activated)
        tb.addWidget(self.preset_combo)
        self.wl_label = QLabel("")
        self.wl_label.setToolTip("Window width / level of the current image (image units)")
        tb.addWidget(self.wl_label)
        tb.addSeparator()
        tb.addWidget(QLabel(" DXA "))
        self.dxa_combo = QComboBox()
        for mode in DXA_MODES:
            self.dxa_combo.addItem(DXA_MODE_TITLES[mode], mode)
        self.dxa_combo.setToolTip("DXA image shown (B cycles)")
        self.dxa_combo.currentIndexChanged.connect(lambda i: self.set_dxa_mode(self.dxa_combo.itemData(i)))
        tb.addWidget(self.dxa_combo)
        tb.addSeparator()
        tb.addAction(self.act_volume)
        tb.addAction(self.act_slices3d)

    # -- document ---------------------------------------------------------------------------
    def set_document(self, doc: Document) -> bool:
        """Show ``doc`` (replacing what was open). Unsaved label maps that lie on one of its
        grids move over to it; for the others the user saves, discards or cancels
        (``False``: the open document stays)."""
        carried = self.editor.files.release_document(doc)
        if carried is None:
            return False
        self.doc = doc
        doc.changed.connect(lambda d=doc: self._update_title() if d is self.doc else None)
        doc.layers.layer_changed.connect(
            lambda _l, attr, d=doc: self._update_wl_readout() if d is self.doc and attr in ("window", "level") else None)
        for v in self.slice_views:
            v.set_scene(doc.volume)
        self.dxa_view.set_scene(doc.dxa)
        self.view3d.set_document(doc.layers, doc.volume)
        self.layer_panel.set_layers(doc.layers)
        if hasattr(self, "fit_panel"):
            self.fit_panel.set_document(doc)
        if hasattr(self, "measure"):
            self.measure.set_model(doc.measurements)
        if hasattr(self, "handles"):
            self.handles.forget()  # corrections of the previous study cannot be undone in this one
        self.predictor_door.picks.clear()  # input choices are per study
        has_volume = not doc.volume.empty or bool(doc.layers.meshes())
        has_dxa = not doc.dxa.empty
        self.tabs.setTabVisible(0, has_volume or not has_dxa)
        self.tabs.setTabVisible(1, has_dxa)
        self.tabs.setCurrentIndex(1 if has_dxa and majority_space(doc.layers, doc.study) == "dxa" else 0)
        self.dxa_combo.setEnabled(has_dxa)
        self.act_dxa_cycle.setEnabled(has_dxa)
        st = doc.study
        self._title_base = "Intus" if st.is_empty else f"Intus — {st.name}"
        self.editor_panel.set_layers(doc.layers)
        self.editor.files.adopt(carried)
        self._update_title()
        if not st.is_empty:
            log.info("opened %s: %d image(s), %d label map(s), %d mesh(es)%s", st.name, len(st.images),
                     len(st.labels), len(st.meshes), ", DXA scan" if st.dxa is not None else "")
        for w in st.warnings:
            log.warning("%s: %s", st.name, w)
        self._update_presets()
        return True

    def set_study(self, study) -> None:
        """Show an in-memory study at once (small studies; files open through jobs)."""
        self.set_document(build_document(study))

    def add_layer(self, layer: Layer, prepared: Any = None) -> Layer:
        self.doc.add(layer, prepared)
        if layer.space == "dxa":
            self.tabs.setTabVisible(1, True)
        else:
            self.tabs.setTabVisible(0, True)
        return layer

    @property
    def current_slice_views(self) -> list[SliceView]:
        if self.tabs.currentWidget() is self.dxa_view:
            return self.dxa_view.visible_views()
        return [v for v in self.slice_views if not v.isHidden()]

    # -- opening ------------------------------------------------------------------------------
    def open_file_dialog(self) -> None:
        path, _ = QFileDialog.getOpenFileName(
            self, "Open", self._last_dir(),
            "Scans and meshes (*.nii *.nii.gz *.dcm *.ply *.obj *.stl *.png *.tif *.tiff study.json);;All files (*)")
        if path:
            self.open_path(path)

    def open_folder_dialog(self) -> None:
        path = QFileDialog.getExistingDirectory(self, "Open folder", self._last_dir())
        if path:
            self.open_path(path)

    def open_path(self, path: str | Path, series_uid: str | None = None, how: str | None = None) -> JobHandle | None:
        """Open ``path`` in a job (a DICOM folder with several series asks which one). With a
        study open, ``how`` is ``"add"`` (its items join the open study) or ``"close"`` (it
        replaces the study; unsaved changes are saved or discarded first); ``None``: ask
        (:meth:`ask_add_or_close`). ``None`` returned: cancelled."""
        from intus.engine.study import is_study_folder

        p = Path(path)
        how = self._how_to_open(p, how)
        if how is None:
            return None
        if series_uid is None and p.is_dir() and not is_study_folder(p):
            return self._scan_then_open(p, how)
        return self._start_load(p, series_uid, how=how)

    def _how_to_open(self, p: Path, how: str | None) -> str | None:
        """``"new"`` (nothing open, or the open study may go), ``"discard"`` (it goes, its
        unsaved changes dropped once the new one is loaded), ``"add"``, or ``None``."""
        if self.doc.study.is_empty and not len(self.doc.layers):
            return "new"
        how = how or self.ask_add_or_close(p)
        if how == "add":
            return "add"
        if how != "close":
            return None
        return self.resolve_unsaved_study()

    def resolve_unsaved_study(self) -> str | None:
        """Before the open study goes: ``"new"`` (nothing unsaved, or saved now), ``"discard"``
        (the user drops the changes) or ``None`` (cancelled, or the save failed)."""
        self.editor.finish_stroke()
        if not self.study_modified():
            return "new"
        choice = self.ask_save_study()
        if choice == "save":
            return "new" if self.save_study(wait=True) is not None else None
        return "discard" if choice == "discard" else None

    def _start_load(self, p: Path, series_uid: str | None, scanned: list | None = None,
                    how: str = "new") -> JobHandle:
        """Open ``p`` in a job; ``scanned``: its DICOM series when already scanned; ``how``:
        see :meth:`_how_to_open`."""
        def read(progress, cancel):
            from intus.engine.io import open_path

            st = open_path(p, series_uid=series_uid, progress=progress, cancel=cancel, scanned=scanned)
            if st.is_empty:
                raise InputError("nothing to show: no image, DXA scan or mesh found", p)
            return st

        if how == "add":
            return self._add_study_job(p, read)

        def fn(progress, cancel):
            return build_document(read(progress.sub(0.0, 0.8), cancel), progress.sub(0.8, 1.0), cancel)

        def done(doc: Document) -> None:
            doc.source_path = p
            self._add_recent(p)
            if how == "discard":
                self.discard_unsaved()
            self.set_document(doc)

        return self.run_job(Job(f"open {p.name}", fn), done, f"Cannot open {p.name}")

    def _add_study_job(self, p: Path, read: Callable[[Any, Any], Any]) -> JobHandle:
        """Read ``p`` and add its items (images, label maps, meshes, a DXA scan when the open
        study has none, fits, predictions) to the open study as layers (one job)."""
        from .model.document import study_layers

        def produce(progress, cancel):
            st = read(progress.sub(0.0, 0.8), cancel)
            return st, study_layers(st, progress.sub(0.8, 1.0), cancel)

        def added(st, layers) -> None:
            doc = self.doc.study
            took_dxa = doc.dxa is None and st.dxa is not None
            if took_dxa:
                doc.dxa = st.dxa
            doc.fits += [f for f in st.fits if f not in doc.fits]
            for m in st.measurements:  # DXA ones only with their DXA scan
                if m.space != "dxa" or took_dxa:
                    self.doc.measurements.add(m)
            self._add_recent(p)
            log.info("added %s to %s: %d layer(s)", p.name, doc.name, len(layers))

        return self.run_layer_job(f"add {p.name}", produce, f"Cannot add {p.name}", on_added=added)

    def discard_unsaved(self) -> None:
        """Drop the open study's unsaved changes: its label maps' recovery files go, nothing
        counts as unsaved any more."""
        from intus.engine.editing import discard

        for s in self.editor.modified_sessions:
            if s.autosaver is not None:
                s.autosaver.discard()
            if s.recovered_from is not None:
                discard(s.recovered_from)
                s.recovered_from = None
            s.editor.mark_saved()
        self.editor.notify_changed()
        self.doc.mark_saved(self.doc.revision)

    # -- saving the study -------------------------------------------------------------------------
    def study_folder(self) -> Path | None:
        """The study folder the open study was opened from or saved to (``None``: never saved
        as a study)."""
        from intus.engine.study import is_study_folder

        root = self.doc.study.root
        return Path(root) if root is not None and is_study_folder(root) else None

    def save_study(self, folder: str | Path | None = None, *, wait: bool = False) -> Any:
        """Save the open study (every layer's item, label maps as edited, fits, predictions with
        their settings and provenance: :meth:`Document.snapshot`, :meth:`Study.save`) into
        ``folder``, default its own study folder (Save As when it has none). ``wait``: at once,
        returning the manifest path (``None`` after an error or a cancelled dialog); else a job
        (its handle). The study counts as saved as it was when the save started."""
        target = Path(folder) if folder is not None else self.study_folder()
        if target is None:
            return self.save_study_as(wait=wait)
        doc = self.doc
        old_root = doc.study.root
        snap = doc.snapshot()
        if snap.is_empty:
            self.report_error("Cannot save the study", InputError("the study is empty: nothing to save"))
            return None
        if old_root is not None and Path(old_root).resolve() != target.resolve():
            snap.files = {k: (str(Path(old_root) / v) if isinstance(v, str) and not Path(v).is_absolute() else v)
                          for k, v in snap.files.items()}  # references to files beside the old study
        rev = doc.revision
        revs = {s: s.editor.revision for s in self.editor.sessions.values()}

        def fn(progress, cancel):
            progress(0.0, f"saving {snap.name}")
            return snap.save(target)

        def done(manifest) -> Path:
            st = doc.study
            st.root, st.files = target, snap.files
            if doc is self.doc:
                from intus.engine.editing import discard

                for s, r in revs.items():
                    s.editor.mark_saved(r)
                    if not s.modified and s.recovered_from is not None:  # restored edits, now saved
                        discard(s.recovered_from)
                        s.recovered_from = None
                self.editor.notify_changed()
                self._title_base = f"Intus — {st.name}"
            doc.mark_saved(rev)
            self._add_recent(target)
            log.info("saved the study %s to %s", st.name, target)
            self.statusBar().showMessage(f"Study saved to {target}", 5000)
            return Path(manifest)

        if wait:
            try:
                return done(fn(lambda *_a: None, None))
            except (IntusError, OSError) as e:
                self.report_error("Cannot save the study", e)
                return None
        return self.run_job(Job(f"save {snap.name}", fn), done, "Cannot save the study")

    def export_report(self, path: str | Path | None = None, *, identify: bool = False, html: bool = False) -> Any:
        """File > Export report: the open study's report (:func:`intus.engine.report.export_report`,
        de-identified unless ``identify``) as a PDF at ``path``, with HTML beside it when ``html``,
        as a job (its handle; ``None`` when the dialog is cancelled). Without ``path`` a dialog
        asks for the file and both options (:class:`app.dialogs.ReportDialog`; identify off)."""
        from intus.engine.report import report_job

        if path is None:
            from . import dialogs

            opts = dialogs.ask_report_options(self, str(Path(self._last_dir()) / "report.pdf"))
            if opts is None:
                return None
            path, identify, html = opts["path"], opts["identify"], opts["html"]
        snap = self.doc.snapshot()
        if snap.root is None:
            snap.root = self.doc.study.root
        return self.run_job(report_job(snap, Path(path), identify=identify, html=html),
                            lambda written: self.statusBar().showMessage(
                                "Report written to " + ", ".join(str(p) for p in written.values()), 5000),
                            "Cannot export the report")

    def save_study_as(self, folder: str | Path | None = None, *, wait: bool = False) -> Any:
        """Save the open study into ``folder`` (asked for when not given; see :meth:`save_study`)."""
        if folder is None:
            folder = self.ask_study_folder()
            if not folder:
                return None
        return self.save_study(folder, wait=wait)

    def ask_study_folder(self) -> str | None:
        """The folder to save the study into (a dialog; tests replace this method)."""
        return QFileDialog.getExistingDirectory(self, "Save the study into folder", self._last_dir()) or None

    def ask_save_study(self) -> str:
        """``"save"``, ``"discard"`` or ``"cancel"`` for a study with unsaved changes (a modal
        question; tests answer it by patching ``QMessageBox.exec``)."""
        names = "\n".join(f"  • {s.layer.name}" for s in self.editor.modified_sessions)
        box = QMessageBox(QMessageBox.Warning, "Unsaved changes",
                          f"The study “{self.doc.study.name}” has unsaved changes"
                          + (f", among them edits of these label maps:\n{names}" if names else ".")
                          + "\n\nSave the study?",
                          QMessageBox.Save | QMessageBox.Discard | QMessageBox.Cancel, self)
        box.setDefaultButton(QMessageBox.Save)
        r = box.exec()
        return {QMessageBox.Save: "save", QMessageBox.Discard: "discard"}.get(r, "cancel")

    def ask_add_or_close(self, p: Path) -> str:
        """``"add"`` (to the open study), ``"close"`` (the open study) or ``"cancel"`` when
        something is opened while a study is open (a modal question; tests answer it by
        patching ``QMessageBox.exec``: Yes adds, No closes)."""
        box = QMessageBox(QMessageBox.Question, "A study is open",
                          f"Add {p.name} to the open study “{self.doc.study.name}”, or close the study "
                          "and open it on its own?", QMessageBox.Yes | QMessageBox.No | QMessageBox.Cancel, self)
        box.button(QMessageBox.Yes).setText("Add to this study")
        box.button(QMessageBox.No).setText("Close this study")
        box.setDefaultButton(QMessageBox.Yes)
        r = box.exec()
        return {QMessageBox.Yes: "add", QMessageBox.No: "close"}.get(r, "cancel")

    def _scan_then_open(self, p: Path, how: str = "new") -> JobHandle:
        def fn(progress, cancel):
            try:
                from intus.engine.io import dicom
            except ImportError as e:
                raise InputError(f"DICOM folders cannot be read in this installation ({e})", p) from e
            return dicom.scan(p, progress=progress, cancel=cancel)

        return self.run_job(Job(f"scan {p.name}", fn), lambda s: self._on_series(p, s, how), f"Cannot open {p.name}")

    def _on_series(self, p: Path, series: list, how: str = "new") -> None:
        """Open the one series of a scanned folder, or the one the user chooses; the scan is
        passed on (the folder is not read twice)."""
        summaries = [s.summary() for s in series]
        if not summaries:
            self.report_error(f"Cannot open {p.name}", InputError("no DICOM series found", p))
            return
        choices = series_choices(summaries)
        uid = choices[0].get("uid") if len(choices) == 1 else self.choose_series(p, choices)
        if uid:
            self._start_load(p, str(uid), scanned=series, how=how)

    def choose_series(self, folder: Path, summaries: list[dict[str, Any]]) -> str | None:
        """Ask which series to open (a modal dialog; tests replace this method)."""
        from .dialogs import SeriesDialog

        dlg = SeriesDialog(str(folder), summaries, self)
        return dlg.selected_uid() if dlg.exec() else None

    def generate_demo(self, folder: str | Path | None = None) -> JobHandle | None:
        """Write the demo study into ``folder`` (asked for when not given) and open it."""
        if folder is None:
            folder = QFileDialog.getExistingDirectory(self, "Folder for the demo study", self._last_dir())
            if not folder:
                return None
        how = self.resolve_unsaved_study()
        if how is None:
            return None
        out = Path(folder)

        def fn(progress, cancel):
            try:
                from intus.engine.demo import make_demo_study
            except ImportError as e:
                raise ModelError(f"the demo study generator is not available ({e})") from e
            st = make_demo_study(out, seed=0, progress=progress.sub(0.0, 0.9), cancel=cancel)
            return build_document(st, progress.sub(0.9, 1.0), cancel)

        def done(doc: Document) -> None:
            self._add_recent(out)
            if how == "discard":
                self.discard_unsaved()
            self.set_document(doc)

        return self.run_job(Job("demo study", fn), done, "Cannot generate the demo study")

    # -- recent files -------------------------------------------------------------------------
    def recent_paths(self) -> list[str]:
        v = self.settings.value("recent_files", [])
        if isinstance(v, str):
            v = [v] if v else []
        return [str(x) for x in (v or [])][:MAX_RECENT]

    def _add_recent(self, p: Path) -> None:
        s = str(p.resolve()) if p.exists() else str(p)
        items = [s] + [x for x in self.recent_paths() if x != s]
        self.settings.setValue("recent_files", items[:MAX_RECENT])
        self.settings.setValue("last_dir", str(p.parent if p.is_file() else p))

    def _last_dir(self) -> str:
        return str(self.settings.value("last_dir", "") or "")

    def _fill_recent_menu(self) -> None:
        self.recent_menu.clear()
        paths = self.recent_paths()
        if not paths:
            self.recent_menu.addAction("(none)").setEnabled(False)
        for p in paths:
            self.recent_menu.addAction(p, lambda p=p: self.open_path(p))

    # -- predictors ------------------------------------------------------------------------------
    @property
    def registry(self):
        if self._registry is None:
            from intus.engine.predictors import discover

            self._registry = discover()
        return self._registry

    def fill_predictors_menu(self) -> None:
        """List the registered predictors (those whose inputs the study lacks disabled) and
        their settings dialogs (:class:`app.predictors.PredictorDoor`)."""
        self.predictor_door.fill_menu(self.predictors_menu, self.registry)

    def predictor_actions(self) -> dict[str, QAction]:
        self.fill_predictors_menu()
        return {a.data(): a for a in self.predictors_menu.actions() if a.data()}

    def run_predictor(self, name: str) -> JobHandle | None:
        """Run predictor ``name`` on the open study as a job, with the inputs and settings of
        its settings dialog (:class:`app.predictors.PredictorDoor`); its meshes / label maps
        / images become layers. Bad settings or missing inputs: an error, nothing runs."""
        from intus.engine.prediction import Prediction

        from .model.document import prediction_layers

        door = self.predictor_door
        try:
            pred = self.registry.get(name)
            inputs, values = door.inputs(pred), door.values(pred)
            job = self.registry.job(name, inputs, values)
        except IntusError as e:
            self.statusBar().showMessage(f"Cannot run {name}: {e}", 10000)
            self.report_error(f"Cannot run {name}", e)
            door.changed.emit(name)
            return None

        made: list[Prediction] = []  # the result with its settings and provenance, saved with the study

        def produce(progress, cancel):
            result = job.fn(progress, cancel)
            made.append(Prediction.of(name, result, values, inputs))
            made[0].exporter = pred  # its own export is saved with the study
            return result, prediction_layers(made[0])

        def added(result, layers) -> None:
            study = self.doc.study
            if made and made[0] not in study.predictions:  # a result without layers is kept too
                study.predictions.append(made[0])
                self.doc.mark_modified()
            others = [k for k, v in (result or {}).items() if not layers_from_result(v)] \
                if isinstance(result, dict) else []
            log.info("%s: %d layer(s) added%s", name, len(layers),
                     f"; other outputs: {', '.join(others)}" if others else "")

        return self.run_layer_job(job.name, produce, f"Predictor {name} failed", on_added=added)

    def run_layer_job(self, name: str, produce: Callable[[Any, Any], tuple[Any, list[Layer]]], error_title: str,
                      *, on_added: Callable[[Any, list[Layer]], None] | None = None,
                      replace: Callable[[Layer], bool] | None = None) -> JobHandle:
        """The one path from a job's result to layers: ``produce(progress, cancel) -> (result,
        layers)`` runs in a job, the layers are prepared there (:meth:`Document.prepare`), then
        on the GUI thread the layers ``replace`` selects are removed and the new ones added
        (:meth:`add_layer`) and ``on_added(result, layers)`` runs. A result arriving after
        its study was closed is dropped. The job's result is ``(result, [(layer, prepared)])``."""
        doc = self.doc

        def fn(progress, cancel):
            result, layers = produce(progress.sub(0.0, 0.95), cancel)
            cancel.raise_if_cancelled()
            return result, doc.prepare(list(layers), progress.sub(0.95, 1.0), cancel)

        def done(out) -> None:
            result, pairs = out
            if doc is not self.doc:
                log.warning("%s finished after the study was closed; its results are dropped", name)
                return
            if replace is not None:
                for old in [layer for layer in doc.layers if replace(layer)]:
                    doc.layers.remove(old)
            for layer, prepared in pairs:
                self.add_layer(layer, prepared)
            if on_added is not None:
                on_added(result, [layer for layer, _ in pairs])

        return self.run_job(Job(name, fn), done, error_title)

    # -- jobs --------------------------------------------------------------------------------
    def run_job(self, job: Job, on_result: Callable[[Any], None] | None = None,
                error_title: str = "Error") -> JobHandle:
        """Run ``job`` on the worker pool; errors become a notification and a log record."""
        return self.runner.submit(job, on_result, lambda e: self.report_error(error_title, e))

    def report_error(self, title: str, error: BaseException) -> None:
        if isinstance(error, JobCancelled):
            self.statusBar().showMessage(f"{title.split(' ', 1)[-1]}: cancelled", 4000)
            return
        if isinstance(error, IntusError):
            log.error("%s: %s", title, error)
            self.notify(title, str(error), "error")
        else:
            tb = getattr(error, "__intus_traceback__", "")
            log.error("%s: unexpected %s: %s\n%s", title, type(error).__name__, error, tb)
            self.notify(title, f"Unexpected error: {type(error).__name__}: {error}", "error")

    def notify(self, title: str, message: str, level: str = "error") -> None:
        """Show a non-modal message box (and keep it in :attr:`notifications`)."""
        self.notifications.append((level, title, message))
        if self._closing:
            return
        icon = {"error": QMessageBox.Critical, "warning": QMessageBox.Warning}.get(level, QMessageBox.Information)
        box = QMessageBox(icon, title, message, QMessageBox.Ok, self)
        box.setModal(False)
        box.setWindowModality(Qt.NonModal)
        box.setAttribute(Qt.WA_DeleteOnClose)
        box.finished.connect(lambda _r, b=box: self._boxes.remove(b) if b in self._boxes else None)
        self._boxes.append(box)
        box.show()

    def _on_busy(self, busy: bool) -> None:
        for w in (self.job_label, self.progress_bar, self.cancel_button):
            w.setVisible(busy)
        if not busy:
            self.job_label.setText("")
            self.progress_bar.setValue(0)

    def _on_job_started(self, handle: JobHandle) -> None:
        self.job_label.setText(handle.name)
        self.progress_bar.setValue(0)
        handle.progress.connect(lambda f, msg, h=handle: self._on_progress(h, f, msg))

    def _on_progress(self, handle: JobHandle, fraction: float, message: str) -> None:
        if self.runner.active and handle is self.runner.active[-1]:
            self.progress_bar.setValue(int(round(fraction * 1000)))
            self.job_label.setText(f"{handle.name}: {message}" if message else handle.name)

    # -- view control ----------------------------------------------------------------------------
    def current_image_layer(self) -> ImageLayer | None:
        layer = self.layer_panel.current_layer()
        if isinstance(layer, ImageLayer):
            return layer
        for v in self.current_slice_views:
            if v.active_image() is not None:
                return v.active_image()
        return None

    def _preset_targets(self) -> list[ImageLayer]:
        layer = self.layer_panel.current_layer()
        if isinstance(layer, ImageLayer):
            return [layer]
        out: list[ImageLayer] = []
        for v in self.current_slice_views:
            a = v.active_image()
            if a is not None and a not in out:
                out.append(a)
        return out

    def _update_presets(self) -> None:
        if not hasattr(self, "preset_combo"):
            return
        layer = self.current_image_layer()
        self.preset_combo.blockSignals(True)
        self.preset_combo.clear()
        for name in presets_for(layer.modality if layer is not None else ""):
            self.preset_combo.addItem(name)
        self.preset_combo.blockSignals(False)
        self.preset_combo.setEnabled(layer is not None)
        self._update_wl_readout()

    def _on_preset_activated(self, i: int) -> None:
        name = self.preset_combo.itemText(i)
        if name in WL_PRESETS:
            self.apply_preset(name)

    def _update_wl_readout(self) -> None:
        """Show the current image's W/L and the preset it matches ("Custom" if none)."""
        if not hasattr(self, "wl_label"):
            return
        targets = self._preset_targets()
        layer = targets[0] if targets else None
        if layer is None:
            self.wl_label.setText("")
            return
        self.wl_label.setText(f" W {layer.window:.4g}  L {layer.level:.4g} ")
        match = next((n for n in (self.preset_combo.itemText(i) for i in range(self.preset_combo.count()))
                      if n in WL_PRESETS and np.allclose(preset_window(layer, n), (layer.window, layer.level),
                                                         rtol=1e-6, atol=1e-6)), None)
        self.preset_combo.blockSignals(True)
        ci = self.preset_combo.findText(CUSTOM_PRESET)
        if match is None:
            if ci < 0:
                self.preset_combo.addItem(CUSTOM_PRESET)
                ci = self.preset_combo.count() - 1
            self.preset_combo.setCurrentIndex(ci)
        else:
            if ci >= 0:
                self.preset_combo.removeItem(ci)
            self.preset_combo.setCurrentIndex(self.preset_combo.findText(match))
        self.preset_combo.blockSignals(False)

    def apply_preset(self, name: str) -> None:
        """Apply window/level preset ``name`` (a key of :data:`WL_PRESETS`)."""
        for layer in self._preset_targets():
            layer.set_window_level(*preset_window(layer, name))

    def reset_view(self) -> None:
        """Reset zoom/pan of the shown views and the window/level of their images."""
        for v in self.current_slice_views:
            v.reset_view()
            a = v.active_image()
            if a is not None:
                a.reset_window()
        if self.tabs.currentWidget() is self.volume_page:
            self.view3d.reset_view()

    def toggle_maximize(self, n: int) -> None:
        """Show only view ``n`` (0 axial, 1 coronal, 2 sagittal, 3 3-D); again: all four."""
        if self.tabs.currentWidget() is not self.volume_page:
            return
        self._maximized = None if self._maximized == n else n
        for i, w in enumerate(self.quad):
            w.setVisible(self._maximized is None or i == self._maximized)

    def set_dxa_mode(self, mode: str) -> None:
        if mode is None:
            return
        self.dxa_view.set_mode(mode)
        i = self.dxa_combo.findData(mode)
        if i >= 0 and self.dxa_combo.currentIndex() != i:
            self.dxa_combo.setCurrentIndex(i)
        self._update_presets()

    def cycle_dxa_mode(self) -> None:
        self.set_dxa_mode(DXA_MODES[(DXA_MODES.index(self.dxa_view.mode) + 1) % len(DXA_MODES)])

    def _on_hover(self, info: dict[str, Any] | None) -> None:
        self.hover_label.setText(self.hover_text(info))

    @staticmethod
    def hover_text(info: dict[str, Any] | None) -> str:
        if not info:
            return ""
        parts = [format_lps(info["world"])]
        for layer, v in info.get("values", []):
            if layer.kind == "labels":
                lab = layer.table.by_value(int(v))
                if v:
                    parts.append(f"{layer.name}: {lab.name if lab else v} ({v})")
            else:
                parts.append(f"{layer.name}: {format_value(v)}")
        return "    ".join(parts)

    # -- drag and drop -------------------------------------------------------------------------
    def dragEnterEvent(self, ev) -> None:
        if any(u.isLocalFile() for u in ev.mimeData().urls()):
            ev.acceptProposedAction()

    def dropEvent(self, ev) -> None:
        paths = [u.toLocalFile() for u in ev.mimeData().urls() if u.isLocalFile()]
        if paths:
            ev.acceptProposedAction()
            self.open_path(paths[0])

    # -- segmentation and the editor's questions ------------------------------------------------
    def run_segmentation(self, method: str, **params: Any) -> JobHandle | None:
        """Run automatic segmentation ``method`` on the open study (a job)."""
        return segment_menu.run_segmentation(self, method, **params)

    def make_surfaces(self, **options: Any) -> JobHandle | None:
        """Meshes of the active label map's labels, shown in the 3-D view (a job)."""
        return segment_menu.make_surfaces(self, **options)

    def export_surfaces(self, folder: str | Path | None = None, fmt: str | None = None) -> JobHandle | None:
        """Write the active label map's surfaces as OBJ / PLY / STL (LPS mm) (a job)."""
        return segment_menu.export_surfaces(self, folder, fmt)

    def offer_recovery(self) -> list:
        """Offer to restore the recovery files a crashed session left (see :meth:`ask_restore`)."""
        return self.editor.files.offer_recovery()

    def ask_save_changes(self, sessions: list) -> str:
        """``"save"``, ``"discard"`` or ``"cancel"`` for label maps with unsaved edits (a
        modal question; tests replace this method)."""
        names = "\n".join(f"  • {s.layer.name}" for s in sessions)
        box = QMessageBox(QMessageBox.Warning, "Unsaved label maps",
                          f"These label maps have unsaved edits:\n{names}\n\nSave them?",
                          QMessageBox.Save | QMessageBox.Discard | QMessageBox.Cancel, self)
        box.setDefaultButton(QMessageBox.Save)
        r = box.exec()
        return {QMessageBox.Save: "save", QMessageBox.Discard: "discard"}.get(r, "cancel")

    def ask_restore(self, infos: list) -> str:
        """``"restore"``, ``"discard"`` or ``"later"`` for recovery files found at start (a
        modal question; tests replace this method)."""
        lines = "\n".join(f"  • {r.name} ({r.saved.astimezone().strftime('%Y-%m-%d %H:%M:%S')}"
                          f"{', ' + r.source_path if r.source_path else ''})" for r in infos)
        box = QMessageBox(QMessageBox.Question, "Restore unsaved edits?",
                          "Intus stopped before these label maps were saved:\n"
                          f"{lines}\n\nRestore them (as unsaved label maps)?", QMessageBox.NoButton, self)
        restore = box.addButton("Restore", QMessageBox.AcceptRole)
        discard = box.addButton("Discard", QMessageBox.DestructiveRole)
        box.addButton("Later", QMessageBox.RejectRole)
        box.setDefaultButton(restore)
        box.exec()
        clicked = box.clickedButton()
        return "restore" if clicked is restore else "discard" if clicked is discard else "later"

    def ask_save_path(self, session, formats: list[tuple[str, str]]) -> Path | None:
        """Where to save a label map (Save As dialog); the chosen format's suffix is added."""
        from .editor.files import with_suffix

        start = str(session.path or Path(self._last_dir() or ".") / session.layer.name)
        filters = ";;".join(f for f, _ in formats)
        path, chosen = QFileDialog.getSaveFileName(self, f"Save {session.layer.name}", start, filters)
        if not path:
            return None
        suffix = dict(formats).get(chosen, ".nii.gz")
        p = Path(path)
        known = any(p.name.lower().endswith(suf) for _, suf in formats)
        return p if known else with_suffix(p, suffix)

    def ask_open_labels_path(self) -> str | None:
        from .editor.files import OPEN_FILTER

        path, _ = QFileDialog.getOpenFileName(self, "Open label map", self._last_dir(), OPEN_FILTER)
        return path or None

    def ask_model_folder(self) -> str | None:
        return QFileDialog.getExistingDirectory(self, "nnU-Net v2 model folder", self._last_dir()) or None

    def ask_export_surfaces(self) -> tuple[str, str] | None:
        """(folder, format) for the surface export, or ``None``."""
        fmt, ok = QInputDialog.getItem(self, "Export surfaces", "Format (LPS mm):",
                                       [f.upper() for f in segment_menu.SURFACE_FORMATS], 0, False)
        if not ok:
            return None
        folder = QFileDialog.getExistingDirectory(self, "Folder for the surface files", self._last_dir())
        return (folder, fmt.lower()) if folder else None

    # -- shutdown -------------------------------------------------------------------------------
    def _confirm_close(self) -> bool:
        """Unsaved changes of the study are saved or discarded (:meth:`ask_save_study`), or
        the close is cancelled (``False``)."""
        how = self.resolve_unsaved_study()
        if how == "discard":
            self.discard_unsaved()
        return how is not None

    def showEvent(self, ev) -> None:
        super().showEvent(ev)
        if not self._recovery_offered:
            self._recovery_offered = True
            QTimer.singleShot(0, self.offer_recovery)

    def closeEvent(self, ev) -> None:
        if not self._closing and not self._confirm_close():
            ev.ignore()
            return
        self._closing = True
        self.editor.shutdown()
        if hasattr(self, "tools"):
            self.tools.shutdown()
        self.runner.cancel_all()
        self.runner.wait(5000)
        self.log_panel.detach()
        for b in list(self._boxes):
            b.close()
        for v in self.all_slice_views + [self.view3d]:
            v.shutdown()
        super().closeEvent(ev)
