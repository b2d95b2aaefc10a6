"""The learned skeleton: shape vector, per-subject fit, training on ANSUR II, default placement."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from intus.engine.errors import InputError
from intus.engine.skeleton.landmarks import anny_landmarks
from intus.engine.skeleton.learned import (CORE, FEATURES, N_LOG, SHIFT_BOUNDS_MM, SHIFT_UNIT_MM, TARGETS, VECTOR,
                                           LearnedSkeleton, apply_vector, body_features, fit_vector, learned_model,
                                           learned_skeleton, measurements)
from intus.engine.skeleton.shape import SHIFTS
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


@pytest.mark.parametrize("v0", [[0.05, -0.08, 0.1, 0.2, -0.05, 0.07, -0.3, -0.12, 0.4, 0.1],
                                [-0.1, 0.12, -0.04, 0.28, 0.09, -0.12, 0.25, 0.1, -0.3, -0.2]])
def test_vector_fit_recovers_a_known_vector_from_its_own_measurements(body, v0):
    """Lengths, breadths and the four height shifts (the six bony heights above the floor)
    recovered from the 12 measurements of the skeleton they made."""
    _, rules = body
    v0 = np.array(v0)
    assert rules.floor_mm is not None
    target = measurements(apply_vector(rules, v0))
    assert target.shape == (len(TARGETS),) and np.all(np.isfinite(target))
    change = target - measurements(rules)
    assert np.abs(change).max() > 10.0 and np.abs(change[N_LOG:]).max() > 20.0  # a real change, heights too
    fit = fit_vector(rules, target)
    assert fit.converged and fit.iterations < 30
    # the prior (s.d. 0.25) biases the solution by about (1/0.25^2) / (100..400 mm)^2 ~ 1e-4..2e-3
    np.testing.assert_allclose(fit.v[:N_LOG], v0[:N_LOG], atol=5e-4)
    np.testing.assert_allclose(fit.v[N_LOG:] * SHIFT_UNIT_MM, v0[N_LOG:] * SHIFT_UNIT_MM, atol=0.3)  # mm
    assert np.abs(fit.residual_mm).max() < 0.1


def test_vector_fit_holds_components_and_fits_the_others(body):
    """A held shift stays at its value; the lengths and breadths (which no shift changes) are
    still recovered, and the heights the held shift cannot reach are left as residuals."""
    _, rules = body
    v0 = np.array([0.05, -0.08, 0.1, 0.2, -0.05, 0.07, -0.1, 0.12, 0.1, 0.1])
    target = measurements(apply_vector(rules, v0))
    knee = N_LOG + SHIFTS.index("knee")
    fit = fit_vector(rules, target, hold={knee: 0.05})
    assert fit.converged and fit.v[knee] == 0.05
    np.testing.assert_allclose(fit.v[:N_LOG], v0[:N_LOG], atol=1e-2)
    # 7 mm of the knee's 12 are missing above the knee: the fit spreads them over the leg's
    # lengths and heights (each a few mm) instead of leaving them on one; the arm and the
    # breadths, which the knee does not touch, are recovered
    assert np.abs(fit.residual_mm[2:N_LOG]).max() < 0.05
    legs = [TARGETS.index(k) for k in ("femur", "tibia", "lateralfemoralepicondyleheight", "trochanterionheight")]
    assert np.all(np.abs(fit.residual_mm[legs]) > 0.5) and np.abs(fit.residual_mm).max() < 5.0
    free = fit_vector(rules, target)
    assert np.abs(free.residual_mm).max() < 0.1 and abs(free.v[knee] - 0.12) < 0.01


def test_vector_changes_the_skeleton_measurements_by_its_factors(body):
    _, rules = body
    v = np.array([0.1, -0.05, 0.0, 0.15, 0.05, -0.08, 0.0, 0.0, 0.0, 0.0])
    m0, m1 = measurements(rules), measurements(apply_vector(rules, v))
    # the forearm's stretch moves the radiale: the humerus changes a little too
    np.testing.assert_allclose(m1[:N_LOG] / m0[:N_LOG], np.exp(v[:N_LOG]), atol=0.02)
    # the legs' change keeps the feet: the malleolus stays, the tibiale and trochanterion follow the lengths
    h0, h1 = dict(zip(TARGETS, m0)), dict(zip(TARGETS, m1))
    # (the malleolus tip lies ~20 mm beyond the ankle centre along the tibia: -5 % moves it ~1 mm)
    assert h1["lateralmalleolusheight"] == pytest.approx(h0["lateralmalleolusheight"], abs=2.0)
    assert h1["tibialheight"] - h1["lateralmalleolusheight"] == pytest.approx(h1["tibia"], abs=1e-6)
    assert h1["trochanterionheight"] - h1["lateralfemoralepicondyleheight"] == pytest.approx(h1["femur"], abs=1e-6)
    # each shift moves its heights by its millimetres (the thorax, and so the acromion, stays otherwise)
    for k, moved in ((6, "lateralmalleolusheight"), (7, "lateralfemoralepicondyleheight"), (8, "iliocristaleheight"),
                     (9, "acromialheight")):
        e = np.zeros(len(VECTOR))
        e[k] = 0.2
        sk = apply_vector(rules, e)
        h = dict(zip(TARGETS, measurements(sk)))
        assert h[moved] - h0[moved] == pytest.approx(0.2 * SHIFT_UNIT_MM, abs=1.0), (k, moved)
        assert h["acromialheight"] - h0["acromialheight"] == pytest.approx(20.0 if k == 9 else 0.0, abs=1.0)
        np.testing.assert_allclose(measurements(sk)[:N_LOG], m0[:N_LOG], atol=0.5)  # lengths kept
        # the feet stay on the floor: the lowest bone vertex where the rules had it
        low = min(float(m.vertices[:, 2].min()) for m in sk.bone_meshes())
        assert low == pytest.approx(min(float(m.vertices[:, 2].min()) for m in rules.bone_meshes()), abs=3.0)
    with pytest.raises(InputError):
        apply_vector(rules, np.zeros(5))


def test_default_placement_is_the_shipped_learned_model(anny, body):
    v, rules = body
    lms = anny_landmarks()
    sk = place_skeleton(v, lms)
    assert sk.placement == "learned" and rules.placement == "rules" and sk.shape_vector.shape == (len(VECTOR),)
    x = body_features(v, lms.as_dict(v), rules)
    assert x.shape == (len(FEATURES),) and np.all(np.isfinite(x))
    predicted = learned_model().predict(x)
    assert predicted.shape == (len(TARGETS),)
    n = N_LOG
    lo, hi = (np.array([SHIFT_BOUNDS_MM[k][i] for k in SHIFTS]) / SHIFT_UNIT_MM for i in (0, 1))
    assert np.all((sk.shape_vector[n:] >= lo - 1e-12) & (sk.shape_vector[n:] <= hi + 1e-12))  # within the bounds
    np.testing.assert_allclose(measurements(sk), measurements(apply_vector(rules, sk.shape_vector)))
    # the placement is the vector fitted to the predicted measurements, clipped in the training
    # vectors' PCA basis
    mdl = learned_model()
    fit = fit_vector(rules, predicted)
    assert fit.converged
    free = mdl.clip(fit.v)
    # "learned-heights" applies the whole clipped vector, "learned-lengths" its lengths and breadths only
    hk = place_skeleton(v, lms, skeleton="learned-heights")
    lk = place_skeleton(v, lms, skeleton="learned-lengths")
    assert hk.placement == "learned-heights" and lk.placement == "learned-lengths"
    np.testing.assert_allclose(hk.shape_vector, free, atol=1e-3)
    np.testing.assert_allclose(lk.shape_vector[:n], free[:n], atol=1e-3)
    assert np.all(lk.shape_vector[n:] == 0.0)
    np.testing.assert_allclose(measurements(hk)[:n], measurements(lk)[:n], atol=0.5)
    assert np.abs(measurements(hk)[n:] - measurements(lk)[n:]).max() > 5.0
    # within the bounds the default is the free vector; a shift beyond its bound sits at the bound
    inside = (free[n:] >= lo) & (free[n:] <= hi)
    if inside.all():
        np.testing.assert_allclose(sk.shape_vector, free, atol=1e-3)
    else:
        np.testing.assert_allclose(sk.shape_vector[n:][~inside], np.clip(free[n:], lo, hi)[~inside])
    # tight bounds (a model-free check of the mechanism): every shift held, the lengths unchanged
    from intus.engine.skeleton import learned as learned_mod

    saved = dict(SHIFT_BOUNDS_MM)
    try:
        learned_mod.SHIFT_BOUNDS_MM.update({k: (-0.5, 0.5) for k in SHIFTS})
        tight = learned_skeleton(rules, v, lms.as_dict(v), mdl)
    finally:
        learned_mod.SHIFT_BOUNDS_MM.update(saved)
    assert np.all(np.abs(tight.shape_vector[n:]) <= 0.5 / SHIFT_UNIT_MM + 1e-12)
    assert np.abs(free[n:]).max() * SHIFT_UNIT_MM > 0.5  # so the bounds did bite
    # the arm and the breadths as without shifts; the leg lengths take up some of the heights
    np.testing.assert_allclose(measurements(tight)[2:n], measurements(lk)[2:n], atol=0.5)
    np.testing.assert_allclose(measurements(tight)[:2], measurements(lk)[:2], atol=8.0)
    # the rules leave the forearm ~60 mm short of ANSUR's (README): the learned model lengthens it
    assert measurements(sk)[3] > measurements(rules)[3] + 20.0
    # the bones follow the skeleton's tree: same meshes, posed where the stretched bones are
    assert len(sk.bone_meshes()) == len(rules.bone_meshes())
    with pytest.raises(InputError):
        place_skeleton(v, lms, skeleton="guess")


def test_the_model_reads_the_bodys_measurements_and_falls_back_to_the_surface(anny, body):
    """The shipped model's core features are the body's own measurements and sex; a body
    without them is predicted from its surface alone (the surface model), and build_rig
    supplies them from the body model."""
    from intus.engine.skeleton.learned import body_measurements, core_features

    v, rules = body
    lms = anny_landmarks()
    shape = anny.shape_from_dict({"gender": 0.8, "height": 0.6, "weight": 0.4, "muscle": 0.5, "age": 0.8})
    meas = body_measurements(anny, shape)
    assert meas["female"] == pytest.approx(0.8)
    assert meas["stature"] == pytest.approx(float(np.ptp(v[:, 2])), rel=0.01)
    assert 30.0 < meas["weightkg"] < 150.0 and 500.0 < meas["waistcircumference"] < 1500.0
    from intus.engine.skeleton.ansur import arm_polyline_mm
    from intus.engine.skeleton.learned import CORE_ARM

    mdl = learned_model()
    assert mdl.features[:mdl.n_core] in (CORE, CORE_ARM)
    meas = {**meas, "sleeveoutseam": arm_polyline_mm(lms.as_dict(v))}  # what build_rig's placement adds
    x = body_features(v, lms.as_dict(v), rules)
    np.testing.assert_allclose(mdl.predict(x), mdl.surface.predict(x))
    heavier = mdl.predict(x, {**meas, "weightkg": meas["weightkg"] + 15.0})
    assert np.abs(heavier - mdl.predict(x, meas)).max() > 0.5  # the body's weight is read
    with pytest.raises(InputError):
        core_features({k: meas[k] for k in ("stature", "weightkg")})
    # a model trained on bodies fitted to the sleeve outseam too reads it as a core feature
    row = core_features(meas, CORE_ARM)
    assert len(row) == len(CORE_ARM) == len(CORE) + 2 and row[len(CORE) // 2] == pytest.approx(meas["sleeveoutseam"])
    with pytest.raises(InputError):
        core_features({k: x for k, x in meas.items() if k != "sleeveoutseam"}, CORE_ARM)


def test_clipping_keeps_vectors_inside_the_shape_space_and_moves_the_others_to_its_edge():
    mdl = learned_model()
    inside = mdl.v_mean + 0.5 * mdl.z_sd[0] * mdl.basis[0]
    np.testing.assert_allclose(mdl.clip(inside), inside, atol=1e-12)
    far = mdl.v_mean + 10.0 * mdl.z_sd[0] * mdl.basis[0] - 0.2 * mdl.z_sd[1] * mdl.basis[1]
    z = (mdl.clip(far) - mdl.v_mean) @ mdl.basis.T
    assert z[0] == pytest.approx(3.0 * mdl.z_sd[0]) and z[1] == pytest.approx(-0.2 * mdl.z_sd[1])


def test_trained_regressor_beats_the_rules_in_cross_validation(tmp_path, anny):
    """CI's tiny training run: the pipeline end to end (body fits, skeleton fits, PCA, ridge,
    cross-validation, files), and the learned skeleton's cross-validated error below the rule
    placement's on the same subjects -- both computed here."""
    m = train_skeleton(out=tmp_path, subjects=12, samples=16, degree=2, folds=3, seed=1, model=anny)
    assert m["subjects"] == 12 and m["men"] + m["women"] == 12
    qs = m["quantities"]
    cv, rules = (np.array([m[k][q] for q in qs]) for k in ("cv_mae_mm", "rules_mae_mm"))
    assert cv.mean() < 0.7 * rules.mean(), (cv, rules)
    # and on most quantities the rules get systematically wrong (|mean error| > 10 mm: forearm,
    # humerus, bony heights, ...), which is what a dozen subjects can teach (not on all: on 8
    # training subjects one short man whose femur is 90 mm longer than the rules' costs the femur)
    biased = [i for i, q in enumerate(qs) if abs(m["rules_bias_mm"][q]) > 10.0]
    better = [i for i in biased if cv[i] < rules[i]]
    assert len(biased) >= 6 and len(better) >= 0.75 * len(biased), (qs, cv, rules)
    assert {"tibialheight", "iliocristaleheight"} <= {qs[i] for i in better}  # the heights are learned too
    assert m["vector_fit_max_residual_mm"] < 0.5
    mdl = LearnedSkeleton.load(tmp_path / "learned_skeleton.npz")
    np.testing.assert_allclose(mdl.alpha, [m["alpha"][k] for k in TARGETS])
    assert mdl.basis.shape[1] == len(VECTOR) and mdl.coef.shape == (len(CORE) + len(FEATURES), len(TARGETS))
    assert mdl.surface is not None and mdl.surface.coef.shape == (len(FEATURES), len(TARGETS))
    # with the body's measurements and without: both models predict, from the same surface
    m_core, m_surf = (np.array([m[k][q] for q in qs]) for k in ("cv_mae_mm", "cv_surface_only_mae_mm"))
    assert np.all(np.isfinite(m_core)) and np.all(np.isfinite(m_surf))
    saved = json.loads((tmp_path / "learned_skeleton.json").read_text())
    assert saved["cv_mae_mm"] == pytest.approx(m["cv_mae_mm"])
    card = (tmp_path / "MODEL_CARD.md").read_text()
    assert "even subject ids" in card and "17-58" in card


