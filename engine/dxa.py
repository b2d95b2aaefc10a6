"""Whole-body DXA scans: a soft-tissue image and a bone image of one projection.

Both images are :class:`~engine.image.Image` with one slice on the same grid: an
orthographic projection along the anterior-posterior axis, so the image column axis
points to the patient's Left (+x), the row axis Inferior (-z) and the normal Posterior
(+y) for a standard coronal scan.

Depth convention: the projection has no depth, so the geometry's origin fixes only where the
image plane lies along A-P. Intus takes that plane as the supine body's mid-depth (the
plane halfway between its most anterior and most posterior skin): the phantom renderer
(:func:`engine.phantom.generate.render_dxa`) puts it there and the DXA body fit
(:func:`engine.fitting.dxa.fit_dxa`) centres the fitted skin's A-P extent on it. Scanner
files record no table height; for them the A-P position of everything placed from a DXA
is relative to this plane.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import InputError
from .geometry import Geometry
from .image import SPACING_ASSUMED, Image

#: direction of a coronal DXA image: columns -> +L, rows -> -S (inferior), normal -> +P
CORONAL_DIRECTION = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def coronal_geometry(pixel_spacing_mm: tuple[float, float], origin=(0.0, 0.0, 0.0)) -> Geometry:
    """Geometry of a coronal projection image; ``pixel_spacing_mm`` is (row, column) spacing."""
    row, col = pixel_spacing_mm
    return Geometry(origin=origin, spacing=(col, row, 1.0), direction=CORONAL_DIRECTION)


@dataclass
class DxaScan:
    """``soft`` and ``bone`` images on one grid, plus subject facts when the file had them.

    ``sex`` is ``"F"``, ``"M"`` or ``None``; ``height_m`` in metres; ``weight_kg`` in kg.
    """

    soft: Image
    bone: Image
    sex: str | None = None
    height_m: float | None = None
    weight_kg: float | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.soft.shape != self.bone.shape:
            raise InputError(
                f"DXA soft-tissue image {self.soft.shape[1:]} and bone image "
                f"{self.bone.shape[1:]} differ in size"
            )
        if not self.soft.is_2d:
            raise InputError(f"DXA images must be 2-D, got shape {self.soft.shape}")
        if self.sex is not None and self.sex not in ("F", "M"):
            self.sex = None
        if self.metadata.get(SPACING_ASSUMED):  # e.g. a study reloaded: both images say so too
            for im in (self.soft, self.bone):
                im.metadata[SPACING_ASSUMED] = True

    @property
    def spacing_assumed(self) -> bool:
        """Whether the pixel spacing is a 1 mm guess (the file had no PixelSpacing)."""
        return bool(self.metadata.get(SPACING_ASSUMED)) or self.soft.spacing_assumed or self.bone.spacing_assumed

    @property
    def geometry(self) -> Geometry:
        return self.soft.geometry

    @property
    def pixel_spacing_mm(self) -> tuple[float, float]:
        """(row, column) pixel spacing in mm."""
        sp = self.soft.geometry.spacing
        return (float(sp[1]), float(sp[0]))
