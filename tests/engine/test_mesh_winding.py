import numpy as np

from intus.engine.mesh import winding_numbers
from intus.engine.surface import mask_surface
from intus.engine.geometry import Geometry


def test_winding_numbers_tell_inside_from_outside_of_a_closed_surface():
    zz, yy, xx = np.mgrid[:20, :20, :20]
    ball = (zz - 10) ** 2 + (yy - 10) ** 2 + (xx - 10) ** 2 <= 49
    m = mask_surface(ball, Geometry(spacing=(2, 2, 2)))
    pts = np.array([[20.0, 20, 20], [26, 20, 20], [40, 20, 20], [20, 20, -5]])
    w = winding_numbers(pts, m.vertices, m.faces)
    assert np.allclose(w[:2], 1, atol=1e-6) and np.allclose(w[2:], 0, atol=1e-6)
    assert np.allclose(winding_numbers(pts, m.vertices, m.faces[:, ::-1]), -w)
