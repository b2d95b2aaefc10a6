"""The segment editor controller: edit sessions on label layers, tools, mouse strokes in the
slice views, undo / redo, autosave. The science is in :mod:`engine.editing`; this module
only maps Qt events and settings onto it.

A *session* pairs a label layer lying on its scene's reference grid with a
:class:`~engine.editing.SegmentEditor` (undo history, tool settings) and an
:class:`~engine.editing.Autosaver`. Mouse: with a paint tool active, left-drag in a slice
view paints (press / move / release = one stroke, one undo step); Shift+left-drag (or the
navigate tool) keeps the viewer's own interaction. Editing points are voxel indices
``(i, j, k)`` of the label map; the slice axis of a stroke is the array axis normal to
the view.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from PySide6.QtCore import QEvent, QObject, Qt, QTimer, Signal
from PySide6.QtGui import QAction, QKeySequence

from intus.engine.errors import InputError
from intus.engine.labels import Label, LabelMap, LabelTable

from ..model.layers import ImageLayer, LabelLayer, Layer
from ..model.render.compose import LabelPlane
from ..model.scene import GridScene
from .brush_cursor import BrushCursor
from .files import SessionFiles
from .session import EditSession

if TYPE_CHECKING:  # pragma: no cover - engine.editing (scipy) loads with the first session
    from intus.engine.editing import Autosaver, SegmentEditor

log = logging.getLogger(__name__)

TOOLS = ("navigate", "paint", "erase", "fill")
TOOL_TITLES = {"navigate": "Navigate", "paint": "Brush", "erase": "Eraser", "fill": "Fill"}
#: label tables offered for a new label map (names of ``resources/labels/*.json``; "" = empty)
NEW_TABLES = {"tissues": "Tissues (BT, LT, SAT, IMVAT, skin)", "dxa": "DXA masks (body, bone)", "": "Empty"}
BRUSH_MIN_MM, BRUSH_MAX_MM = 0.2, 200.0
#: the threshold preview: colour and alpha (0..255) of in-range pixels
PREVIEW_COLOR, PREVIEW_ALPHA = (255, 230, 0), 90


class EditorController(QObject):
    """Editing state of a main window (``window``): sessions, the active one, tool
    settings, actions with their shortcuts, autosave every ``autosave_s`` seconds into
    ``recovery_dir``.

    Signals: ``state_changed()`` (tool, settings, active session, undo state, modified
    flags), ``edited(session, box)`` after every change of a label array.
    """

    state_changed = Signal()
    edited = Signal(object, object)

    def __init__(self, window, recovery_dir: str | Path, autosave_s: float = 5.0) -> None:
        super().__init__(window)
        self.win = window
        self.recovery_dir = Path(recovery_dir)
        self.sessions: dict[int, EditSession] = {}
        self.active: EditSession | None = None
        self.tool = "navigate"
        self.radius_mm = 5.0
        self.sphere = False
        self.fill_3d = False
        self.threshold_on = False
        self.threshold: tuple[float, float] = (0.0, 1.0)
        self.preview = True
        self.overwrite = True
        self.last_axis = 0  # array axis of the last view edited in (fill between slices)
        self._views: list = []
        self._cursors: dict[int, BrushCursor] = {}
        self._stroke_view = None
        self._edit_view = None  # the view a stroke or fill happens in (redraws first)
        self.files = SessionFiles(self)  # save / open / recovery / unsaved changes
        self._build_actions()
        self.autosave_timer = QTimer(self)
        self.autosave_timer.timeout.connect(self.autosave_now)
        self.set_autosave_interval(autosave_s)

    # -- actions -----------------------------------------------------------------------------
    def _build_actions(self) -> None:
        w = self.win

        def act(text: str, slot, shortcuts=(), tip: str = "", checkable: bool = False) -> QAction:
            a = QAction(text, w)
            a.setCheckable(checkable)
            if shortcuts:
                a.setShortcuts([QKeySequence(s) for s in shortcuts])
            if tip:
                a.setToolTip(tip)
                a.setStatusTip(tip)
            a.triggered.connect(lambda _c=False: slot())
            w.addAction(a)
            return a

        self.tool_actions: dict[str, QAction] = {
            "navigate": act("&Navigate", lambda: self.set_tool("navigate"), ("Esc",),
                            "Mouse back to the viewer: click = cursor, drag = window/level", True),
            "paint": act("&Brush", lambda: self.set_tool("paint"), ("B",),
                         "Paint the active label: left-drag in a slice view (Shift: navigate)", True),
            "erase": act("&Eraser", lambda: self.set_tool("erase"), ("E",),
                         "Erase to background: left-drag in a slice view", True),
            "fill": act("&Fill", lambda: self.set_tool("fill"), ("F",),
                        "Flood-fill the clicked region with the active label", True),
        }
        self.act_smaller = act("Smaller brush", lambda: self.scale_brush(1 / 1.25), ("[",), "Brush size / 1.25")
        self.act_bigger = act("Bigger brush", lambda: self.scale_brush(1.25), ("]",), "Brush size x 1.25")
        self.act_undo = act("&Undo", self.undo, ("Ctrl+Z",))
        self.act_redo = act("&Redo", self.redo, ("Ctrl+Shift+Z", "Ctrl+Y"))

    def edit_actions(self) -> list[QAction]:
        return [self.act_undo, self.act_redo]

    # -- views --------------------------------------------------------------------------------
    def attach_view(self, view) -> None:
        """Let the editor take left-button strokes in ``view`` and draw its brush cursor."""
        if view in self._views:
            return
        self._views.append(view)
        view.installEventFilter(self)
        view.setMouseTracking(True)
        self._cursors[id(view)] = BrushCursor(view)
        view.overlays.append(self._threshold_preview)

    def cursor_of(self, view) -> BrushCursor:
        return self._cursors[id(view)]

    def _session_views(self, s: EditSession | None) -> list:
        if s is None:
            return []
        return [v for v in self._views if v.alive and v.scene is s.scene and s.layer in v.members()]

    # -- sessions -----------------------------------------------------------------------------
    @property
    def label_layers(self) -> list[LabelLayer]:
        return [l for l in self.win.doc.layers if isinstance(l, LabelLayer)]  # type: ignore[misc]

    def can_edit(self, layer: Layer) -> str | None:
        """``None`` when ``layer`` can be edited, else why not (a sentence)."""
        if not isinstance(layer, LabelLayer):
            return f"{layer.name} is not a label map"
        scene = self.win.doc.scene_of(layer)
        if scene is None or scene.empty:
            return f"{layer.name} is not shown in a slice view"
        if not scene.on_grid(layer):
            ref = scene.reference.name if scene.reference is not None else "the image"
            return (f"{layer.name} does not lie on the voxel grid of {ref}; open it with "
                    f"'Open label map…' to lay it onto that grid")
        return None

    def session_for(self, layer: LabelLayer) -> EditSession:
        """The edit session of ``layer`` (created on first use)."""
        from intus.engine.editing import Autosaver, SegmentEditor

        s = self.sessions.get(layer.uid)
        if s is not None:
            return s
        why = self.can_edit(layer)
        if why:
            raise InputError(why)
        scene = self.win.doc.scene_of(layer)
        lm = layer.labelmap
        if not lm.array.flags.writeable or not lm.array.flags.c_contiguous:
            lm.array = np.ascontiguousarray(lm.array).copy()
            scene.invalidate(layer)
        src = lm.provenance.get("source") if isinstance(lm.provenance, dict) else None
        saver = Autosaver(lm, self.recovery_dir, source_path=src)
        ed = SegmentEditor(lm, autosaver=saver)
        s = EditSession(layer, scene, ed)
        self.set_image(s, self.image_for(scene, layer))
        ed.add_listener(lambda box, s=s: self._on_edit(s, box))
        self.sessions[layer.uid] = s
        return s

    def image_for(self, scene: GridScene, layer: LabelLayer) -> ImageLayer | None:
        """The image thresholds and statistics use: the window's current image when it lies
        on the label map's grid, else the top image layer of the scene on that grid."""
        cur = self.win.current_image_layer()
        imgs = [l for l in scene.members() if isinstance(l, ImageLayer)]
        for cand in ([cur] if cur is not None else []) + imgs[::-1]:
            if cand in imgs and cand.array.shape[:3] == layer.array.shape[:3] and cand.geometry.isclose(layer.geometry):
                return cand
        return None

    def follow_current_layer(self, layer: Layer | None) -> None:
        """A label map chosen in the layer list becomes the one being edited (when it can be
        edited); an image chosen there becomes the one thresholds and statistics use (when it
        lies on the grid of the label map being edited)."""
        if isinstance(layer, LabelLayer):
            if (self.active is None or layer is not self.active.layer) and self.can_edit(layer) is None:
                self.activate(layer)
            return
        s = self.active
        if s is None or not isinstance(layer, ImageLayer) or layer is s.image_layer:
            return
        if layer in s.scene.members() and layer.array.shape == s.layer.array.shape and \
                layer.geometry.isclose(s.layer.geometry):
            self.set_image(s, layer)
            self._apply_settings()
            self._redraw_preview()
            self.notify_changed()

    def set_image(self, s: EditSession, image: ImageLayer | None) -> None:
        s.image_layer = image
        s.editor.image = None if image is None else np.asarray(image.array)

    def activate(self, layer: LabelLayer | None) -> EditSession | None:
        """Make ``layer`` the label map being edited (``None``: none)."""
        if layer is None:
            self.finish_stroke()
            self.active = None
            self.set_tool("navigate")
            self.notify_changed()
            return None
        s = self.session_for(layer)
        if s is not self.active:
            self.finish_stroke()
            self.active = s
            if s.layer.table.by_value(s.editor.active_value) is None and len(s.layer.table):
                s.editor.active_value = next(iter(s.layer.table)).value
            if s.image_layer is not None:
                lo, hi = s.image_layer.value_range
                if not (lo <= self.threshold[0] <= hi and lo <= self.threshold[1] <= hi) or \
                        self.threshold == (0.0, 1.0):
                    self.threshold = (lo, hi)
            self._apply_settings()
        self.notify_changed()
        return s

    def new_labelmap(self, table: str = "tissues", scene: GridScene | None = None,
                     name: str | None = None) -> LabelLayer:
        """A new empty label map on the grid of the current image (of ``scene``, default
        the scene shown), with label table ``table`` (see :data:`NEW_TABLES`), made active."""
        scene = scene or self.current_scene()
        if scene is None or scene.empty:
            raise InputError("open an image first: a new label map is made on its voxel grid")
        cur = self.win.current_image_layer()
        ref = cur if cur is not None and cur in scene.members() else scene.reference
        tab = LabelTable.named(table) if table else LabelTable()
        taken = {l.name for l in self.win.doc.layers}
        base = name or f"{'DXA masks' if table == 'dxa' else 'Segmentation'}"
        nm, n = base, 2
        while nm in taken:
            nm, n = f"{base} {n}", n + 1
        lm = LabelMap(np.zeros(ref.array.shape[:3], dtype=np.uint8), ref.geometry, tab, name=nm,
                      provenance={"method": "manual", "grid_of": ref.name})
        layer = LabelLayer(lm, space=scene.space, opacity=0.5)
        self.win.add_layer(layer)
        self.activate(layer)
        if self.tool == "navigate":
            self.set_tool("paint")
        return layer

    def current_scene(self) -> GridScene | None:
        doc = self.win.doc
        if self.win.tabs.currentWidget() is self.win.dxa_view and not doc.dxa.empty:
            return doc.dxa
        return doc.volume if not doc.volume.empty else (doc.dxa if not doc.dxa.empty else None)

    def drop_sessions(self) -> None:
        """Forget every session (the document is being replaced; files handled before)."""
        self.finish_stroke()
        self.active = None
        self.sessions.clear()
        for c in self._cursors.values():
            c.actor.SetVisibility(False)
        self.notify_changed()

    # -- labels ----------------------------------------------------------------------------------
    @property
    def active_value(self) -> int:
        return self.active.editor.active_value if self.active is not None else 1

    def set_active_value(self, value: int) -> None:
        if self.active is not None:
            self.active.editor.active_value = int(value)
            self.notify_changed()

    def _set_table(self, s: EditSession, labels: list[Label]) -> None:
        tab = LabelTable(labels)
        s.labelmap.table = tab
        s.layer.table = tab

    def add_label(self, name: str | None = None, color: tuple[int, int, int] | None = None) -> Label:
        """Add a label to the active map's table (next free value) and select it."""
        s = self.need_active()
        used = {lab.value for lab in s.layer.table}
        value = next(v for v in range(1, 256) if v not in used)
        if color is None:
            color = tuple(int(c) for c in LabelTable.default_for([value]).by_value(value).color)  # type: ignore[union-attr]
        lab = Label(value, name or f"label {value}", color)  # type: ignore[arg-type]
        self._set_table(s, list(s.layer.table) + [lab])
        s.editor.active_value = value
        self.notify_changed()
        return lab

    def rename_label(self, value: int, name: str) -> None:
        s = self.need_active()
        name = name.strip()
        if not name:
            return
        labs = [Label(l.value, name, l.color) if l.value == value else l for l in s.layer.table]
        self._set_table(s, labs)
        self.notify_changed()

    # -- tool settings ----------------------------------------------------------------------------
    def set_tool(self, tool: str) -> None:
        if tool not in TOOLS:
            raise ValueError(f"unknown tool {tool!r}")
        if tool != "navigate" and self.active is None:
            self.win.statusBar().showMessage("Choose or create a label map in the Segment Editor first", 4000)
            tool = "navigate"
        self.finish_stroke()
        self.tool = tool
        for name, a in self.tool_actions.items():
            a.setChecked(name == tool)
        if tool not in ("paint", "erase"):
            for c in self._cursors.values():
                c.hide()
        self._redraw_preview()
        self.notify_changed()

    def set_radius(self, radius_mm: float) -> None:
        self.radius_mm = float(np.clip(radius_mm, BRUSH_MIN_MM, BRUSH_MAX_MM))
        self._apply_settings()
        for c in self._cursors.values():
            if c.visible and c.center is not None:
                c.show(*c.center, self.radius_mm, self.tool == "erase")
        self.notify_changed()

    def scale_brush(self, factor: float) -> float:
        self.set_radius(self.radius_mm * factor)
        return self.radius_mm

    def set_sphere(self, on: bool) -> None:
        self.sphere = bool(on)
        self._apply_settings()
        self.notify_changed()

    def set_fill_3d(self, on: bool) -> None:
        self.fill_3d = bool(on)
        self.notify_changed()

    def set_overwrite(self, on: bool) -> None:
        self.overwrite = bool(on)
        self._apply_settings()
        self.notify_changed()

    def set_threshold(self, on: bool | None = None, low: float | None = None, high: float | None = None,
                      preview: bool | None = None) -> None:
        """Threshold-constrained painting and filling: only voxels with ``low <= image <= high``."""
        if on is not None:
            self.threshold_on = bool(on)
        lo, hi = self.threshold
        lo = lo if low is None else float(low)
        hi = hi if high is None else float(high)
        self.threshold = (min(lo, hi), max(lo, hi))
        if preview is not None:
            self.preview = bool(preview)
        self._apply_settings()
        self._redraw_preview()
        self.notify_changed()

    def _apply_settings(self) -> None:
        s = self.active
        if s is None:
            return
        ed = s.editor
        ed.radius_mm = self.radius_mm
        ed.sphere = self.sphere
        ed.overwrite = self.overwrite
        ed.intensity_range = self.threshold if self.threshold_on and ed.image is not None else None

    def set_autosave_interval(self, seconds: float) -> None:
        """Autosave every ``seconds`` (0 or less: off)."""
        self.autosave_s = float(seconds)
        if self.autosave_s > 0:
            self.autosave_timer.start(max(int(self.autosave_s * 1000), 50))
        else:
            self.autosave_timer.stop()

    # -- mouse -----------------------------------------------------------------------------------
    def _point(self, view, pos) -> np.ndarray | None:
        """Label-map voxel index ``(i, j, k)`` (continuous in the plane) under ``pos``."""
        zyx = view.canonical_at(pos)
        if zyx is None:
            return None
        sc = view.scene
        return sc.view.canonical_to_ijk(zyx, sc.shape)

    def _axis_of(self, view) -> int:
        """The label array axis normal to ``view``'s slices."""
        return int(view.scene.view.axes[view.axis])

    def _edits(self, view) -> bool:
        s = self.active
        return (s is not None and self.tool != "navigate" and view.scene is s.scene
                and s.layer in view.members())

    def eventFilter(self, obj, ev) -> bool:  # noqa: C901 - one switch over event types
        if obj not in self._views:
            return False
        t = ev.type()
        if t == QEvent.Leave:
            self.cursor_of(obj).hide()
            return False
        if t not in (QEvent.MouseButtonPress, QEvent.MouseMove, QEvent.MouseButtonRelease,
                     QEvent.MouseButtonDblClick):
            return False
        view = obj
        pos = ev.position()
        if t == QEvent.MouseMove:
            self._update_cursor(view, pos)
        if self._stroke_view is view:
            if t == QEvent.MouseMove:
                p = self._point(view, pos)
                if p is not None:
                    self.active.editor.stroke_to(p)  # type: ignore[union-attr]
                view.hovered.emit(view.hover_info(pos))
                return True
            if t == QEvent.MouseButtonRelease and ev.button() == Qt.LeftButton:
                self.finish_stroke()
                return True
            return t != QEvent.MouseMove
        if not self._edits(view) or ev.modifiers() & Qt.ShiftModifier:
            return False
        if t == QEvent.MouseButtonDblClick and ev.button() == Qt.LeftButton:
            return True
        if t != QEvent.MouseButtonPress or ev.button() != Qt.LeftButton:
            return False
        view.setFocus(Qt.MouseFocusReason)
        p = self._point(view, pos)
        if p is None:
            return True
        s = self.active
        assert s is not None
        self.last_axis = s.editor.axis = self._axis_of(view)
        self._apply_settings()
        if self.tool == "fill":
            self._edit_view = view
            try:
                box = s.editor.flood_fill(p, three_d=self.fill_3d)
            finally:
                self._edit_view = None
            if box is None:
                self.win.statusBar().showMessage("Fill: nothing to fill there", 3000)
            self.notify_changed()
            return True
        if not s.layer.visible:
            s.layer.visible = True
        self._stroke_view = self._edit_view = view
        s.editor.begin_stroke(p, erase=self.tool == "erase")
        return True

    def finish_stroke(self) -> None:
        if self._stroke_view is None:
            return
        self._stroke_view = self._edit_view = None
        if self.active is not None and self.active.editor.in_stroke:
            self.active.editor.end_stroke()
        self.notify_changed()

    def _update_cursor(self, view, pos) -> None:
        cur = self.cursor_of(view)
        if self.tool not in ("paint", "erase") or not self._edits(view) or view.plane is None:
            cur.hide()
            return
        x, y = view.plane_point(pos)
        cur.show(x, y, self.radius_mm, self.tool == "erase")

    # -- edits -> views ---------------------------------------------------------------------------
    def _on_edit(self, s: EditSession, box) -> None:
        s.scene.data_changed(s.layer, box, origin=self._edit_view)
        if s.layer.modified != s.editor.modified:
            s.layer.modified = s.editor.modified
            self.notify_changed()
        self.edited.emit(s, box)

    def _threshold_preview(self, view) -> LabelPlane | None:
        s = self.active
        if (s is None or not self.threshold_on or not self.preview or s.image_layer is None
                or self.tool not in ("paint", "fill") or view.scene is not s.scene or view.plane is None):
            return None
        img = view.plane.extract(s.scene.canonical(s.image_layer), view.index)
        lo, hi = self.threshold
        mask = ((img >= lo) & (img <= hi)).view(np.uint8)
        colors = np.zeros((256, 3), dtype=np.uint8)
        colors[1] = PREVIEW_COLOR
        alphas = np.zeros(256, dtype=np.uint8)
        alphas[1] = PREVIEW_ALPHA
        return LabelPlane(mask, colors, alphas)

    def _redraw_preview(self) -> None:
        for v in self._views:
            if v.alive and v.scene is not None and not v.scene.empty:
                v.redraw()

    # -- one-shot tools ---------------------------------------------------------------------------
    def need_active(self) -> EditSession:
        if self.active is None:
            raise InputError("no label map is being edited: choose or create one in the Segment Editor")
        return self.active

    def _run(self, what: str, fn) -> Any:
        s = self.need_active()
        self.finish_stroke()
        self._apply_settings()
        box = fn(s.editor)
        if box is None:
            self.win.statusBar().showMessage(f"{what}: nothing changed", 3000)
        self.notify_changed()
        return box

    def remove_islands(self, *, keep_largest: bool = False, min_voxels: int = 0, all_labels: bool = False):
        """Keep the largest piece of the active label (``keep_largest``) or remove its pieces
        under ``min_voxels`` voxels (``all_labels``: of every label)."""
        value = None if all_labels else self.active_value
        return self._run("Islands", lambda ed: ed.remove_islands(value, keep_largest=keep_largest,
                                                                 min_voxels=int(min_voxels)))

    def smooth(self, method: str = "median", radius_mm: float = 1.0, in_slice: bool = False,
               all_labels: bool = False):
        value = None if all_labels else self.active_value
        return self._run("Smoothing", lambda ed: ed.smooth(value, method=method, radius_mm=float(radius_mm),
                                                           in_slice=in_slice))

    def fill_between_slices(self, axis: int | None = None, all_labels: bool = False):
        """Interpolate the active label across empty slices along ``axis`` (array axis;
        default: the axis of the view last edited in)."""
        value = None if all_labels else self.active_value
        ax = self.last_axis if axis is None else int(axis)
        return self._run("Fill between slices", lambda ed: ed.fill_between_slices(value, axis=ax))

    # -- history ----------------------------------------------------------------------------------
    def undo(self):
        if self.active is None:
            return None
        self.finish_stroke()
        box = self.active.editor.undo()
        self.notify_changed()
        return box

    def redo(self):
        if self.active is None:
            return None
        self.finish_stroke()
        box = self.active.editor.redo()
        self.notify_changed()
        return box

    def undo_text(self) -> str:
        names = self.active.editor.undo_stack.undo_names if self.active is not None else []
        return f"&Undo {names[-1]}" if names else "&Undo"

    def redo_text(self) -> str:
        names = self.active.editor.undo_stack.redo_names if self.active is not None else []
        return f"&Redo {names[-1]}" if names else "&Redo"

    # -- autosave ---------------------------------------------------------------------------------
    def autosave_now(self) -> list[Path]:
        """Write the recovery file of every session edited since its last autosave."""
        out = []
        for s in list(self.sessions.values()):
            if s.autosaver is None or (s.editor.in_stroke and s is self.active):
                continue
            try:
                p = s.autosaver.save_if_dirty()
            except OSError as e:
                log.warning("autosave of %s failed: %s", s.layer.name, e)
                continue
            if p is not None:
                out.append(p)
        return out

    # -- state ------------------------------------------------------------------------------------
    @property
    def modified_sessions(self) -> list[EditSession]:
        return [s for s in self.sessions.values() if s.modified]

    def notify_changed(self) -> None:
        self.act_undo.setText(self.undo_text())
        self.act_redo.setText(self.redo_text())
        self.act_undo.setEnabled(self.active is not None and self.active.editor.can_undo)
        self.act_redo.setEnabled(self.active is not None and self.active.editor.can_redo)
        for s in self.sessions.values():
            if s.layer.modified != s.modified:
                s.layer.modified = s.modified
        self.state_changed.emit()

    def shutdown(self) -> None:
        self.autosave_timer.stop()
        self._stroke_view = None
        for v in self._views:
            v.removeEventFilter(self)
