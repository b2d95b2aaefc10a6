"""Label maps on disk: NRRD (with 3D Slicer's ``.seg.nrrd`` segment metadata), DICOM-SEG and
NIfTI, with the grid geometry kept exactly.

Entry points: :func:`read_labels_any` and :func:`write_labels_any` (dispatch by name:
``.nii``/``.nii.gz`` -> :mod:`engine.io.nifti`; ``.nrrd``/``.seg.nrrd`` -> NRRD;
``.dcm`` or a folder -> DICOM-SEG).

Axis order. Our arrays are ``[k, j, i]``; NRRD lists its axes fastest first (``i, j, k``),
so ``sizes`` is ``ni nj nk`` and the rows of ``space directions`` are the world vectors
(LPS mm) of one step along ``i``, ``j`` and ``k``: ``direction[:, c] * spacing[c]``. The
``space origin`` is the centre of voxel ``(0, 0, 0)``. Files in ``right-anterior-superior``
space are converted to LPS on reading.

Slicer segment metadata (``SegmentN_ID``, ``_Name``, ``_Color`` (0..1), ``_LabelValue``,
``_Layer``, ``_Extent``, ``_Tags`` with a DICOM ``TerminologyEntry``,
``Segmentation_MasterRepresentation`` / ``SourceRepresentation`` = ``Binary labelmap``...)
is written to every NRRD label map, so Slicer shows names and colours; files Slicer wrote
are read back with their names, colours and label values. Multi-layer (4-D, overlapping)
``.seg.nrrd`` files are merged into one map; a voxel claimed by several segments keeps the
last one and a warning is recorded (``provenance["warnings"]`` and a ``UserWarning``).

DICOM-SEG (through highdicom): a BINARY Segmentation with one segment per label present,
``SegmentLabel`` = the label name, the colour as ``RecommendedDisplayCIELabValue``,
segmented property category/type from SNOMED CT where the name says what the tissue is
(bone, muscle, fat, skin, body...), else the generic "Tissue"; ``SegmentDescription``
carries ``"label value N"`` so our values come back. It references the source series
(pixel for pixel: the label map is first laid onto the source grid). A 2-D map (a DXA
mask, shape ``(1, ny, nx)``) references a single projection image. Reading uses the
per-frame plane positions, so the grid is exact; with a ``reference`` grid the result is
laid onto it (frames that held no segment are empty there).
"""
from __future__ import annotations

import copy
import logging
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from ..atomic import write_with
from ..errors import InputError, UnsupportedFormatError
from ..geometry import Geometry
from ..labels import Label, LabelMap, LabelTable
from .limits import (DEFLATE_MAX_RATIO, check_image_bytes, nonregular_reason, open_bounded,
                     require_regular_file, typed_read_errors)

log = logging.getLogger(__name__)

NRRD_SUFFIXES = (".seg.nrrd", ".nrrd", ".nhdr")
NIFTI_SUFFIXES = (".nii", ".nii.gz")
DICOM_SUFFIXES = (".dcm", ".dicom")
SEG_SOP_CLASS = "1.2.840.10008.5.1.4.1.1.66.4"

_LPS_OF_SPACE = {
    "left-posterior-superior": (1.0, 1.0, 1.0), "lps": (1.0, 1.0, 1.0),
    "right-anterior-superior": (-1.0, -1.0, 1.0), "ras": (-1.0, -1.0, 1.0),
    "left-anterior-superior": (1.0, -1.0, 1.0), "las": (1.0, -1.0, 1.0),
}


def _warn(messages: list[str], text: str) -> None:
    messages.append(text)
    log.warning(text)
    warnings.warn(text, UserWarning, stacklevel=3)


def _software_version() -> str:
    try:
        from importlib.metadata import version

        return version("intus")
    except Exception:  # noqa: BLE001 - not installed as a distribution
        return "0.1.0"


# -- grids -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Grid:
    """A geometry with its array shape ``(nk, nj, ni)``."""

    geometry: Geometry
    shape: tuple[int, int, int]


def _as_grid(reference: Any, shape: Sequence[int] | None) -> tuple[Geometry | None, tuple[int, int, int] | None]:
    if reference is None:
        return None, None
    if isinstance(reference, Grid):
        return reference.geometry, reference.shape
    if isinstance(reference, Geometry):
        return reference, (tuple(int(s) for s in shape) if shape is not None else None)  # type: ignore[return-value]
    g = getattr(reference, "geometry", None)
    a = getattr(reference, "array", None)
    if isinstance(g, Geometry) and a is not None:
        return g, tuple(int(s) for s in np.shape(a))  # type: ignore[return-value]
    raise InputError(f"reference must be a Geometry, an Image or a LabelMap, not {type(reference).__name__}")


def paste_on_grid(array: NDArray, geometry: Geometry, target: Geometry,
                  target_shape: Sequence[int] | None = None, *, tol: float = 1e-3,
                  ) -> tuple[NDArray, int] | None:
    """Lay ``array[k, j, i]`` on ``geometry`` onto the grid ``target`` without resampling.

    Works when the two grids share voxel centres: same spacing along matching axes, axes
    that are a signed permutation of each other, and an integer offset (within ``tol``
    voxels). ``target_shape`` None: the smallest grid from index 0 that holds the data.
    Returns ``(target_array, voxels_dropped)`` (non-zero voxels falling outside the
    target), or ``None`` when the grids do not align.
    """
    a = np.asarray(array)
    m = np.linalg.solve(target.affine, geometry.affine)  # source ijk -> target ijk
    r = m[:3, :3]
    perm = np.rint(r)
    if not np.allclose(r, perm, atol=tol) or not np.allclose(np.abs(perm).sum(0), 1) \
            or not np.allclose(np.abs(perm).sum(1), 1):
        return None
    off = m[:3, 3]
    if not np.allclose(off, np.rint(off), atol=tol):
        return None
    off = np.rint(off).astype(int)
    src_shape_ijk = a.shape[::-1]
    # for each target ijk axis t: the source ijk axis s and sign
    src_of = [int(np.argmax(np.abs(perm[t]))) for t in range(3)]
    sign = [int(perm[t, src_of[t]]) for t in range(3)]
    # source array [k, j, i] -> axes ordered as target [k', j', i']
    axes = tuple(2 - src_of[2 - ax] for ax in range(3))
    v = np.transpose(a, axes)
    flips = tuple(slice(None, None, -1) if sign[2 - ax] < 0 else slice(None) for ax in range(3))
    v = v[flips]
    start_ijk = [off[t] if sign[t] > 0 else off[t] - (src_shape_ijk[src_of[t]] - 1) for t in range(3)]
    start = np.array(start_ijk[::-1])  # k, j, i
    if target_shape is None:
        stop = start + np.array(v.shape)
        target_shape = tuple(int(max(s, 0)) for s in stop)
    tshape = tuple(int(s) for s in target_shape)
    out = np.zeros(tshape, dtype=a.dtype)
    lo = np.maximum(start, 0)
    hi = np.minimum(start + np.array(v.shape), np.array(tshape))
    if np.all(hi > lo):
        src_sl = tuple(slice(int(l - s), int(h - s)) for l, h, s in zip(lo, hi, start))
        dst_sl = tuple(slice(int(l), int(h)) for l, h in zip(lo, hi))
        out[dst_sl] = v[src_sl]
        kept = int(np.count_nonzero(v[src_sl]))
    else:
        kept = 0
    dropped = int(np.count_nonzero(v)) - kept
    return out, dropped


