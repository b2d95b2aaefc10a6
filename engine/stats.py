"""Per-label statistics of a label map: voxel count, volume (ml) or area (cm²), share of the
body, and intensity mean / SD in an image on the same grid.

Definitions (documented for the statistics panel and ``intus segment --json``):

* ``voxels``: number of voxels holding the label value.
* ``volume_ml`` (3-D maps): ``voxels * prod(spacing) / 1000`` (spacing in mm; 1 ml = 1000 mm³).
* ``area_cm2`` (2-D maps, shape ``(1, ny, nx)``, e.g. DXA masks): ``voxels * sx * sy / 100``.
* ``percent_body``: 100 x voxels / body voxels, where the body is every non-zero voxel
  except those whose value is listed in ``non_body`` (e.g. a "lungs" or "outside" label).
  A label listed in ``non_body`` gets ``None``.
* ``mean`` / ``sd``: mean and population standard deviation (ddof = 0) of the image values
  over the label's voxels (two-pass, float64); ``None`` without an image or for an empty
  label.

The optional total row (``value`` None, name "Body (all labels)") sums the body labels.
"""
from __future__ import annotations

import csv
import io
from dataclasses import asdict, dataclass, fields
from typing import Iterable, Sequence

import numpy as np
from numpy.typing import NDArray

from .errors import InputError
from .image import Image
from .labels import LabelMap


@dataclass(frozen=True)
class LabelStats:
    """Statistics of one label (see the module docstring for the definitions)."""

    value: int | None
    name: str
    voxels: int
    volume_ml: float | None
    area_cm2: float | None
    percent_body: float | None
    mean: float | None
    sd: float | None


def label_stats(labels: LabelMap, image: Image | NDArray | None = None, *,
                values: Sequence[int] | None = None, non_body: Iterable[int] = (),
                include_empty: bool = False, total: bool = False) -> list[LabelStats]:
    """Statistics per label of ``labels``.

    ``values``: the labels to report (default: the table's labels, plus any value present
    but not listed); ``include_empty``: keep table labels with no voxels; ``image``: an
    :class:`Image` (or array) on the same grid for mean / SD (of a colour image: its
    luminance, :func:`engine.image.luminance`); ``total``: append a row for
    the whole body.
    """
    arr = labels.array
    counts = np.bincount(arr.ravel(), minlength=256).astype(np.int64)
    img = None
    if image is not None:
        img = image.array if isinstance(image, Image) else np.asarray(image)
        if isinstance(image, Image) and image.rgb:  # a colour image: mean / SD of its luminance
            from .image import luminance

            img = luminance(img)
        if img.ndim == 2:
            img = img[None]
        if img.shape != arr.shape:
            raise InputError(f"image shape {img.shape} differs from label map {labels.name!r} shape {arr.shape}")
        if isinstance(image, Image) and not image.geometry.isclose(labels.geometry, tol=1e-3):
            raise InputError(f"image {image.name!r} lies on another grid than label map {labels.name!r}")
    is_2d = arr.shape[0] == 1
    sp = labels.geometry.spacing
    unit = float(sp[0] * sp[1]) / 100.0 if is_2d else float(np.prod(sp)) / 1000.0
    non_body_set = {int(v) for v in non_body}
    body_vals = [v for v in range(1, 256) if v not in non_body_set]
    body = int(counts[body_vals].sum())

    means = sds = sq = None
    if img is not None:
        sums = np.zeros(256)
        for sl in _chunks(arr.shape):
            sums += np.bincount(arr[sl].ravel(), weights=img[sl].ravel().astype(np.float64), minlength=256)
        with np.errstate(invalid="ignore", divide="ignore"):
            means = sums / counts
        sq = np.zeros(256)
        for sl in _chunks(arr.shape):
            lab_c = arr[sl].ravel()
            dev = img[sl].ravel().astype(np.float64) - means[lab_c]
            sq += np.bincount(lab_c, weights=dev * dev, minlength=256)
        with np.errstate(invalid="ignore", divide="ignore"):
            sds = np.sqrt(sq / counts)

    if values is None:
        listed = [lab.value for lab in labels.table]
        extra = [v for v in range(1, 256) if counts[v] and v not in listed]
        chosen = [v for v in listed if include_empty or counts[v]] + extra
    else:
        chosen = [int(v) for v in values]

    rows: list[LabelStats] = []
    for v in chosen:
        if not 1 <= v <= 255:
            raise InputError(f"label value {v} is outside 1..255")
        lab = labels.table.by_value(v)
        n = int(counts[v])
        size = n * unit
        rows.append(LabelStats(
            value=v,
            name=lab.name if lab else f"label {v}",
            voxels=n,
            volume_ml=None if is_2d else size,
            area_cm2=size if is_2d else None,
            percent_body=None if v in non_body_set else (100.0 * n / body if body else 0.0),
            mean=float(means[v]) if means is not None and n else None,
            sd=float(sds[v]) if sds is not None and n else None,
        ))
    if total:
        mean_t = sd_t = None
        if means is not None and sq is not None and body:
            bv = np.array([v for v in body_vals if counts[v]], dtype=int)
            mean_t = float((means[bv] * counts[bv]).sum() / body)
            # pooled variance: within-label sums of squares plus between-label spread
            sd_t = float(np.sqrt((sq[bv].sum() + (counts[bv] * (means[bv] - mean_t) ** 2).sum()) / body))
        rows.append(LabelStats(None, "Body (all labels)", body, None if is_2d else body * unit,
                               body * unit if is_2d else None, 100.0 if body else 0.0, mean_t, sd_t))
    return rows


