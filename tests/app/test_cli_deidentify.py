"""`intus segment DICOM --out x.dcm`: by default a valid DICOM-SEG without the source's
patient identifiers (pseudonyms instead), still on the source's grid; `--identify` keeps them."""
from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pydicom

from intus.app.cli import main
from intus.engine.geometry import Geometry
from intus.engine.image import Image
from intus.engine.io.dicom_write import write_series
from intus.engine.io.labels import read_dicom_seg

IDS = {"name": "Doe^Jane", "id": "MRN-4711-0815", "birth_date": "19610223"}


def _body_series(folder: Path) -> Image:
    """A small T1-like body: fat ring, muscle inside, air outside (Rician-like noise)."""
    nz, ny, nx = 8, 40, 48
    _, y, x = np.mgrid[0:nz, 0:ny, 0:nx]
    r = np.hypot((x - nx / 2) / 20, (y - ny / 2) / 15)
    a = np.where(r < 1.0, 900.0, 10.0)
    a[r < 0.8] = 350.0
    a = np.abs(a + np.random.default_rng(0).normal(0, 12, a.shape))
    img = Image(a.astype(np.int16), Geometry(origin=(-100.0, -80.0, 0.0), spacing=(4.0, 4.0, 8.0)))
    write_series(img, folder, modality="MR", patient={**IDS, "sex": "F"})
    for p in folder.glob("*.dcm"):
        ds = pydicom.dcmread(p)
        ds.AccessionNumber = "ACC20261218"
        ds.save_as(p)
    return img


def test_segment_deidentify_writes_a_valid_pseudonymised_seg(tmp_path, capsys):
    img = _body_series(tmp_path / "mr")
    out = tmp_path / "seg.dcm"
    assert main(["segment", str(tmp_path / "mr"), "--out", str(out), "--json", "-q"]) == 0
    assert json.loads(capsys.readouterr().out)["out"] == str(out)
    raw = out.read_bytes()
    for value in ("Doe", "Jane", IDS["id"], IDS["birth_date"], "ACC20261218"):
        assert value.encode() not in raw, value
    ds = pydicom.dcmread(out, stop_before_pixels=True)
    assert ds.PatientID.startswith("ANON") and ds.PatientIdentityRemoved == "YES" and ds.PatientSex == "F"
    r = subprocess.run([shutil.which("dciodvfy") or "dciodvfy", str(out)], capture_output=True, text=True)
    assert not [ln for ln in (r.stdout + r.stderr).splitlines() if ln.startswith("Error")]
    assert read_dicom_seg(out, reference=img).array.any()
    # --identify: the user opts in, and the SEG joins the source patient as DICOM asks
    plain = tmp_path / "plain.dcm"
    assert main(["segment", str(tmp_path / "mr"), "--out", str(plain), "--identify", "--json", "-q"]) == 0
    assert pydicom.dcmread(plain, stop_before_pixels=True).PatientID == IDS["id"]
    # the old explicit flag still means the default; both at once is an error
    assert main(["segment", str(tmp_path / "mr"), "--out", str(tmp_path / "d.dcm"), "--deidentify", "-q"]) == 0
    assert main(["segment", str(tmp_path / "mr"), "--out", str(tmp_path / "e.dcm"), "--deidentify",
                 "--identify", "-q"]) != 0
