"""What a HIT prediction gives beyond its label map: the uncertainty overlay and the exports.

* :func:`uncertainty_image`: per voxel ``1 - (p_first - p_second)`` of the two likeliest
  classes (0 = sure, 1 = a tie; :meth:`TissuePrediction.uncertainty`) as a float32
  :class:`~intus.engine.image.Image` on the prediction's grid;
* :func:`uncertainty_overlay`: the same in graded steps as a label map (0 = sure enough,
  transparent; then one label per step of :data:`UNCERTAINTY_LEVELS`, yellow to red), drawn
  over the MRI as an overlay where the prediction is unsure;
* :func:`write_probabilities`: one NIfTI per class (float32 probabilities on the grid) and
  the uncertainty; :func:`write_volumes`: the tissue volumes (L) and body fractions as JSON
  and CSV; :func:`write_products`: all of them into a folder.

All files are written atomically; geometry world LPS mm as everywhere.
"""
from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..image import Image
from ..labels import Label, LabelMap, LabelTable

#: lower bounds of the overlay's steps (uncertainty 0..1); below the first: not drawn
UNCERTAINTY_LEVELS = (0.2, 0.4, 0.6, 0.8)
#: the steps' colours, yellow (a little unsure) to red (a tie)
UNCERTAINTY_COLORS = ((255, 240, 60), (255, 170, 30), (245, 90, 20), (200, 0, 0))


def uncertainty(probabilities: NDArray) -> NDArray[np.float32]:
    """``1 - (p_first - p_second)`` over axis 0 of ``(K, ...)`` probabilities."""
    p = np.asarray(probabilities, dtype=np.float32)
    if p.shape[0] < 2:
        return np.zeros(p.shape[1:], np.float32)
    top2 = np.partition(p, p.shape[0] - 2, axis=0)[-2:]
    return (1.0 - (top2[1] - top2[0])).astype(np.float32)


def uncertainty_image(pred: Any, name: str = "HIT uncertainty") -> Image:
    """The prediction's uncertainty (0 sure .. 1 tie) as a float32 image on its grid."""
    return Image(uncertainty(pred.probabilities), pred.geometry, name=name, modality="",
                 metadata={"units": "1 - (p_first - p_second)", "range": [0.0, 1.0],
                           "display": {"colormap": "hot", "opacity": 0.5}})


def uncertainty_overlay(pred: Any, levels: tuple[float, ...] = UNCERTAINTY_LEVELS,
                        name: str = "HIT uncertainty") -> LabelMap:
    """The uncertainty in steps: label ``s`` (1..len(levels)) where ``levels[s-1] <= u``
    (below ``levels[0]``: 0, transparent). Its table names each step by its range."""
    u = uncertainty(pred.probabilities)
    steps = np.searchsorted(np.asarray(levels, np.float32), u, side="right").astype(np.uint8)
    bounds = list(levels) + [1.0]
    table = LabelTable([Label(s + 1, f"uncertainty {bounds[s]:.1f}-{bounds[s + 1]:.1f}",
                              UNCERTAINTY_COLORS[min(s, len(UNCERTAINTY_COLORS) - 1)])
                        for s in range(len(levels))])
    return LabelMap(steps, pred.geometry, table, name=name,
                    provenance={"method": "HIT uncertainty: 1 - (p_first - p_second) in steps",
                                "levels": list(levels), "overlay": True})


def volume_rows(pred: Any) -> list[dict[str, Any]]:
    """One row per body class: ``tissue``, ``volume_l``, ``fraction`` (of the body volume)."""
    return [{"tissue": name, "volume_l": float(pred.volumes_l.get(name, 0.0)),
             "fraction": float(pred.fractions.get(name, 0.0))}
            for name in pred.classes if name in pred.volumes_l]


def volumes_csv(pred: Any) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, ["tissue", "volume_l", "fraction"], lineterminator="\n")
    w.writeheader()
    for r in volume_rows(pred):
        w.writerow({"tissue": r["tissue"], "volume_l": f"{r['volume_l']:.4f}", "fraction": f"{r['fraction']:.4f}"})
    return buf.getvalue()


def write_volumes(pred: Any, folder: str | Path, stem: str = "volumes") -> list[Path]:
    """``stem.json`` ({"tissues": rows, "body_l", "grid"}) and ``stem.csv`` in ``folder``."""
    from ..atomic import write_text_atomic

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rows = volume_rows(pred)
    g = pred.geometry
    doc = {"tissues": rows, "body_l": float(sum(r["volume_l"] for r in rows)), "units": {"volume": "L",
           "fraction": "of the body volume (all classes but E)"},
           "grid": {"shape_zyx": list(pred.labels.shape), "spacing_mm": [float(s) for s in g.spacing]}}
    out = [folder / f"{stem}.json", folder / f"{stem}.csv"]
    write_text_atomic(out[0], json.dumps(doc, indent=2) + "\n")
    write_text_atomic(out[1], volumes_csv(pred))
    return out


def write_probabilities(pred: Any, folder: str | Path, prefix: str = "probability") -> list[Path]:
    """``{prefix}_{class}.nii.gz`` per class (float32 0..1 on the prediction's grid) and
    ``uncertainty.nii.gz`` in ``folder``."""
    from ..io.nifti import write_image

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for k, name in enumerate(pred.classes):
        p = folder / f"{prefix}_{name}.nii.gz"
        write_image(Image(pred.probabilities[k], pred.geometry, name=f"HIT p({name})",
                          metadata={"units": "probability"}), p)
        out.append(p)
    p = folder / "uncertainty.nii.gz"
    write_image(uncertainty_image(pred), p)
    return out + [p]


def write_products(pred: Any, folder: str | Path) -> dict[str, list[Path]]:
    """Probability maps, uncertainty and volumes of ``pred`` into ``folder``."""
    return {"probabilities": write_probabilities(pred, folder), "volumes": write_volumes(pred, folder)}


def extras(pred: Any, dxa: Any = None, dxa_labels: LabelMap | None = None) -> dict[str, Any]:
    """The extra outputs a HIT predictor returns beside its label map and meshes, as layers
    the workbench shows (:func:`app.model.layers.layers_from_result`): ``"uncertainty"``
    (:func:`uncertainty_overlay`, over the MRI) and, with a ``dxa`` scan, ``"dxa_thickness"``
    (:func:`engine.hit.thickness.thickness_images` of ``dxa_labels``, default the
    prediction's own labels: pass the prediction for the DXA-fitted body when the scan's
    body lay otherwise), one heat map per tissue over the DXA."""
    out: dict[str, Any] = {"uncertainty": uncertainty_overlay(pred)}
    if dxa is not None:
        from .thickness import thickness_images

        classes = {name: k for k, name in enumerate(pred.classes) if k}
        out["dxa_thickness"] = thickness_images(dxa_labels if dxa_labels is not None else pred.labels, dxa,
                                                classes)
    return out
