"""Contiguous copies of volumes along a strided slice axis, built in a background thread.

A sagittal slice ``vol[:, :, i]`` of a C-order ``(z, y, x)`` volume reads one element per
cache line (a 1 KB stride on a 512-wide int16 volume): extracting it costs more than
composing it. :class:`SliceCache` keeps, per layer, one copy of the volume with the slice
axis outermost in memory, so every slice is one contiguous block; the copy is made
lazily in a worker thread (a blocked transpose, ~0.15 s for 512x512x300 int16) and, until
it is ready, slices come from the volume itself. In-place edits reported with their box
are copied into it (:meth:`edited`); an edit without a box, or a replaced array, drops it.
Only arrays whose slices along the axis are strided, and at most :data:`MAX_BYTES`, are
copied. Qt-free; the worker touches nothing but numpy.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Hashable

import numpy as np
from numpy.typing import NDArray

#: arrays larger than this are not copied (their slices stay strided)
MAX_BYTES = 1 << 30


def is_strided(vol_c: NDArray, axis: int) -> bool:
    """Whether a slice of ``vol_c`` along ``axis`` has no contiguous run of elements."""
    if vol_c.ndim != 3 or vol_c.shape[axis] < 2:
        return False
    strides = [abs(s) for a, s in enumerate(vol_c.strides) if a != axis]
    return min(strides) > vol_c.itemsize


def transposed_copy(vol_c: NDArray, axis: int) -> NDArray:
    """A copy of ``vol_c`` with ``axis`` outermost in memory, as a view indexed like
    ``vol_c`` (``copy[:, :, i]`` for axis 2 is contiguous). Blocked: one 2-D transpose per
    index of the source's outermost remaining axis (numpy's own N-d transpose is ~7x slower)."""
    moved = np.moveaxis(vol_c, axis, 0)  # (n, A, B), indexed like the result
    out = np.empty(moved.shape, dtype=moved.dtype)
    if abs(moved.strides[1]) >= abs(moved.strides[2]):
        for j in range(moved.shape[1]):
            out[:, j, :] = moved[:, j, :]
    else:
        for j in range(moved.shape[2]):
            out[:, :, j] = moved[:, :, j]
    return np.moveaxis(out, 0, axis)


def _key(a: NDArray) -> tuple:
    return (a.__array_interface__["data"][0], a.shape, a.strides, a.dtype.str)


@dataclass
class _Entry:
    source: NDArray  # the canonical view the copy is of (kept alive: its address stays unique)
    key: tuple
    copy: NDArray | None = None
    thread: threading.Thread | None = None
    result: list = field(default_factory=list)
    pending: list = field(default_factory=list)  # canonical boxes edited while building


class SliceCache:
    """Per-layer contiguous copies along ``axis`` (see the module docstring)."""

    def __init__(self, axis: int, max_bytes: int = MAX_BYTES, background: bool = True) -> None:
        self.axis = int(axis)
        self.max_bytes = int(max_bytes)
        self.background = background
        self._entries: dict[Hashable, _Entry] = {}

    def source(self, uid: Hashable, vol_c: NDArray) -> NDArray:
        """What to slice for layer ``uid`` whose canonical volume is ``vol_c``: the copy when
        ready, else ``vol_c`` itself (starting the copy when worth it)."""
        e = self._entries.get(uid)
        if e is not None and e.key != _key(vol_c):
            self._entries.pop(uid, None)
            e = None
        if e is None:
            if not is_strided(vol_c, self.axis) or vol_c.nbytes > self.max_bytes:
                return vol_c
            e = self._entries[uid] = _Entry(vol_c, _key(vol_c))
            self._start(e)
        if e.copy is None and e.thread is not None and not e.thread.is_alive():
            self._finish(e)
        return vol_c if e.copy is None else e.copy

    def _start(self, e: _Entry) -> None:
        def work(src=e.source, axis=self.axis, out=e.result) -> None:
            out.append(transposed_copy(src, axis))

        if self.background:
            e.thread = threading.Thread(target=work, name="intus-slice-cache", daemon=True)
            e.thread.start()
        else:
            work()
            self._finish(e)

    def _finish(self, e: _Entry) -> None:
        e.thread = None
        if not e.result:
            return
        copy = e.result.pop()
        for box in e.pending:  # edits made while the copy was being made
            sl = tuple(slice(lo, hi) for lo, hi in box)
            copy[sl] = e.source[sl]
        e.pending.clear()
        e.copy = copy

    def edited(self, uid: Hashable, box) -> None:
        """Layer ``uid`` changed in place inside canonical ``box`` (``((z0, z1), (y0, y1),
        (x0, x1))``; ``None``: anywhere)."""
        e = self._entries.get(uid)
        if e is None:
            return
        if box is None:
            self._entries.pop(uid, None)
            return
        if e.copy is None:
            e.pending.append(tuple((int(lo), int(hi)) for lo, hi in box))
            return
        sl = tuple(slice(int(lo), int(hi)) for lo, hi in box)
        e.copy[sl] = e.source[sl]

    def drop(self, uid: Hashable | None = None) -> None:
        """Forget the copy of ``uid`` (all of them when ``None``)."""
        if uid is None:
            self._entries.clear()
        else:
            self._entries.pop(uid, None)

    def keep(self, uids) -> None:
        """Forget the copies of layers not in ``uids``."""
        live = set(uids)
        for uid in [u for u in self._entries if u not in live]:
            del self._entries[uid]

    def ready(self, uid: Hashable) -> bool:
        e = self._entries.get(uid)
        if e is not None and e.copy is None and e.thread is not None and not e.thread.is_alive():
            self._finish(e)
        return e is not None and e.copy is not None

    def wait(self, timeout: float | None = None) -> None:
        """Block until the copies being made are done (tests, benchmarks)."""
        for e in list(self._entries.values()):
            if e.thread is not None:
                e.thread.join(timeout)
                if not e.thread.is_alive():
                    self._finish(e)
