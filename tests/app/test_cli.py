"""The `intus` command line: JSON on stdout, errors on stderr with exit code 2."""
import json
import subprocess
from pathlib import Path
import sys

import nibabel as nib
import numpy as np
import pytest

from intus.engine.geometry import Geometry
from intus.engine.image import Image


def intus(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "intus.app.cli", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


@pytest.fixture(scope="module")
def nifti_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("cli") / "vol.nii.gz"
    data = np.arange(4 * 5 * 6, dtype=np.int16).reshape(4, 5, 6)  # nibabel order [i, j, k]
    affine = np.diag([-2.0, -3.0, 4.0, 1.0])  # RAS affine: i -> R (so L in LPS is +2 mm)
    affine[:3, 3] = [10, 20, 30]
    nib.save(nib.Nifti1Image(data, affine), p)
    return p


def test_info_json_describes_a_volume(nifti_file):
    r = intus("info", str(nifti_file), "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["kind"] == "volume"
    assert d["shape"] == [4, 5, 6]
    assert d["spacing"] == pytest.approx([2, 3, 4])
    assert d["origin"] == pytest.approx([-10, -20, 30])  # RAS (10, 20, 30) in LPS
    assert np.allclose(d["direction"], np.eye(3))
    assert d["value_range"] == [0, 119]


def test_info_text_output(nifti_file):
    r = intus("info", str(nifti_file))
    assert r.returncode == 0 and "volume" in r.stdout and "spacing" in r.stdout


def test_errors_go_to_stderr_with_exit_code_2(tmp_path):
    missing = tmp_path / "nope.nii"
    r = intus("info", str(missing), "--json")
    assert r.returncode == 2 and r.stdout == ""
    assert "nope.nii" in r.stderr and "no such file" in r.stderr
    junk = tmp_path / "junk.dcm"
    junk.write_bytes(b"this is not DICOM at all" * 10)
    r = intus("info", str(junk), "--json")
    assert r.returncode == 2 and "junk.dcm" in r.stderr and r.stdout == ""


def test_usage_error_exits_2():
    r = intus("info")
    assert r.returncode == 2 and "usage" in r.stderr.lower()


def test_info_on_a_dicom_folder_lists_series_and_picks_one(tmp_path):
    from intus.engine.io.dicom_write import write_series

    g = Geometry(origin=(0, 0, 0), spacing=(1, 1, 2))
    write_series(Image(np.zeros((3, 8, 8), np.int16), g), tmp_path, description="T1 AX", series_number=1)
    write_series(Image(np.ones((5, 8, 8), np.int16) * 7, g), tmp_path, description="T2 AX", series_number=2)
    r = intus("info", str(tmp_path), "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert sorted(s["description"] for s in d["series"]) == ["T1 AX", "T2 AX"]
    assert d["shape"] == [8, 8, 5]  # the largest series by default
    t1 = next(s for s in d["series"] if s["description"] == "T1 AX")
    r = intus("info", str(tmp_path), "--series", t1["uid"], "--json")
    assert json.loads(r.stdout)["shape"] == [8, 8, 3]


def test_info_on_a_label_map(tmp_path):
    from intus.engine.io.labels import write_labels_any
    from intus.engine.labels import LabelMap, LabelTable

    lm = LabelMap(np.array([[[0, 1], [3, 3]]], np.uint8), Geometry(spacing=(1, 2, 3)), LabelTable.named("tissues"))
    p = write_labels_any(lm, tmp_path / "t.seg.nrrd")
    d = json.loads(intus("info", str(p), "--json").stdout)
    assert d["kind"] == "labels" and {"value": 3, "name": "SAT"} in d["labels"]


def test_demo_writes_a_study_that_info_reads(tmp_path):
    r = intus("demo", "--out", str(tmp_path / "demo"), "--seed", "2", "--analytic", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["dxa"] and d["images"] and "demo" in d["out"]
    assert "[" in r.stderr and "100.0%" in r.stderr  # the text progress bar
    info = json.loads(intus("info", str(tmp_path / "demo"), "--json").stdout)
    assert info["kind"] == "study" and info["study"]["dxa"] and info["study"]["images"]
    mri = json.loads(intus("info", str(tmp_path / "demo" / "mri_dicom"), "--json").stdout)
    assert mri["kind"] == "volume" and mri["series"][0]["modality"] == "MR"
    dxa = json.loads(intus("info", str(tmp_path / "demo" / "dxa"), "--json").stdout)
    assert dxa["kind"] == "dxa" and dxa["sex"] in ("F", "M") and dxa["weight_kg"] > 30


def test_segment_writes_labels_and_prints_statistics(tmp_path):
    assert intus("demo", "--out", str(tmp_path / "d"), "--analytic", "-q").returncode == 0
    out = tmp_path / "masks.seg.nrrd"
    r = intus("segment", str(tmp_path / "d" / "dxa"), "--out", str(out), "--param", "bone_percent=20", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["method"] == "dxa-osso" and out.exists()
    rows = {row["name"]: row for row in d["labels"]}
    assert rows["Bone"]["area_cm2"] > 0 and rows["Body"]["area_cm2"] > rows["Bone"]["area_cm2"]
    from intus.engine.io.labels import read_labels_any

    back = read_labels_any(out)
    assert int((back.array == 2).sum()) == rows["Bone"]["voxels"]
    bad = intus("segment", str(tmp_path / "d" / "dxa"), "--out", str(out), "--method", "nope")
    assert bad.returncode == 2 and "unknown method" in bad.stderr


def test_demo_is_a_phantom_subject_by_default(tmp_path):
    r = intus("demo", "--out", str(tmp_path / "demo"), "--seed", "3", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["kind"] == "phantom" and d["dxa"] and d["images"]
    assert (tmp_path / "demo" / "truth" / "phantom.json").is_file()


def test_phantom_writes_a_study_per_subject(tmp_path):
    r = intus("phantom", "--out", str(tmp_path), "--seed", "5", "--sex", "female", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert len(d["studies"]) == 1
    folder = d["studies"][0]["folder"]
    info = json.loads(intus("info", folder, "--json").stdout)
    assert info["kind"] == "study" and info["study"]["dxa"] and info["study"]["images"]
    mri = json.loads(intus("info", str(Path(folder) / "mri_dicom"), "--json").stdout)
    assert mri["spacing"] == pytest.approx([2, 2, 10])
    bad = intus("phantom", "--out", str(tmp_path), "--count", "0")
    assert bad.returncode == 2


def test_fit_on_a_dxa_scan_saves_the_fit_and_prints_metrics(tmp_path):
    assert intus("demo", "--out", str(tmp_path / "d"), "--analytic", "-q").returncode == 0
    r = intus("fit", str(tmp_path / "d" / "dxa"), "--out", str(tmp_path / "fit"), "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["kind"] == "dxa" and 0.85 <= d["iou"] <= 1.0 and d["flagged"] is False
    from intus.engine.fitting.store import BodyFitResult

    back = BodyFitResult.load(tmp_path / "fit")
    assert back.metrics["iou"] == pytest.approx(d["iou"])
    assert len(back.mesh.vertices) > 10000
    from intus.engine.fitting.base import fit_landmarks  # the landmarks file, as File > Export writes it
    from intus.engine.skeleton.export import read_points

    want = fit_landmarks(back.fit)
    assert d["landmarks"] == [str(tmp_path / "fit" / f"landmarks.{e}") for e in ("json", "csv")]
    for e in ("json", "csv"):
        got = read_points(tmp_path / "fit" / f"landmarks.{e}")
        assert list(got) == list(want) and all(np.allclose(got[k], want[k], atol=1e-3) for k in want)
    # the skel predictor runs on that fit folder and exports an OpenSim model
    r = intus("predict", "skel", str(tmp_path / "fit"), "--out", str(tmp_path / "skel"), "--json")
    assert r.returncode == 0, r.stderr
    p = json.loads(r.stdout)
    assert p["predictor"] == "skel"
    osim = next((tmp_path / "skel").rglob("*.osim"))
    from intus.engine.skeleton.osim import load_osim

    model = load_osim(osim)
    assert len(model.bodies) >= 20
    assert any((tmp_path / "skel").rglob("*.mot"))
    from intus.engine.skeleton.export import read_points  # the joint centres as JSON and CSV, alike

    j_json, j_csv = (read_points(tmp_path / "skel" / f"joints.{e}") for e in ("json", "csv"))
    assert list(j_csv) == list(j_json) and all(np.allclose(j_csv[k], j_json[k]) for k in j_json)
    bad = intus("predict", "nope", str(tmp_path / "fit"), "--out", str(tmp_path / "x"))
    assert bad.returncode == 2 and "no predictor named 'nope'" in bad.stderr

    # --skel-model: the published SKEL (a human-shaped stand-in pickle) registered to the same fit
    pkl = _human_skel_standin(tmp_path / "skel_male.pkl")
    r = intus("predict", "skel", str(tmp_path / "fit"), "--out", str(tmp_path / "pub"), "--skel-model", str(pkl),
              "--json")
    assert r.returncode == 0, r.stderr
    p = json.loads(r.stdout)
    assert p["metrics"]["mean_mm"] < 6.0 and p["metrics"]["skel_to_target_mean_mm"] < 6.0
    assert len(list((tmp_path / "pub").rglob("femur_r*.obj"))) == 1
    assert json.loads((tmp_path / "pub" / "joints.json").read_text())["frame"] == "LPS mm"
    missing = intus("predict", "skel", str(tmp_path / "fit"), "--out", str(tmp_path / "y"),
                    "--skel-model", str(tmp_path / "absent.pkl"))
    assert missing.returncode == 2 and "absent.pkl" in missing.stderr


def _human_skel_standin(path: Path) -> Path:
    """tests/plugins/skel/skel_standin.py (loaded by path: test folders are separate packages)."""
    import importlib.util
    import os

    os.environ.setdefault("INTUS_ANNY_CACHE_DIR", str(Path.home() / ".cache" / "intus" / "anny"))
    from intus.engine.body.anny_model import anny_model

    src = Path(__file__).resolve().parents[1] / "plugins" / "skel" / "skel_standin.py"
    spec = importlib.util.spec_from_file_location("intus_test_skel_standin", src)
    mod = sys.modules[spec.name] = importlib.util.module_from_spec(spec)  # its dataclasses look it up
    spec.loader.exec_module(mod)
    return mod.build_standin(anny_model(), path).path


def test_segment_text_says_which_bones_bt_covers():
    from intus.app.cli import _segment_text
    from intus.engine.segmentation.mri import BT_BONES

    text = _segment_text({"out": "t.nii.gz", "method": "mri-classic", "labels": [],
                          "provenance": {"bt_covers": BT_BONES}})
    assert "BT covers: long bones (femur" in text and "hip bones" in text
    assert "BT covers" not in _segment_text({"out": "m.nrrd", "method": "dxa-osso", "labels": [], "provenance": {}})
