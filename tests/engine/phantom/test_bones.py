import numpy as np
import pytest

from intus.engine.body.measure import volume_mm3
from intus.engine.mesh import Mesh
from intus.engine.phantom.bones import (RESIDUAL_QUANTITIES, ROUGH_PLACEMENT, _ansur_bony, apply_bone_residuals,
                                  bone_regression, draw_bone_residuals, merge_meshes, orient_outward,
                                  rajagopal_rest_bones, rough_bones_in_body)
from intus.engine.phantom.generate import _bone_union
from intus.engine.phantom.subjects import fit_phenotype, sample_subject
from intus.engine.phantom.tissues import TissueModel, attach_bones, build_tissues
from intus.engine.phantom.voxelize import fractions, grid_for_bounds, intervals, sub_rays


@pytest.fixture(scope="module")
def placed(anny):
    s = sample_subject(31, 0, "M")
    fit = fit_phenotype(s, anny)
    t = build_tissues(s, fit, np.random.default_rng(0), model=anny, tm=TissueModel(coarse_mm=6.0))
    return s, t, rough_bones_in_body(t, s.sex)


def test_rajagopal_bones_are_outward_wound():
    bones, joints = rajagopal_rest_bones()
    assert len(bones) > 100 and {"hip_r", "walker_knee_r", "elbow_l"} <= set(joints)
    for name, body, v, f in bones:
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        assert np.einsum("ij,ij->i", np.cross(a, b), c).sum() > 0, name  # positive signed volume


def test_rough_placement_puts_the_bones_in_the_body(placed):
    s, t, bones = placed
    assert "interim" in ROUGH_PLACEMENT
    names = {b.name for b in bones}
    assert {"r_femur", "l_tibia", "hat_skull", "hat_ribs", "r_pelvis", "humerus_lv"} <= names
    g, shape = grid_for_bounds(t.skin.vertices.min(0), t.skin.vertices.max(0), (3.0, 3.0, 6.0))
    xs, zs = sub_rays(g, shape, (1, 1))
    fb = fractions(_bone_union(bones, xs, zs), g, shape, (1, 1))
    fs = fractions(intervals(t.skin.vertices, t.skin.faces, xs, zs), g, shape, (1, 1))
    inside = np.minimum(fb, fs).sum() / fb.sum()
    assert inside > 0.93
    litres = fb.sum() * 54 / 1e6
    assert 3.0 < litres < 9.0  # an adult skeleton's volume
    by_name = {b.name: b for b in bones}
    j = t.joints
    for side, s_ in (("R", "r"), ("L", "l")):
        femur = by_name[f"{s_}_femur"].vertices
        assert np.linalg.norm(femur[femur[:, 2].argmin()] - j[f"knee.{side}"]) < 60
        tibia = by_name[f"{s_}_tibia"].vertices
        assert j[f"ankle.{side}"][2] - 40 < tibia[:, 2].min() < j[f"ankle.{side}"][2] + 40
        assert j[f"knee.{side}"][2] - 40 < tibia[:, 2].max() < j[f"knee.{side}"][2] + 40
        hum = by_name[f"humerus_{s_}v"].vertices
        assert np.linalg.norm(hum[hum[:, 2].argmin()] - j[f"elbow.{side}"]) < 60
    skull = by_name["hat_skull"].vertices
    assert skull[:, 2].max() < t.skin.vertices[:, 2].max()
    ribs = by_name["hat_ribs"].vertices
    assert j["pelvis"][2] < ribs[:, 2].min() and ribs[:, 2].max() < j["neck"][2]
    # bones go through attach_bones with a marrow surface inside each
    tb = attach_bones(t, bones)
    assert len(tb.marrow) == len(bones)
    femur = by_name["r_femur"]
    mar = tb.marrow[[b.name for b in bones].index("r_femur")]
    assert 0.2 < volume_mm3(mar.vertices, mar.faces) / volume_mm3(femur.vertices, femur.faces) < 0.9


def test_orient_outward_makes_winding_consistent():
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=3)
    two = np.vstack([s.faces, s.faces + len(s.vertices)])
    v = np.vstack([s.vertices, s.vertices * 0.5 + [3.0, 0, 0]])
    bad = two.copy()
    bad[::3] = bad[::3, ::-1]
    bad[len(s.faces):] = bad[len(s.faces):, ::-1]  # the second part mostly inward
    f = orient_outward(v, bad)
    n, k = len(s.vertices), len(s.faces)
    for pv, part in ((v[:n], f[:k]), (v[n:], f[k:] - n)):
        t = trimesh.Trimesh(pv, part, process=False)
        assert t.is_winding_consistent and t.volume > 0


def test_merge_meshes():
    a = Mesh(np.eye(3), np.array([[0, 1, 2]]))
    m = merge_meshes([a, a], "two")
    assert m.name == "two" and len(m.vertices) == 6 and m.faces.tolist() == [[0, 1, 2], [3, 4, 5]]


@pytest.mark.parametrize("sex", ["F", "M"])
def test_bone_residuals_follow_the_ansur_spread(sex):
    # the data's own residual spread, computed here by a separate fit (numpy polyfit-free lstsq per column)
    x, y = _ansur_bony(sex)
    assert len(x) > 1000 and np.all(y > 100)
    sd_data = []
    for k in range(y.shape[1]):
        beta, *_ = np.linalg.lstsq(x, y[:, k], rcond=None)
        sd_data.append(np.std(y[:, k] - x @ beta, ddof=3))
    reg = bone_regression(sex)
    assert np.allclose(reg["sd"], sd_data, rtol=1e-6)
    draws = draw_bone_residuals(sex, np.random.default_rng(7), count=4000)
    assert draws.shape == (4000, len(RESIDUAL_QUANTITIES))
    assert np.all(np.abs(draws.std(0) / np.array(sd_data) - 1) < 0.10)
    assert np.all(np.abs(draws.mean(0)) < 0.1 * np.array(sd_data))
    # the correlations of the data are kept (femur with tibia, tibia with forearm: positive)
    c = np.corrcoef(draws.T)
    assert np.allclose(c, reg["corr"], atol=0.06)
    # reproducible by seed, different across seeds
    a = draw_bone_residuals(sex, np.random.default_rng(3))
    assert a == draw_bone_residuals(sex, np.random.default_rng(3)) and set(a) == set(RESIDUAL_QUANTITIES)
    assert a != draw_bone_residuals(sex, np.random.default_rng(4))


def test_residuals_scale_the_segments_and_keep_feet_and_trunk(placed, anny):
    from intus.engine.skeleton.rig import build_rig

    s, t, _ = placed
    rig = build_rig(anny, fit_phenotype(s, anny).phenotype)
    sk = rig.skeleton
    r = {"femur": 30.0, "tibia": 15.0, "humerus": -12.0, "forearm": 10.0, "biacromial": 20.0, "bicristal": -15.0}
    out = apply_bone_residuals(sk, r)
    m0, m1 = sk.measurements_mm(), out.measurements_mm()
    for k, v in r.items():
        assert abs(m1[k] - m0[k] - v) < 0.15 * abs(v) + 1.0, (k, m1[k] - m0[k], v)
    j0, j1 = sk.joint_centres_mm(), out.joint_centres_mm()
    for name in ("ankle_r", "ankle_l", "mtp_r", "thorax_spine", "head_spine"):
        assert np.linalg.norm(j1[name] - j0[name]) < 12.0, name  # feet and upper trunk stay in the body
    assert j1["hip_r"][2] - j0["hip_r"][2] > 30.0  # longer legs: the pelvis sits higher
    assert len(out.bone_meshes()) == len(sk.bone_meshes())
