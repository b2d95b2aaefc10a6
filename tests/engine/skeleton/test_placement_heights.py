"""The skeleton's bony heights: ANSUR's standing posture, the ankle and heel on the floor, the
joints kept together, and the heights of ANSUR subjects' bodies near their measured ones."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from intus.engine.skeleton.ansur import load_ansur, phenotype, split
from intus.engine.skeleton.landmarks import anny_landmarks
from intus.engine.skeleton.placement import SOFT_TISSUE_MM, place_skeleton
from intus.engine.skeleton.shape import ansur_points, bony_heights_mm, measure_bony, stance_lift_mm

SHAPES = [
    {"gender": 0.0, "height": 1.0, "weight": 1.0, "muscle": 1.0, "age": 0.8},
    {"gender": 1.0, "height": 0.0, "weight": 0.0, "muscle": 0.0, "age": 0.8},
    {"gender": 0.5, "height": 0.5, "weight": 0.5, "muscle": 0.5, "age": 0.8, "proportions": 1.0},
    {"gender": 0.0, "height": 0.5, "weight": 0.5, "muscle": 0.5, "age": 0.8, "proportions": 0.0},
]


def _body(anny, phen):
    with torch.no_grad():
        return anny(anny.shape_from_dict(phen), anny.zero_pose()).vertices[0].double().numpy()


@pytest.fixture(scope="module")
def placed(anny):
    lms = anny_landmarks()
    out = []
    for shape in SHAPES:
        v = _body(anny, shape)
        out += [(v, place_skeleton(v, lms, skeleton="rules")), (v, place_skeleton(v, lms))]
    return out


def _knee_gaps(femur, tibia, centre):
    """Per femoral condyle (lateral, medial of the knee centre): its lowest vertex within 40 mm
    of the centre (horizontally) above the highest tibial vertex within 8 mm of it (mm)."""
    out = []
    for sgn in (1.0, -1.0):
        f = femur[(np.hypot(*(femur[:, :2] - centre[:2]).T) < 40.0) & (sgn * (femur[:, 0] - centre[0]) > 8.0)]
        p = f[np.argmin(f[:, 2])]
        col = tibia[np.hypot(*(tibia[:, :2] - p[:2]).T) < 8.0]
        out.append(float(p[2] - col[:, 2].max()))
    return out


def _ankle_gap(tibia, talus, centre):
    """The tibial plafond (lowest tibial vertex above the ankle centre, within 12 mm of it
    horizontally) above the talar dome (highest talar vertex there), mm."""
    t = tibia[(np.hypot(*(tibia[:, :2] - centre[:2]).T) < 12.0) & (tibia[:, 2] > centre[2])]
    a = talus[np.hypot(*(talus[:, :2] - centre[:2]).T) < 12.0]
    return float(t[:, 2].min() - a[:, 2].max())


def test_knee_and_ankle_stay_together_and_the_heel_rests_on_its_pad(placed):
    # the generic BSM's own values by these measures (coarse meshes): knee -4.6 / 12.1 mm
    # (lateral / medial condyle), ankle 4.7 mm
    for v, sk in placed:
        floor = float(v[:, 2].min())
        m = {x.name: x.vertices for x in sk.bone_meshes()}  # world LPS mm, +z up
        c = {k: sk.world.apply_np(p) for k, p in sk.rest_frames()[1].items()}
        for s in "rl":
            lat, med = _knee_gaps(m[f"{s}_femur"], m[f"{s}_tibia"], c[f"walker_knee_{s}"])
            assert -8.0 < min(lat, med) and max(lat, med) < 15.0, (sk.placement, s, lat, med)
            # the plafond stays on the dome (the tibia's length scale stretches its distal end:
            # long-shanked bodies open the joint to ~17 mm)
            assert 0.0 < _ankle_gap(m[f"{s}_tibia"], m[f"{s}_talus"], c[f"ankle_{s}"]) < 20.0
            # the calcaneus on the heel pad, no foot bone through the floor
            calc = float(m[f"{s}_foot"][:, 2].min()) - floor
            assert SOFT_TISSUE_MM["heel_pad"] - 5.0 < calc < SOFT_TISSUE_MM["heel_pad"] + 5.0, calc
            assert min(float(m[f"{s}_{b}"][:, 2].min()) for b in ("foot", "bofoot", "talus")) > floor + 2.0


def test_ansur_posture_turns_the_legs_about_the_planted_ankles(placed):
    for v, sk in placed[:4]:
        world, centres, rest = sk.rest_frames()
        p = ansur_points(sk, (world, centres, rest))
        assert set(p) == set(rest)
        # the A-pose legs are abducted (ankles well apart); heels together they hang nearly straight
        def shank_angle(q, s):  # deg in the frontal plane, + = the ankle lateral of the knee
            knee = 0.5 * (q[f"femoral_epicondyle_lat_{s}"] + q[f"femoral_epicondyle_med_{s}"])
            ankle = 0.5 * (q[f"malleolus_lat_{s}"] + q[f"malleolus_med_{s}"])
            return np.degrees(np.arctan2((1.0 if s == "r" else -1.0) * (ankle - knee)[2], (knee - ankle)[1]))

        for s in "rl":
            for bone in ("femur", "tibia"):  # rigid turns: distances between a bone's points are kept
                a, b = sorted(k for k, (body, _) in sk.bony.items() if body == f"{bone}_{s}")[:2]
                assert np.linalg.norm(p[a] - p[b]) == pytest.approx(np.linalg.norm(rest[a] - rest[b]), abs=1e-12)
            # the feet stay planted
            np.testing.assert_allclose(p[f"calcaneus_bottom_{s}"], rest[f"calcaneus_bottom_{s}"], atol=1e-15)
            # the A-pose shank leans out (ankles ~440 mm apart); standing it is upright (the
            # malleoli's and epicondyles' midpoints: within a degree or two of the joint centres')
            before, after = shank_angle(rest, s), shank_angle(p, s)
            assert before > 5.0 and abs(after) < 2.0, (before, after)
        # the pelvis and trunk rise as one (the hips straighten under them), a few mm
        lift = p["acromion_r"] - rest["acromion_r"]
        np.testing.assert_allclose(p["iliocristale_l"] - rest["iliocristale_l"], lift, atol=1e-15)
        assert lift[0] == lift[2] == 0.0 and 0.002 < lift[1] < 0.015
        assert stance_lift_mm(sk) == pytest.approx(1000 * lift[1], abs=1e-9)
        # the heights and lengths measure the turned points
        assert sk.measurements_mm() == pytest.approx(measure_bony(p))
        h = bony_heights_mm(sk, float(v[:, 2].min()))
        assert h["acromialheight"] == pytest.approx(float(sk.world.apply_np(p["acromion_r"])[2] - v[:, 2].min()))


def test_bony_heights_of_ansur_bodies_are_near_the_measured_ones(anny):
    """Eight ANSUR II training subjects (four men, four women), each an Anny body of their
    stature (other phenotype values at the middle): the rule skeleton's mean signed height
    errors. Before the anatomical fixes the same bodies gave: lateral malleolus +27, iliocristale
    -47, (epicondyle - tibiale) +23 mm; now -1, +20, +13 (s.d. 8, 20, 3 mm per subject; the
    knee's remaining error is these bodies' own: on 60 fitted training bodies it is -1 mm)."""
    lms = anny_landmarks()
    rows = split(load_ansur())[0]
    pick = [r for r in rows if r["sex"] == "M"][:4] + [r for r in rows if r["sex"] == "F"][:4]
    err = []
    for r in pick:
        def stature_error(h: float) -> float:
            return float(np.ptp(_body(anny, phenotype(r["sex"], [0.5, 0.5, h, 0.5]))[:, 2])) - float(r["stature"])

        a, b = 0.2, 0.8
        fa, fb = stature_error(a), stature_error(b)
        for _ in range(8):  # secant on Anny's height parameter, to 1 mm of the stature
            a, fa, b = b, fb, b - fb * (b - a) / (fb - fa)
            fb = stature_error(b)
            if abs(fb) < 1.0:
                break
        assert abs(fb) < 1.0
        v = _body(anny, phenotype(r["sex"], [0.5, 0.5, b, 0.5]))
        h = bony_heights_mm(place_skeleton(v, lms, skeleton="rules"), float(v[:, 2].min()))
        err.append({k: h[k] - float(r[k]) for k in h})
    mean = {k: float(np.mean([e[k] for e in err])) for k in err[0]}
    assert abs(mean["lateralmalleolusheight"]) < 12.0, mean
    assert abs(mean["iliocristaleheight"]) < 40.0, mean
    gap = mean["lateralfemoralepicondyleheight"] - mean["tibialheight"]
    assert abs(gap) < 17.0, mean