def test_training_with_the_arm_gives_a_model_that_reads_the_bodys_outseam(tmp_path, anny, body):
    """``arm=True``: bodies fitted to the sleeve outseam too, a model whose core features are
    CORE_ARM; placed with it, the body's outseam is read (a longer one changes the arm bones;
    eight plain-Anny subjects, whose fit cannot lengthen the arm, teach little more than that)."""
    from intus.engine.skeleton.ansur import arm_polyline_mm
    from intus.engine.skeleton.learned import CORE_ARM, body_measurements

    m = train_skeleton(out=tmp_path, subjects=8, samples=16, degree=2, folds=2, seed=2, model=anny, arm=True)
    assert m["body_fit_inputs"][-1] == "sleeveoutseam" and m["core_features"] == list(CORE_ARM)
    mdl = LearnedSkeleton.load(tmp_path / "learned_skeleton.npz")
    assert mdl.features[:mdl.n_core] == CORE_ARM
    assert "sleeve outseam" in (tmp_path / "MODEL_CARD.md").read_text()
    v, rules = body
    lms = anny_landmarks()
    meas = body_measurements(anny, anny.shape_from_dict({"gender": 0.8, "height": 0.6, "weight": 0.4,
                                                         "muscle": 0.5, "age": 0.8}))
    arm = arm_polyline_mm(lms.as_dict(v))
    sk = learned_skeleton(rules, v, lms.as_dict(v), mdl, body=meas)  # the outseam from the skin landmarks
    same = learned_skeleton(rules, v, lms.as_dict(v), mdl, body={**meas, "sleeveoutseam": arm})
    np.testing.assert_allclose(sk.shape_vector, same.shape_vector)
    longer = learned_skeleton(rules, v, lms.as_dict(v), mdl, body={**meas, "sleeveoutseam": arm + 40.0})
    up = measurements(longer)[2:4] - measurements(sk)[2:4]  # humerus, forearm
    assert np.abs(up).sum() > 0.5, up


