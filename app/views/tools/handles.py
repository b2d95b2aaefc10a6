"""Drag handles on a skeleton prediction: its joint centres and bony landmarks, drawn on the
DXA view and the slice views, moved with the mouse to correct the prediction.

:class:`HandleTool` is a *passive* tool of the window's :class:`~.base.ToolHost` (asked on
every left press whatever tool is chosen): a press within :data:`PICK_PX` of a handle of the
selected skel prediction (the Layers panel's current bones layer, else the last one added)
owns the drag. While dragging, the handle follows the mouse in the view's plane (it keeps
its depth along the view's normal: its A-P position on the DXA) and the skeleton is
re-solved with every correction made so far (:class:`engine.skeleton.correct.SkeletonCorrector`:
pose and learned shape), on the GUI thread while a solve takes under :data:`LIVE_LIMIT_S`
(the bones follow the mouse), otherwise once on release in a job. A drag is one undo step:
Edit > Undo (Ctrl+Z) and Redo restore the bones, joints, pose and the corrections list
exactly (the arrays of before are kept, not recomputed). The corrections (point, target,
time) are kept in the prediction's result and provenance and so saved with the study and
listed in the report.

Handles are drawn only where they lie: on the DXA view all of them (projected A-P), on a
slice view those within :data:`SLICE_TOL_MM` of its slice. Joints are cyan, bony landmarks
magenta, the dragged one orange.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from PySide6.QtCore import QEvent, QObject, Qt, QTimer
from PySide6.QtGui import QAction
from vtkmodules.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray
from vtkmodules.vtkCommonCore import vtkPoints
from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData
from vtkmodules.vtkRenderingCore import vtkActor, vtkPolyDataMapper

from intus.engine.errors import IntusError

from ...model.layers import MeshGroupLayer
from ..slice_view import DRAG_THRESHOLD_PX
from .base import OVERLAY_Z, Tool, ToolEvent

log = logging.getLogger(__name__)

#: a press this close (widget px) to a handle takes it
PICK_PX = 8.0
#: a solve faster than this (s) runs on the GUI thread during the drag; slower: once, in a job
LIVE_LIMIT_S = 0.3
#: slice views show the handles within this distance (mm) of their slice
SLICE_TOL_MM = 6.0
JOINT_COLOR, LANDMARK_COLOR, ACTIVE_COLOR = (0.2, 0.9, 1.0), (1.0, 0.35, 0.85), (1.0, 0.55, 0.1)
JOINT_PX, LANDMARK_PX, ACTIVE_PX = 9.0, 7.0, 12.0


def skel_groups(layers) -> list[MeshGroupLayer]:
    """The layers showing a skeleton prediction's bones (a group whose prediction's result
    has joint centres)."""
    out = []
    for layer in layers:
        pred = getattr(layer, "prediction", None)
        res = getattr(pred, "result", None)
        if isinstance(layer, MeshGroupLayer) and isinstance(res, dict) and "joint_centres" in res:
            out.append(layer)
    return out


@dataclass
class _Snapshot:
    """What a correction changes in a prediction (arrays by reference: they are replaced,
    never written into)."""

    values: dict[str, Any]
    vertices: list[NDArray[np.float64]]
    provenance: Any
    warm: NDArray[np.float64] | None

    _KEYS = ("joint_centres", "landmarks_mm", "q", "pose", "skeleton", "corrections", "correction", "uncorrected")

    @classmethod
    def of(cls, pred: Any, corrector: Any) -> "_Snapshot":
        res = pred.result
        return cls({k: res[k] for k in cls._KEYS if k in res}, [m.vertices for m in res.get("bone_meshes") or []],
                   pred.provenance.get("corrections"), None if corrector is None else corrector._x.copy())

    def restore(self, pred: Any, corrector: Any) -> None:
        res = pred.result
        for k in self._KEYS:
            if k in self.values:
                res[k] = self.values[k]
            else:
                res.pop(k, None)
        for m, v in zip(res.get("bone_meshes") or [], self.vertices):
            m.vertices = v
        if self.provenance is None:
            pred.provenance.pop("corrections", None)
        else:
            pred.provenance["corrections"] = self.provenance
        if corrector is not None and self.warm is not None:
            corrector._x = self.warm.copy()


@dataclass
class CorrectionStep:
    """One drag: the prediction's layer, its state before and after."""

    layer: MeshGroupLayer
    before: _Snapshot
    after: _Snapshot
    name: str


