"""HIT inference speed-ups (engine/hit/infer.py) against the plain computation: the network
with the body's shape code folded in, the strided up-sampling, the level functions from the
two largest probabilities, the lattice-interpolated canonical map (both canonical maps) and
the coarse-to-fine prediction on a small 2 mm grid against a straightforward implementation
of the same algorithm (np.repeat up-sampling, arg-max of the whole array, exact map)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from intus.engine.geometry import Geometry
from intus.engine.hit.data import phantom_example
from intus.engine.hit.infer import (BodyNet, LatticeMap, _Evaluator, _kji_to_world, _refine_mask, _surface, _upsample,
                                    level_function, load_model, mm_grid, predict_tissues, _top_two)
from intus.engine.hit.network import ModelSpec, TissueNet
from intus.engine.hit.train import canonical_map, shape_code

SMALL = dict(mri_spacing=(6.0, 6.0, 20.0), mri_supersample=(1, 2), table_grid_mm=10.0)


@pytest.fixture(scope="module")
def phantom(tmp_path_factory):
    return phantom_example(7, 10, cache=tmp_path_factory.mktemp("hit_phantoms"), **SMALL)


def _block(fit, size: int = 48, spacing: float = 2.0) -> tuple[Geometry, tuple[int, int, int]]:
    """A ``size``^3 grid of ``spacing`` mm across the skin at the waist, reaching 6 mm outside
    the body's side (inside the body's box: the prediction's crop is the whole block)."""
    g, _ = mm_grid(fit, spacing)
    v = _surface(fit)
    zmid = float(np.median(v[:, 2]))
    slab = v[np.abs(v[:, 2] - zmid) < 20.0]
    side = slab[np.argmax(slab[:, 0])]
    centre = side - np.array([size * spacing / 2.0 - 6.0, 0.0, 0.0])
    origin = centre - size * spacing / 2.0 * np.asarray(g.direction) @ np.ones(3)
    return Geometry(origin, (spacing,) * 3, g.direction), (size, size, size)


@pytest.mark.parametrize("use_shape", [True, False])
def test_body_net_equals_the_network(use_shape):
    torch.manual_seed(3)
    names = ("a", "b", "sex_male")
    spec = ModelSpec(width=32, depth=3, frequencies=4, use_shape=use_shape, code_names=names,
                     code_mean=(0.5, 0.2, 0.5), code_std=(0.1, 0.3, 0.5), centre_mm=(10.0, -20.0, 30.0), scale_mm=400.0)
    net = TissueNet(spec)
    if net.film is not None:  # the FiLM layers start at the identity: give them real modulations
        for lin in net.film:
            torch.nn.init.normal_(lin.weight, std=0.3)
            torch.nn.init.normal_(lin.bias, std=0.3)
    net.eval()
    code = np.array([0.6, -0.1, 1.0])
    pts = np.random.default_rng(0).uniform(-500, 500, (5000, 3))
    ref = net.probabilities(pts, code if use_shape else None)
    got = BodyNet(net, code if use_shape else None).probabilities(pts, batch=1024)
    assert got.dtype == np.float32 and got.shape == ref.shape
    assert np.abs(got - ref).max() < 1e-5
    assert np.array_equal(got.argmax(1), ref.argmax(1))


@pytest.mark.parametrize("shape,rep", [((5, 7, 6, 9), (2, 2, 2)), ((3, 8, 5, 4), (1, 2, 2)), ((6, 5, 7), (2, 1, 2)),
                                       ((2, 3, 2), (1, 1, 1))])
