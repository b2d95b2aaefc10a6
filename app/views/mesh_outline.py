"""Mesh outlines on the slice views: each outlined mesh layer (``MeshLayer.outline``) drawn
in its colour as its intersection contour with the view's slice plane, or, on a 2-D grid
(the DXA view), as the outline of its projection along the grid's normal (A-P).

The geometry is the engine's (:mod:`engine.mesh_slicing`); this module only maps it into the
view's display millimetres and draws it as line actors. The mesh is taken once into the
scene's canonical voxel-index frame (an affine map), where a slice is the plane
``q[axis] = index``, so a slice change costs one indexed cut (well under a millisecond for a
100k-triangle mesh) and one small VTK array update. Projected outlines are rasterised once
per mesh and grid, off the GUI thread.

The outlines are brought up to date just before each render of the view (the render window's
``StartEvent``), so anything that redraws the view (slice change, new scene, a mesh layer
toggled) redraws them; the view's own code is untouched.
"""
from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray
from PySide6.QtCore import QObject, QRunnable, QThreadPool, Signal
from vtkmodules.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray
from vtkmodules.vtkCommonCore import vtkPoints
from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData
from vtkmodules.vtkRenderingCore import vtkActor, vtkPolyDataMapper

from intus.engine.mesh_slicing import MeshSlicer, polylines_to_segments, projected_outline

from ..model.layers import Layer, LayerList, MeshLayer, mesh_members

log = logging.getLogger(__name__)

#: display z of the outlines: over the slice image (z 0), under the crosshair (z 0.1)
OUTLINE_Z = 0.05
LINE_WIDTH = 2.0
_WATCHED = ("visible", "outline", "color", "opacity")


def _affine_of(fn, dim_in: int = 3) -> NDArray[np.float64]:
    """The (n_out, dim_in + 1) matrix of an affine map ``fn`` (evaluated at 0 and the unit vectors)."""
    pts = np.vstack([np.zeros(dim_in), np.eye(dim_in)])
    out = np.array([np.asarray(fn(p), dtype=np.float64) for p in pts])
    m = np.empty((out.shape[1], dim_in + 1))
    m[:, :dim_in] = (out[1:] - out[0]).T
    m[:, dim_in] = out[0]
    return m


class _Outline:
    """One mesh layer's line actor in one view."""

    def __init__(self, renderer) -> None:
        self.points = vtkPoints()
        self.lines = vtkCellArray()
        self.poly = vtkPolyData()
        self.poly.SetPoints(self.points)
        self.poly.SetLines(self.lines)
        mapper = vtkPolyDataMapper()
        mapper.SetInputData(self.poly)
        mapper.ScalarVisibilityOff()
        self.actor = vtkActor()
        self.actor.SetMapper(mapper)
        p = self.actor.GetProperty()
        p.SetLineWidth(LINE_WIDTH)
        p.LightingOff()  # the layer's exact colour
        self.actor.PickableOff()
        self.actor.SetVisibility(False)
        renderer.AddActor(self.actor)
        self.key: Any = None
        self.segments = np.zeros((0, 2, 2))

    def set_segments(self, seg: NDArray[np.float64]) -> None:
        """Draw segments ``(K, 2, 2)`` in display mm."""
        self.segments = seg
        n = 2 * len(seg)
        pts = np.empty((max(n, 1), 3), dtype=np.float32)
        pts[:] = OUTLINE_Z
        if n:
            pts[:n, :2] = seg.reshape(-1, 2)
        self.points.SetData(numpy_to_vtk(pts, deep=True))
        self.lines.SetData(numpy_to_vtkIdTypeArray(np.arange(0, n + 1, 2, dtype=np.int64), deep=True),
                           numpy_to_vtkIdTypeArray(np.arange(n, dtype=np.int64), deep=True))
        self.poly.Modified()


class _Task(QRunnable):
    def __init__(self, owner: "MeshOutlines", uid: int, key: Any, fn) -> None:
        super().__init__()
        self.owner, self.uid, self.key, self.fn = owner, uid, key, fn

    def run(self) -> None:
        try:
            result: Any = self.fn()
        except Exception as e:  # delivered, logged on the GUI thread
            result = e
        try:
            self.owner.projected.emit((self.uid, self.key, result))
        except RuntimeError:  # the view went away meanwhile
            pass