class _ViewHandles:
    """The handle actors of one view: joints, landmarks, the active handle."""

    def __init__(self, view) -> None:
        self.view = view
        self.parts = {k: self._actor(view.renderer, c, s) for k, c, s in (
            ("joint", JOINT_COLOR, JOINT_PX), ("landmark", LANDMARK_COLOR, LANDMARK_PX),
            ("active", ACTIVE_COLOR, ACTIVE_PX))}
        #: what is drawn: names and canonical positions of the visible handles
        self.names: list[str] = []
        self.zyx = np.zeros((0, 3))

    @staticmethod
    def _actor(renderer, color, size) -> tuple[vtkPolyData, vtkActor]:
        poly = vtkPolyData()
        mapper = vtkPolyDataMapper()
        mapper.SetInputData(poly)
        mapper.ScalarVisibilityOff()
        actor = vtkActor()
        actor.SetMapper(mapper)
        p = actor.GetProperty()
        p.SetColor(*color)
        p.SetPointSize(size)
        p.LightingOff()
        actor.PickableOff()
        actor.SetVisibility(False)
        renderer.AddActor(actor)
        return poly, actor

    def set_points(self, part: str, xy: NDArray[np.float64]) -> None:
        poly, actor = self.parts[part]
        n = len(xy)
        pts = np.full((max(n, 1), 3), OVERLAY_Z, dtype=np.float32)
        if n:
            pts[:n, :2] = xy
        vp = vtkPoints()
        vp.SetData(numpy_to_vtk(pts, deep=True))
        cells = vtkCellArray()
        cells.SetData(numpy_to_vtkIdTypeArray(np.arange(n + 1, dtype=np.int64), deep=True),
                      numpy_to_vtkIdTypeArray(np.arange(n, dtype=np.int64), deep=True))
        poly.SetPoints(vp)
        poly.SetVerts(cells)
        poly.Modified()
        actor.SetVisibility(n > 0)

    def hide(self) -> None:
        for _, actor in self.parts.values():
            actor.SetVisibility(False)
        self.names, self.zyx = [], np.zeros((0, 3))


def _display_affine(pl) -> NDArray[np.float64]:
    """(2, 4): canonical (z, y, x) -> display mm (X, Y) of plane ``pl`` (an affine map)."""
    pts = np.vstack([np.zeros(3), np.eye(3)])
    out = np.array([np.asarray(pl.from_canonical(p), float) for p in pts])
    m = np.empty((2, 4))
    m[:, :3] = (out[1:] - out[0]).T
    m[:, 3] = out[0]
    return m


