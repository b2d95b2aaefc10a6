"""DICOM writers: MR / CT series (one file per slice), multi-frame volumes and DXA scans.

Geometry is written in DICOM patient coordinates (LPS, mm), which is the Intus world
frame: for slice ``k`` of an :class:`~engine.image.Image`,

* ``ImageOrientationPatient`` = direction of the ``i`` axis (along a row, increasing
  column) then of the ``j`` axis (down a column, increasing row);
* ``ImagePositionPatient`` = ``origin + direction[:, 2] * spacing[2] * k`` (centre of the
  first transmitted pixel);
* ``PixelSpacing`` = ``[row spacing, column spacing]`` = ``[spacing[1], spacing[0]]``.

Integer data that fits 16 bits is written as it is; anything else (float, wide integers)
is quantised to 16 bits with ``RescaleSlope`` / ``RescaleIntercept`` (error at most half a
slope). Every file is written atomically (:mod:`engine.atomic`). Patient name and ID
default to anonymous values; nothing identifying is invented.

Compressed variants (for tests and exports): RLE Lossless (pydicom), JPEG-LS Lossless
(pyjpegls), JPEG 2000 Lossless (pylibjpeg-openjpeg) through ``Dataset.compress``, and
JPEG Baseline (8-bit, lossy, through Pillow) for 8-bit data.

Every variant passes dciodvfy (dicom3tools) without errors
(``tests/engine/io/test_dicom_conformance.py``): Body Part Examined is ``WHOLEBODY`` (an
unpaired part, so General Series Laterality is absent unless given), no MR InversionTime /
TriggerTime (their conditions, inversion recovery and gating, do not hold), Patient
Orientation and Presentation LUT Shape where Secondary Capture needs them.
"""
from __future__ import annotations

import datetime as _dt
import io
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from ..atomic import write_with
from ..dxa import DxaScan
from ..errors import InputError
from ..image import Image

import pydicom
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.sequence import Sequence as DicomSequence
from pydicom.uid import (
    UID,
    ExplicitVRLittleEndian,
    ImplicitVRLittleEndian,
    JPEG2000Lossless,
    JPEGBaseline8Bit,
    JPEGLSLossless,
    RLELossless,
    generate_uid,
)
from pydicom.valuerep import format_number_as_ds

MR_IMAGE_STORAGE = UID("1.2.840.10008.5.1.4.1.1.4")
ENHANCED_MR_IMAGE_STORAGE = UID("1.2.840.10008.5.1.4.1.1.4.1")
CT_IMAGE_STORAGE = UID("1.2.840.10008.5.1.4.1.1.2")
SECONDARY_CAPTURE_STORAGE = UID("1.2.840.10008.5.1.4.1.1.7")
MULTIFRAME_WORD_SC_STORAGE = UID("1.2.840.10008.5.1.4.1.1.7.3")

#: transfer syntaxes :func:`write_series` can produce
WRITABLE_SYNTAXES = (ExplicitVRLittleEndian, ImplicitVRLittleEndian, RLELossless,
                     JPEGLSLossless, JPEG2000Lossless, JPEGBaseline8Bit)

_SOP_OF_MODALITY = {"MR": MR_IMAGE_STORAGE, "CT": CT_IMAGE_STORAGE}
ANONYMOUS_NAME = "Anonymous"
ANONYMOUS_ID = "ANON0000"


# -- value encoding --------------------------------------------------------------------------
def _ds(x: float) -> str:
    """``x`` as a valid (16 character) Decimal String."""
    return format_number_as_ds(float(x))


def _ds_float(x: float) -> float:
    """The value a reader will see for ``x`` after Decimal String formatting."""
    return float(_ds(x))


