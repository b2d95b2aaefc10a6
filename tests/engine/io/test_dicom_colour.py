"""Colour DICOM (RGB, YBR_*, PALETTE COLOR) opens as an RGB :class:`Image`: every colour
file of the pydicom corpora that pydicom decodes here equals pydicom's own decoded and
converted pixels (YBR -> RGB, palette expanded, scaled to 8 bits), on the file's geometry;
grayscale-only methods refuse a colour image unless a channel / luminance is chosen."""
from __future__ import annotations

import sys
import warnings
from pathlib import Path

import numpy as np
import pydicom
import pytest
from pydicom.pixels import apply_color_lut

from intus.engine.errors import InputError, IntusError
from intus.engine.fitting.run import body_mask
from intus.engine.image import Image, luminance, require_grayscale
from intus.engine.io import dicom
from intus.engine.segmentation.mri import segment_mri

sys.path.insert(0, str(Path(__file__).parent))
from test_dicom_corpus import FILES  # noqa: E402  (the same corpus as the greyscale test)


def _colour_files() -> list[Path]:
    out = []
    for p in FILES:
        try:
            ds = pydicom.dcmread(p, force=True, stop_before_pixels=True)
        except Exception:  # noqa: BLE001
            continue
        pi = str(ds.get("PhotometricInterpretation", "")).strip().upper()
        spp = ds.get("SamplesPerPixel", 1)
        if (isinstance(spp, int) and spp == 3) or pi == "PALETTE COLOR":
            out.append(p)
    return out


COLOUR = _colour_files()
BY_NAME = {p.name: p for p in COLOUR}


def _expected_rgb(path: Path) -> np.ndarray | None:
    """pydicom's decode (YBR converted to RGB, palette applied) as uint8 ``(n, r, c, 3)``;
    ``None`` when pydicom cannot decode the file here."""
    ds = pydicom.dcmread(path, force=True)
    try:
        arr = np.asarray(ds.pixel_array)
    except Exception:  # noqa: BLE001
        return None
    if str(ds.PhotometricInterpretation).upper() == "PALETTE COLOR":
        arr = np.asarray(apply_color_lut(arr, ds))
        bits = int(ds.RedPaletteColorLookupTableDescriptor[2])
        arr = arr >> 8 if arr.dtype.itemsize > 1 and bits > 8 else arr
    else:
        bits = int(ds.BitsStored)
        arr = np.clip(arr.astype(np.int64), 0, (1 << bits) - 1) >> max(bits - 8, 0)
    n = int(ds.get("NumberOfFrames", 1) or 1)
    if n == 1 and arr.ndim == 3:
        arr = arr[None]
    return arr.astype(np.uint8)


def test_corpus_has_colour_files():
    assert len(COLOUR) >= 35, f"pydicom-data colour files missing ({len(COLOUR)} found)"


