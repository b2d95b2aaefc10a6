"""DICOM reading and writing: geometry, values, multi-frame, compression, errors, DXA."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pydicom
import pytest
from pydicom.uid import (
    ExplicitVRLittleEndian,
    ImplicitVRLittleEndian,
    JPEG2000Lossless,
    JPEGBaseline8Bit,
    JPEGLSLossless,
    RLELossless,
    generate_uid,
)

from intus.engine.dxa import DxaScan, coronal_geometry
from intus.engine.errors import InputError, JobCancelled, UnsupportedFormatError
from intus.engine.geometry import Geometry
from intus.engine.image import Image
from intus.engine.io import dicom
from intus.engine.io.dicom_write import encode_values, write_dxa, write_multiframe, write_series
from intus.engine.jobs import CancelToken, Progress


def _rotation(ax: float, ay: float, az: float) -> np.ndarray:
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _edit(path: Path, **attrs) -> None:
    ds = pydicom.dcmread(path)
    for k, v in attrs.items():
        if v is None:
            delattr(ds, k)
        else:
            setattr(ds, k, v)
    ds.save_as(path)


def _pydicom_stack(paths) -> np.ndarray:
    return np.stack([pydicom.dcmread(p).pixel_array for p in paths])


def _ramp(shape, dtype=np.int16, lo=-1000, hi=3000, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(lo, hi, size=shape).astype(dtype)


# -- geometry round trips ---------------------------------------------------------------------
def test_axial_round_trip_with_shuffled_file_names(tmp_path):
    arr = _ramp((7, 20, 24))
    g = Geometry(origin=(-120.5, 80.25, -33.0), spacing=(0.8, 0.7, 2.5))
    paths = write_series(Image(arr, g), tmp_path / "s", description="T1 AX", modality="MR")
    rng = np.random.default_rng(3)
    for n, i in enumerate(rng.permutation(len(paths))):  # file names no longer follow the slices
        paths[i].rename(paths[i].with_name(f"x{n:03d}"))
    series = dicom.scan(tmp_path / "s")
    assert len(series) == 1 and series[0].n_files == 7 and series[0].description == "T1 AX"
    img = dicom.load(series)
    assert isinstance(img, Image) and img.modality == "MR"
    np.testing.assert_allclose(img.geometry.affine, g.affine, atol=1e-4)
    assert img.array.dtype == np.int16
    np.testing.assert_array_equal(img.array, arr)
    assert img.metadata["series_description"] == "T1 AX" and img.metadata["warnings"] == []


def test_oblique_round_trip_float_values(tmp_path):
    direction = _rotation(0.3, -0.2, 0.5)
    g = Geometry(origin=(10.0, -20.0, 30.0), spacing=(1.1, 0.9, 3.3), direction=direction)
    vals = np.linspace(-2.5, 17.25, 6 * 15 * 11).reshape(6, 15, 11).astype(np.float32)
    write_series(Image(vals, g), tmp_path, description="obl", modality="MR")
    img = dicom.load(dicom.scan(tmp_path))
    np.testing.assert_allclose(img.geometry.affine, g.affine, atol=1e-4)
    assert img.array.dtype == np.float32
    _, slope, _ = encode_values(vals)
    assert np.abs(img.array - vals).max() <= slope / 2 + 1e-6


def test_left_handed_stack_is_read_in_normal_order(tmp_path):
    """Slices written against the normal (k = -(r x c)) come back reversed, same voxels."""
    direction = np.diag([1.0, 1.0, -1.0])
    g = Geometry(origin=(0, 0, 50), spacing=(1, 1, 2), direction=direction)
    arr = _ramp((5, 6, 7))
    write_series(Image(arr, g), tmp_path)
    img = dicom.load(dicom.scan(tmp_path))
    np.testing.assert_allclose(img.geometry.direction, np.eye(3), atol=1e-6)
    np.testing.assert_array_equal(img.array, arr[::-1])
    ijk = np.array([3, 2, 1])
    np.testing.assert_allclose(img.geometry.index_to_world(ijk),
                               g.index_to_world([3, 2, 5 - 1 - 1]), atol=1e-6)


def test_lps_marker_lands_at_the_patients_left_anterior_superior(tmp_path):
    """A sagittal series (i -> anterior, j -> inferior, k -> left) with one bright voxel at
    a point on the patient's left, anterior, superior side."""
    import SimpleITK as sitk

    direction = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    g = Geometry(origin=(-30.0, 40.0, 60.0), spacing=(2.0, 1.5, 3.0), direction=direction)
    arr = np.zeros((21, 40, 30), np.int16)
    target = np.array([15.0, -8.0, 24.0])  # L, A, S of the origin's neighbourhood: x>0 y<0 z>0
    i, j, k = np.round(g.world_to_index(target)).astype(int)
    arr[k, j, i] = 1000
    paths = write_series(Image(arr, g), tmp_path, modality="MR")
    expected = g.index_to_world([i, j, k])
    assert expected[0] > 0 and expected[1] < 0 and expected[2] > 0
    # independent check 1: the DICOM formula on the file holding the marker
    ds = pydicom.dcmread(paths[k])
    r, c = np.array(ds.ImageOrientationPatient[:3], float), np.array(ds.ImageOrientationPatient[3:], float)
    row_sp, col_sp = (float(v) for v in ds.PixelSpacing)
    jj, ii = np.unravel_index(np.argmax(ds.pixel_array), ds.pixel_array.shape)
    dicom_point = np.array(ds.ImagePositionPatient, float) + r * col_sp * ii + c * row_sp * jj
    np.testing.assert_allclose(dicom_point, expected, atol=1e-4)
    # Intus reads the marker at that LPS point
    img = dicom.load(dicom.scan(tmp_path))
    kk, jj, ii = np.unravel_index(np.argmax(img.array), img.array.shape)
    np.testing.assert_allclose(img.geometry.index_to_world([ii, jj, kk]), expected, atol=1e-4)
    assert img.value_at_world(expected) == 1000
    # independent check 2: SimpleITK (GDCM) agrees on the physical point
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(reader.GetGDCMSeriesFileNames(str(tmp_path)))
    simg = reader.Execute()
    sarr = sitk.GetArrayViewFromImage(simg)
    sk, sj, si = np.unravel_index(np.argmax(sarr), sarr.shape)
    np.testing.assert_allclose(simg.TransformIndexToPhysicalPoint((int(si), int(sj), int(sk))),
                               expected, atol=1e-4)