def encode_values(array: NDArray, *, allow_signed: bool = True) -> tuple[NDArray, float, float]:
    """Stored 16-bit values plus ``(slope, intercept)`` with ``value = stored * slope + intercept``.

    Integer data fitting int16 (or uint16, or uint16 when ``allow_signed`` is false) is
    stored exactly with slope 1, intercept 0; integer-valued floats likewise. Other data
    is quantised linearly onto the full uint16 range. Non-finite values become the minimum.
    """
    a = np.asarray(array)
    if a.dtype == bool:
        a = a.astype(np.uint8)
    if a.size == 0:
        raise InputError("cannot write an empty image")
    if np.issubdtype(a.dtype, np.floating):
        finite = np.isfinite(a)
        if not finite.all():
            lo = float(a[finite].min()) if finite.any() else 0.0
            a = np.where(finite, a, lo)
    lo, hi = float(a.min()), float(a.max())
    integral = np.issubdtype(a.dtype, np.integer) or bool(np.all(a == np.round(a)))
    if integral:
        if allow_signed and lo >= -32768 and hi <= 32767:
            return a.astype(np.int16), 1.0, 0.0
        if lo >= 0 and hi <= 65535:
            return a.astype(np.uint16), 1.0, 0.0
        if not allow_signed and hi - lo <= 65535:
            return (a.astype(np.int64) - int(lo)).astype(np.uint16), 1.0, float(int(lo))
    intercept = _ds_float(lo)
    # a hair above the exact step so that DS rounding never pushes the maximum past 65535
    slope = _ds_float((hi - intercept) / 65535.0 * (1 + 1e-6)) if hi > intercept else 1.0
    stored = np.clip(np.round((a.astype(np.float64) - intercept) / slope), 0, 65535)
    return stored.astype(np.uint16), slope, intercept


# -- common modules ---------------------------------------------------------------------------
def _now() -> tuple[str, str]:
    t = _dt.datetime.now()
    return t.strftime("%Y%m%d"), t.strftime("%H%M%S")


def _patient_module(ds: Dataset, patient: dict[str, Any] | None) -> None:
    """Patient module (type 2 attributes always present) from a small dict.

    Keys: ``name``, ``id``, ``birth_date`` (YYYYMMDD), ``sex`` (F/M/O), ``age`` (years or a
    DICOM age string), ``height_m``, ``weight_kg``.
    """
    p = dict(patient or {})
    ds.PatientName = str(p.get("name") or ANONYMOUS_NAME)
    ds.PatientID = str(p.get("id") or ANONYMOUS_ID)
    ds.PatientBirthDate = str(p.get("birth_date") or "")
    sex = p.get("sex")
    ds.PatientSex = sex if sex in ("F", "M", "O") else ""
    age = p.get("age")
    if age is not None and age != "":
        ds.PatientAge = age if isinstance(age, str) else f"{int(round(float(age))):03d}Y"
    if p.get("height_m") is not None:
        ds.PatientSize = _ds(p["height_m"])
    if p.get("weight_kg") is not None:
        ds.PatientWeight = _ds(p["weight_kg"])


def _base_dataset(sop_class: UID, modality: str, *, study_uid: str, series_uid: str,
                  frame_uid: str, series_number: int, description: str,
                  patient: dict[str, Any] | None, instance: int, body_part: str = "WHOLEBODY",
                  laterality: str | None = None) -> Dataset:
    date, time = _now()
    ds = Dataset()
    ds.SpecificCharacterSet = "ISO_IR 192"
    ds.SOPClassUID = sop_class
    ds.SOPInstanceUID = generate_uid()
    ds.StudyDate = ds.SeriesDate = ds.ContentDate = date
    ds.StudyTime = ds.SeriesTime = ds.ContentTime = time
    ds.AccessionNumber = ""
    ds.Modality = modality
    ds.Manufacturer = "Intus"
    ds.ReferringPhysicianName = ""
    ds.StudyDescription = ""
    ds.SeriesDescription = description
    # General Series Laterality (type 2C) is required for a paired body part only: Intus images
    # cover the whole body, declared as such, so Laterality is absent (write_series can override)
    ds.BodyPartExamined = body_part
    if laterality:
        ds.Laterality = laterality  # R or L, for a paired body part
    ds.ManufacturerModelName = "Intus"
    _patient_module(ds, patient)
    ds.StudyInstanceUID = study_uid
    ds.SeriesInstanceUID = series_uid
    ds.StudyID = "1"
    ds.SeriesNumber = int(series_number)
    ds.InstanceNumber = int(instance)
    ds.FrameOfReferenceUID = frame_uid
    ds.PositionReferenceIndicator = ""
    return ds


