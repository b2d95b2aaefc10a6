"""NIfTI-1/2 images and label maps (``.nii``, ``.nii.gz``) through nibabel.

Frames, done once here:

* a NIfTI affine maps voxel ``(i, j, k)`` to RAS+ mm (x Right, y Anterior, z Superior) and
  nibabel arrays are indexed ``[i, j, k]``;
* Intus arrays are ``[k, j, i]`` and geometry is LPS: ``lps = diag(-1, -1, 1) @ ras``.
  So ``array = nifti_array.T`` (no copy for the usual Fortran-ordered data) and
  ``geometry.affine = diag(-1, -1, 1, 1) @ nifti_affine``.

Reading picks the sform when its code is > 0, else the qform when its code is > 0, else the
NIfTI "method 1" default (``diag(pixdim)``, no rotation, no offset) and records a warning in
``metadata["warnings"]``. Spatial units in metres or microns are converted to mm.
``scl_slope`` / ``scl_inter`` are applied; integer data with integer scaling stays integer
(int16 when it fits), other scaled data becomes float32 (float64 for float64 data).

4-D files: a 4-D (or 5-D) file whose extra dimensions are all 1 is read as 3-D; a file
holding several volumes is read as its **first volume**, with a warning in
``metadata["warnings"]`` naming the number of volumes (a time series loaded for its
anatomy is the common case). Vector-, RGB- and complex-valued files are refused.

Writing stores the same affine in the sform and the qform (both code 1, scanner
anatomical: the Intus world is the scanner's patient frame), units mm and s, through
:func:`engine.atomic.atomic_path`. NIfTI keeps affines as float32; so that geometry
round-trips exactly, the float64 LPS affine is also kept in a small JSON header extension
(code 6, "comment") which a reader only trusts while it agrees with the header affine to
float32 precision (another tool that moves the image invalidates it). Label maps also keep
their label table there.
"""
from __future__ import annotations

import gzip
import json
import struct
import zlib
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..atomic import atomic_path
from ..errors import InputError, UnsupportedFormatError
from ..geometry import Geometry
from ..image import Image
from ..labels import LabelMap, LabelTable
from .limits import DEFLATE_MAX_RATIO, check_image_bytes, require_regular_file

#: RAS <-> LPS flip (its own inverse), as a 4x4 homogeneous matrix
FLIP_4 = np.diag([-1.0, -1.0, 1.0, 1.0])
XFORM_SCANNER_ANAT = 1
INTENT_LABEL = 1002
_EXT_CODE = 6  # NIFTI_ECODE_COMMENT
_EXT_KEY = "intus"
_UNIT_TO_MM = {"mm": 1.0, "meter": 1000.0, "micron": 1e-3}

# errors nibabel and its decompressors raise on bad, truncated or foreign files
_READ_ERRORS: tuple[type[BaseException], ...] = (OSError, EOFError, ValueError, zlib.error,
                                                 gzip.BadGzipFile, TypeError, IndexError,
                                                 MemoryError)


def _nib():
    import nibabel as nib

    return nib


def _read_errors() -> tuple[type[BaseException], ...]:
    """Everything nibabel raises on a bad file (its own header/data errors included)."""
    from nibabel.filebasedimages import ImageFileError
    from nibabel.spatialimages import HeaderDataError, ImageDataError

    return _READ_ERRORS + (ImageFileError, HeaderDataError, ImageDataError)


def _stem(path: Path) -> str:
    name = path.name
    for suf in (".nii.gz", ".nii"):
        if name.lower().endswith(suf):
            return name[: -len(suf)]
    return path.stem


# -- reading ----------------------------------------------------------------------------------
def _load(path: Path):
    """The nibabel image of ``path`` (a NIfTI-1/2 single file or pair) or an InputError."""
    nib = _nib()
    require_regular_file(path, "NIfTI file")
    _check_extensions(path)
    try:
        img = nib.load(str(path), mmap=False)
    except nib.filebasedimages.ImageFileError as e:
        raise InputError(f"not a NIfTI file ({e})", path) from e
    except _read_errors() as e:
        raise InputError(f"cannot read the NIfTI header: {e}", path) from e
    except Exception as e:  # noqa: BLE001 - nibabel on a hostile header / extension raises
        # anything: ExpatError and Cifti2HeaderError (corrupt CIFTI XML), OverflowError
        # (vox_offset=inf), KeyError (unknown codes)...
        raise InputError(f"cannot read the NIfTI header ({type(e).__name__}: {e})", path) from e
    if not isinstance(img, (nib.Nifti1Pair, nib.Nifti2Pair)):
        raise InputError(f"not a NIfTI file (nibabel reads it as {type(img).__name__})", path)
    return img