def test_gantry_tilt_gives_sheared_geometry_with_exact_positions(tmp_path):
    arr = _ramp((5, 8, 9))
    paths = write_series(Image(arr, Geometry(spacing=(1, 1, 2))), tmp_path, modality="CT")
    for k, p in enumerate(paths):  # shift each slice along y: a 10-degree tilt
        _edit(p, ImagePositionPatient=[0.0, float(2 * k * np.tan(np.radians(10))), 2.0 * k])
    img = dicom.load(dicom.scan(tmp_path))
    assert any("tilt" in w for w in img.metadata["warnings"])
    for k, p in enumerate(paths):
        np.testing.assert_allclose(img.geometry.index_to_world([0, 0, k]),
                                   [float(v) for v in pydicom.dcmread(p).ImagePositionPatient], atol=1e-6)
    np.testing.assert_array_equal(img.array, arr)


# -- several series -----------------------------------------------------------------------------
def test_multi_series_folder_listed_and_each_chosen_by_uid(tmp_path):
    study = generate_uid()
    a = _ramp((6, 10, 12), seed=1)
    b = _ramp((3, 16, 14), seed=2)
    write_series(Image(a), tmp_path, description="T1 AX", series_number=3, study_uid=study)
    write_series(Image(b), tmp_path / "sub", description="T2 COR", series_number=5, study_uid=study,
                 modality="CT")
    (tmp_path / "notes.txt").write_text("not a DICOM file")
    series = dicom.scan(tmp_path)
    assert [s.number for s in series] == [3, 5]
    assert [s.description for s in series] == ["T1 AX", "T2 COR"]
    assert all(s.skipped == 1 for s in series)
    summaries = json.loads(json.dumps([s.summary() for s in series]))
    assert summaries[0]["frames"] == 6 and summaries[0]["size"] == [12, 10]
    assert summaries[1]["modality"] == "CT" and summaries[1]["is_dxa"] is False
    first = dicom.load(series, series_uid=series[0].uid)
    second = dicom.load(series, series_uid=series[1].uid)
    np.testing.assert_array_equal(first.array, a)
    np.testing.assert_array_equal(second.array, b)
    assert second.modality == "CT"
    default = dicom.load(series)
    np.testing.assert_array_equal(default.array, a)  # the largest series (6 slices)
    with pytest.raises(InputError) as err:
        dicom.load(series, series_uid="1.2.3.4")
    assert "1.2.3.4" in str(err.value) and series[0].uid in str(err.value) and "T2 COR" in str(err.value)


