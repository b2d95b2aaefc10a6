"""The layers that show a fitted body (Qt-free): its mesh, semi-transparent in 3-D and
outlined on every slice view, and for a DXA fit its agreement with the skin mask.

Layers made here carry ``fit_result`` (the :class:`~engine.fitting.store.BodyFitResult`) so
a new fit replaces them (:func:`is_fit_layer`).
"""
from __future__ import annotations

from typing import Any

from intus.engine.jobs import CancelToken, Progress, no_progress
from intus.engine.study import Study

from ..layers import LabelLayer, Layer, MeshLayer

#: colour of a fitted body (RGB), and of a fit flagged as failed
FIT_COLOR = (250, 205, 50)
FLAGGED_COLOR = (240, 80, 200)
#: opacity of the fitted body in the 3-D view (it is drawn over the volume)
FIT_OPACITY = 0.4
#: opacity of the agreement map over the DXA images
AGREEMENT_OPACITY = 0.35


def is_fit_layer(layer: Layer) -> bool:
    return getattr(layer, "fit_result", None) is not None


def fit_layers(result: Any, study: Study | None = None, progress: Progress | None = None,
               cancel: CancelToken | None = None) -> list[Layer]:
    """A :class:`MeshLayer` of the fitted body (opacity :data:`FIT_OPACITY`, outlined) and, for
    a DXA fit of a study with a DXA scan, a :class:`LabelLayer` of its agreement map (model
    only / mask only / both, against the skin mask the fit kept;
    :func:`engine.fitting.agreement.agreement_labelmap`). Heavy for DXA fits (rasterising):
    run in a job."""
    progress = progress or no_progress()
    cancel = cancel or CancelToken()
    mesh = result.mesh
    mesh.color = FLAGGED_COLOR if result.flagged else FIT_COLOR
    body = MeshLayer(mesh, opacity=FIT_OPACITY, outline=True)
    body.fit_result = result
    out: list[Layer] = [body]
    dxa = study.dxa if study is not None else None
    if result.kind == "dxa" and dxa is not None:
        from intus.engine.fitting.agreement import agreement_labelmap

        progress(0.2, "agreement with the skin mask")
        lab = agreement_labelmap(result, dxa, study=study, progress=progress.sub(0.2, 0.9), cancel=cancel)
        agree = LabelLayer(lab, opacity=AGREEMENT_OPACITY)
        agree.fit_result = result
        out.append(agree)
    progress(1.0, "fit layers ready")
    return out


def add_fit_layers(layers: Any, study: Study, progress: Progress | None = None,
                   cancel: CancelToken | None = None) -> list[Layer]:
    """Append :func:`fit_layers` of the study's latest fit to a :class:`LayerList`; a fit
    that cannot be shown becomes a warning of the study instead of an error."""
    from intus.engine.errors import IntusError, JobCancelled

    try:
        new = fit_layers(study.fits[-1], study, progress, cancel)
    except JobCancelled:
        raise
    except IntusError as e:
        study.warnings.append(f"the fit {study.fits[-1].name!r} cannot be shown: {e}")
        return []
    for layer in new:
        layers.append(layer)
    return new