class HandleTool(Tool):
    """The handles of the selected skeleton prediction (see the module docstring); ``win``
    is the main window (its document, layer panel, views, job runner)."""

    name = "handles"
    title = "Skeleton handles"
    tip = "Drag a joint centre or bony landmark of the skeleton prediction to correct it"
    passive = True

    def __init__(self, win) -> None:
        super().__init__()
        self.win = win
        self.enabled = True
        self._views: dict[int, _ViewHandles] = {}
        self._correctors: dict[int, Any] = {}  # id(prediction) -> SkeletonCorrector
        self.undo_stack: list[CorrectionStep] = []
        self.redo_stack: list[CorrectionStep] = []
        self.dragging: str | None = None
        self._drag_target: NDArray[np.float64] | None = None
        self._solve_pending = False
        self._drag: dict[str, Any] | None = None
        #: seconds of each solve (GUI thread or job), the last first-solve included
        self.solve_seconds: list[float] = []
        self.solve_cpu_seconds: list[float] = []  # the same, CPU time of the solving thread
        self.moved_bones: list[int] = []  # bones whose vertices changed, per solve applied
        self.refresh_seconds: list[float] = []  # GUI-thread time of showing each change (3-D polydata)
        self._recent: list[tuple[Any, float]] = []
        #: how the last drag's final solve ran: "gui" or "job"
        self.last_path = ""
        self._busy: set[int] = set()  # id(prediction) of the corrections being solved in a job
        #: id(prediction) -> (point, target mm) of a correction being solved in a job (drawn there meanwhile)
        self._pending_move: dict[int, tuple[str, NDArray[np.float64]]] = {}
        #: ``fn(layer)`` after each change of a prediction shown (drag, undo, redo) / each new undo step
        self.changed_callbacks: list[Any] = []
        self.pushed_callbacks: list[Any] = []

    # -- the prediction --------------------------------------------------------------------
    def layer(self) -> MeshGroupLayer | None:
        """The skel prediction whose handles are shown: the current layer of the Layers
        panel (or its group) when it is one, else the last one in the layer list."""
        doc = self.win.doc
        groups = skel_groups(doc.layers)
        if not groups:
            return None
        cur = self.win.layer_panel.current_layer()
        cur = getattr(cur, "group", None) or cur
        return cur if cur in groups else groups[-1]

    def corrector(self, layer: MeshGroupLayer) -> Any:
        """The prediction's :class:`~engine.skeleton.correct.SkeletonCorrector` (made on
        first use, from the prediction as it was first seen: its uncorrected skeleton)."""
        from intus.engine.skeleton.correct import SkeletonCorrector

        pred = layer.prediction
        got = self._correctors.get(id(pred))
        if got is not None and got[0] is pred:
            return got[1]
        res = pred.result
        base = res.get("uncorrected") or res
        c = SkeletonCorrector(base.get("skeleton"), base.get("q"))
        self._correctors[id(pred)] = (pred, c)
        return c

    def points(self, layer: MeshGroupLayer) -> dict[str, tuple[str, NDArray[np.float64]]]:
        """``{name: (kind, world LPS mm)}``: the prediction's joint centres ("joint") and bony
        landmarks ("landmark"; from its skeleton when the result has none stored)."""
        res = layer.prediction.result
        out = {k: ("joint", np.asarray(v, float)) for k, v in res["joint_centres"].items()}
        lms = res.get("landmarks_mm")
        if lms is None and res.get("skeleton") is not None and "q" in res:
            sk = res["skeleton"]
            lms = {k: sk.world.apply_np(p) for k, p in sk.bony_points(res["q"]).items()}
            res["landmarks_mm"] = lms
        for k, v in (lms or {}).items():
            out[k] = ("landmark", np.asarray(v, float))
        return out

    # -- drawing ---------------------------------------------------------------------------
    def view_attached(self, view) -> None:
        if id(view) in self._views:
            return
        self._views[id(view)] = _ViewHandles(view)
        view.GetRenderWindow().AddObserver("StartEvent", lambda *_a, v=view: self._safe_update(v))

    def _safe_update(self, view) -> None:
        try:
            self.update_view(view)
        except Exception:  # handles must never break a view's rendering
            log.exception("skeleton handles of the %s view failed", getattr(view, "orientation", "?"))

    def update_view(self, view) -> None:
        """Place the handles of ``view`` (run before each of its renders)."""
        vh = self._views.get(id(view))
        if vh is None or not view.alive:
            return
        layer = self.layer() if self.enabled else None
        sc, pl = view.scene, view.plane
        if layer is None or not layer.visible or sc is None or pl is None or sc.empty:
            vh.hide()
            return
        pts = self.points(layer)
        names = list(pts)
        world = np.array([pts[k][1] for k in names])
        shown = (self.dragging, self._drag_target) if self.dragging is not None else self._pending_move.get(
            id(layer.prediction), (None, None))
        if shown[0] is not None and shown[1] is not None and shown[0] in pts:
            world[names.index(shown[0])] = shown[1]
        zyx = np.atleast_2d(sc.world_to_canonical(world))
        if not (sc.space == "dxa" and sc.shape is not None and sc.shape[0] == 1):
            depth_mm = np.abs(zyx[:, view.axis] - view.index) * float(sc.spacing_c[view.axis])
            keep = depth_mm <= max(SLICE_TOL_MM, float(sc.spacing_c[view.axis]))
        else:
            keep = np.ones(len(names), bool)
        aff = _display_affine(pl)
        xy = zyx @ aff[:, :3].T + aff[:, 3]
        kinds = np.array([pts[k][0] for k in names])
        active = np.array([k == shown[0] for k in names])
        vh.set_points("joint", xy[keep & (kinds == "joint") & ~active])
        vh.set_points("landmark", xy[keep & (kinds == "landmark") & ~active])
        vh.set_points("active", xy[keep & active])
        vh.names = [n for n, k in zip(names, keep) if k]
        vh.zyx = zyx[keep]

    def render_all(self) -> None:
        for vh in self._views.values():
            if vh.view.alive:
                vh.view.request_render()

    def handle_at(self, view, pos) -> str | None:
        """The name of the handle drawn within :data:`PICK_PX` of widget position ``pos``."""
        vh = self._views.get(id(view))
        if vh is None:
            return None
        self.update_view(view)
        best, best_d = None, PICK_PX
        for name, zyx in zip(vh.names, vh.zyx):
            p = view.widget_pos(zyx)
            d = float(np.hypot(p.x() - pos.x(), p.y() - pos.y()))
            if d <= best_d:
                best, best_d = name, d
        return best

    def widget_pos_of(self, view, name: str):
        """Where handle ``name`` is drawn in ``view`` (widget px), or None when not shown there."""
        vh = self._views.get(id(view))
        if vh is None:
            return None
        self.update_view(view)
        if name not in vh.names:
            return None
        return view.widget_pos(vh.zyx[vh.names.index(name)])

    # -- dragging --------------------------------------------------------------------------
    def press(self, ev: ToolEvent):
        if not self.enabled or ev.world is None:
            return None
        layer = self.layer()
        if layer is None or not layer.visible:
            return None
        name = self.handle_at(ev.view, ev.pos)
        if name is None:
            return None
        if id(layer.prediction) in self._busy:
            self.win.statusBar().showMessage("The last correction is still being solved", 5000)
            return True
        return self._drag_gen(layer, name, ev)

    def _drag_gen(self, layer: MeshGroupLayer, name: str, ev: ToolEvent):
        res = layer.prediction.result
        if (res.get("uncorrected") or res).get("skeleton") is None:  # reopened: the skeleton object is not saved
            self.rebuild(layer)
            return
        try:
            corrector = self.corrector(layer)
        except IntusError as e:
            self.win.statusBar().showMessage(f"Cannot correct {layer.name}: {e}", 10000)
            return
        from intus.engine.skeleton.correct import PointConstraint, corrections_of

        pred = layer.prediction
        start_point = self.points(layer)[name][1].copy()
        start_world = np.asarray(ev.world, float)
        orig = corrector.points_mm().get(name, start_point)
        before = _Snapshot.of(pred, corrector)
        base = corrections_of(pred.result)
        self.dragging, self._drag_target = name, start_point
        self._drag = {"layer": layer, "name": name, "base": base, "orig": orig}
        corrector.shape_jacobian()  # the first solve's set-up (once), before the mouse moves
        for child in layer.children:  # the 3-D polydata were made from these vertices
            child.cache.setdefault("vertices", child.mesh.vertices)
        self.render_all()
        finished = moved = False
        press_pos, view = ev.pos, ev.view
        try:
            while True:
                ev = yield
                moved = moved or (abs(ev.pos.x() - press_pos.x()) + abs(ev.pos.y() - press_pos.y())
                                  >= DRAG_THRESHOLD_PX)
                if ev.world is None or not moved:
                    if ev.type == "release":
                        finished = True
                        break
                    continue
                self._drag_target = start_point + (np.asarray(ev.world, float) - start_world)
                if ev.type == "release":
                    finished = True
                    break
                if self.live(corrector):
                    self._schedule_solve()
                else:
                    self.render_all()
        finally:
            target = self._drag_target
            self.dragging, self._drag_target, self._drag = None, None, None
            if finished and target is not None and float(np.linalg.norm(target - start_point)) > 1e-6:
                cons = base + [PointConstraint.at(name, target, orig)]
                if self.live(corrector):
                    self.last_path = "gui"
                    self._apply(layer, corrector.solve(cons), corrector)
                    self._push(layer, before, name)
                else:
                    self.last_path = "job"
                    self._solve_in_job(layer, corrector, cons, before, name)
            else:  # cancelled (Esc) or not moved: back to where it was
                before.restore(pred, corrector)
                self._refresh(layer)
                if finished and not moved:
                    view.set_cursor_at(press_pos)  # a click on a handle still sets the cursor
            self.render_all()

    def rebuild(self, layer: MeshGroupLayer) -> Any:
        """Make a reopened prediction correctable again: its skeleton (not saved with the study)
        is placed again by its predictor, with the settings it ran with, on the fitted body it
        ran on (a job); its saved corrections are then solved again on it. Returns the job
        handle (``None`` with a status message when the fit or the predictor is missing)."""
        from intus.engine.jobs import Job
        from intus.engine.skeleton.correct import SkeletonCorrector, apply_correction, corrections_of

        from ...model.document import input_candidates

        pred = layer.prediction
        key = id(pred)
        status = self.win.statusBar()
        wanted = str((pred.provenance.get("inputs") or {}).get("fitted_body", ""))
        fits = input_candidates(self.win.doc.study, "body_fit")
        fit = next((f for n, f in fits if n == wanted), fits[0][1] if len(fits) == 1 else None)
        try:
            predictor = self.win.registry.get(pred.predictor)
        except IntusError as e:
            status.showMessage(f"Cannot correct {layer.name}: {e}", 10000)
            return None
        if fit is None:
            status.showMessage(f"Cannot correct {layer.name}: the study lacks the fitted body it was predicted "
                               f"from ({wanted or 'unknown'}); run the skel predictor again", 10000)
            return None
        settings = dict(pred.settings)
        self._busy.add(key)
        status.showMessage(f"Placing the skeleton of {layer.name} again to correct it…", 10000)

        def fn(progress, cancel):
            out = predictor.predict({"fitted_body": fit}, settings, progress, cancel)
            if out.get("skeleton") is None:
                raise IntusError(f"the {pred.predictor} predictor gave no skeleton to correct")
            corrector = SkeletonCorrector(out["skeleton"], out["q"])
            cons = corrections_of(pred.result)
            return corrector, (corrector.solve(cons) if cons else corrector.original)

        def done(got) -> None:
            corrector, answer = got
            if pred not in self.win.doc.study.predictions:
                return
            saved_q = np.asarray((pred.result.get("uncorrected") or pred.result)["q"], float)
            drift = float(np.abs(saved_q - corrector.q0).max()) if saved_q.shape == corrector.q0.shape else np.inf
            if drift > 1e-6:
                log.warning("%s: the skeleton placed again differs from the saved prediction (pose %.2g)", layer.name,
                            drift)
            self._correctors[key] = (pred, corrector)
            if answer.constraints:
                pred.result["uncorrected"] = {"skeleton": corrector.skeleton, "q": corrector.q0.copy()}
                apply_correction(pred.result, answer)
            else:
                pred.result["skeleton"] = corrector.skeleton
            self._refresh(layer)
            status.showMessage(f"{layer.name} can be corrected: drag a joint or landmark", 8000)

        handle = self.win.run_job(Job(f"Prepare {layer.name} for correction", fn), done, "Skeleton correction failed")
        handle.ended.connect(lambda *_a: self._busy.discard(key))
        return handle

    def live(self, corrector: Any) -> bool:
        """Whether solves run on the GUI thread: the median of the last three solves (wall
        time) is under :data:`LIVE_LIMIT_S` (none yet: yes)."""
        recent = [t for c, t in self._recent if c is corrector][-3:]
        return not recent or float(np.median(recent)) < LIVE_LIMIT_S

    def _schedule_solve(self) -> None:
        if not self._solve_pending:
            self._solve_pending = True
            QTimer.singleShot(0, self._solve_now)

    def _solve_now(self) -> None:
        """The coalesced solve of a drag in progress (the latest mouse position)."""
        self._solve_pending = False
        d = self._drag
        if d is None or self._drag_target is None:
            return
        from intus.engine.skeleton.correct import PointConstraint

        layer = d["layer"]
        corrector = self.corrector(layer)
        try:
            answer = corrector.solve(d["base"] + [PointConstraint.at(d["name"], self._drag_target, d["orig"])])
        except IntusError as e:
            self.win.statusBar().showMessage(f"Correction failed: {e}", 10000)
            return
        self._apply(layer, answer, corrector, final=False)

    def _solve_in_job(self, layer, corrector, cons, before, name) -> None:
        from intus.engine.jobs import Job

        key = id(layer.prediction)

        def fn(progress, cancel):
            progress(0.1, f"correcting {name}")
            return corrector.solve(cons)

        def done(answer) -> None:
            self._busy.discard(key)
            self._pending_move.pop(key, None)
            if layer.prediction not in self.win.doc.study.predictions:
                return
            self._apply(layer, answer, corrector)
            self._push(layer, before, name)

        self._busy.add(key)
        self._pending_move[key] = (name, np.asarray(cons[-1].target_mm, float))

        def ended(*_a) -> None:  # also after an error
            self._busy.discard(key)
            self._pending_move.pop(key, None)
            self.render_all()

        handle = self.win.run_job(Job(f"Correct {name}", fn), done, "Skeleton correction failed")
        handle.ended.connect(ended)

    def _apply(self, layer: MeshGroupLayer, answer: Any, corrector: Any, final: bool = True) -> None:
        from intus.engine.skeleton.correct import apply_correction

        self.solve_seconds.append(answer.seconds)
        self.solve_cpu_seconds.append(answer.cpu_seconds)
        self._recent = self._recent[-8:] + [(corrector, answer.seconds)]
        pred = layer.prediction
        # the prediction before any correction (its skeleton object is not saved with the study)
        pred.result.setdefault("uncorrected", {"skeleton": corrector.skeleton, "q": corrector.q0.copy()})
        before = [m.vertices for m in pred.result.get("bone_meshes") or []]
        apply_correction(pred.result, answer)
        self.moved_bones.append(sum(1 for m, v in zip(pred.result.get("bone_meshes") or [], before) if m.vertices is not v))
        if answer.constraints:
            pred.provenance["corrections"] = [c.to_dict() for c in answer.constraints]
        else:
            pred.provenance.pop("corrections", None)
        self._refresh(layer, final)

    def _refresh(self, layer: MeshGroupLayer, final: bool = True) -> None:
        """Show the bones' new vertices: the 3-D view's polydata (during a drag, ``final``
        false, only while the 3-D view is on screen), the slice outlines (they follow the
        vertex arrays' identity) and the handles."""
        from ..vtk_utils import mesh_to_polydata

        t0 = time.perf_counter()
        v3 = getattr(self.win, "view3d", None)
        if v3 is not None and (final or v3.isVisible()):  # else brought up to date when the drag ends
            for child in layer.children:
                if child.cache.get("vertices") is child.mesh.vertices:
                    continue  # its polydata shows these vertices
                poly = mesh_to_polydata(child.mesh)
                child.cache["polydata"] = (id(child.mesh), poly)
                child.cache["vertices"] = child.mesh.vertices
                if child.uid in v3.mesh_actors:
                    v3.mesh_actors[child.uid].GetMapper().SetInputData(poly)
            v3.request_render(lazy=True)
        self.render_all()
        self.refresh_seconds.append(time.perf_counter() - t0)
        for fn in list(self.changed_callbacks):
            fn(layer)

    # -- history ---------------------------------------------------------------------------
    def _push(self, layer: MeshGroupLayer, before: _Snapshot, name: str) -> None:
        corrector = self.corrector(layer)
        self.undo_stack.append(CorrectionStep(layer, before, _Snapshot.of(layer.prediction, corrector), name))
        self.redo_stack.clear()
        self.win.doc.mark_modified()
        summary = layer.prediction.result.get("correction") or {}
        res_mm = (summary.get("residual_mm") or {}).get(name)
        self.win.statusBar().showMessage(
            f"{name} moved; skeleton solved again in {self.solve_seconds[-1]:.2f} s"
            + (f" ({res_mm:.1f} mm from where it was put)" if res_mm is not None else "")
            + f"; {len(summary.get('corrections') or [])} correction(s), Ctrl+Z undoes", 8000)
        for fn in list(self.pushed_callbacks):
            fn(layer)

    @property
    def can_undo(self) -> bool:
        return bool(self.undo_stack)

    @property
    def can_redo(self) -> bool:
        return bool(self.redo_stack)

    def _alive(self, step: CorrectionStep) -> bool:
        return step.layer in list(self.win.doc.layers)

    def undo(self) -> bool:
        """Undo the last correction (``False``: none)."""
        return self._replay(self.undo_stack, self.redo_stack, "before")

    def redo(self) -> bool:
        """Redo the last undone correction (``False``: none)."""
        return self._replay(self.redo_stack, self.undo_stack, "after")

    def _replay(self, source: list[CorrectionStep], target: list[CorrectionStep], state: str) -> bool:
        while source and not self._alive(source[-1]):
            source.pop()  # its layer was removed or another study opened
        if not source:
            return False
        step = source.pop()
        getattr(step, state).restore(step.layer.prediction, self._corrector_of(step.layer))
        target.append(step)
        self._refresh(step.layer)
        self.win.doc.mark_modified()
        return True

    def _corrector_of(self, layer: MeshGroupLayer) -> Any:
        got = self._correctors.get(id(layer.prediction))
        return got[1] if got is not None and got[0] is layer.prediction else None

    def forget(self) -> None:
        """Drop the history and the correctors (another study is shown)."""
        self.undo_stack.clear()
        self.redo_stack.clear()
        self._correctors.clear()


