"""Pixel spacings that the file did not state.

A DICOM image or DXA scan without PixelSpacing (and without ImagerPixelSpacing) is read
with 1 mm pixels and marked ``metadata["spacing_assumed"] = True`` (on the
:class:`~engine.image.Image`, and on the :class:`~engine.dxa.DxaScan` and both its
images; ``.spacing_assumed`` on either; kept by a study save). Every length, area and volume measured on it, and every body fit to it, is then
off by the unknown scale (a 3 mm pixel scan gives areas 9x too small), so measurements
refuse such items (:func:`require_stated_spacing`) until the user gives the spacing
(:func:`apply_pixel_spacing`).
"""
from __future__ import annotations

from typing import Any, Sequence

from ..dxa import DxaScan
from ..errors import InputError
from ..geometry import Geometry
from ..image import SPACING_ASSUMED, Image
from ..study import Study
from .raster import _check_spacing as check_spacing

__all__ = ["SPACING_ASSUMED", "is_spacing_assumed", "assumed_spacing_items",
           "require_stated_spacing", "apply_pixel_spacing"]


def is_spacing_assumed(item: Image | DxaScan | Any) -> bool:
    """Whether ``item`` (an image or a DXA scan; anything else: no) has a guessed 1 mm
    in-plane pixel spacing."""
    return isinstance(item, (Image, DxaScan)) and item.spacing_assumed


def assumed_spacing_items(study: Study) -> list[str]:
    """Names of the images (and ``"DXA scan"``) of ``study`` whose pixel spacing was assumed."""
    names = [im.name for im in study.images if is_spacing_assumed(im)]
    if study.dxa is not None and is_spacing_assumed(study.dxa):
        names.append("DXA scan")
    return names


def require_stated_spacing(study: Study, action: str) -> None:
    """Raise :class:`InputError` if ``action`` (e.g. ``"fit the body model"``) would measure
    an item of ``study`` whose pixel spacing the file does not state."""
    names = assumed_spacing_items(study)
    if names:
        raise InputError(
            f"cannot {action}: {', '.join(repr(n) for n in names)} has no PixelSpacing in its "
            "file, so its size in mm is unknown (it was read as 1 mm pixels); give the pixel "
            "spacing with --spacing ROW_MM COL_MM (from the scanner's protocol)")


def _respaced(g: Geometry, row: float, col: float) -> Geometry:
    """``g`` with the in-plane spacing (column = i, row = j) replaced; origin, direction and
    slice step (k) kept."""
    return Geometry(origin=g.origin, spacing=(col, row, float(g.spacing[2])), direction=g.direction)


def apply_pixel_spacing(study: Study, spacing: Sequence[float]) -> list[str]:
    """Give the items of ``study`` with an assumed spacing the user's ``spacing`` (row,
    column mm), in place; label maps on the same grid follow. Returns the items' names.

    Raises :class:`InputError` when no item has an assumed spacing (the files state
    theirs, which a user value must not silently replace).
    """
    row, col = check_spacing(spacing, None)
    names = assumed_spacing_items(study)
    if not names:
        raise InputError("--spacing is for images whose file has no PixelSpacing; these files "
                         "state their pixel spacing (see 'intus info')")
    old: list[Geometry] = []

    def fix(im: Image) -> None:
        old.append(im.geometry)
        im.geometry = _respaced(im.geometry, row, col)
        im.metadata.pop(SPACING_ASSUMED, None)
        im.metadata["spacing_given"] = [row, col]

    for im in study.images:
        if is_spacing_assumed(im):
            fix(im)
    if study.dxa is not None and is_spacing_assumed(study.dxa):
        fix(study.dxa.soft)
        fix(study.dxa.bone)
        study.dxa.metadata.pop(SPACING_ASSUMED, None)
        study.dxa.metadata["spacing_given"] = [row, col]
    for lab in study.labels:
        if any(lab.geometry.isclose(g) for g in old):
            lab.geometry = _respaced(lab.geometry, row, col)
    study.warnings.append(f"pixel spacing {row:g} x {col:g} mm (row x column) given by the user "
                          f"for {', '.join(names)}")
    return names

