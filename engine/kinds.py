"""One vocabulary for what Intus works on: the kinds of input a fit, a segmentation method or
a predictor takes.

* ``"dxa"`` -- a DXA scan (:class:`~engine.dxa.DxaScan`: soft-tissue and bone images);
* ``"mri"`` -- a 3-D image volume (:class:`~engine.image.Image`; MRI or CT);
* ``"mesh"`` -- a surface mesh (:class:`~engine.mesh.Mesh`, world LPS mm);
* ``"image"`` -- any image, 2-D or 3-D;
* ``"body_fit"`` -- a fitted body (:class:`~engine.fitting.base.BodyFit`), whose own ``kind``
  is the scan kind it was fitted to (``"dxa"``, ``"mri"`` or ``"mesh"``).

Older names are read as these (:func:`canonical`): ``"points"`` (the MRI fit's old
``fit.json`` kind) and ``"volume"`` (segmentation's) are ``"mri"``, ``"fitted_body"`` is
``"body_fit"``.
"""
from __future__ import annotations

from .errors import InputError

DXA, MRI, MESH, IMAGE, BODY_FIT = "dxa", "mri", "mesh", "image", "body_fit"
#: every kind, in menu order
KINDS = (BODY_FIT, DXA, MRI, MESH, IMAGE)
#: what a body is fitted to (a :class:`BodyFit`'s kind)
FIT_KINDS = (DXA, MRI, MESH)
#: old name -> kind
LEGACY = {"points": MRI, "volume": MRI, "fitted_body": BODY_FIT}
#: a few words for each kind (menus, errors)
TITLES = {BODY_FIT: "a fitted body", DXA: "a DXA scan", MRI: "a 3-D volume (MRI)", MESH: "a surface mesh",
          IMAGE: "an image"}


def canonical(kind: str, allowed: tuple[str, ...] = KINDS) -> str:
    """``kind`` in this vocabulary (old names mapped); :class:`InputError` for others."""
    k = LEGACY.get(str(kind), str(kind))
    if k not in allowed:
        raise InputError(f"unknown kind {kind!r}; known: {', '.join(allowed)}")
    return k