def _pixel_module(ds: Dataset, stored: NDArray, slope: float, intercept: float,
                  *, rescale: bool = True) -> None:
    """Image Pixel module for a stored array ``(rows, cols)`` or ``(frames, rows, cols)``."""
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.Rows, ds.Columns = int(stored.shape[-2]), int(stored.shape[-1])
    bits = stored.dtype.itemsize * 8
    ds.BitsAllocated = ds.BitsStored = bits
    ds.HighBit = bits - 1
    ds.PixelRepresentation = 1 if np.issubdtype(stored.dtype, np.signedinteger) else 0
    if rescale:
        ds.RescaleIntercept = _ds(intercept)
        ds.RescaleSlope = _ds(slope)
    lo, hi = int(stored.min()), int(stored.max())
    center, width = (lo + hi) / 2 * slope + intercept, max((hi - lo) * slope, 1.0)
    ds.WindowCenter, ds.WindowWidth = _ds(center), _ds(width)
    ds.PixelData = np.ascontiguousarray(stored).astype(stored.dtype.newbyteorder("<")).tobytes()


def _file_meta(ds: Dataset, transfer_syntax: UID) -> None:
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = ds.SOPClassUID
    meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
    meta.TransferSyntaxUID = transfer_syntax
    meta.ImplementationClassUID = pydicom.uid.PYDICOM_IMPLEMENTATION_UID
    ds.file_meta = meta


def _encode_pixels(ds: Dataset, transfer_syntax: UID, path: Path) -> None:
    """Set the file meta and, for compressed syntaxes, encode ``ds.PixelData`` in place."""
    ts = UID(transfer_syntax)
    if ts in (ExplicitVRLittleEndian, ImplicitVRLittleEndian):
        _file_meta(ds, ts)
        return
    _file_meta(ds, ExplicitVRLittleEndian)
    if ts == JPEGBaseline8Bit:
        _encode_jpeg_baseline(ds, path)
        return
    if ts not in WRITABLE_SYNTAXES:
        raise InputError(f"cannot write transfer syntax {ts.name} ({ts})", path)
    try:
        ds.compress(ts, generate_instance_uid=False)
    except Exception as exc:  # encoder missing or data outside its limits
        raise InputError(f"cannot encode pixels as {ts.name}: {exc}", path) from exc
    ds.file_meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID


def _encode_jpeg_baseline(ds: Dataset, path: Path) -> None:
    """Lossy 8-bit JPEG Baseline through Pillow (quality 95); the data must fit 0..255."""
    from PIL import Image as PILImage
    from pydicom.encaps import encapsulate

    arr = ds.pixel_array.reshape(-1, ds.Rows, ds.Columns)
    if arr.min() < 0 or arr.max() > 255:
        raise InputError("JPEG Baseline needs stored values in 0..255", path)
    frames = []
    for fr in arr:
        buf = io.BytesIO()
        PILImage.fromarray(fr.astype(np.uint8), mode="L").save(buf, format="JPEG", quality=95)
        frames.append(buf.getvalue())
    if ds.SOPClassUID in (MR_IMAGE_STORAGE, CT_IMAGE_STORAGE):  # these IODs need 16 bits
        ds.SOPClassUID = SECONDARY_CAPTURE_STORAGE
        ds.file_meta.MediaStorageSOPClassUID = SECONDARY_CAPTURE_STORAGE
        ds.ConversionType = "WSD"
        if "ImageOrientationPatient" in ds:  # SC General Image: type 2C Patient Orientation
            iop = [float(v) for v in ds.ImageOrientationPatient]
            ds.PatientOrientation = [_orientation_code(iop[:3]), _orientation_code(iop[3:])]
        if "RescaleSlope" in ds and "RescaleType" not in ds:
            ds.RescaleType = "US"  # type 1C in SC's Modality LUT (unspecified units)
    ds.BitsAllocated = ds.BitsStored = 8
    ds.HighBit = 7
    ds.PixelRepresentation = 0
    ds.LossyImageCompression = "01"
    ds.PixelData = encapsulate(frames)
    ds["PixelData"].VR = "OB"
    ds.file_meta.TransferSyntaxUID = JPEGBaseline8Bit


