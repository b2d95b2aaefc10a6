"""How the patient lay for a scan, and whether a fitted body may be drawn on another scan.

A body fitted to one scan has that scan's posture: a fit to a supine DXA scan is a supine
body; drawn on the slices of a prone MRI it sits where a supine body would, which is not
where the prone body is (the back and front swap which side is pressed on the table, soft
tissue sags the other way). So a fit records the position of what it was fitted to
(``source["position"]``) and :func:`frame_conflicts` names the scans it does not match.

Positions: ``"supine"``, ``"prone"``, ``"left decubitus"``, ``"right decubitus"``, from the
DICOM Patient Position (0018,5100) (``HFS``/``FFS`` head/feet first supine, ``HFP``/``FFP``
prone, ``HFDL``/``FFDL``, ``HFDR``/``FFDR`` decubitus), kept by the DICOM reader as
``metadata["patient_position"]``, or an item's ``metadata["position"]`` in words (phantoms,
studies). Nothing known: ``None`` (no conflict can be claimed).
"""
from __future__ import annotations

from typing import Any

#: DICOM Patient Position codes -> position
DICOM_POSITIONS = {"HFS": "supine", "FFS": "supine", "HFP": "prone", "FFP": "prone",
                   "HFDL": "left decubitus", "FFDL": "left decubitus",
                   "HFDR": "right decubitus", "FFDR": "right decubitus"}
POSITIONS = ("supine", "prone", "left decubitus", "right decubitus")


def normalise_position(value: Any) -> str | None:
    """A position word from a DICOM code or a word (``"HFP"`` -> ``"prone"``); None if unknown."""
    if value is None:
        return None
    v = str(value).strip()
    if v.upper() in DICOM_POSITIONS:
        return DICOM_POSITIONS[v.upper()]
    low = v.lower()
    return low if low in POSITIONS else None


def position_of(item: Any) -> str | None:
    """The position of a scan: an :class:`~engine.image.Image` or a
    :class:`~engine.dxa.DxaScan` (its own metadata, then its soft-tissue image's); None for
    meshes and items that do not say."""
    sources = [getattr(item, "metadata", None)]
    soft = getattr(item, "soft", None)
    if soft is not None:
        sources.append(getattr(soft, "metadata", None))
    for md in sources:
        if not isinstance(md, dict):
            continue
        for key in ("position", "patient_position"):
            got = normalise_position(md.get(key))
            if got is not None:
                return got
    return None


def fitted_item(result: Any, study: Any) -> Any:
    """The study item a fit was fitted to (its DXA scan, the image or mesh its source names),
    or None."""
    if study is None:
        return None
    src = getattr(result, "source", {}) or {}
    if result.kind == "dxa":
        return study.dxa
    name = src.get("item") or src.get("input")
    pool = study.images if result.kind == "mri" else study.meshes
    return next((x for x in pool if x.name == name), None)


def fit_position(result: Any, study: Any = None) -> str | None:
    """The position of the body a fit made: recorded in ``result.source["position"]``, else
    the position of the study item it was fitted to (fits saved before they recorded it)."""
    got = normalise_position((getattr(result, "source", {}) or {}).get("position"))
    if got is not None:
        return got
    return position_of(fitted_item(result, study))


def frame_conflicts(result: Any, study: Any) -> list[str]:
    """One sentence per scan of ``study`` the fitted body is drawn on (its 3-D images, its DXA
    scan) that was taken in another position than the fit's: what a clinician should know
    before reading the overlay. Empty when the positions agree or are not known."""
    fitted = fit_position(result, study)
    if fitted is None or study is None:
        return []
    own = fitted_item(result, study)
    scans = [im for im in study.images if not im.is_2d]
    if study.dxa is not None:
        scans.append(study.dxa)
    out = []
    for scan in scans:
        if scan is own:
            continue
        pos = position_of(scan)
        if pos is not None and pos != fitted:
            name = f"DXA scan ({scan.soft.name})" if hasattr(scan, "soft") else repr(scan.name)
            out.append(f"{result.name} was fitted {fitted} but {name} was taken {pos}: the body is not "
                       f"where the patient lies on that scan (fit it to that scan instead)")
    return out