def _check_extensions(path: Path) -> None:
    """Walk the header extensions before nibabel does: it reads each extension's declared
    size in one piece, so a corrupt 2 GB ``esize`` in a tiny file would allocate 2 GB.
    Each extension must lie before ``vox_offset`` and within the bytes the file holds
    (for ``.gz``, what deflate can expand it to). Files this cannot parse are left to
    nibabel's own checks."""
    size = path.stat().st_size
    gz = path.name.lower().endswith(".gz")
    try:
        with open(path, "rb") as fh:
            head = fh.read(1 << 20)
    except OSError:
        return
    if gz:  # the start of the stream, whatever its end (truncated, bad CRC) holds
        head = _gunzip_prefix(head, 1 << 20)
    if len(head) < 352:
        return
    for order in "<>":
        hsize = struct.unpack_from(order + "i", head, 0)[0]
        if hsize in (348, 540):
            break
    else:
        return
    # the byte order nibabel will read the header in (AnalyzeHeader.guessed_endian)
    dim0 = struct.unpack_from("<h", head, 40)[0] if hsize == 348 else struct.unpack_from("<q", head, 16)[0]
    if dim0 == 0:
        endian = order
    else:
        endian = "<" if 1 <= dim0 <= 7 else ">"
    total = DEFLATE_MAX_RATIO * size + (1 << 16) if gz else size
    if hsize == 348:
        vox, single = float(struct.unpack_from(endian + "f", head, 108)[0]), head[344:347] == b"n+1"
    else:
        vox, single = float(struct.unpack_from(endian + "q", head, 168)[0]), head[4:7] == b"n+2"
    if single and (not np.isfinite(vox) or vox < 0 or vox > total):
        raise InputError(f"NIfTI header has an invalid vox_offset {vox!r} (the file holds "
                         f"{size} bytes)", path)
    pos = hsize + 4
    if len(head) < pos or head[hsize] == 0:
        return
    # nibabel reads extensions up to vox_offset, or to the end when it is below the header
    limit = int(min(vox, total)) if single and vox >= pos + 16 else int(total)
    while pos + 16 <= limit and pos + 8 <= len(head):
        esize = struct.unpack_from(endian + "i", head, pos)[0]
        if esize < 8 or pos + esize > limit:
            raise InputError(f"NIfTI header extension at byte {pos} has an invalid size "
                             f"{esize} (corrupt header)", path)
        pos += esize


def _gunzip_prefix(data: bytes, limit: int) -> bytes:
    """Up to ``limit`` bytes decompressed from the start of a gzip stream, keeping what
    precedes a corrupt or truncated part (fed in small pieces, so an error at the end
    loses little)."""
    d = zlib.decompressobj(16 + zlib.MAX_WBITS)
    out = bytearray()
    for i in range(0, len(data), 256):
        try:
            out += d.decompress(data[i:i + 256], limit - len(out))
        except zlib.error:
            break
        if len(out) >= limit or d.eof:
            break
    return bytes(out)


def _intus_extension(header) -> dict[str, Any]:
    for ext in header.extensions:
        if ext.get_code() != _EXT_CODE:
            continue
        try:
            raw = ext.get_content()
            text = raw.decode("utf-8").rstrip("\x00 ") if isinstance(raw, bytes) else str(raw)
            d = json.loads(text)
        except (ValueError, UnicodeDecodeError, AttributeError):
            continue
        if isinstance(d, dict) and isinstance(d.get(_EXT_KEY), dict):
            return d[_EXT_KEY]
    return {}


def _ras_affine(img, warnings: list[str]) -> NDArray[np.float64]:
    """(i, j, k) -> RAS mm: sform if coded, else qform if coded, else NIfTI method 1."""
    hdr = img.header
    sform, scode = hdr.get_sform(coded=True)
    if sform is not None and int(scode) > 0:
        aff = np.asarray(sform, dtype=np.float64)
    else:
        qform, qcode = hdr.get_qform(coded=True)
        if qform is not None and int(qcode) > 0:
            aff = np.asarray(qform, dtype=np.float64)
        else:
            zooms = np.asarray(hdr.get_zooms()[:3], dtype=np.float64)
            zooms = np.concatenate([zooms, np.ones(3 - len(zooms))])
            zooms[zooms <= 0] = 1.0
            aff = np.diag([*zooms, 1.0])
            warnings.append("no sform or qform orientation in the file: assumed axes along "
                            "scanner x, y, z (NIfTI method 1) with the origin at voxel 0; "
                            "left/right may be wrong")
    try:
        unit = hdr.get_xyzt_units()[0]
    except (KeyError, ValueError, TypeError):
        unit = "unknown"
        warnings.append(f"unknown spatial unit code {int(hdr['xyzt_units'])} in the header: "
                        "assumed mm")
    scale = _UNIT_TO_MM.get(unit, 1.0)
    if scale != 1.0:
        aff = aff.copy()
        aff[:3, :] *= scale
    return aff