def _chunks(shape: tuple[int, ...], voxels: int = 1 << 22):
    """Slabs of whole slices along axis 0 holding about ``voxels`` voxels each."""
    per = max(1, voxels // max(1, int(np.prod(shape[1:]))))
    for k in range(0, shape[0], per):
        yield (slice(k, min(k + per, shape[0])),)


def to_csv(rows: Sequence[LabelStats], *, digits: int = 4) -> str:
    """Rows as CSV text (header line first; empty cells for missing values)."""
    buf = io.StringIO()
    names = [f.name for f in fields(LabelStats)]
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(names)
    for r in rows:
        d = asdict(r)
        out = []
        for k in names:
            x = d[k]
            if x is None:
                out.append("")
            elif isinstance(x, float):
                out.append(f"{x:.{digits}f}")
            else:
                out.append(str(x))
        w.writerow(out)
    return buf.getvalue()


def to_dicts(rows: Sequence[LabelStats]) -> list[dict]:
    """Rows as JSON-able dicts (for ``--json`` output)."""
    return [asdict(r) for r in rows]


@dataclass(frozen=True)
class LabelAgreement:
    """How one label of a label map agrees with a reference map: ``dice`` = 2 |A ∩ B| /
    (|A| + |B|) (None when the label is in neither), volumes (ml; cm² for 2-D maps, as in
    :class:`LabelStats`) here and in the reference, ``difference_ml`` = here - reference and
    ``difference_percent`` = 100 x difference / reference (None for an empty reference)."""

    value: int
    name: str
    dice: float | None
    volume_ml: float
    reference_ml: float
    difference_ml: float
    difference_percent: float | None


def compare_labels(labels: LabelMap, reference: LabelMap, values: Sequence[int] | None = None
                   ) -> tuple[list[LabelAgreement], str]:
    """Per-label Dice and volumes of ``labels`` against ``reference`` (matched by label value,
    e.g. a predicted tissue map and a segmentation, both ``LabelTable.named("tissues")``).
    ``reference`` is laid onto ``labels``' grid first (:func:`engine.resample.labelmap_on_grid`:
    exactly when the grids share voxel centres, else nearest neighbour). ``values``: the
    labels to compare (default: those of ``labels``' table, else every value present in
    either). Returns (rows, how the reference was laid on the grid)."""
    from .resample import labelmap_on_grid

    ref, how = labelmap_on_grid(reference, labels.geometry, labels.shape)
    a, b = labels.array, ref.array
    ca = np.bincount(a.ravel(), minlength=256).astype(np.int64)
    cb = np.bincount(b.ravel(), minlength=256).astype(np.int64)
    both = np.bincount(a.ravel()[a.ravel() == b.ravel()], minlength=256).astype(np.int64)
    if values is None:
        values = [lab.value for lab in labels.table] or [v for v in range(1, 256) if ca[v] or cb[v]]
    sp = labels.geometry.spacing
    unit = float(sp[0] * sp[1]) / 100.0 if a.shape[0] == 1 else float(np.prod(sp)) / 1000.0
    rows = []
    for v in values:
        v = int(v)
        lab = labels.table.by_value(v) or reference.table.by_value(v)
        n = int(ca[v] + cb[v])
        diff = (ca[v] - cb[v]) * unit
        rows.append(LabelAgreement(v, lab.name if lab else f"label {v}", 2.0 * both[v] / n if n else None,
                                   ca[v] * unit, cb[v] * unit, diff,
                                   100.0 * diff / (cb[v] * unit) if cb[v] else None))
    return rows, how
