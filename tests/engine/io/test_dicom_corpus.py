"""Every DICOM file of the pydicom corpora either decodes through Intus to pydicom's pixels
(after the modality rescale / LUT) or fails with an :class:`IntusError`."""
from __future__ import annotations

import importlib.util
import warnings
from pathlib import Path

import numpy as np
import pydicom
import pytest
from pydicom.pixels import apply_modality_lut

from intus.engine.errors import IntusError
from intus.engine.image import Image
from intus.engine.io import dicom


def _corpus() -> list[Path]:
    files: list[Path] = []
    spec = importlib.util.find_spec("data_store")
    if spec is not None and spec.origin:
        data = Path(spec.origin).parent / "data"
        files += sorted(p for p in data.iterdir() if p.is_file())
    test_files = Path(pydicom.__file__).parent / "data" / "test_files"
    files += sorted(test_files.glob("*.dcm"))
    return files


FILES = _corpus()

#: greyscale files pydicom decodes: Intus must load these (not just fail cleanly)
MUST_DECODE = {
    "693_J2KI.dcm", "693_J2KR.dcm", "693_UNCI.dcm", "693_UNCR.dcm", "CT_small.dcm",
    "JPEG-LL.dcm", "JPEG2000.dcm", "JPEG2000_UNC.dcm", "JPEGLSNearLossless_08.dcm",
    "JPEGLSNearLossless_16.dcm", "JPGExtended.dcm", "JPGLosslessP14SV1_1s_1f_8b.dcm",
    "J2K_pixelrep_mismatch.dcm", "MR-SIEMENS-DICOM-WithOverlays.dcm", "MR2_J2KI.dcm",
    "MR2_J2KR.dcm", "MR2_UNCI.dcm", "MR2_UNCR.dcm", "MR_small.dcm", "MR_small_RLE.dcm",
    "MR_small_bigendian.dcm", "MR_small_expb.dcm", "MR_small_implicit.dcm",
    "MR_small_jp2klossless.dcm", "MR_small_jpeg_ls_lossless.dcm", "MR_small_padded.dcm",
    "RG1_J2KI.dcm", "RG1_J2KR.dcm", "RG1_UNCI.dcm", "RG1_UNCR.dcm", "RG3_J2KI.dcm",
    "RG3_J2KR.dcm", "RG3_UNCI.dcm", "RG3_UNCR.dcm", "bad_sequence.dcm", "eCT_Supplemental.dcm",
    "emri_small.dcm", "emri_small_RLE.dcm", "emri_small_big_endian.dcm",
    "emri_small_jpeg_2k_lossless.dcm", "emri_small_jpeg_ls_lossless.dcm", "examples_overlay.dcm",
    "explicit_VR-UN.dcm", "image_dfl.dcm", "liver.dcm", "liver_1frame.dcm", "liver_expb.dcm",
    "liver_expb_1frame.dcm", "mlut_18.dcm", "rtdose.dcm", "rtdose_1frame.dcm", "rtdose_expb.dcm",
    "rtdose_expb_1frame.dcm", "rtdose_rle.dcm", "rtdose_rle_1frame.dcm", "vlut_04.dcm",
}


def test_corpus_is_installed():
    assert len(FILES) > 100, "pydicom-data and pydicom's test files should be installed"


def _per_frame_rescale(ds, n_frames: int) -> list[tuple[float, float] | None]:
    """(slope, intercept) of each frame as the standard places them: per-frame functional
    group, else shared group, else the top-level Modality LUT module; None = no rescale."""
    def from_group(group):
        if group is None or "PixelValueTransformationSequence" not in group:
            return None
        item = group.PixelValueTransformationSequence[0]
        if "RescaleSlope" not in item and "RescaleIntercept" not in item:
            return None
        return float(item.get("RescaleSlope", 1) or 1), float(item.get("RescaleIntercept", 0) or 0)

    shared = ds.SharedFunctionalGroupsSequence[0] if ds.get("SharedFunctionalGroupsSequence") else None
    per = ds.get("PerFrameFunctionalGroupsSequence") or []
    top = None
    if "RescaleSlope" in ds or "RescaleIntercept" in ds:
        top = float(ds.get("RescaleSlope", 1) or 1), float(ds.get("RescaleIntercept", 0) or 0)
    out = []
    for f in range(n_frames):
        r = from_group(per[f]) if f < len(per) else None
        out.append(r or from_group(shared) or top)
    return out


def _expected(path: Path) -> np.ndarray:
    """pydicom's own decode with the modality transform applied, frames first (float64)."""
    ds = pydicom.dcmread(path, force=True)
    arr = np.asarray(ds.pixel_array)
    n = int(ds.get("NumberOfFrames", 1) or 1)
    if n == 1 and arr.ndim == 2:
        arr = arr[None]
    if ds.get("ModalityLUTSequence"):
        return np.asarray(apply_modality_lut(arr, ds), dtype=np.float64)
    out = arr.astype(np.float64)
    for f, r in enumerate(_per_frame_rescale(ds, arr.shape[0])):
        if r is not None:
            slope, icpt = r
            out[f] = out[f] * (slope if slope != 0 else 1.0) + icpt
    return out


@pytest.mark.parametrize("path", FILES, ids=[f"{p.parent.name}/{p.name}" for p in FILES])
def test_corpus_file_decodes_like_pydicom_or_fails_cleanly(path: Path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            series = dicom.scan(path)
            loaded = dicom.load(series)
        except IntusError as exc:
            assert path.name not in MUST_DECODE, f"{path.name} should load: {exc}"
            assert str(path) in str(exc) or path.name in str(exc), str(exc)
            return
        expected = _expected(path)
    if isinstance(loaded, dicom.DxaScan):  # a two-frame DXA file: frames in either order
        got = np.concatenate([loaded.soft.array, loaded.bone.array]).astype(np.float64)
        assert got.shape == expected.shape
        assert np.allclose(got, expected, rtol=1e-6) or np.allclose(got, expected[::-1], rtol=1e-6)
        return
    assert isinstance(loaded, Image)
    if loaded.rgb:  # colour: compared with pydicom's RGB in test_dicom_colour.py
        assert loaded.array.dtype == np.uint8 and loaded.array.shape[-1] == 3
        return
    order = dicom.plan_series(series[0]).order
    assert len(series) == 1 and all(fi == 0 for fi, _ in order)
    expected = expected[[fr for _, fr in order]]
    got = loaded.array
    assert got.shape == expected.shape
    if np.issubdtype(got.dtype, np.integer) or got.dtype == np.float64:  # exact
        assert got.dtype in (np.int16, np.int32, np.float64)
        np.testing.assert_array_equal(got.astype(np.float64), expected)
    else:
        assert got.dtype == np.float32
        np.testing.assert_allclose(got.astype(np.float64), expected, rtol=1e-6, atol=1e-9)
