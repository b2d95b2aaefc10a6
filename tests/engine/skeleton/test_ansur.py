"""ANSUR II bodies for the skeleton: the exact body fit to outside measurements, torso tapes on
vertices, bony heights."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from intus.engine.body.measure import band_tape
from intus.engine.skeleton.ansur import (INPUTS, LOCAL, TOLERANCE, body_measurements, fit_body, fit_model,
                                         phenotype, surrogate)
from intus.engine.skeleton.landmarks import anny_landmarks
from intus.engine.skeleton.learned import torso_tapes
from intus.engine.skeleton.placement import place_skeleton
from intus.engine.skeleton.shape import HEIGHTS, bony_heights_mm


@pytest.fixture(scope="module")
def model():
    torch.set_num_threads(min(2, torch.get_num_threads()))
    return fit_model()


@pytest.mark.parametrize("sex, x, local", [("F", [0.6, 0.3, 0.7, 0.4], [0.3, -0.4, 0.5, 0.4, 0.3, -0.2]),
                                           ("M", [0.4, 0.7, 0.3, 0.6], [-0.5, 0.4, -0.3, 0.5, 0.6, 0.3])])
def test_body_fit_reaches_the_measurements_of_a_known_body(model, tmp_path, sex, x, local):
    """A body with local girth changes (torso and limbs: the limbs change the mass, not the
    torso girths) the surrogate (phenotype only) cannot reproduce: the exact steps bring every
    measurement within tolerance of the known body's."""
    assert len(local) == len(LOCAL)
    phen = {**phenotype(sex, x), **dict(zip(LOCAL, local))}
    target = body_measurements(model, phen, surface=False)[0]
    sur = surrogate(model, sex, 24, 1, tmp_path, degree=2)
    fit = fit_body(model, sur, sex, target, max_evaluations=12)
    tol = np.array([TOLERANCE[k] for k in INPUTS])
    start = np.abs(fit.start_residual)
    assert np.any(start > 3 * tol)  # the surrogate start misses: a real test of the steps
    assert fit.converged and np.all(np.abs(fit.residual) <= tol)
    assert fit.vertices.shape == (anny_landmarks().n_vertices, 3)
    # the fitted body carries the measurements it reports
    again = body_measurements(model, fit.phenotype(sex), surface=False)[0]
    np.testing.assert_allclose([again[k] for k in INPUTS], [fit.measurements[k] for k in INPUTS], atol=1e-6)


def test_body_fit_with_the_arm_reaches_a_known_bodys_outseam(tmp_path):
    """``arm=True``: a body whose arms were lengthened (Anny's arm-length changes) and whose
    girths were changed is recovered to the six measurements, the sleeve outseam (the skin
    polyline acromion -> lateral epicondyle -> radial styloid) among them; the arm-length
    changes are what lengthens the arm, not the stature."""
    from intus.engine.skeleton.ansur import ARM_INPUTS, ARM_LOCAL, arm_polyline_mm, skin_arm_mm

    arm_model = fit_model(arm=True)
    phen = {**phenotype("M", [0.5, 0.4, 0.5, 0.5]), **dict(zip(LOCAL, [0.2, -0.2, 0.1, 0.3, 0.2, 0.1])),
            **dict(zip(ARM_LOCAL, [0.6, 0.5]))}
    target, verts, _ = body_measurements(arm_model, phen, arm=True)
    assert target["sleeveoutseam"] == pytest.approx(skin_arm_mm(verts))
    assert arm_polyline_mm(anny_landmarks().as_dict(verts)) == pytest.approx(target["sleeveoutseam"])
    plain = body_measurements(arm_model, {k: v for k, v in phen.items() if k not in ARM_LOCAL}, arm=True)[0]
    assert target["sleeveoutseam"] - plain["sleeveoutseam"] > 50.0  # the changes lengthen the arm...
    assert abs(target["stature"] - plain["stature"]) < 1.0  # ...and nothing else of these
    sur = surrogate(arm_model, "M", 24, 1, tmp_path, degree=2)
    fit = fit_body(arm_model, sur, "M", target, max_evaluations=16, arm=True)
    tol = np.array([TOLERANCE[k] for k in ARM_INPUTS])
    assert abs(fit.start_residual[-1]) > 30.0  # the surrogate start has the phenotype's arm
    assert fit.converged and np.all(np.abs(fit.residual) <= tol), fit.residual
    assert fit.local.shape == (len(LOCAL) + len(ARM_LOCAL),) and np.all(fit.local[-2:] > 0.2)
    again = body_measurements(arm_model, fit.phenotype("M"), surface=False, arm=True)[0]
    assert again["sleeveoutseam"] == pytest.approx(fit.measurements["sleeveoutseam"], abs=1e-6)


def test_band_tape_of_a_cylinder_is_its_circumference():
    t = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    ring = lambda z, r, x0=0.0: np.c_[x0 + r * np.cos(t), r * np.sin(t), np.full_like(t, z)]  # noqa: E731
    v = np.vstack([ring(z, 150.0) for z in np.arange(0, 400, 5.0)]
                  + [ring(z, 40.0, 300.0) for z in np.arange(0, 400, 5.0)])  # an "arm" beside it
    assert band_tape(v, 200.0, (0, 0, 0), 200.0) == pytest.approx(2 * np.pi * 150.0, rel=1e-3)
    assert band_tape(v, 200.0, (0, 0, 0), 400.0) > 2 * np.pi * 150.0 + 200.0  # the arm let in
    assert band_tape(v, 900.0, (0, 0, 0), 200.0) == 0.0


def test_torso_tapes_and_bony_heights_of_a_body(model):
    lms = anny_landmarks()
    with torch.no_grad():
        out = model(model.shape_from_dict(phenotype("M", [0.5, 0.5, 0.5, 0.5])), model.zero_pose())
    v = out.vertices[0].double().numpy()
    meas = body_measurements(model, phenotype("M", [0.5, 0.5, 0.5, 0.5]), surface=False)[0]
    chest, *waist, butt = torso_tapes(v, lms.as_dict(v))
    # vertex-band tapes follow the mesh girths (sections) of the same body
    assert chest == pytest.approx(meas["chestcircumference"], rel=0.08)
    assert butt == pytest.approx(meas["buttockcircumference"], rel=0.08)
    assert all(500.0 < w < 1.2 * chest for w in waist)
    sk = place_skeleton(v, lms, skeleton="rules")
    h = bony_heights_mm(sk, float(v[:, 2].min()))
    assert set(h) == set(HEIGHTS)
    order = ["acromialheight", "iliocristaleheight", "trochanterionheight", "lateralfemoralepicondyleheight",
             "lateralmalleolusheight"]
    assert all(h[a] > h[b] + 30.0 for a, b in zip(order, order[1:]))
    assert 0.0 < h["lateralmalleolusheight"] < 150.0 and h["acromialheight"] < meas["stature"]
