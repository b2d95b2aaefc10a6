"""The Segmentation menu: the automatic methods of :data:`engine.segmentation.METHODS` run on
the open study as jobs (progress, cancel; the result becomes a label layer whose tooltip
shows its provenance), surfaces of the active label map (:mod:`engine.surface`, a job; the
meshes appear in the 3-D view) and their export as OBJ / PLY / STL in LPS mm."""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from intus.engine.errors import InputError, IntusError
from intus.engine.jobs import Job

from ..model.layers import LabelLayer, MeshLayer
from .files import snapshot

log = logging.getLogger(__name__)

SURFACE_FORMATS = ("ply", "obj", "stl")


def method_input_error(study, name: str) -> str | None:
    """Why method ``name`` cannot run on ``study`` (``None``: it can)."""
    from intus.engine.segmentation import resolve_input

    if study.is_empty:
        return "open a study first"
    try:
        resolve_input(study, name)
    except IntusError as e:
        return str(e)
    return None


def fill_segmentation_menu(win) -> None:
    """(Re)build ``win.segmentation_menu``: one entry per method, then the surface commands."""
    from intus.engine.segmentation import METHODS

    m = win.segmentation_menu
    m.clear()
    for name, method in METHODS.items():
        a = m.addAction(method.title + ("…" if name == "nnunet" else ""))
        a.setData(name)
        why = method_input_error(win.doc.study, name)
        a.setEnabled(why is None)
        a.setToolTip(why or f"{name}: runs as a job on the open study; the result becomes a label layer")
        a.triggered.connect(lambda _c=False, n=name: win.run_segmentation(n))
    m.addSeparator()
    lm = _active_labelmap(win)
    ok = lm is not None and lm.shape[0] > 1
    for text, slot in (("Make surface", win.make_surfaces), ("Export surfaces…", win.export_surfaces)):
        a = m.addAction(text)
        a.setEnabled(ok)
        a.setToolTip("meshes of the labels of the active label map" if ok else
                     "needs a 3-D label map being edited (or selected in the layer list)")
        a.triggered.connect(lambda _c=False, f=slot: f())


def segmentation_actions(win) -> dict[str, Any]:
    fill_segmentation_menu(win)
    return {a.data(): a for a in win.segmentation_menu.actions() if a.data()}


def run_segmentation(win, name: str, **params: Any):
    """Run method ``name`` on the open study as a job; returns its handle (``None`` when it
    cannot start). nnU-Net asks for a model folder unless ``model_folder`` is given."""
    from intus.engine.segmentation import METHODS, resolve_input, segment_job

    if name not in METHODS:
        win.report_error("Segmentation", InputError(f"unknown segmentation method {name!r}"))
        return None
    why = method_input_error(win.doc.study, name)
    if why:
        win.report_error(f"Cannot run {name}", InputError(why))
        return None
    if name == "nnunet" and "model_folder" not in params:
        folder = win.ask_model_folder()
        if not folder:
            return None
        params["model_folder"] = folder
    target: Any = win.doc.study
    item = resolve_input(win.doc.study, name) if METHODS[name].input_kind != "dxa" else None
    if getattr(item, "rgb", False):  # a colour image: run on the grayscale image the user picks
        from .. import dialogs

        ch = params.pop("channel", None)
        if ch is None:
            ch = dialogs.ask_channel(win, item.name, METHODS[name].title)
            if ch is None:
                return None
        try:
            target = item.grayscale(ch)
        except IntusError as e:
            win.report_error(f"Cannot run {name}", e)
            return None
    job = segment_job(target, name, **params)

    def produce(progress, cancel):
        lm = job.fn(progress, cancel)
        return lm, [LabelLayer(lm)]

    def added(_lm, layers) -> None:
        win.layer_panel.select(layers[0])
        log.info("%s: label map %s added", name, layers[0].name)

    return win.run_layer_job(job.name, produce, f"Segmentation {name} failed", on_added=added)


def _active_labelmap(win):
    ctl = win.editor
    if ctl.active is not None:
        return ctl.active.labelmap
    layer = win.layer_panel.current_layer()
    return layer.labelmap if isinstance(layer, LabelLayer) else None


def _surface_source(win):
    lm = _active_labelmap(win)
    if lm is None:
        raise InputError("no label map: edit one in the Segment Editor or select one in the layer list")
    if lm.shape[0] == 1:
        raise InputError(f"{lm.name} is a 2-D map: surfaces are made from 3-D label maps")
    if not lm.array.any():
        raise InputError(f"{lm.name} is empty: paint or segment something first")
    return snapshot(lm)


def make_surfaces(win, smoothing: int | None = None, decimate: float | None = None):
    """Meshes of every label of the active label map, as a job; they become mesh layers."""
    from intus.engine.surface import label_surfaces

    try:
        lm = _surface_source(win)
    except IntusError as e:
        win.report_error("Cannot make surfaces", e)
        return None
    opts = win.editor_panel.surface_options()
    if smoothing is not None:
        opts["smoothing"] = int(smoothing)
    if decimate is not None:
        opts["decimate"] = float(decimate)
    def produce(progress, cancel):
        progress(0.0, f"surfaces of {lm.name}")
        meshes = label_surfaces(lm, **opts)
        for mesh in meshes:
            mesh.name = f"{lm.name}: {mesh.name}"
        return meshes, [MeshLayer(mesh) for mesh in meshes]

    def added(meshes, _layers) -> None:
        log.info("surfaces of %s: %d mesh(es)", lm.name, len(meshes))

    return win.run_layer_job(f"surfaces of {lm.name}", produce, "Cannot make surfaces", on_added=added)


def export_surfaces(win, folder: str | Path | None = None, fmt: str | None = None):
    """Write one mesh file per label (LPS mm) into ``folder`` (asked for when not given)."""
    from intus.engine.surface import export_surfaces as write_all

    try:
        lm = _surface_source(win)
    except IntusError as e:
        win.report_error("Cannot export surfaces", e)
        return None
    if folder is None or fmt is None:
        target = win.ask_export_surfaces()
        if not target:
            return None
        folder, fmt = target
    opts = win.editor_panel.surface_options()
    out = Path(folder)

    def fn(progress, cancel):
        progress(0.0, f"surfaces of {lm.name}")
        return write_all(lm, out, str(fmt), **opts)

    def done(paths) -> None:
        log.info("exported %d surface(s) of %s to %s", len(paths), lm.name, out)
        win.statusBar().showMessage(f"Wrote {len(paths)} {str(fmt).upper()} file(s) to {out}", 5000)

    return win.run_job(Job(f"export surfaces of {lm.name}", fn), done, "Cannot export surfaces")
