"""Editing operations: exact disks and strokes, constraints, fills, islands, smoothing,
fill between slices; every delta undoes bit for bit."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from intus.engine.editing import (
    erase,
    fill_between_slices,
    flood_fill,
    keep_island_at,
    paint_disk,
    paint_segment,
    paint_sphere,
    remove_islands,
    replace,
    smooth_label,
)
from intus.engine.errors import InputError

SPACING = (0.7, 0.9, 2.0)  # mm along i, j, k


def _disk_reference(shape, center_ijk, radius_mm, spacing, axis):
    """Independent disk: loop over the slice's voxel centres, physical distance <= r."""
    ref = np.zeros(shape, bool)
    c = np.asarray(center_ijk, float)
    kji_c = c[::-1]
    s = int(round(kji_c[axis]))
    sp_kji = np.asarray(spacing, float)[::-1]
    for idx in np.ndindex(*shape):
        if idx[axis] != s:
            continue
        d2 = sum(((idx[a] - kji_c[a]) * sp_kji[a]) ** 2 for a in range(3) if a != axis)
        if d2 <= radius_mm ** 2:
            ref[idx] = True
    ref[tuple(int(round(x)) for x in kji_c)] = True  # the voxel under the pointer
    return ref


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_paint_disk_is_exactly_the_disk_and_undoes(axis):
    shape = (9, 23, 27)
    labels = np.zeros(shape, np.uint8)
    labels[4, 3:7, 3:9] = 2  # something else there, overwritten by default
    before = labels.copy()
    center = (12.3, 10.6, 4.2)  # i, j, k (continuous)
    d = paint_disk(labels, center, 4.0, 5, axis=axis, spacing=SPACING)
    ref = _disk_reference(shape, center, 4.0, SPACING, axis)
    np.testing.assert_array_equal(labels == 5, ref)
    np.testing.assert_array_equal(labels[~ref], before[~ref])
    d.apply(labels)
    np.testing.assert_array_equal(labels, before)
    d.apply(labels)
    np.testing.assert_array_equal(labels == 5, ref)


def test_sphere_and_fast_stroke_have_no_gaps():
    shape = (30, 40, 40)
    labels = np.zeros(shape, np.uint8)
    paint_sphere(labels, (20, 20, 15), 6.0, 3, spacing=SPACING)
    kk, jj, ii = np.indices(shape)
    sp = SPACING
    ref = ((ii - 20) * sp[0]) ** 2 + ((jj - 20) * sp[1]) ** 2 + ((kk - 15) * sp[2]) ** 2 <= 36.0
    np.testing.assert_array_equal(labels == 3, ref)

    # a fast 2-D stroke: mouse jumped 25 voxels between two events
    labels[:] = 0
    p0, p1 = (5.0, 8.0, 10.0), (30.0, 20.0, 10.0)
    paint_segment(labels, p0, p1, 2.0, 1, spacing=SPACING, axis=0)
    painted = labels[10] == 1
    # every voxel centre within 2 mm of the line segment (in-plane, mm) is painted
    jj2, ii2 = np.indices(painted.shape)
    a = np.array([p0[0] * sp[0], p0[1] * sp[1]])
    b = np.array([p1[0] * sp[0], p1[1] * sp[1]])
    q = np.stack([ii2 * sp[0], jj2 * sp[1]], -1)
    t = np.clip(((q - a) @ (b - a)) / ((b - a) @ (b - a)), 0, 1)
    dist = np.linalg.norm(q - (a + t[..., None] * (b - a)), axis=-1)
    np.testing.assert_array_equal(painted, dist <= 2.0)
    assert ndimage.label(painted)[1] == 1
    assert (labels[9] == 0).all() and (labels[11] == 0).all()


