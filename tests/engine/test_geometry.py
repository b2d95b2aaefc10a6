import itertools

import numpy as np
import pytest

from intus.engine.errors import InputError
from intus.engine.geometry import Geometry, canonical_view, orientation_code


def _rotation(seed: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_index_world_round_trip_oblique():
    g = Geometry(origin=(10, -20, 30), spacing=(0.8, 1.2, 3.0), direction=_rotation(1))
    ijk = np.random.default_rng(0).uniform(0, 50, size=(100, 3))
    assert np.allclose(g.world_to_index(g.index_to_world(ijk)), ijk)
    # the affine says the same as index_to_world
    h = np.c_[ijk, np.ones(len(ijk))] @ g.affine.T
    assert np.allclose(h[:, :3], g.index_to_world(ijk))
    assert Geometry.from_affine(g.affine).isclose(g)
    assert Geometry.from_dict(g.to_dict()).isclose(g)


def test_bad_geometry_is_a_typed_error():
    with pytest.raises(InputError):
        Geometry(spacing=(1, 0, 1))
    with pytest.raises(InputError):
        Geometry(direction=np.zeros((3, 3)))
    with pytest.raises(InputError):
        Geometry(origin=(np.nan, 0, 0))


def test_orientation_codes():
    assert orientation_code(np.eye(3)) == "LPS"
    assert orientation_code(np.diag([-1, -1, 1])) == "RAS"
    coronal = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]])
    assert orientation_code(coronal) == "LIP"


@pytest.mark.parametrize("perm", list(itertools.permutations(range(3))))
@pytest.mark.parametrize("signs", [(1, 1, 1), (-1, 1, -1), (1, -1, 1), (-1, -1, -1)])
def test_canonical_view_axes_follow_s_p_l(perm, signs):
    direction = np.zeros((3, 3))
    for col, (w, s) in enumerate(zip(perm, signs)):
        direction[w, col] = s
    g = Geometry(origin=(1, 2, 3), spacing=(1.0, 2.0, 3.0), direction=direction)
    shape = (4, 5, 6)  # (nk, nj, ni)
    cv = canonical_view(g)
    arr = np.arange(np.prod(shape)).reshape(shape)
    view = cv.apply(arr)
    base = np.array([1.0, 1.0, 1.0])
    for axis, world_axis in ((0, 2), (1, 1), (2, 0)):  # z->S, y->P, x->L
        step = base.copy()
        step[axis] += 1
        w0 = g.index_to_world(cv.canonical_to_ijk(base, shape))
        w1 = g.index_to_world(cv.canonical_to_ijk(step, shape))
        d = w1 - w0
        assert d[world_axis] > 0 and np.count_nonzero(np.abs(d) > 1e-9) == 1
    # the view shows the same voxels the index mapping names
    z, y, x = 2, 1, 3
    i, j, k = np.round(cv.canonical_to_ijk([z, y, x], shape)).astype(int)
    assert view[z, y, x] == arr[k, j, i]
    assert np.allclose(cv.ijk_to_canonical([i, j, k], shape), [z, y, x])
    # canonical spacing is the spacing of the voxel axis that lands there
    sp = cv.spacing(g)
    for a, world_axis in ((0, 2), (1, 1), (2, 0)):
        col = perm.index(world_axis)
        assert sp[a] == g.spacing[col]


def test_canonical_view_of_oblique_grid_picks_nearest_axes():
    rot = np.array([[np.cos(0.3), -np.sin(0.3), 0], [np.sin(0.3), np.cos(0.3), 0], [0, 0, 1]])
    g = Geometry(direction=rot @ np.diag([-1, 1, 1]))
    cv = canonical_view(g)
    assert cv.axes == (0, 1, 2) and cv.flips == (False, False, True)