def test_training_chunk_returns_plain_arrays_and_reuses_cached_body_fits(tmp_path):
    """The worker's share of the training set comes back as NPZ bytes (read without pickle);
    a second run reads each subject's body fit from the cache (one Anny evaluation instead of
    a fit) and gives the same pairs."""
    import io
    import time

    from intus.engine.skeleton.ansur import load_ansur, split
    from intus.engine.skeleton.learned_training import TrainingSet, _training_chunk, body_cache_dir

    train, _ = split(load_ansur())
    rows = [train[0], next(r for r in train if r["sex"] != train[0]["sex"])]
    bodies = body_cache_dir(tmp_path, 16, 2, 0)
    job = (rows, 16, 2, 0, tmp_path, 1, bodies, False, False)
    blob = _training_chunk(job)
    assert isinstance(blob, bytes)
    with np.load(io.BytesIO(blob), allow_pickle=False) as z:  # plain arrays: no object arrays anywhere
        assert set(z.files) == set(TrainingSet.FIELDS) and all(z[f].dtype != object for f in z.files)
    ts = TrainingSet.from_bytes(blob)
    assert list(ts.ids) == [r["id"] for r in rows] and list(ts.sex) == [r["sex"] for r in rows]
    assert ts.x.shape == (2, len(FEATURES)) and ts.v.shape == (2, len(VECTOR))
    assert np.abs(ts.m_fit - ts.truth).max() < 0.5  # the 12 targets met by the fitted vectors
    assert sorted(f.name for f in bodies.iterdir()) == sorted(f"{r['id']}_{r['sex']}.npz" for r in rows)
    t0 = time.perf_counter()
    again = TrainingSet.from_bytes(_training_chunk(job))
    assert time.perf_counter() - t0 < 60.0
    for f in TrainingSet.FIELDS:
        np.testing.assert_array_equal(getattr(again, f), getattr(ts, f))
