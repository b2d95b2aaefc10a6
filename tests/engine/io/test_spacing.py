"""Pixel spacings the file does not state: marked on the loaded object, refused for
measurements, given by the user (engine.io.spacing)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pydicom
import pytest

from intus.engine.dxa import DxaScan, coronal_geometry
from intus.engine.errors import InputError
from intus.engine.geometry import Geometry
from intus.engine.image import Image
from intus.engine.io import dicom, open_path
from intus.engine.io.dicom_write import write_dxa, write_multiframe, write_series
from intus.engine.io.spacing import (
    SPACING_ASSUMED,
    apply_pixel_spacing,
    assumed_spacing_items,
    is_spacing_assumed,
    require_stated_spacing,
)
from intus.engine.labels import LabelMap, LabelTable
from intus.engine.study import Study


def _strip(paths) -> None:
    for p in paths:
        ds = pydicom.dcmread(p)
        for kw in ("PixelSpacing", "ImagerPixelSpacing"):
            if kw in ds:
                delattr(ds, kw)
        ds.save_as(p)


def _volume(tmp_path: Path, strip: bool) -> list[Path]:
    g = Geometry(origin=(-10.0, 5.0, 20.0), spacing=(0.8, 0.7, 2.5))
    paths = write_series(Image(np.arange(4 * 6 * 5, dtype=np.int16).reshape(4, 6, 5), g),
                         tmp_path / ("bare" if strip else "full"), description="T1", modality="MR")
    if strip:
        _strip(paths)
    return paths


def _dxa(tmp_path: Path, strip: bool) -> list[Path]:
    g = coronal_geometry((2.0, 1.5))
    rng = np.random.default_rng(0)
    scan = DxaScan(Image(rng.random((1, 12, 9), dtype=np.float32) * 100, g),
                   Image(rng.random((1, 12, 9), dtype=np.float32) * 10, g), sex="F")
    paths = write_dxa(scan, tmp_path / ("dxa_bare" if strip else "dxa_full"))
    if strip:
        _strip(paths)
    return paths


def test_a_series_without_pixel_spacing_is_marked_assumed(tmp_path):
    img = dicom.load(dicom.scan(_volume(tmp_path, strip=True)[0].parent))
    assert img.metadata[SPACING_ASSUMED] is True and is_spacing_assumed(img)
    assert np.allclose(img.geometry.spacing, (1.0, 1.0, 2.5))  # slice step from positions, not assumed
    assert any("PixelSpacing" in w for w in img.metadata["warnings"])
    full = dicom.load(dicom.scan(_volume(tmp_path, strip=False)[0].parent))
    assert SPACING_ASSUMED not in full.metadata and not is_spacing_assumed(full)
    # one file without positions (a single slice) and a multi-frame file without spacing
    one = dicom.read_file(_volume(tmp_path / "one", strip=True)[0])
    assert is_spacing_assumed(one)
    mf = write_multiframe(Image(np.zeros((3, 4, 5), np.int16), Geometry(spacing=(0.5, 0.5, 3))),
                          tmp_path / "mf.dcm", enhanced=False)
    ds = pydicom.dcmread(mf)
    assert "PixelSpacing" in ds
    del ds.PixelSpacing
    ds.save_as(mf)
    assert is_spacing_assumed(dicom.read_file(mf))


def test_a_dxa_scan_without_pixel_spacing_is_marked_assumed(tmp_path):
    dxa = dicom.read_dxa(_dxa(tmp_path, strip=True))
    assert dxa.metadata[SPACING_ASSUMED] is True
    assert is_spacing_assumed(dxa) and is_spacing_assumed(dxa.soft) and is_spacing_assumed(dxa.bone)
    assert dxa.pixel_spacing_mm == (1.0, 1.0)
    full = dicom.read_dxa(_dxa(tmp_path, strip=False))
    assert not is_spacing_assumed(full) and full.pixel_spacing_mm == pytest.approx((2.0, 1.5))


def test_measurements_refuse_assumed_spacing_until_the_user_gives_it(tmp_path):
    st = open_path(_volume(tmp_path, strip=True)[0].parent)
    img = st.images[0]
    on_grid = LabelMap(np.ones(img.shape, np.uint8), img.geometry, LabelTable.default_for([1]), name="m")
    st.labels.append(on_grid)
    assert assumed_spacing_items(st) == [img.name]
    with pytest.raises(InputError, match="cannot fit the body model.*PixelSpacing.*--spacing"):
        require_stated_spacing(st, "fit the body model")
    with pytest.raises(InputError, match="positive"):
        apply_pixel_spacing(st, (0.7, -1))
    assert apply_pixel_spacing(st, (0.7, 0.8)) == [img.name]
    # (row, column) mm -> spacing (i = column, j = row); slice step and placement kept
    assert np.allclose(img.geometry.spacing, (0.8, 0.7, 2.5)) and np.allclose(img.geometry.origin, (-10, 5, 20))
    assert on_grid.geometry.isclose(img.geometry)
    assert not is_spacing_assumed(img) and img.metadata["spacing_given"] == [0.7, 0.8]
    require_stated_spacing(st, "fit the body model")  # no error now
    assert any("given by the user" in w for w in st.warnings)
    with pytest.raises(InputError, match="state their pixel spacing"):
        apply_pixel_spacing(st, (0.7, 0.8))


def test_open_path_spacing_fixes_a_dxa_and_the_mark_survives_a_study_save(tmp_path):
    bare = _dxa(tmp_path, strip=True)[0].parent
    st = open_path(bare)
    assert assumed_spacing_items(st) == ["DXA scan"]
    st.save(tmp_path / "study")
    back = Study.load(tmp_path / "study")
    assert assumed_spacing_items(back) == ["DXA scan"]
    assert back.dxa.spacing_assumed and back.dxa.soft.spacing_assumed and back.dxa.bone.spacing_assumed
    given = open_path(tmp_path / "study", spacing=(2.0, 1.5))
    assert given.dxa.pixel_spacing_mm == pytest.approx((2.0, 1.5))
    assert given.dxa.bone.geometry.isclose(given.dxa.soft.geometry) and not assumed_spacing_items(given)
    fixed = open_path(bare, spacing=(2.0, 1.5))
    assert fixed.dxa.pixel_spacing_mm == pytest.approx((2.0, 1.5))
    with pytest.raises(InputError, match="state their pixel spacing"):
        open_path(_dxa(tmp_path, strip=False)[0].parent, spacing=(2.0, 1.5))
