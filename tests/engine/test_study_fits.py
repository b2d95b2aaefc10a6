"""A study with fitted bodies (DXA, MRI points, mesh) saves them under fits/NAME/ and reloads them."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from intus.engine.dxa import coronal_geometry
from intus.engine.errors import InputError
from intus.engine.mesh import Mesh
from intus.engine.study import Study


@pytest.fixture(scope="module")
def fits():
    """Three real (short) fits of the shared Anny model to its own renders."""
    from intus.engine.body.anny_model import anny_model
    from intus.engine.fitting.dxa import DxaFitOptions, fit_dxa
    from intus.engine.fitting.mesh import MeshFitOptions, fit_mesh
    from intus.engine.fitting.points import PointFitOptions, fit_points, surface_samples
    from intus.engine.fitting.silhouette import silhouette
    from intus.engine.fitting.store import BodyFitResult

    anny = anny_model()
    s = anny.shape_from_dict({"weight": 0.7, "height": 0.6})
    from intus.engine.fitting.common import lying_pose

    with torch.no_grad():
        v = anny(s, lying_pose(anny, s)).vertices[0].double().numpy()
    geom = coronal_geometry((5.0, 5.0), origin=(-500.0, 0.0, 1000.0))
    mask = silhouette(v, anny.faces, geom, (420, 200))
    dxa = fit_dxa(mask, geom, anny, options=DxaFitOptions(stage1_iterations=5, stage2_iterations=5))
    pts, nrm = surface_samples(v, anny.faces, 1500)
    mri = fit_points(pts, nrm, anny, options=PointFitOptions(initial_iterations=5, free_iterations=3,
                                                             volume_iterations=5))
    mesh = fit_mesh(Mesh(v, anny.faces, name="own surface"), anny,
                    options=MeshFitOptions(samples=1500, placement_iterations=3, pose_iterations=5,
                                           free_iterations=3, metric_samples=1500))
    return [BodyFitResult.of(dxa, source={"item": "synthetic DXA"}), BodyFitResult.of(mri, name="MRI body fit"),
            BodyFitResult.of(mesh, name="MRI body fit")]  # the same name twice: two folders


def test_a_study_with_fits_saves_and_reloads(fits, tmp_path):
    st = Study(name="fitted", fits=fits)
    assert not st.is_empty
    manifest = json.loads(st.save(tmp_path / "s").read_text())
    listed = manifest["items"]["fits"]
    assert [f["path"] for f in listed] == ["fits/DXA_body_fit", "fits/MRI_body_fit", "fits/MRI_body_fit_2"]
    assert [f["kind"] for f in listed] == ["dxa", "mri", "mesh"]
    assert listed[0]["metrics"]["iou"] == fits[0].metrics["iou"]
    for f in listed:
        assert (tmp_path / "s" / f["path"] / "body.ply").is_file()
    back = Study.load(tmp_path / "s")
    assert [f.name for f in back.fits] == [f.name for f in fits]
    for a, b in zip(fits, back.fits):
        assert b.kind == a.kind and b.metrics == a.metrics and b.shape == a.shape and b.source == a.source
        assert np.array_equal(b.mesh.vertices, a.mesh.vertices) and np.array_equal(b.mesh.faces, a.mesh.faces)
        assert np.array_equal(b.fit.pose, a.fit.pose) and b.flagged == a.flagged and b.reason == a.reason
    assert np.array_equal(back.fits[2].fit.registered_vertices, fits[2].fit.registered_vertices)
    # saving the reloaded study again gives the same manifest items
    again = json.loads(back.save(tmp_path / "s2").read_text())
    assert again["items"]["fits"] == listed


def test_studies_without_fits_are_unchanged(tmp_path):
    st = Study(name="plain", meshes=[Mesh(np.eye(3), np.array([[0, 1, 2]]), name="tri")])
    manifest = json.loads(st.save(tmp_path / "p").read_text())
    assert manifest["items"]["fits"] == [] and not (tmp_path / "p" / "fits").exists()
    assert Study.load(tmp_path / "p").fits == []
    (tmp_path / "p" / "study.json").write_text(json.dumps({**manifest, "items": {
        k: v for k, v in manifest["items"].items() if k != "fits"}}))  # an older manifest
    assert Study.load(tmp_path / "p").fits == [] and Study().is_empty


def test_a_damaged_fit_folder_is_a_typed_error(fits, tmp_path):
    Study(name="fitted", fits=fits[:1]).save(tmp_path / "s")
    (tmp_path / "s" / "fits" / "DXA_body_fit" / "fit.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="DXA fit"):
        Study.load(tmp_path / "s")