class MeshOutlines(QObject):
    """The outlines of a slice view's outlined mesh layers (see the module docstring).

    ``view`` is a :class:`~app.views.slice_view.SliceView`; its scene's :class:`LayerList`
    is followed (mesh layers added, removed, toggled). :attr:`pending` is true while a
    projected outline is being computed.
    """

    #: (layer uid, key, world segments (K, 2, 3) or an exception), from a worker thread
    projected = Signal(object)

    def __init__(self, view) -> None:
        super().__init__(view)
        self.view = view
        self.outlines: dict[int, _Outline] = {}
        self._slicers: dict[int, tuple[Any, MeshSlicer]] = {}
        self._projections: dict[int, tuple[Any, NDArray[np.float64]]] = {}
        self._pending: dict[int, Any] = {}
        self._layers: LayerList | None = None
        #: milliseconds the last update took (cut + VTK arrays)
        self.last_update_ms = 0.0
        self.projected.connect(self._on_projected)
        view.GetRenderWindow().AddObserver("StartEvent", self._on_render)

    # -- state for tests and callers ----------------------------------------------------------
    @property
    def pending(self) -> bool:
        return bool(self._pending)

    def segments(self, layer: Layer) -> NDArray[np.float64]:
        """The display-mm segments ``(K, 2, 2)`` last drawn for ``layer`` (empty if hidden)."""
        o = self.outlines.get(layer.uid)
        return o.segments if o is not None and o.actor.GetVisibility() else np.zeros((0, 2, 2))

    # -- layer list -----------------------------------------------------------------------------
    def _bind(self, layers: LayerList | None) -> None:
        if layers is self._layers:
            return
        if self._layers is not None:
            self._layers.added.disconnect(self._on_added)
            self._layers.removed.disconnect(self._on_removed)
            self._layers.layer_changed.disconnect(self._on_changed)
        for uid in list(self.outlines):
            self._drop(uid)
        self._layers = layers
        if layers is not None:
            layers.added.connect(self._on_added)
            layers.removed.connect(self._on_removed)
            layers.layer_changed.connect(self._on_changed)

    def _alive(self) -> bool:
        if self.view.alive:
            return True
        self._bind(None)
        return False

    def _on_added(self, layer: Layer, index: int) -> None:
        if mesh_members(layer) and self._alive():
            self.view.request_render()

    def _on_removed(self, layer: Layer) -> None:
        if mesh_members(layer) and self._alive():
            for m in mesh_members(layer):
                self._drop(m.uid)
            self.view.request_render()

    def _on_changed(self, layer: Layer, attr: str) -> None:
        if layer.kind in ("mesh", "mesh_group") and attr in _WATCHED and self._alive():
            self.view.request_render()

    def _drop(self, uid: int) -> None:
        o = self.outlines.pop(uid, None)
        if o is not None and self.view.alive:
            self.view.renderer.RemoveActor(o.actor)
        self._slicers.pop(uid, None)
        self._projections.pop(uid, None)
        self._pending.pop(uid, None)

    # -- update before each render ----------------------------------------------------------------
    def _on_render(self, _obj=None, _event=None) -> None:
        try:
            self.update()
        except Exception:  # an outline must never break the view's rendering
            log.exception("mesh outlines of the %s view failed", getattr(self.view, "orientation", "?"))

    def update(self) -> None:
        """Bring every outline up to date with the view's scene, slice and mesh layers."""
        t0 = time.perf_counter()
        view = self.view
        sc, pl = view.scene, view.plane
        self._bind(None if sc is None else sc.layers)
        wanted: dict[int, MeshLayer] = {}
        if sc is not None and pl is not None and not sc.empty:
            for layer in sc.layers.meshes():  # group parts included
                if layer.drawn and layer.outline and len(layer.mesh.faces):
                    wanted[layer.uid] = layer
        for uid, o in self.outlines.items():
            if uid not in wanted:
                o.actor.SetVisibility(False)
        for uid, layer in wanted.items():
            o = self.outlines.get(uid)
            if o is None:
                o = self.outlines[uid] = _Outline(view.renderer)
            o.actor.GetProperty().SetColor(*(c / 255.0 for c in layer.color))
            projected = self._projects(sc)
            mesh_key = (id(layer.mesh), id(layer.mesh.vertices), id(layer.mesh.faces))
            scene_key = (id(sc), id(sc.geometry), sc.shape)
            key = (scene_key, view.orientation, mesh_key) + (() if projected else (view.index,))
            if o.key != key:
                seg = self._projected_segments(layer, sc, mesh_key) if projected else \
                    self._cut_segments(layer, sc, scene_key, mesh_key, view.axis, view.index)
                if seg is None:  # still being computed
                    o.actor.SetVisibility(False)
                    continue
                o.set_segments(self._to_display(seg, sc, pl))
                o.key = key
            o.actor.SetVisibility(len(o.segments) > 0)
        self.last_update_ms = (time.perf_counter() - t0) * 1000.0

    @staticmethod
    def _projects(sc) -> bool:
        """A 2-D grid (the DXA scene): meshes are shown by their projected outline."""
        return sc.space == "dxa" and sc.shape is not None and sc.shape[0] == 1

    @staticmethod
    def _to_display(seg: NDArray[np.float64], sc, pl) -> NDArray[np.float64]:
        """Canonical-index segments ``(K, 2, 3)`` -> display mm ``(K, 2, 2)`` of plane ``pl``."""
        if len(seg) == 0:
            return np.zeros((0, 2, 2))
        disp = _affine_of(pl.from_canonical)  # (2, 4): canonical -> display mm
        flat = seg.reshape(-1, 3)
        return (flat @ disp[:, :3].T + disp[:, 3]).reshape(-1, 2, 2)

    def _canonical_frame(self, sc) -> NDArray[np.float64]:
        return _affine_of(sc.world_to_canonical)  # (3, 4): world LPS mm -> canonical index

    def _cut_segments(self, layer: MeshLayer, sc, scene_key, mesh_key, axis: int, index: int) -> NDArray:
        got = self._slicers.get(layer.uid)
        if got is None or got[0] != (scene_key, mesh_key):
            slicer = MeshSlicer(layer.mesh.vertices, layer.mesh.faces, self._canonical_frame(sc))
            got = self._slicers[layer.uid] = ((scene_key, mesh_key), slicer)
        return got[1].cut(axis, float(index))  # canonical (z, y, x)

    def _projected_segments(self, layer: MeshLayer, sc, mesh_key) -> NDArray | None:
        """The projected outline in canonical coordinates, or None while it is computed."""
        geom = sc.geometry
        key = (mesh_key, id(geom), sc.shape)
        got = self._projections.get(layer.uid)
        if got is not None and got[0] == key:
            world = got[1]
        else:
            if self._pending.get(layer.uid) != key:
                self._pending[layer.uid] = key
                mesh, shape = layer.mesh, (int(sc.shape[1]), int(sc.shape[2]))
                fn = lambda: polylines_to_segments(projected_outline(mesh.vertices, mesh.faces, geom, shape))  # noqa: E731
                QThreadPool.globalInstance().start(_Task(self, layer.uid, key, fn))
            return None
        if len(world) == 0:
            return np.zeros((0, 2, 3))
        frame = self._canonical_frame(sc)
        return (world.reshape(-1, 3) @ frame[:, :3].T + frame[:, 3]).reshape(-1, 2, 3)

    def _on_projected(self, item) -> None:
        uid, key, result = item
        if self._pending.get(uid) != key:
            return  # stale (the mesh or the grid changed meanwhile, or the layer went)
        del self._pending[uid]
        if isinstance(result, Exception):
            log.error("projected outline of layer %s failed: %s", uid, result)
            result = np.zeros((0, 2, 3))
        self._projections[uid] = (key, result)
        if self.view.alive:
            self.view.request_render()


def attach_mesh_outlines(views) -> list[MeshOutlines]:
    """A :class:`MeshOutlines` for each slice view of ``views`` (kept as ``view.mesh_outlines``)."""
    out = []
    for v in views:
        if getattr(v, "mesh_outlines", None) is None:
            v.mesh_outlines = MeshOutlines(v)
        out.append(v.mesh_outlines)
    return out