def _trusted_lps(ext: dict[str, Any], lps_header: NDArray[np.float64]) -> NDArray[np.float64]:
    """The exact float64 affine from our extension if it still matches the header."""
    try:
        exact = np.asarray(ext["affine_lps"], dtype=np.float64).reshape(4, 4)
    except (KeyError, ValueError, TypeError):
        return lps_header
    tol = 1e-5 * max(1.0, float(np.abs(lps_header).max()))
    if np.all(np.isfinite(exact)) and np.allclose(exact, lps_header, rtol=0, atol=tol):
        return exact
    return lps_header


def _scaled(raw: NDArray, slope: float | None, inter: float | None) -> NDArray:
    """Apply ``raw * slope + inter``; integer in, integer scaling -> integer out (exact)."""
    if slope is None and inter is None:
        return raw
    slope = 1.0 if slope is None or not np.isfinite(slope) or slope == 0 else float(slope)
    inter = 0.0 if inter is None or not np.isfinite(inter) else float(inter)
    if slope == 1.0 and inter == 0.0:
        return raw
    if raw.size:
        with np.errstate(over="ignore", invalid="ignore"):
            amax = float(np.nanmax(np.abs(raw.astype(np.float64, copy=False))))
            bound = amax * abs(slope) + abs(inter)
        if not np.isfinite(bound):
            raise InputError(f"scl_slope {slope:g} / scl_inter {inter:g} map the stored values "
                             "beyond the range of real numbers: the header is corrupt")
    else:
        bound = abs(inter)
    if np.issubdtype(raw.dtype, np.integer) and slope.is_integer() and inter.is_integer() \
            and bound < 2.0**62:
        out = raw.astype(np.int64) * int(slope) + int(inter)
        lo, hi = (int(out.min()), int(out.max())) if out.size else (0, 0)
        for dt in (raw.dtype, np.dtype(np.int16), np.dtype(np.int32)):
            info = np.iinfo(dt)
            if info.min <= lo and hi <= info.max:
                return out.astype(dt)
        return out.astype(np.float64)
    dt = np.float64 if raw.dtype in (np.float64, np.int32, np.uint32, np.int64, np.uint64) else np.float32
    if bound > float(np.finfo(np.float32).max):
        dt = np.float64
    return (raw.astype(dt) * dt(slope) + dt(inter)).astype(dt)


def _check_declared_size(img, shape: tuple[int, ...], dtype: np.dtype, path: Path) -> None:
    """Refuse, before anything is allocated, a header whose voxel data cannot be in the file:
    a non-finite or negative ``vox_offset``, more bytes than an uncompressed file holds (or
    than deflate can expand a ``.gz`` file to), or more than the memory cap."""
    nbytes = int(np.prod(shape, dtype=object)) * int(dtype.itemsize)
    check_image_bytes(nbytes, f"{'x'.join(str(s) for s in shape)} voxels of {dtype}", path)
    try:
        offset = float(img.header["vox_offset"])
    except (KeyError, ValueError, TypeError):
        offset = 0.0
    if not np.isfinite(offset) or offset < 0 or offset > 2.0**62:
        raise InputError(f"NIfTI header has an invalid vox_offset {offset!r}", path)
    image_file = img.file_map["image"].filename or str(path)
    try:
        size = Path(image_file).stat().st_size
    except OSError as e:
        raise InputError(f"cannot read the NIfTI voxel data: {e.strerror or e}", image_file) from e
    gz = str(image_file).lower().endswith((".gz", ".bz2", ".zst"))
    if gz:
        if nbytes > DEFLATE_MAX_RATIO * size + (1 << 16):
            raise InputError(f"the header declares {nbytes} bytes of voxel data, more than this "
                             f"{size}-byte compressed file can hold (corrupt or truncated)", path)
    elif int(offset) + nbytes > size:
        raise InputError(f"NIfTI file is truncated: the header declares {nbytes} bytes of voxel "
                         f"data at offset {int(offset)}, the file has {size} bytes", path)