def _orientation_code(direction: NDArray) -> str:
    """Patient Orientation code (e.g. ``"L"``, ``"FP"``) of an LPS direction vector.

    Letters of the components larger than 1e-3 in magnitude, largest first: +x ``L`` / -x
    ``R``, +y ``P`` / -y ``A``, +z ``H`` / -z ``F``.
    """
    v = np.asarray(direction, dtype=float)
    letters = (("R", "L"), ("A", "P"), ("F", "H"))
    order = np.argsort(-np.abs(v), kind="stable")
    return "".join(letters[a][int(v[a] > 0)] for a in order if abs(v[a]) > 1e-3)


def _save(ds: Dataset, path: Path) -> None:
    def writer(tmp: Path) -> None:
        ds.save_as(tmp, enforce_file_format=True)

    write_with(path, writer)


def _modality_module(ds: Dataset, modality: str, slice_mm: float) -> None:
    ds.ImageType = ["DERIVED", "SECONDARY", "OTHER"]
    if modality == "MR":
        ds.ScanningSequence = "RM"
        ds.SequenceVariant = "NONE"
        ds.ScanOptions = ""
        ds.MRAcquisitionType = "3D"
        ds.RepetitionTime = ""
        ds.EchoTime = ""
        ds.EchoTrainLength = ""
        # no InversionTime (type 2C: only when ScanningSequence has IR) and no TriggerTime
        # (type 2C: only for cardiac-gated images); dciodvfy rejects them otherwise
        ds.ImagedNucleus = "1H"
    elif modality == "CT":
        ds.KVP = ""
        ds.AcquisitionNumber = 1
        ds.RescaleType = "HU"
        ds.ImageType = ["DERIVED", "SECONDARY", "AXIAL"]
    ds.PatientPosition = "HFS"
    ds.SliceThickness = _ds(slice_mm)
    ds.SpacingBetweenSlices = _ds(slice_mm)


