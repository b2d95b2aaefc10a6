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

    ``rgb=True``: a colour image, ``array[k, j, i, c]`` uint8 with ``c`` = R, G, B (a 2-D
    ``(ny, nx, 3)`` array becomes ``(1, ny, nx, 3)``); :attr:`shape` is still the spatial
    ``(nk, nj, ni)`` and ``geometry`` places voxels as for a scalar image (LPS mm). Methods
    that need intensities call :func:`require_grayscale` (luminance or one channel).
    """

    array: NDArray
    geometry: Geometry = field(default_factory=Geometry)
    name: str = "image"
    modality: str = ""
    metadata: dict[str, Any] = field(default_factory=dict)
    rgb: bool = False

    def __post_init__(self) -> None:
        a = np.asarray(self.array)
        if self.rgb:
            if a.ndim == 3 and a.shape[-1] == 3:
                a = a[None]
            if a.ndim != 4 or a.shape[-1] != 3:
                raise InputError(f"colour image {self.name!r} must be (ny, nx, 3) or (nk, ny, nx, 3), "
                                 f"got shape {a.shape}")
            self.array = a
            return
        if a.ndim == 2:
            a = a[None]
        if a.ndim != 3:
            raise InputError(f"image {self.name!r} must be 2-D or 3-D, got shape {a.shape}")
        self.array = a

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.array.shape[:3])  # type: ignore[return-value]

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
        nk, nj, ni = self.shape
        if 0 <= i < ni and 0 <= j < nj and 0 <= k < nk:
            v = self.array[k, j, i]
            return float(luminance(v)) if self.rgb else float(v)
        return None

    def rgb_at_world(self, xyz) -> tuple[int, int, int] | None:
        """Nearest-voxel (R, G, B) at an LPS point (mm) of a colour image; ``None`` outside
        the grid or for a scalar image."""
        if not self.rgb:
            return None
        i, j, k = np.round(self.geometry.world_to_index(xyz)).astype(int)
        nk, nj, ni = self.shape
        if 0 <= i < ni and 0 <= j < nj and 0 <= k < nk:
            r, g, b = (int(x) for x in self.array[k, j, i])
            return (r, g, b)
        return None

    def grayscale(self, channel: str = "luminance") -> Image:
        """A scalar image of this colour image: ``"luminance"`` (ITU-R BT.601:
        0.299 R + 0.587 G + 0.114 B, float32 0..255) or one of ``"r"``, ``"g"``, ``"b"``
        (uint8); same geometry. A scalar image is returned as is."""
        if not self.rgb:
            return self
        ch = channel.lower()
        if ch == "luminance":
            a = luminance(self.array)
        elif ch in CHANNELS:
            a = np.ascontiguousarray(self.array[..., CHANNELS.index(ch)])
        else:
            raise InputError(f"unknown channel {channel!r} for {self.name!r}: choose "
                             "'luminance', 'r', 'g' or 'b'")
        md = dict(self.metadata)
        md["channel"] = ch
        return Image(a, self.geometry, name=f"{self.name} ({ch})", modality=self.modality, metadata=md)


#: the channels of an RGB image, in array order
CHANNELS = ("r", "g", "b")
#: ITU-R BT.601 luma weights of R, G, B
BT601 = (0.299, 0.587, 0.114)


def luminance(rgb: NDArray) -> NDArray[np.float32]:
    """ITU-R BT.601 luminance ``0.299 R + 0.587 G + 0.114 B`` of ``rgb[..., 3]`` (float32)."""
    a = np.asarray(rgb)
    return (a[..., 0] * np.float32(BT601[0]) + a[..., 1] * np.float32(BT601[1])
            + a[..., 2] * np.float32(BT601[2])).astype(np.float32)


def require_grayscale(image: Image, method: str, channel: str | None = None) -> Image:
    """The scalar image ``method`` (e.g. ``"MRI tissue segmentation"``) works on.

    A scalar ``image`` is returned unchanged. A colour image raises :class:`InputError`
    naming the image and the choices unless ``channel`` (``"luminance"``, ``"r"``, ``"g"``,
    ``"b"``) says which grayscale image to use, which is then returned.
    """
    if not image.rgb:
        return image
    if channel is None:
        raise InputError(
            f"{method} needs a grayscale image; {image.name!r} is a colour (RGB) image. "
            "Choose its luminance (channel='luminance') or one colour channel "
            "(channel='r', 'g' or 'b').")
    return image.grayscale(channel)