def _read_array(img, path: Path, warnings: list[str]) -> NDArray:
    """Scaled data as an ``[k, j, i]`` native-endian writable array (3-D)."""
    hdr = img.header
    dtype = hdr.get_data_dtype()
    if dtype.fields is not None or dtype.kind == "c":
        raise UnsupportedFormatError(f"NIfTI data type {dtype} (RGB / complex / vector) is not "
                                     "a scalar image", path)
    shape = tuple(int(s) for s in img.shape)
    if len(shape) > 5 or any(s <= 0 for s in shape):
        raise InputError(f"NIfTI image has unusable dimensions {shape}", path)
    if len(shape) == 5 and shape[4] > 1:
        raise UnsupportedFormatError(f"NIfTI image has {shape[4]} values per voxel "
                                     f"(dimensions {shape}); only scalar images are read", path)
    _check_declared_size(img, shape, dtype, path)
    try:
        raw = np.asarray(img.dataobj.get_unscaled())
    except _read_errors() as e:
        raise InputError(f"NIfTI voxel data is truncated or unreadable: {e}", path) from e
    except Exception as e:  # noqa: BLE001 - nibabel on hostile offsets / sizes (OverflowError...)
        raise InputError(f"NIfTI voxel data is unreadable ({type(e).__name__}: {e})", path) from e
    if raw.ndim > 3:
        n = int(np.prod(raw.shape[3:]))
        if n > 1:
            warnings.append(f"the file holds {n} volumes (dimensions {shape}); only the first "
                            "volume was read")
        raw = raw.reshape(raw.shape[:3] + (-1,), order="F")[..., 0]
    while raw.ndim < 3:
        raw = raw[..., None]
    if raw.dtype.byteorder not in ("=", "|"):
        raw = raw.astype(raw.dtype.newbyteorder("="))
    # nibabel moves scl_slope / scl_inter from the loaded header into the array proxy
    slope, inter = getattr(img.dataobj, "slope", None), getattr(img.dataobj, "inter", None)
    data = _scaled(raw, slope, inter)
    arr = data.T  # [i, j, k] -> [k, j, i]: a view, C-contiguous for Fortran-ordered data
    if not arr.flags.writeable:
        arr = arr.copy()
    return np.ascontiguousarray(arr)


def _read(path: str | Path) -> tuple[NDArray, Geometry, dict[str, Any], dict[str, Any]]:
    p = Path(path)
    img = _load(p)
    warnings: list[str] = []
    arr = _read_array(img, p, warnings)
    ext = _intus_extension(img.header)
    try:
        lps = FLIP_4 @ _ras_affine(img, warnings)
        lps = _trusted_lps(ext, lps)
        geometry = Geometry.from_affine(lps)
    except InputError as e:
        raise InputError(f"NIfTI orientation is unusable: {e}", p) from e
    except (ValueError, np.linalg.LinAlgError) as e:
        raise InputError(f"NIfTI orientation is unusable: {e}", p) from e
    meta: dict[str, Any] = {"source": str(p), "format": "NIfTI"}
    descrip = img.header["descrip"]
    descrip = descrip.item() if hasattr(descrip, "item") else descrip
    if isinstance(descrip, bytes):
        descrip = descrip.decode("latin-1").strip("\x00 ").strip()
    if descrip:
        meta["description"] = str(descrip)
    if warnings:
        meta["warnings"] = warnings
    return arr, geometry, meta, ext


def read_image(path: str | Path) -> Image:
    """Read a NIfTI file as an :class:`Image` ``[k, j, i]`` in LPS geometry (see module doc)."""
    arr, geometry, meta, ext = _read(path)
    return Image(arr, geometry, name=_stem(Path(path)), modality=str(ext.get("modality", "")),
                 metadata=meta)


def read_labels(path: str | Path, table: LabelTable | None = None) -> LabelMap:
    """Read a NIfTI label map (integer values 0..255) as a uint8 :class:`LabelMap`.

    ``table`` None: the table saved by :func:`write_labels` when the file has one, else
    :meth:`LabelTable.default_for` the values present.
    """
    p = Path(path)
    arr, geometry, meta, ext = _read(p)
    if arr.dtype != np.uint8:
        if arr.size and np.issubdtype(arr.dtype, np.floating) and not np.all(np.isfinite(arr)):
            raise InputError("label map holds NaN or infinite values", p)
        lo, hi = (float(arr.min()), float(arr.max())) if arr.size else (0.0, 0.0)
        if lo < 0 or hi > 255:
            raise InputError(f"label map values {lo:g}..{hi:g} are outside 0..255", p)
        if np.issubdtype(arr.dtype, np.floating) and not np.all(arr == np.round(arr)):
            raise InputError("label map holds non-integer values", p)
        arr = arr.astype(np.uint8)
    if table is None:
        saved = ext.get("labels")
        if isinstance(saved, list):
            try:
                table = LabelTable.from_list(saved)
            except (InputError, KeyError, TypeError, ValueError):
                table = None
        if table is None:
            table = LabelTable.default_for(np.unique(arr))
    return LabelMap(arr, geometry, table, name=_stem(p), provenance={"source": str(p), **(
        {"warnings": meta["warnings"]} if "warnings" in meta else {})})


