"""A predictor's result kept with the study: :class:`Prediction` and its folder format.

Any predictor's result (a dict of meshes, label maps, images, arrays, numbers, nested dicts
and lists; :mod:`engine.predictors`) is saved generically into a folder::

    prediction.json   name, predictor, settings (parameters), provenance, and the result's
                      tree: numbers / strings as they are, every mesh, label map, image and
                      array as a reference to its file
    meshes/NAME.ply   the result's meshes (LPS mm)
    labels/NAME.nii.gz, images/NAME.nii.gz   its label maps and images
    arrays.npz        its numpy arrays (exact dtype and values)
    export/           the predictor's own export (``export(result, folder)``; for ``skel``:
                      the scaled ``.osim`` + ``.mot``, joints.json...) when it was available

Values that are none of these (e.g. a predictor's internal objects) are not saved: their keys
are listed in ``prediction.json`` under ``"unsaved"`` and are absent from the reloaded result
(their exported files stay in ``export/``). Reloading never unpickles anything.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .atomic import write_text_atomic
from .errors import InputError, IntusError
from .image import Image
from .labels import LabelMap, LabelTable
from .mesh import Mesh

log = logging.getLogger(__name__)

PREDICTION_JSON = "prediction.json"
FORMAT = "intus-prediction"
VERSION = 1


@dataclass(eq=False)
class Prediction:
    """A predictor's ``result`` with the ``settings`` it ran with and its ``provenance``
    (Intus version, time, inputs); ``predictor``: the registry name (``"skel"``)."""

    name: str
    predictor: str
    result: dict[str, Any]
    settings: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)
    unsaved: list[str] = field(default_factory=list)
    #: the folder it was loaded from (its ``export/`` is copied on the next save)
    source: Path | None = None
    #: the files of ``export/`` by output (paths relative to the prediction folder)
    _exported: dict[str, Any] = field(default_factory=dict, repr=False)
    #: not saved: the predictor object (its ``export`` writes ``export/``) and which of the
    #: result's meshes / label maps / images a save keeps (see :meth:`save`)
    exporter: Any = field(default=None, repr=False)
    keep: Callable[[Any], bool] | None = field(default=None, repr=False)

    @classmethod
    def of(cls, predictor: str, result: Any, settings: dict[str, Any] | None = None,
           inputs: dict[str, Any] | None = None, name: str | None = None) -> "Prediction":
        """A new prediction with its provenance: Intus version, UTC time, the names of the
        inputs it ran on."""
        from datetime import datetime, timezone

        from .segmentation.provenance import jsonable, software_version

        prov = {"intus_version": software_version(), "predictor": predictor,
                "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                "inputs": {k: str(getattr(v, "name", None) or type(v).__name__) for k, v in (inputs or {}).items()}}
        res = result if isinstance(result, dict) else {"result": result}
        return cls(name or predictor, predictor, res, jsonable(dict(settings or {})), prov)

    def objects(self) -> list[Any]:
        """Every mesh, label map and image of the result (depth first)."""
        out: list[Any] = []

        def walk(v: Any) -> None:
            if isinstance(v, (Mesh, LabelMap, Image)):
                out.append(v)
            elif isinstance(v, dict):
                for x in v.values():
                    walk(x)
            elif isinstance(v, (list, tuple)):
                for x in v:
                    walk(x)

        walk(self.result)
        return out

    # -- persistence -------------------------------------------------------------------------
    def save(self, folder: str | Path, predictor: Any = None,
             keep: Callable[[Any], bool] | None = None) -> Path:
        """Write the prediction into ``folder`` (see the module docstring); ``predictor``: the
        predictor object, whose ``export`` also writes ``export/``; ``keep(obj)``: whether a
        mesh / label map / image is saved (default all: the layers a user removed are not).
        Both default to :attr:`exporter` / :attr:`keep`. Returns the JSON path."""
        predictor = self.exporter if predictor is None else predictor
        keep = self.keep if keep is None else keep
        from .io.mesh import write_mesh
        from .io.nifti import write_image, write_labels
        from .predictors import export_prediction
        from .segmentation.provenance import jsonable
        from .manifest import json_default
        from .manifest import slug as _slug

        root = Path(folder)
        root.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, np.ndarray] = {}
        used: set[str] = set()
        unsaved: list[str] = []

        def unique(sub: str, name: str, suffix: str) -> str:
            base, n = _slug(name), 2
            stem = base
            while f"{sub}/{stem}{suffix}".lower() in used:
                stem, n = f"{base}_{n}", n + 1
            used.add(f"{sub}/{stem}{suffix}".lower())
            return f"{sub}/{stem}{suffix}"

        _DROP = object()

        def enc(v: Any, where: str) -> Any:
            if isinstance(v, Mesh):
                if keep is not None and not keep(v):
                    return _DROP
                rel = unique("meshes", v.name, ".ply")
                write_mesh(v, root / rel)
                return {"$mesh": rel, "name": v.name, "color": [int(c) for c in v.color]}
            if isinstance(v, LabelMap):
                if keep is not None and not keep(v):
                    return _DROP
                rel = unique("labels", v.name, ".nii.gz")
                write_labels(v, root / rel)
                return {"$labels": rel, "name": v.name, "table": v.table.to_list(),
                        "provenance": jsonable(v.provenance)}
            if isinstance(v, Image):
                if keep is not None and not keep(v):
                    return _DROP
                rel = unique("images", v.name, ".nii.gz")
                write_image(v, root / rel)
                return {"$image": rel, "name": v.name, "modality": v.modality, "metadata": jsonable(v.metadata)}
            if isinstance(v, np.ndarray) and v.dtype == object:  # never pickled: as a list
                return enc(v.tolist(), where)
            if isinstance(v, np.ndarray):
                key = f"a{len(arrays)}"
                arrays[key] = v
                return {"$array": key}
            if isinstance(v, np.generic):
                return v.item()
            if v is None or isinstance(v, (bool, int, float, str)):
                return v
            if isinstance(v, dict):
                out = {}
                for k, x in v.items():
                    e = enc(x, f"{where}.{k}" if where else str(k))
                    if e is not _DROP:
                        out[str(k)] = e
                return out
            if isinstance(v, (list, tuple)):
                out_l = [enc(x, f"{where}[{i}]") for i, x in enumerate(v)]
                return [e for e in out_l if e is not _DROP]
            if isinstance(v, Path):
                return str(v)
            unsaved.append(f"{where} ({type(v).__name__})")
            return _DROP

        tree = enc(self.result, "")
        if arrays:
            np.savez(root / "arrays.npz", **arrays)
        exported: dict[str, Any] = {}
        old = None if self.source is None else self.source / "export"
        if self.unsaved and old is not None and old.is_dir() and old.resolve() != (root / "export").resolve():
            import shutil  # reloaded: the result lacks what the export was made from; keep the files

            shutil.copytree(old, root / "export", dirs_exist_ok=True)
            exported = dict(self._exported)
        elif predictor is not None and callable(getattr(predictor, "export", None)):
            try:
                written = export_prediction(predictor, self.result, root / "export")
                exported = {k: _rel(v, root) for k, v in written.items()}
            except (IntusError, OSError, ValueError, KeyError, TypeError) as e:  # the result's own files still save
                log.warning("the %s export of %s failed: %s", self.predictor, self.name, e)
                exported = {"error": f"{type(e).__name__}: {e}"}
        self.unsaved = unsaved + [u for u in self.unsaved if u not in unsaved]
        self._exported = exported
        doc = {"format": FORMAT, "version": VERSION, "name": self.name, "predictor": self.predictor,
               "settings": jsonable(self.settings), "provenance": jsonable(self.provenance),
               "unsaved": self.unsaved, "exported": exported, "result": tree}
        path = root / PREDICTION_JSON
        write_text_atomic(path, json.dumps(doc, indent=1, default=json_default))
        return path

    @classmethod
    def load(cls, folder: str | Path) -> "Prediction":
        """Read a prediction folder written by :meth:`save` (``InputError`` naming the file
        for a missing or damaged one)."""
        from .io.mesh import read_mesh
        from .io.nifti import read_image, read_labels
        from .manifest import item_path as _item_path
        from .manifest import read_json

        root = Path(folder)
        path = root / PREDICTION_JSON
        doc = read_json(path, "not a saved prediction (no prediction.json)", "the saved prediction")
        if not isinstance(doc, dict) or doc.get("format") != FORMAT or not isinstance(doc.get("result"), dict):
            raise InputError("not an Intus prediction file", path)
        arrays: dict[str, np.ndarray] = {}
        if (root / "arrays.npz").is_file():
            with np.load(root / "arrays.npz", allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}

        def dec(v: Any) -> Any:
            if isinstance(v, dict):
                if "$mesh" in v:
                    m = read_mesh(_item_path(root, v, "$mesh", path))
                    m.name, m.color = str(v.get("name", m.name)), tuple(v.get("color", m.color))
                    return m
                if "$labels" in v:
                    lab = read_labels(_item_path(root, v, "$labels", path), table=LabelTable.from_list(v["table"]))
                    lab.name, lab.provenance = str(v.get("name", lab.name)), dict(v.get("provenance") or {})
                    return lab
                if "$image" in v:
                    img = read_image(_item_path(root, v, "$image", path))
                    img.name, img.modality = str(v.get("name", img.name)), str(v.get("modality", img.modality))
                    img.metadata.update(v.get("metadata") or {})
                    return img
                if "$array" in v:
                    try:
                        return arrays[str(v["$array"])]
                    except KeyError:
                        raise InputError(f"the saved prediction lacks its array {v['$array']!r}", path) from None
                return {k: dec(x) for k, x in v.items()}
            if isinstance(v, list):
                return [dec(x) for x in v]
            return v

        pred = cls(str(doc.get("name", root.name)), str(doc.get("predictor", "")), dec(doc["result"]),
                   dict(doc.get("settings") or {}), dict(doc.get("provenance") or {}),
                   [str(u) for u in doc.get("unsaved") or []], source=root)
        pred._exported = dict(doc.get("exported") or {})
        return pred


def _rel(v: Any, root: Path) -> Any:
    """Paths written by an export, relative to the prediction folder."""
    if isinstance(v, dict):
        return {str(k): _rel(x, root) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_rel(x, root) for x in v]
    if isinstance(v, (str, Path)):
        try:
            return Path(v).resolve().relative_to(root.resolve()).as_posix()
        except ValueError:
            return str(v)
    return v
