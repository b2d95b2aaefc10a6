"""A grid scene: the layers of one space drawn on one reference grid, and the linked cursor.

The reference grid is the first image layer of the space (else its first label map).
Every other layer is shown resampled onto it once (nearest for labels, linear for images),
so slice views only slice numpy arrays. The cursor is kept as a continuous canonical index
``(z, y, x)`` on the reference grid (see :func:`engine.geometry.canonical_view`).
Qt-free.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable, Union

import numpy as np
from numpy.typing import NDArray

from intus.engine.geometry import CanonicalView, Geometry, canonical_view
from intus.engine.resample import resample_to_grid

from .layers import Layer, LayerList, Signal
from .render.planes import Plane

log = logging.getLogger(__name__)


# -- what a scene tells its views (``GridScene.changed(event)``) ----------------------------------

@dataclass(frozen=True)
class ReferenceChanged:
    """The reference grid changed (another reference layer, or none)."""


@dataclass(frozen=True)
class LayersChanged:
    """``layer`` was added to or removed from the scene's space."""

    layer: Layer


@dataclass(frozen=True)
class LayerChanged:
    """An attribute of ``layer`` changed (``"data"``: its array was replaced or must be
    resampled again)."""

    layer: Layer
    attribute: str


@dataclass(frozen=True)
class DataChanged:
    """Values of ``layer`` changed in place inside ``box`` (canonical ``((z0, z1), (y0, y1),
    (x0, x1))``; ``None``: anywhere), in the view ``origin`` (it redraws at once, the others
    lazily; ``None``: no view)."""

    layer: Layer
    box: tuple[tuple[int, int], ...] | None = None
    origin: object | None = None


@dataclass(frozen=True)
class CursorMoved:
    """The linked cursor moved to canonical ``(z, y, x)``."""

    cursor: tuple[float, float, float]


SceneEvent = Union[ReferenceChanged, LayersChanged, LayerChanged, DataChanged, CursorMoved]


