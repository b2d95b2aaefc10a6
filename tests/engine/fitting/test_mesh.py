"""Registration of the body model to meshes of other topologies: re-meshed, posed Anny bodies."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from intus.engine.errors import InputError, JobCancelled
from intus.engine.fitting.common import lying_pose
from intus.engine.fitting.mesh import (Y_UP_TO_LPS, MeshFit, MeshFitOptions, fit_mesh, fit_mesh_job, input_transform,
                                 is_closed, surface_distances)
from intus.engine.geometry import Geometry
from intus.engine.mesh import Mesh
from intus.engine.surface import mask_surface

STANDING = dict(gender=0.2, age=0.8, muscle=0.6, weight=0.65, height=0.6, proportions=0.45)
LYING = dict(gender=0.85, age=0.78, muscle=0.35, weight=0.8, height=0.4, proportions=0.6)


# -- re-meshing with VTK (a different topology from the model's) -----------------------------------

def _poly(v, f):
    from vtkmodules.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray
    from vtkmodules.vtkCommonCore import vtkPoints
    from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData

    pts = vtkPoints()
    pts.SetData(numpy_to_vtk(np.ascontiguousarray(v, float), deep=True))
    f = np.asarray(f, np.int64)
    cells = vtkCellArray()
    cells.SetData(numpy_to_vtkIdTypeArray(np.arange(0, 3 * len(f) + 1, 3, dtype=np.int64), deep=True),
                  numpy_to_vtkIdTypeArray(np.ascontiguousarray(f.ravel()), deep=True))
    poly = vtkPolyData()
    poly.SetPoints(pts)
    poly.SetPolys(cells)
    return poly


def decimated(v, f, reduction=0.6):
    """Quadric decimation: fewer vertices at optimised (new) positions, new connectivity."""
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkFiltersCore import vtkQuadricDecimation

    d = vtkQuadricDecimation()
    d.SetInputData(_poly(v, f))
    d.SetTargetReduction(reduction)
    d.VolumePreservationOn()
    d.Update()
    out = d.GetOutput()
    return (vtk_to_numpy(out.GetPoints().GetData()).astype(float),
            vtk_to_numpy(out.GetPolys().GetConnectivityArray()).astype(np.int64).reshape(-1, 3))


def voxel_resurfaced(v, f, spacing=4.0):
    """Voxelise the closed mesh (VTK stencil) and re-surface it by marching cubes."""
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkImagingStencil import vtkImageStencilToImage, vtkPolyDataToImageStencil

    lo = v.min(0) - 2 * spacing
    n = np.ceil((v.max(0) + 2 * spacing - lo) / spacing).astype(int) + 1
    st = vtkPolyDataToImageStencil()
    st.SetInputData(_poly(v, f))
    st.SetOutputOrigin(*lo)
    st.SetOutputSpacing(spacing, spacing, spacing)
    st.SetOutputWholeExtent(0, n[0] - 1, 0, n[1] - 1, 0, n[2] - 1)
    im = vtkImageStencilToImage()
    im.SetInputConnection(st.GetOutputPort())
    im.SetInsideValue(1)
    im.SetOutsideValue(0)
    im.SetOutputScalarTypeToUnsignedChar()
    im.Update()
    mask = vtk_to_numpy(im.GetOutput().GetPointData().GetScalars()).reshape(n[2], n[1], n[0]).astype(bool)
    return mask_surface(mask, Geometry(origin=lo, spacing=(spacing,) * 3, direction=np.eye(3)),
                        name="voxel scan", smoothing=10)


def _report(label, fit, truth, v):
    vmm = float(np.linalg.norm(fit.vertices - v, axis=1).mean())
    err = {k: round(fit.shape[k] - x, 3) for k, x in truth.items()}
    m = fit.metrics
    print(f"\n{label}: scan->fit {m['mean_mm']:.2f} / p95 {m['p95_mm']:.2f} mm, fit->scan "
          f"{m['fit_to_scan_mean_mm']:.2f} / {m['fit_to_scan_p95_mm']:.2f} mm, registered {m['registered_mean_mm']:.2f}"
          f" / {m['registered_p95_mm']:.2f} mm, volume diff {m['volume_diff_pct']:+.2f} %, mean vertex error "
          f"{vmm:.2f} mm, start {m['start_pose']}, {m['seconds']:.1f} s, phenotype error {err}")
    return vmm, err


@pytest.fixture(scope="module")
def standing(anny):
    """A standing Anny with limbs and trunk moved, decimated to 40 % of its triangles, then registered."""
    s = anny.shape_from_dict(STANDING)
    pose = anny.zero_pose()
    lm = anny.landmarks
    for name, rv in {"shoulder.L": (0.0, 0.35, 0.0), "shoulder.R": (0.0, -0.2, 0.0), "elbow.L": (0.5, 0.0, 0.0),
                     "hip.R": (0.0, 0.15, 0.0), "knee.R": (0.3, 0.0, 0.0), "pelvis": (0.0, 0.0, 0.3),
                     "neck": (0.1, 0.0, 0.2)}.items():
        pose[0, lm[name]] = torch.tensor(rv)
    with torch.no_grad():
        v = anny(s, pose, translation_mm=torch.tensor([[20.0, -40.0, 950.0]])).vertices[0].double().numpy()
    tv, tf = decimated(v, anny.faces)
    target = Mesh(tv, tf, name="decimated scan")
    return v, target, fit_mesh(target, anny)


def test_registers_a_decimated_posed_body(anny, standing):
    v, target, fit = standing
    assert len(target.vertices) < 0.5 * len(v) and is_closed(target.faces)  # another topology
    vmm, err = _report("decimated, standing, posed", fit, STANDING, v)
    m = fit.metrics
    assert vmm < 5.0 and max(abs(e) for e in err.values()) < 0.2
    assert abs(err["height"]) < 0.03 and abs(err["weight"]) < 0.05
    assert m["mean_mm"] < 2.0 and m["p95_mm"] < 5.0 and m["fit_to_scan_mean_mm"] < 2.0
    assert m["registered_mean_mm"] < 0.6 and m["registered_p95_mm"] < 2.0  # the free-form stage follows the scan
    assert not fit.flagged and fit.reason == "" and m["target_closed"]
    # metrics against an independent computation (trimesh volumes)
    vt = trimesh.Trimesh(target.vertices, target.faces, process=False).volume
    vf = trimesh.Trimesh(fit.vertices, anny.faces, process=False).volume
    assert m["volume_diff_pct"] == pytest.approx(100 * (vf - vt) / vt, abs=1e-6)
    assert abs(m["volume_diff_pct"]) < 1.5 and abs(m["registered_volume_diff_pct"]) < abs(m["volume_diff_pct"]) + 0.5
    assert fit.vertices.shape == (anny.num_vertices, 3) and fit.registered_vertices.shape == fit.vertices.shape
    assert np.allclose(fit.offsets_mm, fit.registered_vertices - fit.vertices)
    assert np.allclose(fit.input_transform.apply_np(target.vertices), target.vertices)


def test_registers_a_marching_cubes_resurfacing_of_a_lying_body(anny):
    s = anny.shape_from_dict(LYING)
    pose = lying_pose(anny, s, 15.0, 20.0, 6.0)  # arms further out than the fit's lying start
    pose[0, anny.landmarks["elbow.R"]] += torch.tensor([0.4, 0.0, 0.0])
    pose[0, anny.landmarks["pelvis"]] = torch.tensor([0.0, 0.0, 0.25])
    with torch.no_grad():
        v = anny(s, pose, translation_mm=torch.tensor([[-30.0, 60.0, 900.0]])).vertices[0].double().numpy()
    target = voxel_resurfaced(v, anny.faces)
    assert len(target.vertices) > 5 * len(v)
    fit = fit_mesh(target, anny, sex="F", free_form=False)
    vmm, err = _report("marching cubes at 4 mm, lying, turned", fit, LYING, v)
    assert vmm < 6.0 and max(abs(e) for e in err.values()) < 0.2 and abs(err["height"]) < 0.03
    for side in ("L", "R"):  # the hands come out of the thighs and onto the scan's hands
        hand = anny.part_vertices(f"hand.{side}")
        assert np.linalg.norm(fit.vertices[hand] - v[hand], axis=1).mean() < 15.0
    m = fit.metrics
    assert m["mean_mm"] < 3.0 and m["p95_mm"] < 8.0 and not m["free_form"]
    assert np.array_equal(fit.registered_vertices, fit.vertices) and m["registered_mean_mm"] == m["mean_mm"]


def test_mesh_fit_saves_and_reloads_identically(standing, tmp_path):
    fit = standing[2]
    fit.save(tmp_path / "mesh_fit")
    assert {p.name for p in (tmp_path / "mesh_fit").iterdir()} == {"fit.json", "fit.npz", "metrics.json", "body.ply",
                                                                 "registered.ply"}
    back = MeshFit.load(tmp_path / "mesh_fit")
    assert back.shape == fit.shape and back.metrics == fit.metrics and back.flagged == fit.flagged
    for k in ("pose", "translation_mm", "vertices", "registered_vertices", "joints", "faces"):
        assert np.array_equal(getattr(back, k), getattr(fit, k)), k
    assert back.input_transform.to_dict() == fit.input_transform.to_dict()
    with pytest.raises(InputError, match="mesh fit"):
        MeshFit.load(tmp_path / "nothing")


def test_foreign_units_and_axes_map_into_lps_mm():
    rng = np.random.default_rng(0)
    body_lps = rng.uniform([-250, -150, 0], [250, 150, 1700], (500, 3))  # mm, LPS
    y_up_m = (body_lps @ Y_UP_TO_LPS) / 1000.0  # the same body, metres, +Y up, +Z front
    tr = input_transform(y_up_m, units="auto", frame="y-up")
    assert tr.scale == 1000.0 and np.allclose(tr.apply_np(y_up_m), body_lps)
    assert input_transform(body_lps).scale == 1.0 and input_transform(body_lps / 10.0).scale == 10.0
    with pytest.raises(InputError, match="frame"):
        input_transform(body_lps, frame="z-down")
    with pytest.raises(InputError, match="units"):
        input_transform(body_lps, units="inch")


def test_surface_helpers():
    box = trimesh.creation.box((100.0, 200.0, 300.0))
    assert is_closed(box.faces) and not is_closed(box.faces[:-1])
    d = surface_distances(box.vertices, box.faces, box.vertices + [0.0, 0.0, 5.0], box.faces, samples=3000)
    # a 5 mm shift along z: most points are on the side walls (0 mm) or the caps (5 mm)
    assert 0.0 < d["a_to_b_mean"] < 5.0 and d["a_to_b_p95"] == pytest.approx(5.0, abs=1e-6)
    assert d["b_to_a_mean"] == pytest.approx(d["a_to_b_mean"], rel=0.1)


def test_mesh_fit_job_cancels_and_bad_meshes_are_refused(anny, standing):
    target = standing[1]
    job = fit_mesh_job(target, model=anny)
    seen = []
    with pytest.raises(JobCancelled):
        job.run(lambda f, msg: (seen.append(f), job.cancel.cancel()))
    assert seen and seen[0] < 0.1
    tri = Mesh(np.eye(3), np.array([[0, 1, 2]]), name="one triangle")
    with pytest.raises(InputError, match="one triangle"):
        fit_mesh(tri, anny)
    with pytest.raises(InputError, match="start_pose"):
        fit_mesh(target, anny, start_pose="sitting", options=MeshFitOptions(placement_iterations=0))
