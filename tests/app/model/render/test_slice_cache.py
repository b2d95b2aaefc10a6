"""Contiguous slice copies (app.model.render.slice_cache): same values as slicing the volume,
edits copied in, dropped when the array goes."""
from __future__ import annotations

import numpy as np
import pytest

from intus.app.model.render.planes import Plane
from intus.app.model.render.slice_cache import SliceCache, is_strided, transposed_copy


def _vol(shape=(7, 9, 11), dtype=np.int16):
    return np.random.default_rng(1).integers(0, 1000, size=shape).astype(dtype)


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("view", ["plain", "flipped", "permuted"])
def test_transposed_copy_is_indexed_like_the_volume_and_contiguous_per_slice(axis, view):
    v = _vol()
    if view == "flipped":
        v = v[::-1, :, ::-1]
    elif view == "permuted":
        v = np.transpose(v, (2, 0, 1))[:, ::-1]
    c = transposed_copy(v, axis)
    assert c.shape == v.shape and c.dtype == v.dtype
    np.testing.assert_array_equal(c, v)
    sl = [slice(None)] * 3
    sl[axis] = 3
    assert c[tuple(sl)].flags.c_contiguous


def test_is_strided_only_where_a_slice_has_no_contiguous_run():
    v = _vol()
    assert not is_strided(v, 0) and not is_strided(v, 1) and is_strided(v, 2)
    assert is_strided(np.transpose(v, (2, 1, 0)), 0)
    assert not is_strided(v[:, :, :1], 2)  # one slice: nothing to gain


@pytest.mark.parametrize("background", [False, True])
def test_cache_serves_the_same_slices_and_follows_edits(background):
    v = _vol((6, 8, 10), np.uint8)
    cache = SliceCache(2, background=background)
    first = cache.source("a", v)
    cache.wait()
    src = cache.source("a", v)
    assert cache.ready("a") and src is not v and (first is v or first is src)
    pl = Plane("sagittal", v.shape, (1.0, 1.0, 1.0))
    for i in range(v.shape[2]):
        out = pl.extract(src, i)
        assert out.flags.c_contiguous
        np.testing.assert_array_equal(out, pl.extract(v, i))
    v[1:3, 2:5, 4:6] = 99  # an edit reported with its box is copied in
    cache.edited("a", ((1, 3), (2, 5), (4, 6)))
    np.testing.assert_array_equal(cache.source("a", v), v)
    v[0, 0, 0] = 7  # an edit anywhere: the copy is dropped and remade
    cache.edited("a", None)
    assert not cache.ready("a")
    cache.source("a", v)
    cache.wait()
    np.testing.assert_array_equal(cache.source("a", v), v)
    w = v.copy()  # another array for the same layer: not the old copy
    w[2, 3, 4] = 5
    assert cache.source("a", w) is w or np.array_equal(cache.source("a", w), w)
    cache.keep([])
    assert not cache.ready("a")


def test_edits_made_while_the_copy_is_made_are_applied():
    v = _vol((6, 8, 10), np.int16)
    cache = SliceCache(2)
    cache.source("a", v)  # the copy starts (in the background)
    v[2:4, 1:3, 5:7] = -1
    cache.edited("a", ((2, 4), (1, 3), (5, 7)))  # pending until the copy is done
    cache.wait()
    np.testing.assert_array_equal(cache.source("a", v), v)


def test_contiguous_slices_and_oversized_arrays_are_not_copied():
    v = _vol()
    assert SliceCache(0).source("a", v) is v
    assert SliceCache(1).source("a", v) is v
    c = SliceCache(2, max_bytes=v.nbytes - 1)
    assert c.source("a", v) is v and not c.ready("a")
