"""Plane cuts of meshes (indexed and brute force) and projected silhouettes on DXA grids."""
from __future__ import annotations

import numpy as np
import pytest

from intus.engine.dxa import coronal_geometry
from intus.engine.mesh_slicing import (MeshSlicer, mask_contours, plane_segments, polylines_to_segments,
                                 projected_outline, projected_silhouette)


def box_mesh(lo, hi):
    """A closed axis-aligned box (8 vertices, 12 outward triangles)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[x, y, z] for z in (lo[2], hi[2]) for y in (lo[1], hi[1]) for x in (lo[0], hi[0])])
    f = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                  [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
    return v, f


def sphere(subdivisions=5, radius=50.0, centre=(0.0, 0.0, 0.0)):
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(s.vertices) + np.asarray(centre), np.asarray(s.faces)


def _endpoint_degrees(seg, decimals=6):
    pts = np.round(seg.reshape(-1, 3), decimals)
    _, counts = np.unique(pts, axis=0, return_counts=True)
    return counts


def test_a_box_cut_is_its_closed_square_section():
    v, f = box_mesh((-10, -20, -30), (10, 20, 30))
    for z in (-12.5, 0.0, 29.0):
        seg = plane_segments(v, f, 2, z)
        assert np.allclose(seg[..., 2], z)
        x, y = seg[..., 0], seg[..., 1]
        on_edge = np.isclose(np.abs(x), 10) | np.isclose(np.abs(y), 20)
        assert on_edge.all()
        length = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1).sum()
        assert length == pytest.approx(2 * 20 + 2 * 40)  # the perimeter of the 20 x 40 section
        assert (_endpoint_degrees(seg) == 2).all()  # one closed loop
    assert len(plane_segments(v, f, 2, 30.5)) == 0 and len(plane_segments(v, f, 2, -31)) == 0


def test_a_plane_through_vertices_gives_each_edge_once():
    v, f = box_mesh((0, 0, 0), (4, 6, 8))
    seg = plane_segments(v, f, 2, 8.0)  # the top face lies in the plane
    length = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1).sum()
    assert length == pytest.approx(2 * 4 + 2 * 6)
    assert (_endpoint_degrees(seg) == 2).all()


def test_the_indexed_slicer_equals_the_brute_force_cut_on_every_axis():
    v, f = sphere(5, 50.0, (3.0, -7.0, 11.0))
    slicer = MeshSlicer(v, f)
    rng = np.random.default_rng(1)
    for axis in range(3):
        for value in rng.uniform(-48, 48, 12) + np.array([3.0, -7.0, 11.0])[axis]:
            got, want = slicer.cut(axis, value), plane_segments(v, f, axis, value)
            assert len(got) == len(want)
            key = lambda s: np.lexsort(np.round(s.reshape(len(s), 6), 9).T)  # noqa: E731
            assert np.allclose(got[key(got)], want[key(want)])
            assert len(got) > 0 and len(slicer.candidates(axis, value)) < slicer.n_triangles / 4  # one bucket
        assert len(slicer.cut(axis, 60.0 + [3.0, -7.0, 11.0][axis])) == 0
    # the cut of a sphere lies on its circle of latitude (chords of a fine mesh: within 0.1 mm)
    seg = slicer.cut(2, 11.0 + 30.0)
    r = np.linalg.norm(seg[..., :2] - [3.0, -7.0], axis=-1)
    assert np.allclose(r, np.sqrt(50.0 ** 2 - 30.0 ** 2), atol=0.15)


def test_a_frame_maps_the_mesh_before_cutting():
    v, f = box_mesh((-10, -20, -30), (10, 20, 30))
    frame = np.eye(4)
    frame[:3, :3] = np.diag([0.5, 2.0, 1.0 / 3.0])  # world mm -> a voxel index of 2 x 0.5 x 3 mm
    frame[:3, 3] = (5.0, 40.0, 10.0)
    slicer = MeshSlicer(v, f, frame)
    seg = slicer.cut(2, 10.0)  # frame z = 10 <=> world z = 0
    world = (seg.reshape(-1, 3) - frame[:3, 3]) / np.diag(frame)[:3]
    assert np.allclose(world[:, 2], 0.0)
    assert np.allclose(np.abs(world[:, :2]).max(0), [10, 20])
    assert np.allclose(slicer.bounds(), [[0, 0, 0], [10, 80, 20]])
    assert len(slicer.cut(2, 25.0)) == 0 and len(MeshSlicer(np.zeros((0, 3)), np.zeros((0, 3))).cut(0, 0)) == 0


def test_projected_silhouette_and_outline_of_a_box_on_a_dxa_grid():
    g = coronal_geometry((2.0, 1.5), origin=(-60.0, 0.0, 100.0))  # columns +L 1.5 mm, rows inferior 2 mm
    shape = (100, 80)
    v, f = box_mesh((-30.0, -40.0, -20.0), (15.0, 25.0, 60.0))  # x -30..15, z -20..60; y is projected away
    sil = projected_silhouette(v, f, g, shape)
    rows, cols = np.indices(shape)
    w = g.index_to_world(np.stack([cols.ravel(), rows.ravel(), np.zeros(cols.size)], 1)).reshape(*shape, 3)
    want = (w[..., 0] >= -30) & (w[..., 0] <= 15) & (w[..., 2] >= -20) & (w[..., 2] <= 60)
    assert np.array_equal(sil, want)
    lines = projected_outline(v, f, g, shape)
    assert len(lines) == 1
    pts = lines[0]
    assert np.allclose(pts[:, 1], g.origin[1])  # in the image plane
    # every outline point lies within half a pixel of the box's projected rectangle edges
    dx = np.minimum(np.abs(pts[:, 0] + 30), np.abs(pts[:, 0] - 15))
    dz = np.minimum(np.abs(pts[:, 2] + 20), np.abs(pts[:, 2] - 60))
    assert (np.minimum(dx / 1.5, dz / 2.0) <= 0.5 + 1e-9).all()
    assert pts[:, 0].min() < -29 and pts[:, 0].max() > 14 and pts[:, 2].min() < -19 and pts[:, 2].max() > 59
    seg = polylines_to_segments(lines)
    assert seg.shape == (len(pts) - 1, 2, 3)


def test_mask_contours_close_half_way_between_pixels():
    m = np.zeros((10, 12), bool)
    m[0:4, 3:9] = True  # touches the top border
    (c,) = mask_contours(m)
    assert np.allclose(c[0], c[-1])  # closed
    assert c[:, 0].min() == pytest.approx(2.5) and c[:, 0].max() == pytest.approx(8.5)
    assert c[:, 1].min() == pytest.approx(-0.5) and c[:, 1].max() == pytest.approx(3.5)
    assert mask_contours(np.zeros((3, 3), bool)) == []
