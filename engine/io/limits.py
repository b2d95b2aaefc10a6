"""Guards every reader applies before it trusts a file: a memory cap on the size an image
header declares, and "regular files only" (no FIFOs, devices, dangling links).

A hostile or broken file may declare an image far larger than itself (a few hundred bytes
claiming 100,000 x 100,000 voxels); readers compare the declared size with the bytes the
file holds (uncompressed data) and with :func:`max_image_bytes` (any data) *before*
allocating anything.

``INTUS_MAX_IMAGE_BYTES`` (an integer number of bytes, or with a ``K``/``M``/``G`` suffix)
sets the cap; the default is the smaller of 8 GiB and half the physical memory.
"""
from __future__ import annotations

import io
import os
import stat
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from ..errors import InputError, IntusError

ENV_MAX_IMAGE_BYTES = "INTUS_MAX_IMAGE_BYTES"
DEFAULT_MAX_IMAGE_BYTES = 8 << 30
#: deflate cannot expand data by more than about 1032:1 (RFC 1951 maximum ratio)
DEFLATE_MAX_RATIO = 1100
_SUFFIX = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}


def _physical_memory() -> int | None:
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


def max_image_bytes() -> int:
    """The largest image (in bytes, as decoded) a reader may allocate."""
    text = os.environ.get(ENV_MAX_IMAGE_BYTES, "").strip().upper().removesuffix("B").removesuffix("I")
    if text:
        try:
            mult = _SUFFIX.get(text[-1], 1)
            value = int(float(text[:-1] if text[-1] in _SUFFIX else text) * mult)
            if value > 0:
                return value
        except ValueError:
            pass
    mem = _physical_memory()
    return min(DEFAULT_MAX_IMAGE_BYTES, mem // 2) if mem else DEFAULT_MAX_IMAGE_BYTES


def _fmt_bytes(n: float) -> str:
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{int(n)} bytes"


def check_image_bytes(nbytes: int, what: str, path: str | Path | None = None) -> None:
    """Raise :class:`InputError` when an image of ``nbytes`` (declared by ``what``, e.g.
    ``"10 frames of 65535x65535 16-bit pixels"``) exceeds :func:`max_image_bytes`."""
    cap = max_image_bytes()
    if nbytes > cap:
        raise InputError(f"the header declares {what} ({_fmt_bytes(nbytes)}), more than the "
                         f"{_fmt_bytes(cap)} Intus allows for one image (set "
                         f"{ENV_MAX_IMAGE_BYTES} to raise the limit); the file is corrupt or "
                         "too large", path)


def nonregular_reason(path: str | Path) -> str | None:
    """Why ``path`` cannot be opened as a file (``None``: a readable regular file).

    Uses ``os.stat`` (following links) and never opens the path, so a FIFO cannot block.
    """
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return "dangling link" if os.path.islink(path) else "missing"
    except PermissionError:
        return "permission denied"
    except OSError as e:
        return e.strerror or type(e).__name__
    if stat.S_ISDIR(st.st_mode):
        return "folder"
    if stat.S_ISFIFO(st.st_mode):
        return "FIFO (named pipe)"
    if stat.S_ISSOCK(st.st_mode):
        return "socket"
    if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode):
        return "device"
    if not stat.S_ISREG(st.st_mode):
        return "not a regular file"
    if not os.access(path, os.R_OK):
        return "permission denied"
    return None


def require_regular_file(path: str | Path, what: str = "file") -> Path:
    """``Path(path)`` when it is a readable regular file, else :class:`InputError`."""
    p = Path(path)
    reason = nonregular_reason(p)
    if reason == "missing":
        raise InputError(f"no such {what}", p)
    if reason == "folder":
        raise InputError(f"is a folder, not a {what}", p)
    if reason is not None:
        raise InputError(f"cannot open as a {what}: {reason}", p)
    return p


def skipped_entries_warning(skipped: list[tuple[Path, str]], root: Path, limit: int = 10) -> str:
    """One warning listing folder entries that were not opened, with the reason for each."""
    shown = ", ".join(f"{_rel(p, root)} ({why})" for p, why in skipped[:limit])
    more = f" and {len(skipped) - limit} more" if len(skipped) > limit else ""
    return f"skipped {len(skipped)} entr{'y' if len(skipped) == 1 else 'ies'} that cannot be read in {root}: {shown}{more}"


def _rel(p: Path, root: Path) -> str:
    try:
        return str(p.relative_to(root))
    except ValueError:
        return str(p)


@contextmanager
def typed_read_errors(path: str | Path, what: str) -> Iterator[None]:
    """Turn anything a third-party reader raises on a hostile file (``KeyError``,
    ``AttributeError``, ``OverflowError``, ``MemoryError``, a parser's own error...) into an
    :class:`InputError` naming ``path``; Intus's own errors pass through unchanged."""
    try:
        yield
    except IntusError:
        raise
    except MemoryError as e:
        raise InputError(f"not enough memory to read this {what}: the file is corrupt or too "
                         "large", path) from e
    except Exception as e:  # noqa: BLE001 - the boundary to libraries parsing untrusted bytes
        msg = str(e).strip().splitlines()[0] if str(e).strip() else "no details"
        raise InputError(f"cannot read this {what} ({type(e).__name__}: {msg[:300]})", path) from e


class BoundedFile(io.BufferedReader):
    """A binary file whose ``read(n)`` never asks for more than the bytes left in the file.

    ``io.BufferedReader.read(n)`` allocates ``n`` bytes before reading; a parser that trusts
    a corrupt 4 GB length field of a 1 kB file (pydicom, nibabel) would allocate 4 GB.
    Hand parsers this object instead of a path.
    """

    def __init__(self, path: str | Path) -> None:
        super().__init__(io.FileIO(os.fspath(path), "rb"))
        self._size = os.fstat(self.fileno()).st_size

    def read(self, n: int | None = -1) -> bytes:  # type: ignore[override]
        if n is not None and n > 0:
            n = max(0, min(n, self._size - self.tell()))
            if n == 0:
                return b""
        return super().read(n)

    def read1(self, n: int = -1) -> bytes:  # type: ignore[override]
        if n is not None and n > 0:
            n = max(0, min(n, self._size - self.tell()))
            if n == 0:
                return b""
        return super().read1(n)


def open_bounded(path: str | Path) -> BoundedFile:
    """:class:`BoundedFile` of a regular file (see :func:`require_regular_file`)."""
    return BoundedFile(require_regular_file(path))