class _EscapeEndsDrag(QObject):
    """Esc in a slice view during a handle drag ends it (the host closes the drag: the
    prediction goes back to where it was); installed after the tool host, so it is asked first."""

    def __init__(self, tool: HandleTool) -> None:
        super().__init__(tool.win)
        self.tool = tool

    def eventFilter(self, obj, ev) -> bool:
        t = ev.type()
        if t not in (QEvent.ShortcutOverride, QEvent.KeyPress) or self.tool.dragging is None:
            return False
        if ev.key() != Qt.Key_Escape:
            return False
        if t == QEvent.ShortcutOverride:  # Esc is also the Navigate shortcut: the key must reach the view
            ev.accept()
            return True
        self.tool.win.tools.cancel_drag()
        self.tool.render_all()
        return True


def install_handles(win) -> HandleTool:
    """Add the :class:`HandleTool` to ``win.tools`` and share Edit > Undo / Redo (Ctrl+Z,
    Ctrl+Shift+Z) with the segment editor: each undoes the newer of the last correction and
    the last editor stroke. Edit > "Skeleton handles" shows / hides the handles."""
    tool = HandleTool(win)
    win.tools.add_tool(tool)
    tool.escape = _EscapeEndsDrag(tool)
    for v in win.all_slice_views:
        win.tools.attach_view(v)
        v.installEventFilter(tool.escape)
    win.handles = tool
    ed = win.editor
    # which history each undo step is in, in order ("editor" / "handles"): Ctrl+Z undoes the newest
    order: dict[str, list[str]] = {"undo": [], "redo": []}
    quiet = [False]

    def did(who: str) -> None:
        if not quiet[0]:
            order["undo"].append(who)
            order["redo"].clear()

    def pushed(_layer) -> None:
        did("handles")
        sync()

    ed.edited.connect(lambda _s, _b: did("editor"))
    tool.pushed_callbacks.append(pushed)

    def can(who: str, which: str) -> bool:
        if who == "handles":
            return tool.can_undo if which == "undo" else tool.can_redo
        e = ed.active.editor if ed.active is not None else None
        return e is not None and (e.can_undo if which == "undo" else e.can_redo)

    def next_of(which: str) -> str | None:
        """Whose step Undo / Redo ("undo" / "redo") replays now."""
        stack = order[which]
        while stack and not can(stack[-1], which):
            stack.pop()  # e.g. the edited label map is no longer the active one
        if stack:
            return stack[-1]
        return "handles" if can("handles", which) else "editor" if can("editor", which) else None

    def run(which: str) -> None:
        who = next_of(which)
        if who is None:
            return
        if order[which]:
            order[which].pop()
        order["redo" if which == "undo" else "undo"].append(who)
        if who == "handles":
            tool.undo() if which == "undo" else tool.redo()
        else:
            quiet[0] = True
            try:
                ed.undo() if which == "undo" else ed.redo()
            finally:
                quiet[0] = False
        sync()

    def sync(*_a) -> None:
        for which, act, stack in (("undo", ed.act_undo, tool.undo_stack), ("redo", ed.act_redo, tool.redo_stack)):
            who = next_of(which)
            act.setText(f"&{which.capitalize()} correction of {stack[-1].name}" if who == "handles" else
                        ed.undo_text() if which == "undo" else ed.redo_text())
            act.setEnabled(who is not None)

    undo, redo = (lambda: run("undo")), (lambda: run("redo"))
    for act, slot in ((ed.act_undo, undo), (ed.act_redo, redo)):
        act.triggered.disconnect()
        act.triggered.connect(lambda _c=False, slot=slot: slot())
    ed.state_changed.connect(sync)
    tool.changed_callbacks.append(lambda _l: sync())
    win.layer_panel.current_changed.connect(lambda _l: tool.render_all())
    win.act_skeleton_handles = a = QAction("Skeleton &handles", win)
    a.setCheckable(True)
    a.setChecked(True)
    a.setToolTip(HandleTool.tip)
    a.setStatusTip(HandleTool.tip)

    def toggled(on: bool) -> None:
        tool.enabled = bool(on)
        tool.render_all()

    a.toggled.connect(toggled)
    menu = getattr(win, "edit_menu", None)
    if menu is not None:
        menu.addSeparator()
        menu.addAction(a)
    sync()
    return tool

