"""Surfaces from label maps: closed, outward, volume-true, placed in the world (LPS mm)."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from intus.engine.errors import InputError
from intus.engine.geometry import Geometry
from intus.engine.io.mesh import read_mesh
from intus.engine.labels import Label, LabelMap, LabelTable
from intus.engine.surface import export_surfaces, label_surface, label_surfaces, mask_surface, signed_volume


def _oblique() -> Geometry:
    a, b = np.deg2rad(25.0), np.deg2rad(-15.0)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    return Geometry(origin=(-150.0, 80.0, 1200.0), spacing=(0.8, 0.9, 1.5), direction=rz @ ry)


def _sphere(g: Geometry, shape, center_ijk, radius_mm):
    kk, jj, ii = np.indices(shape)
    w = g.index_to_world(np.stack([ii, jj, kk], axis=-1))
    c = g.index_to_world(center_ijk)
    return np.linalg.norm(w - c, axis=-1) <= radius_mm, c


def _check_closed_outward(mesh, center):
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)
    assert tm.is_watertight and tm.is_winding_consistent
    assert tm.volume > 0
    # face normals point away from the centre of a convex body
    tri = mesh.vertices[mesh.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    out = np.einsum("ij,ij->i", n, tri.mean(axis=1) - center)
    assert (out > 0).mean() > 0.99
    return tm


@pytest.mark.parametrize("method", ["marching_cubes", "surface_nets"])
@pytest.mark.parametrize("smoothing", [0, 20])
def test_sphere_on_oblique_grid(method, smoothing):
    g = _oblique()
    shape = (40, 56, 60)
    m, c = _sphere(g, shape, (30, 28, 20), 18.0)
    voxel_volume = m.sum() * np.prod(g.spacing)
    mesh = mask_surface(m, g, method=method, smoothing=smoothing)
    tm = _check_closed_outward(mesh, c)
    assert abs(tm.volume / voxel_volume - 1) < 0.02
    assert signed_volume(mesh.vertices, mesh.faces) == pytest.approx(tm.volume, rel=1e-9)
    # world placement: centred on the sphere, vertices on its radius (within a voxel)
    np.testing.assert_allclose(tm.center_mass, c, atol=0.2)
    r = np.linalg.norm(mesh.vertices - c, axis=1)
    assert np.abs(r - 18.0).max() < 1.0


def test_box_touching_the_border_is_closed_and_exact():
    g = Geometry(origin=(10.0, -5.0, 3.0), spacing=(1.0, 2.0, 0.5))
    m = np.zeros((30, 20, 25), bool)
    m[:12, 4:15, 5:25] = True  # touches k = 0 and i = max
    mesh = mask_surface(m, g, name="box", color=(1, 2, 3))
    assert mesh.name == "box" and mesh.color == (1, 2, 3)
    tm = _check_closed_outward(mesh, g.index_to_world([14.5, 9.0, 5.5]))
    assert abs(tm.volume / (m.sum() * np.prod(g.spacing)) - 1) < 0.02
    # bounds: half a voxel inside the outer voxel centres' faces (marching cubes at 0.5)
    lo = g.index_to_world([5 - 0.5, 4 - 0.5, 0 - 0.5])
    hi = g.index_to_world([24 + 0.5, 14 + 0.5, 11 + 0.5])
    np.testing.assert_allclose(tm.bounds, [lo, hi], atol=1e-6)


def test_decimation_keeps_shape_and_float_fields_work():
    g = _oblique()
    m, c = _sphere(g, (40, 56, 60), (30, 28, 20), 18.0)
    full = mask_surface(m, g, smoothing=15)
    dec = mask_surface(m, g, smoothing=15, decimate=0.7)
    assert len(dec.faces) < 0.4 * len(full.faces)
    tm = _check_closed_outward(dec, c)
    assert abs(tm.volume / (m.sum() * np.prod(g.spacing)) - 1) < 0.03
    # a smooth scalar field cut at its level (as the demo does with a probability map)
    kk, jj, ii = np.indices(m.shape)
    w = g.index_to_world(np.stack([ii, jj, kk], axis=-1))
    field = np.clip(1.0 - np.linalg.norm(w - c, axis=-1) / 36.0, 0, 1).astype(np.float32)
    mesh = mask_surface(field, g, level=0.5)
    r = np.linalg.norm(mesh.vertices - c, axis=1)
    np.testing.assert_allclose(r, 18.0, atol=0.05)
    with pytest.raises(InputError, match="empty"):
        mask_surface(np.zeros((4, 4, 4), bool), g)
    with pytest.raises(InputError):
        mask_surface(m, g, method="nope")


def test_label_surfaces_and_export(tmp_path):
    g = _oblique()
    shape = (40, 56, 60)
    a = np.zeros(shape, np.uint8)
    s1, c1 = _sphere(g, shape, (15, 15, 12), 9.0)
    s2, c2 = _sphere(g, shape, (42, 40, 27), 8.0)
    a[s1] = 3
    a[s2] = 7
    lm = LabelMap(a, g, LabelTable([Label(3, "femur L", (10, 20, 30)), Label(7, "tibia", (40, 50, 60))]))
    meshes = label_surfaces(lm)
    assert [m.name for m in meshes] == ["femur L", "tibia"]
    for mesh, c, s in zip(meshes, (c1, c2), (s1, s2)):
        tm = _check_closed_outward(mesh, c)
        np.testing.assert_allclose(tm.center_mass, c, atol=0.2)
        assert abs(tm.volume / (s.sum() * np.prod(g.spacing)) - 1) < 0.03
    one = label_surface(lm, 7)
    np.testing.assert_allclose(np.sort(one.vertices, axis=0), np.sort(meshes[1].vertices, axis=0), atol=1e-9)
    for fmt in ("ply", "obj", "stl"):
        paths = export_surfaces(lm, tmp_path / fmt, fmt=fmt, smoothing=10)
        assert [p.name for p in paths] == [f"femur_L.{fmt}", f"tibia.{fmt}"]
        tm = trimesh.load(paths[0], force="mesh")
        assert tm.is_watertight and tm.volume > 0
        np.testing.assert_allclose(tm.center_mass, c1, atol=0.3)  # LPS mm kept on disk
        assert len(read_mesh(paths[1]).faces) == len(trimesh.load(paths[1], force="mesh").faces)