def _onto_reference(array: NDArray, geometry: Geometry, reference: Any, shape: Sequence[int] | None,
                    path: Path, messages: list[str]) -> tuple[NDArray, Geometry]:
    ref_g, ref_shape = _as_grid(reference, shape)
    if ref_g is None:
        return array, geometry
    if ref_shape is not None and geometry.isclose(ref_g) and tuple(array.shape) == tuple(ref_shape):
        return array, ref_g
    res = paste_on_grid(array, geometry, ref_g, ref_shape)
    if res is None:
        raise InputError("the label map's voxel grid does not line up with the reference image "
                         "(different spacing, orientation or a fractional offset)", path)
    out, dropped = res
    if dropped:
        _warn(messages, f"{path.name}: {dropped} labelled voxels lie outside the reference grid "
                        f"and were dropped")
    return out, ref_g


# -- terminology (SNOMED CT) -------------------------------------------------------------------
#: (keywords in the label name) -> (category code, category meaning, type code, type meaning)
_TISSUE_CODES: list[tuple[tuple[str, ...], tuple[str, str, str, str]]] = [
    (("imvat", "visceral", "intra-muscular fat", "intramuscular fat"),
     ("85756007", "Tissue", "55603005", "Adipose tissue")),
    (("sat", "subcutaneous"), ("85756007", "Tissue", "71966008", "Subcutaneous tissue")),
    (("bt", "bone"), ("85756007", "Tissue", "272673000", "Bone")),
    (("lt", "lean", "soft tissue"), ("85756007", "Tissue", "87784001", "Soft tissue")),
    (("muscle",), ("85756007", "Tissue", "91727004", "Muscle")),
    (("fat", "adipose"), ("85756007", "Tissue", "55603005", "Adipose tissue")),
    (("skin",), ("85756007", "Tissue", "39937001", "Skin")),
    (("body", "skin mask", "silhouette"),
     ("123037004", "Anatomical Structure", "38266002", "Entire body")),
]
_GENERIC_CODE = ("85756007", "Tissue", "85756007", "Tissue")


def tissue_codes(name: str) -> tuple[str, str, str, str]:
    """SNOMED CT ``(category code, meaning, type code, meaning)`` for a label name."""
    n = name.strip().lower()
    words = set(re.findall(r"[a-z]+", n))
    for keys, code in _TISSUE_CODES:
        for key in keys:
            if (" " in key and key in n) or key in words:
                return code
    return _GENERIC_CODE


def _terminology_entry(name: str) -> str:
    cat, cat_m, typ, typ_m = tissue_codes(name)
    return ("Segmentation category and type - DICOM master list"
            f"~SCT^{cat}^{cat_m}~SCT^{typ}^{typ_m}~^^~Anatomic codes - DICOM master list~^^~^^")


# -- NRRD ------------------------------------------------------------------------------------
def _nrrd():
    try:
        import nrrd
    except ImportError as e:  # pragma: no cover - declared dependency
        raise UnsupportedFormatError("NRRD support needs the 'pynrrd' package") from e
    return nrrd


def _extent(mask: NDArray[np.bool_]) -> list[int]:
    """Slicer extent ``[minI, maxI, minJ, maxJ, minK, maxK]`` of a ``[k, j, i]`` mask."""
    if not mask.any():
        return [0, -1, 0, -1, 0, -1]
    out: list[int] = []
    for ax in (2, 1, 0):  # i, j, k
        other = tuple(a for a in range(3) if a != ax)
        idx = np.flatnonzero(mask.any(axis=other))
        out += [int(idx[0]), int(idx[-1])]
    return out


def nrrd_header(labelmap: LabelMap) -> dict[str, Any]:
    """The NRRD header (geometry and Slicer segment fields) :func:`write_nrrd` writes."""
    g = labelmap.geometry
    arr = labelmap.array
    header: dict[str, Any] = {
        "type": "uint8",
        "dimension": 3,
        "space": "left-posterior-superior",
        "space directions": (g.direction * g.spacing[None, :]).T.copy(),
        "kinds": ["domain", "domain", "domain"],
        "endian": "little",
        "encoding": "gzip",
        "space origin": g.origin.copy(),
    }
    present = set(int(v) for v in np.flatnonzero(np.bincount(arr.ravel(), minlength=256))) - {0}
    labels = list(labelmap.table)
    listed = {lab.value for lab in labels}
    labels += [Label(v, f"label {v}", (128, 128, 128)) for v in sorted(present - listed)]
    # one bounding-box pass for all labels
    from scipy import ndimage

    boxes = ndimage.find_objects(arr) if arr.size else []
    for n, lab in enumerate(labels):
        p = f"Segment{n}_"
        r, gg, b = (c / 255.0 for c in lab.color)
        box = boxes[lab.value - 1] if lab.value - 1 < len(boxes) else None
        if box is None:
            ext = [0, -1, 0, -1, 0, -1]
        else:
            ext = _extent(arr[box] == lab.value)
            for c, ax in enumerate((2, 1, 0)):
                ext[2 * c] += box[ax].start
                ext[2 * c + 1] += box[ax].start
        header[p + "Color"] = f"{r:.6g} {gg:.6g} {b:.6g}"
        header[p + "ColorAutoGenerated"] = "0"
        header[p + "Extent"] = " ".join(str(e) for e in ext)
        header[p + "ID"] = f"Segment_{lab.value}"
        header[p + "LabelValue"] = str(lab.value)
        header[p + "Layer"] = "0"
        header[p + "Name"] = lab.name
        header[p + "NameAutoGenerated"] = "0"
        header[p + "Tags"] = f"Segmentation.Status:inprogress|TerminologyEntry:{_terminology_entry(lab.name)}|"
    header["Segmentation_ContainedRepresentationNames"] = "Binary labelmap|"
    header["Segmentation_ConversionParameters"] = ""
    header["Segmentation_MasterRepresentation"] = "Binary labelmap"
    header["Segmentation_SourceRepresentation"] = "Binary labelmap"
    header["Segmentation_ReferenceImageExtentOffset"] = "0 0 0"
    return header


