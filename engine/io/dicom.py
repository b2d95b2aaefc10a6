"""DICOM reading: list the series of a file or folder, load a volume or a DXA scan.

* :func:`scan` parses each file's header once (pydicom, ``stop_before_pixels``) and keeps
  what reading the pixels needs later (:class:`DicomFile`), grouped by
  SeriesInstanceUID into :class:`SeriesInfo`.
* :func:`plan_series` orders the frames of a series along the slice normal and checks
  the geometry (sizes, orientations, pixel spacing, slice spacing, duplicates);
  :func:`read_series` reads the pixels into one volume.
* :func:`load` picks a series (by UID, else the largest volume, else a DXA pair) and
  :func:`read_dxa` reads a bone / soft-tissue pair or a two-frame DXA file.

World frame: DICOM patient coordinates (LPS, mm), the Intus frame. For a slice with
ImageOrientationPatient ``(r, c)`` the array axis ``i`` (columns) runs along ``r``, ``j``
(rows) along ``c``; ``k`` runs along the slice normal ``r x c`` (slices are sorted by their
ImagePositionPatient projected on it). DICOM PixelSpacing is ``[row spacing, column
spacing]`` = ``[spacing_j, spacing_i]``.

Speed: for uncompressed little-endian files the pixel bytes are read straight from the
file at the offset found while parsing the header, into the preallocated volume; other
transfer syntaxes go through pydicom's pixel handlers (pylibjpeg, pyjpegls, Pillow).
"""
from __future__ import annotations

import os
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
from numpy.typing import NDArray

from ..dxa import DxaScan, coronal_geometry
from ..errors import InputError, UnsupportedFormatError
from ..geometry import Geometry
from ..image import SPACING_ASSUMED, Image
from ..jobs import CancelToken, Progress, no_progress
from .limits import check_image_bytes, nonregular_reason, open_bounded, skipped_entries_warning

__all__ = [
    "DicomFile", "FrameInfo", "SeriesInfo", "SeriesPlan", "SliceRef", "DxaScan",
    "scan", "load", "plan_series", "read_series", "read_dxa", "read_file",
]

_EXPLICIT_LE = "1.2.840.10008.1.2.1"
_IMPLICIT_LE = "1.2.840.10008.1.2"
_NATIVE_LE = (_EXPLICIT_LE, _IMPLICIT_LE)
_PIXEL_TAGS = {0x7FE00010: "PixelData", 0x7FE00008: "FloatPixelData",
               0x7FE00009: "DoubleFloatPixelData"}
_LONG_VRS = {b"OB", b"OD", b"OF", b"OL", b"OV", b"OW", b"SQ", b"SV", b"UC", b"UN", b"UR",
             b"UT", b"UV"}
_COLOUR = ("RGB", "YBR_FULL", "YBR_FULL_422", "YBR_ICT", "YBR_RCT", "YBR_PARTIAL_420",
           "PALETTE COLOR", "ARGB", "CMYK", "HSV")
#: colour PhotometricInterpretations read as RGB images (3 samples; PALETTE COLOR: 1)
_READ_COLOUR = ("RGB", "YBR_FULL", "YBR_FULL_422", "YBR_ICT", "YBR_RCT", "YBR_PARTIAL_420",
                "PALETTE COLOR")

#: tolerated jitter of slice positions and pixel spacings, relative to the spacing (1 %)
SPACING_TOL = 0.01
#: tolerance on direction cosines
ORIENTATION_TOL = 1e-3


# -- per-file information -------------------------------------------------------------------
@dataclass
class FrameInfo:
    """Per-frame values of a multi-frame file (from functional groups); ``None`` = not given."""

    ipp: tuple[float, float, float] | None = None
    iop: tuple[float, ...] | None = None
    pixel_spacing: tuple[float, float] | None = None
    thickness: float | None = None
    slope: float | None = None
    intercept: float | None = None
    label: str = ""


