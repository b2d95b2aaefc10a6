import numpy as np
import pytest

from intus.app.model.render.planes import Plane


def _coded_volume(shape):
    z, y, x = np.indices(shape)
    return z * 10000 + y * 100 + x


def test_extract_follows_radiological_convention_rows_bottom_up():
    shape = (5, 6, 7)  # canonical z=S, y=P, x=L
    vol = _coded_volume(shape)
    ax = Plane("axial", shape, (3.0, 1.0, 1.5)).extract(vol, 2)
    assert ax.shape == (6, 7)
    # row 0 is drawn at the bottom: it must be the most posterior row (anterior up)
    assert ax[0, 0] == 2 * 10000 + 5 * 100 + 0
    # columns go to the patient's left (screen right = patient left)
    assert ax[0, 6] - ax[0, 0] == 6
    co = Plane("coronal", shape, (3.0, 1.0, 1.5)).extract(vol, 4)
    assert co.shape == (5, 7) and co[0, 0] == 4 * 100 and co[4, 0] == 4 * 10000 + 4 * 100  # superior up
    sa = Plane("sagittal", shape, (3.0, 1.0, 1.5)).extract(vol, 3)
    assert sa.shape == (5, 6)
    assert sa[0, 0] == 3 and sa[0, 5] == 5 * 100 + 3  # anterior (y=0) on screen left


@pytest.mark.parametrize("orientation", ["axial", "coronal", "sagittal"])
def test_display_canonical_round_trip_and_spacing(orientation):
    p = Plane(orientation, (5, 6, 7), (3.0, 1.0, 1.5))
    zyx = np.array([2.0, 4.0, 3.0])
    X, Y = p.from_canonical(zyx)
    back = p.to_canonical(X, Y, zyx[p.axis])
    np.testing.assert_allclose(back, zyx)
    w, h = p.size
    sx, sy = p.pixel_spacing
    assert p.extent_mm == (w * sx, h * sy)
    expected = {"axial": (1.5, 1.0), "coronal": (1.5, 3.0), "sagittal": (1.0, 3.0)}[orientation]
    assert (sx, sy) == expected
