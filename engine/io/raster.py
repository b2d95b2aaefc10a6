"""PNG and TIFF images (2-D projections such as DXA exports) with a user-given pixel spacing.

A raster file carries no patient geometry, so every image read here is placed as a coronal
projection (:func:`engine.dxa.coronal_geometry`): columns towards the patient's Left,
rows Inferior, origin at (0, 0, 0). Gray 8- and 16-bit data keep their dtype (uint8 /
uint16; 32-bit integer and float TIFFs are kept too); RGB(A) and palette images become
float32 luminance (ITU-R BT.601 weights, alpha dropped) with a note in
``metadata["warnings"]``, unless their three channels are equal (then one channel is
kept as it is). Multi-page TIFFs are read from their first page, with a warning.

:func:`write_png` writes 16-bit gray PNGs; values that are not integers in 0..65535 are
mapped linearly onto 0..65535 and the mapping is stored in ``tEXt`` chunks
(``intus:slope``, ``intus:intercept``) that :func:`read_raster` applies when it finds them.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from ..atomic import atomic_path
from ..dxa import DxaScan, coronal_geometry
from ..errors import InputError, UnsupportedFormatError
from ..image import Image
from .limits import check_image_bytes, require_regular_file, typed_read_errors

PNG_SUFFIXES = (".png",)
TIFF_SUFFIXES = (".tif", ".tiff")
#: ITU-R BT.601 luma weights (the ones Pillow's ``convert("L")`` uses)
LUMA_WEIGHTS = (0.299, 0.587, 0.114)
_SLOPE_KEY, _INTERCEPT_KEY = "intus:slope", "intus:intercept"


def _check_spacing(spacing: Sequence[float], path: Path) -> tuple[float, float]:
    try:
        row, col = (float(v) for v in spacing)
    except (TypeError, ValueError):
        raise InputError(f"pixel spacing must be two numbers (row, column in mm), got {spacing!r}",
                         path) from None
    if not (math.isfinite(row) and math.isfinite(col) and row > 0 and col > 0):
        raise InputError(f"pixel spacing must be positive (row, column in mm), got {spacing!r}", path)
    return row, col


def _to_gray(a: NDArray, path: Path, warnings: list[str], what: str) -> NDArray:
    """(rows, cols) gray from (rows, cols) or (rows, cols, channels)."""
    if a.ndim == 2:
        return a
    if a.ndim != 3 or a.shape[2] not in (1, 2, 3, 4):
        raise UnsupportedFormatError(f"{what} has shape {a.shape}; expected a gray or RGB image", path)
    if a.shape[2] <= 2:  # gray (+ alpha)
        if a.shape[2] == 2:
            warnings.append("alpha channel dropped")
        return a[..., 0]
    rgb = a[..., :3]
    if a.shape[2] == 4:
        warnings.append("alpha channel dropped")
    if np.array_equal(rgb[..., 0], rgb[..., 1]) and np.array_equal(rgb[..., 0], rgb[..., 2]):
        warnings.append("RGB image with equal channels read as gray")
        return np.ascontiguousarray(rgb[..., 0])
    w = np.asarray(LUMA_WEIGHTS, dtype=np.float32)
    warnings.append("RGB image converted to luminance (ITU-R BT.601 weights 0.299, 0.587, 0.114)")
    return (rgb.astype(np.float32) @ w).astype(np.float32)


def _read_png(path: Path, warnings: list[str]) -> tuple[NDArray, dict[str, str]]:
    from PIL import Image as PILImage, UnidentifiedImageError

    try:
        with PILImage.open(path) as im:
            w, h = im.size
            check_image_bytes(int(w) * int(h) * max(len(im.getbands()), 1) * 4,
                              f"a {w}x{h} image", path)
            im.load()
            mode = im.mode
            text = {str(k): str(v) for k, v in getattr(im, "text", {}).items()}
            if mode == "P" or mode == "PA":
                warnings.append("palette image expanded to RGB")
                im = im.convert("RGBA" if "transparency" in im.info or mode == "PA" else "RGB")
                mode = im.mode
            elif mode == "1":
                im = im.convert("L")
                mode = "L"
            elif mode in ("CMYK", "YCbCr", "LAB", "HSV"):
                im = im.convert("RGB")
                mode = "RGB"
            a = np.array(im)
    except UnidentifiedImageError as e:
        raise InputError("not a PNG/TIFF image Pillow can read", path) from e
    except (OSError, ValueError, SyntaxError) as e:
        raise InputError(f"image file is damaged or truncated: {e}", path) from e
    if mode.startswith("I") and a.dtype != np.uint16:
        # 16-bit PNGs may come back as 32-bit integers; keep 16 bits when the values fit
        if a.size and a.min() >= 0 and a.max() <= 65535:
            a = a.astype(np.uint16)
    a = _to_gray(a, path, warnings, "PNG image")
    return a, text


def _read_tiff(path: Path, warnings: list[str]) -> NDArray:
    import tifffile

    try:
        with tifffile.TiffFile(path) as tf:
            if not tf.pages:
                raise InputError("TIFF file has no image", path)
            if len(tf.pages) > 1:
                warnings.append(f"TIFF file holds {len(tf.pages)} pages; only the first was read")
            page = tf.pages[0]
            check_image_bytes(int(np.prod(page.shape, dtype=object)) * int(page.dtype.itemsize)
                              if page.dtype is not None else 0,
                              f"a {'x'.join(map(str, page.shape))} TIFF page", path)
            a = page.asarray()
            photometric = getattr(page, "photometric", None)
            samples = int(getattr(page, "samplesperpixel", 1))
    except tifffile.TiffFileError as e:
        raise InputError(f"not a readable TIFF file: {e}", path) from e
    except (OSError, ValueError, EOFError, IndexError, KeyError, RuntimeError) as e:
        raise InputError(f"TIFF file is damaged or truncated: {e}", path) from e
    if a.ndim == 3 and samples == 1 and a.shape[0] > 1:
        warnings.append(f"TIFF page holds {a.shape[0]} planes; only the first was read")
        a = a[0]
    if photometric is not None and int(photometric) == 0:  # MINISWHITE: invert to dark = 0
        if np.issubdtype(a.dtype, np.integer):
            a = np.iinfo(a.dtype).max - a
            warnings.append("white-is-zero TIFF inverted")
    if a.dtype.kind not in "uif" and a.dtype != bool:
        raise UnsupportedFormatError(f"TIFF sample type {a.dtype} is not supported", path)
    if a.dtype == bool:
        a = a.astype(np.uint8)
    if a.dtype.byteorder not in ("=", "|"):
        a = a.astype(a.dtype.newbyteorder("="))
    return _to_gray(a, path, warnings, "TIFF image")


def read_raster(path: str | Path, spacing: Sequence[float]) -> Image:
    """Read a PNG or TIFF as a 2-D :class:`Image` ``(1, rows, cols)`` on a coronal grid.

    ``spacing`` is ``(row_mm, col_mm)``. See the module doc for dtypes and conversions.
    """
    p = Path(path)
    row, col = _check_spacing(spacing, p)
    require_regular_file(p, "image file")
    with typed_read_errors(p, "image file"):
        return _read_raster(p, row, col)


def _read_raster(p: Path, row: float, col: float) -> Image:
    warnings: list[str] = []
    text: dict[str, str] = {}
    name = p.name.lower()
    if name.endswith(TIFF_SUFFIXES):
        a = _read_tiff(p, warnings)
    elif name.endswith(PNG_SUFFIXES):
        a, text = _read_png(p, warnings)
    else:
        with open(p, "rb") as fh:  # pick by content when the name does not say
            magic = fh.read(4)
        if magic in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
            a = _read_tiff(p, warnings)
        else:
            a, text = _read_png(p, warnings)
    if a.ndim != 2 or a.size == 0:
        raise InputError(f"image has unusable shape {a.shape}", p)
    meta: dict[str, Any] = {"source": str(p), "format": "TIFF" if name.endswith(TIFF_SUFFIXES) else "PNG",
                            "pixel_spacing_mm": [row, col]}
    if _SLOPE_KEY in text:
        try:
            slope, intercept = float(text[_SLOPE_KEY]), float(text.get(_INTERCEPT_KEY, 0.0))
        except ValueError:
            warnings.append("ignored an unreadable intensity scaling in the PNG text")
        else:
            a = (a.astype(np.float64) * slope + intercept).astype(np.float32)
            meta["rescale"] = {"slope": slope, "intercept": intercept}
    if warnings:
        meta["warnings"] = warnings
    return Image(np.ascontiguousarray(a)[None], coronal_geometry((row, col)), name=p.stem,
                 modality="", metadata=meta)


_SEX = {"f": "F", "female": "F", "w": "F", "woman": "F", "m": "M", "male": "M", "man": "M"}


def read_dxa_images(soft_path: str | Path, bone_path: str | Path, spacing: Sequence[float],
                    sex: str | None = None, height_m: float | None = None,
                    weight_kg: float | None = None) -> DxaScan:
    """A :class:`DxaScan` from a soft-tissue and a bone image file (PNG/TIFF) of one scan.

    ``spacing`` is ``(row_mm, col_mm)``; ``sex`` ``"F"``/``"M"`` (or female/male), height in
    metres, weight in kg. Both images must have the same size.
    """
    soft = read_raster(soft_path, spacing)
    bone = read_raster(bone_path, spacing)
    if soft.shape != bone.shape:
        raise InputError(f"the soft-tissue image {soft_path} is {soft.shape[2]}x{soft.shape[1]} "
                         f"pixels but the bone image {bone_path} is {bone.shape[2]}x{bone.shape[1]}",
                         soft_path)
    if sex is not None and str(sex).strip():
        s = _SEX.get(str(sex).strip().lower())
        if s is None:
            raise InputError(f"sex must be F or M, got {sex!r}")
        sex = s
    else:
        sex = None
    if height_m is not None:
        h = float(height_m)
        if not (math.isfinite(h) and 0.3 <= h <= 2.8):
            raise InputError(f"height must be in metres (0.3 to 2.8), got {height_m!r}")
        height_m = h
    if weight_kg is not None:
        w = float(weight_kg)
        if not (math.isfinite(w) and 0.5 <= w <= 500):
            raise InputError(f"weight must be in kg (0.5 to 500), got {weight_kg!r}")
        weight_kg = w
    soft.name, bone.name = "DXA soft tissue", "DXA bone"
    soft.modality = bone.modality = "DXA"
    meta = {"source": [str(soft_path), str(bone_path)], "format": "raster pair"}
    return DxaScan(soft, bone, sex=sex, height_m=height_m, weight_kg=weight_kg, metadata=meta)


def write_png(image: Image, path: str | Path) -> None:
    """Write a 2-D ``image`` as a 16-bit gray PNG, atomically (see module doc for scaling)."""
    from PIL import Image as PILImage
    from PIL.PngImagePlugin import PngInfo

    p = Path(path)
    if not image.is_2d:
        raise InputError(f"a PNG holds one 2-D image; {image.name!r} has shape {image.shape}", p)
    a = np.asarray(image.array[0])
    if a.dtype == bool:
        a = a.astype(np.uint8)
    if a.dtype.kind not in "uif":
        raise InputError(f"cannot write data of type {a.dtype} to PNG", p)
    info = PngInfo()
    finite = np.isfinite(a) if a.dtype.kind == "f" else np.ones(a.shape, bool)
    if not finite.any():
        raise InputError(f"image {image.name!r} has no finite values to write", p)
    lo, hi = float(a[finite].min()), float(a[finite].max())
    exact = finite.all() and lo >= 0 and hi <= 65535 and (
        a.dtype.kind in "ui" or bool(np.all(a == np.round(a))))
    if exact:
        stored = a.astype(np.uint16)
    else:
        slope = (hi - lo) / 65535.0 if hi > lo else 1.0
        stored = np.clip(np.round((np.where(finite, a, lo).astype(np.float64) - lo) / slope), 0, 65535)
        stored = stored.astype(np.uint16)
        info.add_text(_SLOPE_KEY, repr(slope))
        info.add_text(_INTERCEPT_KEY, repr(lo))
    sp = image.geometry.spacing
    info.add_text("intus:pixel_spacing_mm", f"{sp[1]!r} {sp[0]!r}")
    im = PILImage.fromarray(np.ascontiguousarray(stored))
    try:
        with atomic_path(p) as tmp:
            im.save(tmp, format="PNG", pnginfo=info)
    except OSError as e:
        raise InputError(f"cannot write PNG file: {e}", p) from e