def write_nrrd(labelmap: LabelMap, path: str | Path, *, compression_level: int = 6) -> None:
    """Write ``labelmap`` as a gzip NRRD (uint8, LPS) with Slicer segment metadata, atomically.

    Name the file ``*.seg.nrrd`` to have Slicer open it as a segmentation; a plain
    ``*.nrrd`` opens there as a label volume. The header is :func:`nrrd_header`.
    """
    nrrd = _nrrd()
    p = Path(path)
    arr = np.ascontiguousarray(labelmap.array, dtype=np.uint8)
    header = nrrd_header(labelmap)

    def _writer(tmp: Path) -> None:
        nrrd.write(str(tmp), arr, header, index_order="C", compression_level=compression_level)

    write_with(p, _writer)


def _segment_fields(header: dict) -> dict[int, dict[str, str]]:
    segs: dict[int, dict[str, str]] = {}
    for key, val in header.items():
        m = re.match(r"^Segment([0-9]+)_(.+)$", str(key))
        if m:
            segs.setdefault(int(m.group(1)), {})[m.group(2)] = str(val)
    return segs


def _parse_color(text: str | None) -> tuple[int, int, int] | None:
    if not text:
        return None
    try:
        vals = [float(x) for x in text.split()]
    except ValueError:
        return None
    if len(vals) != 3 or not all(np.isfinite(vals)):
        return None
    return tuple(int(round(min(max(v, 0.0), 1.0) * 255)) for v in vals)  # type: ignore[return-value]


def read_nrrd(path: str | Path, *, table: LabelTable | None = None, reference: Any = None,
              shape: Sequence[int] | None = None) -> LabelMap:
    """Read a NRRD label map (plain or Slicer ``.seg.nrrd``, 3-D or 4-D multi-layer).

    ``table`` None: names/colours/values from the Slicer segment fields when present, else
    :meth:`LabelTable.default_for`. ``reference`` (Geometry + ``shape``, an Image or a
    LabelMap): lay the result onto that grid (it must share voxel centres).
    """
    p = Path(path)
    require_regular_file(p, "NRRD file")
    with typed_read_errors(p, "NRRD file"):
        return _read_nrrd(p, table=table, reference=reference, shape=shape)


