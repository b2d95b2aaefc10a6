"""``intus predict hit`` with the shipped weights on a small phantom: a study folder (MRI +
body fit) on the MRI's grid, a fit folder on a mm grid; every file it writes, and the volumes
agree with the label map written."""
from __future__ import annotations

import csv
import json
import subprocess
import sys

import numpy as np
import pytest


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    from intus.engine.fitting.store import BodyFitResult
    from intus.engine.hit.data import phantom_example
    from intus.engine.study import Study

    root = tmp_path_factory.mktemp("hit_cli")
    ex = phantom_example(7, 10, cache=root / "cache", mri_spacing=(6.0, 6.0, 20.0), mri_supersample=(1, 2),
                         table_grid_mm=10.0)
    Study(name="HIT phantom", images=[ex.mri], labels=[ex.labels], fits=[BodyFitResult.of(ex.fit)]).save(root / "study")
    ex.fit.save(root / "fit")
    return root, ex


def _predict(*args):
    run = subprocess.run([sys.executable, "-m", "intus.app.cli", "predict", "hit", *map(str, args), "--json", "-q"],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout)


def test_predict_hit_on_a_study_writes_labels_meshes_probabilities_and_volumes(folders, tmp_path):
    from intus.engine.io.labels import read_labels_any
    from intus.engine.io.mesh import read_mesh
    from intus.engine.io.nifti import read_image, read_labels

    root, ex = folders
    out = tmp_path / "hit"
    res = _predict(root / "study", "--out", out)
    assert res["metrics"]["grid"] == "mri" and res["metrics"]["evaluated_points"] > 1000
    lab = read_labels(out / "tissues.nii.gz")
    assert lab.shape == ex.mri.shape and np.allclose(lab.geometry.affine, ex.mri.geometry.affine, atol=1e-4)
    assert np.array_equal(read_labels_any(out / "tissues.seg.nrrd").array > 0, lab.array > 0)
    # the prediction resembles the phantom's truth (shipped weights, phantom-trained)
    truth = ex.labels.array
    for k, low in ((2, 0.7), (3, 0.6)):
        a, b = lab.array == k, truth == k
        assert 2 * (a & b).sum() / (a.sum() + b.sum()) > low
    p = np.stack([read_image(out / f"probability_{c}.nii.gz").array for c in ("E", "BT", "LT", "SAT", "IMVAT")])
    assert np.allclose(p.sum(0), 1.0, atol=1e-4) and np.array_equal(p.argmax(0), lab.array)
    for m in ("LT", "SAT"):
        mesh = read_mesh(out / "meshes" / f"{m}.ply")
        assert len(mesh.faces) > 100
        for ext in ("obj", "stl"):  # the same surface in the other formats
            other = read_mesh(out / "meshes" / f"{m}.{ext}")
            assert len(other.faces) == len(mesh.faces)
            np.testing.assert_allclose(other.bounds(), mesh.bounds(), atol=0.01)
        lo, hi = mesh.bounds()
        assert np.all(lo > ex.fit.vertices.min(0) - 20) and np.all(hi < ex.fit.vertices.max(0) + 20)
    assert (out / "meshes" / "tissues.glb").stat().st_size > 1000
    vox_l = float(np.prod(lab.geometry.spacing)) * 1e-6
    rows = {r["tissue"]: r for r in csv.DictReader(open(out / "volumes.csv"))}
    for k, name in ((1, "BT"), (2, "LT"), (3, "SAT")):
        assert float(rows[name]["volume_l"]) == pytest.approx((lab.array == k).sum() * vox_l, rel=1e-3)


def test_predict_hit_on_a_fit_folder_uses_a_mm_grid(folders, tmp_path):
    from intus.engine.io.nifti import read_labels

    root, ex = folders
    out = tmp_path / "hit_mm"
    res = _predict(root / "fit", "--out", out, "--grid", "mm", "--setting", "spacing_mm=10")
    assert res["metrics"]["grid"] == "mm"
    lab = read_labels(out / "tissues.nii.gz")
    assert np.allclose(lab.geometry.spacing, 10.0)
    body_l = (lab.array > 0).sum() * 1e-3
    assert 40 < body_l < 140  # a 76 kg man's body (L), on 10 mm voxels


def test_a_prediction_on_a_dicom_series_is_also_written_as_a_pseudonymised_dicom_seg(folders, tmp_path):
    """export_result writes ``tissues.dcm`` referencing the source MRI series (the label map
    on its grid, read back equal: 1-bit frames of a pixel count that is not a multiple of 8),
    with none of the source's patient identifiers; without DICOM images to reference, the
    DICOM-SEG is skipped with the reason."""
    import pydicom

    from intus.engine.io.dicom_write import write_series
    from intus.engine.io.labels import read_labels_any
    from intus.plugins.hit.predictor import export_result

    _, ex = folders
    assert (ex.mri.shape[1] * ex.mri.shape[2]) % 8  # the packing case
    src = tmp_path / "mri_dicom"
    write_series(ex.mri, src, description="HIT test MRI", modality="MR",
                 patient={"name": "Doe^Jane", "id": "PAT-4471"})
    written = export_result({"label_map": ex.labels, "source_path": str(src)}, tmp_path / "out")
    seg = read_labels_any(written["label_map_dicom_seg"][0], reference=ex.mri)
    assert np.array_equal(seg.array, ex.labels.array)
    ds = pydicom.dcmread(written["label_map_dicom_seg"][0])
    assert "Doe" not in str(ds.PatientName) and ds.PatientID != "PAT-4471"
    root = folders[0]  # a study of NIfTI files: nothing for a DICOM-SEG to reference
    skipped = export_result({"label_map": ex.labels, "source_path": str(root / "study")}, tmp_path / "out2")
    assert "label_map_dicom_seg" not in skipped and skipped["label_map_dicom_seg_skipped"]
