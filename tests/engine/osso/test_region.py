"""The bone region R_B: the whole bone of a constructed bone image, not only its brightest
part (M_B), and inside the skin mask."""
from __future__ import annotations

import numpy as np
import pytest

from intus.engine.errors import InputError
from intus.engine.osso.region import REGION_FRACTION, bone_region_mask


def _scene(seed):
    """A body (rows 10-89, columns 10-69) of soft tissue (bone image ~0.05, noise 0.02) with
    two 'shafts' of bone (0.9) that overlap in a bright band (1.8), and a speck of bright
    noise outside the bones."""
    rng = np.random.default_rng(seed)
    im = 0.05 + 0.02 * rng.standard_normal((100, 80))
    ms = np.zeros((100, 80), bool)
    ms[10:90, 10:70] = True
    im[~ms] = 0.0
    shafts = np.zeros_like(ms)
    shafts[20:80, 25:33] = True
    shafts[20:80, 30:40] = True
    im[shafts] = 0.9
    im[20:80, 30:33] = 1.8  # the overlap: M_B
    im[50, 60] = 1.0  # a one-pixel speck in the soft tissue
    mb = np.zeros_like(ms)
    mb[20:80, 30:33] = True
    return im, ms, mb, shafts


@pytest.mark.parametrize("seed", [0, 1])
def test_the_bone_region_is_the_whole_bone_of_the_image_and_holds_the_bone_mask(seed):
    im, ms, mb, shafts = _scene(seed)
    r = bone_region_mask(im, ms, mb)
    assert np.array_equal(r, shafts)  # both shafts, not the speck (a small component)
    assert not (mb & ~r).any() and not (r & ~ms).any()
    # (1, ny, nx) input as the DXA images come
    assert np.array_equal(bone_region_mask(im[None], ms[None], mb[None]), r)
    # the threshold lies a quarter of the way from the soft tissue (~0.05) to M_B's dimmest pixel (1.8)
    thr = 0.05 + REGION_FRACTION * (1.8 - 0.05)
    dim = im.copy()
    dim[20:80, 25:30] = thr - 0.02  # the outer shaft now below the threshold
    assert np.array_equal(bone_region_mask(dim, ms, mb), shafts & ~(dim < thr))


def test_the_bone_region_refuses_an_empty_bone_mask_or_other_grids():
    im, ms, mb, _ = _scene(0)
    with pytest.raises(InputError, match="bone mask is empty"):
        bone_region_mask(im, ms, np.zeros_like(mb))
    with pytest.raises(InputError, match="skin mask"):
        bone_region_mask(im, ms[:50], mb)
    with pytest.raises(InputError, match="fraction"):
        bone_region_mask(im, ms, mb, fraction=1.5)
