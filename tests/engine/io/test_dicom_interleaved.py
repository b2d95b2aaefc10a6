"""Two acquisitions interleaved in one SeriesInstanceUID (slice positions not on one regular
grid, or on one grid but numbered / acquired as two stacks) are listed as two series."""
from __future__ import annotations

import numpy as np
import pydicom
import pytest
from pydicom.uid import generate_uid

from intus.engine.errors import InputError
from intus.engine.geometry import Geometry
from intus.engine.image import Image
from intus.engine.io import dicom, info
from intus.engine.io.dicom_write import write_series


def _vol(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 1000, size=(n, 6, 5)).astype(np.int16)


def _two_stacks(folder, offset_mm: float, step_mm: float = 5.0, n: int = 4):
    """Stack A at z = 0, step, 2 step...; stack B shifted by ``offset_mm``; one series UID;
    InstanceNumbers 1..n in each stack (as two acquisitions written apart)."""
    uid = generate_uid()
    a, b = _vol(n, 1), _vol(n, 2)
    write_series(Image(a, Geometry(spacing=(1, 1, step_mm))), folder, series_uid=uid,
                 description="T2 AX", prefix="A_")
    write_series(Image(b, Geometry(origin=(0, 0, offset_mm), spacing=(1, 1, step_mm))), folder,
                 series_uid=uid, description="T2 AX", prefix="B_")
    return uid, a, b


def _check_split(folder, uid, a, b, step_mm, evidence):
    series = dicom.scan(folder)
    assert [s.uid for s in series] == [f"{uid}.stack1", f"{uid}.stack2"]
    assert [s.description for s in series] == ["T2 AX (interleaved stack 1 of 2)",
                                               "T2 AX (interleaved stack 2 of 2)"]
    assert all(evidence in s.warnings[-1] and "interleaved stacks" in s.warnings[-1] for s in series)
    for s, want in zip(series, (a, b)):
        img = dicom.load(series, series_uid=s.uid)
        np.testing.assert_array_equal(img.array, want)
        assert img.geometry.spacing[2] == pytest.approx(step_mm)
        assert img.metadata["series_uid"] == uid  # the real DICOM UID, for references
        assert any("interleaved stacks" in w for w in img.metadata["warnings"])
    listed = info(folder)["series"]
    assert [d["description"] for d in listed] == [s.description for s in series]


def test_half_slice_interleave_with_separate_numbering_is_two_series(tmp_path):
    uid, a, b = _two_stacks(tmp_path, offset_mm=2.5)
    _check_split(tmp_path, uid, a, b, 5.0, "InstanceNumbers are numbered separately")


def test_uneven_interleave_is_two_series_not_a_spacing_error(tmp_path):
    uid, a, b = _two_stacks(tmp_path, offset_mm=2.0)
    _check_split(tmp_path, uid, a, b, 5.0, "not one regular grid")


def test_half_slice_interleave_told_apart_by_acquisition_number(tmp_path):
    uid, a, b = _two_stacks(tmp_path, offset_mm=2.5)
    files = sorted(tmp_path.glob("*.dcm"), key=lambda p: float(pydicom.dcmread(p).ImagePositionPatient[2]))
    for k, p in enumerate(files):  # one numbering along the merged positions
        ds = pydicom.dcmread(p)
        ds.InstanceNumber = k + 1
        ds.AcquisitionNumber = 1 if p.name.startswith("A_") else 2
        ds.save_as(p)
    _check_split(tmp_path, uid, a, b, 5.0, "AcquisitionNumbers differ")


def test_one_regular_series_is_not_split(tmp_path):
    vol = _vol(8, 3)
    write_series(Image(vol, Geometry(spacing=(1, 1, 2.5))), tmp_path, description="T1")
    series = dicom.scan(tmp_path)
    assert len(series) == 1 and not any("interleaved" in w for w in series[0].warnings)
    np.testing.assert_array_equal(dicom.load(series).array, vol)
    for p in tmp_path.glob("*.dcm"):  # anonymised: every InstanceNumber the same
        ds = pydicom.dcmread(p)
        ds.InstanceNumber = 1
        ds.save_as(p)
    series = dicom.scan(tmp_path)
    assert len(series) == 1
    np.testing.assert_array_equal(dicom.load(series).array, vol)


def test_a_missing_slice_is_still_an_error_not_two_stacks(tmp_path):
    paths = write_series(Image(_vol(8, 4), Geometry(spacing=(1, 1, 2))), tmp_path)
    paths[4].unlink()
    series = dicom.scan(tmp_path)
    assert len(series) == 1
    with pytest.raises(InputError, match="inconsistent slice spacing"):
        dicom.load(series)
