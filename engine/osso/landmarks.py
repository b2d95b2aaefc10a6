"""Bony landmarks on posed bone meshes (world LPS mm), 3-D and projected onto a DXA grid.

The landmarks are the vertex sets of :mod:`engine.skeleton.bony` (43 points, each a weighted
sum of vertices of one BSM bone mesh), so they follow any transform of the meshes: the
refined bones carry them as the unrefined ones do, and the phantom's true bones (same
topology) give the truth.
"""
from __future__ import annotations

from typing import Iterable

import numpy as np
from numpy.typing import NDArray

from ..geometry import Geometry
from ..mesh import Mesh


def bony_landmarks_mm(meshes: Iterable[Mesh]) -> dict[str, NDArray[np.float64]]:
    """``{landmark: (3,) world LPS mm}`` of the bony landmarks whose bone mesh is among
    ``meshes`` (matched by name and vertex count; others are left out)."""
    from ..skeleton.bony import load_bony_landmarks

    by_name = {m.name: m for m in meshes}
    out = {}
    for lm in load_bony_landmarks():
        m = by_name.get(lm.mesh)
        if m is None or max(lm.vertices) >= len(m.vertices):
            continue
        out[lm.name] = np.asarray(lm.weights, float) @ np.asarray(m.vertices, float)[list(lm.vertices)]
    return out


def landmarks_2d(points_mm: dict[str, NDArray], geometry: Geometry) -> dict[str, NDArray[np.float64]]:
    """``{name: (column, row)}`` continuous pixel positions of world points on a DXA grid
    (the orthographic A-P projection)."""
    if not points_mm:
        return {}
    names = list(points_mm)
    ijk = np.asarray(geometry.world_to_index(np.stack([np.asarray(points_mm[n], float) for n in names])), float)
    return {n: ijk[i, :2] for i, n in enumerate(names)}


def landmark_errors_mm(predicted: dict[str, NDArray], truth: dict[str, NDArray]) -> dict[str, float]:
    """``{name: 3-D distance (mm)}`` over the landmarks both have."""
    return {k: float(np.linalg.norm(np.asarray(predicted[k], float) - np.asarray(truth[k], float)))
            for k in predicted if k in truth}
