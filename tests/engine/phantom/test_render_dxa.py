import numpy as np

from intus.engine.phantom.render_dxa import DXA_PHOTONS, dual_energy


def test_decomposition_recovers_the_areal_densities():
    rng = np.random.default_rng(0)
    soft = np.linspace(0.0, 30.0, 50)[:, None] * np.ones((1, 40))
    bone = np.linspace(0.0, 2.0, 40)[None, :] * np.ones((50, 1))
    s_clean, b_clean = dual_energy(soft, bone, rng, photons=1e14)
    assert np.abs(s_clean - soft).max() < 0.01 and np.abs(b_clean - bone).max() < 0.005
    s, b = dual_energy(soft, bone, np.random.default_rng(1), photons=DXA_PHOTONS)
    # unbiased, with noise that grows with attenuation
    assert abs((s - soft).mean()) < 0.05 and abs((b - bone).mean()) < 0.02
    assert (b - bone)[:5].std() < (b - bone)[-5:].std()
    again = dual_energy(soft, bone, np.random.default_rng(1))
    assert np.array_equal(again[0], s) and np.array_equal(again[1], b)
