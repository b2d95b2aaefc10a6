"""World-coordinate resampling between grids, and laying label maps onto image grids."""
from __future__ import annotations

import numpy as np
import pytest

from intus.engine.errors import InputError
from intus.engine.geometry import Geometry
from intus.engine.labels import LabelMap, LabelTable
from intus.engine.resample import labelmap_on_grid, resample_to_grid


def test_same_grid_is_identity_and_integer_shift_moves_voxels():
    rng = np.random.default_rng(1)
    a = rng.integers(0, 5, size=(6, 7, 8)).astype(np.uint8)
    g = Geometry(origin=(1, 2, 3), spacing=(1.0, 2.0, 3.0))
    np.testing.assert_array_equal(resample_to_grid(a, g, g, a.shape, order=0), a)
    # destination grid starts one voxel further along i: dst[k, j, i] = src[k, j, i + 1]
    d = Geometry(origin=(2, 2, 3), spacing=(1.0, 2.0, 3.0))
    out = resample_to_grid(a, g, d, a.shape, order=0)
    np.testing.assert_array_equal(out[:, :, :-1], a[:, :, 1:])
    assert np.all(out[:, :, -1] == 0)  # outside the source: 0


def test_linear_resampling_is_exact_on_a_ramp_across_a_flipped_grid():
    k, j, i = np.indices((5, 6, 7)).astype(np.float64)
    src = Geometry(spacing=(2.0, 2.0, 2.0))
    a = (10.0 + i * 2.0).astype(np.float32)  # a ramp along +x (mm)
    # half-voxel shifted, finer and flipped grid: i -> -x
    dst = Geometry(origin=(11.0, 0.0, 0.0), spacing=(1.0, 2.0, 2.0), direction=np.diag([-1.0, 1.0, 1.0]))
    out = resample_to_grid(a, src, dst, (5, 6, 10), order=1)
    xs = 11.0 - np.arange(10) * 1.0
    np.testing.assert_allclose(out[2, 3], 10.0 + xs, atol=1e-4)


def test_linear_resampling_of_integers_rounds_and_clips():
    a = np.array([[[0, 255]]], dtype=np.uint8).repeat(2, axis=0)  # (2, 1, 2)
    g = Geometry()
    half = Geometry(origin=(0.5, 0.0, 0.0))
    out = resample_to_grid(a, g, half, (2, 1, 1), order=1)
    assert out.dtype == np.uint8 and np.all(out == 128)  # 127.5 rounds to even 128


def test_two_d_source_is_projected():
    a = np.arange(12, dtype=np.uint8).reshape(1, 3, 4)
    src = Geometry(origin=(0, 0, 0))
    dst = Geometry(origin=(0, 0, 0.3))  # a little off the plane: ignored
    np.testing.assert_array_equal(resample_to_grid(a, src, dst, (1, 3, 4), order=0), a)


def test_bad_arguments_raise_input_errors():
    g = Geometry()
    with pytest.raises(InputError):
        resample_to_grid(np.zeros((2, 2)), g, g, (2, 2, 2), order=0)
    with pytest.raises(InputError):
        resample_to_grid(np.zeros((2, 2, 2)), g, g, (2, 2, 2), order=3)


def _labels(geometry, shape=(4, 5, 6)):
    a = np.zeros(shape, np.uint8)
    a[1:3, 2:4, 1:5] = 2
    a[3, 4, 5] = 1
    return LabelMap(a, geometry, LabelTable.named("tissues"), name="organ", provenance={"method": "manual"})


def test_labelmap_on_its_own_grid_is_returned_as_is():
    g = Geometry(origin=(3, 4, 5), spacing=(1.0, 1.5, 2.0))
    lm = _labels(g)
    out, how = labelmap_on_grid(lm, g, lm.shape)
    assert how == "same" and out is lm


def test_labelmap_on_a_shifted_flipped_grid_with_shared_centres_is_pasted_exactly():
    g = Geometry(origin=(3, 4, 5), spacing=(1.0, 1.5, 2.0))
    lm = _labels(g)
    # target: i reversed (direction -x) and two voxels larger along each axis
    shape = (6, 7, 8)
    origin = g.index_to_world([6 + 1, -1, -1])  # target voxel 0 = source (7, -1, -1)
    tgt = Geometry(origin=origin, spacing=(1.0, 1.5, 2.0), direction=np.diag([-1.0, 1.0, 1.0]))
    out, how = labelmap_on_grid(lm, tgt, shape)
    assert how == "pasted" and out.shape == shape and out.geometry is tgt
    # every labelled source voxel sits at the same world point in the target
    k, j, i = np.nonzero(lm.array)
    w = g.index_to_world(np.stack([i, j, k], 1))
    ti, tj, tk = np.rint(tgt.world_to_index(w)).astype(int).T
    np.testing.assert_array_equal(out.array[tk, tj, ti], lm.array[k, j, i])
    assert np.count_nonzero(out.array) == np.count_nonzero(lm.array)
    assert out.name == "organ" and out.provenance["method"] == "manual"
    assert out.provenance["voxels_dropped"] == 0


def test_labelmap_on_a_finer_grid_is_resampled_to_nearest_voxels():
    coarse = Geometry(origin=(0, 0, 0), spacing=(2.0, 2.0, 2.0))
    lm = _labels(coarse)
    fine = Geometry(origin=(-0.5, -0.5, -0.5), spacing=(1.0, 1.0, 1.0))
    shape = (8, 10, 12)
    out, how = labelmap_on_grid(lm, fine, shape)
    assert how == "resampled" and out.array.dtype == np.uint8
    # independently: each fine voxel centre takes the coarse voxel whose centre is nearest
    kk, jj, ii = np.indices(shape)
    w = fine.index_to_world(np.stack([ii, jj, kk], -1).reshape(-1, 3))
    src = np.rint(coarse.world_to_index(w)).astype(int)
    inside = np.all((src >= 0) & (src < np.array(lm.shape[::-1])), axis=1)
    expect = np.zeros(len(w), np.uint8)
    expect[inside] = lm.array[src[inside, 2], src[inside, 1], src[inside, 0]]
    # voxel centres exactly half-way between two coarse centres may round either way
    tie = np.any(np.isclose(np.abs(coarse.world_to_index(w) % 1.0), 0.5), axis=1)
    np.testing.assert_array_equal(out.array.reshape(-1)[~tie], expect[~tie])
    assert out.provenance["laid_onto_grid"].startswith("nearest")