@dataclass
class DicomFile:
    """What :func:`scan` keeps of one DICOM image file (header values, pixel data location)."""

    path: Path
    transfer_syntax: str
    sop_class: str
    series_uid: str
    rows: int
    cols: int
    n_frames: int = 1
    samples: int = 1
    photometric: str = "MONOCHROME2"
    bits_allocated: int = 16
    bits_stored: int = 16
    pixel_representation: int = 0
    pixel_tag: str = "PixelData"
    #: byte offset of the Pixel Data value in the file and its length (None: undefined)
    pixel_offset: int | None = None
    pixel_length: int | None = None
    instance_number: int | None = None
    acquisition_number: int | None = None
    ipp: tuple[float, float, float] | None = None
    iop: tuple[float, ...] | None = None
    pixel_spacing: tuple[float, float] | None = None
    imager_pixel_spacing: tuple[float, float] | None = None
    thickness: float | None = None
    spacing_between: float | None = None
    grid_offsets: tuple[float, ...] | None = None
    slope: float = 1.0
    intercept: float = 0.0
    has_modality_lut: bool = False
    frames: list[FrameInfo] | None = None
    modality: str = ""
    series_description: str = ""
    series_number: int | None = None
    text: str = ""
    frame_labels: tuple[str, ...] = ()
    patient: dict[str, Any] = field(default_factory=dict)
    #: a problem found while scanning that makes the pixels unreadable (truncation...)
    problem: str | None = None

    @property
    def frame_bytes(self) -> int:
        if self.photometric == "YBR_FULL_422" and self.samples == 3 and self.transfer_syntax in _NATIVE_LE:
            # native 4:2:2: Y1 Y2 Cb Cr for each pair of pixels (2 samples per pixel)
            return self.rows * ((self.cols + 1) // 2) * 4 * self.bits_allocated // 8
        return self.rows * self.cols * self.samples * self.bits_allocated // 8

    @property
    def in_plane_spacing(self) -> tuple[float, float] | None:
        """(row, column) spacing in mm: PixelSpacing, else ImagerPixelSpacing (positive)."""
        return _positive(self.pixel_spacing) or _positive(self.imager_pixel_spacing)

    @property
    def is_colour(self) -> bool:
        return self.samples != 1 or self.photometric.upper() in _COLOUR

    @property
    def fast(self) -> bool:
        """Pixels can be read straight from the file (uncompressed little endian)."""
        return (self.transfer_syntax in _NATIVE_LE and self.pixel_tag == "PixelData"
                and self.pixel_offset is not None and self.pixel_length is not None
                and self.bits_allocated in (8, 16, 32) and self.problem is None
                and not self.has_modality_lut)

    @property
    def raw_dtype(self) -> np.dtype:
        """numpy dtype of the stored values (little endian)."""
        if self.pixel_tag == "FloatPixelData":
            return np.dtype("<f4")
        if self.pixel_tag == "DoubleFloatPixelData":
            return np.dtype("<f8")
        if self.bits_allocated == 1:
            return np.dtype(np.uint8)
        kind = "i" if self.pixel_representation == 1 else "u"
        return np.dtype(f"<{kind}{max(self.bits_allocated // 8, 1)}")


@dataclass
class SeriesInfo:
    """One series found by :func:`scan`: its files and what lists it in ``intus info``."""

    uid: str
    description: str
    modality: str
    number: int | None
    n_files: int
    n_frames: int
    rows: int
    cols: int
    files: list[DicomFile]
    source: Path
    is_dxa: bool = False
    skipped: int = 0
    warnings: list[str] = field(default_factory=list)

    def label(self) -> str:
        """Short human label: ``series 3 ('T1 AX') of folder X``."""
        num = "?" if self.number is None else str(self.number)
        return f"series {num} ({self.description!r}) of {self.source}"

    def summary(self) -> dict[str, Any]:
        """JSON-able facts; ``size`` is ``[columns, rows]`` (x, y)."""
        return {"uid": self.uid, "number": self.number, "description": self.description,
                "modality": self.modality, "files": self.n_files, "frames": self.n_frames,
                "size": [self.cols, self.rows], "is_dxa": self.is_dxa}


# -- small parsing helpers ------------------------------------------------------------------
def _values(value: Any) -> list[Any]:
    """A DICOM value as a list (multi-valued elements are sequences, strings are not)."""
    if isinstance(value, (str, bytes)):
        return [value]
    try:
        return list(value)
    except TypeError:
        return [value]


def _floats(value: Any, n: int | None = None) -> tuple[float, ...] | None:
    """Finite floats of a (multi-)value, ``None`` when absent, malformed or not ``n`` long."""
    if value is None or value == "":
        return None
    try:
        vals = [float(v) for v in _values(value)]
    except (TypeError, ValueError):
        return None
    if not vals or (n is not None and len(vals) != n) or not all(np.isfinite(vals)):
        return None
    return tuple(vals)


def _positive(v: tuple[float, ...] | None) -> Any:
    """``v`` when all its values are positive, else ``None``."""
    return v if v is not None and all(x > 0 for x in v) else None


def _float(value: Any) -> float | None:
    v = _floats(value)
    return None if not v else v[0]


def _int(value: Any) -> int | None:
    try:
        return None if value is None or value == "" else int(value)
    except (TypeError, ValueError, OverflowError):
        try:
            return int(float(value))
        except (TypeError, ValueError, OverflowError):  # "inf", "nan"
            return None


def _text(value: Any) -> str:
    if value is None:
        return ""
    return "\\".join(str(v) for v in _values(value))


def _get(ds: Any, keyword: str) -> Any:
    """``ds.keyword`` or ``None``, tolerating malformed values."""
    try:
        return ds.get(keyword, None)
    except Exception:  # a value pydicom cannot convert
        return None


def _first_item(ds: Any, keyword: str) -> Any:
    seq = _get(ds, keyword)
    try:
        return seq[0] if seq else None
    except Exception:
        return None


def _looks_like_dicom(path: Path) -> tuple[bool, bool]:
    """(is DICOM, has the 128-byte preamble + ``DICM``). Files without preamble are accepted
    when they start with a group 0002 / 0008 element."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(132)
    except OSError as exc:
        raise InputError(f"cannot read file: {exc.strerror or exc}", path) from exc
    if len(head) == 132 and head[128:132] == b"DICM":
        return True, True
    if len(head) >= 8:
        group, elem = struct.unpack("<HH", head[:4])
        if group in (0x0002, 0x0008) and elem <= 0x0020:
            vr = head[4:6]
            implicit_len = struct.unpack("<I", head[4:8])[0]
            if (vr.isalpha() and vr.isupper()) or implicit_len < 1024:
                return True, False
    return False, False


def _parse_pixel_header(fp, transfer_syntax: str) -> tuple[str | None, int | None, int | None]:
    """At the start of the pixel element (``fp.tell()`` after ``stop_before_pixels``):
    (pixel keyword or None, value offset, value length or None when undefined)."""
    pos = fp.tell()
    head = fp.read(12)
    if len(head) < 8:
        return None, None, None
    group, elem = struct.unpack("<HH", head[:4])
    tag = group << 16 | elem
    if tag not in _PIXEL_TAGS:
        return None, None, None
    if transfer_syntax == _IMPLICIT_LE:
        length = struct.unpack("<I", head[4:8])[0]
        offset = pos + 8
    else:
        vr = head[4:6]
        if vr in _LONG_VRS:
            if len(head) < 12:
                return _PIXEL_TAGS[tag], None, None
            length = struct.unpack("<I", head[8:12])[0]
            offset = pos + 12
        else:
            length = struct.unpack("<H", head[6:8])[0]
            offset = pos + 8
    return _PIXEL_TAGS[tag], offset, None if length == 0xFFFFFFFF else length


def _frame_infos(ds: Any, max_frames: int) -> list[FrameInfo] | None:
    """Per-frame values from Shared / Per-frame Functional Groups (Enhanced MR/CT...).

    Raises ``ValueError`` when NumberOfFrames exceeds ``max_frames`` (what the file's size
    can hold), before any per-frame work."""
    per_frame = _get(ds, "PerFrameFunctionalGroupsSequence")
    shared = _first_item(ds, "SharedFunctionalGroupsSequence")
    if not per_frame and shared is None:
        return None

    def values(group: Any) -> FrameInfo:
        fi = FrameInfo()
        if group is None:
            return fi
        pos = _first_item(group, "PlanePositionSequence")
        if pos is not None:
            fi.ipp = _floats(_get(pos, "ImagePositionPatient"), 3)  # type: ignore[assignment]
        ori = _first_item(group, "PlaneOrientationSequence")
        if ori is not None:
            fi.iop = _floats(_get(ori, "ImageOrientationPatient"), 6)
        meas = _first_item(group, "PixelMeasuresSequence")
        if meas is not None:
            fi.pixel_spacing = _floats(_get(meas, "PixelSpacing"), 2)  # type: ignore[assignment]
            fi.thickness = _float(_get(meas, "SliceThickness"))
        tr = _first_item(group, "PixelValueTransformationSequence")
        if tr is not None:
            fi.slope = _float(_get(tr, "RescaleSlope"))
            fi.intercept = _float(_get(tr, "RescaleIntercept"))
        content = _first_item(group, "FrameContentSequence")
        if content is not None:
            fi.label = " ".join(_text(_get(content, k)) for k in ("FrameLabel", "FrameComments")).strip()
        return fi

    base = values(shared)
    n = _int(_get(ds, "NumberOfFrames")) or 1
    if n > max_frames:
        raise ValueError(f"NumberOfFrames {n} is more than a file of this size can hold")
    out = []
    for f in range(n):
        item = per_frame[f] if per_frame and f < len(per_frame) else None
        fi = values(item)
        for name in ("ipp", "iop", "pixel_spacing", "thickness", "slope", "intercept"):
            if getattr(fi, name) is None:
                setattr(fi, name, getattr(base, name))
        fi.label = fi.label or base.label
        out.append(fi)
    return out


def _patient(get: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    sex = _text(get("PatientSex")).strip().upper()
    if sex in ("F", "M", "O"):
        out["sex"] = sex
    age = _text(get("PatientAge")).strip()
    if age:
        out["age"] = age
    size = _float(get("PatientSize"))
    if size is not None and size > 0:
        out["height_m"] = size
    weight = _float(get("PatientWeight"))
    if weight is not None and weight > 0:
        out["weight_kg"] = weight
    position = _text(get("PatientPosition")).strip().upper()
    if position:  # HFS, HFP, FFS... (engine.fitting.frame): metadata "patient_position"
        out["position"] = position
    return out


# Tags the fast header parser keeps: tag -> (keyword, binary unsigned short?)
_WANTED: dict[int, tuple[str, bool]] = {
    0x00080005: ("SpecificCharacterSet", False), 0x00080008: ("ImageType", False),
    0x00080016: ("SOPClassUID", False), 0x00080060: ("Modality", False),
    0x00080070: ("Manufacturer", False), 0x00081030: ("StudyDescription", False),
    0x0008103E: ("SeriesDescription", False), 0x00081090: ("ManufacturerModelName", False),
    0x00082111: ("DerivationDescription", False), 0x00100040: ("PatientSex", False),
    0x00101010: ("PatientAge", False), 0x00101020: ("PatientSize", False),
    0x00101030: ("PatientWeight", False), 0x00180050: ("SliceThickness", False),
    0x00185100: ("PatientPosition", False),
    0x00180088: ("SpacingBetweenSlices", False), 0x00181030: ("ProtocolName", False),
    0x00181164: ("ImagerPixelSpacing", False), 0x00182002: ("FrameLabelVector", False),
    0x0020000E: ("SeriesInstanceUID", False), 0x00200011: ("SeriesNumber", False),
    0x00200012: ("AcquisitionNumber", False),
    0x00200013: ("InstanceNumber", False), 0x00200032: ("ImagePositionPatient", False),
    0x00200037: ("ImageOrientationPatient", False), 0x00204000: ("ImageComments", False),
    0x00280002: ("SamplesPerPixel", True), 0x00280004: ("PhotometricInterpretation", False),
    0x00280008: ("NumberOfFrames", False), 0x00280010: ("Rows", True),
    0x00280011: ("Columns", True), 0x00280030: ("PixelSpacing", False),
    0x00280100: ("BitsAllocated", True), 0x00280101: ("BitsStored", True),
    0x00280103: ("PixelRepresentation", True), 0x00281052: ("RescaleIntercept", False),
    0x00281053: ("RescaleSlope", False), 0x3004000C: ("GridFrameOffsetVector", False),
}
#: elements whose content the fast parser does not interpret: the file goes through pydicom
_NEEDS_PYDICOM = {0x00283000, 0x52009229, 0x52009230}
_SIMPLE_CHARSETS = ("", "ISO_IR 6", "ISO_IR 100", "ISO_IR 192", "ISO 2022 IR 6")


class _Unparsed(Exception):
    """The fast header parser met something it leaves to pydicom."""


class _Truncated(Exception):
    """An element of the header runs past the end of the file."""


def _skip_undefined(buf: bytes, pos: int, implicit: bool) -> int:
    """Position after an undefined-length sequence starting at ``pos`` (first item tag)."""
    unpack = struct.unpack_from
    while True:
        if pos + 8 > len(buf):
            raise _Unparsed("sequence runs past the buffer")
        group, elem, length = unpack("<HHI", buf, pos)
        pos += 8
        if (group, elem) == (0xFFFE, 0xE0DD):  # sequence delimiter
            return pos
        if (group, elem) != (0xFFFE, 0xE000):
            raise _Unparsed("unexpected element in a sequence")
        if length != 0xFFFFFFFF:
            pos += length
            continue
        # undefined-length item: walk its elements to the item delimiter
        while True:
            if pos + 8 > len(buf):
                raise _Unparsed("item runs past the buffer")
            group, elem = unpack("<HH", buf, pos)
            if (group, elem) == (0xFFFE, 0xE00D):
                pos += 8
                break
            pos, length, vr, _tag = _element(buf, pos, implicit)
            if length is None:  # nested undefined-length sequence
                if vr is not None and vr != b"SQ":
                    raise _Unparsed("undefined length outside a sequence")
                pos = _skip_undefined(buf, pos, implicit)


def _element(buf: bytes, pos: int, implicit: bool) -> tuple[int, int | None, bytes | None, int]:
    """Parse the element at ``pos``: (next position, value length or None when undefined,
    VR bytes or None, tag). For undefined length the position is that of the value."""
    if pos + 8 > len(buf):
        raise _Unparsed("element header past the buffer")
    group, elem = struct.unpack_from("<HH", buf, pos)
    tag = group << 16 | elem
    if implicit:
        length = struct.unpack_from("<I", buf, pos + 4)[0]
        vr = None
        pos += 8
    else:
        vr = buf[pos + 4:pos + 6]
        if vr in _LONG_VRS:
            if pos + 12 > len(buf):
                raise _Unparsed("element header past the buffer")
            length = struct.unpack_from("<I", buf, pos + 8)[0]
            pos += 12
        elif len(vr) == 2 and 65 <= vr[0] <= 90 and 65 <= vr[1] <= 90:
            length = struct.unpack_from("<H", buf, pos + 6)[0]
            pos += 8
        else:
            raise _Unparsed("not an explicit VR")
    if length == 0xFFFFFFFF:
        return pos, None, vr, tag
    return pos + length, length, vr, tag


def _fast_header(path: Path, file_size: int) -> tuple[dict[str, Any], str, str | None, int | None, int | None, int] | None:
    """Minimal header parse of a file with a preamble in (explicit/implicit) VR little endian
    or an encapsulated syntax: (values by keyword, transfer syntax, pixel keyword, pixel
    value offset, pixel value length, end of header). ``None``: leave it to pydicom."""
    chunk = 16384
    with open(path, "rb") as fh:
        buf = fh.read(chunk)
        while True:
            try:
                return _fast_parse(buf, file_size)
            except _Unparsed:
                if len(buf) >= file_size or len(buf) >= 4 << 20:
                    return None
                buf += fh.read(len(buf))


def _fast_parse(buf: bytes, file_size: int):
    unpack = struct.unpack_from
    if len(buf) < 144 or buf[128:132] != b"DICM":
        return None
    pos = 132
    ts = None
    media_sop = ""
    while pos + 8 <= len(buf):  # file meta: explicit VR little endian, group 0002
        group = unpack("<H", buf, pos)[0]
        if group != 0x0002:
            break
        nxt, length, vr, tag = _element(buf, pos, False)
        if length is None:
            return None
        if nxt > len(buf):
            raise _Truncated("the file meta information is cut off") if len(buf) >= file_size else _Unparsed("meta")
        if tag == 0x00020010:
            ts = buf[nxt - length:nxt].decode("ascii", "replace").strip(" \x00")
        elif tag == 0x00020002:
            media_sop = buf[nxt - length:nxt].decode("ascii", "replace").strip(" \x00")
        pos = nxt
    if ts is None:
        return None
    if ts in _NATIVE_LE:
        implicit = ts == _IMPLICIT_LE
    elif ts.startswith("1.2.840.10008.1.2.4") or ts == "1.2.840.10008.1.2.5":
        implicit = False
    else:
        return None  # big endian, deflated...
    values: dict[str, Any] = {"MediaStorageSOPClassUID": media_sop}
    n = len(buf)
    while True:
        if pos + 8 > n:
            if pos >= file_size:  # a header with no pixel data
                return values, ts, None, None, None, pos
            if n >= file_size:
                raise _Truncated("an element header is cut off")
            raise _Unparsed("buffer ends inside the header")
        start = pos
        pos, length, vr, tag = _element(buf, pos, implicit)
        if tag in _PIXEL_TAGS:
            return values, ts, _PIXEL_TAGS[tag], (pos - length if length is not None else pos), length, start
        if tag in _NEEDS_PYDICOM:
            return None
        if length is None:
            if vr == b"UN" or (not implicit and vr != b"SQ"):
                return None
            pos = _skip_undefined(buf, pos, implicit)
            continue
        if pos > n:
            if pos > file_size:
                raise _Truncated("an element value runs past the end of the file")
            raise _Unparsed("value past the buffer")
        want = _WANTED.get(tag)
        if want is None:
            continue
        raw = buf[pos - length:pos]
        keyword, binary = want
        if binary:
            if (vr is not None and vr not in (b"US", b"SS")) or length != 2:
                return None
            values[keyword] = unpack("<h" if vr == b"SS" else "<H", raw)[0]
            continue
        if vr in (b"SQ", b"OB", b"OW", b"UN"):
            return None
        cs = values.get("SpecificCharacterSet", "")
        text = raw.decode("utf-8" if "192" in cs else "latin-1").strip(" \x00")
        if keyword == "SpecificCharacterSet":
            if any(part.strip() not in _SIMPLE_CHARSETS for part in text.split("\\")):
                return None
        values[keyword] = text.split("\\") if "\\" in text else text


def _read_header(path: Path) -> DicomFile | str | None:
    """Header of one file: a :class:`DicomFile`; a string naming what it is when it is DICOM
    but holds no image; ``None`` when it is not DICOM. Raises :class:`InputError` on a
    DICOM file that cannot be parsed (truncated or corrupt header)."""
    is_dicom, has_preamble = _looks_like_dicom(path)
    if not is_dicom:
        return None
    try:
        file_size = path.stat().st_size
    except OSError as exc:
        raise InputError(f"cannot read file: {exc.strerror or exc}", path) from exc
    parsed = None
    if has_preamble:
        try:
            parsed = _fast_header(path, file_size)
        except _Truncated as exc:
            raise InputError(f"truncated DICOM file: the header is incomplete ({exc})", path) from None
        except (struct.error, UnicodeDecodeError, ValueError, _Unparsed):
            parsed = None
    if parsed is not None:
        values, ts, pixel_tag, offset, length, end_of_header = parsed
        return _build_file(path, values.get, ts, pixel_tag, offset, length, end_of_header,
                           file_size, frames=None)
    return _pydicom_header(path, has_preamble, file_size)


def _pydicom_header(path: Path, has_preamble: bool, file_size: int) -> DicomFile | str | None:
    import pydicom
    from pydicom.errors import InvalidDicomError

    try:
        with open_bounded(path) as fp:  # corrupt lengths must not allocate gigabytes
            ds = pydicom.dcmread(fp, stop_before_pixels=True, force=not has_preamble)
            meta = getattr(ds, "file_meta", None)
            ts = str(meta.get("TransferSyntaxUID", "")) if meta is not None else ""
            if not ts:
                implicit, little = getattr(ds, "original_encoding", (True, True))
                ts = _IMPLICIT_LE if implicit else (_EXPLICIT_LE if little else "1.2.840.10008.1.2.2")
            end_of_header = fp.tell()
            pixel_tag, offset, length = (None, None, None)
            if ts in _NATIVE_LE or ts.startswith("1.2.840.10008.1.2.4") or ts == "1.2.840.10008.1.2.5":
                pixel_tag, offset, length = _parse_pixel_header(fp, ts)
            else:  # big endian / deflated: pydicom decodes; assume the image has pixels
                pixel_tag = "PixelData"
    except InvalidDicomError as exc:
        if not has_preamble:
            return None
        raise InputError(f"not a readable DICOM file ({exc})", path) from exc
    except (EOFError, struct.error) as exc:
        raise InputError("truncated DICOM file: the header ends before it is complete", path) from exc
    except Exception as exc:
        if not has_preamble:
            return None
        raise InputError(f"cannot parse the DICOM header ({type(exc).__name__}: {exc})", path) from exc
    try:
        media_sop = _text(meta.get("MediaStorageSOPClassUID", "")) if meta is not None else ""
    except Exception:  # noqa: BLE001 - a file meta element pydicom cannot convert (unknown VR...)
        media_sop = ""

    def get(keyword: str) -> Any:
        return media_sop if keyword == "MediaStorageSOPClassUID" else _get(ds, keyword)

    frames, problem = None, None
    has_fg = get("PerFrameFunctionalGroupsSequence") is not None or get("SharedFunctionalGroupsSequence") is not None
    if has_fg or (_int(get("NumberOfFrames")) or 1) > 1:
        try:
            frames = _frame_infos(ds, _max_frames(file_size))
        except Exception as exc:  # malformed functional groups
            problem = f"unreadable per-frame functional groups ({exc})"
    f = _build_file(path, get, ts, pixel_tag, offset, length, end_of_header, file_size,
                    frames=frames, has_lut=bool(get("ModalityLUTSequence")))
    if isinstance(f, DicomFile) and problem and not f.problem:
        f.problem = problem
    return f


def _sop_name(uid: str) -> str:
    if not uid:
        return "no SOP class"
    try:
        from pydicom.uid import UID

        return UID(uid).name
    except Exception:
        return uid


def _is_image_sop(uid: str) -> bool:
    """SOP classes whose instances carry pixel data."""
    name = _sop_name(uid)
    return name.endswith("Image Storage") or name in ("Segmentation Storage", "RT Dose Storage")


def _build_file(path: Path, get: Any, ts: str, pixel_tag: str | None, offset: int | None,
                length: int | None, end_of_header: int, file_size: int, *,
                frames: list[FrameInfo] | None, has_lut: bool = False) -> DicomFile | str:
    """A :class:`DicomFile` from header values (``get(keyword)``), or why there is none."""
    rows, cols = _int(get("Rows")), _int(get("Columns"))
    sop = _text(get("SOPClassUID")).strip()
    if pixel_tag is None or not rows or not cols:
        media_sop = _text(get("MediaStorageSOPClassUID")).strip()
        if pixel_tag is None and end_of_header >= file_size and (
                (rows and cols) or _is_image_sop(media_sop) or _is_image_sop(sop)
                or (media_sop and sop and media_sop != sop)):
            return "truncated DICOM file: the header or the image ends early (no pixel data)"
        return f"DICOM without an image ({_sop_name(sop or media_sop)})"
    n_frames_raw = get("NumberOfFrames")
    n_frames = _int(n_frames_raw) if n_frames_raw not in (None, "") else 1
    if n_frames is None or n_frames < 1:
        n_frames = 0
    f = DicomFile(
        path=path, transfer_syntax=ts, sop_class=sop,
        series_uid=_text(get("SeriesInstanceUID")).strip(),
        rows=rows, cols=cols, n_frames=n_frames or 1,
        samples=_int(get("SamplesPerPixel")) or 1,
        photometric=_text(get("PhotometricInterpretation")).strip().upper() or "MONOCHROME2",
        bits_allocated=_int(get("BitsAllocated")) or 16,
        pixel_representation=_int(get("PixelRepresentation")) or 0,
        pixel_tag=pixel_tag, pixel_offset=offset, pixel_length=length,
        instance_number=_int(get("InstanceNumber")),
        acquisition_number=_int(get("AcquisitionNumber")),
        ipp=_floats(get("ImagePositionPatient"), 3),  # type: ignore[arg-type]
        iop=_floats(get("ImageOrientationPatient"), 6),
        pixel_spacing=_floats(get("PixelSpacing"), 2),  # type: ignore[arg-type]
        imager_pixel_spacing=_floats(get("ImagerPixelSpacing"), 2),  # type: ignore[arg-type]
        thickness=_float(get("SliceThickness")),
        spacing_between=_float(get("SpacingBetweenSlices")),
        grid_offsets=_floats(get("GridFrameOffsetVector")),
        modality=_text(get("Modality")).strip(),
        series_description=_text(get("SeriesDescription")).strip(),
        series_number=_int(get("SeriesNumber")),
        patient=_patient(get),
        frames=frames,
        has_modality_lut=has_lut,
    )
    f.bits_stored = _int(get("BitsStored")) or f.bits_allocated
    slope, intercept = _float(get("RescaleSlope")), _float(get("RescaleIntercept"))
    f.slope = 1.0 if slope is None or slope == 0 else slope
    f.intercept = 0.0 if intercept is None else intercept
    f.text = " ".join(_text(get(k)) for k in (
        "SeriesDescription", "ImageType", "ImageComments", "DerivationDescription",
        "ProtocolName", "StudyDescription", "Manufacturer", "ManufacturerModelName")).lower()
    labels = get("FrameLabelVector")
    if labels:
        f.frame_labels = tuple(str(v).strip() for v in _values(labels))
    if frames and all(fr.label for fr in frames) and not f.frame_labels:
        f.frame_labels = tuple(fr.label for fr in frames)
    if n_frames == 0:
        f.problem = f"invalid NumberOfFrames {n_frames_raw!r}"
    f.problem = f.problem or _declared_size_problem(f, file_size)
    if f.problem is None and ts in _NATIVE_LE and offset is not None and f.pixel_tag == "PixelData":
        need = f.frame_bytes * f.n_frames if f.bits_allocated >= 8 else (f.rows * f.cols * f.n_frames + 7) // 8
        if length is not None and length < need:
            f.problem = (f"pixel data holds {length} bytes but {f.n_frames} frame(s) of "
                         f"{f.cols}x{f.rows} pixels need {need} (corrupt or truncated file)")
        elif offset + min(need, length if length is not None else need) > file_size:
            f.problem = "truncated DICOM file: the pixel data ends early"
    return f


#: BitsAllocated values Intus decodes
_BITS_ALLOCATED = (1, 8, 16, 32, 64)


def _max_frames(file_size: int) -> int:
    """Most frames a file of ``file_size`` bytes can hold (1-bit 1x1 frames, 8 per byte)."""
    return 8 * max(file_size, 0) + 8


def _declared_size_problem(f: DicomFile, file_size: int) -> str | None:
    """Why the image the header declares cannot be real or cannot be read, checked before
    anything is allocated: unsupported bit depth or samples, more frames than the file's
    bytes can hold, or a decoded size beyond :func:`~engine.io.limits.max_image_bytes`."""
    if f.pixel_tag == "PixelData" and f.bits_allocated not in _BITS_ALLOCATED:
        return f"unsupported BitsAllocated {f.bits_allocated} (Intus reads 1, 8, 16, 32 or 64)"
    if not 1 <= f.samples <= 4:
        return f"invalid SamplesPerPixel {f.samples}"
    if f.rows < 0 or f.cols < 0:
        return f"invalid image size {f.cols}x{f.rows}"
    available = f.pixel_length if f.pixel_length is not None else max(
        file_size - (f.pixel_offset or 0), 0)
    if f.transfer_syntax not in _NATIVE_LE and f.n_frames > 1 and f.n_frames * 8 > available:
        # encapsulated: every frame needs at least one 8-byte fragment item
        return (f"NumberOfFrames {f.n_frames} cannot fit in {available} bytes of pixel data "
                "(corrupt header)")
    if f.transfer_syntax in _NATIVE_LE and f.n_frames > _max_frames(available):
        return (f"NumberOfFrames {f.n_frames} cannot fit in {available} bytes of pixel data "
                "(corrupt header)")
    nbytes = f.rows * f.cols * f.samples * max(f.bits_allocated, 8) // 8 * f.n_frames
    try:
        check_image_bytes(nbytes, f"{f.n_frames} frame(s) of {f.cols}x{f.rows} pixels "
                                  f"({f.bits_allocated} bits, {f.samples} sample(s))")
    except InputError as e:
        return str(e)
    return None


def _iter_files(path: Path) -> tuple[list[Path], list[tuple[Path, str]]]:
    """Regular files under ``path`` (recursive, sorted) and the entries left unopened
    (dangling links, FIFOs, devices, unreadable files) with the reason for each."""
    out: list[Path] = []
    skipped: list[tuple[Path, str]] = []
    for root, dirs, files in os.walk(path, followlinks=False):
        dirs.sort()
        for name in sorted(files):
            p = Path(root) / name
            why = nonregular_reason(p)
            if why is None:
                out.append(p)
            elif why != "folder":  # a link to a folder: not followed, like os.walk
                skipped.append((p, why))
    return out, skipped


_DXA_WORDS = ("dxa", "dexa", "bmd", "densitom", "bone", "tissue", "idxa", "lunar", "hologic",
              "prodigy", "body composition")


def _is_dxa_file(f: DicomFile) -> bool:
    if f.n_frames > 2 or f.is_colour:
        return False
    if f.modality.upper() == "BMD":
        return True
    return f.modality.upper() in ("OT", "DX", "CR", "SC", "") and any(w in f.text for w in _DXA_WORDS)


def scan(path: str | Path, progress: Progress | None = None,
         cancel: CancelToken | None = None) -> list[SeriesInfo]:
    """Series of a DICOM file or folder (searched recursively), sorted by series number.

    Non-DICOM files and DICOM files without an image in a folder are skipped (counted in
    ``SeriesInfo.skipped`` and a warning). Raises :class:`InputError` for a path that does
    not exist, a folder without DICOM images, a single file that is not a DICOM image, or a
    DICOM file whose header is truncated or corrupt.
    """
    progress = progress or no_progress()
    cancel = cancel or CancelToken()
    root = Path(path)
    if not root.exists():
        raise InputError("no such file or folder", root)
    unopened: list[tuple[Path, str]] = []
    if root.is_dir():
        paths, unopened = _iter_files(root)
    else:
        why = nonregular_reason(root)
        if why is not None:
            raise InputError(f"cannot open as a DICOM file: {why}", root)
        paths = [root]
    if root.is_dir() and not paths:
        if unopened:
            raise InputError("no readable files in this folder: "
                             + skipped_entries_warning(unopened, root), root)
        raise InputError("the folder is empty: no DICOM files found", root)
    headers: list[DicomFile] = []
    not_dicom, no_image = 0, 0
    what_else: str | None = None
    for n, p in enumerate(paths):
        if n % 16 == 0:
            cancel.raise_if_cancelled()
            progress(n / len(paths), f"reading DICOM headers ({n}/{len(paths)})")
        try:
            h = _read_header(p)
        except InputError as exc:
            if p == root or not isinstance(exc.__cause__, OSError):
                raise
            unopened.append((p, exc.__cause__.strerror or type(exc.__cause__).__name__))
            continue
        if h is None:
            not_dicom += 1
        elif isinstance(h, str):
            no_image += 1
            what_else = h
            if h.startswith("truncated") or p == root:
                raise InputError(h, p)
        else:
            headers.append(h)
    if not root.is_dir() and not headers:
        raise InputError("not a DICOM file", root)
    if not headers:
        found = f"{not_dicom} non-DICOM file(s)" + (f", {no_image} DICOM file(s) without an image ({what_else})" if no_image else "")
        if unopened:
            found += "; " + skipped_entries_warning(unopened, root)
        raise InputError(f"no DICOM images in this folder ({found})", root)
    groups: dict[str, list[DicomFile]] = {}
    for h in headers:
        groups.setdefault(h.series_uid or f"no-series-uid:{h.path}", []).append(h)
    skipped = not_dicom + no_image
    out = []
    stacks: list[tuple[str, list[DicomFile], str, str | None]] = []
    for uid, files in groups.items():
        files.sort(key=lambda f: (f.instance_number if f.instance_number is not None else 1 << 30, str(f.path)))
        split = _interleaved_stacks(files)
        if split is None:
            stacks.append((uid, files, files[0].series_description, None))
            continue
        parts, why = split
        for k, part in enumerate(parts, 1):
            desc = (f"{part[0].series_description} " if part[0].series_description else "") + \
                f"(interleaved stack {k} of {len(parts)})"
            stacks.append((f"{uid}.stack{k}", part, desc, why))
    for uid, files, description, why in stacks:
        first = files[0]
        s = SeriesInfo(uid=uid, description=description, modality=first.modality,
                       number=first.series_number, n_files=len(files),
                       n_frames=sum(f.n_frames for f in files), rows=first.rows,
                       cols=first.cols, files=files, source=root, skipped=skipped)
        if why:
            s.warnings.append(why)
        s.is_dxa = s.n_frames <= 2 and all(_is_dxa_file(f) for f in files)
        if skipped:
            parts = []
            if not_dicom:
                parts.append(f"{not_dicom} non-DICOM file(s)")
            if no_image:
                parts.append(f"{no_image} DICOM file(s) without an image")
            s.warnings.append(f"skipped {' and '.join(parts)} in {root}")
        if unopened:
            s.warnings.append(skipped_entries_warning(unopened, root))
        out.append(s)
    out.sort(key=lambda s: (s.number if s.number is not None else 1 << 30, s.uid))
    progress(1.0, f"found {len(out)} series")
    return out


def _interleaved_stacks(files: list[DicomFile]) -> tuple[list[list[DicomFile]], str] | None:
    """Split one SeriesInstanceUID holding two interleaved acquisitions (two regular stacks
    of single-frame slices with the same spacing, offset by a fraction of it, e.g. half a
    slice): ``(two file lists in slice order, why)``, or ``None`` for an ordinary series.

    Evidence that the positions are two stacks, beyond both halves being regular grids:
    the merged positions are not one regular grid (steps alternate); or the halves carry
    different AcquisitionNumbers; or InstanceNumbers run separately in each half (each half
    strictly monotonic along the normal, the merged order not).
    """
    if len(files) < 6 or any(f.n_frames != 1 or f.ipp is None or f.iop is None for f in files):
        return None
    iop = np.array(files[0].iop)
    if any(np.max(np.abs(np.array(f.iop) - iop)) > ORIENTATION_TOL for f in files):
        return None
    normal = np.cross(iop[:3], iop[3:])
    if np.linalg.norm(normal) < 1e-6:
        return None
    normal /= np.linalg.norm(normal)
    d = np.array([np.array(f.ipp) @ normal for f in files])
    order = np.argsort(d, kind="stable")
    halves = [order[0::2], order[1::2]]

    def regular_step(idx: NDArray) -> float | None:
        steps = np.diff(d[idx])
        step = float(np.median(steps))
        if step <= 1e-3 or np.any(np.abs(steps - step) > 2 * SPACING_TOL * step):
            return None
        return step

    sa, sb = regular_step(halves[0]), regular_step(halves[1])
    if sa is None or sb is None or abs(sa - sb) > 2 * SPACING_TOL * sa:
        return None
    offset = float(d[halves[1][0]] - d[halves[0][0]])
    if not 0.05 * sa < offset < 0.95 * sa:
        return None
    merged_regular = regular_step(order) is not None
    acq = [{files[i].acquisition_number for i in h} for h in halves]
    by_acq = all(len(a) == 1 and None not in a for a in acq) and acq[0] != acq[1]

    def strictly_monotonic(idx: NDArray) -> bool:
        inst = [files[i].instance_number for i in idx]
        if any(v is None for v in inst):
            return False
        diffs = np.diff(np.array(inst, dtype=float))
        return bool(np.all(diffs > 0) or np.all(diffs < 0))

    by_instance = (strictly_monotonic(halves[0]) and strictly_monotonic(halves[1])
                   and not strictly_monotonic(order))
    if merged_regular and not by_acq and not by_instance:
        return None
    evidence = ("the merged positions are not one regular grid" if not merged_regular else
                "their AcquisitionNumbers differ" if by_acq else
                "their InstanceNumbers are numbered separately")
    why = (f"series {files[0].series_uid or '?'} holds two interleaved stacks of slices "
           f"({len(halves[0])} and {len(halves[1])} slices, each {_fmt_mm(sa)} mm apart, "
           f"offset by {_fmt_mm(offset)} mm; {evidence}): listed as two series")
    return [[files[i] for i in h] for h in halves], why


# -- planning: slice order and geometry --------------------------------------------------------
@dataclass
class SliceRef:
    """One 2-D frame of a series: ``info.files[file_index]``, frame ``frame``."""

    file_index: int
    frame: int
    ipp: NDArray[np.float64] | None
    slope: float
    intercept: float


@dataclass
class SeriesPlan:
    """Frames of a series in slice order (``k``) and the volume geometry (LPS mm)."""

    slices: list[SliceRef]
    geometry: Geometry
    rows: int
    cols: int
    warnings: list[str] = field(default_factory=list)
    #: no slice had a PixelSpacing (or ImagerPixelSpacing): the 1 mm pixels are a guess
    spacing_assumed: bool = False

    @property
    def order(self) -> list[tuple[int, int]]:
        """``(file_index, frame)`` of each slice ``k``."""
        return [(s.file_index, s.frame) for s in self.slices]


def _fmt_mm(x: float) -> str:
    return f"{x:.2f}".rstrip("0").rstrip(".") if abs(x) < 1e4 else f"{x:.3g}"


def plan_series(info: SeriesInfo, cancel: CancelToken | None = None) -> SeriesPlan:
    """Order the frames of ``info`` along the slice normal and derive its geometry.

    Raises :class:`InputError` (naming the series and folder) for mixed image sizes,
    orientations or pixel spacings, duplicate slice positions, inconsistent slice spacing
    (beyond 1 % jitter, e.g. a missing slice), unreadable files, and
    :class:`UnsupportedFormatError` for colour encodings Intus cannot read (ARGB, CMYK,
    HSV: retired from the standard) and series that mix colour and greyscale files.
    Colour series (RGB, YBR_*, PALETTE COLOR) are planned as greyscale ones and read as
    RGB images by :func:`read_series`.
    """
    label = info.label()
    files = info.files
    warnings: list[str] = list(info.warnings)
    for f in files:
        if f.is_colour and not _readable_colour(f):
            raise UnsupportedFormatError(
                f"{label}: colour images (PhotometricInterpretation {f.photometric}, "
                f"{f.samples} samples per pixel) are not supported; Intus reads greyscale, "
                "RGB, YBR and palette colour images", f.path)
    if len({f.is_colour for f in files}) > 1:
        raise UnsupportedFormatError(f"{label} mixes colour and greyscale images; load them as "
                                     "separate series", info.source)
    for f in files:
        if f.problem:
            raise InputError(f"{label}: {f.problem}", f.path)
    sizes = sorted({(f.rows, f.cols) for f in files})
    if len(sizes) > 1:
        a, b = sizes[0], sizes[-1]
        raise InputError(f"{label} mixes image sizes ({a[1]}x{a[0]} and {b[1]}x{b[0]} pixels)",
                         info.source)
    rows, cols = sizes[0]
    total = sum(f.n_frames for f in files)
    channels = 3 if files[0].is_colour else 1  # colour: decoded to 3 channels
    check_image_bytes(total * rows * cols * channels * max(max(f.bits_allocated, 8) // 8 for f in files),
                      f"{total} frames of {cols}x{rows} pixels in {label}", info.source)
    cancel = cancel or CancelToken()

    # per-frame values
    refs: list[SliceRef] = []
    iops: list[tuple[float, ...] | None] = []
    spacings: list[tuple[float, float] | None] = []
    thick: list[float | None] = []
    multi_no_pos = []
    for fi, f in enumerate(files):
        if fi % 256 == 0:
            cancel.raise_if_cancelled()
        if f.frames is not None:
            for fr, v in enumerate(f.frames[: f.n_frames]):
                if fr % 4096 == 4095:
                    cancel.raise_if_cancelled()
                slope = f.slope if v.slope is None else (v.slope or 1.0)
                icpt = f.intercept if v.intercept is None else v.intercept
                ipp = v.ipp if v.ipp is not None else (f.ipp if f.n_frames == 1 else None)
                refs.append(SliceRef(fi, fr, None if ipp is None else np.array(ipp), slope, icpt))
                iops.append(v.iop or f.iop)
                spacings.append(_positive(v.pixel_spacing) or f.in_plane_spacing)
                thick.append(v.thickness or f.thickness)
            if any(r.ipp is None for r in refs if r.file_index == fi) and f.n_frames > 1:
                multi_no_pos.append(fi)
        else:
            grid = f.grid_offsets if f.grid_offsets and len(f.grid_offsets) == f.n_frames else None
            for fr in range(f.n_frames):
                if fr % 4096 == 4095:
                    cancel.raise_if_cancelled()
                ipp = None
                if f.ipp is not None and (f.n_frames == 1 or grid is not None):
                    ipp = np.array(f.ipp)
                    if grid is not None and f.iop is not None:
                        r, c = np.array(f.iop[:3]), np.array(f.iop[3:])
                        ipp = ipp + np.cross(r, c) * grid[fr]
                refs.append(SliceRef(fi, fr, ipp, f.slope, f.intercept))
                iops.append(f.iop)
                spacings.append(f.in_plane_spacing)
                thick.append(f.thickness)
            if f.n_frames > 1 and (grid is None or f.ipp is None or f.iop is None):
                multi_no_pos.append(fi)

    # orientation
    have = [np.array(o) for o in iops if o is not None]
    if have and len(have) != len(iops):
        raise InputError(f"{label}: some slices have an ImageOrientationPatient and others not",
                         info.source)
    if have:
        ref_iop = have[0]
        for n, o in enumerate(have):
            if np.max(np.abs(o - ref_iop)) > ORIENTATION_TOL:
                raise InputError(
                    f"{label} mixes slice orientations ({_fmt_iop(ref_iop)} and {_fmt_iop(o)}); "
                    "load each orientation as its own series", files[refs[n].file_index].path)
        r, c = ref_iop[:3].copy(), ref_iop[3:].copy()
        if np.linalg.norm(r) < 1e-6 or np.linalg.norm(c) < 1e-6:
            raise InputError(f"{label}: invalid ImageOrientationPatient {ref_iop.tolist()}", info.source)
        r /= np.linalg.norm(r)
        c /= np.linalg.norm(c)
        if abs(float(r @ c)) > 1e-3:
            warnings.append(f"row and column directions are not perpendicular (cos {float(r @ c):.4f})")
        normal = np.cross(r, c)
        normal /= np.linalg.norm(normal)
    else:
        r, c, normal = np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0])
        warnings.append("no ImageOrientationPatient: axes assumed aligned with the patient (LPS)")

    # pixel spacing
    sp_have = [s for s in spacings if s is not None]
    if sp_have:
        ps = np.array(sp_have[0], dtype=float)
        for s in sp_have:
            if np.any(np.abs(np.array(s) - ps) > SPACING_TOL * ps):
                raise InputError(f"{label} mixes pixel spacings ({_fmt_sp(ps)} and {_fmt_sp(s)} mm)",
                                 info.source)
        if len(sp_have) != len(spacings):
            warnings.append("some slices have no PixelSpacing")
    else:
        ps = np.array([1.0, 1.0])
        warnings.append("no PixelSpacing: assuming 1 mm pixels")
    assumed = not sp_have
    row_mm, col_mm = float(ps[0]), float(ps[1])

    # slice order
    n = len(refs)
    positions = [x.ipp for x in refs]
    if n == 1:
        origin = positions[0] if positions[0] is not None else np.zeros(3)
        step = _slice_step_from_tags(files[0])
        geometry = Geometry(origin=origin, spacing=(col_mm, row_mm, step or 1.0),
                            direction=np.column_stack([r, c, normal]))
        return SeriesPlan(refs, geometry, rows, cols, warnings, spacing_assumed=assumed)
    if all(p is not None for p in positions):
        plan = _plan_positions(info, refs, r, c, normal, row_mm, col_mm, rows, cols, warnings)
        plan.spacing_assumed = assumed
        return plan
    if any(p is not None for p in positions) and not multi_no_pos:
        raise InputError(f"{label}: some slices have an ImagePositionPatient and others not",
                         info.source)
    # no positions: stack in file / frame order
    if len(multi_no_pos) > 1 or (multi_no_pos and len(files) > 1):
        raise InputError(f"{label} holds several multi-frame files without per-frame "
                         "positions: Intus cannot tell how they stack", info.source)
    step = _slice_step_from_tags(files[0])
    how = "SpacingBetweenSlices" if files[0].spacing_between else "SliceThickness"
    if step is None:
        step, how = 1.0, "an assumed 1 mm"
    warnings.append(f"no per-slice positions: {n} frames stacked in file order, "
                    f"{_fmt_mm(step)} mm apart (from {how})")
    f0 = files[refs[0].file_index]
    origin = np.array(f0.ipp) if f0.ipp is not None else np.zeros(3)
    geometry = Geometry(origin=origin, spacing=(col_mm, row_mm, step),
                        direction=np.column_stack([r, c, normal]))
    return SeriesPlan(refs, geometry, rows, cols, warnings, spacing_assumed=assumed)


def _readable_colour(f: DicomFile) -> bool:
    """Whether ``f`` is a colour encoding :func:`_read_colour` decodes."""
    if f.photometric == "PALETTE COLOR":
        return f.samples == 1
    return f.photometric in _READ_COLOUR and f.samples == 3


def _slice_step_from_tags(f: DicomFile) -> float | None:
    for v in (f.spacing_between, f.thickness):
        if v is not None and v > 0:
            return float(v)
    return None


def _fmt_iop(o: NDArray) -> str:
    return "[" + ", ".join(f"{v:.3g}" for v in o) + "]"


def _fmt_sp(s) -> str:
    return "x".join(_fmt_mm(float(v)) for v in s)


def _plan_positions(info: SeriesInfo, refs: list[SliceRef], r, c, normal, row_mm, col_mm,
                    rows, cols, warnings) -> SeriesPlan:
    label = info.label()
    n = len(refs)
    pos = np.array([x.ipp for x in refs], dtype=float)
    d = pos @ normal
    inst = [info.files[x.file_index].instance_number or 0 for x in refs]
    order = sorted(range(n), key=lambda i: (d[i], inst[i], refs[i].file_index, refs[i].frame))
    refs = [refs[i] for i in order]
    pos, d = pos[order], d[order]
    steps = np.diff(d)
    ref_step = float(np.median(steps))
    dup_tol = max(1e-3, SPACING_TOL * abs(ref_step))

    def where(i: int) -> str:
        f = info.files[refs[i].file_index]
        return f.path.name + (f" frame {refs[i].frame + 1}" if f.n_frames > 1 else "")

    for i, s in enumerate(steps):
        if s < dup_tol:
            raise InputError(
                f"{label} has two slices at the same position ({_fmt_mm(d[i])} mm along the "
                f"slice normal: {where(i)} and {where(i + 1)}); it may mix several acquisitions "
                "(echoes, time points)", info.source)
    for i, s in enumerate(steps):
        if abs(s - ref_step) > 2 * SPACING_TOL * ref_step:  # two positions, each 1 % off
            raise InputError(
                f"{label} has inconsistent slice spacing ({_fmt_mm(ref_step)} mm vs "
                f"{_fmt_mm(s)} mm between slices {i + 1} and {i + 2} of {n}); a slice may be "
                "missing", info.files[refs[i + 1].file_index].path)
    step_vec = (pos[-1] - pos[0]) / (n - 1)
    ideal = pos[0] + np.arange(n)[:, None] * step_vec[None, :]
    dev = np.linalg.norm(pos - ideal, axis=1)
    worst = int(np.argmax(dev))
    if dev[worst] > 2 * SPACING_TOL * np.linalg.norm(step_vec) + 1e-3:
        raise InputError(
            f"{label}: slice {worst + 1} of {n} ({where(worst)}) is off the line through the "
            f"other slice positions by {_fmt_mm(float(dev[worst]))} mm", info.source)
    inplane = step_vec - (step_vec @ normal) * normal
    if np.linalg.norm(inplane) > 1e-3 * np.linalg.norm(step_vec):
        angle = float(np.degrees(np.arccos(min(1.0, abs(step_vec @ normal) / np.linalg.norm(step_vec)))))
        warnings.append(f"slices are sheared (gantry tilt of {angle:.1f} degrees): "
                        "the volume axes are not orthogonal")
        k_dir, k_sp = step_vec / np.linalg.norm(step_vec), float(np.linalg.norm(step_vec))
    else:
        k_dir, k_sp = normal, float((d[-1] - d[0]) / (n - 1))
    geometry = Geometry(origin=pos[0], spacing=(col_mm, row_mm, k_sp),
                        direction=np.column_stack([r, c, k_dir]))
    return SeriesPlan(refs, geometry, rows, cols, warnings)


# -- pixels -----------------------------------------------------------------------------------
def _decode_dataset(f: DicomFile, colour: bool = False) -> tuple[NDArray, Any]:
    """All frames of ``f`` through pydicom: ``(frames, rows, cols)`` and the dataset;
    ``colour`` with 3 samples per pixel: ``(frames, rows, cols, 3)``, YBR already converted
    to RGB by pydicom (its default ``as_rgb``)."""
    import pydicom
    from pydicom.uid import UID

    try:
        with open_bounded(f.path) as fp:  # corrupt lengths must not allocate gigabytes
            ds = pydicom.dcmread(fp, force=True)
    except Exception as exc:
        raise InputError(f"cannot read the DICOM file ({type(exc).__name__}: {exc})", f.path) from exc
    if not any(k in ds for k in _PIXEL_TAGS.values()):
        raise InputError("truncated DICOM file: the pixel data is missing or cut off", f.path)
    try:
        try:
            arr = ds.pixel_array
        except BaseException as exc:  # noqa: BLE001 - a Rust decoder panics with a BaseException
            if not _is_decoder_panic(exc):
                raise
            raise InputError(f"the pixel data decoder failed on this file ({type(exc).__name__}: "
                             f"{str(exc).splitlines()[0] if str(exc) else 'no message'})",
                             f.path) from None
    except InputError:
        raise
    except Exception as exc:
        ts = UID(f.transfer_syntax)
        name = ts.name if ts.is_valid else f.transfer_syntax
        msg = str(exc).split("\n")[0]
        if "missing" in msg.lower() and "plugin" in msg.lower() or "no pixel data decoders" in msg.lower():
            raise UnsupportedFormatError(f"no decoder available for {name} pixel data ({msg})", f.path) from exc
        raise InputError(f"cannot decode the {name} pixel data ({type(exc).__name__}: {msg})", f.path) from exc
    arr = np.asarray(arr)
    if colour and f.samples == 3:
        if arr.ndim == 3:
            arr = arr[None]
        if arr.ndim != 4 or arr.shape[1:] != (f.rows, f.cols, 3):
            raise UnsupportedFormatError(f"unexpected decoded colour pixel array shape {arr.shape}", f.path)
        if arr.shape[0] != f.n_frames:
            raise InputError(f"decoded {arr.shape[0]} frames but the header says {f.n_frames}", f.path)
        return arr, ds
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (f.rows, f.cols):
        raise UnsupportedFormatError(f"unexpected decoded pixel array shape {arr.shape}", f.path)
    if arr.shape[0] != f.n_frames:
        raise InputError(f"decoded {arr.shape[0]} frames but the header says {f.n_frames}", f.path)
    return arr, ds


def _is_decoder_panic(exc: BaseException) -> bool:
    """A panic of a Rust extension (pyo3's ``PanicException``, e.g. pylibjpeg-rle's RLE
    decoder on corrupt data), which derives from ``BaseException``, not ``Exception``."""
    cls = type(exc)
    return cls.__name__ == "PanicException" and cls.__module__.startswith("pyo3")


def _modality_lut(arr: NDArray, ds: Any) -> NDArray:
    from pydicom.pixels import apply_modality_lut

    try:
        return np.asarray(apply_modality_lut(arr, ds))
    except Exception as exc:  # noqa: BLE001 - a malformed LUT (lengths, descriptor...)
        raise InputError(f"the Modality LUT cannot be applied ({type(exc).__name__}: {exc})",
                         getattr(ds, "filename", None) or None) from exc


def _read_raw(info: SeriesInfo, slices: Sequence[SliceRef], rows: int, cols: int, *, fast: bool,
              progress: Progress, cancel: CancelToken) -> tuple[NDArray, NDArray | None]:
    """Stored values ``(n, rows, cols)`` in slice order; plus modality-LUT output (float64
    volume) when some file defines a Modality LUT Sequence, else ``None``."""
    n = len(slices)
    by_file: dict[int, list[tuple[int, int]]] = {}
    for k, s in enumerate(slices):
        by_file.setdefault(s.file_index, []).append((k, s.frame))
    dtypes = {info.files[i].raw_dtype for i in by_file}
    dtype = dtypes.pop() if len(dtypes) == 1 else np.result_type(*dtypes)
    raw = np.empty((n, rows, cols), dtype=dtype)
    lut_out: NDArray | None = None
    done = 0
    for fi, items in by_file.items():
        cancel.raise_if_cancelled()
        f = info.files[fi]
        if fast and f.fast and f.raw_dtype == dtype:
            nbytes = f.frame_bytes
            try:
                with open(f.path, "rb", buffering=0) as fh:
                    for k, fr in items:
                        fh.seek(f.pixel_offset + fr * nbytes)  # type: ignore[operator]
                        got = fh.readinto(raw[k])
                        if got != nbytes:
                            raise InputError("truncated DICOM file: the pixel data ends early", f.path)
            except OSError as exc:
                raise InputError(f"cannot read pixel data: {exc.strerror or exc}", f.path) from exc
            if f.bits_stored < f.bits_allocated and np.issubdtype(dtype, np.integer):
                shift = f.bits_allocated - f.bits_stored
                for k, _ in items:
                    np.left_shift(raw[k], shift, out=raw[k])
                    np.right_shift(raw[k], shift, out=raw[k])
        else:
            arr, ds = _decode_dataset(f)
            if arr.dtype != raw.dtype:
                if not np.can_cast(arr.dtype, raw.dtype, "safe"):
                    raw = raw.astype(np.result_type(raw.dtype, arr.dtype))
            for k, fr in items:
                raw[k] = arr[fr]
            if f.has_modality_lut:
                if lut_out is None:
                    lut_out = np.full((n, rows, cols), np.nan)
                mapped = _modality_lut(arr, ds)
                for k, fr in items:
                    lut_out[k] = mapped[fr]
        done += len(items)
        progress(done / n, f"reading pixels ({done}/{n})")
    return raw, lut_out


def _to_uint8(arr: NDArray, bits: int) -> NDArray[np.uint8]:
    """Colour samples of ``bits`` significant bits scaled to 0..255 (the top 8 bits)."""
    if arr.dtype == np.uint8 and bits <= 8:
        return arr
    a = np.asarray(arr)
    if a.dtype.kind not in "iu":
        return np.clip(np.rint(a), 0, 255).astype(np.uint8)
    a = np.clip(a.astype(np.int64, copy=False), 0, (1 << max(bits, 1)) - 1)
    return (a >> max(bits - 8, 0)).astype(np.uint8) if bits > 8 else a.astype(np.uint8)


def _read_colour(info: SeriesInfo, slices: Sequence[SliceRef], rows: int, cols: int,
                 progress: Progress, cancel: CancelToken) -> NDArray[np.uint8]:
    """RGB uint8 ``(n, rows, cols, 3)`` in slice order: YBR converted to RGB, PALETTE
    COLOR expanded through its lookup tables, samples deeper than 8 bits scaled to 8."""
    from pydicom.pixels import apply_color_lut

    n = len(slices)
    out = np.empty((n, rows, cols, 3), dtype=np.uint8)
    by_file: dict[int, list[tuple[int, int]]] = {}
    for k, s in enumerate(slices):
        by_file.setdefault(s.file_index, []).append((k, s.frame))
    done = 0
    for fi, items in by_file.items():
        cancel.raise_if_cancelled()
        f = info.files[fi]
        arr, ds = _decode_dataset(f, colour=True)
        if f.photometric == "PALETTE COLOR":
            try:
                rgb = np.asarray(apply_color_lut(arr, ds))
                desc = _values(_get(ds, "RedPaletteColorLookupTableDescriptor"))
                bits = int(desc[2]) if len(desc) == 3 else 8
            except Exception as exc:  # noqa: BLE001 - missing / malformed palette tables
                raise InputError(f"the palette colour lookup table cannot be applied "
                                 f"({type(exc).__name__}: {exc})", f.path) from exc
            if rgb.ndim == 3:
                rgb = rgb[None]
            rgb = _to_uint8(rgb, 16 if rgb.dtype.itemsize > 1 and bits > 8 else 8)
        else:
            rgb = _to_uint8(arr, f.bits_stored or f.bits_allocated)
        for k, fr in items:
            out[k] = rgb[fr]
        done += len(items)
        progress(done / n, f"reading colour pixels ({done}/{n})")
    return out


def _apply_rescale(raw: NDArray, slopes: NDArray, intercepts: NDArray,
                   source: Path | None = None) -> NDArray:
    """Values ``raw * slope + intercept`` per slice.

    Integer results (every slope 1, every intercept an integer) are int16 when they fit
    (computed in place when possible), else float32 when exact (|v| <= 2**24), else int32 /
    float64; any other result is float32. Raises :class:`InputError` (naming ``source``)
    when the rescale maps stored values beyond the float32 range (a corrupt header).
    """
    if raw.size and slopes.size:
        lo, hi = float(np.nanmin(raw)), float(np.nanmax(raw))
        with np.errstate(over="ignore", invalid="ignore"):
            bound = (max(abs(lo), abs(hi)) * float(np.max(np.abs(slopes)))
                     + float(np.max(np.abs(intercepts))))
        if not np.isfinite(bound) or bound > float(np.finfo(np.float32).max):
            raise InputError(
                f"RescaleSlope {float(np.max(np.abs(slopes))):g} / RescaleIntercept "
                f"{float(np.max(np.abs(intercepts))):g} map the stored values beyond the range "
                "of real numbers Intus keeps (about 3.4e38): the header is corrupt", source)
    integral = (np.issubdtype(raw.dtype, np.integer) and np.all(slopes == 1)
                and np.all(intercepts == np.round(intercepts))
                and float(np.max(np.abs(intercepts), initial=0.0)) < 2.0**31)
    if integral:
        if raw.dtype == np.int16 and not np.any(intercepts):
            return raw
        lo, hi = int(raw.min()), int(raw.max())
        vlo, vhi = lo + int(intercepts.min()), hi + int(intercepts.max())
        if vlo >= -32768 and vhi <= 32767:
            if raw.dtype == np.int16:
                out = raw
            elif raw.dtype == np.uint16:
                out = raw.view(np.int16)  # modular: correct once the intercept is added
            else:
                out = raw.astype(np.int16)
            if np.any(intercepts):
                if np.all(intercepts == intercepts[0]):
                    out += np.int16(((int(intercepts[0]) + 32768) % 65536) - 32768)
                else:
                    for k, b in enumerate(intercepts):
                        out[k] += np.int16(((int(b) + 32768) % 65536) - 32768)
            return out
        if max(abs(vlo), abs(vhi)) > 2**24:
            dtype = np.int32 if vlo >= -2**31 and vhi < 2**31 else np.float64
            out = np.empty(raw.shape, dtype=dtype)
            for k, b in enumerate(intercepts):
                out[k] = raw[k].astype(np.int64) + int(b)
            return out
    out = np.empty(raw.shape, dtype=np.float32)
    for k in range(raw.shape[0]):
        out[k] = raw[k].astype(np.float64) * float(slopes[k]) + float(intercepts[k])
    return out


def _image_metadata(info: SeriesInfo, files: Iterable[DicomFile]) -> dict[str, Any]:
    first = next(iter(files))
    md: dict[str, Any] = {"source": "dicom", "series_uid": first.series_uid or info.uid,
                          "series_description": info.description,
                          "series_number": info.number, "modality": info.modality,
                          "transfer_syntax": first.transfer_syntax,
                          "photometric": first.photometric}
    for k, v in first.patient.items():
        md[f"patient_{k}"] = v
    return md


def read_series(info: SeriesInfo, progress: Progress | None = None,
                cancel: CancelToken | None = None, *, fast: bool = True) -> Image:
    """Read one series as an :class:`Image` (values after rescale / modality LUT).

    ``fast=False`` decodes every file through pydicom (for comparison). Non-fatal issues
    are listed in ``image.metadata["warnings"]``.
    """
    progress = progress or no_progress()
    cancel = cancel or CancelToken()
    plan = plan_series(info, cancel)
    if info.files[0].is_colour:
        return _colour_image(info, plan, progress, cancel)
    raw, lut = _read_raw(info, plan.slices, plan.rows, plan.cols, fast=fast,
                         progress=progress.sub(0.0, 0.95), cancel=cancel)
    cancel.raise_if_cancelled()
    if lut is not None:
        if np.isnan(lut).any():  # some files with, some without a LUT
            slopes = np.array([s.slope for s in plan.slices])
            icpts = np.array([s.intercept for s in plan.slices])
            rest = _apply_rescale(raw.copy(), slopes, icpts, info.source).astype(np.float64)
            lut = np.where(np.isnan(lut), rest, lut)
        values = lut.astype(np.float32) if not np.all(lut == np.round(lut)) or lut.max() > 32767 or lut.min() < -32768 else lut.astype(np.int16)
    else:
        values = _apply_rescale(raw, np.array([s.slope for s in plan.slices], dtype=float),
                                np.array([s.intercept for s in plan.slices], dtype=float),
                                info.source)
    md = _image_metadata(info, info.files)
    warnings = list(plan.warnings)
    if any(f.photometric == "MONOCHROME1" for f in info.files):
        warnings.append("MONOCHROME1 image: high values are meant to be displayed dark")
    md["warnings"] = warnings
    if plan.spacing_assumed:
        md[SPACING_ASSUMED] = True
    progress(1.0, "series loaded")
    return Image(values, plan.geometry, name=_series_name(info), modality=info.modality, metadata=md)


def _series_name(info: SeriesInfo) -> str:
    return info.description or (f"series {info.number}" if info.number is not None else info.files[0].path.stem)


def _colour_image(info: SeriesInfo, plan: SeriesPlan, progress: Progress, cancel: CancelToken) -> Image:
    """A colour series as an RGB :class:`Image` (``rgb=True``, ``(n, rows, cols, 3)`` uint8)."""
    rgb = _read_colour(info, plan.slices, plan.rows, plan.cols, progress.sub(0.0, 0.95), cancel)
    md = _image_metadata(info, info.files)
    md["warnings"] = list(plan.warnings)
    md["rgb"] = True
    if plan.spacing_assumed:
        md[SPACING_ASSUMED] = True
    progress(1.0, "series loaded")
    return Image(rgb, plan.geometry, name=_series_name(info), modality=info.modality, metadata=md, rgb=True)


def read_file(path: str | Path, *, fast: bool = True) -> Image:
    """Read a single DICOM file (all its frames) as an :class:`Image`."""
    series = scan(path)
    return read_series(series[0], fast=fast)


# -- DXA --------------------------------------------------------------------------------------
_BONE_WORDS = ("bone", "bmd", "bmc", "skelet")
_SOFT_WORDS = ("soft", "tissue", "lean", "fat", "attenuation")


def _kind(text: str) -> str | None:
    """``"bone"``, ``"soft"`` or ``None`` from free text."""
    t = text.lower()
    tokens = set(re.findall(r"[a-z]+", t))
    soft = any(w in t for w in _SOFT_WORDS) or "st" in tokens
    bone = any(w in t for w in _BONE_WORDS)
    if bone and not soft:
        return "bone"
    if soft and not bone:
        return "soft"
    if bone and soft:  # "bone and soft tissue": let the more specific phrase decide
        if "soft tissue" in t and "bone" not in t.replace("soft tissue", ""):
            return "soft"
    return None


def _file_kind(f: DicomFile) -> str | None:
    return _kind(f.series_description) or _kind(f.text)


def _dxa_values(f: DicomFile, arr: NDArray) -> NDArray:
    return _apply_rescale(arr[None].copy(), np.array([f.slope]), np.array([f.intercept]), f.path)


def _read_dxa_files(files: list[DicomFile], source: Path) -> DxaScan:
    """DXA scan from two single-frame files or one two-frame file (already scanned)."""
    warnings: list[str] = []
    for f in files:
        if f.problem:
            raise InputError(f.problem, f.path)
        if f.is_colour:
            raise UnsupportedFormatError(f"DXA image in colour ({f.photometric}) is not supported", f.path)
    if len(files) == 1 and files[0].n_frames == 2:
        f = files[0]
        fake = SeriesInfo(f.series_uid, f.series_description, f.modality, f.series_number, 1, 2,
                          f.rows, f.cols, [f], source)
        raw, lut = _read_raw(fake, [SliceRef(0, 0, None, f.slope, f.intercept),
                                    SliceRef(0, 1, None, f.slope, f.intercept)],
                             f.rows, f.cols, fast=True, progress=no_progress(), cancel=CancelToken())
        frames = [raw[0], raw[1]]
        soft_i, bone_i = 0, 1
        labels = list(f.frame_labels)
        kinds = [_kind(l) for l in labels] if len(labels) == 2 else [None, None]
        if kinds == ["bone", "soft"] or (kinds[0] == "bone" and kinds[1] is None) or (kinds[1] == "soft" and kinds[0] is None):
            soft_i, bone_i = 1, 0
        else:
            m = re.search(r"frame\s*([12])\s*[:=]?\s*(bone|soft)", f.text)
            if kinds == [None, None] and m and ((m.group(1) == "1") == (m.group(2) == "bone")):
                soft_i, bone_i = 1, 0
            elif kinds == [None, None] and not m:
                warnings.append("two-frame DXA file without frame labels: frame 1 taken as "
                                "soft tissue, frame 2 as bone")
        soft_f = bone_f = f
        soft_raw, bone_raw = frames[soft_i], frames[bone_i]
        if lut is not None:
            soft_vals, bone_vals = lut[soft_i][None].astype(np.float32), lut[bone_i][None].astype(np.float32)
        else:
            soft_vals, bone_vals = _dxa_values(f, soft_raw), _dxa_values(f, bone_raw)
    elif len(files) == 2 and all(f.n_frames == 1 for f in files):
        a, b = files
        ka, kb = _file_kind(a), _file_kind(b)
        if (ka, kb) in (("bone", "soft"), ("bone", None), (None, "soft")):
            soft_f, bone_f = b, a
        elif (ka, kb) in (("soft", "bone"), ("soft", None), (None, "bone")):
            soft_f, bone_f = a, b
        else:
            soft_f, bone_f = a, b
            warnings.append(f"cannot tell the DXA bone image from the soft-tissue image by their "
                            f"descriptions: {a.path.name} taken as soft tissue, {b.path.name} as bone")
        if (a.rows, a.cols) != (b.rows, b.cols):
            raise InputError(f"DXA images differ in size ({a.path.name}: {a.cols}x{a.rows}, "
                             f"{b.path.name}: {b.cols}x{b.rows})", source)
        vals = []
        for f in (soft_f, bone_f):
            fake = SeriesInfo(f.series_uid, f.series_description, f.modality, f.series_number, 1, 1,
                              f.rows, f.cols, [f], source)
            raw, lut = _read_raw(fake, [SliceRef(0, 0, None, f.slope, f.intercept)], f.rows, f.cols,
                                 fast=True, progress=no_progress(), cancel=CancelToken())
            vals.append(lut.astype(np.float32) if lut is not None else _dxa_values(f, raw[0]))
        soft_vals, bone_vals = vals
        # one dtype for both images
        if soft_vals.dtype != bone_vals.dtype:
            soft_vals, bone_vals = soft_vals.astype(np.float32), bone_vals.astype(np.float32)
    else:
        raise InputError("a DXA scan is two single-frame images (bone and soft tissue) or one "
                         "two-frame image", source)
    spacing = soft_f.in_plane_spacing
    assumed = spacing is None
    if assumed:
        spacing = (1.0, 1.0)
        warnings.append("DXA image without PixelSpacing: assuming 1 mm pixels")
    origin = soft_f.ipp if soft_f.ipp is not None else (0.0, 0.0, 0.0)
    geom = coronal_geometry((float(spacing[0]), float(spacing[1])), origin=origin)
    pat = dict(bone_f.patient)
    pat.update(soft_f.patient)
    height = pat.get("height_m")
    if height is not None and height > 3.0:
        warnings.append(f"PatientSize {height} looks like centimetres: read as {height / 100:.2f} m")
        height = height / 100.0
    sex = pat.get("sex") if pat.get("sex") in ("F", "M") else None
    md_common = {"source": "dicom", "modality": soft_f.modality}
    soft = Image(soft_vals, geom, name="DXA soft tissue", modality="DXA",
                 metadata={**md_common, "series_description": soft_f.series_description})
    bone = Image(bone_vals, geom, name="DXA bone", modality="DXA",
                 metadata={**md_common, "series_description": bone_f.series_description})
    md: dict[str, Any] = {"source": "dicom", "modality": soft_f.modality,
                          "soft_description": soft_f.series_description,
                          "bone_description": bone_f.series_description,
                          "warnings": warnings}
    if assumed:
        md[SPACING_ASSUMED] = True
    if "age" in pat:
        md["patient_age"] = pat["age"]
    if "position" in pat:
        md["patient_position"] = pat["position"]
    return DxaScan(soft=soft, bone=bone, sex=sex, height_m=height,
                   weight_kg=pat.get("weight_kg"), metadata=md)


def read_dxa(paths: Sequence[str | Path]) -> DxaScan:
    """DXA scan from two single-frame DICOM files (bone and soft tissue, told apart by
    their descriptions) or one two-frame file (frame 1 soft tissue, frame 2 bone unless
    frame labels say otherwise)."""
    files: list[DicomFile] = []
    for p in paths:
        for s in scan(p):
            files.extend(s.files)
    source = Path(paths[0]).parent if paths else Path(".")
    return _read_dxa_files(files, source)


def _dxa_group(series: list[SeriesInfo], prefer: SeriesInfo | None = None) -> list[DicomFile] | None:
    """Files forming one DXA scan among the DXA-like series, or ``None``."""
    cand = [s for s in series if s.is_dxa]
    if prefer is not None:
        if prefer.n_frames == 2:
            return list(prefer.files)
        cand = [prefer] + [s for s in cand if s is not prefer]
    two = [f for s in cand for f in s.files if f.n_frames == 2]
    singles = [f for s in cand for f in s.files if f.n_frames == 1]
    if prefer is not None and prefer.n_frames == 1 and singles:
        size = (singles[0].rows, singles[0].cols)
        mates = [f for f in singles[1:] if (f.rows, f.cols) == size]
        return [singles[0], mates[0]] if mates else None
    if len(two) == 1 and not singles:
        return two
    if len(singles) == 2 and not two and (singles[0].rows, singles[0].cols) == (singles[1].rows, singles[1].cols):
        return singles
    if len(singles) > 2 or len(two) > 1:
        # several scans: pick the first bone/soft pair of one size
        bone = [f for f in singles if _file_kind(f) == "bone"]
        soft = [f for f in singles if _file_kind(f) == "soft"]
        for b in bone:
            for s in soft:
                if (b.rows, b.cols) == (s.rows, s.cols):
                    return [s, b]
        if two:
            return two[:1]
    return None


def load(series: list[SeriesInfo], series_uid: str | None = None,
         progress: Progress | None = None, cancel: CancelToken | None = None) -> Image | DxaScan:
    """Load one series of a :func:`scan` result as an :class:`Image`, or a DXA scan.

    ``series_uid`` picks a series (an unknown UID raises :class:`InputError` listing the
    series). Default: a DXA scan when the folder holds a DXA pair or a two-frame DXA image
    and no other multi-slice series; otherwise the largest volume series.
    """
    progress = progress or no_progress()
    cancel = cancel or CancelToken()
    if not series:
        raise InputError("no DICOM series to load")
    source = series[0].source
    if series_uid is not None:
        match = [s for s in series if s.uid == series_uid]
        if not match:
            listing = "; ".join(f"{s.number} {s.description!r} {s.uid} ({s.n_frames} frames)" for s in series)
            raise InputError(f"no series with UID {series_uid} in {source}; available: {listing}", source)
        chosen = match[0]
        if chosen.is_dxa:
            group = _dxa_group(series, prefer=chosen)
            if group is not None:
                dxa = _read_dxa_files(group, source)
                progress(1.0, "DXA scan loaded")
                return dxa
        return read_series(chosen, progress, cancel)
    volumes = [s for s in series if not s.is_dxa]
    group = _dxa_group(series)
    if group is not None and not any(s.n_frames > 1 for s in volumes):
        dxa = _read_dxa_files(group, source)
        if volumes:
            dxa.metadata["warnings"].append(
                f"ignored {len(volumes)} other series in {source}: "
                + ", ".join(repr(s.description) for s in volumes))
        progress(1.0, "DXA scan loaded")
        return dxa
    pool = volumes or series
    chosen = max(pool, key=lambda s: (s.n_frames, s.rows * s.cols))
    img = read_series(chosen, progress, cancel)
    if len(series) > 1:
        img.metadata["warnings"].append(
            f"{source} holds {len(series)} series; loaded the largest, {chosen.label()}")
    return img