def test_upsample_equals_repeat(shape, rep):
    src_shape = shape[:-3] + tuple(-(-n // r) for n, r in zip(shape[-3:], rep))
    src = np.random.default_rng(1).random(src_shape).astype(np.float32)
    ref = src
    for ax in range(3):
        ref = np.repeat(ref, rep[ax], axis=ref.ndim - 3 + ax)
    ref = ref[..., :shape[-3], :shape[-2], :shape[-1]]
    big = np.full(shape[:-3] + tuple(n + 2 for n in shape[-3:]), -1.0, np.float32)
    dst = big[..., 1:-1, 1:-1, 1:-1]  # a strided view, like the output block of a larger grid
    _upsample(src, dst, np.array(rep))
    assert np.array_equal(dst, ref)
    assert np.all(big[..., 0, :, :] == -1.0) and np.all(big[..., :, :, -1] == -1.0)  # nothing written outside


def test_level_function_from_the_two_largest_is_identical():
    rng = np.random.default_rng(2)
    p = rng.random((5, 6, 7, 8)).astype(np.float32)
    p[:, 0, 0, 0] = [0.3, 0.3, 0.2, 0.1, 0.1]  # a tie for the largest
    p[:, 1, 1, 1] = [1.0, 0.0, 0.0, 0.0, 0.0]
    top = _top_two(p)
    for k in range(1, 5):
        ref = level_function(p, k)
        assert np.array_equal(level_function(p, k, top), ref)
        buf = np.empty(p.shape[1:], np.float32)
        assert np.array_equal(level_function(p, k, top, buf), ref)
    assert level_function(p, 1, top)[0, 0, 0] == 0.5


@pytest.mark.parametrize("kind,median_mm,p99_mm,max_mm", [("template", 0.3, 1.5, 5.0), ("anny-rest", 0.05, 0.5, 4.0)])
def test_lattice_map_agrees_with_the_exact_map(phantom, kind, median_mm, p99_mm, max_mm):
    """Every voxel of a 2 mm block across the skin within 8 mm of the body, mapped through
    an 8 mm lattice (interpolated where the lattice check passes) and exactly. Measured on
    this phantom: template median 0.13 / p99 1.0 / max 3.0 mm, anny-rest 0.0003 / 0.19 /
    2.1 mm (sampled over the whole body); the bounds are ~1.5-2x those."""
    fit = phantom.fit
    g, shape = _block(fit)
    kji = np.argwhere(np.ones(shape, bool))
    world = _kji_to_world(g, kji)
    ev = _Evaluator(None, None, None, g, np.zeros(3, np.int64), _surface(fit), np.asarray(fit.faces), 8.0)
    _, i = ev.tree.query(world)
    near = np.einsum("pc,pc->p", world - ev.surface[i], ev.normals[i]) <= 8.0
    assert near.mean() > 0.3
    cmap = canonical_map(fit, kind)
    lm = LatticeMap(cmap, g, (0, 0, 0), shape, (4, 4, 4))
    got = lm.to_canonical(kji[near])
    exact = cmap.to_canonical(world[near])
    err = np.linalg.norm(got - exact, axis=1)
    assert lm.interpolated_points > 0.5 * near.sum()  # most points are interpolated ...
    assert lm.exact_points < 0.5 * near.sum()  # ... and the exact map runs on fewer
    assert np.median(err) < median_mm and np.percentile(err, 99) < p99_mm and err.max() < max_mm
    # lattice nodes are exact
    on = ~(kji[near] % 4).any(1)
    assert on.any() and np.abs(got[on] - exact[on]).max() < 1e-9


def _reference(net, fit, geometry, shape, sex, coarse_mm=8.0, margin_mm=8.0):
    """The coarse-to-fine prediction written plainly: exact canonical map, the network as
    trained, np.repeat up-sampling, the arg-max of the final probabilities."""
    from intus.engine.hit.infer import _factors

    cmap = canonical_map(fit, net.spec.canonical)
    code = shape_code(fit, sex, net.spec.code_names)
    ev = _Evaluator(net, cmap, code, geometry, np.zeros(3, np.int64), _surface(fit), np.asarray(fit.faces),
                    margin_mm)
    f = _factors(np.asarray(geometry.spacing), coarse_mm)[::-1].copy()
    nodes = [np.arange(0, c, fa) for c, fa in zip(shape, f)]
    p = ev(np.stack(np.meshgrid(*nodes, indexing="ij"), -1).reshape(-1, 3)).T.reshape(5, *(len(n) for n in nodes))
    while f.max() > 1:
        nf = np.maximum(f // 2, 1)
        rep = f // nf
        size = tuple(len(np.arange(0, c, fa)) for c, fa in zip(shape, nf))
        um = _refine_mask(p.argmax(0).astype(np.uint8), rep, size)
        up = p
        for ax in range(3):
            up = np.repeat(up, rep[ax], axis=ax + 1)
        up = up[:, :size[0], :size[1], :size[2]].copy()
        um[tuple(slice(0, None, int(r)) for r in rep)] = False
        todo = np.argwhere(um)
        if len(todo):
            up[:, todo[:, 0], todo[:, 1], todo[:, 2]] = ev(todo * nf).T
        p, f = up, nf
    return p, ev.evaluated


@pytest.mark.parametrize("threads", [1, 2])
def test_2mm_prediction_equals_the_plain_algorithm(phantom, threads):
    net = load_model()  # the shipped weights
    fit = phantom.fit
    g, shape = _block(fit)
    ref_p, ref_n = _reference(net, fit, g, shape, phantom.sex)
    ref = ref_p.argmax(0)
    assert len(np.unique(ref)) >= 3  # E, SAT, LT at least: boundaries to refine
    exact = predict_tissues(net, fit, g, shape, sex=phantom.sex, lattice_mm=0, threads=threads)
    assert exact.info["evaluated_points"] == ref_n
    assert np.abs(exact.probabilities - ref_p).max() < 1e-4
    assert (exact.labels.array != ref).sum() <= 2  # float32 rounding of the folded weights only
    fast = predict_tissues(net, fit, g, shape, sex=phantom.sex, threads=threads)  # the 8 mm lattice map
    assert fast.info["lattice"]["interpolated_points"] > fast.info["lattice"]["exact_points"]
    lab = fast.labels.array
    assert (lab == ref).mean() > 0.99
    for k in np.unique(ref):
        if k and (ref == k).sum() >= 1000:  # Dice of a class of a few dozen voxels is noise
            a, b = lab == k, ref == k
            assert 2.0 * (a & b).sum() / (a.sum() + b.sum()) > 0.98, k
    # the meshes: one per class present, inside the block
    assert set(exact.meshes) == {n for k, n in enumerate(("E", "BT", "LT", "SAT", "IMVAT")) if k and (ref == k).any()}
