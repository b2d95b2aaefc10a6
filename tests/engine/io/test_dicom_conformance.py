"""What Intus writes is valid DICOM: dciodvfy (dicom3tools, installed by scripts/bootstrap.sh)
reports no error on the phantom's MRI series and DXA files, on the other writer variants and
on DICOM-SEG outputs, de-identified ones included (warnings are allowed)."""
from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pydicom
import pytest

from intus.engine.dxa import DxaScan, coronal_geometry
from intus.engine.image import Image
from intus.engine.io.deidentify import SALT_ENV, Pseudonymizer, run_pseudonymizer
from intus.engine.io.dicom_write import WRITABLE_SYNTAXES, write_dxa, write_multiframe, write_series
from intus.engine.io.labels import read_dicom_seg, write_dicom_seg
from intus.engine.labels import LabelMap, LabelTable

# the Anny cache (about 60 s to build) must survive temporary INTUS_CACHE_DIRs
os.environ.setdefault("INTUS_ANNY_CACHE_DIR", str(Path.home() / ".cache" / "intus" / "anny"))

#: identifiers planted in the source images; none may reach a de-identified SEG
SOURCE_IDS = {"PatientName": "Doe^Jane^Quincy", "PatientID": "MRN-4711-0815", "PatientBirthDate": "19610223",
              "AccessionNumber": "ACC20261218", "OtherPatientIDs": "OLD-ID-9931",
              "ReferringPhysicianName": "House^Gregory", "StudyID": "STUDY-8841",
              "StudyDescription": "Jane Doe follow-up"}


def dciodvfy(path: Path) -> tuple[list[str], list[str]]:
    """(errors, all lines) of dciodvfy on one file."""
    exe = shutil.which("dciodvfy")
    assert exe, "dciodvfy is missing: run scripts/bootstrap.sh (Debian package dicom3tools)"
    r = subprocess.run([exe, str(path)], capture_output=True, text=True, timeout=120)
    lines = (r.stdout + r.stderr).splitlines()
    return [ln for ln in lines if ln.startswith("Error")], lines


def assert_valid(path: Path) -> None:
    errors, lines = dciodvfy(path)
    assert lines and not any("not a DICOM" in ln or "Failed" in ln for ln in lines), lines
    assert errors == [], f"{path.name}: {errors}"


def _ramp(shape, lo=0, hi=900) -> np.ndarray:
    return np.linspace(lo, hi, int(np.prod(shape))).reshape(shape).astype(np.int16)


@pytest.fixture(scope="module")
def phantom(tmp_path_factory):
    """A tiny written phantom (coarse grids, rough bones: the DICOM does not depend on them)."""
    from intus.engine.phantom.generate import PhantomSettings, simulate_phantom, write_phantom
    from intus.engine.phantom.table import TableSettings
    from intus.engine.phantom.tissues import TissueModel

    settings = PhantomSettings(mri_spacing=(8.0, 8.0, 30.0), mri_supersample=(1, 1), dxa_pixel_mm=6.0,
                               bones="rough", tissue=TissueModel(coarse_mm=8.0),
                               table=TableSettings(grid_mm=12.0, gap_mm=12.0, outer=4))
    data = simulate_phantom(5, settings=settings)
    folder = tmp_path_factory.mktemp("phantom_dicom")
    write_phantom(data, folder)
    return folder, data


def test_dciodvfy_sees_the_errors_the_writers_used_to_make(tmp_path):
    # the control: the attributes the writers used to get wrong are errors to dciodvfy
    (path,) = write_series(Image(_ramp((1, 8, 8))), tmp_path, modality="MR")
    assert_valid(path)
    ds = pydicom.dcmread(path)
    ds.InversionTime = ds.TriggerTime = ""
    del ds.BodyPartExamined
    ds.save_as(tmp_path / "bad.dcm")
    errors, _ = dciodvfy(tmp_path / "bad.dcm")
    joined = "\n".join(errors)
    assert "<InversionTime>" in joined and "<TriggerTime>" in joined and "<Laterality>" in joined


