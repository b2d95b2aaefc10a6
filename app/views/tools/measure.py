"""What the measurement tools share: :class:`MeasureController` (the open study's
:class:`~engine.measurements.Measurements`, the selected one, undo / redo, export), the
drawing of the measurements on each slice view (:class:`MeasurementOverlay`) and
:class:`PointsTool`, a tool that places ``n`` points (ruler: 2, angle: 3, fiducial: 1).

Placing: press-drag-release draws the first segment (a ruler at once); clicks place the
points one by one, the next one following the mouse. A press on a point of an existing
measurement drawn in the view drags that point (one undo step). Delete removes the selected
measurement; Ctrl+Z / Ctrl+Shift+Z undo / redo measurements while a measurement tool is
active. A measurement is drawn in the views whose slice holds all its points (on the DXA:
always), in the space it was made in.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np
from PySide6.QtCore import QEvent, QObject, QPointF, Qt, Signal
import vtkmodules.vtkRenderingFreeType  # noqa: F401  (text rendering)
from vtkmodules.vtkCommonCore import vtkPoints
from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData
from vtkmodules.vtkRenderingCore import vtkActor, vtkPolyDataMapper, vtkTextActor

from intus.engine import colours
from intus.engine.measurements import KINDS, Measurement, Measurements

from .base import OVERLAY_Z, Tool, ToolEvent

#: colour of measurements (:data:`engine.colours.MEASUREMENT`); the selected one is drawn
#: thicker, its text paler
MEASURE_COLOR = colours.unit(colours.MEASUREMENT)
SELECTED_TEXT_COLOR = tuple(0.5 + 0.5 * c for c in MEASURE_COLOR)
#: (line width, point size) of measurements, and of the selected one (px)
WIDTHS = {"all": (2.0, 7.0), "selected": (3.5, 10.0)}
#: a press this close (widget px) to a measurement's point drags it
HIT_PX = 7.0
#: a drag shorter than this (widget px) is a click
CLICK_PX = 4.0
#: texts are drawn this far (screen px, right and up) from the point they label
TEXT_OFFSET_PX = 6.0


def on_slice(view, m: Measurement) -> np.ndarray | None:
    """Display mm ``(n, 2)`` of ``m``'s points in ``view`` when they all lie on its current
    slice (within half a voxel), else ``None``."""
    sc, pl = view.scene, view.plane
    if sc is None or pl is None or sc.empty or m.space != sc.space:
        return None
    zyx = np.atleast_2d(sc.world_to_canonical(m.points))
    if np.any(np.abs(zyx[:, view.axis] - view.index) > 0.5 + 1e-6):
        return None
    return np.array([pl.from_canonical(p) for p in zyx], dtype=np.float64)


class MeasurementOverlay:
    """The measurements drawn in one slice view: all lines and points in one actor (the
    selected measurement in a second one), a text beside each."""

    def __init__(self, view, controller: "MeasureController") -> None:
        self.view, self.ctl = view, controller
        self.actors = {}
        for key in ("all", "selected"):
            mapper = vtkPolyDataMapper()
            poly = vtkPolyData()
            mapper.SetInputData(poly)
            a = vtkActor()
            a.SetMapper(mapper)
            p = a.GetProperty()
            p.SetColor(*MEASURE_COLOR)
            p.SetLineWidth(WIDTHS[key][0])
            p.SetPointSize(WIDTHS[key][1])
            p.SetRenderPointsAsSpheres(False)
            p.LightingOff()
            a.PickableOff()
            view.renderer.AddActor(a)
            self.actors[key] = (a, poly)
        self.texts: list[vtkTextActor] = []
        #: uid -> display mm points drawn now (what hit tests use)
        self.drawn: dict[int, np.ndarray] = {}
        view.slice_changed.connect(lambda _i: self.update())

    def _text(self, n: int) -> vtkTextActor:
        while len(self.texts) <= n:
            t = vtkTextActor()
            t.GetPositionCoordinate().SetCoordinateSystemToWorld()
            tp = t.GetTextProperty()
            tp.SetFontSize(13)
            tp.BoldOn()
            tp.SetColor(*MEASURE_COLOR)
            tp.SetShadow(True)
            t.PickableOff()
            self.view.renderer.AddViewProp(t)
            self.texts.append(t)
        return self.texts[n]

    def update(self, render: bool = True) -> None:
        if not self.view.alive:
            return
        ms = list(self.ctl.model) if self.ctl.model is not None else []
        preview = self.ctl.preview if self.ctl.preview_view is self.view else None
        shown: list[tuple[Measurement, np.ndarray]] = []
        self.drawn = {}
        for m in ms + ([preview] if preview is not None else []):
            xy = on_slice(self.view, m)
            if xy is not None:
                shown.append((m, xy))
                if m is not preview:
                    self.drawn[m.uid] = xy
        sel = self.ctl.selected
        for key in ("all", "selected"):
            _, poly = self.actors[key]
            items = [(m, xy) for m, xy in shown if (m is sel) == (key == "selected")]
            _fill(poly, [xy for _, xy in items], [m.kind for m, _ in items])
        n = 0
        # texts sit TEXT_OFFSET_PX screen pixels up-right of their anchor (mm per pixel now)
        mm_per_px = 2.0 * self.view.renderer.GetActiveCamera().GetParallelScale() / max(self.view.height(), 1)
        off = TEXT_OFFSET_PX * mm_per_px
        for m, xy in shown:
            t = self._text(n)
            n += 1
            anchor = xy[1] if m.kind == "angle" else xy.mean(axis=0) if m.kind == "distance" else xy[0]
            t.SetInput(m.text() if m.kind == "point" or m is preview else f"{m.name}: {m.text()}")
            t.GetPositionCoordinate().SetValue(float(anchor[0]) + off, float(anchor[1]) + off, OVERLAY_Z)
            t.GetTextProperty().SetColor(*(SELECTED_TEXT_COLOR if m is sel else MEASURE_COLOR))
            t.SetVisibility(True)
        for t in self.texts[n:]:
            t.SetVisibility(False)
        if render:
            self.view.request_render()

    def hit(self, pos: QPointF) -> tuple[Measurement, int] | None:
        """The measurement point drawn within :data:`HIT_PX` of widget position ``pos``."""
        best, best_d = None, HIT_PX
        for uid, xy in self.drawn.items():
            m = self.ctl.model.by_uid(uid) if self.ctl.model is not None else None
            if m is None:
                continue
            for i, p in enumerate(m.points):
                w = self.view.widget_pos_at_world(p)
                d = float(np.hypot(w.x() - pos.x(), w.y() - pos.y()))
                if d <= best_d:
                    best, best_d = (m, i), d
        return best


def _fill(poly: vtkPolyData, shapes: list[np.ndarray], kinds: list[str]) -> None:
    """Put polylines (rulers, angles) and vertices (every point) of ``shapes`` (display mm
    (n, 2) each) in ``poly``."""
    pts, lines, verts = vtkPoints(), vtkCellArray(), vtkCellArray()
    k = 0
    for xy, kind in zip(shapes, kinds):
        ids = []
        for x, y in xy:
            pts.InsertNextPoint(float(x), float(y), OVERLAY_Z)
            verts.InsertNextCell(1)
            verts.InsertCellPoint(k)
            ids.append(k)
            k += 1
        if kind != "point" and len(ids) > 1:
            lines.InsertNextCell(len(ids))
            for i in ids:
                lines.InsertCellPoint(i)
    poly.SetPoints(pts)
    poly.SetLines(lines)
    poly.SetVerts(verts)
    poly.Modified()


class MeasureController(QObject):
    """The measurements of the window's open study (``model``: its
    :class:`~engine.measurements.Measurements`), drawn in the attached views. Signals
    ``changed()`` after any change of the measurements or the selection."""

    changed = Signal()

    def __init__(self, parent=None) -> None:
        super().__init__(parent)
        self.model: Measurements | None = None
        self.selected: Measurement | None = None
        self.overlays: dict[int, MeasurementOverlay] = {}
        self.preview: Measurement | None = None  # being placed (not in the model yet)
        self.preview_view = None
        #: called when another study's measurements are shown (tools drop half-placed points)
        self.on_reset: list[Callable[[], None]] = []

    def set_model(self, model: Measurements | None) -> None:
        if self.model is not None and self._on_change in self.model.listeners:
            self.model.listeners.remove(self._on_change)
        self.model, self.selected = model, None
        for fn in list(self.on_reset):
            fn()
        self.clear_preview(update=False)
        if model is not None:
            model.listeners.append(self._on_change)
        self.update_views()
        self.changed.emit()

    def _on_change(self, m: Measurement | None) -> None:
        if self.selected is not None and self.model is not None and self.selected not in self.model.items:
            self.selected = None
        self.update_views()
        self.changed.emit()

    def overlay(self, view) -> MeasurementOverlay:
        o = self.overlays.get(id(view))
        if o is None:
            o = self.overlays[id(view)] = MeasurementOverlay(view, self)
        return o

    def update_views(self) -> None:
        for o in self.overlays.values():
            o.update()

    def select(self, m: Measurement | None) -> None:
        if m is not self.selected:
            self.selected = m
            self.update_views()
            self.changed.emit()

    def set_preview(self, view, m: Measurement | None) -> None:
        old = self.preview_view
        self.preview, self.preview_view = m, (view if m is not None else None)
        for v in {id(x): x for x in (old, view) if x is not None}.values():
            self.overlay(v).update()

    def clear_preview(self, update: bool = True) -> None:
        v = self.preview_view
        self.preview = self.preview_view = None
        if update and v is not None:
            self.overlay(v).update()

    # -- edits -----------------------------------------------------------------------------
    def remove_selected(self) -> bool:
        if self.model is None or self.selected is None:
            return False
        self.model.remove(self.selected)
        return True

    def undo(self) -> bool:
        return self.model is not None and self.model.undo()

    def redo(self) -> bool:
        return self.model is not None and self.model.redo()

    def export(self, path: str | Path) -> Path:
        """All measurements to ``path`` (.csv / .json): :meth:`Measurements.export`."""
        from intus.engine.errors import InputError

        if self.model is None:
            raise InputError("no study is open")
        return self.model.export(path)


class PointsTool(Tool):
    """Place a measurement of :attr:`kind` (its number of points from
    :data:`engine.measurements.KINDS`) in a slice view; drag existing points."""

    kind = "point"

    def __init__(self, controller: MeasureController) -> None:
        super().__init__()
        self.ctl = controller
        self._pending: list[np.ndarray] = []
        self._view = None
        self._space = ""
        controller.on_reset.append(self._reset)

    @property
    def n_points(self) -> int:
        return KINDS[self.kind]

    def view_attached(self, view) -> None:
        self.ctl.overlay(view)

    def activate(self) -> None:
        for v in self.host.views if self.host is not None else ():
            v.setCursor(Qt.CrossCursor)

    def deactivate(self) -> None:
        self._reset()
        for v in self.host.views if self.host is not None else ():
            v.unsetCursor()

    def _reset(self) -> None:
        self._pending, self._view = [], None
        self.ctl.clear_preview()

    def _show_pending(self, extra: np.ndarray | None = None) -> None:
        pts = list(self._pending) + ([extra] if extra is not None else [])
        if not pts or self._view is None:
            self.ctl.clear_preview()
            return
        while len(pts) < self.n_points:
            pts.append(pts[-1])
        self.ctl.set_preview(self._view, Measurement(self.kind, "", np.array(pts[: self.n_points]), self._space))

    def hover(self, ev: ToolEvent) -> None:
        if self._pending and ev.view is self._view and ev.world is not None:
            self._show_pending(ev.world)

    def key(self, view, qev) -> bool:
        if qev.key() in (Qt.Key_Delete, Qt.Key_Backspace):
            return self.ctl.remove_selected()
        return False

    def press(self, ev: ToolEvent):
        if ev.world is None or self.ctl.model is None:
            return None
        if not self._pending:
            hit = self.ctl.overlay(ev.view).hit(ev.pos)
            if hit is not None:
                return self._drag_point(ev, *hit)
        if self._pending and (ev.view is not self._view or on_slice(ev.view, self._preview_of(ev)) is None):
            self._reset()  # another view or slice: start again here
        if not self._pending:
            self._view, self._space = ev.view, ev.space
        return self._place(ev)

    def _preview_of(self, ev: ToolEvent) -> Measurement:
        pts = (list(self._pending) + [ev.world] * self.n_points)[: self.n_points]
        return Measurement(self.kind, "", np.array(pts), self._space or ev.space)

    def _place(self, ev: ToolEvent):
        """A press places a point; a drag from the first point places the second."""
        self._pending.append(np.asarray(ev.world, float))
        if len(self._pending) == self.n_points and self.n_points == 1:
            self._commit()
            return True
        first = len(self._pending) == 1
        start = QPointF(ev.pos)
        dragged = False
        self._show_pending()
        while True:
            ev = yield
            far = abs(ev.pos.x() - start.x()) + abs(ev.pos.y() - start.y()) >= CLICK_PX
            if ev.world is not None and (dragged or far):
                if first and not dragged:  # dragging from the first point places the second
                    self._pending.append(np.asarray(ev.world, float))
                dragged = True
                self._pending[-1] = np.asarray(ev.world, float)  # the point placed follows
                self._show_pending()
            if ev.type == "release":
                break
        if len(self._pending) >= self.n_points:
            self._commit()
        else:
            self._show_pending()

    def _commit(self) -> None:
        pts = np.array(self._pending[: self.n_points])
        space, view = self._space, self._view
        self._pending, self._view = [], None
        self.ctl.clear_preview(update=False)
        m = self.ctl.model.create(self.kind, pts, space)  # type: ignore[union-attr]
        self.ctl.select(m)
        if view is not None:
            self.ctl.overlay(view).update()

    def _drag_point(self, ev: ToolEvent, m: Measurement, i: int):
        start = m.points.copy()
        self.ctl.select(m)
        model = self.ctl.model
        moved = False
        try:
            while True:
                ev = yield
                if ev.world is not None and ev.type == "move":
                    pts = m.points.copy()
                    pts[i] = ev.world
                    model.set_points(m, pts)  # type: ignore[union-attr]
                    moved = True
                if ev.type == "release":
                    break
        except GeneratorExit:  # Esc or another tool during the drag: the point goes back
            if moved and m in model.items:  # type: ignore[union-attr]
                model.set_points(m, start)  # type: ignore[union-attr]
            raise
        if moved:
            pts = m.points.copy()
            if ev.world is not None:
                pts[i] = ev.world
            model.set_points(m, pts, undo_from=start)  # type: ignore[union-attr]


class UndoKeys(QObject):
    """While a measurement tool is active, Ctrl+Z / Ctrl+Shift+Z (Ctrl+Y) in a slice view undo
    and redo measurements rather than label edits: the shortcut override is taken so the key
    reaches the view, where :meth:`eventFilter` handles it."""

    def __init__(self, host, controller: MeasureController, active: Callable[[], bool]) -> None:
        super().__init__(host)
        self.ctl, self.active = controller, active

    def eventFilter(self, obj, ev) -> bool:
        t = ev.type()
        if t not in (QEvent.ShortcutOverride, QEvent.KeyPress) or not self.active():
            return False
        what = _undo_key(ev)
        if what is None:
            return False
        if t == QEvent.ShortcutOverride:
            ev.accept()
            return True
        (self.ctl.undo if what == "undo" else self.ctl.redo)()
        return True


def _undo_key(ev: Any) -> str | None:
    mods = ev.modifiers() & (Qt.ControlModifier | Qt.ShiftModifier | Qt.AltModifier)
    if ev.key() == Qt.Key_Z and mods == Qt.ControlModifier:
        return "undo"
    if (ev.key() == Qt.Key_Z and mods == (Qt.ControlModifier | Qt.ShiftModifier)) or (
            ev.key() == Qt.Key_Y and mods == Qt.ControlModifier):
        return "redo"
    return None