def _check_nrrd_header(p: Path) -> None:
    """Validate a NRRD header before its data is read: the declared size against the memory
    cap and against the bytes the (attached or detached) data file holds."""
    from nrrd.reader import _determine_datatype

    nrrd = _nrrd()
    with open(p, "rb") as fh:
        header = nrrd.read_header(fh)
        data_start = fh.tell()
    sizes = [int(s) for s in np.atleast_1d(header.get("sizes", []))]
    if not sizes or any(s <= 0 for s in sizes):
        raise InputError(f"NRRD header has unusable sizes {sizes}", p)
    itemsize = int(_determine_datatype(header).itemsize)
    nbytes = int(np.prod(sizes, dtype=object)) * itemsize
    check_image_bytes(nbytes, f"{'x'.join(map(str, sizes))} values of {itemsize} bytes", p)
    data_file = header.get("data file", header.get("datafile"))
    if data_file:
        if str(data_file).upper().startswith("LIST") or "%" in str(data_file):
            raise UnsupportedFormatError("NRRD with a list of detached data files is not supported", p)
        target = Path(str(data_file))
        target = target if target.is_absolute() else p.parent / target
        require_regular_file(target, "NRRD data file")
        size = target.stat().st_size
    else:
        size = p.stat().st_size - data_start
    encoding = str(header.get("encoding", "raw")).lower()
    if encoding == "raw" and nbytes > size:
        raise InputError(f"NRRD file is truncated: the header declares {nbytes} bytes of data, "
                         f"the file holds {size}", p)
    if encoding in ("gzip", "gz", "bzip2", "bz2") and nbytes > DEFLATE_MAX_RATIO * size + (1 << 16):
        raise InputError(f"the NRRD header declares {nbytes} bytes of data, more than "
                         f"{size} compressed bytes can hold (corrupt or truncated)", p)
    if encoding in ("ascii", "text", "txt") and nbytes > max(itemsize, 8) * (size // 2 + 1):
        raise InputError("NRRD text data is shorter than its header declares", p)


def _read_nrrd(p: Path, *, table: LabelTable | None, reference: Any,
               shape: Sequence[int] | None) -> LabelMap:
    nrrd = _nrrd()
    try:
        _check_nrrd_header(p)
    except (OSError, ValueError, TypeError, KeyError, nrrd.NRRDError) as e:
        raise InputError(f"not a readable NRRD file: {e}", p) from e
    try:
        data, header = nrrd.read(str(p), index_order="C")
    except Exception as e:  # noqa: BLE001 - pynrrd raises NRRDError, ValueError, zlib errors...
        raise InputError(f"not a readable NRRD file: {e}", p) from e
    messages: list[str] = []
    data = np.asarray(data)
    if not np.issubdtype(data.dtype, np.integer):
        if np.issubdtype(data.dtype, np.floating) and np.all(np.isfinite(data)) and np.all(data == np.round(data)):
            data = data.astype(np.int64)
        else:
            raise InputError(f"a label map must hold integers, this NRRD holds {data.dtype}", p)
    ndim = data.ndim
    kinds = [str(k).lower() for k in header.get("kinds", [])]
    if len(kinds) != ndim:
        kinds = ["domain"] * ndim
    space = str(header.get("space", "")).lower()
    sd = header.get("space directions")
    # file axis order is fastest first; numpy (C order) reverses it
    file_axes = list(range(ndim))
    domain_axes = [a for a in file_axes if kinds[a] in ("domain", "space")]
    if sd is not None:
        sd = np.asarray(sd, dtype=np.float64)
        domain_axes = [a for a in file_axes if np.all(np.isfinite(sd[a]))]
    if len(domain_axes) == 2 and ndim == 2:
        data = data[None]
        domain_axes = [0, 1]
    if ndim == 2:
        ndim = 3
    list_axes = [a for a in range(data.ndim) if a not in domain_axes] if data.ndim == 4 else []
    if data.ndim == 4 and len(list_axes) != 1:
        raise UnsupportedFormatError(f"4-D NRRD with axis kinds {kinds} is not a layered segmentation", p)
    if data.ndim not in (3, 4):
        raise UnsupportedFormatError(f"a label map NRRD must be 3-D (or 4-D layered), this one is {data.ndim}-D", p)
    # geometry
    flip = np.array(_LPS_OF_SPACE.get(space, (1.0, 1.0, 1.0)))
    if space and space not in _LPS_OF_SPACE:
        _warn(messages, f"{p.name}: NRRD space {space!r} is taken as LPS")
    if sd is not None:
        dom = sd[[a for a in domain_axes]] if len(domain_axes) in (2, 3) else None
        if dom is not None and dom.shape == (2, 3):  # a 2-D image in 3-D space: add the normal
            n = np.cross(dom[0], dom[1])
            dom = np.vstack([dom, n / np.linalg.norm(n)]) if np.linalg.norm(n) > 0 else None
        if dom is None or dom.shape != (3, 3):
            raise UnsupportedFormatError("NRRD space directions are not three 3-D vectors", p)
        m = (dom * flip[None, :]).T  # columns: world step along i, j, k
    else:
        spacings = header.get("spacings")
        sp = np.ones(3)
        if spacings is not None:
            vals = np.asarray(spacings, dtype=np.float64)
            vals = vals[np.isfinite(vals)]
            if vals.size == 3:
                sp = vals
        m = np.diag(sp)
        _warn(messages, f"{p.name}: NRRD has no space directions; axes taken as L, P, S")
    origin = np.asarray(header.get("space origin", np.zeros(3)), dtype=np.float64).reshape(-1)[:3] * flip
    spacing = np.linalg.norm(m, axis=0)
    try:
        geometry = Geometry(origin=origin, spacing=spacing, direction=m / spacing)
    except InputError as e:
        raise InputError(f"NRRD geometry is unusable: {e}", p) from e
    segs = _segment_fields(header)
    provenance: dict[str, Any] = {"source": str(p), "format": "nrrd"}
    offset = header.get("Segmentation_ReferenceImageExtentOffset")
    if offset is not None and str(offset).split() != ["0", "0", "0"]:
        provenance["reference_extent_offset"] = [int(float(x)) for x in str(offset).split()]
    if data.ndim == 4:
        np_list_axis = data.ndim - 1 - list_axes[0]
        layers = np.moveaxis(data, np_list_axis, 0)
        arr, table_out = _merge_layers(layers, segs, p, messages)
    else:
        if data.size and (data.min() < 0 or data.max() > 255):
            raise InputError(f"label values {int(data.min())}..{int(data.max())} are outside 0..255", p)
        arr = data.astype(np.uint8)
        table_out = _table_from_segments(segs, arr)
    if table is not None:
        table_out = table
    arr, geometry = _onto_reference(arr, geometry, reference, shape, p, messages)
    if messages:
        provenance["warnings"] = messages
    name = p.name.split(".")[0] or "labels"
    return LabelMap(arr, geometry, table_out, name=name, provenance=provenance)


def _table_from_segments(segs: dict[int, dict[str, str]], arr: NDArray) -> LabelTable:
    labels: list[Label] = []
    seen: set[int] = set()
    rng = np.random.default_rng(7)
    for idx in sorted(segs):
        f = segs[idx]
        try:
            value = int(f.get("LabelValue", idx + 1))
        except ValueError:
            continue
        if not 1 <= value <= 255 or value in seen:
            continue
        color = _parse_color(f.get("Color")) or tuple(int(x) for x in rng.integers(40, 256, 3))
        labels.append(Label(value, f.get("Name", f"label {value}"), color))  # type: ignore[arg-type]
        seen.add(value)
    if not labels:
        return LabelTable.default_for(np.unique(arr))
    extra = [int(v) for v in np.unique(arr) if v and int(v) not in seen]
    labels += LabelTable.default_for(extra).labels
    return LabelTable(labels)


def _merge_layers(layers: NDArray, segs: dict[int, dict[str, str]], p: Path,
                  messages: list[str]) -> tuple[NDArray, LabelTable]:
    """Merge ``layers[L, k, j, i]`` of a multi-layer .seg.nrrd into one uint8 map."""
    out = np.zeros(layers.shape[1:], dtype=np.uint8)
    claimed = np.zeros(layers.shape[1:], dtype=bool)
    entries = []
    for idx in sorted(segs):
        f = segs[idx]
        try:
            entries.append((idx, int(f.get("Layer", 0)), int(f.get("LabelValue", 1)), f))
        except ValueError:
            continue
    if not entries:  # no metadata: every non-zero value of every layer is a segment
        for layer in range(layers.shape[0]):
            for v in np.unique(layers[layer]):
                if v:
                    entries.append((len(entries), layer, int(v), {}))
    used: set[int] = set()
    wanted = [e[2] for e in entries]
    labels: list[Label] = []
    overlap = 0
    rng = np.random.default_rng(7)
    for idx, layer, lv, f in entries:
        if not 0 <= layer < layers.shape[0]:
            raise InputError(f"segment {idx} refers to layer {layer}, the file has {layers.shape[0]}", p)
        value = lv if (1 <= lv <= 255 and lv not in used and wanted.count(lv) == 1) else None
        if value is None:
            free = [v for v in range(1, 256) if v not in used and v not in wanted]
            if not free:
                raise InputError("more than 255 segments cannot be merged into one label map", p)
            value = free[0]
        used.add(value)
        mask = layers[layer] == lv
        both = mask & claimed
        overlap += int(both.sum())
        out[mask] = value
        claimed |= mask
        color = _parse_color(f.get("Color")) or tuple(int(x) for x in rng.integers(40, 256, 3))
        labels.append(Label(value, f.get("Name", f"segment {idx}"), color))  # type: ignore[arg-type]
    if overlap:
        _warn(messages, f"{p.name}: segments overlap in {overlap} voxels; merged into one label "
                        f"map, the later segment wins there")
    return out, LabelTable(labels)


# -- DICOM-SEG -------------------------------------------------------------------------------
def _pydicom():
    import pydicom

    return pydicom


def _load_datasets(source: Any) -> list:
    """``source`` (datasets, paths, a file or a folder) as a list of pydicom datasets."""
    pydicom = _pydicom()
    from pydicom.dataset import Dataset

    if source is None:
        raise InputError("writing DICOM-SEG needs the source DICOM images (datasets, files or a folder)")
    if isinstance(source, Dataset):
        return [source]
    if isinstance(source, (str, Path)):
        sp = Path(source)
        if sp.is_dir():
            files = sorted(f for f in sp.rglob("*") if f.is_file() and not f.name.startswith("."))
        elif sp.is_file():
            files = [sp]
        else:
            raise InputError("source DICOM path does not exist", sp)
        out = []
        for f in files:
            try:
                ds = pydicom.dcmread(f, stop_before_pixels=True)
            except Exception:  # noqa: BLE001 - skip files that are not DICOM
                continue
            if "SOPClassUID" in ds and str(ds.SOPClassUID) != SEG_SOP_CLASS:
                out.append(ds)
        if not out:
            raise InputError("no DICOM images found for the SEG to reference", sp)
        return out
    items = list(source)
    out = []
    for it in items:
        if isinstance(it, Dataset):
            out.append(it)
        else:
            try:
                out.append(pydicom.dcmread(it, stop_before_pixels=True))
            except Exception as e:  # noqa: BLE001
                raise InputError(f"source image is not DICOM: {e}", it) from e
    if not out:
        raise InputError("writing DICOM-SEG needs at least one source DICOM image")
    return out


def _series_grid(dsets: list) -> tuple[Geometry, tuple[int, int, int], list]:
    """Geometry, shape and slice-ordered datasets of a single-frame series."""
    iop = np.array([float(x) for x in dsets[0].ImageOrientationPatient])
    row, col = iop[:3], iop[3:]
    normal = np.cross(row, col)
    pos = np.array([[float(x) for x in d.ImagePositionPatient] for d in dsets])
    order = np.argsort(pos @ normal, kind="stable")
    dsets = [dsets[i] for i in order]
    pos = pos[order]
    ps = [float(x) for x in dsets[0].PixelSpacing]  # row spacing, column spacing
    if len(dsets) > 1:
        d = np.diff(pos @ normal)
        if np.any(d <= 1e-6):
            raise InputError("the source series has several images at one position")
        dz = float(np.linalg.norm(pos[-1] - pos[0])) / (len(dsets) - 1)
        kdir = (pos[-1] - pos[0]) / np.linalg.norm(pos[-1] - pos[0])
    else:
        dz = float(getattr(dsets[0], "SpacingBetweenSlices", None) or getattr(dsets[0], "SliceThickness", 1.0) or 1.0)
        kdir = normal
    g = Geometry(origin=pos[0], spacing=(ps[1], ps[0], dz), direction=np.stack([row, col, kdir], axis=1))
    return g, (len(dsets), int(dsets[0].Rows), int(dsets[0].Columns)), dsets


def _pick_source(labelmap: LabelMap, dsets: list) -> tuple[list, NDArray, bool]:
    """The source images to reference and the label array on their grid.

    Returns ``(datasets in slice order, array[k, rows, cols], projection)``; ``projection``
    means a 2-D image without a patient coordinate system (a DXA or X-ray projection).
    """
    arr = labelmap.array
    multi = [d for d in dsets if int(getattr(d, "NumberOfFrames", 1) or 1) > 1]
    if multi and len(dsets) == len(multi):
        raise UnsupportedFormatError(
            "DICOM-SEG of multi-frame source images is not supported; reference the single-frame "
            "image(s) instead (for a DXA scan: the soft-tissue image)")
    dsets = [d for d in dsets if int(getattr(d, "NumberOfFrames", 1) or 1) == 1]
    if arr.shape[0] == 1:
        same = [d for d in dsets if (int(d.Rows), int(d.Columns)) == arr.shape[1:]]
        plain = [d for d in same if "ImageOrientationPatient" not in d]
        if plain:  # prefer a DXA pair's soft-tissue image (the skin mask comes from it)
            plain.sort(key=lambda d: "soft" not in str(getattr(d, "SeriesDescription", "")).lower())
            return [plain[0]], arr, True
    by_series: dict[str, list] = {}
    for d in dsets:
        if "ImageOrientationPatient" in d and "ImagePositionPatient" in d and "PixelSpacing" in d:
            by_series.setdefault(str(getattr(d, "SeriesInstanceUID", "")), []).append(d)
    tried = []
    for uid, series in by_series.items():
        try:
            g, shape, ordered = _series_grid(series)
            if len(ordered) == 1 and arr.shape[0] == 1:  # one slice: its thickness is moot
                g = Geometry(g.origin, (g.spacing[0], g.spacing[1], labelmap.geometry.spacing[2]),
                             g.direction)
        except (InputError, ValueError, AttributeError) as e:
            tried.append(f"series {uid}: {e}")
            continue
        res = paste_on_grid(arr, labelmap.geometry, g, shape, tol=1e-2)
        if res is None:
            tried.append(f"series {uid}: grid {shape} does not line up with the label map")
            continue
        out, dropped = res
        if dropped:
            tried.append(f"series {uid}: {dropped} labelled voxels fall outside it")
            continue
        return ordered, out, False
    detail = "; ".join(tried) or "no image of a matching size"
    raise InputError(f"none of the source images matches the label map grid {arr.shape}: {detail}")


def _segment_description(labelmap: LabelMap, number: int, value: int):
    import highdicom as hd
    from highdicom.sr.coding import CodedConcept

    lab = labelmap.table.by_value(value)
    name = lab.name if lab else f"label {value}"
    color = lab.color if lab else (128, 128, 128)
    cat, cat_m, typ, typ_m = tissue_codes(name)
    method = str(labelmap.provenance.get("method", "") or "")
    if method and method.lower() not in ("manual", "edited", "hand"):
        algo_type = hd.seg.SegmentAlgorithmTypeValues.AUTOMATIC
        from pydicom.sr.codedict import codes

        algo = hd.AlgorithmIdentificationSequence(
            name=method[:64], family=codes.cid7162.ArtificialIntelligence
            if "net" in method.lower() else codes.cid7162.HistogramAnalysis,
            version=str(labelmap.provenance.get("version", _software_version()))[:64])
    else:
        algo_type, algo = hd.seg.SegmentAlgorithmTypeValues.MANUAL, None
    desc = hd.seg.SegmentDescription(
        segment_number=number,
        segment_label=name[:64],
        segmented_property_category=CodedConcept(cat, "SCT", cat_m),
        segmented_property_type=CodedConcept(typ, "SCT", typ_m),
        algorithm_type=algo_type,
        algorithm_identification=algo,
        display_color=hd.color.CIELabColor.from_rgb(*(int(c) for c in color)),
    )
    desc.SegmentDescription = f"{name} (label value {value})"[:1024]
    return desc


def write_dicom_seg(labelmap: LabelMap, path: str | Path, source: Any, *,
                    series_description: str | None = None, series_number: int = 900,
                    content_creator: str | None = None,
                    deidentify: Any = False) -> Path:
    """Write ``labelmap`` as a DICOM Segmentation (BINARY) referencing ``source``.

    ``source``: the source images as pydicom datasets, file paths, one file or a folder
    (one series of it must match the label map grid; for a 2-D map, a projection image of
    the same size). ``path``: a ``.dcm`` file, or a folder (the file is then
    ``SEG_<SOPInstanceUID>.dcm`` in it). Returns the written file's path. Atomic.
    ``deidentify``: True (this run's pseudonyms) or a :class:`~engine.io.deidentify.Pseudonymizer`
    replaces the patient and study identifiers the SEG copies from its source (see
    :mod:`engine.io.deidentify`); the source files are not changed.
    """
    import highdicom as hd

    from .deidentify import Pseudonymizer, run_pseudonymizer

    p = Path(path)
    dsets = _load_datasets(source)
    ordered, arr, projection = _pick_source(labelmap, dsets)
    present = [int(v) for v in np.flatnonzero(np.bincount(arr.ravel(), minlength=256)) if v]
    if not present:
        raise InputError(f"label map {labelmap.name!r} is empty: a DICOM-SEG needs at least one segment")
    remap = np.zeros(256, dtype=np.uint8)
    for n, v in enumerate(present, start=1):
        remap[v] = n
    seg_arr = remap[arr]
    descriptions = [_segment_description(labelmap, n, v) for n, v in enumerate(present, start=1)]
    src = ordered
    if projection:
        # a projection image has no 3-D patient coordinate system: reference it pixel for pixel
        src = [copy.deepcopy(ordered[0])]
        for kw in ("FrameOfReferenceUID", "ImagePositionPatient", "PositionReferenceIndicator",
                   "SliceLocation"):
            if kw in src[0]:
                delattr(src[0], kw)
        seg_arr = seg_arr[0]
    if deidentify:
        pseud = deidentify if isinstance(deidentify, Pseudonymizer) else run_pseudonymizer()
        src = [pseud.deidentified_copy(d) for d in src]
    sop_uid = hd.UID()
    kwargs: dict[str, Any] = {}
    if content_creator:
        kwargs["content_creator_name"] = content_creator
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*unlikely to represent the intended person name.*")
        try:
            seg = hd.seg.Segmentation(
                source_images=src,
                pixel_array=seg_arr,
                segmentation_type=hd.seg.SegmentationTypeValues.BINARY,
                segment_descriptions=descriptions,
                series_instance_uid=hd.UID(),
                series_number=int(series_number),
                sop_instance_uid=sop_uid,
                instance_number=1,
                manufacturer="Intus",
                manufacturer_model_name="Intus workbench",
                software_versions=_software_version(),
                device_serial_number="0",
                series_description=(series_description or f"SEG {labelmap.name}")[:64],
                content_label=re.sub(r"[^A-Z0-9_ ]", "_", labelmap.name.upper())[:16].strip(" _") or "LABELS",
                content_description=f"Intus label map {labelmap.name}"[:64],
                **kwargs,
            )
        except (ValueError, TypeError, AttributeError, KeyError) as e:
            raise InputError(f"cannot build a DICOM-SEG from these source images: {e}") from e
    if projection:  # General Image: type 2C when there is no frame of reference
        seg.PatientOrientation = getattr(ordered[0], "PatientOrientation", "")
    if p.suffix.lower() not in DICOM_SUFFIXES:
        p = p / f"SEG_{sop_uid}.dcm"
    write_with(p, lambda tmp: seg.save_as(str(tmp), enforce_file_format=True))
    return p


def _item(ds, seq_kw: str):
    seq = getattr(ds, seq_kw, None)
    return seq[0] if seq else None


def _functional(shared, frame, seq_kw: str):
    """The functional-group item ``seq_kw`` of a frame (per-frame first, then shared)."""
    for group in (frame, shared):
        if group is not None and seq_kw in group and len(getattr(group, seq_kw)):
            return getattr(group, seq_kw)[0]
    return None


def _seg_frames(fp: Any, ds: Any, iter_pixels: Any, p: Path) -> Any:
    """The SEG's frames. 1-bit frames whose pixel count is not a multiple of 8 are packed one
    after another without padding (PS3.5 8.1.1), which a per-frame decoder misreads: those
    (uncompressed) are unpacked from the whole pixel data at once, the rest streamed."""
    import pydicom

    n_frames, rows, cols = int(getattr(ds, "NumberOfFrames", 1) or 1), int(ds.Rows), int(ds.Columns)
    ts = str(getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", ""))
    if int(getattr(ds, "BitsAllocated", 1) or 1) != 1 or (rows * cols) % 8 == 0 or ts not in (
            "1.2.840.10008.1.2", "1.2.840.10008.1.2.1"):
        return iter_pixels(fp)
    data = pydicom.dcmread(fp).PixelData  # the size was checked against the file
    n = n_frames * rows * cols
    bits = np.unpackbits(np.frombuffer(data, np.uint8), bitorder="little")
    if bits.size < n:
        raise InputError(f"SEG pixel data is truncated: {bits.size} bits for {n} pixels", p)
    return bits[:n].reshape(n_frames, rows, cols)


def read_dicom_seg(path: str | Path, *, table: LabelTable | None = None, reference: Any = None,
                   shape: Sequence[int] | None = None) -> LabelMap:
    """Read a DICOM Segmentation as a uint8 :class:`LabelMap`.

    ``path``: the SEG file or a folder holding one. Without ``reference`` the grid spans
    the frames present (axes: rows, columns and their cross product); with a reference grid
    (Geometry + ``shape``, an Image or a LabelMap) the result lies on it. A SEG without
    plane positions (a projection image) becomes a ``(1, rows, cols)`` map on the
    reference or on a coronal DXA geometry with the SEG's pixel spacing.
    """
    p = _find_seg_file(Path(path))
    with typed_read_errors(p, "DICOM-SEG file"):
        return _read_dicom_seg(p, table=table, reference=reference, shape=shape)


def _read_dicom_seg(p: Path, *, table: LabelTable | None, reference: Any,
                    shape: Sequence[int] | None) -> LabelMap:
    pydicom = _pydicom()
    import highdicom as hd
    from pydicom.pixels import iter_pixels

    try:
        with open_bounded(p) as fp:
            ds = pydicom.dcmread(fp, stop_before_pixels=True)
    except Exception as e:  # noqa: BLE001
        raise InputError(f"not a readable DICOM file: {e}", p) from e
    if str(getattr(ds, "SOPClassUID", "")) != SEG_SOP_CLASS:
        raise InputError("not a DICOM Segmentation (SOP class is "
                         f"{getattr(ds, 'SOPClassUID', 'missing')})", p)
    messages: list[str] = []
    seg_type = str(getattr(ds, "SegmentationType", "BINARY")).upper()
    n_frames = int(getattr(ds, "NumberOfFrames", 1) or 1)
    rows, cols = int(ds.Rows), int(ds.Columns)
    if n_frames < 1 or rows < 1 or cols < 1:
        raise InputError(f"SEG declares an empty image ({n_frames} frames of {cols}x{rows})", p)
    bits = int(getattr(ds, "BitsAllocated", 1) or 1)
    declared = rows * cols * n_frames * max(bits, 1) // 8
    if str(getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", "")) in (
            "1.2.840.10008.1.2", "1.2.840.10008.1.2.1") and declared > p.stat().st_size:
        raise InputError(f"SEG is truncated: {n_frames} frames of {cols}x{rows} pixels need "
                         f"{declared} bytes, the file has {p.stat().st_size}", p)
    check_image_bytes(rows * cols * n_frames, f"{n_frames} SEG frames of {cols}x{rows} pixels", p)
    shared = _item(ds, "SharedFunctionalGroupsSequence")
    per_frame = list(getattr(ds, "PerFrameFunctionalGroupsSequence", []) or [None] * n_frames)
    if len(per_frame) != n_frames:
        raise InputError(f"SEG has {n_frames} frames but {len(per_frame)} per-frame descriptions", p)
    # segments -> our values, names, colours
    seg_value: dict[int, int] = {}
    labels: list[Label] = []
    used: set[int] = set()
    for item in getattr(ds, "SegmentSequence", []):
        number = int(item.SegmentNumber)
        m = re.search(r"label value (\d+)", str(getattr(item, "SegmentDescription", "")))
        value = int(m.group(1)) if m else number
        if not 1 <= value <= 255 or value in used:
            value = next((v for v in range(1, 256) if v not in used), 0)
            if not value:
                raise InputError("more than 255 segments cannot be read into one label map", p)
        used.add(value)
        seg_value[number] = value
        color = (128, 128, 128)
        lab_val = getattr(item, "RecommendedDisplayCIELabValue", None)
        if lab_val is not None:
            try:
                color = tuple(int(c) for c in hd.color.CIELabColor.from_dicom_value(
                    tuple(int(x) for x in lab_val)).to_rgb())
            except Exception:  # noqa: BLE001 - keep grey
                pass
        labels.append(Label(value, str(getattr(item, "SegmentLabel", f"segment {number}")), color))  # type: ignore[arg-type]
    # frame placement
    orient = _functional(shared, per_frame[0], "PlaneOrientationSequence")
    measures = _functional(shared, per_frame[0], "PixelMeasuresSequence")
    ps = [float(x) for x in getattr(measures, "PixelSpacing", [1.0, 1.0])] if measures is not None else [1.0, 1.0]
    positions = []
    for fr in per_frame:
        pos = _functional(shared, fr, "PlanePositionSequence")
        positions.append(None if pos is None or "ImagePositionPatient" not in pos
                         else np.array([float(x) for x in pos.ImagePositionPatient]))
    seg_numbers = []
    for fr in per_frame:
        ident = _functional(shared, fr, "SegmentIdentificationSequence")
        seg_numbers.append(int(ident.ReferencedSegmentNumber) if ident is not None else 0)
    projection = all(pp is None for pp in positions)
    if not projection and any(pp is None for pp in positions):
        raise UnsupportedFormatError("SEG frames are partly without plane positions", p)
    if projection:
        from ..dxa import coronal_geometry

        geometry = coronal_geometry((ps[0], ps[1]))
        k_of_frame = [0] * n_frames
        nk = 1
    else:
        if orient is None or "ImageOrientationPatient" not in orient:
            raise InputError("SEG frames have positions but no orientation", p)
        iop = np.array([float(x) for x in orient.ImageOrientationPatient])
        row, col = iop[:3], iop[3:]
        normal = np.cross(row, col)
        normal /= np.linalg.norm(normal)
        pos = np.stack(positions)
        d = pos @ normal
        inplane = pos - np.outer(d, normal)
        if not np.allclose(inplane, inplane[0], atol=1e-2):
            raise UnsupportedFormatError("SEG frames are shifted within their planes (tiled "
                                         "segmentations are not supported)", p)
        uniq = np.unique(np.round(d, 4))
        sbs = float(getattr(measures, "SpacingBetweenSlices", 0) or 0) if measures is not None else 0.0
        if sbs <= 0:
            sbs = float(np.min(np.diff(uniq))) if len(uniq) > 1 else float(
                getattr(measures, "SliceThickness", 1.0) or 1.0)
        steps = (d - d.min()) / sbs
        if not np.allclose(steps, np.round(steps), atol=1e-2):
            raise UnsupportedFormatError("SEG frames are not on a regular slice spacing", p)
        k_of_frame = [int(s) for s in np.round(steps)]
        nk = max(k_of_frame) + 1
        origin = inplane[0] + d.min() * normal
        geometry = Geometry(origin=origin, spacing=(ps[1], ps[0], sbs),
                            direction=np.stack([row, col, normal], axis=1))
    check_image_bytes(nk * rows * cols, f"a {cols}x{rows}x{nk} label grid", p)
    arr = np.zeros((nk, rows, cols), dtype=np.uint8)
    max_frac = float(getattr(ds, "MaximumFractionalValue", 255) or 255)
    overlap = 0
    fp = open_bounded(p)
    try:
        frames = _seg_frames(fp, ds, iter_pixels, p)
        for f_idx, frame in enumerate(frames):
            frame = np.asarray(frame)
            k = k_of_frame[f_idx]
            if seg_type == "LABELMAP":
                vals = np.zeros(int(frame.max()) + 1 if frame.size else 1, dtype=np.uint8)
                for num, val in seg_value.items():
                    if num < len(vals):
                        vals[num] = val
                mask = frame > 0
                overlap += int(np.count_nonzero(mask & (arr[k] > 0)))
                arr[k][mask] = vals[frame[mask]]
                continue
            mask = frame >= max_frac * 0.5 if seg_type == "FRACTIONAL" else frame > 0
            value = seg_value.get(seg_numbers[f_idx], 0)
            if not value:
                continue
            overlap += int(np.count_nonzero(mask & (arr[k] > 0) & (arr[k] != value)))
            arr[k][mask] = value
    except (ValueError, NotImplementedError, RuntimeError) as e:
        raise UnsupportedFormatError(f"SEG pixel data cannot be decoded: {e}", p) from e
    finally:
        fp.close()
    if overlap:
        _warn(messages, f"{p.name}: segments overlap in {overlap} voxels; the later segment wins there")
    ref_g, ref_shape = _as_grid(reference, shape)
    if projection and ref_g is not None:
        if ref_shape is not None and tuple(ref_shape) != arr.shape:
            raise InputError(f"SEG of a {rows}x{cols} image does not fit the reference grid {ref_shape}", p)
        geometry = ref_g
    else:
        arr, geometry = _onto_reference(arr, geometry, reference, shape, p, messages)
    tab = table if table is not None else LabelTable(labels)
    prov: dict[str, Any] = {"source": str(p), "format": "dicom-seg",
                            "series_instance_uid": str(getattr(ds, "SeriesInstanceUID", "")),
                            "sop_instance_uid": str(getattr(ds, "SOPInstanceUID", ""))}
    ref_series = getattr(ds, "ReferencedSeriesSequence", None)
    if ref_series:
        prov["referenced_series_uid"] = str(getattr(ref_series[0], "SeriesInstanceUID", ""))
    if messages:
        prov["warnings"] = messages
    desc = str(getattr(ds, "ContentDescription", "") or "")
    if desc.startswith("Intus label map "):
        name = desc[len("Intus label map "):].strip()
    else:
        name = str(getattr(ds, "SeriesDescription", "") or getattr(ds, "ContentLabel", "") or p.stem).strip()
    return LabelMap(arr, geometry, tab, name=name or "labels", provenance=prov)


def _find_seg_file(p: Path) -> Path:
    if not p.is_dir():
        return require_regular_file(p, "DICOM-SEG file")
    pydicom = _pydicom()
    found = []
    for f in sorted(p.rglob("*")):
        if f.name.startswith(".") or nonregular_reason(f) is not None:
            continue
        try:
            with open_bounded(f) as fp:
                ds = pydicom.dcmread(fp, stop_before_pixels=True, specific_tags=["SOPClassUID"])
        except Exception:  # noqa: BLE001
            continue
        if str(getattr(ds, "SOPClassUID", "")) == SEG_SOP_CLASS:
            found.append(f)
    if not found:
        raise InputError("no DICOM Segmentation file in this folder", p)
    if len(found) > 1:
        log.info("%s: %d SEG files, reading %s", p, len(found), found[0].name)
    return found[0]


# -- dispatch --------------------------------------------------------------------------------
def _kind(path: Path) -> str:
    name = path.name.lower()
    if name.endswith(NIFTI_SUFFIXES):
        return "nifti"
    if name.endswith(NRRD_SUFFIXES):
        return "nrrd"
    if name.endswith(DICOM_SUFFIXES) or path.is_dir() or not path.suffix:
        return "dicom"
    raise UnsupportedFormatError(
        "label maps are read and written as .nii/.nii.gz, .nrrd/.seg.nrrd or DICOM-SEG "
        f"(.dcm or a folder), not {path.suffix!r}", path)


def read_labels_any(path: str | Path, reference: Any = None, *, shape: Sequence[int] | None = None,
                    table: LabelTable | None = None) -> LabelMap:
    """Read a label map from NIfTI, NRRD / ``.seg.nrrd`` or DICOM-SEG (by name).

    ``reference``: a Geometry (with ``shape``), an Image or a LabelMap whose grid the
    result must lie on (NIfTI/NRRD must then share its voxel centres; DICOM-SEG frames are
    placed on it by position).
    """
    p = Path(path)
    kind = _kind(p)
    if kind == "nifti":
        from .nifti import read_labels

        lm = read_labels(p, table=table)
        msgs: list[str] = []
        lm.array, lm.geometry = _onto_reference(lm.array, lm.geometry, reference, shape, p, msgs)
        if msgs:
            lm.provenance.setdefault("warnings", []).extend(msgs)
        return lm
    if kind == "nrrd":
        return read_nrrd(p, table=table, reference=reference, shape=shape)
    return read_dicom_seg(p, table=table, reference=reference, shape=shape)


def write_labels_any(labelmap: LabelMap, path: str | Path, source: Any = None, *,
                     deidentify: bool = False) -> Path:
    """Write ``labelmap`` as NIfTI, NRRD / ``.seg.nrrd`` or DICOM-SEG (by name); returns the
    file written. ``source`` and ``deidentify`` (DICOM-SEG only): the source images and
    whether to pseudonymise the identifiers copied from them, see :func:`write_dicom_seg`
    (NIfTI and NRRD files carry no patient identifiers)."""
    p = Path(path)
    kind = _kind(p)
    if kind == "nifti":
        from .nifti import write_labels

        write_labels(labelmap, p)
        return p
    if kind == "nrrd":
        write_nrrd(labelmap, p)
        return p
    return write_dicom_seg(labelmap, p, source, deidentify=deidentify)


__all__ = (
    "Grid", "paste_on_grid", "tissue_codes", "nrrd_header", "write_nrrd", "read_nrrd",
    "write_dicom_seg", "read_dicom_seg", "read_labels_any", "write_labels_any",
)
