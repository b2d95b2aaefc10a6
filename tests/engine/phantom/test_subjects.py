import numpy as np
import pytest

from intus.engine.body.measure import mass_kg, stature_mm, volume_mm3
from intus.engine.errors import InputError
from intus.engine.phantom.subjects import (Subject, ansur_table, fit_phenotype, normalise_sex, sample_subject,
                                     sample_subjects)


def test_ansur_tables_in_physical_units():
    for sex, (st_lo, st_hi), (w_lo, w_hi) in (("M", (1700, 1800), (78, 92)), ("F", (1580, 1680), (62, 74))):
        t = ansur_table(sex)
        assert len(t) > 1900 and t.sex == sex
        assert st_lo < t.stature_mm.mean() < st_hi  # mm
        assert w_lo < t.weight_kg.mean() < w_hi  # kg (the file stores tenths of a kg)
        assert 17 <= t.age_years.min() and t.age_years.max() <= 65


def test_sampling_is_deterministic_and_keeps_the_joint_distribution():
    assert sample_subject(7, 3) == sample_subject(7, 3)
    assert sample_subject(7, 3) != sample_subject(7, 4) != sample_subject(8, 3)
    assert sample_subjects(7, 5)[3] == sample_subject(7, 3)
    assert {s.sex for s in sample_subjects(1, 40)} == {"F", "M"}
    for sex in ("F", "M"):
        subs = [sample_subject(11, i, sex) for i in range(1500)]
        assert {s.sex for s in subs} == {sex}
        x = np.array([(s.age_years, s.stature_mm, s.weight_kg) for s in subs])
        data = ansur_table(sex).data
        r_sample = np.corrcoef(x[:, 1], x[:, 2])[0, 1]
        r_data = np.corrcoef(data[:, 1], data[:, 2])[0, 1]
        assert abs(r_sample - r_data) < 0.05, (sex, r_sample, r_data)
        assert abs(np.corrcoef(x[:, 0], x[:, 2])[0, 1] - np.corrcoef(data[:, 0], data[:, 2])[0, 1]) < 0.06
        assert abs(x[:, 1].mean() - data[:, 1].mean()) < 6.0 and abs(x[:, 1].std() / data[:, 1].std() - 1) < 0.06
        assert x[:, 0].min() >= 18.0
        mus = np.array([s.muscle_prior for s in subs])
        props = np.array([s.proportions for s in subs])
        assert mus.std() > 0.05 and props.std() > 0.05  # varied
        assert 0 < mus.min() and mus.max() < 1 and 0 < props.min() and props.max() < 1


def test_bad_arguments():
    with pytest.raises(InputError, match="seed"):
        sample_subject(-1)
    with pytest.raises(InputError, match="positive"):
        sample_subjects(1, 0)
    with pytest.raises(InputError, match="sex"):
        normalise_sex("x")
    assert normalise_sex("Female") == "F" and normalise_sex("male") == "M" and normalise_sex(None) is None


def test_phenotype_hits_stature_and_mass(anny):
    s = sample_subject(3, 2)
    fit = fit_phenotype(s, anny)
    assert abs(fit.stature_error_mm) <= 1.0 and abs(fit.mass_error_kg) <= 0.1
    assert fit.phenotype["gender"] == (1.0 if s.sex == "F" else 0.0)
    assert fit.phenotype["proportions"] == pytest.approx(s.proportions, abs=1e-6)
    # re-measure independently from the saved phenotype
    import torch

    with torch.no_grad():
        rest = anny(anny.shape_from_dict(fit.phenotype)).rest_vertices[0].double().numpy()
    assert abs(stature_mm(rest) - s.stature_mm) <= 1.0
    assert abs(mass_kg(volume_mm3(rest, anny.faces)) - s.weight_kg) <= 0.1
    again = fit_phenotype(s, anny)
    assert again.phenotype == fit.phenotype


def test_unreachable_mass_keeps_the_stature(anny):
    # a very heavy short woman: beyond Anny's female shape space
    s = Subject(0, 0, "F", 30.0, 1550.0, 125.0, 0.5, 0.5, 0)
    fit = fit_phenotype(s, anny)
    assert abs(fit.stature_error_mm) <= 1.0
    assert fit.mass_error_kg < -1.0  # reported, not hidden
    assert fit.phenotype["weight"] == pytest.approx(1.0)
