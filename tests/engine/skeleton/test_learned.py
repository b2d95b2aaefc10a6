"""The learned skeleton: shape vector, per-subject fit, training on ANSUR II, default placement."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from intus.engine.errors import InputError
from intus.engine.skeleton.landmarks import anny_landmarks
from intus.engine.skeleton.learned import (FEATURES, VECTOR, LearnedSkeleton, apply_vector, body_features,
                                           fit_vector, learned_model, measurements)
from intus.engine.skeleton.learned_training import train_skeleton
from intus.engine.skeleton.placement import place_skeleton


def _rest(anny, shape):
    with torch.no_grad():
        out = anny(anny.shape_from_dict(shape), anny.zero_pose())
    return out.vertices[0].double().numpy()


@pytest.fixture(scope="module")
def body(anny):
    v = _rest(anny, {"gender": 0.8, "height": 0.6, "weight": 0.4, "muscle": 0.5, "age": 0.8})
    return v, place_skeleton(v, anny_landmarks(), skeleton="rules")


@pytest.mark.parametrize("v0", [[0.05, -0.08, 0.1, 0.2, -0.05, 0.07], [-0.1, 0.12, -0.04, 0.28, 0.09, -0.12]])
def test_vector_fit_recovers_a_known_vector_from_its_own_measurements(body, v0):
    _, rules = body
    v0 = np.array(v0)
    target = measurements(apply_vector(rules, v0))
    assert np.abs(target - measurements(rules)).max() > 10.0  # a real change, not the prior's zero
    fit = fit_vector(rules, target)
    assert fit.converged and fit.iterations < 30
    # the prior (s.d. 0.25) biases the solution by about (1/0.25^2) / (400 mm)^2 ~ 1e-4
    np.testing.assert_allclose(fit.v, v0, atol=5e-4)
    assert np.abs(fit.residual_mm).max() < 0.1


def test_vector_changes_the_skeleton_measurements_by_its_factors(body):
    _, rules = body
    v = np.array([0.1, -0.05, 0.0, 0.15, 0.05, -0.08])
    m0, m1 = measurements(rules), measurements(apply_vector(rules, v))
    # the forearm's stretch moves the radiale: the humerus changes a little too
    np.testing.assert_allclose(m1 / m0, np.exp(v), atol=0.02)
    with pytest.raises(InputError):
        apply_vector(rules, np.zeros(5))


def test_default_placement_is_the_shipped_learned_model(anny, body):
    v, rules = body
    lms = anny_landmarks()
    sk = place_skeleton(v, lms)
    assert sk.placement == "learned" and rules.placement == "rules" and sk.shape_vector.shape == (len(VECTOR),)
    x = body_features(v, lms.as_dict(v), rules)
    assert x.shape == (len(FEATURES),) and np.all(np.isfinite(x))
    np.testing.assert_allclose(sk.shape_vector, learned_model().predict(x))
    np.testing.assert_allclose(measurements(sk), measurements(apply_vector(rules, sk.shape_vector)))
    # the rules leave the forearm ~60 mm short of ANSUR's (README): the learned model lengthens it
    assert measurements(sk)[3] > measurements(rules)[3] + 20.0
    # the bones follow the skeleton's tree: same meshes, posed where the stretched bones are
    assert len(sk.bone_meshes()) == len(rules.bone_meshes())
    with pytest.raises(InputError):
        place_skeleton(v, lms, skeleton="guess")


def test_trained_regressor_beats_the_rules_in_cross_validation(tmp_path, anny):
    """CI's tiny training run: the pipeline end to end (body fits, skeleton fits, PCA, ridge,
    cross-validation, files), and the learned skeleton's cross-validated error below the rule
    placement's on the same subjects -- both computed here."""
    m = train_skeleton(out=tmp_path, subjects=12, samples=16, degree=2, folds=3, seed=1, model=anny)
    assert m["subjects"] == 12 and m["men"] + m["women"] == 12
    qs = m["quantities"]
    cv, rules = (np.array([m[k][q] for q in qs]) for k in ("cv_mae_mm", "rules_mae_mm"))
    assert cv.mean() < rules.mean(), (cv, rules)
    # and on every quantity the rules get systematically wrong (|mean error| > 10 mm: forearm,
    # humerus, breadths, ...), which is what a dozen subjects can teach
    biased = [i for i, q in enumerate(qs) if abs(m["rules_bias_mm"][q]) > 10.0]
    assert len(biased) >= 3 and np.all(cv[biased] < rules[biased]), (qs, cv, rules)
    assert m["vector_fit_max_residual_mm"] < 0.5
    mdl = LearnedSkeleton.load(tmp_path / "learned_skeleton.npz")
    np.testing.assert_allclose(mdl.alpha, [m["alpha"][q] for q in qs])
    assert mdl.basis.shape[1] == len(VECTOR)
    saved = json.loads((tmp_path / "learned_skeleton.json").read_text())
    assert saved["cv_mae_mm"] == pytest.approx(m["cv_mae_mm"])
    card = (tmp_path / "MODEL_CARD.md").read_text()
    assert "even subject ids" in card and "17-58" in card
