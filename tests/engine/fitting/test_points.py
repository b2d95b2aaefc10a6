"""Body fit to MRI skin point clouds sampled from the model itself (with and without table compression)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from intus.engine.body.measure import volume_mm3
from intus.engine.errors import InputError, JobCancelled
from intus.engine.fitting.common import lying_pose, vertex_normals
from intus.engine.fitting.points import (PointFit, closest_on_triangles, fit_points, fit_points_job, point_to_surface,
                                   skin_points, surface_samples)
from intus.engine.geometry import Geometry

TRUTH = dict(gender=1.0, age=0.8, muscle=0.4, weight=0.75, height=0.55, proportions=0.5)


def test_closest_points_on_triangles_match_trimesh():
    rng = np.random.default_rng(0)
    tri = rng.normal(0, 10, (500, 3, 3))
    p = rng.normal(0, 15, (500, 3))
    d, bary = closest_on_triangles(p, tri[:, 0], tri[:, 1], tri[:, 2])
    want = trimesh.triangles.closest_point(tri, p)
    got = np.einsum("mk,mkj->mj", bary, tri)
    assert np.allclose(got, want, atol=1e-8)
    assert np.allclose(d, np.linalg.norm(p - want, axis=1), atol=1e-8)
    assert np.all(bary >= -1e-12) and np.allclose(bary.sum(1), 1.0)


def test_point_to_surface_on_a_sphere():
    s = trimesh.creation.icosphere(subdivisions=3, radius=100.0)
    rng = np.random.default_rng(1)
    dirs = rng.normal(size=(120, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    p = dirs * 107.0
    d = point_to_surface(p, s.vertices, s.faces)
    tri = s.vertices[s.faces]  # brute force over every triangle
    pp = np.repeat(p, len(tri), 0)
    tt = np.tile(tri, (len(p), 1, 1))
    want = closest_on_triangles(pp, tt[:, 0], tt[:, 1], tt[:, 2])[0].reshape(len(p), -1).min(1)
    assert np.allclose(d, want, atol=1e-9)
    assert np.all(np.abs(d - 7.0) < 0.8)  # chord error of the coarse sphere


def test_skin_points_from_a_mask_lie_on_it_with_outward_normals():
    k, j, i = np.mgrid[:40, :50, :60]
    mask = ((i - 30) / 25.0) ** 2 + ((j - 25) / 18.0) ** 2 + ((k - 20) / 15.0) ** 2 <= 1.0
    g = Geometry(origin=(10.0, -20.0, 5.0), spacing=(2.0, 2.0, 3.0), direction=np.eye(3))
    pts, nrm = skin_points(mask, g, max_points=2000)
    assert len(pts) == 2000 and np.allclose(np.linalg.norm(nrm, axis=1), 1.0)
    c = g.index_to_world([30.0, 25.0, 20.0])
    q = (pts - c) / np.array([50.0, 36.0, 45.0])  # semi-axes in mm
    assert np.abs(np.linalg.norm(q, axis=1) - 1.0).max() < 0.1
    assert ((nrm * (pts - c)).sum(1) > 0).mean() > 0.99


def _subject(anny, compress_mm: float | None):
    s = anny.shape_from_dict(TRUTH)
    pose = lying_pose(anny, s, 10.0, 14.0, 5.0)
    pose[0, anny.landmarks["shoulder.R"]] += torch.tensor([0.0, 0.06, 0.0])
    with torch.no_grad():
        v = anny(s, pose, translation_mm=torch.tensor([[5.0, 120.0, -900.0]])).vertices[0].double().numpy()
    scan = v.copy()
    back = np.zeros(len(v), bool)
    if compress_mm:  # the table flattens the back: posterior skin beyond the table plane squeezed to 30 %
        table = v[:, 1].max() - compress_mm
        back = scan[:, 1] > table
        scan[back, 1] = table + 0.3 * (scan[back, 1] - table)
    pts, nrm = surface_samples(scan, anny.faces, 8000, seed=2)
    return v, scan, back, pts, nrm


def _report(label, fit, v):
    vmm = float(np.linalg.norm(fit.vertices - v, axis=1).mean())
    err = {k: round(fit.shape[k] - x, 3) for k, x in TRUTH.items()}
    m = fit.metrics
    print(f"\n{label}: mean {m['mean_mm']:.2f} / p95 {m['p95_mm']:.2f} mm (tight {m['tight_mean_mm']:.2f} / "
          f"{m['tight_p95_mm']:.2f}), volume diff {m['volume_diff_pct']:+.2f} %, vertex error {vmm:.1f} mm, "
          f"{m['seconds']:.1f} s, phenotype error {err}")
    return vmm


@pytest.fixture(scope="module")
def plain(anny):
    v, scan, back, pts, nrm = _subject(anny, None)
    return v, fit_points(pts, nrm, anny, sex="F")


def test_recovers_the_body_from_its_skin_points(anny, plain):
    v, fit = plain
    vmm = _report("uncompressed", fit, v)
    m = fit.metrics
    assert vmm < 10.0 and m["mean_mm"] < 3.0 and m["p95_mm"] < 8.0 and m["tight_mean_mm"] < 1.0
    assert abs(m["volume_diff_pct"]) < 1.0
    assert m["tight_volume_l"] == pytest.approx(volume_mm3(v, anny.faces) * 1e-6, rel=0.01)
    assert abs(fit.shape["height"] - TRUTH["height"]) < 0.05
    assert np.linalg.norm(fit.compression_mm, axis=1).mean() < 3.0  # nothing pressed


def test_table_compression_goes_into_the_displacement(anny):
    v, scan, back, pts, nrm = _subject(anny, 40.0)
    fit = fit_points(pts, nrm, anny, sex="F", table_normal=(0.0, -1.0, 0.0))
    vmm = _report("back compressed by the table", fit, v)
    # the model fit stays close to the uncompressed body; the tight fit follows the scan
    assert vmm < 10.0 and fit.metrics["tight_mean_mm"] < 1.0
    assert fit.metrics["tight_volume_l"] == pytest.approx(volume_mm3(scan, anny.faces) * 1e-6, rel=0.01)
    assert abs(fit.metrics["volume_diff_pct"]) < 1.0
    n = vertex_normals(fit.vertices, anny.faces)
    inward = -(fit.compression_mm * n).sum(1)  # displacement into the body
    assert inward[back].mean() > 3.0 * np.abs(inward[~back]).mean()
    assert inward[back].mean() > 4.0


def test_point_fit_saves_and_reloads(plain, tmp_path):
    fit = plain[1]
    fit.save(tmp_path / "mri_fit")
    back = PointFit.load(tmp_path / "mri_fit")
    assert back.shape == fit.shape and back.metrics == fit.metrics
    assert np.array_equal(back.vertices, fit.vertices) and np.array_equal(back.compression_mm, fit.compression_mm)
    assert {p.name for p in (tmp_path / "mri_fit").iterdir()} >= {"fit.json", "fit.npz", "body.ply", "skin_tight.ply"}


def test_point_fit_job_cancels_and_bad_input_is_refused(anny, plain):
    pts, nrm = surface_samples(plain[1].vertices, anny.faces, 500)
    job = fit_points_job(pts, nrm, model=anny)
    job.cancel.cancel()
    with pytest.raises(JobCancelled):
        job.run()
    seen = []
    job = fit_points_job(pts, nrm, model=anny)
    with pytest.raises(JobCancelled):
        job.run(lambda f, m: (seen.append(f), job.cancel.cancel()))
    assert seen and seen[0] < 0.1
    with pytest.raises(InputError, match="too few"):
        fit_points(pts[:10], nrm[:10], anny)
    with pytest.raises(InputError, match="P, 3"):
        fit_points(pts, nrm[:, :2], anny)
