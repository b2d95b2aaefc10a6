"""Reports of a study: its numbers, figures and provenance as a PDF (and HTML) to file.

:func:`build_report` collects the sections (:mod:`.collect`), :func:`write_pdf` /
:func:`write_html` render them (:mod:`.render`), :func:`export_report` does both from a study
or a path, and :func:`report_job` runs it as a job for the GUI. No Qt.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

from ..jobs import CancelToken, Job, Progress, no_progress
from .collect import SECTION_BUILDERS, ReportContext, build_report, load_prediction, read_identity
from .model import RESEARCH_USE, Figure, Report, Section, Table
from .render import html_text, pdf_bytes, write_html, write_pdf

__all__ = ["SECTION_BUILDERS", "ReportContext", "build_report", "load_prediction", "read_identity", "RESEARCH_USE",
           "Figure", "Report", "Section", "Table", "html_text", "pdf_bytes", "write_html", "write_pdf",
           "export_report", "report_job"]


def export_report(study_or_path: Any, out: str | Path, *, html: bool | str | Path = False, identify: bool = False,
                  predictions: Sequence[Any] = (), progress: Progress | None = None,
                  cancel: CancelToken | None = None) -> dict[str, Path]:
    """Write the report of a study (a :class:`~engine.study.Study`, a study folder, or any
    path Intus opens: DICOM, NIfTI, DXA...) as a PDF at ``out``, and as HTML beside it
    (``html=True``: ``out`` with ``.html``) or at ``html`` (a path). ``predictions``:
    skeleton prediction dicts or folders (``intus predict skel`` output). Returns the paths
    written (``pdf``, ``html``)."""
    from ..study import Study

    progress = progress or no_progress()
    sources: list[Path] = []
    study = study_or_path
    if not isinstance(study, Study):
        from ..io import open_path

        path = Path(study_or_path)
        obj = open_path(path, cancel=cancel)
        if not isinstance(obj, Study):
            from ..dxa import DxaScan
            from ..image import Image
            from ..labels import LabelMap
            from ..mesh import Mesh

            s = Study(name=path.name)
            if isinstance(obj, DxaScan):
                s.dxa = obj
            elif isinstance(obj, Image):
                s.images.append(obj)
            elif isinstance(obj, LabelMap):
                s.labels.append(obj)
            elif isinstance(obj, Mesh):
                s.meshes.append(obj)
            obj = s
        study = obj
        if study.root is None:
            sources.append(path)
    preds = [load_prediction(p) if isinstance(p, (str, Path)) else p for p in predictions]
    rep = build_report(study, identify=identify, predictions=preds, sources=sources,
                       progress=progress.sub(0.0, 0.85), cancel=cancel)
    out = Path(out)
    written = {"pdf": write_pdf(rep, out)}
    if html:
        written["html"] = write_html(rep, out.with_suffix(".html") if html is True else Path(html))
    progress(1.0, f"report written: {out.name}")
    return written


def report_job(study: Any, out: str | Path, **kwargs: Any) -> Job[dict[str, Path]]:
    """:func:`export_report` as a :class:`~engine.jobs.Job` (progress + cancel)."""
    return Job("Export report", lambda progress, cancel: export_report(study, out, progress=progress,
                                                                       cancel=cancel, **kwargs))
