"""The small file-format helpers every folder Intus writes shares (the study manifest,
prediction folders, fit folders): bounded JSON reading, item paths kept inside their folder,
file names from item names, JSON for numpy values. Imported by :mod:`engine.study` and
:mod:`engine.prediction`, which do not import each other at load time."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from .errors import InputError


#: a manifest Intus writes is a few kB; anything this large is not one
MAX_MANIFEST_BYTES = 64 << 20


def read_json(path: Path, missing: str, what: str) -> Any:
    """The JSON document in ``path`` (a manifest Intus wrote); ``InputError``: ``missing``
    naming the folder when there is none, else naming ``what`` and the file when it is too
    large or unreadable."""
    try:
        if path.stat().st_size > MAX_MANIFEST_BYTES:
            raise InputError(f"{what} is larger than {MAX_MANIFEST_BYTES >> 20} MB: not a file Intus wrote", path)
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(missing, path.parent) from None
    except (OSError, ValueError, RecursionError) as e:
        raise InputError(f"{what} is unreadable: {e}", path) from e


def item_path(root: Path, item: dict, key: str, manifest_path: Path) -> Path:
    """The file an item of the manifest names: a relative path inside the study folder."""
    rel = item.get(key)
    if not isinstance(rel, str) or not rel:
        raise InputError(f"study manifest: an item has no {key!r} file", manifest_path)
    norm = os.path.normpath(rel)
    if os.path.isabs(norm) or norm == ".." or norm.startswith(".." + os.sep) or "\x00" in rel:
        raise InputError(f"study manifest: item file {rel!r} lies outside the study folder",
                         manifest_path)
    return root / norm


def slug(name: str) -> str:
    s = "".join(c if c.isalnum() or c in "-_" else "_" for c in name.strip())
    return s or "item"


def json_default(o: Any) -> Any:
    """``json.dumps`` default for numpy scalars and arrays and paths."""
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
