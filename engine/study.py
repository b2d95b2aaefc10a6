"""The study: the case a user works on, saved as a folder with a JSON manifest.

Layout of a study folder (all paths in the manifest are relative to it)::

    study.json            manifest: name, items, provenance
    images/NAME.nii.gz    scalar volumes (NIfTI, LPS geometry kept exactly)
    labels/NAME.nii.gz    label maps (uint8) with their label table in the manifest
    meshes/NAME.ply       meshes in LPS mm
    dxa/soft.nii.gz, dxa/bone.nii.gz   a DXA scan (2-D images as one-slice NIfTI)
    fits/NAME/            fitted bodies (:class:`engine.fitting.store.BodyFitResult`: fit.json,
                          fit.npz, metrics.json, body.ply, result.json)
    predictions/NAME/     predictors' results (:class:`engine.prediction.Prediction`:
                          prediction.json with settings and provenance, meshes/, export/...)

Extra files (a DICOM series, ground truth) may live beside them and be listed under
``"files"`` for reference. A save is atomic as a whole (:meth:`Study.save`): the new version
goes to a hidden ``.intus-save-*`` folder, the manifest switches to it, then to the final names.
"""
from __future__ import annotations

import errno
import json
import logging
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .atomic import new_file_mode, write_text_atomic
from .dxa import DxaScan
from .errors import InputError
from .image import Image
from .labels import LabelMap, LabelTable
from .manifest import json_default, read_json  # noqa: F401  (json_default: public here too)
from .manifest import item_path as _item_path
from .manifest import slug as _slug
from .mesh import Mesh

if TYPE_CHECKING:
    from .fitting.store import BodyFitResult
    from .prediction import Prediction

log = logging.getLogger(__name__)

MANIFEST = "study.json"
FORMAT_VERSION = 1


