"""Every result out of the GUI: the exports a layer offers (its context menu in the layer panel
and File > Export) and screenshots of a view.

What each layer offers (:func:`layer_exports`):

* a mesh (a fitted body, a surface): one file, PLY / OBJ / STL / GLB (LPS mm; GLB in glTF's
  axes and metres, :func:`engine.skeleton.export.write_glb`);
* a fitted body (``layer.fit_result``): also its landmark joints (JSON / CSV, LPS mm,
  :func:`engine.fitting.base.fit_landmarks`);
* a mesh group (a prediction's bones): one file per bone into a folder, or all bones merged
  into one file;
* a layer of a skeleton prediction (``layer.prediction``): the scaled OpenSim model
  (``.osim`` + ``Geometry/`` + ``.mot``, :func:`engine.skeleton.export.export_skeleton`) and the
  joint centres (JSON / CSV, LPS mm, :func:`engine.skeleton.export.write_points`).

The GUI only asks for the paths (``QFileDialog`` / ``QInputDialog``) and runs the engine's
writers as jobs; the file formats live in the engine, where ``intus predict`` writes the same
files (:func:`plugins.skel.predictor.export_result`).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np
from PySide6.QtWidgets import QFileDialog, QInputDialog, QMenu

from intus.engine.jobs import Job
from intus.engine.mesh import Mesh

from .model.layers import Layer, MeshGroupLayer, MeshLayer

MESH_FILTER = "PLY (*.ply);;OBJ (*.obj);;STL (*.stl);;glTF binary (*.glb)"
POINTS_FILTER = "JSON (*.json);;CSV (*.csv)"
#: screenshot sizes offered, as multiples of the view's size in pixels
SCALES = (1, 2, 4)


# -- engine calls (Qt-free, run in jobs) --------------------------------------------------------
def merged_mesh(meshes: list[Mesh], name: str = "merged") -> Mesh:
    """One mesh of many (vertices stacked, faces re-indexed; LPS mm)."""
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes])[:-1]
    return Mesh(np.concatenate([m.vertices for m in meshes]),
                np.concatenate([m.faces + o for m, o in zip(meshes, offsets)]), name=name)


def write_meshes(meshes: list[Mesh], path: str | Path) -> Path:
    """``meshes`` into one file by its suffix: ``.glb`` a node per mesh, else merged into one
    mesh (:func:`merged_mesh`) written by :func:`engine.io.mesh.write_mesh`."""
    from intus.engine.io.mesh import write_mesh
    from intus.engine.skeleton.export import write_glb

    p = Path(path)
    if p.suffix.lower() == ".glb":
        return write_glb(meshes, p)
    write_mesh(meshes[0] if len(meshes) == 1 else merged_mesh(meshes, p.stem), p)
    return p


def _prediction_of(layer: Layer) -> Any:
    """The prediction ``layer`` (or its group) belongs to, else ``None``."""
    return getattr(layer, "prediction", None) or getattr(getattr(layer, "group", None), "prediction", None)


def skeleton_result(layer: Layer) -> dict[str, Any] | None:
    """The skeleton prediction's result ``layer`` belongs to (with a ``skeleton`` rig and
    ``joint_centres``), else ``None``."""
    result = getattr(_prediction_of(layer), "result", None)
    return result if isinstance(result, dict) and "joint_centres" in result else None


def export_osim(result: dict[str, Any], folder: str | Path, name: str = "skel", predictor: Any = None
                ) -> dict[str, Any]:
    """``<name>.osim`` (+ ``Geometry/``) and ``<name>.mot`` of a skeleton prediction into
    ``folder`` (no bone meshes: those are their own export); the model and pose are
    :func:`engine.predictors.opensim_model` of the prediction's ``predictor`` (OSSO: refined)."""
    from intus.engine.errors import InputError
    from intus.engine.predictors import opensim_model
    from intus.engine.skeleton.export import write_mot, write_osim

    if "skeleton" not in result:
        raise InputError("this prediction has no OpenSim model (a published-SKEL prediction, or one "
                         "reopened from a study: its .osim is in the study's predictions/ folder)", folder)
    skeleton, q = opensim_model(predictor, result)
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    qs = np.atleast_2d(np.asarray(q, float))
    return {"osim": write_osim(skeleton, out / f"{name}.osim", name=name, exact_at=qs[0]),
            "mot": write_mot(out / f"{name}.mot", qs, name=name)}


