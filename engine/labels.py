"""Label maps: uint8 arrays on an image grid plus a table of (value, name, colour)."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .errors import InputError
from .geometry import Geometry
from .paths import resources_dir

RESOURCES = resources_dir()


@dataclass(frozen=True)
class Label:
    """One label: its voxel ``value`` (1..255), display ``name`` and RGB ``color`` (0..255)."""

    value: int
    name: str
    color: tuple[int, int, int]


@dataclass
class LabelTable:
    """Ordered labels; value 0 is always background and is not listed."""

    labels: list[Label] = field(default_factory=list)

    def __post_init__(self) -> None:
        seen: set[int] = set()
        for lab in self.labels:
            if not 1 <= lab.value <= 255 or lab.value in seen:
                raise InputError(f"label value {lab.value} ({lab.name}) is out of 1..255 or repeated")
            seen.add(lab.value)

    def __iter__(self):
        return iter(self.labels)

    def __len__(self) -> int:
        return len(self.labels)

    def by_value(self, value: int) -> Label | None:
        return next((lab for lab in self.labels if lab.value == value), None)

    def by_name(self, name: str) -> Label:
        for lab in self.labels:
            if lab.name.lower() == name.lower():
                return lab
        raise KeyError(name)

    def lut(self) -> NDArray[np.uint8]:
        """256x3 RGB lookup table (unlisted values are black)."""
        lut = np.zeros((256, 3), dtype=np.uint8)
        for lab in self.labels:
            lut[lab.value] = lab.color
        return lut

    def to_list(self) -> list[dict]:
        return [{"value": l.value, "name": l.name, "color": list(l.color)} for l in self.labels]

    @classmethod
    def from_list(cls, items: list[dict]) -> "LabelTable":
        return cls([Label(int(d["value"]), str(d["name"]), tuple(int(c) for c in d["color"])) for d in items])

    @classmethod
    def load(cls, path: str | Path) -> "LabelTable":
        p = Path(path)
        try:
            return cls.from_list(json.loads(p.read_text())["labels"])
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise InputError(f"not a label table: {e}", p) from e

    @classmethod
    def named(cls, name: str) -> "LabelTable":
        """A table shipped in ``resources/labels/NAME.json`` (e.g. ``"tissues"``, ``"dxa"``)."""
        return cls.load(RESOURCES / "labels" / f"{name}.json")

    @classmethod
    def default_for(cls, values) -> "LabelTable":
        """A table with a distinct colour for each non-zero value present."""
        rng = np.random.default_rng(7)
        labs = []
        for v in (int(x) for x in np.unique(np.asarray(values)) if 0 < int(x) < 256):
            c = tuple(int(x) for x in rng.integers(40, 256, size=3))
            labs.append(Label(v, f"label {v}", c))
        return cls(labs)


@dataclass
class LabelMap:
    """``array[k, j, i]`` of uint8 label values on ``geometry``, described by ``table``."""

    array: NDArray[np.uint8]
    geometry: Geometry
    table: LabelTable
    name: str = "labels"
    provenance: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        a = np.asarray(self.array)
        if a.ndim == 2:
            a = a[None]
        if a.ndim != 3:
            raise InputError(f"label map {self.name!r} must be 2-D or 3-D, got shape {a.shape}")
        if a.dtype != np.uint8:
            if a.size and (a.min() < 0 or a.max() > 255 or not np.all(np.equal(np.mod(a, 1), 0))):
                raise InputError(f"label map {self.name!r} has values outside the integers 0..255")
            a = a.astype(np.uint8)
        self.array = a

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.array.shape)  # type: ignore[return-value]
