"""How a fitted body agrees with a DXA skin mask, as a label map for the viewer.

The agreement of a body fitted to a DXA scan is the projected model silhouette against the
skin mask M_S the fit used (kept with the fit: :attr:`~engine.fitting.dxa.DxaFit.skin_mask`),
pixel by pixel on the scan's grid: 1 model only, 2 mask only, 3 both (0 neither), with the
label table ``resources/labels/agreement.json``. Importing this module does not import torch.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from ..dxa import DxaScan
from ..errors import InputError
from ..jobs import CancelToken, Progress, no_progress
from ..labels import LabelMap, LabelTable
from ..mesh_slicing import projected_silhouette
from ..study import Study

if TYPE_CHECKING:
    from .store import BodyFitResult

#: agreement values (the label table's)
NEITHER, MODEL_ONLY, MASK_ONLY, BOTH = 0, 1, 2, 3


def dxa_skin_mask(dxa: DxaScan, study: Study | None = None, use_study_masks: bool = True,
                  progress: Progress | None = None, cancel: CancelToken | None = None
                  ) -> tuple[NDArray[np.bool_], str]:
    """The skin mask M_S ``(ny, nx)`` a DXA fit of ``dxa`` uses (as :func:`.run.fit_input`):
    the study's last DXA mask label map on the scan's grid, else
    :func:`engine.segmentation.dxa_masks`; and where it came from."""
    from .run import study_dxa_mask

    lab = study_dxa_mask(study, dxa) if use_study_masks else None
    if lab is not None:
        return lab.array[0] >= 1, f"study label map {lab.name!r}"
    from ..segmentation.dxa import dxa_masks

    lab = dxa_masks(dxa, progress=progress or no_progress(), cancel=cancel)
    return lab.array[0] >= 1, "dxa-osso (computed)"


def agreement_array(vertices: NDArray, faces: NDArray, dxa: DxaScan, mask: NDArray) -> NDArray[np.uint8]:
    """``(1, ny, nx)`` uint8: 1 where only the mesh's A-P projection covers a pixel, 2 only the
    mask, 3 both, 0 neither."""
    m = np.asarray(mask, bool)
    if m.ndim == 3 and m.shape[0] == 1:
        m = m[0]
    shape = tuple(dxa.soft.shape[1:])
    if m.shape != shape:
        raise InputError(f"the mask {m.shape} is not on the DXA grid {shape}")
    model = projected_silhouette(vertices, faces, dxa.geometry, shape)  # type: ignore[arg-type]
    return (model.astype(np.uint8) + 2 * m.astype(np.uint8))[None]


def agreement_labelmap(result: "BodyFitResult", dxa: DxaScan, mask: NDArray | None = None,
                       study: Study | None = None, progress: Progress | None = None,
                       cancel: CancelToken | None = None) -> LabelMap:
    """The agreement of a fitted body with the DXA skin mask as a :class:`LabelMap` on the
    scan's grid with the ``agreement`` table (model only / mask only / both), the fit's own
    IoU and the IoU measured here in the provenance.

    The mask is ``mask`` when given, else the one the fit used (``result.fit.skin_mask``, its
    provenance ``result.source["mask"]``); only a fit saved before fits kept their mask falls
    back to :func:`dxa_skin_mask` (the mask such a fit would find), and says so
    (``provenance["source"]``)."""
    source = str(result.source.get("mask", ""))
    if mask is None:
        mask = getattr(result.fit, "skin_mask", None)
    if mask is None:  # a fit saved without its mask
        computed = source.startswith("dxa-osso")  # the fit did not use a study mask
        mask, found = dxa_skin_mask(dxa, study, not computed, progress, cancel)
        source = f"{found} (looked up again: the fit was saved without its mask)"
    mesh = result.mesh
    arr = agreement_array(mesh.vertices, mesh.faces, dxa, mask)
    both = int(np.count_nonzero(arr == BOTH))
    union = int(np.count_nonzero(arr))
    prov = {"method": "fit-agreement", "fit": result.name, "kind": result.kind,
            "fit_iou": float(getattr(result.fit, "iou", float("nan"))),
            "measured": {"iou": both / union if union else 1.0,
                         "model_only_px": int(np.count_nonzero(arr == MODEL_ONLY)),
                         "mask_only_px": int(np.count_nonzero(arr == MASK_ONLY)), "both_px": both}}
    if source:
        prov["source"] = source
    return LabelMap(arr, dxa.geometry, LabelTable.named("agreement"), name=f"{result.name} agreement",
                    provenance=prov)