def _predictor_of(win: Any, layer: Layer) -> Any:
    """The registered predictor that made the layer's prediction (None if it is not installed)."""
    name = getattr(_prediction_of(layer), "predictor", None)
    from intus.engine.errors import ModelError

    try:
        return win.registry.get(name) if name else None
    except ModelError:  # not installed here: the result's own skeleton
        return None


def screenshot(view: Any, path: str | Path, scale: int = 1) -> Path:
    """PNG of a VTK view (slice or 3-D) at ``scale`` times its size in pixels
    (``vtkWindowToImageFilter``); on the GUI thread (it renders)."""
    from vtkmodules.vtkIOImage import vtkPNGWriter
    from vtkmodules.vtkRenderingCore import vtkWindowToImageFilter

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    rw = view.GetRenderWindow()
    rw.Render()
    grab = vtkWindowToImageFilter()
    grab.SetInput(rw)
    grab.SetScale(int(scale), int(scale))
    grab.SetInputBufferTypeToRGB()
    grab.ReadFrontBufferOff()
    grab.Update()
    w = vtkPNGWriter()
    w.SetFileName(str(p))
    w.SetInputConnection(grab.GetOutputPort())
    w.Write()
    rw.Render()
    return p


# -- the GUI side -------------------------------------------------------------------------------
def _save_path(win: Any, title: str, default: str, filt: str) -> Path | None:
    path, _ = QFileDialog.getSaveFileName(win, title, default, filt)
    return Path(path) if path else None


def _folder(win: Any, title: str) -> Path | None:
    path = QFileDialog.getExistingDirectory(win, title)
    return Path(path) if path else None


def _run(win: Any, name: str, fn: Callable[[], Any]) -> Any:
    def job(progress, cancel):
        out = fn()
        progress(1.0, f"{name}: written")
        return out

    return win.run_job(Job(name, job), lambda out: win.statusBar().showMessage(f"{name}: written", 5000),
                       f"Cannot {name}")


def export_mesh(win: Any, layer: Layer, path: str | Path | None = None) -> Any:
    """A mesh layer (or a group, merged) into one file (PLY / OBJ / STL / GLB, by suffix)."""
    meshes = [m.mesh for m in ([layer] if isinstance(layer, MeshLayer) else layer.children)]
    path = path or _save_path(win, f"Export {layer.name}", f"{_stem(layer)}.ply", MESH_FILTER)
    if path is None:
        return None
    return _run(win, f"export {layer.name}", lambda: write_meshes(meshes, path))


def export_bones(win: Any, layer: MeshGroupLayer, folder: str | Path | None = None,
                 fmt: str | None = None) -> Any:
    """A mesh group's parts, one file per part (``<name>.<fmt>``; GLB: one file of all)."""
    from intus.engine.skeleton.export import MESH_FORMATS, write_bone_meshes

    if fmt is None:
        fmt, ok = QInputDialog.getItem(win, "Export bones", "Format (LPS mm):", list(MESH_FORMATS), 0, False)
        if not ok:
            return None
    folder = folder or _folder(win, "Export bones into folder")
    if folder is None:
        return None
    meshes = list(layer.meshes)
    return _run(win, f"export {layer.name}", lambda: write_bone_meshes(meshes, folder, (fmt,)))


def export_model(win: Any, layer: Layer, folder: str | Path | None = None) -> Any:
    """The scaled OpenSim model (``.osim`` + ``.mot``) of the layer's skeleton prediction."""
    result = skeleton_result(layer)
    folder = folder or _folder(win, "Export OpenSim model into folder")
    if result is None or folder is None:
        return None
    predictor = _predictor_of(win, layer)
    name = getattr(predictor, "name", None) or "skel"
    return _run(win, "export the OpenSim model", lambda: export_osim(result, folder, name, predictor))