# -- series -----------------------------------------------------------------------------------
def write_series(image: Image, folder: str | Path, *, description: str = "", modality: str = "MR",
                 series_number: int = 1, patient: dict[str, Any] | None = None,
                 transfer_syntax: str = ExplicitVRLittleEndian, study_uid: str | None = None,
                 series_uid: str | None = None, frame_of_reference_uid: str | None = None,
                 prefix: str | None = None, patient_position: str = "HFS",
                 body_part: str = "WHOLEBODY", laterality: str | None = None) -> list[Path]:
    """Write ``image`` as an MR or CT Image Storage series, one file per slice ``k``.

    Files are named ``{prefix}{k+1:04d}.dcm`` in ``folder`` (default prefix
    ``S{series_number:03d}_``). Returns the paths in slice order. ``patient`` is the dict
    described in :func:`_patient_module`; ``transfer_syntax`` one of :data:`WRITABLE_SYNTAXES`;
    ``patient_position`` the DICOM Patient Position (``HFS`` head first supine, ``HFP`` prone...);
    ``body_part`` the Body Part Examined (a DICOM defined term, e.g. ``WHOLEBODY``, ``THIGH``);
    ``laterality`` ``R`` or ``L`` for a paired body part (General Series Laterality), else None.
    """
    if laterality not in (None, "R", "L"):
        raise InputError(f"laterality is R, L or None, not {laterality!r}")
    modality = modality.upper()
    if modality not in _SOP_OF_MODALITY:
        raise InputError(f"write_series writes MR or CT series, not {modality!r}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    g = image.geometry
    arr = image.array
    stored, slope, intercept = encode_values(arr)
    study_uid = study_uid or generate_uid()
    series_uid = series_uid or generate_uid()
    frame_uid = frame_of_reference_uid or generate_uid()
    prefix = f"S{int(series_number):03d}_" if prefix is None else prefix
    row_dir, col_dir, k_dir = g.direction[:, 0], g.direction[:, 1], g.direction[:, 2]
    normal = np.cross(row_dir, col_dir)
    iop = [_ds(v) for v in (*row_dir, *col_dir)]
    pixel_spacing = [_ds(g.spacing[1]), _ds(g.spacing[0])]
    paths: list[Path] = []
    for k in range(arr.shape[0]):
        ds = _base_dataset(_SOP_OF_MODALITY[modality], modality, study_uid=study_uid,
                           series_uid=series_uid, frame_uid=frame_uid,
                           series_number=series_number, description=description,
                           patient=patient, instance=k + 1, body_part=body_part,
                           laterality=laterality)
        _modality_module(ds, modality, float(g.spacing[2]))
        ds.PatientPosition = patient_position  # e.g. HFS (supine), HFP (prone)
        ipp = g.origin + k_dir * g.spacing[2] * k
        ds.ImagePositionPatient = [_ds(v) for v in ipp]
        ds.ImageOrientationPatient = iop
        ds.PixelSpacing = pixel_spacing
        ds.SliceLocation = _ds(float(ipp @ normal))
        _pixel_module(ds, stored[k], slope, intercept)
        path = folder / f"{prefix}{k + 1:04d}.dcm"
        _encode_pixels(ds, transfer_syntax, path)
        _save(ds, path)
        paths.append(path)
    return paths


def write_multiframe(image: Image, path: str | Path, *, enhanced: bool = True,
                     description: str = "", series_number: int = 1,
                     patient: dict[str, Any] | None = None,
                     frame_order: Sequence[int] | None = None,
                     transfer_syntax: str = ExplicitVRLittleEndian,
                     study_uid: str | None = None) -> Path:
    """Write ``image`` as one multi-frame file.

    ``enhanced``: Enhanced MR Image Storage with per-frame functional groups (plane
    position per frame; orientation and pixel measures shared), frames stored in
    ``frame_order`` (slice indices, default ``0..n-1``). Otherwise a Multi-frame Grayscale
    Word Secondary Capture with the position of the first frame and
    ``SpacingBetweenSlices`` only (no per-frame positions), frames in slice order.
    """
    path = Path(path)
    g = image.geometry
    n = image.shape[0]
    order = list(range(n)) if frame_order is None else [int(i) for i in frame_order]
    if sorted(order) != list(range(n)):
        raise InputError(f"frame_order must be a permutation of 0..{n - 1}", path)
    stored, slope, intercept = encode_values(image.array, allow_signed=enhanced)
    study_uid = study_uid or generate_uid()
    sop = ENHANCED_MR_IMAGE_STORAGE if enhanced else MULTIFRAME_WORD_SC_STORAGE
    ds = _base_dataset(sop, "MR" if enhanced else "OT", study_uid=study_uid,
                       series_uid=generate_uid(), frame_uid=generate_uid(),
                       series_number=series_number, description=description,
                       patient=patient, instance=1)
    ds.NumberOfFrames = n
    iop = [_ds(v) for v in (*g.direction[:, 0], *g.direction[:, 1])]
    ps = [_ds(g.spacing[1]), _ds(g.spacing[0])]
    if enhanced:
        # Enhanced MR: value 2 of Image Type is PRIMARY (enumerated), value 3 an image flavour
        ds.ImageType = ["DERIVED", "PRIMARY", "VOLUME", "NONE"]
        ds.PatientPosition = "HFS"
        ds.DeviceSerialNumber = "0"  # Enhanced General Equipment (type 1)
        from ..segmentation.provenance import software_version

        ds.SoftwareVersions = software_version()
        ds.AcquisitionDateTime = ds.ContentDate + ds.ContentTime
        ds.ContentQualification = "RESEARCH"
        ds.ResonantNucleus = "1H"
        ds.ApplicableSafetyStandardAgency = "IEC"  # type 1C; a defined term (no SAR recorded)
        ds.ImageComments = ""
        ds.AcquisitionContextSequence = DicomSequence([])
        ds.LossyImageCompression = "00"
        ds.PresentationLUTShape = "IDENTITY"
        ds.PixelPresentation = "MONOCHROME"
        ds.VolumetricProperties = "VOLUME"
        ds.VolumeBasedCalculationTechnique = "NONE"
        ds.ComplexImageComponent = "MAGNITUDE"
        ds.AcquisitionContrast = "UNKNOWN"
        ds.BurnedInAnnotation = "NO"
        ds.InstanceCreationDate, ds.InstanceCreationTime = ds.ContentDate, ds.ContentTime
        ds.DimensionOrganizationSequence = DicomSequence([Dataset()])
        ds.DimensionOrganizationSequence[0].DimensionOrganizationUID = generate_uid()
        dim = Dataset()
        dim.DimensionOrganizationUID = ds.DimensionOrganizationSequence[0].DimensionOrganizationUID
        dim.DimensionIndexPointer = 0x00200032
        dim.FunctionalGroupPointer = 0x00209113
        ds.DimensionIndexSequence = DicomSequence([dim])
        shared = Dataset()
        orient = Dataset()
        orient.ImageOrientationPatient = iop
        measures = Dataset()
        measures.PixelSpacing = ps
        measures.SliceThickness = _ds(g.spacing[2])
        measures.SpacingBetweenSlices = _ds(g.spacing[2])
        transform = Dataset()
        transform.RescaleIntercept = _ds(intercept)
        transform.RescaleSlope = _ds(slope)
        transform.RescaleType = "US"
        frame_type = Dataset()  # MR Image Frame Type macro
        frame_type.FrameType = list(ds.ImageType)
        for kw in ("PixelPresentation", "VolumetricProperties", "VolumeBasedCalculationTechnique",
                   "ComplexImageComponent", "AcquisitionContrast"):
            setattr(frame_type, kw, getattr(ds, kw))
        anatomy = Dataset()  # Frame Anatomy macro: the whole body, laterality unpaired
        region = Dataset()
        region.CodeValue, region.CodingSchemeDesignator = "38266002", "SCT"
        region.CodeMeaning = "Entire body"
        anatomy.AnatomicRegionSequence = DicomSequence([region])
        anatomy.FrameLaterality = "U"
        shared.MRImageFrameTypeSequence = DicomSequence([frame_type])
        shared.FrameAnatomySequence = DicomSequence([anatomy])
        shared.PlaneOrientationSequence = DicomSequence([orient])
        shared.PixelMeasuresSequence = DicomSequence([measures])
        shared.PixelValueTransformationSequence = DicomSequence([transform])
        ds.SharedFunctionalGroupsSequence = DicomSequence([shared])
        per_frame = []
        for f, k in enumerate(order):
            item = Dataset()
            pos = Dataset()
            pos.ImagePositionPatient = [_ds(v) for v in g.origin + g.direction[:, 2] * g.spacing[2] * k]
            content = Dataset()
            content.DimensionIndexValues = [k + 1]
            content.StackID = "1"
            content.InStackPositionNumber = k + 1
            item.PlanePositionSequence = DicomSequence([pos])
            item.FrameContentSequence = DicomSequence([content])
            per_frame.append(item)
        ds.PerFrameFunctionalGroupsSequence = DicomSequence(per_frame)
        _pixel_module(ds, stored[order], slope, intercept, rescale=False)
    else:
        ds.ConversionType = "WSD"
        ds.PatientOrientation = [_orientation_code(g.direction[:, 0]),
                                 _orientation_code(g.direction[:, 1])]
        ds.BurnedInAnnotation = "NO"
        ds.PresentationLUTShape = "IDENTITY"  # type 1C for MONOCHROME2 multi-frame SC
        ds.ImagePositionPatient = [_ds(v) for v in g.origin]  # of the first frame
        ds.ImageOrientationPatient = iop
        ds.PixelSpacing = ps
        ds.SliceThickness = _ds(g.spacing[2])
        ds.SpacingBetweenSlices = _ds(g.spacing[2])
        ds.FrameIncrementPointer = 0x00180088  # SpacingBetweenSlices
        _pixel_module(ds, stored[order], slope, intercept)
        ds.RescaleType = "US"
    _encode_pixels(ds, transfer_syntax, path)
    _save(ds, path)
    return path


# -- DXA --------------------------------------------------------------------------------------
def _dxa_patient(dxa: DxaScan, patient: dict[str, Any] | None) -> dict[str, Any]:
    p = dict(patient or {})
    p.setdefault("sex", dxa.sex)
    if dxa.height_m is not None:
        p.setdefault("height_m", dxa.height_m)
    if dxa.weight_kg is not None:
        p.setdefault("weight_kg", dxa.weight_kg)
    return p


def _dxa_dataset(sop: UID, dxa: DxaScan, *, study_uid: str, series_uid: str, frame_uid: str,
                 series_number: int, description: str, patient: dict[str, Any]) -> Dataset:
    ds = _base_dataset(sop, "BMD", study_uid=study_uid, series_uid=series_uid,
                       frame_uid=frame_uid, series_number=series_number,
                       description=description, patient=patient, instance=1)
    ds.ConversionType = "WSD"
    ds.ImageType = ["DERIVED", "SECONDARY"]
    ds.PatientOrientation = ["L", "F"]  # columns -> patient left, rows -> feet
    row_mm, col_mm = dxa.pixel_spacing_mm
    ds.PixelSpacing = [_ds(row_mm), _ds(col_mm)]
    ds.ImagePositionPatient = [_ds(v) for v in dxa.geometry.origin]
    ds.BurnedInAnnotation = "NO"
    return ds


def write_dxa(dxa: DxaScan, folder: str | Path, *, two_frame: bool = False,
              patient: dict[str, Any] | None = None, study_uid: str | None = None,
              prefix: str = "DXA_") -> list[Path]:
    """Write a DXA scan as Secondary Capture images (Modality ``BMD``).

    Default: two single-frame Secondary Capture files, each its own series —
    ``{prefix}soft.dcm`` ("DXA soft tissue", series 1) and ``{prefix}bone.dcm``
    ("DXA bone", series 2). ``two_frame``: one Multi-frame Grayscale Word SC file
    ``{prefix}2frame.dcm``, frame 1 soft tissue, frame 2 bone (``FrameLabelVector``).
    PatientSex / PatientSize (m) / PatientWeight (kg) come from the scan unless
    ``patient`` overrides them.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    pat = _dxa_patient(dxa, patient)
    study_uid = study_uid or generate_uid()
    frame_uid = generate_uid()
    soft = dxa.soft.array[0]
    bone = dxa.bone.array[0]
    if two_frame:
        stored, slope, intercept = encode_values(np.stack([soft, bone]), allow_signed=False)
        ds = _dxa_dataset(MULTIFRAME_WORD_SC_STORAGE, dxa, study_uid=study_uid,
                          series_uid=generate_uid(), frame_uid=frame_uid, series_number=1,
                          description="DXA soft tissue and bone", patient=pat)
        ds.NumberOfFrames = 2
        ds.FrameLabelVector = ["soft tissue", "bone"]
        ds.FrameIncrementPointer = 0x00182002  # FrameLabelVector
        ds.PresentationLUTShape = "IDENTITY"  # type 1C for MONOCHROME2 multi-frame SC
        ds.ImageComments = "frame 1: soft tissue; frame 2: bone"
        _pixel_module(ds, stored, slope, intercept)
        ds.RescaleType = "US"
        path = folder / f"{prefix}2frame.dcm"
        _encode_pixels(ds, ExplicitVRLittleEndian, path)
        _save(ds, path)
        return [path]
    paths = []
    for number, (arr, name, desc) in enumerate(
            ((soft, "soft", "DXA soft tissue"), (bone, "bone", "DXA bone")), start=1):
        stored, slope, intercept = encode_values(arr, allow_signed=False)
        ds = _dxa_dataset(SECONDARY_CAPTURE_STORAGE, dxa, study_uid=study_uid,
                          series_uid=generate_uid(), frame_uid=frame_uid,
                          series_number=number, description=desc, patient=pat)
        ds.ImageComments = desc
        ds.DerivationDescription = desc
        _pixel_module(ds, stored, slope, intercept)
        ds.RescaleType = "US"
        path = folder / f"{prefix}{name}.dcm"
        _encode_pixels(ds, ExplicitVRLittleEndian, path)
        _save(ds, path)
        paths.append(path)
    return paths
