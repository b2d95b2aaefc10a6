"""Slice compositing in numpy: window/level, colour maps, label overlays -> RGBA.

Everything works on 2-D arrays of one slice; the output is an ``(h, w, 4)`` uint8 RGBA
buffer (alpha always 255) that the views hand to VTK without copying.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

_CONTROL_POINTS: dict[str, list[tuple[float, tuple[float, float, float]]]] = {
    "gray": [(0.0, (0, 0, 0)), (1.0, (1, 1, 1))],
    "inverted": [(0.0, (1, 1, 1)), (1.0, (0, 0, 0))],
    "hot": [(0.0, (0, 0, 0)), (0.375, (1, 0, 0)), (0.75, (1, 1, 0)), (1.0, (1, 1, 1))],
    "bone": [(0.0, (0, 0, 0)), (0.375, (0.32, 0.32, 0.45)), (0.75, (0.65, 0.78, 0.78)), (1.0, (1, 1, 1))],
    "jet": [(0.0, (0, 0, 0.5)), (0.11, (0, 0, 1)), (0.36, (0, 1, 1)), (0.61, (1, 1, 0)),
            (0.86, (1, 0, 0)), (1.0, (0.5, 0, 0))],
    "viridis": [(0.0, (0.267, 0.005, 0.329)), (0.25, (0.229, 0.322, 0.546)), (0.5, (0.128, 0.567, 0.551)),
                (0.75, (0.369, 0.789, 0.383)), (1.0, (0.993, 0.906, 0.144))],
}


@lru_cache(maxsize=None)
def colormap_lut(name: str) -> NDArray[np.uint8]:
    """(256, 4) RGBA lookup table of colour map ``name`` (alpha 255); read-only."""
    pts = _CONTROL_POINTS.get(name, _CONTROL_POINTS["gray"])
    x = np.array([p[0] for p in pts])
    rgb = np.array([p[1] for p in pts], dtype=np.float64)
    t = np.linspace(0.0, 1.0, 256)
    lut = np.empty((256, 4), dtype=np.uint8)
    for c in range(3):
        lut[:, c] = np.round(np.interp(t, x, rgb[:, c]) * 255.0)
    lut[:, 3] = 255
    lut.setflags(write=False)
    return lut


def window_to_index(data: NDArray, low: float, high: float,
                    out: NDArray[np.uint8] | None = None) -> NDArray[np.uint8]:
    """Map intensities linearly so ``low`` -> 0 and ``high`` -> 255 (clipped), as uint8."""
    scale = 255.0 / max(float(high) - float(low), 1e-12)
    f = np.subtract(data, low, dtype=np.float32)
    np.multiply(f, scale, out=f)
    np.clip(f, 0.0, 255.0, out=f)
    if out is None:
        return f.astype(np.uint8)
    np.copyto(out, f, casting="unsafe")
    return out


@dataclass
class ImagePlane:
    """One image layer's slice: ``data`` (h, w), intensities ``low``..``high`` over ``lut``;
    or an RGB slice ``data`` (h, w, 3) uint8, ``low``..``high`` stretched to 0..255 on
    every channel alike (napari's contrast limits on RGB; ``lut`` unused)."""

    data: NDArray
    low: float
    high: float
    lut: NDArray[np.uint8]
    opacity: float = 1.0


@dataclass
class LabelPlane:
    """One label layer's slice: ``data`` (h, w) uint8 values, RGB ``colors`` (256, 3) and
    ``alphas`` (256,) 0..255 (0 = transparent)."""

    data: NDArray[np.uint8]
    colors: NDArray[np.uint8]
    alphas: NDArray[np.uint8]


def label_edges(data: NDArray) -> NDArray[np.uint8]:
    """The outline of every label of a 2-D slice ``data`` (h, w): a pixel keeps its value
    where one of its 4 neighbours holds another value (background included), else 0 -- one
    pixel wide, inside each label. The slice's own border is not an edge."""
    lab = np.asarray(data)
    edge = np.zeros(lab.shape, dtype=bool)
    dv = lab[1:] != lab[:-1]
    edge[1:] |= dv
    edge[:-1] |= dv
    dh = lab[:, 1:] != lab[:, :-1]
    edge[:, 1:] |= dh
    edge[:, :-1] |= dh
    return np.where(edge, lab, 0).astype(np.uint8, copy=False)


def compose(planes: list[ImagePlane | LabelPlane], out: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Alpha-composite ``planes`` (bottom first) over black into ``out`` (h, w, 4) uint8."""
    if out.ndim != 3 or out.shape[2] != 4 or out.dtype != np.uint8 or not out.flags.c_contiguous:
        raise ValueError(f"out must be a contiguous (h, w, 4) uint8 array, got {out.shape} {out.dtype}")
    out32 = out.view(np.uint32).reshape(out.shape[:2])
    out32[...] = _OPAQUE_BLACK
    for p in planes:
        if isinstance(p, ImagePlane):
            if p.opacity <= 0.0:
                continue
            if p.opacity >= 0.999:
                _image_rgba32(p, out32)
            else:
                rgba = np.empty_like(out32)
                _image_rgba32(p, rgba)
                _blend32(out32, rgba, np.uint32(round(256 * p.opacity)))
        else:
            _blend_labels(out32, p)
    return out


_OPAQUE_BLACK = np.array([0, 0, 0, 255], dtype=np.uint8).view(np.uint32)[0]
_TABLE_CACHE: dict[tuple, NDArray[np.uint32]] = {}
_LABEL_CACHE: dict[bytes, tuple[NDArray[np.uint32], NDArray[np.uint32], NDArray[np.uint8]]] = {}
#: below this fraction of labelled pixels a label plane is blended pixel by pixel (gathered)
SPARSE_LABELS = 0.35


def _lut32(lut: NDArray[np.uint8]) -> NDArray[np.uint32]:
    return np.ascontiguousarray(lut, dtype=np.uint8).view(np.uint32).reshape(256)


def _contiguous(a: NDArray) -> NDArray:
    """``a`` itself when C-contiguous, else one copy (a strided slice is read once, not in
    every pass that follows)."""
    return a if a.flags.c_contiguous else np.ascontiguousarray(a)


def _image_rgba32(p: ImagePlane, out32: NDArray[np.uint32]) -> None:
    """Window/level + colour map of ``p`` as packed RGBA into ``out32``. 8- and 16-bit
    integer images go through one 256/65536-entry table indexed by the raw bit pattern
    (cached per window/level), so a slice is one table lookup and nothing else."""
    data = p.data
    if data.ndim == 3:
        _rgb_rgba32(p, out32)
        return
    kind, size = data.dtype.kind, data.dtype.itemsize
    if kind in "iu" and size <= 2:
        key = (data.dtype.str, float(p.low), float(p.high), p.lut.tobytes())
        table = _TABLE_CACHE.get(key)
        if table is None:
            n = 1 << (8 * size)
            bits = np.arange(n, dtype=np.int64)  # the unsigned bit pattern of each value
            values = bits - n * (bits >= n // 2) if kind == "i" else bits
            table = np.ascontiguousarray(np.take(_lut32(p.lut), window_to_index(values, p.low, p.high)))
            if len(_TABLE_CACHE) > 16:
                _TABLE_CACHE.clear()
            _TABLE_CACHE[key] = table
        u = data.view(np.uint8 if size == 1 else np.uint16)
        np.take(table, u, out=out32)
        return
    np.take(_lut32(p.lut), window_to_index(data, p.low, p.high), out=out32)


def _rgb_rgba32(p: ImagePlane, out32: NDArray[np.uint32]) -> None:
    """An RGB slice ``(h, w, 3)`` as packed RGBA: the same window on each channel (one
    256-entry table for uint8 data; the identity table for the full 0..255 window)."""
    out8 = out32.view(np.uint8).reshape(*out32.shape, 4)
    data = p.data
    if data.dtype == np.uint8:
        if float(p.low) == 0.0 and float(p.high) == 255.0:
            out8[..., :3] = data
        else:
            table = window_to_index(np.arange(256, dtype=np.float32), p.low, p.high)
            np.take(table, data, out=out8[..., :3])
    else:
        window_to_index(data, p.low, p.high, out=out8[..., :3])
    out8[..., 3] = 255


def _blend32(dst: NDArray[np.uint32], src: NDArray[np.uint32], a) -> None:
    """dst = dst * (1 - a/256) + src * a/256 on packed RGBA, ``a`` in 0..256 (scalar or
    per pixel), two 8-bit channels per 16-bit lane (no overflow: 255 * 256 < 2**16)."""
    a = np.asarray(a, dtype=np.uint32)
    na = np.uint32(256) - a
    m = np.uint32(0x00FF00FF)
    half = np.uint32(0x00800080)  # rounding: + 128 in each lane
    rb = (dst & m) * na
    rb += (src & m) * a
    rb += half
    rb >>= np.uint32(8)
    rb &= m
    ga = ((dst >> np.uint32(8)) & m) * na
    ga += ((src >> np.uint32(8)) & m) * a
    ga += half
    ga &= np.uint32(0xFF00FF00)
    np.bitwise_or(rb, ga, out=dst)


def _label_tables(p: LabelPlane) -> tuple[NDArray[np.uint32], NDArray[np.uint32], NDArray[np.uint8]]:
    """(packed RGBA colours, alpha 0..256 as uint32, alpha 0..255 as uint8) per label value,
    cached by the tables' contents."""
    key = p.colors.tobytes() + p.alphas.tobytes()
    hit = _LABEL_CACHE.get(key)
    if hit is None:
        colors = np.empty((256, 4), dtype=np.uint8)
        colors[:, :3], colors[:, 3] = p.colors, 255
        a256 = np.round(p.alphas.astype(np.float64) * 256.0 / 255.0).astype(np.uint32)  # 255 -> 256
        hit = (colors.view(np.uint32).reshape(256).copy(), a256, np.ascontiguousarray(p.alphas, dtype=np.uint8))
        if len(_LABEL_CACHE) > 32:
            _LABEL_CACHE.clear()
        _LABEL_CACHE[key] = hit
    return hit


def _blend_labels(out32: NDArray[np.uint32], p: LabelPlane) -> None:
    if not p.alphas.any():
        return
    colors32, a_lut, a8_lut = _label_tables(p)
    lab = _contiguous(p.data)
    a8 = np.take(a8_lut, lab)
    count = int(np.count_nonzero(a8))
    if count == 0:
        return
    if count <= SPARSE_LABELS * a8.size:  # few labelled pixels: blend just those
        idx = np.flatnonzero(a8)
        flat_out = out32.reshape(-1)
        vals = lab.reshape(-1)[idx]
        dst = flat_out[idx]
        _blend32(dst, np.take(colors32, vals), np.take(a_lut, vals))
        flat_out[idx] = dst
        return
    rows = np.flatnonzero(a8.any(axis=1))
    r0, r1 = int(rows[0]), int(rows[-1]) + 1  # blend only the band of rows that has labels
    band = lab[r0:r1]
    sub = out32[r0:r1]  # rows of a C-contiguous buffer: contiguous, blended in place
    _blend32(sub, np.take(colors32, band), np.take(a_lut, band))
