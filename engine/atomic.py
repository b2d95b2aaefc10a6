"""Atomic file writes: write to a temporary file beside the target, then rename.

Permissions: a new file gets the mode an ordinary ``open`` would give it (``0o666`` less
the process umask; :func:`new_file_mode`), not ``mkstemp``'s private ``0o600``; a file that
is overwritten keeps its mode.
"""
from __future__ import annotations

import contextlib
import os
import stat
import tempfile
import threading
from pathlib import Path
from typing import Any, Callable, Iterator

_UMASK_LOCK = threading.Lock()


def current_umask() -> int:
    """The process umask (read from ``/proc`` where there is one: setting it to read it back
    would briefly change it for every thread)."""
    try:
        with open("/proc/self/status", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    with _UMASK_LOCK:  # meanwhile other threads create files private (0o077), never too open
        old = os.umask(0o077)
        os.umask(old)
    return old


def new_file_mode(directory: bool = False) -> int:
    """Mode of a new file (``0o666 & ~umask``) or folder (``0o777 & ~umask``)."""
    return (0o777 if directory else 0o666) & ~current_umask()


def _mode_for(target: Path) -> int:
    try:
        return stat.S_IMODE(os.stat(target).st_mode)
    except OSError:  # no file yet (or unreadable: then as a new one)
        return new_file_mode()


@contextlib.contextmanager
def atomic_path(target: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; on success it replaces ``target`` atomically.

    The temporary name keeps the target's suffixes (``.nii.gz``) so writers that pick the
    format by extension still work. On error the target is left untouched. The result has
    ``target``'s mode when it existed, else the umask's (module docstring).
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    suffix = "".join(target.suffixes)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name.split('.')[0]}.", suffix=suffix, dir=target.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp_path, _mode_for(target))
        os.replace(tmp_path, target)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_bytes_atomic(target: str | Path, data: bytes) -> None:
    with atomic_path(target) as tmp:
        tmp.write_bytes(data)


def write_npz_atomic(target: str | Path, **arrays: Any) -> None:
    """``arrays`` as an uncompressed NPZ at ``target`` (parent folders made), atomically;
    read back with ``np.load(..., allow_pickle=False)`` (no object arrays here)."""
    import io

    import numpy as np

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    Path(target).parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(target, buf.getvalue())


def write_text_atomic(target: str | Path, text: str) -> None:
    write_bytes_atomic(target, text.encode("utf-8"))


def write_with(target: str | Path, writer: Callable[[Path], None]) -> None:
    """Call ``writer(tmp_path)`` and move the result onto ``target`` atomically."""
    with atomic_path(target) as tmp:
        writer(tmp)


@contextlib.contextmanager
def atomic_dir(target: str | Path) -> Iterator[Path]:
    """Yield an empty temporary folder beside ``target``; on success it replaces ``target``.

    The folder is filled under a hidden name (``.NAME.partial-XXXX``) and renamed onto
    ``target`` only when the block ends without an error, so ``target`` is always either
    what was there before or the complete new content (an old ``target`` is moved aside to
    ``.NAME.old-XXXX`` for the swap, then deleted). On error the partial folder is removed.
    """
    import shutil

    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.partial-", dir=target.parent))
    try:
        yield tmp
        old = None
        os.chmod(tmp, new_file_mode(directory=True))  # mkdtemp's 0o700 would hide it from the group
        if target.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old-", dir=target.parent))
            os.replace(target, old / target.name)
        os.replace(tmp, target)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def remove_partial_dirs(folder: str | Path, name: str | None = None) -> list[Path]:
    """Delete the leftovers of interrupted :func:`atomic_dir` blocks in ``folder`` (hidden
    ``.NAME.partial-*`` / ``.NAME.old-*`` folders, e.g. from a killed process), only those of
    ``name`` when given; returns them."""
    import shutil

    folder = Path(folder)
    gone = []
    if folder.is_dir():
        for p in folder.iterdir():
            stem = p.name[1:].split(".partial-")[0].split(".old-")[0]
            if p.is_dir() and p.name.startswith(".") and (".partial-" in p.name or ".old-" in p.name) \
                    and (name is None or stem == name):
                shutil.rmtree(p, ignore_errors=True)
                gone.append(p)
    return gone


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes, read in 1 MiB chunks (checks that what was written is
    still there unchanged: batch step records, model cards)."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
