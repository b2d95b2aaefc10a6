"""The skel predictor's pinned-shoulder refit (what the OSSO chain uses) and the rig fit's
held coordinates, on an Anny body with the arms raised away from the trunk in the coronal
plane (the pose of a DXA subject whose arms lie away from the body)."""
from __future__ import annotations

import numpy as np
import pytest

from intus.engine.errors import InputError
from intus.engine.skeleton.fit import COORDS, fit_to_mesh
from intus.plugins.skel import SkelPredictor
from intus.plugins.skel.predictor import PINNED_AT_REST

from .conftest import BODY_SHAPE as SHAPE

SCAPULA = [c for c in COORDS if c.startswith("scapula_")]


@pytest.fixture(scope="module")
def abducted(anny):
    """Anny of :data:`SHAPE` with both upper arms 35 degrees further from the trunk (about
    the A-P axis) and the elbows a little bent: vertices (N, 3) LPS mm."""
    import torch

    pose = torch.zeros(1, anny.num_joints, 3)
    for side, sign in (("L", 1.0), ("R", -1.0)):
        pose[0, anny.joint_index(f"upperarm01.{side}"), 1] = sign * 0.6
        pose[0, anny.joint_index(f"lowerarm01.{side}"), 0] = 0.3
    with torch.no_grad():
        out = anny(anny.shape_from_dict(SHAPE), pose, translation_mm=torch.tensor([[0.0, 0.0, 900.0]]))
    return out.vertices[0].double().numpy()


@pytest.fixture(scope="module")
def fits(abducted):
    body = {"model": "anny", "shape": SHAPE, "vertices": abducted}
    plain = SkelPredictor().predict({"fitted_body": body})
    pred = SkelPredictor(pin_shoulders=True)
    pinned = pred.predict({"fitted_body": body})
    return plain, pinned, pred


def test_the_pinned_refit_pulls_the_glenohumeral_centres_to_the_rest_scapulae_and_keeps_the_arms(fits):
    plain, pinned, pred = fits
    rig = next(iter(pred._rigs.values()))
    # where the rest scapulae put the glenohumeral centres on the plain fit's trunk (the
    # refit's joint targets): the refit comes much closer (measured 20 -> 12 mm, and
    # 36 -> 17 mm with the learned skeleton of c6e92f7; the joint term is soft against the
    # vertex term, and the trunk moves a little in the refit)
    q = np.array(plain["q"], float)
    idx = [COORDS.index(c) for c in SCAPULA + list(PINNED_AT_REST)]
    q[idx] = rig.q_rest[idx]
    held = pinned["skeleton"].joint_centres_mm(q)
    for k in ("acromial_r", "acromial_l"):
        d_plain = np.linalg.norm(plain["joint_centres"][k] - held[k])
        d_pinned = np.linalg.norm(pinned["joint_centres"][k] - held[k])
        assert d_plain > 12.0 and d_pinned < 0.75 * d_plain, (k, d_plain, d_pinned)
    for c in PINNED_AT_REST:  # the forearms' twist held at rest
        assert pinned["pose"][c] == pytest.approx(rig.q_rest[COORDS.index(c)], abs=1e-12)
    # the arms still follow the skin: elbows and wrists within 12 mm of the plain fit's
    # (measured 1-8 mm) and the surface nearly as close (mean vertex distance 1.0 -> 2.0 mm,
    # 1.7 -> 2.6 mm with c6e92f7's skeleton: the held centres cost a little of the vertex fit)
    for k in ("elbow_r", "elbow_l", "radius_hand_r", "radius_hand_l"):
        assert np.linalg.norm(pinned["joint_centres"][k] - plain["joint_centres"][k]) < 12.0, k
    assert pinned["metrics"]["mean_vertex_mm"] < plain["metrics"]["mean_vertex_mm"] + 2.0


def test_held_coordinates_stay_at_their_start(fits, abducted, anny):
    _, pinned, pred = fits
    rig = next(iter(pred._rigs.values()))
    q0 = np.array([pinned["pose"][c] for c in COORDS])
    i = COORDS.index("pro_sup_r")
    q0[i] = rig.q_rest[i] - 0.3
    # the body in the rig's frame, as the predictor brings it there (no transform given)
    a = np.asarray(anny.native_transform.rotation, float).T
    c = abducted.mean(0)
    local = (abducted - c) @ a + c
    fit = fit_to_mesh(rig, local, q_init=q0, warm=True, hold=("pro_sup_r",))
    assert fit.q[i] == q0[i]
    with pytest.raises(InputError, match="unknown skeleton coordinates"):
        fit_to_mesh(rig, local, q_init=q0, warm=True, hold=("no_such_dof",))
