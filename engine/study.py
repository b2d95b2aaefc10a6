"""The study: the case a user works on, saved as a folder with a JSON manifest.

Layout of a study folder (all paths in the manifest are relative to it)::

    study.json            manifest: name, items, provenance
    images/NAME.nii.gz    scalar volumes (NIfTI, LPS geometry kept exactly)
    labels/NAME.nii.gz    label maps (uint8) with their label table in the manifest
    meshes/NAME.ply       meshes in LPS mm
    dxa/soft.nii.gz, dxa/bone.nii.gz   a DXA scan (2-D images as one-slice NIfTI)
    fits/NAME/            fitted bodies (:class:`engine.fitting.store.BodyFitResult`: fit.json,
                          fit.npz, metrics.json, body.ply, result.json)

Extra files (a DICOM series, ground truth) may live beside them and be listed under
``"files"`` for reference. Saving is atomic per file, manifest last.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .atomic import write_text_atomic
from .dxa import DxaScan
from .errors import InputError
from .image import Image
from .labels import LabelMap, LabelTable
from .mesh import Mesh

if TYPE_CHECKING:
    from .fitting.store import BodyFitResult

log = logging.getLogger(__name__)

MANIFEST = "study.json"
FORMAT_VERSION = 1


@dataclass
class Study:
    """Scans, label maps, meshes, a DXA scan and fitted bodies of one subject, with provenance.

    ``fits``: :class:`~engine.fitting.store.BodyFitResult` objects (loading a study with fits
    imports torch).
    """

    name: str = "study"
    images: list[Image] = field(default_factory=list)
    labels: list[LabelMap] = field(default_factory=list)
    meshes: list[Mesh] = field(default_factory=list)
    dxa: DxaScan | None = None
    fits: list[BodyFitResult] = field(default_factory=list)
    files: dict[str, str] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)
    root: Path | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def is_empty(self) -> bool:
        return not (self.images or self.labels or self.meshes or self.dxa or self.fits)

    # -- persistence -------------------------------------------------------------------
    def save(self, folder: str | Path) -> Path:
        """Write every item and the manifest into ``folder``; returns the manifest path."""
        from .io.mesh import write_mesh
        from .io.nifti import write_image, write_labels

        root = Path(folder)
        root.mkdir(parents=True, exist_ok=True)
        items: dict[str, Any] = {"images": [], "labels": [], "meshes": [], "dxa": None, "fits": []}
        for img in self.images:
            rel = f"images/{_slug(img.name)}.nii.gz"
            write_image(img, root / rel)
            items["images"].append({"name": img.name, "path": rel, "modality": img.modality,
                                    "metadata": img.metadata})
        for lab in self.labels:
            rel = f"labels/{_slug(lab.name)}.nii.gz"
            write_labels(lab, root / rel)
            items["labels"].append({"name": lab.name, "path": rel, "table": lab.table.to_list(),
                                    "provenance": lab.provenance})
        for m in self.meshes:
            rel = f"meshes/{_slug(m.name)}.ply"
            write_mesh(m, root / rel)
            items["meshes"].append({"name": m.name, "path": rel, "color": list(m.color)})
        if self.dxa is not None:
            write_image(self.dxa.soft, root / "dxa/soft.nii.gz")
            write_image(self.dxa.bone, root / "dxa/bone.nii.gz")
            items["dxa"] = {"soft": "dxa/soft.nii.gz", "bone": "dxa/bone.nii.gz", "sex": self.dxa.sex,
                            "height_m": self.dxa.height_m, "weight_kg": self.dxa.weight_kg,
                            "metadata": self.dxa.metadata}
        used: set[str] = set()
        for fit in self.fits:
            slug, n = _slug(fit.name), 2
            rel = f"fits/{slug}"
            while rel in used:
                rel, n = f"fits/{slug}_{n}", n + 1
            used.add(rel)
            fit.save(root / rel)
            items["fits"].append({"name": fit.name, "path": rel, "kind": fit.kind, "metrics": fit.metrics})
        manifest = {
            "format": "intus-study",
            "version": FORMAT_VERSION,
            "name": self.name,
            "saved": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "items": items,
            "files": self.files,
            "provenance": self.provenance,
        }
        path = root / MANIFEST
        write_text_atomic(path, json.dumps(manifest, indent=2, default=json_default))
        self.root = root
        return path

    @classmethod
    def load(cls, folder: str | Path) -> "Study":
        """Read a study folder written by :meth:`save`."""
        from .io.mesh import read_mesh
        from .io.nifti import read_image, read_labels

        root = Path(folder)
        path = root / MANIFEST if root.is_dir() else root
        root = path.parent
        try:
            manifest = json.loads(path.read_text())
        except FileNotFoundError:
            raise InputError("no study.json manifest here", root) from None
        except (OSError, ValueError) as e:
            raise InputError(f"study manifest is unreadable: {e}", path) from e
        if manifest.get("format") != "intus-study":
            raise InputError("not an Intus study manifest", path)
        items = manifest.get("items", {})
        st = cls(name=manifest.get("name", root.name), root=root,
                 files=manifest.get("files", {}), provenance=manifest.get("provenance", {}))
        for it in items.get("images", []):
            img = read_image(root / it["path"])
            img.name, img.modality = it["name"], it.get("modality", img.modality)
            img.metadata.update(it.get("metadata", {}))
            st.images.append(img)
        for it in items.get("labels", []):
            table = LabelTable.from_list(it["table"])
            lab = read_labels(root / it["path"], table=table)
            lab.name, lab.provenance = it["name"], it.get("provenance", {})
            st.labels.append(lab)
        for it in items.get("meshes", []):
            m = read_mesh(root / it["path"])
            m.name, m.color = it["name"], tuple(it.get("color", m.color))
            st.meshes.append(m)
        d = items.get("dxa")
        if d:
            soft, bone = read_image(root / d["soft"]), read_image(root / d["bone"])
            soft.name, bone.name = "DXA soft tissue", "DXA bone"
            st.dxa = DxaScan(soft, bone, sex=d.get("sex"), height_m=d.get("height_m"),
                             weight_kg=d.get("weight_kg"), metadata=d.get("metadata", {}))
        if items.get("fits"):
            from .fitting.store import BodyFitResult

            for it in items["fits"]:
                fit = BodyFitResult.load(root / it["path"])
                fit.name = it.get("name", fit.name)
                st.fits.append(fit)
        return st


def is_study_folder(path: str | Path) -> bool:
    p = Path(path)
    return (p / MANIFEST).is_file() if p.is_dir() else p.name == MANIFEST


def _slug(name: str) -> str:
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