def test_open_path_and_info_list_series(tmp_path):
    from intus.engine.io import info, open_path

    write_series(Image(_ramp((4, 8, 8))), tmp_path, description="only one", series_number=7)
    st = open_path(tmp_path)
    assert st.images[0].shape == (4, 8, 8)
    facts = info(tmp_path)
    assert facts["series"][0]["description"] == "only one" and facts["series"][0]["number"] == 7


# -- values ---------------------------------------------------------------------------------------
def test_rescale_slope_and_intercept(tmp_path):
    raw = _ramp((3, 6, 5), dtype=np.uint16, lo=0, hi=4000)
    paths = write_series(Image(raw), tmp_path / "int", modality="CT")
    for p in paths:
        _edit(p, RescaleIntercept="-1024", RescaleSlope="1")
    img = dicom.load(dicom.scan(tmp_path / "int"))
    assert img.array.dtype == np.int16
    np.testing.assert_array_equal(img.array, raw.astype(np.int32) - 1024)

    paths = write_series(Image(raw), tmp_path / "float", modality="CT")
    for k, p in enumerate(paths):  # per-slice rescale (as some scanners write)
        _edit(p, RescaleIntercept=f"{-10.5 * k}", RescaleSlope="0.25")
    img = dicom.load(dicom.scan(tmp_path / "float"))
    assert img.array.dtype == np.float32
    expected = raw * 0.25 + (-10.5 * np.arange(3))[:, None, None]
    np.testing.assert_allclose(img.array, expected, rtol=1e-6)

    paths = write_series(Image(raw), tmp_path / "wide", modality="CT")
    for p in paths:  # integral but beyond int16 -> float32, exact
        _edit(p, RescaleIntercept="30000", RescaleSlope="1")
    img = dicom.load(dicom.scan(tmp_path / "wide"))
    assert img.array.dtype == np.float32
    np.testing.assert_array_equal(img.array, raw.astype(np.float64) + 30000)


def test_metadata_holds_series_and_patient_facts(tmp_path):
    write_series(Image(_ramp((2, 4, 4))), tmp_path, description="desc", series_number=4,
                 patient={"sex": "F", "age": 42, "height_m": 1.68, "weight_kg": 61.5})
    img = dicom.load(dicom.scan(tmp_path))
    md = img.metadata
    assert md["series_description"] == "desc" and md["series_number"] == 4 and md["modality"] == "MR"
    assert md["patient_sex"] == "F" and md["patient_age"] == "042Y"
    assert md["patient_height_m"] == pytest.approx(1.68) and md["patient_weight_kg"] == pytest.approx(61.5)
    json.dumps(md)
    ds = pydicom.dcmread(next(tmp_path.iterdir()))
    assert ds.PatientName == "Anonymous" and ds.PatientID


