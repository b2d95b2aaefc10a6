"""Shared multi-label surfaces: one closed outward mesh per label, touching labels meet
without crossing (the 3-D view's pixels are checked in tests/app/views/test_surfaces_zfight.py)."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from intus.engine.errors import InputError
from intus.engine.geometry import Geometry
from intus.engine.labels import Label, LabelMap, LabelTable
from intus.engine.mesh import winding_numbers
from intus.engine.surface import label_surface, label_surfaces


def _labels(spacing=(1.0, 1.0, 1.0)) -> LabelMap:
    """A box of label 1 holding a box of label 2 (touching it all round) and, beside them, a
    label 3 half touching label 1 across a slanted plane."""
    shape = (32, 32, 40)
    k, j, i = np.indices(shape)
    a = np.zeros(shape, np.uint8)
    a[(k >= 6) & (k < 26) & (j >= 6) & (j < 26) & (i >= 6) & (i < 26)] = 1
    a[(k >= 10) & (k < 22) & (j >= 10) & (j < 22) & (i >= 10) & (i < 22)] = 2
    a[(k >= 6) & (k < 26) & (j >= 6) & (j < 26) & (i >= 26 - (k - 6) // 4) & (i < 36)] = 3
    return LabelMap(a, Geometry(origin=(-16.0, 4.0, 30.0), spacing=spacing),
                    LabelTable([Label(1, "shell", (200, 0, 0)), Label(2, "core", (0, 200, 0)),
                                Label(3, "side", (0, 0, 200))]), name="three")


@pytest.mark.parametrize("options", [{}, {"smoothing": 15}, {"smoothing": 15, "decimate": 0.6}],
                         ids=["raw", "smoothed", "decimated"])
def test_one_closed_mesh_per_label_meeting_its_neighbours(options):
    lm = _labels(spacing=(0.8, 1.1, 1.5))
    meshes = label_surfaces(lm, **options)
    assert [m.name for m in meshes] == ["shell", "core", "side"]
    assert [m.color for m in meshes] == [(200, 0, 0), (0, 200, 0), (0, 0, 200)]
    voxel = float(np.prod(lm.geometry.spacing))
    for m, value in zip(meshes, (1, 2, 3)):
        tm = trimesh.Trimesh(m.vertices, m.faces, process=True)
        assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0
        assert tm.volume == pytest.approx(np.count_nonzero(lm.array == value) * voxel, rel=0.02)
    shell, core, side = meshes
    # no label's surface enters a neighbour's solid (every 4th vertex: winding numbers cost P x F)
    for a, b in ((core, shell), (side, shell), (shell, side)):
        assert np.mean(winding_numbers(a.vertices[::4], b.vertices, b.faces) > 0.5) == 0.0
    # where they touch, the surfaces are 2 x the inset apart (1 % of the smallest spacing, 0.8 mm)
    d, _ = cKDTree(shell.vertices).query(core.vertices)
    assert np.median(d) == pytest.approx(2 * 0.008, abs=0.004)
    if options.get("decimate"):
        assert len(shell.faces) < 0.75 * len(label_surfaces(lm, smoothing=15)[0].faces)


def test_exactly_shared_faces_without_inset_and_a_subset_of_labels():
    lm = _labels()
    shell, core = label_surfaces(lm, [1, 2], smoothing=10, inset=0.0)
    # every core vertex is a shell vertex (the cavity's surface is the core's, face for face)
    d, _ = cKDTree(shell.vertices).query(core.vertices)
    assert d.max() < 1e-9
    # a label not asked for is background: label 3 gives no mesh, label 1 is closed against it
    tm = trimesh.Trimesh(shell.vertices, shell.faces, process=True)
    assert tm.is_watertight and tm.volume == pytest.approx(np.count_nonzero(lm.array == 1), rel=0.01)
    one = label_surface(lm, 2, smoothing=10, inset=0.0)
    np.testing.assert_allclose(np.sort(one.vertices, axis=0), np.sort(core.vertices, axis=0), atol=1e-6)


def test_bad_requests_are_refused():
    lm = _labels()
    assert label_surfaces(lm, [9]) == []
    with pytest.raises(InputError, match="empty"):
        label_surface(lm, 9)
    with pytest.raises(InputError, match="surface nets"):
        label_surfaces(lm, shared=True, method="marching_cubes")
    with pytest.raises(InputError, match="decimate"):
        label_surfaces(lm, decimate=1.0)
    separate = label_surfaces(lm, method="marching_cubes")  # the separate extraction stays available
    assert [m.name for m in separate] == ["shell", "core", "side"]
