"""The jobs behind the fit panel and the phantom menu (Qt-free; torch and Anny are imported
inside the jobs only)."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from intus.engine.jobs import CancelToken, Job, Progress
from intus.engine.study import Study

from ..model.fitting.layers import fit_layers, unique_fit_name

FIT_TITLES = {"dxa": "Fit the body to the DXA scan", "mri": "Fit the body to the MRI skin",
              "mesh": "Register the body model to the mesh"}


def fit_study_job(study: Study, kind: str | None = None, item: str | None = None,
                  weights: dict[str, Any] | None = None) -> Job[tuple[Any, list]]:
    """Fit the body model to ``study`` (:func:`engine.fitting.run.fit_input` with ``kind``,
    ``item`` and ``weights``) after making sure the Anny cache exists
    (:func:`engine.body.cache.ensure_cache_job`: instant when built, else about a minute in a
    child process). Returns ``(BodyFitResult, layers)`` with the layers that show it
    (:func:`app.model.fitting.layers.fit_layers`), named apart from the study's earlier fits
    ("DXA body fit 2"); ``study`` itself is not changed."""
    weights = dict(weights or {})

    def run(progress: Progress, cancel: CancelToken) -> tuple[Any, list]:
        from intus.engine.body import cache
        from intus.engine.fitting import run as fitting

        cache.ensure_cache_job().fn(progress.sub(0.0, 0.1), cancel)
        cancel.raise_if_cancelled()
        result = fitting.fit_input(study, kind=kind, item=item, progress=progress.sub(0.1, 0.9),
                                   cancel=cancel, **weights)
        if weights:
            from intus.engine.segmentation.provenance import jsonable

            result.source["weights"] = jsonable(weights)
        result.name = unique_fit_name(result.name, (r.name for r in study.fits))  # beside the earlier fits
        cancel.raise_if_cancelled()
        layers = fit_layers(result, study, progress.sub(0.9, 1.0), cancel)
        return result, layers

    return Job(FIT_TITLES.get(kind or "", "Fit the body model"), run)


def phantom_job(folder: str | Path, seed: int = 0, sex: str | None = None) -> Job[Any]:
    """Write one anatomical phantom subject into ``folder``
    (:func:`engine.phantom.generate.make_phantom_study`) and prepare its document."""
    out = Path(folder)

    def run(progress: Progress, cancel: CancelToken) -> Any:
        from intus.engine.phantom import generate

        from ..model.document import build_document

        st = generate.make_phantom_study(out, seed=int(seed), sex=sex, progress=progress.sub(0.0, 0.9),
                                         cancel=cancel)
        return build_document(st, progress.sub(0.9, 1.0), cancel)

    return Job(f"phantom {seed}" + (f" ({sex})" if sex else ""), run)