def test_written_files_carry_required_attributes(tmp_path):
    paths = write_series(Image(_ramp((2, 4, 4))), tmp_path / "mr", modality="MR")
    ct = write_series(Image(_ramp((2, 4, 4))), tmp_path / "ct", modality="CT")
    required_mr = ["PatientName", "PatientID", "PatientBirthDate", "PatientSex", "StudyInstanceUID",
                   "StudyDate", "StudyTime", "ReferringPhysicianName", "StudyID", "AccessionNumber",
                   "Modality", "SeriesInstanceUID", "SeriesNumber", "FrameOfReferenceUID",
                   "PositionReferenceIndicator", "Manufacturer", "InstanceNumber", "PixelSpacing",
                   "ImageOrientationPatient", "ImagePositionPatient", "SliceThickness",
                   "SamplesPerPixel", "PhotometricInterpretation", "Rows", "Columns",
                   "BitsAllocated", "BitsStored", "HighBit", "PixelRepresentation", "ImageType",
                   "ScanningSequence", "SequenceVariant", "ScanOptions", "MRAcquisitionType",
                   "EchoTime", "EchoTrainLength", "SOPClassUID", "SOPInstanceUID", "PatientPosition"]
    ds = pydicom.dcmread(paths[0])
    assert all(k in ds for k in required_mr), [k for k in required_mr if k not in ds]
    assert ds.SOPClassUID == "1.2.840.10008.5.1.4.1.1.4"
    assert ds.file_meta.MediaStorageSOPInstanceUID == ds.SOPInstanceUID
    assert ds.file_meta.TransferSyntaxUID == ExplicitVRLittleEndian
    ds = pydicom.dcmread(ct[0])
    assert ds.SOPClassUID == "1.2.840.10008.5.1.4.1.1.2"
    assert all(k in ds for k in ("RescaleIntercept", "RescaleSlope", "KVP", "AcquisitionNumber"))
    assert not list(tmp_path.rglob(".*"))  # no temporary files left behind


# -- multi-frame -------------------------------------------------------------------------------
def test_enhanced_multiframe_with_per_frame_positions(tmp_path):
    g = Geometry(origin=(5, 6, 7), spacing=(0.9, 1.2, 2.0), direction=_rotation(0.1, 0.2, -0.3))
    arr = _ramp((6, 9, 11))
    order = [3, 0, 5, 1, 4, 2]
    path = write_multiframe(Image(arr, g), tmp_path / "enh.dcm", frame_order=order)
    series = dicom.scan(path)
    assert series[0].n_frames == 6 and series[0].n_files == 1
    img = dicom.load(series)
    np.testing.assert_allclose(img.geometry.affine, g.affine, atol=1e-4)
    np.testing.assert_array_equal(img.array, arr)
    plan = dicom.plan_series(series[0])
    frames = pydicom.dcmread(path).pixel_array
    np.testing.assert_array_equal(frames[[fr for _, fr in plan.order]], img.array)


def test_plain_multiframe_stacks_frames_with_a_warning(tmp_path):
    g = Geometry(origin=(1, 2, 3), spacing=(0.5, 0.5, 4.0))
    arr = _ramp((4, 6, 5), lo=0, hi=3000)
    path = write_multiframe(Image(arr, g), tmp_path / "mf.dcm", enhanced=False)
    img = dicom.load(dicom.scan(path))
    np.testing.assert_array_equal(img.array, arr)
    assert img.geometry.isclose(g)
    assert any("stacked in file order" in w and "4 mm" in w for w in img.metadata["warnings"])


