"""The three slice orientations on a canonical ``[z=S, y=P, x=L]`` volume, in radiological
convention, and the mapping between display (mm in the view plane) and canonical indices.

A plane's 2-D image has VTK row order (row 0 at the bottom of the screen):

* axial (slice along z): columns -> +L (screen right = patient left), rows -> -P
  (anterior up);
* coronal (slice along y): columns -> +L, rows -> +S (superior up);
* sagittal (slice along x): columns -> +P (anterior on screen left), rows -> +S.

Display coordinates ``(X, Y)`` are millimetres in the plane: pixel ``(col, row)`` has its
centre at ``(col * sx, row * sy)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

ORIENTATIONS = ("axial", "coronal", "sagittal")
SLICE_AXIS = {"axial": 0, "coronal": 1, "sagittal": 2}
#: (column axis, row axis, rows flipped) in canonical axes 0=z, 1=y, 2=x
_LAYOUT = {"axial": (2, 1, True), "coronal": (2, 0, False), "sagittal": (1, 0, False)}
#: letters at the (left, right, bottom, top) edges of each view
EDGE_LETTERS = {"axial": ("R", "L", "P", "A"), "coronal": ("R", "L", "I", "S"),
                "sagittal": ("A", "P", "I", "S")}


@dataclass(frozen=True)
class Plane:
    """One orientation on a canonical grid of shape ``shape_c`` and spacing ``spacing_c``
    (mm, canonical ``(z, y, x)`` order)."""

    orientation: str
    shape_c: tuple[int, int, int]
    spacing_c: tuple[float, float, float]

    @property
    def axis(self) -> int:
        return SLICE_AXIS[self.orientation]

    @property
    def n_slices(self) -> int:
        return int(self.shape_c[self.axis])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        c, r, _ = _LAYOUT[self.orientation]
        return int(self.shape_c[c]), int(self.shape_c[r])

    @property
    def pixel_spacing(self) -> tuple[float, float]:
        """(sx, sy) mm of one pixel along the screen's x and y."""
        c, r, _ = _LAYOUT[self.orientation]
        return float(self.spacing_c[c]), float(self.spacing_c[r])

    @property
    def extent_mm(self) -> tuple[float, float]:
        """(width, height) of the plane in mm, pixel edges included."""
        (w, h), (sx, sy) = self.size, self.pixel_spacing
        return w * sx, h * sy

    def extract(self, vol_c: NDArray, index: int) -> NDArray:
        """The (height, width) slice ``index`` of a canonical volume, rows bottom-up (a view)."""
        o = self.orientation
        if o == "axial":
            return vol_c[index, ::-1, :]
        if o == "coronal":
            return vol_c[:, index, :]
        return vol_c[:, :, index]

    def rect(self, box_c) -> tuple[slice, slice]:
        """(rows, columns) of this plane's 2-D image (as :meth:`extract` gives it) that a
        canonical box ``((z0, z1), (y0, y1), (x0, x1))`` covers (half-open, clipped)."""
        c, r, flip = _LAYOUT[self.orientation]
        (r0, r1), (c0, c1) = box_c[r], box_c[c]
        if flip:
            n = self.shape_c[r]
            r0, r1 = n - r1, n - r0
        w, h = self.size
        return slice(max(int(r0), 0), min(int(r1), h)), slice(max(int(c0), 0), min(int(c1), w))

    def to_canonical(self, X: float, Y: float, index: float) -> NDArray[np.float64]:
        """Display mm ``(X, Y)`` on slice ``index`` -> continuous canonical ``(z, y, x)``."""
        c, r, flip = _LAYOUT[self.orientation]
        sx, sy = self.pixel_spacing
        col, row = X / sx, Y / sy
        if flip:
            row = self.shape_c[r] - 1 - row
        zyx = np.zeros(3)
        zyx[c], zyx[r], zyx[self.axis] = col, row, index
        return zyx

    def from_canonical(self, zyx) -> tuple[float, float]:
        """Continuous canonical ``(z, y, x)`` -> display mm ``(X, Y)``."""
        c, r, flip = _LAYOUT[self.orientation]
        sx, sy = self.pixel_spacing
        col, row = float(zyx[c]), float(zyx[r])
        if flip:
            row = self.shape_c[r] - 1 - row
        return col * sx, row * sy
