"""A 2-D slice view (axial, coronal or sagittal) of a :class:`~app.model.scene.GridScene`.

Each slice is composed as RGBA in numpy (:mod:`app.model.render.compose`) into one reused buffer
that a ``vtkImageActor`` shows in a parallel-projection renderer; nothing VTK is
re-allocated on a slice change. Only the view whose slice changed composes and renders at
once; views that follow (their crosshair moved, or an edit made in another view touches
their slice) redraw lazily, coalesced. An edit recomposes only the pixels of its box. Mouse: left click sets the linked cursor, left drag
window/level (horizontal = window, up = brighter), right drag zoom, middle drag pan, wheel
slices, Ctrl+wheel zoom. Keys: Up/Down one slice, PageUp/PageDown ten.
"""
from __future__ import annotations

import math
from dataclasses import replace
from typing import Any, Callable

import numpy as np
from PySide6.QtCore import QPointF, Qt, Signal
import vtkmodules.vtkRenderingFreeType  # noqa: F401  (text rendering)
from vtkmodules.util.numpy_support import numpy_to_vtk
from vtkmodules.vtkCommonDataModel import vtkImageData
from vtkmodules.vtkFiltersSources import vtkLineSource
from vtkmodules.vtkRenderingCore import (vtkActor, vtkImageActor, vtkPolyDataMapper, vtkRenderer,
                                         vtkTextActor)

from intus.engine.colours import CROSSHAIR, unit

from ..model.layers import ImageLayer, Layer, legend_entries
from ..model.render.compose import ImagePlane, LabelPlane, colormap_lut, compose, label_edges
from ..model.render.planes import EDGE_LETTERS, SLICE_AXIS, Plane
from ..model.render.slice_cache import SliceCache
from ..model.scene import CursorMoved, DataChanged, GridScene, LayerChanged, ReferenceChanged, SceneEvent
from .base import VtkView

#: colour of each orientation: its crosshair line in the other views (3D Slicer's red and
#: green, blue for sagittal: yellow is the fat label's, :mod:`engine.colours`)
VIEW_COLORS = {o: unit(rgb) for o, rgb in CROSSHAIR.items()}
_OTHER = {"axial": ("sagittal", "coronal"), "coronal": ("sagittal", "axial"), "sagittal": ("coronal", "axial")}
DRAG_THRESHOLD_PX = 4


