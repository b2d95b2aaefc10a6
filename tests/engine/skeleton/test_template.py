"""The height-scaled template skeleton (the Anatomy Transfer baseline of the OSSO benchmark)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from intus.engine.errors import InputError
from intus.engine.fitting.base import BodyFit
from intus.engine.skeleton.placement import SubjectSkeleton, generic_skeleton
from intus.engine.skeleton.rig import build_rig
from intus.engine.skeleton.template import (STATURE_SOFT_TISSUE_MM, height_scaled_template, template_bone_height_mm,
                                            template_rig)


def _rest(anny, shape: dict[str, float]) -> np.ndarray:
    with torch.no_grad():
        out = anny(anny.shape_from_dict(shape), anny.zero_pose())
    return out.vertices[0].double().numpy()


@pytest.fixture(scope="module")
def tall_short(anny):
    return {h: _rest(anny, {"height": h}) for h in (0.25, 0.8)}


def test_uniform_scale_follows_the_stature(anny, tall_short):
    g = generic_skeleton()
    h0 = template_bone_height_mm(g)
    assert 1500.0 < h0 < 1800.0  # the Rajagopal bones: an adult of about 1.7 m
    for v in tall_short.values():
        sk = height_scaled_template(v, anny)
        assert isinstance(sk, SubjectSkeleton) and sk.placement == "template"
        s = np.array([sc for sc in sk.scales.values()])
        assert np.allclose(s, s[0, 0])  # one factor for every bone and axis
        stature = float(np.ptp(v[:, 2]))
        assert s[0, 0] == pytest.approx((stature - STATURE_SOFT_TISSUE_MM) / h0, rel=1e-9)
        # the scaled template's bones at q = 0 span the stature less the soft tissue
        z = np.concatenate([m.vertices[:, 2] for m in sk.bone_meshes(np.r_[np.zeros(46), sk.q_rest[46:]])])
        assert float(np.ptp(z)) == pytest.approx(stature - STATURE_SOFT_TISSUE_MM, rel=1e-6)
    # a given stature overrides the body's
    sk = height_scaled_template(tall_short[0.8], anny, stature_mm=1500.0)
    assert sk.scales["femur_r"][0] == pytest.approx((1500.0 - STATURE_SOFT_TISSUE_MM) / h0)


def test_pelvis_aligned_and_proportions_kept(anny, tall_short):
    v = tall_short[0.8]
    sk = height_scaled_template(v, anny)
    placed = build_rig(anny, {"height": 0.8}, skeleton="rules").skeleton
    sk_j = height_scaled_template(v, anny, align="joints")

    def pelvis_error_mm(t: SubjectSkeleton) -> float:  # ISB-ish pelvis centre vs the body's (mm)
        b, body = t.bony_points(), t.centres.bony  # model frame, m
        keys = ("ASIS_r", "ASIS_l", "PSIS_r", "PSIS_l")
        return 1000 * float(np.linalg.norm(np.mean([b[k] for k in keys], 0) - np.mean([body[k] for k in keys], 0)))

    # measured 5.5 mm (pelvis-aligned) vs 31.5 mm (joints-centred) on this tall body (1.93 m)
    assert pelvis_error_mm(sk) < 12.0
    assert pelvis_error_mm(sk) < 0.5 * pelvis_error_mm(sk_j)
    j = sk.joint_centres_mm()
    jp = placed.joint_centres_mm()
    assert set(j) == set(jp)
    assert len(sk.bone_meshes()) == len(placed.bone_meshes())
    hips = np.linalg.norm(0.5 * (j["hip_r"] + j["hip_l"]) - 0.5 * (jp["hip_r"] + jp["hip_l"]))
    assert hips < 25.0  # measured 11 mm
    # proportions are the template's: limb-length ratios equal the generic skeleton's
    m_t = sk.measurements_mm(np.r_[np.zeros(46), sk.q_rest[46:]])
    g_sk = height_scaled_template(tall_short[0.25], anny)
    m_g = g_sk.measurements_mm(np.r_[np.zeros(46), g_sk.q_rest[46:]])
    ratio = m_t["femur"] / m_g["femur"]
    for k in ("tibia", "humerus", "forearm", "bicristal"):
        assert m_t[k] / m_g[k] == pytest.approx(ratio, rel=1e-6), k
    # the joints-centred alternative fits the body's joints as a whole better
    assert sk_j.ik_residual_mm < sk.ik_residual_mm
    with pytest.raises(InputError):
        height_scaled_template(v, anny, align="knees")


def test_from_a_fit_and_as_a_rig(anny, tall_short):
    v = tall_short[0.8]
    fit = BodyFit("anny", {"height": 0.8}, np.zeros((anny.num_joints, 3)), np.zeros(3), anny.native_transform,
                  v, np.zeros((anny.num_joints, 3)), np.asarray(anny.faces, np.int64))
    a = height_scaled_template(fit, anny)
    b = height_scaled_template(v, anny)
    assert np.allclose(a.q_rest, b.q_rest) and a.scales["pelvis"][0] == b.scales["pelvis"][0]
    rig = template_rig(anny, {"height": 0.8})
    assert rig.skeleton.placement == "template"
    skin = rig.skin_mesh()  # the rig's rest pose reproduces the body's rest surface
    assert np.abs(skin.vertices - v).max() < 1e-3
    with pytest.raises(InputError):
        height_scaled_template(np.zeros((10, 2)), anny)
