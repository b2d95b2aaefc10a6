"""Crash recovery for label edits: a recovery file rewritten every few seconds while dirty.

The app calls :meth:`Autosaver.save_if_dirty` on a timer; after a crash the next start
lists :func:`find_recovery` and offers :func:`restore`; a normal save calls
:meth:`Autosaver.mark_saved` (or :meth:`discard`), which removes the file.

Recovery file (``NAME-<pid>-<token>.intus-recovery``, written atomically): a zip archive
holding ``meta.json`` (format, time, source path, name, shape, geometry, label table,
provenance, writer pid / host) and ``slabs/NNNNN.zlib``, the label array cut into slabs of
whole slices along axis 0, each zlib-compressed. Only the slabs an edit touched are
recompressed on the next save, so saving after a brush stroke on a 512x512x300 map costs
a few milliseconds plus writing the (small) file.
"""
from __future__ import annotations

import json
import os
import secrets
import socket
import zipfile
import zlib
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic import write_with
from ..errors import InputError
from ..geometry import Geometry
from ..labels import LabelMap, LabelTable
from ..manifest import json_default, slug
from .undo import Box

SUFFIX = ".intus-recovery"
FORMAT = "intus-recovery"
VERSION = 1


@dataclass(frozen=True)
class RecoveryInfo:
    """A recovery file found on disk."""

    path: Path
    saved: datetime
    source_path: str | None
    name: str
    shape: tuple[int, int, int]
    pid: int | None
    host: str | None

    @property
    def owner_alive(self) -> bool:
        """Best effort: the process that wrote it still runs on this machine."""
        if self.pid is None or self.host != socket.gethostname() or self.pid == os.getpid():
            return self.pid == os.getpid()
        try:
            os.kill(self.pid, 0)
        except ProcessLookupError:
            return False
        except (PermissionError, OSError):
            return True
        return True


def _slug(name: str) -> str:
    """A short file-name part for the recovery file (the study's :func:`~engine.manifest.slug`, capped)."""
    return slug(name)[:40] if name.strip() else "labels"


def _json_default(o: Any) -> Any:
    """The study's JSON default, and ``str`` for anything else: a recovery file must always
    be written, whatever a provenance holds."""
    try:
        return json_default(o)
    except TypeError:
        return str(o)


class Autosaver:
    """Keeps a recovery file of ``label_map`` in ``recovery_dir`` up to date.

    ``mark_dirty(box)`` after every edit (the :class:`~engine.editing.editor.SegmentEditor`
    does it), ``save_if_dirty()`` on a timer, on the thread that edits (a save after a
    stroke takes milliseconds; it must not run while the array changes). ``source_path``:
    the file the label map came from or will be saved to (shown when offering recovery).
    """

    def __init__(self, label_map: LabelMap, recovery_dir: str | Path, *,
                 source_path: str | Path | None = None, slab_slices: int = 8, level: int = 1) -> None:
        self.label_map = label_map
        self.recovery_dir = Path(recovery_dir)
        self.source_path = None if source_path is None else str(source_path)
        self.slab_slices = max(1, int(slab_slices))
        self.level = int(level)
        token = secrets.token_hex(4)
        self.path = self.recovery_dir / f"{_slug(label_map.name)}-{os.getpid()}-{token}{SUFFIX}"
        self._cache: dict[int, bytes] = {}
        self._cache_shape: tuple[int, ...] | None = None
        self._dirty_slabs: set[int] | None = None  # None = all
        self._dirty = False
        self.saves = 0

    @property
    def dirty(self) -> bool:
        return self._dirty

    def mark_dirty(self, box: Box | None = None) -> None:
        """Note that ``box`` (or everything) changed since the last save."""
        self._dirty = True
        if box is None or self._dirty_slabs is None:
            self._dirty_slabs = None
            return
        k = box[0]
        start = 0 if k.start is None else k.start
        stop = self.label_map.array.shape[0] if k.stop is None else k.stop
        first, last = start // self.slab_slices, max(start, stop - 1) // self.slab_slices
        self._dirty_slabs.update(range(first, last + 1))

    def _slabs(self) -> list[bytes]:
        arr = self.label_map.array
        n = (arr.shape[0] + self.slab_slices - 1) // self.slab_slices
        if self._cache_shape != arr.shape:
            self._cache.clear()
            self._cache_shape = arr.shape
            self._dirty_slabs = None
        todo = range(n) if self._dirty_slabs is None else sorted(self._dirty_slabs | (set(range(n)) - set(self._cache)))
        for s in todo:
            if 0 <= s < n:
                block = np.ascontiguousarray(arr[s * self.slab_slices:(s + 1) * self.slab_slices], dtype=np.uint8)
                self._cache[s] = zlib.compress(block.tobytes(), self.level)
        return [self._cache[s] for s in range(n)]

    def _meta(self) -> dict[str, Any]:
        lm = self.label_map
        return {
            "format": FORMAT,
            "version": VERSION,
            "saved": datetime.now(timezone.utc).isoformat(timespec="milliseconds"),
            "source_path": self.source_path,
            "name": lm.name,
            "shape": list(lm.array.shape),
            "dtype": "uint8",
            "slab_slices": self.slab_slices,
            "geometry": lm.geometry.to_dict(),
            "table": lm.table.to_list(),
            "provenance": lm.provenance,
            "pid": os.getpid(),
            "host": socket.gethostname(),
        }

    def save(self) -> Path:
        """Write the recovery file now (atomically); returns its path."""
        slabs = self._slabs()
        meta = json.dumps(self._meta(), default=_json_default).encode("utf-8")

        def _write(tmp: Path) -> None:
            with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as z:
                z.writestr("meta.json", meta)
                for n, data in enumerate(slabs):
                    z.writestr(f"slabs/{n:05d}.zlib", data)

        self.recovery_dir.mkdir(parents=True, exist_ok=True)
        write_with(self.path, _write)
        self._dirty = False
        self._dirty_slabs = set()
        self.saves += 1
        return self.path

    def save_if_dirty(self) -> Path | None:
        """Write the recovery file when something changed since the last save."""
        if not self._dirty:
            return None
        return self.save()

    def mark_saved(self) -> None:
        """The user saved the label map: nothing to recover any more."""
        self._dirty = False
        self._dirty_slabs = set()
        self.discard()

    def discard(self) -> None:
        """Remove this session's recovery file (if any)."""
        discard(self.path)


