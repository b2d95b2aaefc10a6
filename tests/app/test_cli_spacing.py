"""`intus` on files without PixelSpacing (refused for fits and measurements unless --spacing
gives it), and `intus segment --out x.dcm` (a DICOM-SEG on the source DICOM's grid)."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from intus.engine.geometry import Geometry
from intus.engine.image import Image


def intus(*args):
    return subprocess.run([sys.executable, "-m", "intus.app.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=300)


def strip_spacing(folder: Path) -> None:
    """Remove PixelSpacing / ImagerPixelSpacing from every DICOM file in ``folder``."""
    import pydicom

    for f in sorted(folder.glob("*.dcm")):
        ds = pydicom.dcmread(f)
        for kw in ("PixelSpacing", "ImagerPixelSpacing"):
            if kw in ds:
                delattr(ds, kw)
        ds.save_as(f)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """The analytic demo's DXA (3 mm pixels) and 60 slices of its MRI (3 x 3 x 6 mm) as DICOM,
    each also without PixelSpacing."""
    from intus.engine.demo import simulate
    from intus.engine.io.dicom_write import write_dxa, write_series

    root = tmp_path_factory.mktemp("spacing")
    d = simulate(0)
    g = d.mri.geometry
    mri = Image(d.mri.array[100:160], Geometry(g.index_to_world([0, 0, 100]), g.spacing, g.direction),
                name="T1", modality="MR")
    assert np.allclose(d.dxa.pixel_spacing_mm, (3.0, 3.0)) and np.allclose(g.spacing, (3, 3, 6))
    for tag in ("", "_nospacing"):
        write_dxa(d.dxa, root / f"dxa{tag}")
        write_series(mri, root / f"mri{tag}", description="T1")
    strip_spacing(root / "dxa_nospacing")
    strip_spacing(root / "mri_nospacing")
    return root


def test_info_says_the_spacing_is_assumed_and_spacing_gives_it(data):
    r = intus("info", data / "mri_nospacing", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["spacing_assumed"] is True and d["spacing"] == pytest.approx([1, 1, 6])
    assert any("PixelSpacing" in w for w in d["warnings"])
    assert "spacing ASSUMED" in intus("info", data / "mri_nospacing").stdout
    given = json.loads(intus("info", data / "mri_nospacing", "--spacing", 3, 3, "--json").stdout)
    assert "spacing_assumed" not in given and given["spacing"] == pytest.approx([3, 3, 6])
    stated = json.loads(intus("info", data / "mri", "--json").stdout)
    assert "spacing_assumed" not in stated and stated["spacing"] == pytest.approx([3, 3, 6])
    dxa = json.loads(intus("info", data / "dxa_nospacing", "--json").stdout)
    assert dxa["kind"] == "dxa" and dxa["spacing_assumed"] is True


def test_segment_refuses_an_assumed_spacing_and_measures_with_the_given_one(data, tmp_path):
    out = tmp_path / "masks.nii.gz"
    r = intus("segment", data / "dxa_nospacing", "--out", out, "--json")
    assert r.returncode == 2 and r.stdout == "" and not out.exists()
    assert "PixelSpacing" in r.stderr and "--spacing" in r.stderr
    ref = intus("segment", data / "dxa", "--out", tmp_path / "ref.nii.gz", "--json")
    assert ref.returncode == 0, ref.stderr
    r = intus("segment", data / "dxa_nospacing", "--out", out, "--spacing", 3, 3, "--json")
    assert r.returncode == 0, r.stderr
    areas = {row["name"]: row["area_cm2"] for row in json.loads(r.stdout)["labels"]}
    expect = {row["name"]: row["area_cm2"] for row in json.loads(ref.stdout)["labels"]}
    assert areas["Body"] > 1000 and areas == pytest.approx(expect, rel=1e-9)
    from intus.engine.io.labels import read_labels_any

    assert read_labels_any(out).geometry.spacing[:2] == pytest.approx([3, 3])
    # a file that states its spacing is not overridden
    r = intus("segment", data / "dxa", "--out", tmp_path / "x.nii.gz", "--spacing", 1, 1)
    assert r.returncode == 2 and "state their pixel spacing" in r.stderr
    r = intus("segment", data / "dxa_nospacing", "--out", tmp_path / "x.nii.gz", "--spacing", 0, 1)
    assert r.returncode == 2 and "positive" in r.stderr


def test_fit_refuses_an_assumed_spacing_and_fits_with_the_given_one(data, tmp_path):
    r = intus("fit", data / "dxa_nospacing", "--out", tmp_path / "fit", "--json", "-q")
    assert r.returncode == 2 and r.stdout == "" and not (tmp_path / "fit").exists()
    assert "cannot fit the body model" in r.stderr and "--spacing ROW_MM COL_MM" in r.stderr
    r = intus("fit", data / "mri_nospacing", "--out", tmp_path / "fit", "--json", "-q")
    assert r.returncode == 2 and "'T1'" in r.stderr
    r = intus("fit", data / "dxa_nospacing", "--out", tmp_path / "fit", "--spacing", 3, 3, "--json", "-q")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["kind"] == "dxa" and 0.85 <= d["iou"] <= 1.0 and d["flagged"] is False
    assert d["work_spacing_mm"] == pytest.approx(3.0)


def test_segment_of_a_dicom_series_writes_a_dicom_seg_on_its_grid(data, tmp_path):
    from intus.engine.io import open_path
    from intus.engine.io.labels import read_dicom_seg, read_labels_any

    out = tmp_path / "tissues.dcm"
    fast = ("--param", "bias_correction=false")  # N4 is not what this test is about
    r = intus("segment", data / "mri", "--out", out, *fast, "--json")
    assert r.returncode == 0, r.stderr
    rows = {row["name"]: row["voxels"] for row in json.loads(r.stdout)["labels"] if row["value"] is not None}
    assert intus("segment", data / "mri", "--out", tmp_path / "tissues.nii.gz", *fast).returncode == 0
    nifti = read_labels_any(tmp_path / "tissues.nii.gz")
    source = open_path(data / "mri").images[0]
    seg = read_dicom_seg(out, reference=source)
    assert seg.shape == source.shape and seg.geometry.isclose(source.geometry)
    counts = {e.name: int((seg.array == e.value).sum()) for e in seg.table if e.value}
    assert counts == rows and min(rows.values()) > 0
    by_name = {e.name: e.value for e in nifti.table}
    for e in seg.table:
        if e.value:
            np.testing.assert_array_equal(seg.array == e.value, nifti.array == by_name[e.name])
    # a DXA projection: the SEG references the soft-tissue image pixel for pixel
    dxa_out = tmp_path / "dxa.dcm"
    r = intus("segment", data / "dxa", "--out", dxa_out, "--json")
    assert r.returncode == 0, r.stderr
    back = read_dicom_seg(dxa_out, reference=open_path(data / "dxa").dxa.soft)
    assert back.shape == (1, 620, 200) and int((back.array > 0).sum()) > 1000
    # an input that is not DICOM: a clear error before any work
    r = intus("segment", tmp_path / "tissues.nii.gz", "--out", tmp_path / "again.dcm")
    assert r.returncode == 2 and "DICOM-SEG" in r.stderr and not (tmp_path / "again.dcm").exists()