@dataclass
class Study:
    """Scans, label maps, meshes, a DXA scan and fitted bodies of one subject, with provenance.

    ``fits``: :class:`~engine.fitting.store.BodyFitResult` objects (loading a study with fits
    imports torch). ``predictions``: :class:`~engine.prediction.Prediction` objects.
    """

    name: str = "study"
    images: list[Image] = field(default_factory=list)
    labels: list[LabelMap] = field(default_factory=list)
    meshes: list[Mesh] = field(default_factory=list)
    dxa: DxaScan | None = None
    fits: list[BodyFitResult] = field(default_factory=list)
    predictions: list[Prediction] = field(default_factory=list)
    files: dict[str, str] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)
    #: how the app showed the study (layer order, visibility, opacity, window/level...):
    #: JSON kept verbatim in the manifest, never read by the engine
    view: dict[str, Any] = field(default_factory=dict)
    root: Path | None = None
    warnings: list[str] = field(default_factory=list)
    #: rulers, angles and landmark points (:class:`engine.measurements.Measurement`, LPS mm),
    #: saved in the manifest's ``"measurements"`` list
    measurements: list = field(default_factory=list)

    @property
    def is_empty(self) -> bool:
        return not (self.images or self.labels or self.meshes or self.dxa or self.fits or self.predictions)

    # -- persistence -------------------------------------------------------------------
    def save(self, folder: str | Path) -> Path:
        """Write every item and the manifest into ``folder``; returns the manifest path.

        Each item gets its own file, named after it (sanitised; names equal up to case after
        that get ``_2``, ``_3``...). The save is atomic as a whole: the new version is written
        into a hidden staging folder beside the old one, the manifest switches to it with one
        atomic rename, the files are then put in place (hard links, else copies) and the
        manifest switched again; files of the previous version are deleted last. A failure
        before the first switch leaves the previous study as it was; a crash after it leaves
        the new one, loadable from the staging folder until the next save tidies up.

        Raises :class:`InputError` naming the folder when it cannot be written (read-only,
        disk full, ...).
        """
        root = Path(folder)
        try:
            root.mkdir(parents=True, exist_ok=True)
            stage = Path(tempfile.mkdtemp(prefix=STAGE_PREFIX, dir=root))
            os.chmod(stage, new_file_mode(directory=True))
        except OSError as e:
            raise _save_error(e, root) from e
        old = _previous_items(root)
        try:
            items, placed = self._write_items(stage)
            manifest = self._manifest(items)
            write_text_atomic(root / MANIFEST, _dumps(_rebase(manifest, stage.name)))  # switch 1
        except BaseException as e:
            shutil.rmtree(stage, ignore_errors=True)
            if isinstance(e, OSError):
                raise _save_error(e, root) from e
            raise
        live = stage
        try:  # the new version is live in the staging folder: move it to its final names
            for rel in placed:
                _place(stage / rel, root / rel)
            write_text_atomic(root / MANIFEST, _dumps(manifest))  # switch 2
            live = None
        except OSError as e:  # still consistent: the manifest names the staged files
            log.warning("study saved in %s, but its files could not be moved to their final names (%s); "
                        "the next save tidies up", stage, e)
        keep = set(placed) | {_norm(v) for v in self.files.values() if isinstance(v, str)}
        for rel in old - keep:  # the previous version's files, unreferenced since switch 1
            _remove(root, rel, keep)
        for p in root.glob(STAGE_PREFIX + "*"):  # this save's and crashed saves' staging
            if p != live:
                shutil.rmtree(p, ignore_errors=True)
        self.root = root
        for pred, it in zip(self.predictions, manifest["items"]["predictions"]):
            pred.source = root / it["path"]
        return root / MANIFEST

    def _write_items(self, stage: Path) -> tuple[dict[str, Any], list[str]]:
        """Write every item under ``stage``; (manifest items, relative paths written)."""
        from .io.mesh import write_mesh
        from .io.nifti import write_image, write_labels

        reserved = {_norm(v).lower() for v in self.files.values() if isinstance(v, str)}
        used: set[str] = set()

        def unique(folder: str, name: str, suffix: str) -> str:
            base, n = _slug(name), 2
            stem = base
            while f"{folder}/{stem}{suffix}".lower() in used | reserved:
                stem, n = f"{base}_{n}", n + 1
            rel = f"{folder}/{stem}{suffix}"
            used.add(rel.lower())
            return rel

        items: dict[str, Any] = {"images": [], "labels": [], "meshes": [], "dxa": None, "fits": [],
                                 "predictions": []}
        placed: list[str] = []
        for img in self.images:
            rel = unique("images", img.name, ".nii.gz")
            write_image(img, stage / rel)
            items["images"].append({"name": img.name, "path": rel, "modality": img.modality,
                                    "metadata": img.metadata})
            placed.append(rel)
        for lab in self.labels:
            rel = unique("labels", lab.name, ".nii.gz")
            write_labels(lab, stage / rel)
            items["labels"].append({"name": lab.name, "path": rel, "table": lab.table.to_list(),
                                    "provenance": lab.provenance})
            placed.append(rel)
        for m in self.meshes:
            rel = unique("meshes", m.name, ".ply")
            write_mesh(m, stage / rel)
            items["meshes"].append({"name": m.name, "path": rel, "color": list(m.color)})
            placed.append(rel)
        if self.dxa is not None:
            write_image(self.dxa.soft, stage / "dxa/soft.nii.gz")
            write_image(self.dxa.bone, stage / "dxa/bone.nii.gz")
            items["dxa"] = {"soft": "dxa/soft.nii.gz", "bone": "dxa/bone.nii.gz", "sex": self.dxa.sex,
                            "height_m": self.dxa.height_m, "weight_kg": self.dxa.weight_kg,
                            "metadata": self.dxa.metadata}
            placed += ["dxa/soft.nii.gz", "dxa/bone.nii.gz"]
        for fit in self.fits:
            rel = unique("fits", fit.name, "")
            fit.save(stage / rel)
            items["fits"].append({"name": fit.name, "path": rel, "kind": fit.kind, "metrics": fit.metrics})
            placed.append(rel)
        for pred in self.predictions:
            rel = unique("predictions", pred.name, "")
            pred.save(stage / rel)
            items["predictions"].append({"name": pred.name, "path": rel, "predictor": pred.predictor})
            placed.append(rel)
        return items, placed

    def _manifest(self, items: dict[str, Any]) -> dict[str, Any]:
        return {
            "format": "intus-study",
            "version": FORMAT_VERSION,
            "name": self.name,
            "saved": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "items": items,
            "files": self.files,
            "provenance": self.provenance,
            "view": self.view,
            "measurements": _measurements_to_manifest(self.measurements),
        }

    @classmethod
    def load(cls, folder: str | Path) -> "Study":
        """Read a study folder written by :meth:`save`.

        Raises :class:`InputError` naming the manifest for a manifest that is not valid
        JSON of the expected shape, or whose item paths leave the study folder, and the
        readers' typed errors for item files that are missing or damaged.
        """
        from .io.limits import typed_read_errors

        root = Path(folder)
        path = root / MANIFEST if root.is_dir() else root
        with typed_read_errors(path, "study"):
            return cls._load(path)

    @classmethod
    def _load(cls, path: Path) -> "Study":
        from .io.limits import nonregular_reason
        from .io.mesh import read_mesh
        from .io.nifti import read_image, read_labels

        root = path.parent
        why = nonregular_reason(path)
        if why == "missing":
            raise InputError("no study.json manifest here", root)
        if why is not None:
            raise InputError(f"study manifest cannot be opened: {why}", path)
        manifest = read_json(path, "no study.json manifest here", "study manifest")
        if not isinstance(manifest, dict) or manifest.get("format") != "intus-study":
            raise InputError("not an Intus study manifest", path)
        items = _manifest_dict(manifest, "items", path)
        for key in ("images", "labels", "meshes", "fits", "predictions"):
            if not isinstance(items.get(key) or [], list) or not all(
                    isinstance(it, dict) for it in items.get(key) or []):
                raise InputError(f"study manifest: 'items.{key}' must be a list of objects", path)
        st = cls(name=str(manifest.get("name", root.name)), root=root,
                 files=_manifest_dict(manifest, "files", path),
                 provenance=_manifest_dict(manifest, "provenance", path),
                 view=_manifest_dict(manifest, "view", path))
        if manifest.get("measurements"):
            from .measurements import from_manifest

            st.measurements = from_manifest(manifest["measurements"], path)
        for it in items.get("images") or []:
            img = read_image(_item_path(root, it, "path", path))
            img.name, img.modality = str(it.get("name", img.name)), str(it.get("modality", img.modality))
            img.metadata.update(it.get("metadata", {}))
            st.images.append(img)
        for it in items.get("labels") or []:
            table = LabelTable.from_list(it["table"])
            lab = read_labels(_item_path(root, it, "path", path), table=table)
            lab.name, lab.provenance = str(it.get("name", lab.name)), it.get("provenance", {})
            st.labels.append(lab)
        for it in items.get("meshes") or []:
            m = read_mesh(_item_path(root, it, "path", path))
            m.name, m.color = str(it.get("name", m.name)), tuple(it.get("color", m.color))
            st.meshes.append(m)
        d = items.get("dxa")
        if d:
            if not isinstance(d, dict):
                raise InputError("study manifest: 'items.dxa' must be an object", path)
            soft = read_image(_item_path(root, d, "soft", path))
            bone = read_image(_item_path(root, d, "bone", path))
            soft.name, bone.name = "DXA soft tissue", "DXA bone"
            st.dxa = DxaScan(soft, bone, sex=d.get("sex"), height_m=d.get("height_m"),
                             weight_kg=d.get("weight_kg"), metadata=d.get("metadata", {}))
        if items.get("fits"):
            from .fitting.store import BodyFitResult

            for it in items["fits"]:
                fit = BodyFitResult.load(_item_path(root, it, "path", path))
                fit.name = it.get("name", fit.name)
                st.fits.append(fit)
        if items.get("predictions"):
            from .prediction import Prediction

            for it in items["predictions"]:
                pred = Prediction.load(_item_path(root, it, "path", path))
                pred.name = str(it.get("name", pred.name))
                st.predictions.append(pred)
        return st