@pytest.mark.parametrize("path", COLOUR, ids=[p.name for p in COLOUR])
def test_colour_file_opens_as_rgb_like_pydicom(path: Path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        expected = _expected_rgb(path)
        try:
            series = dicom.scan(path)
            im = dicom.load(series)
        except IntusError as exc:
            assert expected is None, f"{path.name} should open as RGB: {exc}"
            assert str(path) in str(exc) or path.name in str(exc), str(exc)
            return
    assert expected is not None
    assert isinstance(im, Image) and im.rgb and im.metadata["rgb"]
    assert im.array.dtype == np.uint8 and im.array.ndim == 4 and im.array.shape[-1] == 3
    order = [fr for _, fr in dicom.plan_series(series[0]).order]
    expected = expected[order]
    assert im.array.shape == expected.shape
    assert im.shape == expected.shape[:3]
    np.testing.assert_array_equal(im.array, expected)
    ds = pydicom.dcmread(path, force=True, stop_before_pixels=True)
    ps = ds.get("PixelSpacing")
    if ps is not None and len(ps) == 2 and all(float(v) > 0 for v in ps):
        assert im.geometry.spacing[:2] == pytest.approx((float(ps[1]), float(ps[0])))
    ipp = ds.get("ImagePositionPatient")
    if ipp is not None and len(ipp) == 3 and im.shape[0] == 1:
        assert np.allclose(im.geometry.origin, [float(v) for v in ipp])


#: SC_rgb*: ten horizontal bands of known colour, sampled at row 5 + 10 n, column 50
BANDS = [(255, 0, 0), (255, 128, 128), (0, 255, 0), (128, 255, 128), (0, 0, 255),
         (128, 128, 255), (0, 0, 0), (64, 64, 64), (192, 192, 192), (255, 255, 255)]


@pytest.mark.parametrize("name,tol", [("SC_rgb.dcm", 0), ("SC_rgb_16bit.dcm", 0),
                                      ("SC_ybr_full_uncompressed.dcm", 6),  # YBR: 8-bit rounding
                                      ("SC_ybr_full_422_uncompressed.dcm", 6)])
def test_known_colours_survive_the_colour_space(name: str, tol: int):
    im = dicom.read_file(BY_NAME[name])
    got = np.array([im.array[0, 5 + 10 * n, 50] for n in range(10)], dtype=int)
    assert np.abs(got - np.array(BANDS)).max() <= tol
    # the value readout of an RGB voxel (LPS mm -> nearest voxel)
    world = im.geometry.index_to_world([50, 5, 0])
    assert np.abs(np.array(im.rgb_at_world(world)) - BANDS[0]).max() <= tol
    assert im.value_at_world(world) == pytest.approx(float(luminance(np.array(BANDS[0]))), abs=tol + 0.5)


def test_palette_colour_expands_through_the_lut():
    path = BY_NAME["examples_palette.dcm"]
    ds = pydicom.dcmread(path)
    idx = np.asarray(ds.pixel_array)
    im = dicom.read_file(path)
    assert im.rgb and im.shape == (1, *idx.shape)
    red, green = ds.RedPaletteColorLookupTableData, ds.GreenPaletteColorLookupTableData
    first = int(ds.RedPaletteColorLookupTableDescriptor[1])
    bits = int(ds.RedPaletteColorLookupTableDescriptor[2])
    dt = np.dtype("<u2") if bits > 8 else np.dtype("u1")
    r_lut, g_lut = np.frombuffer(red, dt), np.frombuffer(green, dt)
    shift = 8 if bits > 8 else 0
    for (j, i) in [(10, 10), (175, 400), (300, 700), (100, 200)]:
        k = int(np.clip(int(idx[j, i]) - first, 0, len(r_lut) - 1))
        assert im.array[0, j, i, 0] == r_lut[k] >> shift
        assert im.array[0, j, i, 1] == g_lut[k] >> shift
    assert len(np.unique(im.array.reshape(-1, 3), axis=0)) > 8  # real colours, not grey
    assert np.any(im.array[..., 0] != im.array[..., 1])


def test_multiframe_colour_is_a_volume_of_rgb_frames():
    im = dicom.read_file(BY_NAME["examples_ybr_color.dcm"])
    assert im.rgb and im.shape == (30, 240, 320) and im.array.shape == (30, 240, 320, 3)
    assert not im.is_2d


def test_grayscale_methods_refuse_colour_and_take_a_channel():
    im = dicom.read_file(BY_NAME["examples_ybr_color.dcm"])
    with pytest.raises(InputError) as err:
        body_mask(im)
    msg = str(err.value)
    assert im.name in msg and "grayscale" in msg and "luminance" in msg
    with pytest.raises(InputError, match="grayscale"):
        segment_mri(im)
    mask = body_mask(im, channel="luminance")
    assert mask.shape == im.shape and mask.any()
    lum = require_grayscale(im, "test", "luminance")
    w = np.array([0.299, 0.587, 0.114])
    np.testing.assert_allclose(lum.array, im.array.astype(np.float64) @ w, atol=1e-3)
    assert lum.geometry is im.geometry and not lum.rgb
    g = im.grayscale("g")
    np.testing.assert_array_equal(g.array, im.array[..., 1])
    with pytest.raises(InputError, match="channel"):
        im.grayscale("alpha")
    grey = Image(np.zeros((2, 3, 4), np.int16))
    assert require_grayscale(grey, "test") is grey


def test_a_colour_image_is_not_saved_as_a_wrong_nifti(tmp_path):
    from intus.engine.io import nifti

    im = dicom.read_file(BY_NAME["SC_rgb.dcm"])
    with pytest.raises(InputError, match="colour"):
        nifti.write_image(im, tmp_path / "c.nii.gz")
    assert not (tmp_path / "c.nii.gz").exists()
    nifti.write_image(im.grayscale("luminance"), tmp_path / "l.nii.gz")
    assert nifti.read_image(tmp_path / "l.nii.gz").shape == im.shape