# -- writing ----------------------------------------------------------------------------------
def _storable(a: NDArray) -> NDArray:
    """``a`` in a dtype NIfTI stores without scaling (values unchanged)."""
    if a.dtype == bool:
        return a.astype(np.uint8)
    if a.dtype == np.float16:
        return a.astype(np.float32)
    if a.dtype.kind in "iu" and a.dtype.itemsize == 8:
        if a.size == 0:
            return a.astype(np.int32)
        lo, hi = int(a.min()), int(a.max())
        for dt in (np.int32, np.uint32):
            if np.iinfo(dt).min <= lo and hi <= np.iinfo(dt).max:
                return a.astype(dt)
        return a  # nibabel writes 64-bit integers (with a compatibility warning)
    if a.dtype.kind not in "iuf":
        raise InputError(f"cannot write data of type {a.dtype} to NIfTI")
    if a.dtype.byteorder not in ("=", "|"):
        return a.astype(a.dtype.newbyteorder("="))
    return a


def _write(array: NDArray, geometry: Geometry, path: str | Path, ext: dict[str, Any],
           description: str = "", intent: int | None = None) -> None:
    nib = _nib()
    p = Path(path)
    name = p.name.lower()
    if not name.endswith((".nii", ".nii.gz")):
        raise InputError("NIfTI files must end in .nii or .nii.gz", p)
    data = _storable(np.asarray(array)).T  # [k, j, i] -> [i, j, k]
    ras = FLIP_4 @ geometry.affine
    hdr = nib.Nifti1Header()
    hdr.set_data_dtype(data.dtype)
    img = nib.Nifti1Image(data, ras, header=hdr)
    img.set_sform(ras, code=XFORM_SCANNER_ANAT)
    img.set_qform(ras, code=XFORM_SCANNER_ANAT)
    h = img.header
    h.set_xyzt_units("mm", "sec")
    h.set_slope_inter(1.0, 0.0)
    if intent is not None:
        h.set_intent(intent)  # 1002 = NIFTI_INTENT_LABEL
    if description:
        h["descrip"] = description.encode("ascii", "replace")[:79]
    payload = {_EXT_KEY: {"version": 1, "affine_lps": geometry.affine.tolist(), **ext}}
    h.extensions.append(nib.nifti1.Nifti1Extension(_EXT_CODE, json.dumps(payload).encode("utf-8")))
    try:
        with atomic_path(p) as tmp:
            nib.save(img, str(tmp))
    except OSError as e:
        raise InputError(f"cannot write NIfTI file: {e}", p) from e


def write_image(image: Image, path: str | Path) -> None:
    """Write ``image`` as NIfTI-1 (gzip when ``path`` ends in ``.nii.gz``), atomically.

    The dtype is kept (bool -> uint8, float16 -> float32, int64 -> int32 when it fits);
    geometry in sform + qform (code 1) and, exactly, in the Intus header extension.
    Colour (RGB) images are refused with :class:`InputError` (not written as a volume of
    the wrong shape).
    """
    if getattr(image, "rgb", False):
        raise InputError(f"{image.name!r} is a colour (RGB) image: Intus cannot save it as NIfTI "
                         "yet; keep the DICOM file it came from, or save its luminance "
                         "(image.grayscale('luminance'))", Path(path))
    description = str((image.metadata or {}).get("description") or image.name)
    _write(image.array, image.geometry, path, {"name": image.name, "modality": image.modality},
           description=description)


def write_labels(labelmap: LabelMap, path: str | Path) -> None:
    """Write ``labelmap`` as a uint8 NIfTI-1 label map (intent "label") with its table."""
    arr = np.asarray(labelmap.array)
    if arr.dtype != np.uint8:
        arr = arr.astype(np.uint8)
    _write(arr, labelmap.geometry, path, {"name": labelmap.name, "labels": labelmap.table.to_list()},
           description=labelmap.name, intent=INTENT_LABEL)