def _measurements_to_manifest(ms: list) -> list:
    if not ms:
        return []
    from .measurements import to_manifest

    return to_manifest(ms)


def _manifest_dict(manifest: dict, key: str, path: Path) -> dict:
    value = manifest.get(key)
    value = {} if value is None else value
    if not isinstance(value, dict):
        raise InputError(f"study manifest: {key!r} must be an object", path)
    return value




#: hidden folder a save writes its new version into (:meth:`Study.save`)
STAGE_PREFIX = ".intus-save-"
#: where items live: only paths under these are ever deleted as superseded
_ITEM_DIRS = ("images", "labels", "meshes", "dxa", "fits", "predictions")


def _dumps(manifest: dict[str, Any]) -> str:
    return json.dumps(manifest, indent=2, default=json_default)


def _norm(rel: str) -> str:
    return os.path.normpath(rel).replace(os.sep, "/")


def _rebase(manifest: dict[str, Any], prefix: str) -> dict[str, Any]:
    """The manifest with every item path under ``prefix/`` (the staging folder)."""
    items = json.loads(_dumps(manifest["items"]))
    for key in ("images", "labels", "meshes", "fits", "predictions"):
        for it in items.get(key) or []:
            it["path"] = f"{prefix}/{it['path']}"
    if items["dxa"]:
        for k in ("soft", "bone"):
            items["dxa"][k] = f"{prefix}/{items['dxa'][k]}"
    return {**manifest, "items": items}