# -- compressed transfer syntaxes ---------------------------------------------------------------
@pytest.mark.parametrize("syntax", [ImplicitVRLittleEndian, RLELossless, JPEGLSLossless, JPEG2000Lossless])
def test_lossless_syntaxes_decode_like_pydicom(tmp_path, syntax):
    arr = _ramp((3, 33, 37))  # JPEG 2000 (6 resolution levels) needs 32 pixels or more
    g = Geometry(origin=(1, 2, 3), spacing=(0.5, 0.6, 1.5))
    paths = write_series(Image(arr, g), tmp_path, transfer_syntax=syntax)
    assert pydicom.dcmread(paths[0]).file_meta.TransferSyntaxUID == syntax
    img = dicom.load(dicom.scan(tmp_path))
    np.testing.assert_array_equal(img.array, _pydicom_stack(paths))
    np.testing.assert_array_equal(img.array, arr)
    assert img.geometry.isclose(g)


def test_jpeg_baseline_decodes_like_pydicom(tmp_path):
    arr = _ramp((2, 16, 16), lo=0, hi=255)
    paths = write_series(Image(arr), tmp_path, transfer_syntax=JPEGBaseline8Bit)
    ds = pydicom.dcmread(paths[0])
    assert ds.file_meta.TransferSyntaxUID == JPEGBaseline8Bit and ds.BitsAllocated == 8
    img = dicom.load(dicom.scan(tmp_path))
    np.testing.assert_array_equal(img.array, _pydicom_stack(paths))
    assert np.abs(img.array.astype(int) - arr).max() < 40  # lossy but close


@pytest.mark.parametrize("syntax", ["1.2.840.10008.1.2.5", "1.2.840.10008.1.2.4.50",
                                    "1.2.840.10008.1.2.4.51", "1.2.840.10008.1.2.4.57",
                                    "1.2.840.10008.1.2.4.70", "1.2.840.10008.1.2.4.80",
                                    "1.2.840.10008.1.2.4.81", "1.2.840.10008.1.2.4.90",
                                    "1.2.840.10008.1.2.4.91", "1.2.840.10008.1.2.1.99"])
def test_pydicom_finds_a_decoder_for_each_compressed_syntax(syntax):
    from pydicom.pixels import get_decoder

    decoder = get_decoder(syntax)
    assert decoder.is_available, (syntax, decoder.missing_dependencies)


def _corpus_file(name: str) -> Path:
    import importlib.util

    spec = importlib.util.find_spec("data_store")
    p = Path(spec.origin).parent / "data" / name
    if not p.exists():
        p = Path(pydicom.__file__).parent / "data" / "test_files" / name
    return p


@pytest.mark.parametrize("name", ["JPGLosslessP14SV1_1s_1f_8b.dcm", "JPEG-LL.dcm", "JPGExtended.dcm",
                                  "693_J2KI.dcm", "JPEGLSNearLossless_16.dcm", "MR_small_RLE.dcm"])
def test_corpus_jpeg_family_decodes_like_pydicom(name):
    path = _corpus_file(name)
    img = dicom.load(dicom.scan(path))
    ds = pydicom.dcmread(path)
    expected = ds.pixel_array.astype(np.float64) * float(ds.get("RescaleSlope", 1)) + float(ds.get("RescaleIntercept", 0))
    np.testing.assert_allclose(img.array[0].astype(np.float64), expected, rtol=1e-6)


# -- fast path == pydicom -------------------------------------------------------------------------
@pytest.mark.parametrize("bits,signed,stored", [(8, False, 8), (16, True, 16), (16, False, 12),
                                                (16, True, 12), (32, False, 32), (32, True, 20)])