def test_constraints_threshold_only_and_overwrite():
    rng = np.random.default_rng(0)
    shape = (5, 30, 30)
    image = rng.uniform(0, 100, shape)
    labels = np.zeros(shape, np.uint8)
    labels[2, :, :15] = 4
    center = (15.0, 15.0, 2.0)
    disk = _disk_reference(shape, center, 6.0, (1, 1, 1), 0)
    # threshold-constrained paint: only voxels with 40 <= intensity <= 60
    lab = labels.copy()
    paint_disk(lab, center, 6.0, 1, axis=0, image=image, intensity_range=(40, 60))
    np.testing.assert_array_equal(lab == 1, disk & (image >= 40) & (image <= 60))
    # overwrite=False keeps label 4
    lab = labels.copy()
    paint_disk(lab, center, 6.0, 1, axis=0, overwrite=False)
    np.testing.assert_array_equal(lab == 1, disk & (labels == 0))
    assert (lab == 4).sum() == (labels == 4).sum()
    # eraser of one label only
    lab = labels.copy()
    lab[2, 15:, 15:] = 7
    before = lab.copy()
    erase(lab, center, 6.0, label=4, axis=0)
    np.testing.assert_array_equal(lab == 0, (before == 0) | (disk & (before == 4)))
    assert ((lab == 7) == (before == 7)).all()
    with pytest.raises(InputError):
        paint_disk(lab, center, 3.0, 1, intensity_range=(0, 1))  # no image
    with pytest.raises(InputError):
        paint_disk(lab, center, 3.0, 300)
    assert paint_disk(lab, (500, 500, 2), 3.0, 1) is None  # outside the array


def test_flood_fill_2d_3d_and_threshold():
    labels = np.zeros((6, 20, 20), np.uint8)
    labels[:, 5, :] = 2  # a wall in every slice splits j<5 from j>5
    labels[3, 5, 10] = 0  # a hole in slice 3 only
    before = labels.copy()
    d = flood_fill(labels, (2, 2, 1), 9, axis=0)  # seed i=2, j=2, k=1: fill region j<5 of slice 1
    expect = before.copy()
    expect[1, :5, :] = 9
    np.testing.assert_array_equal(labels, expect)
    d.apply(labels)
    np.testing.assert_array_equal(labels, before)
    # 3-D: the hole in slice 3 connects both sides, so everything that is 0 fills
    flood_fill(labels, (2, 2, 1), 9)
    np.testing.assert_array_equal(labels == 9, before == 0)
    # 2-D in slice 3 goes through the hole too
    labels[:] = before
    flood_fill(labels, (2, 2, 3), 9, axis=0)
    np.testing.assert_array_equal(labels[3] == 9, before[3] == 0)
    assert not (labels[[0, 1, 2, 4, 5]] == 9).any()
    # threshold-limited 3-D fill
    labels[:] = before
    image = np.zeros(labels.shape)
    image[:, :, 12:] = 50.0
    flood_fill(labels, (2, 2, 1), 9, image=image, intensity_range=(-1, 1))
    np.testing.assert_array_equal(labels == 9, (before == 0) & (image == 0))
    # filling with the seed's own value changes nothing
    assert flood_fill(labels, (0, 5, 0), 2) is None


def test_island_removal():
    labels = np.zeros((10, 30, 30), np.uint8)
    labels[2:8, 5:20, 5:20] = 1  # big
    labels[1, 25, 25] = 1  # tiny island
    labels[5, 25:28, 2:5] = 1  # 9 voxels
    labels[0:3, 0:3, 25:29] = 3  # another label, one piece
    labels[8, 28, 0] = 3  # its island
    before = labels.copy()
    d = remove_islands(labels, min_voxels=5)
    expect = before.copy()
    expect[1, 25, 25] = 0
    expect[8, 28, 0] = 0
    np.testing.assert_array_equal(labels, expect)
    d.apply(labels)
    np.testing.assert_array_equal(labels, before)
    remove_islands(labels, 1, keep_largest=True)
    expect = before.copy()
    expect[1, 25, 25] = 0
    expect[5, 25:28, 2:5] = 0
    np.testing.assert_array_equal(labels, expect)
    labels[:] = before
    keep_island_at(labels, (3, 26, 5))  # i, j, k inside the 9-voxel piece
    np.testing.assert_array_equal(labels == 1, (before == 1) & (np.indices(before.shape)[1] >= 25)
                                  & (np.indices(before.shape)[2] < 5))
    assert ((labels == 3) == (before == 3)).all()


