"""What a report's section builders and figures share: the :class:`ReportContext` (study,
predictions, caches) and the study look-ups both need (the DXA fit, its masks and regions, the
projected bones), so :mod:`.collect` and :mod:`.figures` import this and not each other."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..dxa import DxaScan
from ..study import Study


def fmt(x: float | None, digits: int = 1) -> str:
    """A number as the report prints it (``-`` for a missing value)."""
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "-"
    return f"{x:.{digits}f}"


@dataclass
class ReportContext:
    """What the section builders see: the study, the skeleton predictions (dicts with
    ``joint_centres`` {name: (3,) mm}, optionally ``bone_meshes``, ``metrics``, ``name``),
    the source files to read the identity from, and caches shared between builders."""

    study: Study
    identify: bool = False
    predictions: list[dict[str, Any]] = field(default_factory=list)
    sources: list[Path] = field(default_factory=list)
    figures: bool = True
    cache: dict[str, Any] = field(default_factory=dict)

    def body_model(self, name: str) -> Any:
        """The body model a fit names (Anny), loaded once; ``None`` for another model."""
        if name != "anny":
            return None
        if "anny" not in self.cache:
            from ..body.anny_model import anny_model

            self.cache["anny"] = anny_model()
        return self.cache["anny"]


def fit_landmarks(ctx: ReportContext, fit: Any) -> dict[str, np.ndarray]:
    """Landmark joints ({name: (3,) LPS mm}) of a fitted body (its model's landmark indices)."""
    model = ctx.body_model(fit.model_name)
    if model is None:
        return {}
    joints = np.asarray(fit.joints, float)
    return {k: joints[j] for k, j in model.landmarks.items() if j < len(joints)}


def dxa_masks_of(ctx: ReportContext, dxa: DxaScan) -> tuple[np.ndarray, np.ndarray, str]:
    """(skin M_S, bone M_B) ``(ny, nx)`` bool masks and where they came from: the study's DXA
    mask label map (Body >= 1, Bone = 2) when it has one, else computed (OSSO thresholds)."""
    if "dxa_masks" not in ctx.cache:
        from ..fitting.run import study_dxa_mask

        lab = study_dxa_mask(ctx.study, dxa)
        if lab is None:
            from ..segmentation.dxa import dxa_masks

            lab, src = dxa_masks(dxa), "dxa-osso (computed for the report)"
        else:
            src = f"study label map {lab.name!r}"
        bone_v = next((x.value for x in lab.table if x.name.lower() == "bone"), 2)
        ctx.cache["dxa_masks"] = (lab.array[0] >= 1, lab.array[0] == bone_v, src)
    return ctx.cache["dxa_masks"]


def dxa_fit(ctx: ReportContext) -> Any:
    """The study's last DXA body fit, or None."""
    fits = [r for r in ctx.study.fits if r.kind == "dxa"]
    return fits[-1] if fits else None


def dxa_regions_of(ctx: ReportContext) -> Any:
    """:class:`.dxa_regions.DxaRegions` from the last DXA fit (None without one)."""
    if "dxa_regions" not in ctx.cache:
        from .dxa_regions import project_regions

        r = dxa_fit(ctx)
        model = ctx.body_model(r.fit.model_name) if r is not None else None
        regions = None
        if r is not None and model is not None and len(r.fit.vertices) == len(model.part_labels):
            skin, _, _ = dxa_masks_of(ctx, ctx.study.dxa)
            regions = project_regions(r.fit.vertices, model.part_labels, fit_landmarks(ctx, r.fit),
                                      ctx.study.dxa, skin)
        ctx.cache["dxa_regions"] = regions
    return ctx.cache["dxa_regions"]


def bone_silhouette(ctx: ReportContext, p: Mapping[str, Any]) -> np.ndarray | None:
    """The union of a prediction's bone meshes projected A-P on the study's DXA grid
    ``(ny, nx)`` bool (cached), or ``None`` without a DXA scan or bone meshes."""
    dxa = ctx.study.dxa
    meshes = [m for m in p.get("bone_meshes") or [] if len(getattr(m, "faces", ()))]
    if dxa is None or not meshes:
        return None
    key = ("bones_2d", id(p))
    if key not in ctx.cache:
        from ..mesh_slicing import projected_silhouette

        shape = tuple(dxa.soft.shape[1:])
        sil = np.zeros(shape, bool)
        for m in meshes:
            sil |= projected_silhouette(np.asarray(m.vertices, float), np.asarray(m.faces), dxa.geometry, shape)
        ctx.cache[key] = sil
    return ctx.cache[key]
