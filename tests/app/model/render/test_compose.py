import numpy as np
import pytest

from intus.app.model.render.compose import ImagePlane, LabelPlane, colormap_lut, compose, window_to_index


def test_colormaps_span_black_to_white_and_are_monotonic_in_gray():
    g = colormap_lut("gray")
    assert g.shape == (256, 4) and g.dtype == np.uint8
    assert tuple(g[0, :3]) == (0, 0, 0) and tuple(g[255, :3]) == (255, 255, 255)
    assert np.all(np.diff(g[:, 0].astype(int)) >= 0)
    assert np.all(g[:, 3] == 255)
    hot = colormap_lut("hot")
    assert hot[128, 0] > hot[128, 2]  # hot is red before blue
    assert tuple(colormap_lut("inverted")[0, :3]) == (255, 255, 255)


def test_window_to_index_maps_low_high_to_ends_and_clips():
    data = np.array([[-100.0, 0.0, 50.0, 100.0, 1000.0]])
    idx = window_to_index(data, 0.0, 100.0)
    expected = np.clip((data - 0.0) * 255.0 / 100.0, 0, 255).astype(np.uint8)
    assert idx.dtype == np.uint8
    np.testing.assert_array_equal(idx, expected)
    assert idx[0, 0] == 0 and idx[0, -1] == 255


def _reference(planes, shape):
    """Straightforward float implementation of alpha compositing over black."""
    out = np.zeros(shape + (3,))
    for p in planes:
        if isinstance(p, ImagePlane):
            t = np.clip((p.data.astype(float) - p.low) / (p.high - p.low), 0, 1)
            idx = (t * 255).astype(np.uint8)
            rgb = p.lut[idx][..., :3].astype(float)
            out = out * (1 - p.opacity) + rgb * p.opacity
        else:
            a = p.alphas[p.data].astype(float)[..., None] / 255.0
            out = out * (1 - a) + p.colors[p.data].astype(float) * a
    return out


@pytest.mark.parametrize("opacity,label_alpha", [(1.0, 255), (1.0, 128), (0.6, 77)])
def test_compose_matches_float_reference(opacity, label_alpha):
    rng = np.random.default_rng(0)
    img = rng.normal(100, 40, size=(24, 31))
    labels = np.zeros((24, 31), dtype=np.uint8)
    labels[5:12, 3:20] = 1
    labels[15:18, 10:30] = 3
    colors = np.zeros((256, 3), dtype=np.uint8)
    colors[1], colors[3] = (255, 0, 0), (0, 200, 255)
    alphas = np.zeros(256, dtype=np.uint8)
    alphas[[1, 3]] = label_alpha
    planes = [ImagePlane(img, 50.0, 150.0, colormap_lut("hot"), opacity), LabelPlane(labels, colors, alphas)]
    out = np.empty((24, 31, 4), dtype=np.uint8)
    compose(planes, out)
    ref = _reference(planes, (24, 31))
    # 8-bit integer compositing with alpha in 1/256 steps: within 1.5 grey levels
    assert np.abs(out[..., :3].astype(float) - ref).max() <= 1.5
    assert np.all(out[..., 3] == 255)


@pytest.mark.parametrize("dtype", [np.int16, np.uint16, np.uint8, np.int8, np.int32, np.float32])
def test_integer_images_use_the_same_window_level_as_the_float_path(dtype):
    info = np.iinfo(dtype) if np.issubdtype(dtype, np.integer) else None
    lo_v, hi_v = (info.min, info.max) if info is not None and info.bits <= 16 else (-3000, 3000)
    data = np.linspace(lo_v, hi_v, 40 * 50).reshape(40, 50).astype(dtype)
    low, high = float(lo_v) * 0.3 + 5, float(hi_v) * 0.6
    lut = colormap_lut("viridis")
    out = np.empty((40, 50, 4), dtype=np.uint8)
    compose([ImagePlane(data, low, high, lut)], out)
    expected = lut[window_to_index(data.astype(np.float64), low, high)]
    np.testing.assert_array_equal(out, expected)


def test_hidden_label_leaves_pixels_unchanged_and_empty_is_black():
    data = np.full((4, 5), 10.0)
    labels = np.zeros((4, 5), dtype=np.uint8)
    labels[1, 1] = 2
    colors = np.zeros((256, 3), dtype=np.uint8)
    colors[2] = (0, 255, 0)
    out = np.empty((4, 5, 4), dtype=np.uint8)
    compose([ImagePlane(data, 0, 20, colormap_lut("gray")), LabelPlane(labels, colors, np.zeros(256, np.uint8))], out)
    assert np.all(out[..., :3] == out[0, 0, :3])
    compose([], out)
    assert np.all(out[..., :3] == 0)
    with pytest.raises(ValueError):
        compose([], np.empty((4, 5, 3), dtype=np.uint8))


@pytest.mark.parametrize("fill", [0.05, 0.9])
def test_sparse_and_dense_label_planes_match_the_float_reference(fill):
    """Few labelled pixels are blended one by one, many as a band of rows: same result."""
    rng = np.random.default_rng(3)
    img = rng.integers(-500, 1500, size=(40, 37)).astype(np.int16)
    labels = (rng.random((40, 37)) < fill).astype(np.uint8) * rng.integers(1, 4, size=(40, 37)).astype(np.uint8)
    colors = np.zeros((256, 3), dtype=np.uint8)
    colors[1], colors[2], colors[3] = (255, 0, 0), (0, 255, 0), (10, 20, 250)
    alphas = np.zeros(256, dtype=np.uint8)
    alphas[[1, 2, 3]] = (255, 128, 60)
    strided = np.asfortranarray(labels)  # a non-contiguous slice, as sagittal views give
    planes = [ImagePlane(img, -200.0, 1200.0, colormap_lut("gray")), LabelPlane(strided, colors, alphas)]
    out = np.empty((40, 37, 4), dtype=np.uint8)
    compose(planes, out)
    assert np.abs(out[..., :3].astype(float) - _reference(planes, (40, 37))).max() <= 1.5