def _previous_items(root: Path) -> set[str]:
    """Relative paths of the items the study now in ``root`` names (none if unreadable)."""
    try:
        manifest = json.loads((root / MANIFEST).read_text(encoding="utf-8"))
        items = manifest["items"]
        rels = [it["path"] for k in ("images", "labels", "meshes", "fits", "predictions") for it in items.get(k) or []]
        if items.get("dxa"):
            rels += [items["dxa"]["soft"], items["dxa"]["bone"]]
    except (OSError, ValueError, KeyError, TypeError, AttributeError, RecursionError):
        return set()
    out = {_norm(r) for r in rels if isinstance(r, str)}
    # a save that crashed after its first switch names its staging folder: its final names too
    return out | {r.split("/", 1)[1] for r in out if r.startswith(STAGE_PREFIX) and "/" in r}


def _remove(root: Path, rel: str, keep: set[str]) -> None:
    """Delete a superseded item file or folder: only inside the item folders, never a
    ``files`` entry or what holds one, never through a link out of the study."""
    parts = rel.split("/")
    if os.path.isabs(rel) or ".." in parts or parts[0] not in _ITEM_DIRS or len(parts) < 2:
        return
    if any(k == rel or k.startswith(rel + "/") or rel.startswith(k + "/") for k in keep):
        return
    p = root / rel
    try:
        if p.is_symlink() or p.is_file():
            p.unlink()
        elif p.is_dir():
            shutil.rmtree(p)
    except OSError as e:
        log.warning("could not delete the superseded %s: %s", p, e)


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:  # no hard links on this file system (FAT, some network shares)
        shutil.copy2(src, dst)


def _place(src: Path, dst: Path) -> None:
    """Put the staged file or folder ``src`` at ``dst`` (its previous content is unreferenced)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    if src.is_dir():
        tmp = Path(tempfile.mkdtemp(prefix=f".{dst.name}.new-", dir=dst.parent))
        os.chmod(tmp, new_file_mode(directory=True))
        shutil.copytree(src, tmp, copy_function=_link_or_copy, dirs_exist_ok=True)
        if dst.is_dir() and not dst.is_symlink():
            shutil.rmtree(dst)
        elif dst.exists() or dst.is_symlink():
            dst.unlink()
        os.replace(tmp, dst)
        return
    fd, tmp_name = tempfile.mkstemp(prefix=f".{dst.name}.new-", dir=dst.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        tmp.unlink()
        _link_or_copy(src, tmp)
        if dst.is_dir() and not dst.is_symlink():
            shutil.rmtree(dst)
        os.replace(tmp, dst)
    finally:
        if tmp.exists() or tmp.is_symlink():
            tmp.unlink()


def _save_error(e: OSError, root: Path) -> InputError:
    """The typed error of a failed save, naming the folder and what the user can do."""
    if e.errno in (errno.EACCES, errno.EPERM, errno.EROFS) or isinstance(e, PermissionError):
        why = "the folder is read-only or not writable by you; choose another folder"
    elif e.errno in (errno.ENOSPC, errno.EDQUOT):
        why = "the disk is full; free some space or choose another disk"
    elif e.errno in (errno.ENOTDIR, errno.EEXIST):
        why = "the path is a file, not a folder"
    else:
        why = e.strerror or str(e)
    return InputError(f"cannot save the study here: {why} (the previous version, if any, is kept)", root)


def is_study_folder(path: str | Path) -> bool:
    p = Path(path)
    return (p / MANIFEST).is_file() if p.is_dir() else p.name == MANIFEST