def _read_meta(z: zipfile.ZipFile, path: Path) -> dict[str, Any]:
    try:
        meta = json.loads(z.read("meta.json"))
    except (KeyError, ValueError) as e:
        raise InputError(f"recovery file has no readable meta.json: {e}", path) from e
    if meta.get("format") != FORMAT:
        raise InputError("not an Intus recovery file", path)
    return meta


def _info(path: Path) -> RecoveryInfo:
    try:
        with zipfile.ZipFile(path) as z:
            meta = _read_meta(z, path)
    except (OSError, zipfile.BadZipFile) as e:
        raise InputError(f"recovery file is unreadable: {e}", path) from e
    saved = datetime.fromisoformat(meta["saved"])
    return RecoveryInfo(path=path, saved=saved, source_path=meta.get("source_path"),
                        name=str(meta.get("name", "labels")), shape=tuple(meta["shape"]),  # type: ignore[arg-type]
                        pid=meta.get("pid"), host=meta.get("host"))


def find_recovery(recovery_dir: str | Path) -> list[RecoveryInfo]:
    """Recoverable files in ``recovery_dir``, newest first (unreadable files are skipped)."""
    d = Path(recovery_dir)
    if not d.is_dir():
        return []
    out = []
    for p in d.glob(f"*{SUFFIX}"):
        if p.name.startswith("."):
            continue  # an unfinished atomic write
        try:
            out.append(_info(p))
        except (InputError, KeyError, ValueError, TypeError):
            continue
    return sorted(out, key=lambda r: r.saved, reverse=True)


def restore(path: str | Path) -> LabelMap:
    """The label map held in a recovery file (geometry, table, name and provenance too)."""
    p = Path(path)
    try:
        with zipfile.ZipFile(p) as z:
            meta = _read_meta(z, p)
            shape = tuple(int(s) for s in meta["shape"])
            slab = int(meta["slab_slices"])
            n = (shape[0] + slab - 1) // slab
            parts = [zlib.decompress(z.read(f"slabs/{i:05d}.zlib")) for i in range(n)]
    except (OSError, zipfile.BadZipFile, KeyError, zlib.error, ValueError) as e:
        raise InputError(f"recovery file is damaged: {e}", p) from e
    buf = b"".join(parts)
    if len(buf) != int(np.prod(shape)):
        raise InputError(f"recovery file holds {len(buf)} voxels, {int(np.prod(shape))} expected", p)
    arr = np.frombuffer(buf, dtype=np.uint8).reshape(shape).copy()
    prov = dict(meta.get("provenance") or {})
    prov["recovered_from"] = str(p)
    prov["recovered_saved"] = meta.get("saved")
    if meta.get("source_path"):
        prov.setdefault("source", meta["source_path"])
    return LabelMap(arr, Geometry.from_dict(meta["geometry"]), LabelTable.from_list(meta["table"]),
                    name=str(meta.get("name", "labels")), provenance=prov)


def discard(path: str | Path) -> None:
    """Delete a recovery file (no error when it is already gone)."""
    try:
        Path(path).unlink()
    except FileNotFoundError:
        pass
