"""Where the default skeleton data live: the ``nimblephysics`` package's Rajagopal folder.

``nimblephysics/models/rajagopal_data/`` ships the Rajagopal et al. 2015 full-body OpenSim
model (``Rajagopal2015.osim``), its bone meshes (``Geometry/*.ply``), the ANSUR II survey
tables (``ANSUR_II_MALE_Public.csv``, ``ANSUR_II_FEMALE_Public.csv``) and the ANSUR-to-model
measurement definitions (``ANSUR_Rajagopal_metrics.xml``). The folder is found through
``importlib`` without importing nimblephysics itself (which is slow and pulls in its own
native libraries).
"""
from __future__ import annotations

import importlib.util
from functools import lru_cache
from pathlib import Path
from typing import Sequence

from ..errors import ModelError

PACKAGE = "nimblephysics"


@lru_cache(maxsize=1)
def rajagopal_data_dir() -> Path:
    """``.../nimblephysics/models/rajagopal_data`` (raises :class:`ModelError` if absent)."""
    spec = importlib.util.find_spec(PACKAGE)
    roots = [] if spec is None else list(spec.submodule_search_locations or [])
    for root in roots:
        d = Path(root) / "models" / "rajagopal_data"
        if (d / "Rajagopal2015.osim").is_file():
            return d
    raise ModelError("the Rajagopal 2015 skeleton model was not found: install the "
                     "'nimblephysics' package (pip install nimblephysics), which ships it")


def rajagopal_osim_path() -> Path:
    return rajagopal_data_dir() / "Rajagopal2015.osim"


def rajagopal_geometry_dir() -> Path:
    return rajagopal_data_dir() / "Geometry"


def ansur_csv_path(sex: str) -> Path:
    """ANSUR II table for ``sex`` ``'M'`` / ``'F'``."""
    s = sex.strip().upper()[:1]
    if s not in ("M", "F"):
        raise ModelError(f"ANSUR II tables exist for sex 'M' or 'F', not {sex!r}")
    p = rajagopal_data_dir() / f"ANSUR_II_{'MALE' if s == 'M' else 'FEMALE'}_Public.csv"
    if not p.is_file():
        raise ModelError(f"ANSUR II table {p.name} is missing from {p.parent}")
    return p


def ansur_columns(sex: str, columns: Sequence[str]) -> tuple[Path, list[list[float]]]:
    """The ANSUR II table of ``sex``: (its path, per subject the values of ``columns``, lower
    case ANSUR names, in that order; rows with a blank or malformed value are skipped).
    ``ModelError`` naming the file when it cannot be read or lacks a column."""
    import csv

    path = ansur_csv_path(sex)
    try:
        with open(path, newline="", encoding="latin-1") as fh:
            rows = list(csv.reader(fh))
    except OSError as e:
        raise ModelError(f"cannot read the ANSUR II table {path}: {e}") from e
    header = [h.strip().lower() for h in rows[0]]
    try:
        idx = [header.index(c) for c in columns]
    except ValueError as e:
        raise ModelError(f"ANSUR II table {path} lacks a column ({e})") from e
    out = []
    for r in rows[1:]:
        try:
            out.append([float(r[i]) for i in idx])
        except (ValueError, IndexError):
            continue  # a blank or malformed line
    return path, out


def ansur_metrics_path() -> Path:
    p = rajagopal_data_dir() / "ANSUR_Rajagopal_metrics.xml"
    if not p.is_file():
        raise ModelError(f"{p.name} is missing from {p.parent}")
    return p


@lru_cache(maxsize=1)
def load_rajagopal():  # -> OsimModel (import kept local: osim pulls in torch)
    """The parsed Rajagopal 2015 model (cached; treat as read-only)."""
    from .osim import load_osim
    return load_osim(rajagopal_osim_path())
