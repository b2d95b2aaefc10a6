"""The landmark builder is deterministic: the same picks for any torch thread count and under
rounding-level changes of the template."""
from __future__ import annotations

import numpy as np
import torch

from intus.engine.skeleton.landmarks import TIE_MM, _best, _build, _ranked, anny_landmarks, build_anny_landmarks


def _picks(lms):
    return [(lm.name, lm.vertices) for lm in lms.landmarks]


def test_build_is_the_same_at_one_and_two_torch_threads(anny):
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = build_anny_landmarks(anny)
        assert torch.get_num_threads() == 1  # the builder restores the caller's setting
        torch.set_num_threads(2)
        two = build_anny_landmarks(anny)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(old)
    assert _picks(one) == _picks(two)
    for a, b in zip(one.landmarks, two.landmarks):
        assert a.weights == b.weights, a.name
    # stored canonically: vertices ascending, and the shipped file is in that form
    assert all(list(lm.vertices) == sorted(lm.vertices) for lm in one.landmarks)
    assert _picks(anny_landmarks()) == _picks(one)


def test_picks_survive_float32_rounding_of_the_template(anny):
    with torch.no_grad():
        out = anny(anny.default_shape(), anny.zero_pose())
    v = out.vertices[0].double().numpy()
    jt = out.joints[0].double().numpy()
    names = list(anny.joint_names)
    args = (np.asarray(anny.faces), np.asarray(anny.part_labels), anny.skinning_weights.numpy(), names, anny.name)
    ref = _build(v, args[0], {n: jt[i] for i, n in enumerate(names)}, *args[1:])
    rng = np.random.default_rng(0)  # about the float32 rounding of template coordinates (1e-4 mm)
    vp = v + rng.normal(scale=1e-4, size=v.shape)
    moved = _build(vp, args[0], {n: jt[i] for i, n in enumerate(names)}, *args[1:])
    assert _picks(moved) == _picks(ref)
    for a, b in zip(ref.landmarks, moved.landmarks):
        np.testing.assert_allclose(a.weights, b.weights, atol=1e-4)


def test_near_ties_rank_by_index():
    score = np.array([1.0, 3.0, 3.0 + 0.1 * TIE_MM, 2.0, 3.0 - 0.2 * TIE_MM])
    keys = np.array([40, 30, 20, 10, 5])
    assert _best(score, keys) == 4  # three tied maxima: the smallest key wins
    assert _best(score, np.arange(5)) == 1
    assert _best(np.array([1.0, 2.0]), np.array([0, 1])) == 1  # a real difference decides
    order = _ranked(np.array([2.0, 1.0, 1.0 + 0.1 * TIE_MM, 0.5]), np.array([3, 9, 1, 7]))
    assert list(order) == [3, 2, 1, 0]
