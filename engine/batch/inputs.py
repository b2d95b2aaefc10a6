"""The subjects of a cohort: found in folders or listed in a CSV manifest.

``INPUTS`` of ``intus batch`` are one or more of:

* a **CSV manifest** (``*.csv``): one row per subject, columns ``subject`` (or ``subject_id``
  / ``id``), ``path`` (one input, or several separated by ``;``; relative paths are relative
  to the manifest's folder) and optionally ``sex`` (``F`` / ``M``, also ``female`` / ``male``),
  ``height_m`` (or ``height_cm``) and ``weight_kg``. Sex and height given here override the
  DICOM header's for the fit;
* a **folder of subjects**: every visible entry inside is one subject, named after it: a study
  folder (``study.json``), a DICOM folder (an MRI series, a DXA pair of bone and soft-tissue
  files, a two-frame DXA), a NIfTI volume or a surface mesh (PLY / OBJ / STL);
* **one subject**: a study folder, a folder holding DICOM files directly, or a single file.

Subject ids become folder names under ``--out``: letters, digits, ``.``, ``_`` and ``-``
(other characters are replaced by ``_``); two subjects with one id are an
:class:`~engine.errors.InputError`.
"""
from __future__ import annotations

import csv
import hashlib
import json
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

from ..errors import InputError
from ..io import MESH_SUFFIXES, NIFTI_SUFFIXES
from ..study import is_study_folder

_SAFE = re.compile(r"[^A-Za-z0-9._-]+")
_ID_COLUMNS = ("subject", "subject_id", "id")
_PATH_COLUMNS = ("path", "paths")


