"""Images and volumes: a numpy array on a :class:`~engine.geometry.Geometry`.

A 2-D image (a DXA view, a PNG) is a volume with one slice: shape ``(1, ny, nx)``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .errors import InputError
from .geometry import Geometry

#: ``metadata`` key set to ``True`` when the file stated no in-plane pixel spacing (DICOM
#: without PixelSpacing / ImagerPixelSpacing) and 1 mm pixels were assumed: every size in mm
#: measured on the image is then off by an unknown scale (see :mod:`engine.io.spacing`)
SPACING_ASSUMED = "spacing_assumed"


@dataclass
class Image:
    """Scalar image ``array[k, j, i]`` (intensities after rescale) placed by ``geometry``.

    ``modality`` is a DICOM modality code where known (``"MR"``, ``"CT"``, ``"DXA"``...);
    ``metadata`` holds small JSON-able facts from the file (series description, units...).
    """

    array: NDArray
    geometry: Geometry = field(default_factory=Geometry)
    name: str = "image"
    modality: str = ""
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        a = np.asarray(self.array)
        if a.ndim == 2:
            a = a[None]
        if a.ndim != 3:
            raise InputError(f"image {self.name!r} must be 2-D or 3-D, got shape {a.shape}")
        self.array = a

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.array.shape)  # type: ignore[return-value]

    @property
    def is_2d(self) -> bool:
        return self.array.shape[0] == 1

    @property
    def spacing_assumed(self) -> bool:
        """Whether the in-plane pixel spacing is a 1 mm guess (:data:`SPACING_ASSUMED`)."""
        return bool(self.metadata.get(SPACING_ASSUMED))

    def value_range(self) -> tuple[float, float]:
        """(min, max) of the finite values."""
        a = self.array
        if a.size == 0:
            return (0.0, 0.0)
        return (float(np.nanmin(a)), float(np.nanmax(a)))

    def value_at_world(self, xyz) -> float | None:
        """Nearest-voxel value at an LPS point (mm); ``None`` outside the grid."""
        i, j, k = np.round(self.geometry.world_to_index(xyz)).astype(int)
        nk, nj, ni = self.array.shape
        if 0 <= i < ni and 0 <= j < nj and 0 <= k < nk:
            return float(self.array[k, j, i])
        return None
