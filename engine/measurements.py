"""Measurements made on a study's scans: rulers (a distance, mm), angles (degrees) and
landmark points (fiducials). Qt-free.

A :class:`Measurement` is named points in world coordinates (DICOM LPS, mm) and the
``space`` it was made in (``"volume"``: the study's volume scans; ``"dxa"``: the DXA scan's
coronal frame). :class:`Measurements` is the study's ordered collection with an undo / redo
history (add, move, rename, delete) and listeners; it is saved in the study manifest
(:func:`to_manifest` / :func:`from_manifest`) and exported as CSV or JSON through
:func:`engine.skeleton.export.write_points` (one named point per row).
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

from .errors import InputError

#: kind -> number of points
KINDS = {"distance": 2, "angle": 3, "point": 1}
#: kind -> unit of :attr:`Measurement.value`
UNITS = {"distance": "mm", "angle": "deg", "point": ""}
#: name prefixes of new measurements
PREFIXES = {"distance": "Distance", "angle": "Angle", "point": "F"}
SPACES = ("volume", "dxa")

_uids = itertools.count(1)


def distance_mm(a, b) -> float:
    """Euclidean distance (mm) between two LPS points (mm)."""
    return float(np.linalg.norm(np.asarray(b, float) - np.asarray(a, float)))


def angle_deg(a, vertex, c) -> float:
    """Angle (degrees, 0..180) at ``vertex`` between the rays to ``a`` and ``c``; NaN when a
    ray has no length."""
    u = np.asarray(a, float) - np.asarray(vertex, float)
    v = np.asarray(c, float) - np.asarray(vertex, float)
    nu, nv = np.linalg.norm(u), np.linalg.norm(v)
    if nu == 0 or nv == 0:
        return float("nan")
    return math.degrees(math.atan2(np.linalg.norm(np.cross(u, v)), float(np.dot(u, v))))


@dataclass(eq=False)
class Measurement:
    """``kind`` ("distance", "angle" or "point"), ``name``, ``points`` ((n, 3) LPS mm; n from
    :data:`KINDS`; for an angle the vertex is the middle point), ``space`` ("volume"/"dxa")."""

    kind: str
    name: str
    points: NDArray[np.float64]
    space: str = "volume"
    uid: int = field(default_factory=lambda: next(_uids))

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise InputError(f"unknown measurement kind {self.kind!r} (one of {', '.join(KINDS)})")
        if self.space not in SPACES:
            raise InputError(f"unknown measurement space {self.space!r} (one of {', '.join(SPACES)})")
        p = np.asarray(self.points, dtype=np.float64).reshape(-1, 3) if np.size(self.points) else np.zeros((0, 3))
        if p.shape != (KINDS[self.kind], 3) or not np.isfinite(p).all():
            raise InputError(f"measurement {self.name!r}: a {self.kind} has {KINDS[self.kind]} point(s) of "
                             f"three finite coordinates (mm)")
        self.points = p.copy()
        self.name = str(self.name)

    @property
    def value(self) -> float:
        """Length (mm) of a distance, angle (degrees) of an angle, NaN for a point."""
        if self.kind == "distance":
            return distance_mm(*self.points)
        if self.kind == "angle":
            return angle_deg(*self.points)
        return float("nan")

    @property
    def unit(self) -> str:
        return UNITS[self.kind]

    def text(self) -> str:
        """What a view writes beside it: ``"42.1 mm"``, ``"90.0°"`` or the point's name."""
        if self.kind == "distance":
            return f"{self.value:.1f} mm"
        if self.kind == "angle":
            return f"{self.value:.1f}°"
        return self.name

    def point_names(self) -> list[str]:
        """Names of the points in an export: ``NAME`` for a point, ``NAME/1``, ``NAME/2``... else
        (an angle's vertex is ``NAME/vertex``)."""
        if self.kind == "point":
            return [self.name]
        if self.kind == "angle":
            return [f"{self.name}/1", f"{self.name}/vertex", f"{self.name}/2"]
        return [f"{self.name}/1", f"{self.name}/2"]

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"kind": self.kind, "name": self.name, "space": self.space,
                             "points_lps_mm": self.points.round(4).tolist()}
        if self.kind != "point":
            d["value"] = round(self.value, 4)
            d["unit"] = self.unit
        return d

    @classmethod
    def from_dict(cls, d: Any) -> "Measurement":
        """Read :meth:`to_dict` output; ``InputError`` when it is not one."""
        if not isinstance(d, dict):
            raise InputError("a measurement must be an object")
        try:
            pts = np.asarray(d.get("points_lps_mm"), dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"measurement {d.get('name')!r}: points are not numbers") from None
        return cls(str(d.get("kind")), str(d.get("name", "")), pts, str(d.get("space", "volume")))


