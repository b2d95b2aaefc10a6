import numpy as np

from intus.engine.phantom.render_mri import NOISE_SIGMA, T1, bias_field, rician, t1_signal, to_int16


def test_signal_is_the_fraction_weighted_sum():
    f_fat = np.array([1.0, 0.0, 0.25])
    f_mus = np.array([0.0, 1.0, 0.75])
    s = t1_signal({"fat": f_fat, "muscle": f_mus})
    assert np.allclose(s, [T1["fat"], T1["muscle"], 0.25 * T1["fat"] + 0.75 * T1["muscle"]])
    assert T1["fat"] > T1["marrow"] > T1["muscle"] > T1["cortical"] > T1["air"]


def test_rician_noise_statistics():
    rng = np.random.default_rng(0)
    big = rician(np.full(200_000, 800.0, np.float32), NOISE_SIGMA, rng)
    assert abs(big.mean() - 800.0) < 0.5 and abs(big.std() - NOISE_SIGMA) < 0.3
    zero = rician(np.zeros(200_000, np.float32), NOISE_SIGMA, rng)
    # Rayleigh in the background: mean sigma * sqrt(pi / 2)
    assert abs(zero.mean() - NOISE_SIGMA * np.sqrt(np.pi / 2)) < 0.1
    assert to_int16(np.array([-3.0, 1.4, 1e6])).tolist() == [0, 1, 32767]


def test_bias_field_is_smooth_and_bounded():
    rng = np.random.default_rng(1)
    xs = np.linspace(-300, 300, 61)
    ys = np.linspace(-150, 150, 31)
    zs = np.linspace(0, 1800, 91)
    bx, by, bz = bias_field(rng, xs, ys, zs, centre=(0.0, 0.0, 900.0), half_extent=(300.0, 150.0, 900.0))
    total = bz[:, None, None] * by[None, :, None] * bx[None, None, :]
    assert 0.7 < total.min() and total.max() < 1.4
    assert np.abs(np.diff(bz)).max() < 0.02  # smooth along the body (per 20 mm)
    again = bias_field(np.random.default_rng(1), xs, ys, zs, (0.0, 0.0, 900.0), (300.0, 150.0, 900.0))
    assert all(np.array_equal(a, b) for a, b in zip((bx, by, bz), again))
