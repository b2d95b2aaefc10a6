import numpy as np
import pytest
import trimesh

from intus.engine.errors import InputError
from intus.engine.geometry import Geometry
from intus.engine.phantom.voxelize import (fractions, grid_for_bounds, intervals, lengths, path_lengths,
                                     sub_rays, union, voxel_fractions, y_extent)


def _sphere(r=50.0, centre=(0.0, 0.0, 0.0), sub=4):
    s = trimesh.creation.icosphere(subdivisions=sub, radius=r)
    return s.vertices + np.asarray(centre), s.faces, s


def test_fractions_sum_to_the_mesh_volume():
    v, f, s = _sphere(centre=(3.3, -7.1, 12.0))
    g, shape = grid_for_bounds(v.min(0), v.max(0), (2.0, 2.0, 5.0))
    fr = voxel_fractions(v, f, g, shape)
    assert fr.dtype == np.float32 and fr.shape == shape
    assert 0.0 <= fr.min() and fr.max() <= 1.0
    assert abs(fr.sum() * 20.0 - s.volume) / s.volume < 1e-3
    # deep inside full, far outside empty
    c = np.rint(g.world_to_index((3.3, -7.1, 12.0))).astype(int)
    assert fr[c[2], c[1], c[0]] == 1.0 and fr[0, 0, 0] == 0.0


def test_box_partial_volume_is_exact():
    b = trimesh.creation.box(extents=(40.0, 30.0, 20.0))
    g = Geometry(origin=(-29.0, -29.0, -29.0), spacing=(2.0, 3.0, 2.0), direction=np.eye(3))
    fr = voxel_fractions(b.vertices, b.faces, g, (30, 20, 30), supersample=(1, 1))
    assert fr.sum() * 12.0 == pytest.approx(24000.0, rel=1e-6)
    # the box faces at y = -15 / +15 cut voxels of 3 mm (centres -29 + 3 j) into exact fractions
    ys = -29.0 + 3.0 * np.arange(20)
    expect = np.clip(np.minimum(ys + 1.5, 15.0) - np.maximum(ys - 1.5, -15.0), 0, 3) / 3.0
    assert np.allclose(fr[29 // 2 + 1, :, 15], expect, atol=1e-5)


def test_path_lengths_match_the_chords():
    v, f, s = _sphere(r=50.0, sub=5)
    xs = np.arange(-45.0, 46.0, 3.0)
    L = path_lengths(v, f, xs, xs)
    X, Z = np.meshgrid(xs, xs)
    chord = 2 * np.sqrt(np.maximum(0.0, 50.0 ** 2 - X ** 2 - Z ** 2))
    inner = X ** 2 + Z ** 2 < 40.0 ** 2
    assert np.abs(L - chord)[inner].max() < 0.3  # polyhedron vs sphere, well inside the rim
    lo, hi = y_extent(v, f, xs, xs)
    assert np.allclose((hi - lo)[inner], L[inner])
    assert np.isnan(lo[0, 0]) and np.isnan(hi[0, 0])


def test_winding_unites_overlapping_parts_and_ignores_orientation():
    v1, f1, s = _sphere()
    v2 = v1 + [40.0, 0.0, 0.0]
    v = np.vstack([v1, v2])
    f = np.vstack([f1, f1 + len(v1)])
    g, shape = grid_for_bounds(v.min(0), v.max(0), (1.5, 1.5, 1.5))
    both = voxel_fractions(v, f, g, shape, (1, 1)).sum() * 1.5 ** 3
    lens = np.pi * (4 * 50 + 40) * (2 * 50 - 40) ** 2 / 12  # two spheres r = 50, 40 apart
    expected = 2 * s.volume - lens * s.volume / (4 / 3 * np.pi * 50 ** 3)
    assert abs(both - expected) / expected < 5e-3
    inward = voxel_fractions(v1, f1[:, ::-1], g, shape, (1, 1))
    assert np.allclose(inward, voxel_fractions(v1, f1, g, shape, (1, 1)))


def test_parity_for_inconsistent_winding_and_union_of_parts():
    v, f, s = _sphere()
    bad = f.copy()
    bad[::3] = bad[::3, ::-1]  # a third of the faces wound the other way
    xs = np.arange(-60.0, 61.0, 2.0)
    par = lengths(intervals(v, bad, xs, xs, rule="parity"))
    good = path_lengths(v, f, xs, xs)
    assert np.allclose(par, good)
    # union of a sphere with a shifted copy == winding of both as one mesh
    a = intervals(v, f, xs, xs, rule="parity")
    b = intervals(v + [30.0, 0, 0], f, xs, xs, rule="parity")
    both = path_lengths(np.vstack([v, v + [30.0, 0, 0]]), np.vstack([f, f + len(v)]), xs, xs)
    assert np.allclose(lengths(union([a, b])), both)
    with pytest.raises(InputError, match="rule"):
        intervals(v, f, xs, xs, rule="even")


def test_open_meshes_drop_their_rays():
    v, f, s = _sphere()
    y = v[f].mean(1)[:, 1]
    open_f = f[y < 45.0]  # a hole on the +y side: rays through it cross the surface once
    xs = np.arange(-60.0, 61.0, 2.0)
    iv = intervals(v, open_f, xs, xs)
    assert iv.unbalanced > 0
    L = lengths(iv)
    assert np.all(L >= 0) and L.max() <= 100.0 + 1e-6


def test_fractions_from_united_intervals_and_grid_checks():
    v, f, s = _sphere()
    g, shape = grid_for_bounds(v.min(0), v.max(0), (2.0, 2.0, 4.0))
    xs, zs = sub_rays(g, shape, (2, 2))
    iv = union([intervals(v, f, xs, zs), intervals(v, f, xs, zs)])  # the same part twice
    assert np.allclose(fractions(iv, g, shape, (2, 2)), voxel_fractions(v, f, g, shape, (2, 2)))
    with pytest.raises(InputError, match="ray grid"):
        fractions(iv, g, shape, (1, 1))
    tilted = Geometry(origin=g.origin, spacing=g.spacing,
                      direction=np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1.0]]))
    with pytest.raises(InputError, match="axis-aligned"):
        voxel_fractions(v, f, tilted, shape)
    g2, shape2 = grid_for_bounds((-10.2, 0, 5), (10.0, 1, 6), (2.0, 2.0, 2.0), margin_mm=0.0)
    assert np.allclose(g2.origin / 2.0, np.round(g2.origin / 2.0))
    top = g2.index_to_world((shape2[2] - 1, shape2[1] - 1, shape2[0] - 1))
    assert g2.origin[0] <= -10.2 and top[0] >= 10.0