@dataclass(frozen=True)
class Subject:
    """One subject of a cohort: its id, input paths (absolute), and what the manifest says
    (``sex`` ``"F"``/``"M"``, ``height_m`` in metres, ``weight_kg``; ``None`` when unknown)."""

    id: str
    paths: tuple[str, ...]
    sex: str | None = None
    height_m: float | None = None
    weight_kg: float | None = None
    extra: dict[str, str] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["paths"] = list(self.paths)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Subject":
        return cls(id=d["id"], paths=tuple(d["paths"]), sex=d.get("sex"), height_m=d.get("height_m"),
                   weight_kg=d.get("weight_kg"), extra=dict(d.get("extra") or {}))

    def fingerprint(self) -> str:
        """SHA-256 of the subject's record and of every input file's path, size and
        modification time (a changed input invalidates the subject's outputs on --resume)."""
        h = hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode())
        for p in self.paths:
            for f in _walk(Path(p)):
                st = f.stat()
                h.update(f"{f}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
        return h.hexdigest()


def _walk(p: Path) -> list[Path]:
    if p.is_file():
        return [p]
    if p.is_dir():
        return sorted(f for f in p.rglob("*") if f.is_file())
    return []


def safe_id(name: str) -> str:
    """A subject id usable as a folder name (see the module docstring)."""
    s = _SAFE.sub("_", str(name).strip()).strip("._")
    if not s:
        raise InputError(f"subject id {name!r} has no letters or digits")
    return s


def _sex(value: str | None, where: str) -> str | None:
    if value is None or not str(value).strip():
        return None
    v = str(value).strip().upper()
    if v in ("F", "FEMALE", "W"):
        return "F"
    if v in ("M", "MALE"):
        return "M"
    raise InputError(f"{where}: sex {value!r} is not F or M")


def _number(value: str | None, where: str, what: str) -> float | None:
    if value is None or not str(value).strip():
        return None
    try:
        return float(value)
    except ValueError:
        raise InputError(f"{where}: {what} {value!r} is not a number") from None


def read_manifest(path: str | Path) -> list[Subject]:
    """The subjects of a CSV manifest (module docstring); every listed path must exist."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as e:
        raise InputError(f"cannot read the manifest ({e.strerror or e})", path) from e
    rows = list(csv.DictReader(text.splitlines()))
    if not rows:
        raise InputError("the manifest has no subject rows", path)
    cols = {c.strip().lower(): c for c in rows[0].keys() if c is not None}
    id_col = next((cols[c] for c in _ID_COLUMNS if c in cols), None)
    path_col = next((cols[c] for c in _PATH_COLUMNS if c in cols), None)
    if id_col is None or path_col is None:
        raise InputError(f"the manifest needs a 'subject' and a 'path' column; it has: "
                         f"{', '.join(cols) or 'none'}", path)
    known = {id_col, path_col, *(cols.get(c) for c in ("sex", "height_m", "height_cm", "weight_kg"))}
    out = []
    for n, row in enumerate(rows, start=2):
        where = f"{path.name} line {n}"
        sid = (row.get(id_col) or "").strip()
        if not sid:
            raise InputError(f"{where}: empty subject id", path)
        paths = []
        for part in (row.get(path_col) or "").split(";"):
            part = part.strip()
            if not part:
                continue
            p = Path(part).expanduser()
            p = p if p.is_absolute() else path.parent / p
            if not p.exists():
                raise InputError(f"{where}: subject {sid!r}: no such file or folder {part!r}", path)
            paths.append(str(p.resolve()))
        if not paths:
            raise InputError(f"{where}: subject {sid!r} has no input path", path)
        height = _number(row.get(cols["height_m"]) if "height_m" in cols else None, where, "height_m")
        if height is None and "height_cm" in cols:
            cm = _number(row.get(cols["height_cm"]), where, "height_cm")
            height = None if cm is None else cm / 100.0
        if height is not None and not 0.3 < height < 2.8:
            raise InputError(f"{where}: height {height} m is not a human height in metres", path)
        out.append(Subject(
            id=safe_id(sid), paths=tuple(paths),
            sex=_sex(row.get(cols["sex"]) if "sex" in cols else None, where),
            height_m=height,
            weight_kg=_number(row.get(cols["weight_kg"]) if "weight_kg" in cols else None, where, "weight_kg"),
            extra={k: v for k, v in row.items() if k not in known and k is not None and v},
        ))
    return out


def _is_input_file(p: Path) -> bool:
    name = p.name.lower()
    return name.endswith(NIFTI_SUFFIXES + MESH_SUFFIXES) or name.endswith(".dcm")


def _looks_dicom(f: Path) -> bool:
    if f.suffix.lower() == ".dcm":
        return True
    try:
        with open(f, "rb") as fh:
            return fh.read(132)[128:132] == b"DICM"
    except OSError:
        return False


def _holds_dicom_files(folder: Path) -> bool:
    """True when ``folder`` holds DICOM files directly (a series or a DXA pair)."""
    return any(f.is_file() and not f.name.startswith(".") and _looks_dicom(f) for f in folder.iterdir())


def discover_subjects(inputs: Sequence[str | Path] | str | Path) -> list[Subject]:
    """The subjects of ``inputs`` (manifests, folders of subjects, single subjects; see the
    module docstring), in the order given (folder entries sorted by name)."""
    if isinstance(inputs, (str, Path)):
        inputs = [inputs]
    subjects: list[Subject] = []
    for item in inputs:
        p = Path(item).expanduser()
        if not p.exists():
            raise InputError("no such file or folder", p)
        if p.is_file() and p.suffix.lower() == ".csv":
            subjects += read_manifest(p)
        elif p.is_file() or is_study_folder(p) or _holds_dicom_files(p):
            subjects.append(Subject(safe_id(p.name.split(".")[0]), (str(p.resolve()),)))
        else:
            for child in sorted(p.iterdir()):
                if child.name.startswith("."):
                    continue
                if child.is_dir() or _is_input_file(child):
                    subjects.append(Subject(safe_id(child.name.split(".")[0] if child.is_file() else child.name),
                                            (str(child.resolve()),)))
    _check_unique(subjects)
    if not subjects:
        raise InputError(f"no subjects found in {', '.join(str(i) for i in inputs)}")
    return subjects


def _check_unique(subjects: Iterable[Subject]) -> None:
    seen: dict[str, Subject] = {}
    for s in subjects:
        if s.id in seen:
            raise InputError(f"two subjects have the id {s.id!r}: {seen[s.id].paths[0]} and {s.paths[0]}")
        seen[s.id] = s
