"""The bone region R_B of a DXA scan: every pixel of the body the bone image shows as bone,
not only its brightest part.

OSSO's bone mask M_B (:func:`engine.segmentation.dxa.dxa_masks`) is the X % brightest
pixels of the bone image inside the skin mask M_S: where bones overlap, the dense ends of
long bones, the pelvis and spine. It leaves out most of the shafts of the leg and arm bones
(on the benchmark's phantoms the tibial shaft is outside M_B but for a line where the fibula
overlaps it, and so are the forearms' and hands' bones): fitted to M_B alone, a tibia slid
along its axis or shrunk keeps M_B covered, and the refinement cannot see it
(:mod:`.refine`). R_B is the bone image above a low threshold: a quarter of the way
(``fraction``) from the soft-tissue level of the bone image (the 30th percentile of its
pixels in M_S outside M_B) to M_B's threshold (its dimmest pixel), inside M_S, with M_B added
and components under ``min_component_px`` pixels removed, as for M_B.

R_B is what the refinement fits the bones' outlines to; M_B stays the mask of the thesis's
metrics (∩R, HD) and of the agreement map.
"""
from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError

#: R_B's threshold: this share of the way from the bone image's soft-tissue level to M_B's threshold
REGION_FRACTION = 0.25
#: the percentile (%) of the bone image over M_S outside M_B taken as its soft-tissue level
SOFT_PERCENTILE = 30.0


def bone_region_mask(bone_image: Any, skin_mask: Any, bone_mask: Any, fraction: float = REGION_FRACTION,
                     min_component_px: int = 50) -> NDArray[np.bool_]:
    """R_B ``(ny, nx)`` bool (module docstring) from the DXA bone image ``(ny, nx)`` (or
    ``(1, ny, nx)``; any unit, bone bright), the skin mask M_S and the bone mask M_B on its
    grid. Raises :class:`InputError` on mismatched shapes or an empty mask."""
    from ..segmentation.dxa import remove_small_components
    from .metrics import as_mask2d

    im = np.nan_to_num(np.asarray(bone_image, dtype=np.float64))
    if im.ndim == 3 and im.shape[0] == 1:
        im = im[0]
    if im.ndim != 2:
        raise InputError(f"the DXA bone image must be 2-D, got shape {im.shape}")
    ms = as_mask2d(skin_mask, "skin mask", im.shape)
    mb = as_mask2d(bone_mask, "bone mask", im.shape)
    if not mb.any():
        raise InputError("the DXA bone mask is empty: there is no bone to find the bone region from")
    if not 0.0 < float(fraction) < 1.0:
        raise InputError(f"the bone region's fraction must be in (0, 1), got {fraction}")
    soft = ms & ~mb
    level = float(np.percentile(im[soft], SOFT_PERCENTILE)) if soft.any() else float(im[ms].min())
    top = float(im[mb].min())
    region = ms & (im >= level + float(fraction) * (top - level))
    region, _ = remove_small_components(region | mb, int(min_component_px))
    return region | mb