class GridScene:
    """Layers of ``space`` of a :class:`LayerList` on one reference grid.

    ``changed(event)`` is emitted with a :data:`SceneEvent`: :class:`ReferenceChanged`,
    :class:`LayersChanged`, :class:`LayerChanged`, :class:`DataChanged`,
    :class:`CursorMoved`.
    """

    def __init__(self, layers: LayerList, space: str = "volume") -> None:
        self.layers = layers
        self.space = space
        self.changed = Signal()
        self.reference: Layer | None = None
        self.geometry: Geometry | None = None
        self.shape: tuple[int, int, int] | None = None
        self.view: CanonicalView | None = None
        self.shape_c: tuple[int, int, int] = (1, 1, 1)
        self.spacing_c: tuple[float, float, float] = (1.0, 1.0, 1.0)
        self.cursor = np.zeros(3)
        self._cache: dict[int, NDArray] = {}
        layers.added.connect(self._on_added)
        layers.removed.connect(self._on_removed)
        layers.layer_changed.connect(self._on_layer_changed)
        self._choose_reference()

    # -- membership ---------------------------------------------------------------------
    def members(self, keep: Callable[[Layer], bool] | None = None) -> list[Layer]:
        """Image and label layers of this space in drawing order (optionally filtered)."""
        return [l for l in self.layers if l.space == self.space and l.kind in ("image", "labels")
                and (keep is None or keep(l))]

    @property
    def empty(self) -> bool:
        return self.reference is None

    def _choose_reference(self) -> None:
        cands = self.members()
        ref = next((l for l in cands if l.kind == "image"), None) or (cands[0] if cands else None)
        if ref is self.reference:
            return
        self.reference = ref
        self._cache.clear()
        if ref is None:
            self.geometry = self.shape = self.view = None
            self.shape_c, self.spacing_c = (1, 1, 1), (1.0, 1.0, 1.0)
        else:
            self.geometry, self.shape = ref.geometry, tuple(ref.array.shape[:3])  # RGB: (k, j, i, 3)
            self.view = canonical_view(self.geometry)
            shp = self.view.apply(np.empty(self.shape, dtype=np.uint8))
            self.shape_c = tuple(int(n) for n in shp.shape)  # type: ignore[assignment]
            self.spacing_c = tuple(float(s) for s in self.view.spacing(self.geometry))  # type: ignore[assignment]
            self.cursor = (np.array(self.shape_c, dtype=np.float64) - 1.0) / 2.0
            self.cursor = np.floor(self.cursor)
        self.changed.emit(ReferenceChanged())

    def _on_added(self, layer: Layer, index: int) -> None:
        if layer.space != self.space:
            return
        if self.reference is None or (layer.kind == "image" and self.reference.kind != "image"):
            self._choose_reference()
        self.changed.emit(LayersChanged(layer))

    def _on_removed(self, layer: Layer) -> None:
        self._cache.pop(layer.uid, None)
        if layer.space != self.space:
            return
        if layer is self.reference:
            self.reference = None
            self._choose_reference()
        self.changed.emit(LayersChanged(layer))

    def _on_layer_changed(self, layer: Layer, attr: str) -> None:
        if layer.space == self.space:
            self.changed.emit(LayerChanged(layer, attr))

    # -- data -----------------------------------------------------------------------------
    def on_grid(self, layer: Layer) -> bool:
        return (self.geometry is not None and tuple(layer.array.shape[:3]) == self.shape
                and layer.geometry.isclose(self.geometry))

    def precompute(self, layer: Layer) -> NDArray:
        """The layer's array resampled onto the reference grid, ``[k, j, i]`` order (no
        caching, no side effects: safe to call in a worker thread)."""
        if self.geometry is None or self.on_grid(layer):
            return layer.array
        order = 0 if layer.kind == "labels" else 1
        if layer.array.ndim == 4:  # an RGB image: each channel on its own
            return np.stack([np.clip(np.rint(resample_to_grid(
                layer.array[..., c], layer.geometry, self.geometry, self.shape, order)), 0, 255)  # type: ignore[arg-type]
                for c in range(layer.array.shape[3])], axis=-1).astype(np.uint8)
        return resample_to_grid(layer.array, layer.geometry, self.geometry, self.shape, order)  # type: ignore[arg-type]

    def store(self, layer: Layer, array_kji: NDArray) -> None:
        """Keep a result of :meth:`precompute` for ``layer``."""
        self._cache[layer.uid] = array_kji

    def canonical(self, layer: Layer) -> NDArray:
        """The layer on the reference grid as a canonical ``[z, y, x]`` view."""
        arr = self._cache.get(layer.uid)
        if arr is None:
            if not self.on_grid(layer):
                log.info("resampling %s onto the grid of %s", layer.name,
                         self.reference.name if self.reference else "?")
            arr = self.precompute(layer)
            self._cache[layer.uid] = arr
        return self.view.apply(arr)  # type: ignore[union-attr]

    def invalidate(self, layer: Layer) -> None:
        """Forget the resampled copy of ``layer`` (after its data changed) and redraw."""
        self._cache.pop(layer.uid, None)
        self.changed.emit(LayerChanged(layer, "data"))

    def data_changed(self, layer: Layer, box_kji: tuple[slice, slice, slice] | None = None,
                     origin: object | None = None) -> None:
        """``layer``'s array changed in place inside ``box_kji`` (array slices; ``None``:
        anywhere): views showing that part redraw, at once when ``origin`` is ``None`` or
        the view itself (where the user paints), else lazily. A layer shown resampled is
        redone."""
        if layer.space != self.space:
            return
        if layer.uid in self._cache and not self.on_grid(layer):
            self._cache.pop(layer.uid, None)
            box_kji = None
        box = None if box_kji is None or self.view is None else self.box_to_canonical(box_kji)
        self.changed.emit(DataChanged(layer, box, origin))

    def box_to_canonical(self, box_kji: tuple[slice, slice, slice]) -> tuple[tuple[int, int], ...]:
        """Array ``(k, j, i)`` slices on the reference grid -> canonical ``(lo, hi)`` ranges."""
        out = []
        for a in range(3):
            src = self.view.axes[a]  # type: ignore[union-attr]
            n = self.shape[src]  # type: ignore[index]
            lo, hi, _ = box_kji[src].indices(n)
            out.append((n - hi, n - lo) if self.view.flips[a] else (lo, hi))  # type: ignore[union-attr]
        return tuple(out)

    # -- coordinates ------------------------------------------------------------------------
    def plane(self, orientation: str) -> Plane:
        return Plane(orientation, self.shape_c, self.spacing_c)

    def canonical_to_world(self, zyx) -> NDArray[np.float64]:
        """Continuous canonical index(es) ``(..., 3)`` -> LPS mm."""
        ijk = self.view.canonical_to_ijk(zyx, self.shape)  # type: ignore[union-attr]
        return self.geometry.index_to_world(ijk)  # type: ignore[union-attr]

    def world_to_canonical(self, xyz) -> NDArray[np.float64]:
        ijk = self.geometry.world_to_index(xyz)  # type: ignore[union-attr]
        return self.view.ijk_to_canonical(ijk, self.shape)  # type: ignore[union-attr]

    def clamp(self, zyx) -> NDArray[np.float64]:
        return np.clip(np.asarray(zyx, dtype=np.float64), 0, np.array(self.shape_c) - 1)

    def slice_index(self, axis: int) -> int:
        return int(np.clip(np.rint(self.cursor[axis]), 0, self.shape_c[axis] - 1))

    def set_cursor(self, zyx) -> None:
        """Move the cursor to canonical ``(z, y, x)`` (clamped to the grid)."""
        c = self.clamp(zyx)
        if np.array_equal(c, self.cursor):
            return
        self.cursor = c
        self.changed.emit(CursorMoved(tuple(float(x) for x in c)))

    def set_cursor_world(self, xyz) -> None:
        self.set_cursor(self.world_to_canonical(xyz))

    def cursor_world(self) -> NDArray[np.float64]:
        return self.canonical_to_world(self.cursor)

    def step(self, axis: int, n: int) -> None:
        """Move the cursor ``n`` whole slices along canonical ``axis``."""
        c = self.cursor.copy()
        c[axis] = float(np.clip(self.slice_index(axis) + n, 0, self.shape_c[axis] - 1))
        self.set_cursor(c)

    def plane_matrix(self, orientation: str, index: float) -> NDArray[np.float64]:
        """4x4 matrix from display mm ``(X, Y, 0, 1)`` of ``orientation`` on slice ``index``
        to LPS mm (places a slice image in the 3-D view)."""
        pl = self.plane(orientation)
        sx, sy = pl.pixel_spacing
        pts = np.array([pl.to_canonical(0, 0, index), pl.to_canonical(sx, 0, index),
                        pl.to_canonical(0, sy, index)])
        w = self.canonical_to_world(pts)
        ex, ey = (w[1] - w[0]) / sx, (w[2] - w[0]) / sy
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = ex, ey, np.cross(ex, ey), w[0]
        return m

    def values_at(self, zyx, keep: Callable[[Layer], bool] | None = None) -> list[tuple[Layer, float | int | tuple]]:
        """(layer, value) of each visible layer at the nearest voxel of canonical ``zyx``
        (values of the original data; an RGB image gives an ``(r, g, b)`` tuple of ints;
        layers off their grid there are skipped)."""
        world = self.canonical_to_world(zyx)
        out: list[tuple[Layer, float | int]] = []
        for layer in self.members(keep):
            if not layer.visible:
                continue
            g = layer.geometry
            ijk = np.rint(g.world_to_index(world)).astype(int)
            nk, nj, ni = layer.array.shape[:3]
            if nk == 1:
                ijk[2] = 0
            i, j, k = ijk
            if 0 <= i < ni and 0 <= j < nj and 0 <= k < nk:
                v = layer.array[k, j, i]
                if np.ndim(v):  # RGB
                    out.append((layer, tuple(int(x) for x in v)))
                    continue
                out.append((layer, int(v) if layer.kind == "labels" else float(v)))
        return out
