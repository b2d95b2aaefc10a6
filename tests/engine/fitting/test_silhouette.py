"""Projection into DXA pixel geometry, triangle rasterisation, IoU, map sampling."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import ndimage
from skimage.draw import polygon

from intus.engine.dxa import coronal_geometry
from intus.engine.fitting.silhouette import (agreement_map, boundary_pixels, iou, outside_distance, project,
                                       project_np, rasterize, sample_map)


def test_projection_follows_the_dxa_axes():
    g = coronal_geometry((2.0, 1.5), origin=(-300.0, 40.0, 900.0))  # rows 2 mm, columns 1.5 mm
    pts = np.array([[-300.0, 0.0, 900.0], [-297.0, 0.0, 900.0], [-300.0, 0.0, 896.0], [-300.0, 123.0, 900.0]])
    pix = project_np(pts, g)
    assert np.allclose(pix, [[0, 0], [2, 0], [0, 2], [0, 0]])  # +L -> column, inferior -> row, A-P dropped
    assert np.allclose(project(torch.as_tensor(pts), g).numpy(), pix)
    assert np.allclose(g.index_to_world([2.0, 2.0, 0.0]), [-297.0, 40.0, 896.0])


def test_rasterize_matches_skimage_polygon_fill():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-5, 65, (300, 2))
    faces = rng.integers(0, 300, (200, 3))
    got = rasterize(pts, faces, (60, 50))
    want = np.zeros((60, 50), bool)
    for f in faces:
        rr, cc = polygon(pts[f, 1], pts[f, 0], shape=want.shape)
        want[rr, cc] = True
    # skimage fills with a half-open rule on some edges; allow a sliver along edges only
    assert iou(got, want) > 0.97
    tri = np.array([[10.0, 10.0], [30.0, 10.0], [10.0, 30.0]])
    m = rasterize(tri, np.array([[0, 1, 2]]), (40, 40))
    assert m.sum() == pytest.approx(21 * 22 / 2, abs=1)  # pixel centres in the closed triangle
    assert m[10, 10] and m[30, 10] and not m[31, 10] and not m[9, 9]


def test_iou_agreement_boundary_and_distances():
    a = np.zeros((20, 20), bool)
    a[5:15, 5:15] = True
    b = np.zeros_like(a)
    b[5:15, 10:20] = True
    assert iou(a, b) == pytest.approx(50 / 150) and iou(a, a) == 1.0
    agree = agreement_map(a, b)
    assert (agree == 3).sum() == 50 and (agree == 1).sum() == 50 and (agree == 2).sum() == 50
    assert len(boundary_pixels(a)) == 36
    d = outside_distance(a, (2.0, 1.0))
    assert d[10, 10] == 0.0 and d[10, 17] == pytest.approx(3.0) and d[17, 10] == pytest.approx(6.0)


def test_sample_map_is_bilinear_and_grows_outside():
    img = torch.tensor(np.add.outer(np.arange(5.0) * 10, np.arange(4.0)), dtype=torch.float32)  # 10 r + c
    pts = torch.tensor([[1.5, 2.25], [0.0, 0.0], [3.0, 4.0], [5.0, 4.0]])
    got = sample_map(img, pts)
    assert torch.allclose(got[:3], torch.tensor([24.0, 0.0, 43.0]))
    assert got[3] == pytest.approx(43.0 + 2.0)
    want = ndimage.map_coordinates(img.numpy(), [[2.25], [1.5]], order=1)
    assert got[0].item() == pytest.approx(float(want[0]))