@pytest.mark.parametrize("syntax", [ExplicitVRLittleEndian, ImplicitVRLittleEndian])
def test_fast_path_equals_pydicom_pixel_array(tmp_path, bits, signed, stored, syntax):
    rng = np.random.default_rng(bits + stored)
    dtype = np.dtype(f"{'i' if signed else 'u'}{bits // 8}")
    info = np.iinfo(dtype)
    shape = (3, 7, 9)  # odd sizes: 8-bit frames of odd length
    raw = rng.integers(max(info.min, -2**31), min(info.max, 2**31 - 1), size=shape, endpoint=True).astype(dtype)
    paths = write_series(Image(_ramp(shape)), tmp_path, transfer_syntax=syntax)
    for k, p in enumerate(paths):  # any bits above BitsStored are garbage the reader must ignore
        ds = pydicom.dcmread(p)
        ds.BitsAllocated, ds.BitsStored, ds.HighBit = bits, stored, stored - 1
        ds.PixelRepresentation = int(signed)
        ds.PixelData = raw[k].tobytes()
        ds["PixelData"].VR = "OB" if bits == 8 else "OW"
        ds.save_as(p)
    series = dicom.scan(tmp_path)
    assert all(f.fast for f in series[0].files)
    fast = dicom.read_series(series[0])
    slow = dicom.read_series(series[0], fast=False)
    ref = _pydicom_stack(paths)
    assert fast.array.dtype == slow.array.dtype
    np.testing.assert_array_equal(fast.array, slow.array)
    np.testing.assert_array_equal(fast.array.astype(np.float64), ref.astype(np.float64))


def test_fast_header_parser_agrees_with_pydicom(tmp_path):
    import dataclasses

    files = write_series(Image(_ramp((2, 5, 6))), tmp_path / "a", patient={"sex": "M", "age": 30},
                         description="Ünïcode desc")
    files += write_series(Image(_ramp((2, 5, 6))), tmp_path / "b", transfer_syntax=ImplicitVRLittleEndian)
    files += write_series(Image(_ramp((2, 5, 6))), tmp_path / "c", transfer_syntax=RLELossless)
    corpus = [_corpus_file(n) for n in ("CT_small.dcm", "MR_small_implicit.dcm", "693_UNCI.dcm",
                                        "JPEG-LL.dcm", "MR-SIEMENS-DICOM-WithOverlays.dcm",
                                        "emri_small.dcm", "rtdose.dcm")]
    compared = 0
    for p in files + corpus:
        size = p.stat().st_size
        parsed = dicom._fast_header(p, size)
        if parsed is None:  # left to pydicom (sequences it does not walk, other syntaxes)
            assert p in corpus, p
            continue
        compared += 1
        values, ts, tag, off, length, end = parsed
        fast = dicom._build_file(p, values.get, ts, tag, off, length, end, size, frames=None)
        ref = dicom._pydicom_header(p, True, size)
        assert dataclasses.asdict(fast) == dataclasses.asdict(ref), p
    assert compared >= len(files) + 4


# -- errors ----------------------------------------------------------------------------------------
def test_missing_slice_is_inconsistent_spacing(tmp_path):
    paths = write_series(Image(_ramp((6, 4, 4)), Geometry(spacing=(1, 1, 2))), tmp_path,
                         description="T1 AX", series_number=3)
    paths[3].unlink()
    series = dicom.scan(tmp_path)
    with pytest.raises(InputError) as err:
        dicom.load(series)
    msg = str(err.value)
    assert "inconsistent slice spacing" in msg and "2 mm vs 4 mm" in msg
    assert "series 3 ('T1 AX')" in msg and str(tmp_path) in msg


def test_small_position_jitter_is_accepted(tmp_path):
    paths = write_series(Image(_ramp((5, 4, 4)), Geometry(spacing=(1, 1, 2))), tmp_path)
    jitter = [0.0, 0.01, -0.012, 0.008, 0.0]  # under 1 % of 2 mm
    for k, p in enumerate(paths):
        _edit(p, ImagePositionPatient=[0.0, 0.0, 2.0 * k + jitter[k]])
    img = dicom.load(dicom.scan(tmp_path))
    assert img.geometry.spacing[2] == pytest.approx(2.0, abs=0.01)


def test_duplicate_positions_raise(tmp_path):
    paths = write_series(Image(_ramp((4, 4, 4)), Geometry(spacing=(1, 1, 2))), tmp_path)
    _edit(paths[2], ImagePositionPatient=[0.0, 0.0, 2.0])
    with pytest.raises(InputError, match="same position") as err:
        dicom.load(dicom.scan(tmp_path))
    assert str(tmp_path) in str(err.value)


