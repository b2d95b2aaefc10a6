"""The canonical map of HIT (engine/hit/canonical.py) on a posed phantom pressed on the MRI table."""
from __future__ import annotations

import numpy as np
import pytest

from intus.engine.errors import InputError, ModelError
from intus.engine.hit.canonical import CanonicalMap
from intus.engine.hit.truth import phantom_fit, phantom_truth


@pytest.fixture(scope="module")
def posed():
    """A posed (random arm / leg / head pose), compressed phantom, its ideal fit and map."""
    from intus.engine.phantom.generate import PhantomSettings, simulate_phantom
    from intus.engine.phantom.table import TableSettings
    from intus.engine.phantom.tissues import TissueModel

    settings = PhantomSettings(mri_spacing=(8.0, 8.0, 24.0), mri_supersample=(1, 1), dxa_pixel_mm=6.0,
                               bones="none", compression_mm=18.0, tissue=TissueModel(coarse_mm=8.0),
                               table=TableSettings(grid_mm=10.0, gap_mm=10.0, outer=6))
    data = simulate_phantom(4, 1, settings=settings, pose="random")
    fit = phantom_fit(data)
    return data, fit, CanonicalMap.from_fit(fit)


def _inside_voxels(labels) -> np.ndarray:
    k, j, i = np.nonzero(labels.array > 0)
    g = labels.geometry
    return g.origin + (np.stack([i, j, k], 1) * g.spacing) @ g.direction.T


def test_round_trip_within_1mm_on_a_posed_compressed_phantom(posed):
    data, fit, cm = posed
    assert data.pose is not None and max(data.pose["movements_deg"].values()) > 10.0
    # the table really presses the body: the compression field is not a no-op
    assert cm.info["compression_max_mm"] > 8.0
    inside = _inside_voxels(data.labels)  # every voxel centre inside the scanned body
    rng = np.random.default_rng(0)
    near = cm.scan_vertices[rng.choice(len(cm.scan_vertices), 3000)] + rng.normal(0.0, 15.0, (3000, 3))
    pts = np.concatenate([inside, near])
    canon = cm.to_canonical(pts)
    back = cm.to_scan(canon)
    err = np.linalg.norm(back - pts, axis=1)
    assert len(inside) > 20000
    assert err.max() < 1.0, f"round trip misses by up to {err.max():.2f} mm"
    # unposing really moved the points: the raised arm comes back to the rest pose
    assert np.linalg.norm(canon - pts, axis=1).max() > 100.0


def test_canonical_frame_is_the_zero_pose_of_the_fitted_shape(posed):
    import torch

    from intus.engine.body.anny_model import anny_model

    data, fit, cm = posed
    m = anny_model()
    with torch.no_grad():
        zero = m(m.shape_from_dict(fit.shape), m.zero_pose()).vertices[0].double().numpy()
    assert np.abs(cm.canonical_vertices - zero).max() < 0.01
    # posing reproduces the fitted body from its own vertices; the compression the pressed skin
    off = np.linalg.norm(cm.pose(cm.canonical_vertices) - cm.posed_vertices, axis=1)
    assert np.median(off) < 0.05 and off.max() < 1.5
    assert np.abs(cm.posed_vertices - fit.vertices).max() < 0.01
    miss = np.linalg.norm(cm.to_scan(cm.canonical_vertices) - data.mri_tissues.skin.vertices, axis=1)
    assert np.median(miss) < 0.5 and np.percentile(miss, 95) < 4.0


def test_mapping_error_against_the_phantom_truth(posed):
    data, fit, cm = posed
    truth = phantom_truth(data, bones=False)
    err = np.linalg.norm(cm.to_canonical(truth.skin_scan) - truth.skin_canonical, axis=1)
    assert np.median(err) < 1.0 and np.percentile(err, 95) < 6.0
    # the same with the pose of the raised arm ignored would be far off: the map does the work
    naive = np.linalg.norm(truth.skin_scan - truth.skin_canonical, axis=1)
    assert np.percentile(naive, 95) > 10.0 * np.percentile(err, 95)


def test_fit_without_compression_and_bad_input(posed):
    from dataclasses import replace

    data, fit, cm = posed
    plain = CanonicalMap.from_fit(replace(fit, tight_vertices=fit.vertices.copy()))
    assert plain.compression is None
    p = cm.posed_vertices[:50] + 3.0
    assert np.array_equal(plain.decompress(p), p) and np.array_equal(plain.compress(p), p)
    back = plain.to_scan(plain.to_canonical(p))
    assert np.abs(back - p).max() < 0.1
    with pytest.raises(InputError):
        cm.to_canonical(np.zeros((4, 2)))
    with pytest.raises(InputError):
        cm.to_scan(np.full((1, 3), np.nan))
    with pytest.raises(ModelError):
        CanonicalMap.from_fit(replace(fit, model_name="smpl"))