class SliceView(VtkView):
    """Slices of ``scene`` along ``orientation``; ``layer_filter`` picks which of the scene's
    layers this view draws (e.g. only the DXA bone image)."""

    #: dict(world=LPS mm, zyx=canonical index, inside=bool, values=[(layer, value)]) or None
    hovered = Signal(object)
    #: slice index after a change
    slice_changed = Signal(int)

    def __init__(self, orientation: str, scene: GridScene | None = None, parent=None, *,
                 title: str | None = None, layer_filter: Callable[[Layer], bool] | None = None,
                 crosshair: bool = True, cross_color: tuple[float, float, float] | None = None) -> None:
        super().__init__(parent)
        if orientation not in SLICE_AXIS:
            raise ValueError(f"unknown orientation {orientation!r}")
        self.orientation = orientation
        self.axis = SLICE_AXIS[orientation]
        self.title = title or orientation.capitalize()
        self.layer_filter = layer_filter
        self.scene: GridScene | None = None
        self.plane: Plane | None = None
        self.index = -1
        self._fitted = True
        self._press: dict[str, Any] | None = None
        self._wheel_acc = 0
        self._show_crosshair = crosshair
        self._compose_pending = False
        #: contiguous copies of the layers when this orientation's slices are strided in
        #: memory (sagittal on an axial volume), made in the background
        self.slice_cache = SliceCache(self.axis)
        self.setMinimumSize(120, 120)

        self.renderer = vtkRenderer()
        self.renderer.SetBackground(0.0, 0.0, 0.0)
        self.GetRenderWindow().AddRenderer(self.renderer)
        cam = self.renderer.GetActiveCamera()
        cam.ParallelProjectionOn()

        self._rgba = np.zeros((1, 1, 4), dtype=np.uint8)
        self.image_data = vtkImageData()
        self._vtk_array = None
        self._set_buffer(1, 1, (1.0, 1.0))
        self.image_actor = vtkImageActor()
        self.image_actor.GetMapper().SetInputData(self.image_data)
        self.image_actor.InterpolateOff()
        self.image_actor.ForceOpaqueOn()  # alpha is always 255: no translucent pass (halves a render)
        self.renderer.AddActor(self.image_actor)
        #: extra planes composed over the layers (e.g. the editor's threshold preview):
        #: callables ``fn(view) -> LabelPlane | None``; call :meth:`redraw` when they change
        self.overlays: list[Callable[[SliceView], LabelPlane | None]] = []

        self._lines: list[tuple[vtkLineSource, vtkActor]] = []
        for other in _OTHER[orientation]:
            src = vtkLineSource()
            mapper = vtkPolyDataMapper()
            mapper.SetInputConnection(src.GetOutputPort())
            actor = vtkActor()
            actor.SetMapper(mapper)
            actor.GetProperty().SetColor(*(cross_color or VIEW_COLORS[other]))
            actor.GetProperty().SetLineWidth(1.0)
            actor.PickableOff()
            self.renderer.AddActor(actor)
            self._lines.append((src, actor))

        self._texts: dict[str, vtkTextActor] = {}
        places = {"left": (0.01, 0.5, 0, 1), "right": (0.99, 0.5, 2, 1), "bottom": (0.5, 0.01, 1, 0),
                  "top": (0.5, 0.99, 1, 2), "info": (0.01, 0.99, 0, 2)}
        for key, (x, y, hj, vj) in places.items():
            t = vtkTextActor()
            t.GetPositionCoordinate().SetCoordinateSystemToNormalizedViewport()
            t.SetPosition(x, y)
            tp = t.GetTextProperty()
            tp.SetFontSize(14 if key != "info" else 13)
            tp.SetColor(*(VIEW_COLORS.get(orientation, (1, 1, 1)) if key == "info" else (0.85, 0.85, 0.85)))
            tp.SetJustification(hj)
            tp.SetVerticalJustification(vj)
            tp.BoldOn()
            self.renderer.AddViewProp(t)
            self._texts[key] = t
        for key, letter in zip(("left", "right", "bottom", "top"), EDGE_LETTERS[orientation]):
            self._texts[key].SetInput(letter)
        #: the legend (lower right) of the agreement maps drawn: one line per label, in its colour
        self.legend: list[vtkTextActor] = []
        self._legend_shown: list[tuple[str, tuple[int, int, int]]] = []
        if scene is not None:
            self.set_scene(scene)
        else:
            self._refresh_all()

    def _update_legend(self, entries: list[tuple[str, tuple[int, int, int]]]) -> None:
        """Show ``entries`` ((name, RGB) of the agreement maps' labels) as the legend: each
        name in its label's colour on a dark box, stacked up from the lower right."""
        if entries == self._legend_shown:
            return
        self._legend_shown = list(entries)
        while len(self.legend) < len(entries):
            t = vtkTextActor()
            t.GetPositionCoordinate().SetCoordinateSystemToNormalizedViewport()
            tp = t.GetTextProperty()
            tp.SetFontSize(13)
            tp.BoldOn()
            tp.SetJustification(2)
            tp.SetVerticalJustification(0)
            tp.SetBackgroundColor(0.0, 0.0, 0.0)
            tp.SetBackgroundOpacity(0.7)
            t.PickableOff()
            self.renderer.AddViewProp(t)
            self.legend.append(t)
        for n, t in enumerate(self.legend):
            if n < len(entries):
                name, rgb = entries[len(entries) - 1 - n]  # the first entry on top
                t.SetInput(f" {name} ")
                t.GetTextProperty().SetColor(*unit(rgb))
                t.SetPosition(0.99, 0.06 + 0.055 * n)
                t.SetVisibility(True)
            else:
                t.SetVisibility(False)

    # -- scene ------------------------------------------------------------------------------
    def set_scene(self, scene: GridScene | None) -> None:
        """Show ``scene`` (disconnecting from the previous one)."""
        if self.scene is not None:
            self.scene.changed.disconnect(self._on_scene)
        self.scene = scene
        self.slice_cache.drop()
        if scene is not None:
            scene.changed.connect(self._on_scene)
        self._refresh_all()

    def _refresh_all(self) -> None:
        self._setup_grid()
        self.reset_camera()
        self._recompose()
        self._update_overlay()
        self.request_render()

    def _on_scene(self, ev: SceneEvent) -> None:
        if isinstance(ev, ReferenceChanged):
            self.slice_cache.drop()
            self._refresh_all()
            return
        layer = getattr(ev, "layer", None)
        if isinstance(ev, DataChanged):
            self.slice_cache.edited(ev.layer.uid, ev.box)
        elif isinstance(ev, LayerChanged) and ev.attribute == "data":
            self.slice_cache.drop(ev.layer.uid)  # replaced or resampled again
        lazy = False
        if isinstance(ev, CursorMoved):
            if self.scene is not None and self.scene.slice_index(self.axis) != self.index:
                self._recompose()  # this view's slice changed: it redraws at once
            else:
                lazy = True  # only the crosshair moved: this view follows another one (coalesced)
        elif isinstance(ev, (DataChanged, LayerChanged)) and layer not in self.members():
            return  # a layer this view does not draw
        elif isinstance(ev, DataChanged):
            box = ev.box
            if box is not None and not box[self.axis][0] <= self.index < box[self.axis][1]:
                return  # an edit away from this view's slice
            if ev.origin is not None and ev.origin is not self:
                self._compose_pending = True  # painted in another view: compose when rendering
                self.request_render(lazy=True)
                return
            if box is not None and not self._compose_pending and self.plane is not None:
                self._recompose(self.plane.rect(box))  # only the pixels the edit touched
            else:
                self._recompose()
        else:
            self._recompose()
        self._update_overlay()
        self.request_render(lazy=lazy)

    def redraw(self) -> None:
        """Compose the current slice again (e.g. after :attr:`overlays` changed) and render."""
        self._recompose()
        self.request_render()

    def shutdown(self) -> None:
        if self.scene is not None:
            self.scene.changed.disconnect(self._on_scene)
        self.slice_cache.drop()
        super().shutdown()

    def members(self) -> list[Layer]:
        return [] if self.scene is None else self.scene.members(self.layer_filter)

    def active_image(self) -> ImageLayer | None:
        """The topmost visible image layer of this view (target of window/level drags)."""
        imgs = [l for l in self.members() if l.kind == "image" and l.visible]
        return imgs[-1] if imgs else None  # type: ignore[return-value]

    @property
    def n_slices(self) -> int:
        return 0 if self.plane is None else self.plane.n_slices

    # -- image buffer ---------------------------------------------------------------------------
    def _set_buffer(self, w: int, h: int, spacing: tuple[float, float]) -> None:
        if self._rgba.shape[:2] != (h, w):
            self._rgba = np.zeros((h, w, 4), dtype=np.uint8)
            self._vtk_array = numpy_to_vtk(self._rgba.reshape(-1, 4), deep=False)
            self._vtk_array.SetName("rgba")
            self.image_data.SetDimensions(w, h, 1)
            self.image_data.GetPointData().SetScalars(self._vtk_array)
        self.image_data.SetSpacing(spacing[0], spacing[1], 1.0)
        self.image_data.SetOrigin(0.0, 0.0, 0.0)

    def _setup_grid(self) -> None:
        sc = self.scene
        if sc is None or sc.empty:
            self.plane = None
            self.index = -1
            self._set_buffer(1, 1, (1.0, 1.0))
            self.image_actor.SetVisibility(False)
            return
        self.plane = sc.plane(self.orientation)
        w, h = self.plane.size
        self._set_buffer(w, h, self.plane.pixel_spacing)
        self.image_actor.SetVisibility(True)

    def _recompose(self, rect: tuple[slice, slice] | None = None) -> None:
        """Compose the current slice into the RGBA buffer (only ``rect``, (rows, columns)
        of the slice image, when given: the rest is known to be unchanged)."""
        sc, pl = self.scene, self.plane
        if sc is None or pl is None:
            return
        if rect is not None and (rect[0].start >= rect[0].stop or rect[1].start >= rect[1].stop):
            return
        self._compose_pending = False
        self.index = sc.slice_index(self.axis)
        planes: list[ImagePlane | LabelPlane] = []
        members = self.members()
        self.slice_cache.keep(l.uid for l in members)
        for layer in members:
            if not layer.visible or layer.opacity <= 0.0:
                continue
            data = pl.extract(self.slice_cache.source(layer.uid, sc.canonical(layer)), self.index)
            if layer.kind == "image":
                lo, hi = layer.limits  # type: ignore[attr-defined]
                planes.append(ImagePlane(data, lo, hi, colormap_lut(layer.colormap), layer.opacity))  # type: ignore[attr-defined]
            elif getattr(layer, "style", "filled") == "outline":  # each label's edge only, opaque
                alphas = layer.alphas()  # type: ignore[attr-defined]
                alphas[alphas > 0] = 255
                planes.append(LabelPlane(label_edges(data), layer.colors(), alphas))  # type: ignore[attr-defined]
            else:
                planes.append(LabelPlane(data, layer.colors(), layer.alphas()))  # type: ignore[attr-defined]
        for fn in self.overlays:
            extra = fn(self)
            if extra is not None:
                planes.append(extra)
        self._update_legend([e for layer in members if layer.visible and layer.opacity > 0.0
                             for e in legend_entries(layer)])
        if rect is None:
            compose(planes, self._rgba)
        else:
            part = np.empty((rect[0].stop - rect[0].start, rect[1].stop - rect[1].start, 4), dtype=np.uint8)
            self._rgba[rect] = compose([replace(p, data=p.data[rect]) for p in planes], part)
        self._vtk_array.Modified()
        self.image_data.Modified()
        self.slice_changed.emit(self.index)

    def _update_overlay(self) -> None:
        sc, pl = self.scene, self.plane
        if sc is None or pl is None:
            for _, actor in self._lines:
                actor.SetVisibility(False)
            self._texts["info"].SetInput(f"{self.title}: no image")
            return
        X, Y = pl.from_canonical(sc.cursor)
        sx, sy = pl.pixel_spacing
        w, h = pl.size
        x0, x1, y0, y1 = -sx / 2, (w - 0.5) * sx, -sy / 2, (h - 0.5) * sy
        (vsrc, vact), (hsrc, hact) = self._lines
        vsrc.SetPoint1(X, y0, 0.1)
        vsrc.SetPoint2(X, y1, 0.1)
        hsrc.SetPoint1(x0, Y, 0.1)
        hsrc.SetPoint2(x1, Y, 0.1)
        show = self._show_crosshair
        vact.SetVisibility(show)
        hact.SetVisibility(show)
        if pl.n_slices > 1:
            self._texts["info"].SetInput(f"{self.title}  {self.index + 1}/{pl.n_slices}")
        else:
            self._texts["info"].SetInput(self.title)

    # -- rendering ---------------------------------------------------------------------------
    def before_render(self) -> None:
        if self._compose_pending:
            self._recompose()

    def reset_camera(self) -> None:
        """Fit the whole slice in the view, centred (zoom and pan reset)."""
        cam = self.renderer.GetActiveCamera()
        if self.plane is None:
            cx = cy = 0.0
            W = H = 1.0
        else:
            W, H = self.plane.extent_mm
            sx, sy = self.plane.pixel_spacing
            cx, cy = W / 2 - sx / 2, H / 2 - sy / 2
        cam.SetFocalPoint(cx, cy, 0.0)
        cam.SetPosition(cx, cy, 1000.0)
        cam.SetViewUp(0.0, 1.0, 0.0)
        cam.SetClippingRange(1.0, 2000.0)
        aspect = max(self.width(), 1) / max(self.height(), 1)
        cam.SetParallelScale(max(H / 2, W / 2 / aspect) * 1.04)
        self._fitted = True

    def reset_view(self) -> None:
        self.reset_camera()
        self.request_render()

    def resizeEvent(self, ev) -> None:
        super().resizeEvent(ev)
        if self._fitted and self.alive:
            self.reset_camera()

    def showEvent(self, ev) -> None:
        super().showEvent(ev)
        if self._fitted:
            self.reset_camera()
        self.request_render()

    # -- coordinates ---------------------------------------------------------------------------
    def _display_xy(self, pos: QPointF) -> tuple[float, float]:
        r = self._getPixelRatio()
        h = self._RenderWindow.GetSize()[1]
        return pos.x() * r, h - pos.y() * r - 1

    def plane_point(self, pos: QPointF) -> tuple[float, float]:
        """Widget position -> display mm ``(X, Y)`` in the slice plane."""
        x, y = self._display_xy(pos)
        self.renderer.SetDisplayPoint(x, y, 0.0)
        self.renderer.DisplayToWorld()
        w = self.renderer.GetWorldPoint()
        return w[0] / w[3], w[1] / w[3]

    def canonical_at(self, pos: QPointF) -> np.ndarray | None:
        """Continuous canonical ``(z, y, x)`` under widget position ``pos`` on this slice."""
        if self.plane is None:
            return None
        X, Y = self.plane_point(pos)
        return self.plane.to_canonical(X, Y, self.index)

    def widget_pos(self, zyx) -> QPointF:
        """Widget position where canonical ``(z, y, x)`` is drawn (the slice axis ignored)."""
        X, Y = self.plane.from_canonical(zyx)  # type: ignore[union-attr]
        self.renderer.SetWorldPoint(X, Y, 0.0, 1.0)
        self.renderer.WorldToDisplay()
        dx, dy, _ = self.renderer.GetDisplayPoint()
        r = self._getPixelRatio()
        h = self._RenderWindow.GetSize()[1]
        return QPointF(dx / r, (h - 1 - dy) / r)

    def widget_pos_at_world(self, xyz) -> QPointF:
        return self.widget_pos(self.scene.world_to_canonical(xyz))  # type: ignore[union-attr]

    def hover_info(self, pos: QPointF) -> dict[str, Any] | None:
        zyx = self.canonical_at(pos)
        if zyx is None or self.scene is None:
            return None
        shape = np.array(self.scene.shape_c)
        inside = bool(np.all(zyx > -0.5) and np.all(zyx < shape - 0.5))
        values = self.scene.values_at(zyx, self.layer_filter) if inside else []
        return {"world": self.scene.canonical_to_world(zyx), "zyx": zyx, "inside": inside,
                "values": values, "view": self}

    # -- interaction ---------------------------------------------------------------------------
    def set_slice(self, index: int) -> None:
        if self.scene is not None and not self.scene.empty:
            self.scene.step(self.axis, int(index) - self.scene.slice_index(self.axis))

    def step(self, n: int) -> None:
        if self.scene is not None and not self.scene.empty:
            self.scene.step(self.axis, n)

    def set_cursor_at(self, pos: QPointF) -> None:
        """Move the linked cursor to the voxel under ``pos`` (this slice kept)."""
        zyx = self.canonical_at(pos)
        if zyx is None:
            return
        zyx[self.axis] = self.index
        self.scene.set_cursor(np.rint(self.scene.clamp(zyx)))  # type: ignore[union-attr]

    def mousePressEvent(self, ev) -> None:
        self.setFocus(Qt.MouseFocusReason)
        cam = self.renderer.GetActiveCamera()
        layer = self.active_image()
        self._press = {"button": ev.button(), "pos": ev.position(), "dragging": False,
                       "scale": cam.GetParallelScale(), "focal": cam.GetFocalPoint(),
                       "position": cam.GetPosition(), "layer": layer,
                       "wl": (layer.window, layer.level) if layer is not None else None}

    def mouseMoveEvent(self, ev) -> None:
        pos = ev.position()
        p = self._press
        if p is not None:
            dx, dy = pos.x() - p["pos"].x(), pos.y() - p["pos"].y()
            if not p["dragging"] and abs(dx) + abs(dy) >= DRAG_THRESHOLD_PX:
                p["dragging"] = True
            if p["dragging"]:
                self._drag(p, dx, dy)
        self.hovered.emit(self.hover_info(pos))

    def _drag(self, p: dict[str, Any], dx: float, dy: float) -> None:
        cam = self.renderer.GetActiveCamera()
        b = p["button"]
        if b == Qt.LeftButton:
            layer = p["layer"]
            if layer is None:
                return
            lo, hi = layer.value_range
            span = max(hi - lo, p["wl"][0], 1e-6)
            w0, l0 = p["wl"]
            layer.set_window_level(max(w0 + dx / max(self.width(), 1) * span, span * 1e-3),
                                   l0 + dy / max(self.height(), 1) * span)
        elif b == Qt.RightButton:
            cam.SetParallelScale(p["scale"] * math.exp(dy * 0.01))
            self._fitted = False
            self.request_render()
        elif b == Qt.MiddleButton:
            k = 2.0 * p["scale"] / max(self.height(), 1)
            fx, fy, fz = p["focal"]
            px, py, pz = p["position"]
            cam.SetFocalPoint(fx - dx * k, fy + dy * k, fz)
            cam.SetPosition(px - dx * k, py + dy * k, pz)
            self._fitted = False
            self.request_render()

    def mouseReleaseEvent(self, ev) -> None:
        p, self._press = self._press, None
        if p is not None and p["button"] == Qt.LeftButton and not p["dragging"]:
            self.set_cursor_at(p["pos"])

    def mouseDoubleClickEvent(self, ev) -> None:
        pass

    def wheelEvent(self, ev) -> None:
        self._wheel_acc += ev.angleDelta().y()
        steps = int(self._wheel_acc / 120)
        if steps == 0:
            return
        self._wheel_acc -= steps * 120
        if ev.modifiers() & Qt.ControlModifier:
            self.zoom(1.1 ** steps)
        else:
            self.step(steps)

    def zoom(self, factor: float) -> None:
        cam = self.renderer.GetActiveCamera()
        cam.SetParallelScale(cam.GetParallelScale() / factor)
        self._fitted = False
        self.request_render()

    def keyPressEvent(self, ev) -> None:
        steps = {Qt.Key_Up: 1, Qt.Key_Down: -1, Qt.Key_PageUp: 10, Qt.Key_PageDown: -10}.get(ev.key())
        if steps is None:
            ev.ignore()
            return
        self.step(steps)

    def keyReleaseEvent(self, ev) -> None:
        ev.ignore()

    def leaveEvent(self, ev) -> None:
        self.hovered.emit(None)