class Measurements:
    """The measurements of a study, in order, with undo / redo. ``items`` may be a list owned
    elsewhere (the study's): it is changed in place. ``listeners``: callables ``fn(m)`` called
    with the measurement that changed (``None``: several) after every change, undo and redo."""

    def __init__(self, items: list[Measurement] | None = None) -> None:
        self.items: list[Measurement] = items if items is not None else []
        self._undo: list[tuple[str, Measurement, Any]] = []
        self._redo: list[tuple[str, Measurement, Any]] = []
        self.listeners: list[Callable[[Measurement | None], None]] = []

    def __iter__(self):
        return iter(list(self.items))

    def __len__(self) -> int:
        return len(self.items)

    def of_space(self, space: str) -> list[Measurement]:
        return [m for m in self.items if m.space == space]

    def by_uid(self, uid: int) -> Measurement | None:
        return next((m for m in self.items if m.uid == uid), None)

    def new_name(self, kind: str) -> str:
        """``"Distance 3"``, ``"Angle 1"``, ``"F-2"``: the first number not in use."""
        prefix = PREFIXES[kind]
        sep = "-" if kind == "point" else " "
        used = {m.name for m in self.items}
        n = 1
        while f"{prefix}{sep}{n}" in used:
            n += 1
        return f"{prefix}{sep}{n}"

    def _notify(self, m: Measurement | None) -> None:
        for fn in list(self.listeners):
            fn(m)

    def _record(self, entry: tuple[str, Measurement, Any]) -> None:
        self._undo.append(entry)
        self._redo.clear()

    # -- changes (each one undo step) ------------------------------------------------------
    def add(self, m: Measurement, index: int | None = None) -> Measurement:
        i = len(self.items) if index is None else index
        self.items.insert(i, m)
        self._record(("add", m, i))
        self._notify(m)
        return m

    def create(self, kind: str, points, space: str = "volume", name: str | None = None) -> Measurement:
        return self.add(Measurement(kind, name or self.new_name(kind), np.asarray(points, float), space))

    def remove(self, m: Measurement) -> None:
        i = self.items.index(m)
        del self.items[i]
        self._record(("remove", m, i))
        self._notify(m)

    def set_points(self, m: Measurement, points, undo_from=None) -> None:
        """Move ``m``'s points to ``points`` ((n, 3) LPS mm). Only a call with ``undo_from``
        (the points before the move: a drag's start) makes an undo step, so a drag's many
        moves undo at once."""
        new = Measurement(m.kind, m.name, np.asarray(points, float), m.space).points  # validated
        m.points = new
        if undo_from is not None:
            old = np.asarray(undo_from, float).reshape(new.shape).copy()
            if not np.array_equal(old, new):
                self._record(("move", m, old))
        self._notify(m)

    def rename(self, m: Measurement, name: str) -> None:
        name = str(name).strip()
        if not name or name == m.name:
            return
        old, m.name = m.name, name
        self._record(("rename", m, old))
        self._notify(m)

    # -- history ---------------------------------------------------------------------------
    @property
    def can_undo(self) -> bool:
        return bool(self._undo)

    @property
    def can_redo(self) -> bool:
        return bool(self._redo)

    def _apply(self, entry: tuple[str, Measurement, Any]) -> tuple[str, Measurement, Any]:
        """Undo ``entry``; returns the entry that redoes it."""
        what, m, arg = entry
        if what == "add":
            i = self.items.index(m)
            del self.items[i]
            return ("remove", m, i)
        if what == "remove":
            self.items.insert(min(arg, len(self.items)), m)
            return ("add", m, arg)
        if what == "move":
            cur, m.points = m.points, arg
            return ("move", m, cur)
        cur_name, m.name = m.name, arg  # rename
        return ("rename", m, cur_name)

    def undo(self) -> bool:
        """Undo the last change (``False``: none)."""
        return self._replay(self._undo, self._redo)

    def redo(self) -> bool:
        """Redo the last undone change (``False``: none)."""
        return self._replay(self._redo, self._undo)

    def _replay(self, source: list, target: list) -> bool:
        if not source:
            return False
        entry = source.pop()
        target.append(self._apply(entry))
        self._notify(entry[1])
        return True

    # -- export ----------------------------------------------------------------------------
    def export(self, path: str | Path, measurements: list[Measurement] | None = None) -> Path:
        """Write the points of ``measurements`` (default all) to ``path`` (``.csv`` or ``.json``,
        :func:`engine.skeleton.export.write_points`: one named point a row, LPS mm); the JSON
        also lists each measurement with its value. ``InputError`` for nothing to export."""
        ms = list(self.items if measurements is None else measurements)
        return export_measurements(ms, path)


def export_measurements(ms: list[Measurement], path: str | Path) -> Path:
    """Points of ``ms`` to ``path`` (``.csv``/``.json``, see :meth:`Measurements.export`)."""
    from .skeleton.export import write_points

    if not ms:
        raise InputError("there are no measurements to export", path)
    points: dict[str, Any] = {}
    for m in ms:
        for name, p in zip(m.point_names(), m.points):
            key, n = name, 2
            while key in points:
                key, n = f"{name} ({n})", n + 1
            points[key] = p
    meta = {"measurements": [m.to_dict() for m in ms]}
    return write_points(points, path, meta=meta)


def to_manifest(ms: list[Measurement]) -> list[dict[str, Any]]:
    """The study manifest's ``"measurements"`` list."""
    return [m.to_dict() for m in ms]


def from_manifest(value: Any, path: str | Path | None = None) -> list[Measurement]:
    """Measurements from a manifest's ``"measurements"`` list (missing: none); ``InputError``
    naming ``path`` when it is not one."""
    if value is None:
        return []
    if not isinstance(value, list):
        raise InputError("study manifest: 'measurements' must be a list", path)
    out = []
    for d in value:
        try:
            out.append(Measurement.from_dict(d))
        except InputError as e:
            raise InputError(f"study manifest: {e.args[0]}", path) from None
    return out
