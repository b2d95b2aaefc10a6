"""The OSSO projection metrics and agreement map: exact classes on a constructed case, the
metrics against a brute-force implementation (all pixel pairs), a mesh's projection."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from intus.engine.dxa import coronal_geometry
from intus.engine.mesh import Mesh
from intus.engine.osso.metrics import (BOTH, MASK_ONLY, NEITHER, PREDICTION_ONLY, agreement_classes,
                                       agreement_labelmap, projection_mask, projection_metrics, skeleton_metrics)


def rect(shape, rows, cols):
    m = np.zeros(shape, bool)
    m[rows[0]:rows[1], cols[0]:cols[1]] = True
    return m


def test_the_agreement_map_has_the_three_classes_exactly_where_they_are_and_the_thesis_colours():
    shape = (12, 16)
    p = rect(shape, (3, 8), (2, 10))    # prediction: rows 3..7, columns 2..9
    m = rect(shape, (5, 11), (6, 14))   # bone mask: rows 5..10, columns 6..13
    a = agreement_classes(p, m)
    for r in range(shape[0]):
        for c in range(shape[1]):
            in_p, in_m = 3 <= r < 8 and 2 <= c < 10, 5 <= r < 11 and 6 <= c < 14
            want = BOTH if in_p and in_m else PREDICTION_ONLY if in_p else MASK_ONLY if in_m else NEITHER
            assert a[r, c] == want, (r, c)
    assert np.count_nonzero(a == BOTH) == 3 * 4          # rows 5..7 x columns 6..9
    assert np.count_nonzero(a == PREDICTION_ONLY) == 5 * 8 - 12
    assert np.count_nonzero(a == MASK_ONLY) == 6 * 8 - 12
    lab = agreement_labelmap(p, m, coronal_geometry((2.0, 2.0)))
    assert lab.shape == (1, *shape) and (lab.array[0] == a).all()
    colours = {x.name: tuple(x.color) for x in lab.table}
    g, o, w = colours["Prediction only"], colours["Bone mask only"], colours["Both"]
    assert g[1] > 150 and g[1] > 2 * max(g[0], g[2])        # green
    assert o[0] > 200 and 100 < o[1] < 200 and o[2] < 80     # orange
    assert min(w) >= 240                                     # white


def brute_force(p, m, spacing_rc):
    """The metrics from every pixel pair (no distance transform)."""
    pp, mm_ = np.argwhere(p).astype(float), np.argwhere(m).astype(float)
    s = np.asarray(spacing_rc, float)
    d_px = cdist(mm_, pp)
    d_mm = cdist(mm_ * s, pp * s)
    inter = np.count_nonzero(p & m)
    return {"intersection_ratio": 100.0 * inter / m.sum(), "hd_px": d_px.min(1).max(), "hd_mm": d_mm.min(1).max(),
            "dice": 2.0 * inter / (p.sum() + m.sum()), "inside_percent": 100.0 * inter / p.sum(),
            "hd_sym_px": max(d_px.min(1).max(), d_px.min(0).max()),
            "hd_sym_mm": max(d_mm.min(1).max(), d_mm.min(0).max())}


@pytest.mark.parametrize("seed", [0, 1])
def test_the_metrics_agree_with_a_brute_force_computation(seed):
    rng = np.random.default_rng(seed)
    shape = (40, 30)
    from scipy import ndimage

    m = ndimage.binary_opening(rng.random(shape) > 0.55)
    p = ndimage.binary_dilation(m, iterations=2) & (rng.random(shape) > 0.15)
    p[:, :4] = False
    spacing = (1.5, 0.8)
    got = projection_metrics(p, m, spacing)
    want = brute_force(p, m, spacing)
    for k, v in want.items():
        assert got[k] == pytest.approx(v, rel=1e-9, abs=1e-9), k
    assert got["hd_px"] > 0 and got["hd_sym_mm"] >= got["hd_mm"]


def test_a_growing_projection_scores_full_coverage_but_is_caught_by_dice_inside_and_symmetric_hd():
    shape = (30, 30)
    m = rect(shape, (10, 20), (10, 20))
    everything = np.ones(shape, bool)
    got = projection_metrics(everything, m, (1.0, 1.0))
    assert got["intersection_ratio"] == 100.0 and got["hd_px"] == 0.0
    assert got["dice"] == pytest.approx(2 * 100 / (900 + 100)) and got["inside_percent"] == pytest.approx(100 / 9)
    assert got["hd_sym_px"] == pytest.approx(np.hypot(10, 10))
    empty = projection_metrics(np.zeros(shape, bool), m)
    assert empty["intersection_ratio"] == 0.0 and empty["hd_px"] == float("inf")


def test_a_box_mesh_projects_onto_the_pixels_it_covers():
    geom = coronal_geometry((2.0, 2.0), origin=(0.0, 0.0, 100.0))  # columns +x, rows down from z = 100
    lo, hi = np.array([9.0, -20.0, 59.0]), np.array([21.0, 20.0, 81.0])  # x 9..21 mm, z 59..81 mm
    v = np.array([[x, y, z] for z in (lo[2], hi[2]) for y in (lo[1], hi[1]) for x in (lo[0], hi[0])])
    f = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                  [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
    box = Mesh(v, f, name="box")
    shape = (30, 20)
    got = projection_mask([box], geom, shape)
    # column i at x = 2 i: 9 <= x <= 21 -> i 5..10; row j at z = 100 - 2 j: 59 <= z <= 81 -> j 10..20
    assert (got == rect(shape, (10, 21), (5, 11))).all()
    met = skeleton_metrics([box], rect(shape, (10, 21), (5, 11)), geom)
    assert met["intersection_ratio"] == 100.0 and met["dice"] == 1.0 and met["hd_sym_mm"] == 0.0
