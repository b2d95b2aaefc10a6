"""DXA regions from projected body parts (engine/report/dxa_regions.py): the regions tile the
body, one piece each; the line between two regions is smooth (sub-pixel, close to the true
part boundary) rather than the staircase of pixel edges, even where the parts' vertices
interleave; islands of stray vertices leave neither a region piece nor a line."""
from __future__ import annotations

import numpy as np
import pytest

from intus.engine.dxa import DxaScan, coronal_geometry
from intus.engine.image import Image
from intus.engine.report.dxa_regions import REGIONS, body_outline, project_regions

NY, NX = 90, 70
SPACING = (2.0, 1.5)  # (row, column) mm


def _scene(seed: int):
    """A rectangular body; parts split by the slanted line col = 20 + 0.5 row (trunk right of
    it, left arm left of it), vertices front and back of every pixel, those within 2 px of
    the line labelled at random, and a clump of stray arm vertices deep in the trunk."""
    rng = np.random.default_rng(seed)
    g = coronal_geometry(SPACING, origin=(-50.0, 0.0, 80.0))
    img = Image(np.zeros((1, NY, NX)), g, name="bone", modality="DXA")
    dxa = DxaScan(img, Image(np.zeros((1, NY, NX)), g, name="soft", modality="DXA"))
    skin = np.zeros((NY, NX), bool)
    skin[5:85, 6:64] = True
    rr, cc = np.nonzero(np.ones((NY, NX), bool))
    pts = np.stack([cc, rr], 1).astype(float)
    pts = np.concatenate([pts + rng.uniform(-0.5, 0.5, pts.shape) for _ in range(2)])  # front and back
    d = pts[:, 0] - (20 + 0.5 * pts[:, 1])  # signed distance along columns to the boundary
    arm = d < 0
    mixed = np.abs(d) < 2.0
    arm[mixed] = rng.random(mixed.sum()) < 0.5
    stray = (np.abs(pts[:, 1] - 45) < 1.5) & (np.abs(pts[:, 0] - 52) < 1.5)
    arm[stray] = True
    labels = np.where(arm, "upper_arm.L", "torso")
    ijk = np.c_[pts, np.zeros(len(pts))]
    verts = g.index_to_world(ijk)
    joints = {k: g.index_to_world(np.array([40.0, r, 0.0])) for k, r in (("pelvis", 60), ("spine", 50), ("neck", 15))}
    return dxa, skin, verts, labels, joints


def _staircase_ratio(mask: np.ndarray, row0: int, row1: int) -> float:
    """Length / chord of the pixel-edge boundary of ``mask`` between rows (the old drawing)."""
    cols = np.array([np.flatnonzero(mask[r])[-1] + 1 for r in range(row0, row1)], float)
    steps = np.abs(np.diff(cols)).sum() + (row1 - row0 - 1)  # horizontal + vertical edge runs
    chord = np.hypot(cols[-1] - cols[0], row1 - row0 - 1)
    return float(steps / chord)


@pytest.mark.parametrize("seed", [0, 1])
def test_regions_tile_the_body_in_one_piece_each_with_smooth_lines(seed):
    from scipy import ndimage

    dxa, skin, verts, labels, joints = _scene(seed)
    reg = project_regions(verts, labels, joints, dxa, skin)
    trunk, arm = reg.masks["Trunk"], reg.masks["Arm L"]
    assert sum(int(reg.masks[n].sum()) for n in REGIONS) == int(skin.sum())
    assert not (trunk & arm).any() and not (reg.region_map[~skin]).any()
    for m in (trunk, arm):
        assert ndimage.label(m)[1] == 1  # one piece: the stray clump is trunk
    assert trunk[45, 52]
    # one line between the two regions, along the true boundary, inside the body
    assert len(reg.lines) == 1
    line = reg.lines[0]
    r, c = line[:, 0], line[:, 1]
    assert skin[np.rint(r).astype(int), np.rint(c).astype(int)].all()
    assert r.min() <= 7 and r.max() >= 83  # crosses the body from top to bottom
    true_c = 20 + 0.5 * r - 0.5  # the boundary between pixel centres
    assert np.abs(c - true_c).max() < 1.5
    # smooth: as long as its chord (not the staircase of pixel edges), no sharp turns
    chord = np.hypot(c[-1] - c[0], r[-1] - r[0])
    seg = np.diff(line, axis=0)
    ratio = float(np.linalg.norm(seg, axis=1).sum() / chord)
    assert ratio < 1.01, ratio
    assert _staircase_ratio(arm, 6, 84) > 1.25  # what tracing the pixel edges would give
    u = seg / np.linalg.norm(seg, axis=1, keepdims=True)
    turn = np.degrees(np.arccos(np.clip((u[1:] * u[:-1]).sum(1), -1, 1)))
    assert turn.max() < 20.0, turn.max()


def test_the_outline_follows_the_body_edge():
    skin = np.zeros((40, 30), bool)
    skin[5:35, 8:22] = True
    out = body_outline(skin)
    assert len(out) == 1
    r, c = out[0][:, 0], out[0][:, 1]
    # on the pixel edges of the rectangle (half a pixel out from the edge pixels' centres)
    assert r.min() == pytest.approx(4.5, abs=0.2) and r.max() == pytest.approx(34.5, abs=0.2)
    assert c.min() == pytest.approx(7.5, abs=0.2) and c.max() == pytest.approx(21.5, abs=0.2)
    assert np.allclose(out[0][0], out[0][-1])  # closed