def test_mixed_sizes_and_orientations_in_one_series_raise(tmp_path):
    uid = generate_uid()
    write_series(Image(_ramp((3, 4, 4))), tmp_path / "size", series_uid=uid, prefix="a")
    write_series(Image(_ramp((3, 5, 4)), Geometry(origin=(0, 0, 10))), tmp_path / "size",
                 series_uid=uid, prefix="b")
    with pytest.raises(InputError, match="mixes image sizes") as err:
        dicom.load(dicom.scan(tmp_path / "size"))
    assert str(tmp_path / "size") in str(err.value)
    uid = generate_uid()
    write_series(Image(_ramp((3, 4, 4))), tmp_path / "ori", series_uid=uid, prefix="a")
    write_series(Image(_ramp((3, 4, 4)), Geometry(origin=(0, 0, 10), direction=_rotation(0.4, 0, 0))),
                 tmp_path / "ori", series_uid=uid, prefix="b")
    with pytest.raises(InputError, match="mixes slice orientations"):
        dicom.load(dicom.scan(tmp_path / "ori"))


def test_truncated_files_raise_with_their_path(tmp_path):
    paths = write_series(Image(_ramp((3, 16, 16))), tmp_path / "pix")
    data = paths[1].read_bytes()
    paths[1].write_bytes(data[:-100])  # pixel data cut short
    with pytest.raises(InputError) as err:
        dicom.load(dicom.scan(tmp_path / "pix"))
    assert str(paths[1]) in str(err.value) and "truncated" in str(err.value)
    one = tmp_path / "head" / "cut.dcm"
    one.parent.mkdir()
    one.write_bytes(data[:400])  # header cut short
    with pytest.raises(InputError) as err:
        dicom.load(dicom.scan(one))
    assert str(one) in str(err.value)


def test_non_dicom_and_empty_inputs_raise(tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("hello, not DICOM")
    with pytest.raises(InputError, match="not a DICOM file") as err:
        dicom.scan(text)
    assert str(text) in str(err.value)
    with pytest.raises(InputError, match="no DICOM images") as err:
        dicom.scan(tmp_path)
    assert str(tmp_path) in str(err.value)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="empty") as err:
        dicom.scan(empty)
    assert str(empty) in str(err.value)
    with pytest.raises(InputError, match="no such file"):
        dicom.scan(tmp_path / "missing")


def test_retired_colour_encodings_are_unsupported(tmp_path):
    # RGB / YBR / palette colour open as RGB images (test_dicom_colour.py); CMYK is retired
    path = write_series(Image(_ramp((1, 4, 4), lo=0, hi=200)), tmp_path)[0]
    ds = pydicom.dcmread(path)
    ds.SamplesPerPixel, ds.PhotometricInterpretation, ds.PlanarConfiguration = 4, "CMYK", 0
    ds.BitsAllocated = ds.BitsStored = 8
    ds.HighBit, ds.PixelRepresentation = 7, 0
    ds.PixelData = np.zeros((4, 4, 4), np.uint8).tobytes()
    ds.save_as(path)
    with pytest.raises(UnsupportedFormatError, match="colour"):
        dicom.load(dicom.scan(path))


def test_cancel_and_progress(tmp_path):
    write_series(Image(_ramp((5, 4, 4))), tmp_path)
    seen: list[float] = []
    series = dicom.scan(tmp_path, progress=Progress(lambda f, m: seen.append(f)))
    dicom.load(series, progress=Progress(lambda f, m: seen.append(f)))
    assert seen and max(seen) == 1.0
    token = CancelToken()
    token.cancel()
    with pytest.raises(JobCancelled):
        dicom.scan(tmp_path, cancel=token)
    with pytest.raises(JobCancelled):
        dicom.load(series, cancel=token)


