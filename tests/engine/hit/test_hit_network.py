"""The HIT tissue network: its file round-trips (NPZ, no pickle), refuses foreign files, and
the trainer resumes from its checkpoint to the very weights of an uninterrupted run."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from intus.engine.errors import JobCancelled, ModelError
from intus.engine.hit.network import ModelSpec, TissueNet, fourier_features
from intus.engine.hit.train import PointSet, fit_network
from intus.engine.jobs import CancelToken, Progress


def _spec(**kw):
    return ModelSpec(width=32, depth=3, frequencies=4, code_names=("a", "b"), code_mean=(0.5, 1.0),
                     code_std=(0.2, 0.5), centre_mm=(0.0, 0.0, 100.0), scale_mm=500.0, **kw)


def _points(seed: int = 0) -> PointSet:
    """Two 'bodies': balls of radius 150 / 200 mm whose inner 60% is class 2, the rest 1."""
    rng = np.random.default_rng(seed)
    pts, cls, body = [], [], []
    for b, r in enumerate((150.0, 200.0)):
        p = rng.uniform(-250, 250, size=(4000, 3))
        d = np.linalg.norm(p, axis=1)
        c = np.where(d > r, 0, np.where(d > 0.6 * r, 1, 2))
        pts.append(p), cls.append(c), body.append(np.full(len(c), b))
    return PointSet(np.concatenate(pts).astype(np.float32), np.concatenate(cls), np.concatenate(body),
                    np.array([[0.3, 0.5], [0.7, 1.5]], np.float32))


def test_fourier_features_shape_and_values():
    x = torch.tensor([[0.25, 0.0, -0.5]])
    f = fourier_features(x, 2)
    assert f.shape == (1, 3 + 12)
    assert torch.allclose(f[0, 3:9], torch.sin(torch.tensor([0.25, 0, -0.5, 0.5, 0, -1.0]) * np.pi), atol=1e-6)


def test_save_load_round_trip_and_foreign_files(tmp_path):
    net = TissueNet(_spec())
    torch.nn.init.normal_(net.film[0].weight)  # FiLM starts at zero: make it matter
    p = net.save(tmp_path / "m.npz")
    again = TissueNet.load(p)
    pts = np.random.default_rng(1).uniform(-300, 300, size=(50, 3))
    code = np.array([0.4, 1.2])
    assert np.allclose(net.probabilities(pts, code), again.probabilities(pts, code), atol=1e-6)
    assert again.spec.code_names == ("a", "b") and again.spec.scale_mm == 500.0
    np.savez(tmp_path / "other.npz", w=np.zeros(3))
    with pytest.raises(ModelError, match="not an Intus HIT tissue model"):
        TissueNet.load(tmp_path / "other.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ModelError, match="junk.npz"):
        TissueNet.load(tmp_path / "junk.npz")


def test_point_only_network_ignores_the_code():
    net = TissueNet(_spec(use_shape=False))
    pts = np.random.default_rng(2).uniform(-300, 300, size=(20, 3))
    assert np.allclose(net.probabilities(pts, None), net.probabilities(pts, np.array([9.0, 9.0])))


def test_training_resumes_from_its_checkpoint_to_the_same_weights(tmp_path, torch_threads):
    ps = _points()
    spec = _spec()
    kw = dict(steps=60, batch=256, lr=3e-3, seed=3, checkpoint_every=20)
    full, hist = fit_network(ps, spec, checkpoint=tmp_path / "a.pt", **kw)
    assert hist["final_loss"] < 0.9  # it learnt something (chance for 3 classes: ln 3 = 1.1)
    stop = CancelToken()

    def progress(f, msg):
        if f >= 40 / 60:
            stop.cancel()

    with pytest.raises(JobCancelled):
        fit_network(ps, spec, checkpoint=tmp_path / "b.pt", progress=Progress(progress), cancel=stop, **kw)
    assert (tmp_path / "b.pt").is_file()
    resumed, h2 = fit_network(ps, spec, checkpoint=tmp_path / "b.pt", **kw)
    assert h2["resumed_at"] == 40 and not (tmp_path / "b.pt").exists()
    for k, v in full.state_dict().items():
        assert torch.equal(v, resumed.state_dict()[k]), k
