"""Bony landmarks: vertex sets on the BSM bone meshes, on their bone's surface and at the expected end and side."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from intus.engine.skeleton.bony import build_bony_landmarks, landmark_points, load_bony_landmarks
from intus.engine.skeleton.landmarks import anny_landmarks
from intus.engine.skeleton.placement import generic_skeleton, place_skeleton

SHAPES = [
    {"gender": 0.0, "height": 1.0, "weight": 1.0, "muscle": 1.0, "age": 0.8},
    {"gender": 1.0, "height": 0.0, "weight": 0.0, "muscle": 0.0, "age": 0.8},
    {"gender": 0.5, "height": 0.5, "weight": 0.5, "muscle": 0.5, "age": 0.8, "proportions": 1.0},
]


def test_shipped_sets_are_the_builders_output_and_the_placements_landmarks(bsm):
    shipped = load_bony_landmarks()
    rebuilt = build_bony_landmarks(bsm)
    assert [(a.name, a.mesh, a.vertices) for a in shipped] == [(b.name, b.mesh, b.vertices) for b in rebuilt]
    g = generic_skeleton()
    pts = landmark_points(bsm)
    assert set(g.bony) == set(pts)
    for k, (body, p) in pts.items():
        assert g.bony[k][0] == body
        np.testing.assert_allclose(g.bony[k][1], p, atol=1e-12)
    for lm in shipped:
        assert abs(sum(lm.weights) - 1.0) < 1e-12 and lm.ansur


@pytest.fixture(scope="module")
def skeletons(anny):
    lms = anny_landmarks()
    out = []
    for shape in SHAPES:
        with torch.no_grad():
            v = anny(anny.shape_from_dict(shape), anny.zero_pose()).vertices[0].double().numpy()
        out.append(place_skeleton(v, lms))  # the learned (default) skeleton
    out.append(place_skeleton(v, lms, skeleton="rules"))
    return out


def test_every_landmark_lies_on_its_bone_at_the_expected_end_and_side(skeletons):
    defs = load_bony_landmarks()
    for sk in skeletons:
        # in the anatomical position (q = 0: upright, palms forward), where lateral is lateral
        q = sk.q_rest.copy()
        q[: len(q) - 3] = 0.0
        meshes = {m.name: m.vertices for m in sk.bone_meshes(q)}
        model = sk.bony_points(q)
        for lm in defs:
            p = sk.world.apply_np(model[lm.name])  # LPS mm: +x left, +y posterior, +z up
            v = meshes[lm.mesh]
            d = np.linalg.norm(v - p, axis=1)
            if lm.kind == "surface":
                assert d.min() < 1e-6, (lm.name, d.min())  # a vertex of the posed bone
            else:
                assert d.min() < 10.0, (lm.name, d.min())  # a joint-surface patch's centre
            side = lm.name[-1] if lm.name[-2:] in ("_r", "_l") else ""
            lat = -1.0 if side == "r" else 1.0  # the subject's right is -x
            # along the bone: principal axis, pointing up (proximal: the limbs hang)
            c = v.mean(0)
            axis = np.linalg.svd(v - c, full_matrices=False)[2][0]
            axis = axis if axis[2] > 0 else -axis
            t = (v - c) @ axis
            f = ((p - c) @ axis - t.min()) / np.ptp(t)  # 0 distal .. 1 proximal
            if lm.end == "proximal":
                assert f > 0.8, (lm.name, f)
            elif lm.end == "distal":
                assert f < 0.2, (lm.name, f)
            # across: the extreme of the bone's vertices in that direction, near the landmark's level
            near = v[np.abs(t - (p - c) @ axis) < 0.1 * np.ptp(t)]
            direction = {"lateral": np.array([lat, 0, 0]), "medial": np.array([-lat, 0, 0]),
                         "anterior": np.array([0, -1.0, 0]), "posterior": np.array([0, 1.0, 0]),
                         "superior": np.array([0, 0, 1.0]), "inferior": np.array([0, 0, -1.0])}.get(lm.side)
            # (the trochanterion is the top of the trochanter, not of the femur: its end suffices)
            if direction is not None and not (lm.side == "superior" and lm.end == "proximal"):
                score = near @ direction
                rank = float((score > p @ direction + 1e-9).mean())
                assert rank < 0.1, (lm.name, lm.side, rank)  # within the outermost tenth at its level
        # the lateral malleolus is the fibula's distal lateral tip, lateral to the medial one
        for s, lat in (("r", -1.0), ("l", 1.0)):
            lat_p = sk.world.apply_np(model[f"malleolus_lat_{s}"])
            med_p = sk.world.apply_np(model[f"malleolus_med_{s}"])
            assert lat * (lat_p[0] - med_p[0]) > 30.0
            fib = meshes[f"{s}_fibula"]
            assert lat_p[2] - fib[:, 2].min() < 0.1 * np.ptp(fib[:, 2])


def test_height_landmarks_are_anatomys_on_the_generic_skeleton():
    """ANSUR's height landmarks on the generic BSM upright (q = 0; model frame, m: +X anterior, +Y
    up, +Z right): the iliocristale is the crest's top midway between the ASIS and the PSIS (not
    the pelvis' lateral extreme, the bicristal point, ~60 mm lower); the lateral malleolus lies
    on the malleolus, below the talar dome; the calcaneus rests on its tuberosity."""
    g = generic_skeleton()
    res = g.bsm.fk(torch.zeros(1, 46, dtype=torch.float64))
    mesh = {m.name: m for m in g.bsm.meshes}

    def verts(name):
        t = res.body(mesh[name].body)[0].numpy()
        return mesh[name].vertices @ t[:3, :3].T + t[:3, 3]

    p = g.rest
    for s, sg in (("r", 1.0), ("l", -1.0)):
        pel = verts(f"{s}_pelvis")
        assert p[f"PSIS_{s}"][0] < p[f"iliocristale_{s}"][0] < p[f"ASIS_{s}"][0]
        assert p[f"iliocristale_{s}"][1] > pel[:, 1].max() - 0.005  # within 5 mm of the pelvis' top
        assert p[f"iliocristale_{s}"][1] > p[f"bicristale_{s}"][1] + 0.04
        assert sg * p[f"bicristale_{s}"][2] == pytest.approx((sg * pel[:, 2]).max())
        # the crest's top stands about as far above the hip centre as ANSUR's iliocristale
        # above its trochanterion (157 mm, training-half mean), the trochanter tip at the hip's level
        assert 0.13 < p[f"iliocristale_{s}"][1] - g.joints[f"hip_{s}"][1] < 0.19
        assert abs(p[f"trochanterion_{s}"][1] - g.joints[f"hip_{s}"][1]) < 0.01
        fib, tal = verts(f"{s}_fibula"), verts(f"{s}_talus")
        assert fib[:, 1].min() < p[f"malleolus_lat_{s}"][1] < tal[:, 1].max()
        assert sg * p[f"malleolus_lat_{s}"][2] > (sg * fib[fib[:, 1] < tal[:, 1].max(), 2]).max() - 1e-12
        calc = verts(f"{s}_foot")
        heel = calc[calc[:, 0] < calc[:, 0].min() + 0.05]
        assert p[f"calcaneus_bottom_{s}"][1] == pytest.approx(heel[:, 1].min())
        assert p[f"calcaneus_bottom_{s}"][1] < g.joints[f"subtalar_{s}"][1]