# -- DXA --------------------------------------------------------------------------------------------
def _dxa(sex="F") -> DxaScan:
    rng = np.random.default_rng(5)
    soft = rng.uniform(0.0, 2.5, size=(1, 30, 20)).astype(np.float32)
    bone = rng.integers(0, 1200, size=(1, 30, 20)).astype(np.int16)
    g = coronal_geometry((0.6, 0.3), origin=(-100.0, 0.0, 800.0))
    return DxaScan(soft=Image(soft, g, modality="DXA"), bone=Image(bone, g, modality="DXA"),
                   sex=sex, height_m=1.64, weight_kg=58.5)


def _check_dxa(got: DxaScan, ref: DxaScan, two_frame: bool = False) -> None:
    assert isinstance(got, DxaScan)
    assert got.sex == ref.sex and got.height_m == pytest.approx(ref.height_m)
    assert got.weight_kg == pytest.approx(ref.weight_kg)
    assert got.geometry.isclose(ref.geometry)
    assert got.pixel_spacing_mm == pytest.approx(ref.pixel_spacing_mm)
    if two_frame:  # one rescale for both frames: both quantised
        _, slope, _ = encode_values(np.concatenate([ref.soft.array, ref.bone.array]), allow_signed=False)
        assert np.abs(got.bone.array - ref.bone.array).max() <= slope / 2 + 1e-3
    else:  # integer bone values are stored exactly
        np.testing.assert_array_equal(got.bone.array, ref.bone.array)
        _, slope, _ = encode_values(ref.soft.array, allow_signed=False)
    assert np.abs(got.soft.array - ref.soft.array).max() <= slope / 2 + 1e-6


def test_dxa_pair_round_trip(tmp_path):
    ref = _dxa()
    paths = write_dxa(ref, tmp_path)
    assert len(paths) == 2
    for n, p in enumerate(paths[::-1]):  # names give nothing away
        p.rename(tmp_path / f"img{n}")
    series = dicom.scan(tmp_path)
    assert all(s.is_dxa and s.summary()["is_dxa"] for s in series)
    got = dicom.load(series)
    _check_dxa(got, ref)
    assert got.metadata["warnings"] == []
    again = dicom.read_dxa(sorted(tmp_path.iterdir()))
    _check_dxa(again, ref)
    ds = pydicom.dcmread(tmp_path / "img0")
    assert ds.Modality == "BMD" and ds.SOPClassUID == "1.2.840.10008.5.1.4.1.1.7"


def test_dxa_two_frame_round_trip_and_frame_labels(tmp_path):
    ref = _dxa(sex="M")
    (path,) = write_dxa(ref, tmp_path, two_frame=True)
    got = dicom.load(dicom.scan(path))
    _check_dxa(got, ref, two_frame=True)
    ds = pydicom.dcmread(path)
    ds.FrameLabelVector = ["bone", "soft tissue"]  # the labels decide which frame is which
    ds.save_as(path)
    swapped = dicom.load(dicom.scan(path))
    np.testing.assert_array_equal(swapped.soft.array, got.bone.array)
    np.testing.assert_array_equal(swapped.bone.array, got.soft.array)


def test_dxa_pair_without_keywords_keeps_file_order_with_warning(tmp_path):
    ref = _dxa()
    paths = write_dxa(ref, tmp_path)  # series 1 soft, series 2 bone
    for p in paths:
        _edit(p, SeriesDescription="DXA image", ImageComments=None, DerivationDescription=None)
    got = dicom.load(dicom.scan(tmp_path))
    _check_dxa(got, ref)
    assert any("cannot tell" in w for w in got.metadata["warnings"])


def test_dxa_series_chosen_by_uid_and_volume_wins_by_default(tmp_path):
    ref = _dxa()
    write_dxa(ref, tmp_path / "dxa")
    write_series(Image(_ramp((4, 5, 5))), tmp_path / "mr", description="MR body")
    series = dicom.scan(tmp_path)
    assert isinstance(dicom.load(series), Image)
    bone_uid = next(s.uid for s in series if s.description == "DXA bone")
    _check_dxa(dicom.load(series, series_uid=bone_uid), ref)
