import numpy as np
import pytest

from intus.engine.body.measure import volume_mm3
from intus.engine.phantom.bones import rough_bones_in_body
from intus.engine.phantom.generate import deurenberg, mri_fractions
from intus.engine.phantom.subjects import fit_phenotype, sample_subject
from intus.engine.phantom.tissues import TissueModel, attach_bones, build_tissues, vertex_normals
from intus.engine.phantom.voxelize import grid_for_bounds, voxel_fractions

TM = TissueModel(coarse_mm=6.0)


def _tissues(anny, seed, index, sex=None, bones=False):
    s = sample_subject(seed, index, sex)
    fit = fit_phenotype(s, anny)
    t = build_tissues(s, fit, np.random.default_rng([seed, index]), model=anny, tm=TM)
    if bones:
        t = attach_bones(t, rough_bones_in_body(t, s.sex), TM)
    return s, fit, t


@pytest.fixture(scope="module")
def woman_and_man(anny):
    return _tissues(anny, 21, 0, "F"), _tissues(anny, 21, 1, "M")


def test_lean_surface_lies_inside_the_skin(woman_and_man):
    for s, fit, t in woman_and_man:
        skin_main = t.skin.vertices[t.lean_index]
        n = vertex_normals(skin_main, t.lean.faces)
        depth = np.einsum("ij,ij->i", skin_main - t.lean.vertices, n)
        assert depth.min() >= TM.sat_base(s.sex) - 1e-6
        assert np.allclose(depth, t.sat_mm)
        v_skin = volume_mm3(t.skin.vertices, t.skin.faces)
        assert 0.5 < volume_mm3(t.lean.vertices, t.lean.faces) / v_skin < 0.95
        # the fitted body has the subject's mass (posing the arms changes the volume a little)
        assert abs(v_skin * 1e-9 * 985 / s.weight_kg - 1) < 0.015
    (sf, _, tf), (sm, _, tm) = woman_and_man
    assert np.median(tf.sat_mm) > np.median(tm.sat_mm)  # women: more subcutaneous fat


def test_regions_have_their_volumes_and_places(woman_and_man):
    for s, fit, t in woman_and_man:
        g, shape = grid_for_bounds(t.skin.vertices.min(0), t.skin.vertices.max(0), (4.0, 4.0, 4.0))
        litre = 64.0 / 1e6

        def vol(m):
            return voxel_fractions(m.vertices, m.faces, g, shape, (1, 1))

        lean = vol(t.lean)
        vat, imat, lungs = vol(t.vat), vol(t.imat), vol(t.lungs)
        bmi = fit.mass_kg / (fit.stature_mm / 1000) ** 2
        assert vat.sum() * litre == pytest.approx(TM.vat_litres(s.sex, bmi, s.age_years), rel=0.25)
        assert imat.sum() * litre == pytest.approx(TM.imat_litres(bmi, s.age_years), rel=0.4)
        assert 1.5 < lungs.sum() * litre < 7.0
        for region in (vat, imat, lungs):  # all inside the lean surface
            assert np.minimum(region, lean).sum() / region.sum() > 0.97
        # lungs in the thorax: between the pelvis and the neck joints, two of them, left and right
        zl = t.lungs.vertices[:, 2]
        assert t.joints["pelvis"][2] < zl.min() and zl.max() < t.joints["neck"][2] + 30
        xl = t.lungs.vertices[:, 0] - t.joints["pelvis"][0]
        assert xl.min() < -40 and xl.max() > 40
        # visceral fat in the abdomen
        zv = t.vat.vertices[:, 2]
        assert t.joints["hip.L"][2] - 60 < zv.min() and zv.max() < t.joints["chest"][2]


def test_body_fat_follows_deurenberg(anny):
    """Whole-body fat (from the tissue fractions and textbook densities) vs Deurenberg 1991."""
    densities = {"fat": 0.90, "lean": 1.06, "lung": 0.30, "bone": 1.50}
    seen = []
    for i in range(5):
        s, fit, t = _tissues(anny, 103, i, bones=True)
        if not 18.5 <= s.bmi <= 35:
            continue  # typical adults
        g, shape = grid_for_bounds(t.skin.vertices.min(0), t.skin.vertices.max(0), (4.0, 4.0, 8.0))
        fr = mri_fractions(t, g, shape, (1, 2))
        vol = {k: float(v.sum()) for k, v in fr.items()}
        fat = (vol["fat_sat"] + vol["fat_vat"] + vol["fat_imat"]) * densities["fat"]
        total = (fat + vol["lean"] * densities["lean"] + vol["lung"] * densities["lung"]
                 + (vol["cortical"] + vol["marrow"]) * densities["bone"])
        bf = 100 * fat / total
        expected = deurenberg(s.bmi, s.age_years, s.sex)
        seen.append((s.sex, round(s.bmi, 1), round(bf, 1), round(expected, 1)))
        assert abs(bf - expected) < 8.0, seen
        # every voxel is shared out completely among the materials
        total_frac = sum(fr.values())
        assert np.allclose(total_frac, 1.0, atol=1e-4)
    assert len(seen) >= 3 and len({x[0] for x in seen}) == 2, seen
