"""The layers that show a fitted body (Qt-free): its mesh, semi-transparent in 3-D and
outlined on every slice view, and for a DXA fit its agreement with the skin mask.

Layers made here carry ``fit_result`` (the :class:`~engine.fitting.store.BodyFitResult`,
:func:`is_fit_layer`). Several fits are shown side by side, each under its own name ("DXA
body fit", "DXA body fit 2": :func:`unique_fit_name`). A body fitted in another position than
a scan it is drawn on (a supine DXA fit over a prone MRI) carries ``frame_warnings``
(:func:`engine.fitting.frame.frame_conflicts`): the layer list shows them with a warning icon.
"""
from __future__ import annotations

from typing import Any

from intus.engine.colours import FIT, FIT_FLAGGED
from intus.engine.jobs import CancelToken, Progress, no_progress
from intus.engine.study import Study

from ..layers import LabelLayer, Layer, MeshLayer

#: colour of a fitted body (RGB), and of a fit flagged as failed (:mod:`engine.colours`)
FIT_COLOR = FIT
FLAGGED_COLOR = FIT_FLAGGED
#: opacity of the fitted body in the 3-D view (it is drawn over the volume)
FIT_OPACITY = 0.4
#: opacity of the agreement map over the DXA images
AGREEMENT_OPACITY = 0.35


def is_fit_layer(layer: Layer) -> bool:
    return getattr(layer, "fit_result", None) is not None


def unique_fit_name(name: str, taken: Any) -> str:
    """``name``, or ``"name 2"``, ``"name 3"``... -- the first not in ``taken`` (names)."""
    taken = set(taken)
    if name not in taken:
        return name
    n = 2
    while f"{name} {n}" in taken:
        n += 1
    return f"{name} {n}"


def fit_layers(result: Any, study: Study | None = None, progress: Progress | None = None,
               cancel: CancelToken | None = None) -> list[Layer]:
    """A :class:`MeshLayer` of the fitted body (opacity :data:`FIT_OPACITY`, outlined) and, for
    a DXA fit of a study with a DXA scan, a :class:`LabelLayer` of its agreement map (model
    only / mask only / both, against the skin mask the fit kept;
    :func:`engine.fitting.agreement.agreement_labelmap`). Heavy for DXA fits (rasterising):
    run in a job."""
    from intus.engine.fitting.frame import frame_conflicts

    progress = progress or no_progress()
    cancel = cancel or CancelToken()
    mesh = result.mesh
    mesh.color = FLAGGED_COLOR if result.flagged else FIT_COLOR
    body = MeshLayer(mesh, opacity=FIT_OPACITY, outline=True)
    body.fit_result = result
    body.frame_warnings = frame_conflicts(result, study)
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
    """Append :func:`fit_layers` of every fit of the study to a :class:`LayerList`, side by
    side (only the latest fit's agreement map shown: :func:`show_latest_agreement`); a fit
    that cannot be shown, or is shown over a scan taken in another position, becomes a
    warning of the study."""
    from intus.engine.errors import IntusError, JobCancelled

    progress = progress or no_progress()
    new: list[Layer] = []
    n = len(study.fits)
    for i, result in enumerate(study.fits):
        try:
            made = fit_layers(result, study, progress.sub(i / n, (i + 1) / n), cancel)
        except JobCancelled:
            raise
        except IntusError as e:
            study.warnings.append(f"the fit {result.name!r} cannot be shown: {e}")
            continue
        for layer in made:
            study.warnings.extend(getattr(layer, "frame_warnings", []))
            layers.append(layer)
        new += made
    show_latest_agreement(layers)
    return new


def show_latest_agreement(layers: Any) -> None:
    """Hide every fit's agreement map but the last one's (overlaid, they would mix)."""
    agreements = [l for l in layers if is_fit_layer(l) and l.kind == "labels"]
    for layer in agreements[:-1]:
        layer.visible = False
