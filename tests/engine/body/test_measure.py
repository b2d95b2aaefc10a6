"""Measurements on known solids, and agreement with Anny's own anthropometry."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from intus.engine.body.measure import (BODY_DENSITY_KG_M3, circumference, measure_model, section_loops,
                                 stature_mm, volume_mm3)


def test_volume_and_sections_of_solids():
    cyl = trimesh.creation.cylinder(radius=50.0, height=300.0, sections=256)
    assert volume_mm3(cyl.vertices, cyl.faces) == pytest.approx(cyl.volume, rel=1e-9)
    assert volume_mm3(cyl.vertices, cyl.faces) == pytest.approx(np.pi * 50.0**2 * 300.0, rel=1e-3)
    assert stature_mm(cyl.vertices) == pytest.approx(300.0)
    s = circumference(cyl.vertices, cyl.faces, (0, 0, 10.0), (0, 0, 1))
    assert s.tape == pytest.approx(2 * np.pi * 50.0, rel=1e-3)
    assert s.contour == pytest.approx(s.tape, rel=1e-6)  # convex: contour == hull
    # an oblique plane through a cylinder cuts an ellipse with semi-axes r and r / cos(a)
    a = np.radians(30)
    s = circumference(cyl.vertices, cyl.faces, (0, 0, 0), (np.sin(a), 0, np.cos(a)))
    r1, r2 = 50.0, 50.0 / np.cos(a)
    ramanujan = np.pi * (3 * (r1 + r2) - np.sqrt((3 * r1 + r2) * (r1 + 3 * r2)))
    assert s.tape == pytest.approx(ramanujan, rel=2e-3)


def _star_prism(n: int = 32, r_out: float = 60.0, r_in: float = 30.0, h: float = 100.0):
    """Side wall of a prism over a concave star polygon (caps are not needed for sections)."""
    ang = np.linspace(0, 2 * np.pi, 2 * n, endpoint=False)
    rad = np.where(np.arange(2 * n) % 2 == 0, r_out, r_in)
    ring = np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)
    v = np.vstack([np.c_[ring, np.zeros(2 * n)], np.c_[ring, np.full(2 * n, h)]])
    k = np.arange(2 * n)
    k1 = (k + 1) % (2 * n)
    f = np.vstack([np.stack([k, k1, k + 2 * n], 1), np.stack([k1, k1 + 2 * n, k + 2 * n], 1)])
    return v, f, ring


def test_loops_are_separated_and_the_enclosing_one_is_chosen():
    a = trimesh.creation.cylinder(radius=40.0, height=200.0, sections=128)
    b = a.copy()
    b.apply_translation((200.0, 0, 0))
    both = trimesh.util.concatenate([a, b])
    loops = section_loops(both.vertices, both.faces, (0, 0, 0), (0, 0, 1))
    assert len(loops) == 2
    for lp in loops:
        c = np.array([0.0 if lp[:, 0].mean() < 100 else 200.0, 0.0])
        r = np.linalg.norm(lp[:, :2] - c, axis=1)
        assert np.all((r > 39.8) & (r <= 40.0 + 1e-9)) and np.allclose(lp[:, 2], 0.0)
    s = circumference(both.vertices, both.faces, (200.0, 0, 0), (0, 0, 1))
    assert s.loop[:, 0].mean() == pytest.approx(200.0, abs=1e-6)
    assert circumference(both.vertices, both.faces, (100.0, 0, 0), (0, 0, 1)) is None
    # a concave section: the tape (hull) spans the notches, the contour follows them
    v, f, ring = _star_prism()
    s = circumference(v, f, (0, 0, 50.0), (0, 0, 1))
    contour = np.linalg.norm(np.diff(np.vstack([ring, ring[:1]]), axis=0), axis=1).sum()
    hull = 2 * 32 * 60.0 * np.sin(np.pi / 32)  # the 32 outer tips form a regular polygon
    assert s.contour == pytest.approx(contour, rel=1e-9)
    assert s.tape == pytest.approx(hull, rel=1e-9)


PHENOTYPES = [
    dict(gender=0.0, age=0.8),
    dict(gender=1.0, age=0.8, weight=0.9),
    dict(gender=0.3, age=0.78, muscle=0.8, height=0.2, proportions=0.7),
]


@pytest.mark.parametrize("phenotype", PHENOTYPES)
def test_measurements_agree_with_anny_anthropometry(anny, phenotype):
    shape = anny.shape_from_dict(phenotype)
    ours = measure_model(anny, shape)
    with torch.no_grad():
        rest = anny.anny(phenotype_kwargs=shape)["rest_vertices"]
        ref = {k: float(v) for k, v in anny.anny_anthropometry(rest).items()}
    assert ours.stature_mm == pytest.approx(1000 * ref["height"], rel=1e-3)
    assert ours.volume_l == pytest.approx(1000 * ref["volume"], rel=1e-3)
    # Anny assumes 980 kg/m^3, we 985: 0.5 % apart by construction, within the 1 % tolerance
    assert ours.mass_kg == pytest.approx(ref["mass"], rel=0.01)
    assert ours.mass_kg == pytest.approx(ref["mass"] * BODY_DENSITY_KG_M3 / 980.0, rel=1e-3)
    assert ours.bmi == pytest.approx(ref["bmi"], rel=0.01)
    assert ours.waist_mm == pytest.approx(1000 * ref["waist_circumference"], rel=0.01)
    # the other circumferences: ordered and in human ranges (mm)
    assert 600 < ours.chest_mm < 1400 and 600 < ours.hip_mm < 1400
    for side in ("L", "R"):
        assert 350 < ours.thigh_mm[side] < 800 and 180 < ours.upper_arm_mm[side] < 450
        assert ours.thigh_mm[side] > ours.upper_arm_mm[side]
    assert ours.thigh_mm["L"] == pytest.approx(ours.thigh_mm["R"], rel=1e-3)  # Anny is symmetric
    seg = ours.segments_mm
    assert 0.12 < seg["thigh.L"] / ours.stature_mm < 0.32 and 0.12 < seg["upper_arm.L"] / ours.stature_mm < 0.25
    assert ours.levels_mm["hip"] < ours.levels_mm["waist"] < ours.levels_mm["chest"]


def test_natural_waist_scan_is_close_to_annys_ring(anny):
    from intus.engine.body.measure import measure_body

    shape = anny.shape_from_dict(PHENOTYPES[0])
    with torch.no_grad():
        out = anny(shape)
    v = out.rest_vertices[0].double().numpy()
    j = out.rest_joints[0].double().numpy()
    lm = {k: j[i] for k, i in anny.landmarks.items()}
    scan = measure_body(v, anny.faces, lm)
    ring = measure_model(anny, shape)
    # a planar tape at the narrowest level is a little shorter than the wavy vertex ring
    assert 0.95 * ring.waist_mm < scan.waist_mm <= ring.waist_mm