@pytest.mark.parametrize("method", ["median", "open", "close", "close_open"])
def test_smoothing_changes_only_its_label(method):
    rng = np.random.default_rng(5)
    labels = np.zeros((20, 40, 40), np.uint8)
    kk, jj, ii = np.indices(labels.shape)
    ball = (ii - 20) ** 2 + (jj - 20) ** 2 + ((kk - 10) * 2) ** 2 <= 12 ** 2
    labels[ball] = 2
    noise = rng.random(labels.shape) < 0.05
    labels[noise & ball] = 0  # holes
    labels[noise & ~ball & (rng.random(labels.shape) < 0.5)] = 2  # specks
    labels[:, 30:, 30:] = 5  # another label, touching the ball's box
    labels[10, 21, 21] = 5
    before = labels.copy()
    d = smooth_label(labels, 2, method=method, radius_mm=1.5, spacing=(1, 1, 2))
    assert d is not None
    # label 5 untouched, and nothing else appears
    np.testing.assert_array_equal(labels == 5, before == 5)
    assert set(np.unique(labels)) <= {0, 2, 5}
    changed = labels != before
    assert changed.any()
    if method in ("median", "open", "close_open"):
        specks = (before == 2) & ~ball
        assert (labels[specks] == 0).mean() > 0.9
    if method in ("median", "close", "close_open"):
        holes = ball & (before == 0)
        assert (labels[holes] == 2).mean() > 0.9
    d.apply(labels)
    np.testing.assert_array_equal(labels, before)


def test_fill_between_slices_interpolates_radius():
    shape = (21, 61, 61)
    labels = np.zeros(shape, np.uint8)
    _, jj, ii = np.indices(shape)
    disk = lambda r: (ii[0] - 30) ** 2 + (jj[0] - 30) ** 2 <= r * r  # noqa: E731
    labels[0][disk(10)] = 4
    labels[20][disk(20)] = 4
    labels[10, 0:3, 0:3] = 6  # another label in a gap slice stays
    before = labels.copy()
    d = fill_between_slices(labels, 4, axis=0, spacing=(1, 1, 3))
    for k in range(1, 20):
        area = (labels[k] == 4).sum()
        r = np.sqrt(area / np.pi)
        assert abs(r - (10 + k / 20 * 10)) < 0.8, (k, r)
        cj, ci = ndimage.center_of_mass(labels[k] == 4)
        assert abs(cj - 30) < 0.1 and abs(ci - 30) < 0.1
    np.testing.assert_array_equal(labels[10, 0:3, 0:3], 6)
    np.testing.assert_array_equal(labels[0], before[0])
    d.apply(labels)
    np.testing.assert_array_equal(labels, before)
    # along another axis: key planes i = 5 and i = 15 hold squares
    lab = np.zeros((20, 20, 21), np.uint8)
    lab[4:10, 4:10, 5] = 1
    lab[4:10, 4:10, 15] = 1
    fill_between_slices(lab, axis=2)
    assert (lab[4:10, 4:10, 5:16] == 1).all() and (lab == 1).sum() == 36 * 11


def test_replace_and_input_checks():
    labels = np.zeros((3, 4, 5), np.uint8)
    new = np.random.default_rng(1).integers(0, 4, labels.shape)
    d = replace(labels, new)
    np.testing.assert_array_equal(labels, new)
    d.apply(labels)
    assert not labels.any()
    with pytest.raises(InputError):
        paint_disk(np.zeros((3, 4, 5), np.int16), (1, 1, 1), 2.0, 1)
    with pytest.raises(InputError):
        replace(labels, np.zeros((2, 2, 2)))


def test_2d_dxa_map_sphere_is_the_disk_and_smoothing_stays_in_plane():
    shape = (1, 40, 30)
    labels = np.zeros(shape, np.uint8)
    paint_sphere(labels, (14.6, 20.2, 0.0), 5.0, 2, spacing=(0.9, 1.2, 1.0))
    np.testing.assert_array_equal(labels == 2, _disk_reference(shape, (14.6, 20.2, 0.0), 5.0,
                                                               (0.9, 1.2, 1.0), 0))
    labels[0, 20, 14] = 0  # a one-pixel hole
    before = labels.copy()
    smooth_label(labels, 2, method="close", radius_mm=1.3, spacing=(0.9, 1.2, 1.0))
    assert labels[0, 20, 14] == 2 and (labels != before).sum() >= 1
