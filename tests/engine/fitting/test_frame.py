"""The position a scan was taken in (DICOM Patient Position, metadata) and the fits it conflicts with."""
from __future__ import annotations

import numpy as np

from intus.engine.dxa import DxaScan, coronal_geometry
from intus.engine.fitting.frame import fit_position, frame_conflicts, normalise_position, position_of
from intus.engine.geometry import Geometry
from intus.engine.image import Image
from intus.engine.io import open_path
from intus.engine.io.dicom_write import write_series
from intus.engine.study import Study


def test_positions_from_dicom_codes_and_words():
    assert [normalise_position(v) for v in ("HFS", "ffs", "HFP", "FFP", "HFDL", "FFDR", "Prone", "", None, "sitting")] \
        == ["supine", "supine", "prone", "prone", "left decubitus", "right decubitus", "prone", None, None, None]


def test_the_dicom_reader_keeps_the_patient_position(tmp_path):
    vol = (np.arange(4 * 6 * 5, dtype=np.int16).reshape(4, 6, 5) * 7)
    img = Image(vol, Geometry(spacing=(1.0, 1.2, 3.0)), name="T1", modality="MR")
    write_series(img, tmp_path / "prone", patient_position="HFP")
    write_series(img, tmp_path / "supine", patient_position="FFS")
    prone, supine = (open_path(tmp_path / name).images[0] for name in ("prone", "supine"))
    assert prone.metadata["patient_position"] == "HFP" and position_of(prone) == "prone"
    assert supine.metadata["patient_position"] == "FFS" and position_of(supine) == "supine"
    from intus.engine.io.dicom_write import write_dxa

    g = coronal_geometry((1.5, 1.5))
    dxa = DxaScan(Image(np.full((1, 8, 6), 2.0, np.float32), g, name="soft", modality="DXA"),
                  Image(np.full((1, 8, 6), 1.0, np.float32), g, name="bone", modality="DXA"))
    import pydicom

    for path in write_dxa(dxa, tmp_path / "dxa"):  # a vendor's export that says how the patient lay
        ds = pydicom.dcmread(path)
        ds.PatientPosition = "HFS"
        ds.save_as(path)
    back = open_path(tmp_path / "dxa").dxa
    assert back.metadata["patient_position"] == "HFS" and position_of(back) == "supine"


def _study(mri_position, dxa_position):
    g = coronal_geometry((2.0, 2.0))
    dxa = DxaScan(Image(np.ones((1, 8, 6), np.float32), g, name="soft", modality="DXA"),
                  Image(np.ones((1, 8, 6), np.float32), g, name="bone", modality="DXA"),
                  metadata={"position": dxa_position} if dxa_position else {})
    mri = Image(np.zeros((4, 5, 6), np.int16), Geometry(), name="MRI", modality="MR",
                metadata={"patient_position": mri_position} if mri_position else {})
    return Study(name="s", images=[mri], dxa=dxa)


class _Result:  # what frame_conflicts reads of a BodyFitResult: kind, name, source
    def __init__(self, kind, source):
        self.kind, self.name, self.source = kind, f"{kind.upper()} body fit", source


def test_a_supine_dxa_fit_conflicts_with_a_prone_mri_only():
    st = _study("HFP", "supine")
    dxa_fit = _Result("dxa", {"input": "DXA scan (soft)"})
    assert fit_position(dxa_fit, st) == "supine"  # from the scan it was fitted to
    (msg,) = frame_conflicts(dxa_fit, st)
    assert "fitted supine" in msg and "'MRI' was taken prone" in msg
    mri_fit = _Result("mri", {"input": "s", "item": "MRI", "position": "prone"})
    (msg,) = frame_conflicts(mri_fit, st)
    assert "DXA scan (soft) was taken supine" in msg
    assert frame_conflicts(dxa_fit, _study("HFS", "supine")) == []  # same position
    assert frame_conflicts(dxa_fit, _study(None, "supine")) == []  # the MRI does not say: no claim
    assert frame_conflicts(_Result("dxa", {}), _study("HFP", None)) == []  # the fit's own position unknown