def export_joints(win: Any, layer: Layer, path: str | Path | None = None) -> Any:
    """The joint centres of the layer's skeleton prediction (JSON / CSV by suffix, LPS mm)."""
    from intus.engine.skeleton.export import write_points

    result = skeleton_result(layer)
    path = path or _save_path(win, "Export joint centres", "joints.json", POINTS_FILTER)
    if result is None or path is None:
        return None
    joints = dict(result["joint_centres"])
    return _run(win, "export the joint centres", lambda: write_points(joints, path))


def export_landmarks(win: Any, layer: Layer, path: str | Path | None = None) -> Any:
    """The fitted body's landmark joints (JSON / CSV by suffix, LPS mm;
    :func:`engine.fitting.base.fit_landmarks`)."""
    from intus.engine.fitting.base import fit_landmarks
    from intus.engine.skeleton.export import write_points

    fit = getattr(getattr(layer, "fit_result", None), "fit", None)
    path = path or _save_path(win, "Export landmarks", "landmarks.json", POINTS_FILTER)
    if fit is None or path is None:
        return None
    return _run(win, "export the landmarks", lambda: write_points(fit_landmarks(fit), path))


def views(win: Any) -> dict[str, Any]:
    """The views a screenshot can be taken of, by name."""
    out = {v.orientation if hasattr(v, "orientation") else str(n): v for n, v in enumerate(win.slice_views)}
    out["3-D"] = win.view3d
    for n, v in enumerate(win.dxa_view.views):
        out[f"DXA {n + 1}"] = v
    return out


def export_screenshot(win: Any, view: Any = None, scale: int | None = None,
                      path: str | Path | None = None) -> Path | None:
    """A PNG of a view at 1x / 2x / 4x its size (asked for what is not given)."""
    named = views(win)
    if view is None:
        name, ok = QInputDialog.getItem(win, "Screenshot", "View:", list(named), 0, False)
        if not ok:
            return None
        view = named[name]
    if scale is None:
        text, ok = QInputDialog.getItem(win, "Screenshot", "Size:",
                                        [f"{s}x ({view.width() * s} x {view.height() * s} px)" for s in SCALES],
                                        0, False)
        if not ok:
            return None
        scale = int(text.split("x", 1)[0])
    path = path or _save_path(win, "Save screenshot", "view.png", "PNG (*.png)")
    if path is None:
        return None
    out = screenshot(view, path, scale)
    win.statusBar().showMessage(f"screenshot written: {out}", 5000)
    return out


def _stem(layer: Layer) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in layer.name) or "mesh"


def layer_exports(win: Any, layer: Layer | None) -> list[tuple[str, Callable[[], Any]]]:
    """``(menu text, action)`` of every export ``layer`` offers (see the module docstring)."""
    if layer is None:
        return []
    out: list[tuple[str, Callable[[], Any]]] = []
    if isinstance(layer, MeshLayer):
        out.append((f"Export {layer.name} (PLY / OBJ / STL / GLB)…", lambda: export_mesh(win, layer)))
    if isinstance(layer, MeshGroupLayer):
        out.append((f"Export {layer.name}, one file per part…", lambda: export_bones(win, layer)))
        out.append((f"Export {layer.name} as one file…", lambda: export_mesh(win, layer)))
    if isinstance(layer, MeshLayer) and getattr(layer, "fit_result", None) is not None:
        out.append(("Export landmarks of the fitted body (JSON / CSV)…", lambda: export_landmarks(win, layer)))
    result = skeleton_result(layer)
    if result is not None:
        if "skeleton" in result:
            out.append(("Export scaled OpenSim model (.osim + .mot)…", lambda: export_model(win, layer)))
        out.append(("Export joint centres (JSON / CSV)…", lambda: export_joints(win, layer)))
    return out


def fill_menu(menu: QMenu, win: Any, layer: Layer | None, *, screenshot_entry: bool = True) -> None:
    """Fill ``menu`` with ``layer``'s exports (:func:`layer_exports`) and a screenshot entry."""
    menu.clear()
    for text, fn in layer_exports(win, layer):
        menu.addAction(text, fn)
    if screenshot_entry:
        if menu.actions():
            menu.addSeparator()
        menu.addAction("Screenshot of a view (PNG)…", lambda: export_screenshot(win))