def test_phantom_mri_series_is_valid(phantom):
    folder, data = phantom
    files = sorted((folder / "mri_dicom").glob("*.dcm"))
    assert len(files) == data.mri.shape[0] >= 3
    for f in (files[0], files[len(files) // 2], files[-1]):
        assert_valid(f)
    ds = pydicom.dcmread(files[0], stop_before_pixels=True)
    assert ds.BodyPartExamined == "WHOLEBODY" and "Laterality" not in ds
    assert "InversionTime" not in ds and "TriggerTime" not in ds and ds.PatientPosition == "HFP"


def test_phantom_dxa_files_are_valid(phantom, tmp_path):
    folder, data = phantom
    files = sorted((folder / "dxa_dicom").glob("*.dcm"))
    assert len(files) == 2
    for f in files:
        assert_valid(f)
    (two,) = write_dxa(data.dxa, tmp_path, two_frame=True)
    assert_valid(two)


@pytest.mark.parametrize("syntax", WRITABLE_SYNTAXES, ids=lambda s: s.name)
def test_every_transfer_syntax_and_modality_is_valid(tmp_path, syntax):
    img = Image(_ramp((2, 32, 32), 0, 250))  # 8-bit range: JPEG Baseline can hold it
    for modality in ("MR", "CT"):
        paths = write_series(img, tmp_path / modality, modality=modality, transfer_syntax=syntax,
                             body_part="THIGH", laterality="R")
        assert_valid(paths[0])
        assert pydicom.dcmread(paths[0], stop_before_pixels=True).Laterality == "R"


def test_multiframe_files_are_valid(tmp_path):
    img = Image(_ramp((3, 8, 8)))
    assert_valid(write_multiframe(img, tmp_path / "enhanced.dcm", enhanced=True, frame_order=[2, 0, 1]))
    assert_valid(write_multiframe(img, tmp_path / "sc.dcm", enhanced=False))


def test_phantom_dicom_seg_outputs_are_valid(phantom, tmp_path):
    folder, data = phantom
    seg = write_dicom_seg(data.labels, tmp_path / "tissues.dcm", folder / "mri_dicom")
    assert_valid(seg)
    np.testing.assert_array_equal(read_dicom_seg(seg, reference=data.mri).array, data.labels.array)
    seg_dxa = write_dicom_seg(data.dxa_masks, tmp_path / "dxa.dcm", folder / "dxa_dicom")
    assert_valid(seg_dxa)
    assert pydicom.dcmread(seg_dxa, stop_before_pixels=True).PatientOrientation == ["L", "F"]


def _identified_series(folder: Path, patient_id: str = SOURCE_IDS["PatientID"]) -> tuple[Image, list[Path]]:
    img = Image(_ramp((3, 12, 10)))
    paths = write_series(img, folder, modality="MR",
                         patient={"name": SOURCE_IDS["PatientName"], "id": patient_id,
                                  "birth_date": SOURCE_IDS["PatientBirthDate"], "sex": "F"})
    for p in paths:
        ds = pydicom.dcmread(p)
        for kw, value in SOURCE_IDS.items():
            if kw not in ("PatientID",):
                setattr(ds, kw, value)
        ds.StudyDate = "20081130"
        ds.save_as(p)
    return img, paths


def _labels(img: Image, seed: int = 0) -> LabelMap:
    a = np.zeros(img.shape, np.uint8)
    a[:, 2:8, 3:7] = 1
    a[1 + seed % 2, 6:10, 1:4] = 3
    return LabelMap(a, img.geometry, LabelTable.named("tissues"), provenance={"method": "mri-classic"})


def test_deidentified_seg_carries_no_source_identifier_and_is_valid(tmp_path):
    img, paths = _identified_series(tmp_path / "src")
    seg = write_dicom_seg(_labels(img), tmp_path / "seg.dcm", paths, deidentify=True)
    assert_valid(seg)
    raw = seg.read_bytes()
    for kw, value in SOURCE_IDS.items():
        for part in value.split("^"):
            assert part.encode() not in raw, (kw, part)
    ds = pydicom.dcmread(seg)
    assert ds.PatientID.startswith("ANON") and str(ds.PatientName) == ds.PatientID
    assert ds.PatientBirthDate == "" and ds.AccessionNumber.startswith("A") and len(ds.AccessionNumber) == 16
    assert ds.PatientSex == "F" and ds.PatientAge == "047Y"  # computed from birth and study date
    assert ds.PatientIdentityRemoved == "YES" and ds.DeidentificationMethod
    src = pydicom.dcmread(paths[0], stop_before_pixels=True)
    assert src.PatientID == SOURCE_IDS["PatientID"]  # the source files are untouched
    assert ds.StudyInstanceUID == src.StudyInstanceUID  # the SEG still joins its study ...
    np.testing.assert_array_equal(read_dicom_seg(seg, reference=img).array, _labels(img).array)  # ... and grid


def test_pseudonyms_are_consistent_within_a_run_and_salted(tmp_path):
    img, paths = _identified_series(tmp_path / "a")
    img_b, paths_b = _identified_series(tmp_path / "b", patient_id="MRN-0000-0002")
    one = pydicom.dcmread(write_dicom_seg(_labels(img), tmp_path / "1.dcm", paths, deidentify=True))
    two = pydicom.dcmread(write_dicom_seg(_labels(img, 1), tmp_path / "2.dcm", paths, deidentify=True))
    other = pydicom.dcmread(write_dicom_seg(_labels(img_b), tmp_path / "3.dcm", paths_b, deidentify=True))
    assert one.PatientID == two.PatientID and one.AccessionNumber == two.AccessionNumber
    assert one.PatientID != other.PatientID
    assert one.PatientID == run_pseudonymizer().patient_pseudonym(SOURCE_IDS["PatientID"])
    # a caller's salt: reproducible across runs, and unlike this run's random salt
    salted = [pydicom.dcmread(write_dicom_seg(_labels(img), tmp_path / f"s{k}.dcm", paths,
                                              deidentify=Pseudonymizer(b"site secret")))
              for k in range(2)]
    assert salted[0].PatientID == salted[1].PatientID != one.PatientID
    assert Pseudonymizer(b"x").patient_pseudonym("") != Pseudonymizer(b"x").patient_pseudonym("", "A^B")


def test_a_site_salt_gives_the_same_pseudonyms_in_every_run(tmp_path, monkeypatch):
    img, paths = _identified_series(tmp_path / "a")
    monkeypatch.setenv(SALT_ENV, "site secret")
    env = pydicom.dcmread(write_dicom_seg(_labels(img), tmp_path / "e.dcm", paths, deidentify=True))
    assert env.PatientID == Pseudonymizer(b"site secret").patient_pseudonym(SOURCE_IDS["PatientID"])
    monkeypatch.delenv(SALT_ENV)
    assert run_pseudonymizer().patient_pseudonym(SOURCE_IDS["PatientID"]) != env.PatientID


def test_deidentified_dxa_seg_is_valid(tmp_path):
    g = coronal_geometry((1.2, 0.9), origin=(-200.0, 0.0, 900.0))
    rng = np.random.default_rng(3)
    dxa = DxaScan(Image(rng.random((1, 20, 14)), g), Image(rng.random((1, 20, 14)), g), sex="M")
    paths = write_dxa(dxa, tmp_path / "dxa", patient={"name": "Roe^Richard", "id": "DXA-31337"})
    a = np.zeros((1, 20, 14), np.uint8)
    a[0, 4:15, 3:10] = 1
    seg = write_dicom_seg(LabelMap(a, g, LabelTable.named("tissues")), tmp_path / "seg.dcm", paths,
                          deidentify=True)
    assert_valid(seg)
    raw = seg.read_bytes()
    assert b"Roe" not in raw and b"Richard" not in raw and b"DXA-31337" not in raw
