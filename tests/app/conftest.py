"""Fixtures of the viewer tests: small synthetic studies built in memory, a main window
with private settings and an injectable predictor registry."""
from __future__ import annotations

import os

os.environ.setdefault("QT_QPA_PLATFORM", "xcb")

import numpy as np
import pytest

from intus.engine.dxa import DxaScan, coronal_geometry
from intus.engine.geometry import Geometry
from intus.engine.image import Image
from intus.engine.labels import LabelMap, LabelTable
from intus.engine.study import Study
from intus.engine.surface import mask_surface

#: voxel grid of the synthetic volume: array [k, j, i], stored "RAS-like" (i -> R, j -> A)
SHAPE = (20, 36, 30)
SPACING = (1.5, 1.0, 3.0)  # (i, j, k) mm
DIRECTION = np.diag([-1.0, -1.0, 1.0])
ORIGIN = (40.0, 30.0, -25.0)


def volume_geometry() -> Geometry:
    return Geometry(origin=ORIGIN, spacing=SPACING, direction=DIRECTION)


def body_mask(shape=SHAPE) -> np.ndarray:
    k, j, i = np.indices(shape, dtype=np.float64)
    c = (np.array(shape) - 1) / 2.0
    r = np.array(shape) * 0.42
    return ((k - c[0]) / r[0]) ** 2 + ((j - c[1]) / r[1]) ** 2 + ((i - c[2]) / r[2]) ** 2 <= 1.0


def make_volume_study(with_mesh: bool = True) -> Study:
    """An ellipsoid body (value 100 + a gradient along i) on an anisotropic, flipped grid,
    with an organ label (value 2, inside) and the body's surface mesh."""
    g = volume_geometry()
    mask = body_mask()
    k, j, i = np.indices(SHAPE)
    vol = np.where(mask, 100 + 2 * i + j, 0).astype(np.int16)
    organ = np.zeros(SHAPE, dtype=np.uint8)
    kc, jc, ic = (np.array(SHAPE) - 1) // 2
    organ[kc - 3:kc + 4, jc - 4:jc + 5, ic - 4:ic + 5] = 2
    st = Study(name="synthetic")
    st.images.append(Image(vol, g, name="MRI", modality="MR"))
    st.labels.append(LabelMap(organ, g, LabelTable.named("tissues"), name="tissues"))
    if with_mesh:
        st.meshes.append(mask_surface(mask, g, name="body", color=(230, 120, 40)))
    return st


def make_dxa_study() -> Study:
    """A DXA scan (bone: a bright vertical bar; soft: a rounded body) with a label map
    holding the body outline (value 1, blue) on the DXA grid."""
    ny, nx = 60, 40
    rows, cols = np.indices((ny, nx))
    soft = np.where(((rows - 30) / 27.0) ** 2 + ((cols - 20) / 15.0) ** 2 <= 1, 800.0, 50.0)
    bone = np.full((ny, nx), 100.0)
    bone[8:52, 17:23] = 1500.0
    g = coronal_geometry((2.0, 1.5), origin=(-30.0, 0.0, 60.0))
    dxa = DxaScan(Image(soft[None], g, name="DXA soft tissue", modality="DXA"),
                  Image(bone[None], g, name="DXA bone", modality="DXA"), sex="F")
    mask = np.zeros((1, ny, nx), dtype=np.uint8)
    mask[0, 40:56, 5:15] = 1
    st = Study(name="dxa", dxa=dxa)
    st.labels.append(LabelMap(mask, g, LabelTable.named("dxa"), name="masks"))
    return st


@pytest.fixture
def volume_study() -> Study:
    return make_volume_study()


@pytest.fixture
def volume_study_no_mesh() -> Study:
    return make_volume_study(with_mesh=False)


@pytest.fixture
def dxa_study() -> Study:
    return make_dxa_study()


@pytest.fixture(scope="session", autouse=True)
def _private_recovery_dir(tmp_path_factory):
    """Editor recovery files of GUI tests go to a private folder: a main window offers to
    restore what it finds there on first show, and must never find a user's files."""
    old = os.environ.get("INTUS_RECOVERY_DIR")
    os.environ["INTUS_RECOVERY_DIR"] = str(tmp_path_factory.mktemp("recovery"))
    yield
    if old is None:
        os.environ.pop("INTUS_RECOVERY_DIR", None)
    else:
        os.environ["INTUS_RECOVERY_DIR"] = old


@pytest.fixture(autouse=True)
def _default_answers(request, monkeypatch):
    """The main window's modal questions about the open study (save / discard / cancel on
    close; add to it / close it on open) answer "discard" and "close" -- what the window did
    before it asked -- unless a test asks for ``real_questions`` (and answers them by
    patching ``QMessageBox.exec``): no test can hang on a question nobody answers."""
    if "real_questions" in request.fixturenames:
        return
    from intus.app.main_window import MainWindow

    monkeypatch.setattr(MainWindow, "ask_save_study", lambda self: "discard")
    monkeypatch.setattr(MainWindow, "ask_add_or_close", lambda self, p: "close")


@pytest.fixture
def real_questions():
    """Keep the main window's real questions (see ``_default_answers``)."""


@pytest.fixture(scope="module")
def _module_window(qapp, tmp_path_factory):
    """One main window per test module (creating the VTK views costs about half a second)."""
    from PySide6.QtCore import QSettings
    from PySide6.QtTest import QTest

    from intus.app.main_window import MainWindow
    from intus.engine.predictors import Registry

    settings = QSettings(str(tmp_path_factory.mktemp("settings") / "intus.ini"), QSettings.IniFormat)
    win = MainWindow(registry=Registry(), settings=settings)
    win.resize(1100, 800)
    win.show()
    QTest.qWaitForWindowExposed(win)
    yield win
    win.doc.mark_saved(win.doc.revision)  # tests leave studies unsaved: no question at the end
    win.close()  # shuts the VTK views down while the X server is still there
    win.deleteLater()
    qapp.processEvents()


@pytest.fixture
def window(_module_window, qtbot):
    """The module's main window, reset: empty document, default layout, private settings,
    an empty predictor registry, no notifications."""
    from intus.app.model.document import Document
    from intus.engine.predictors import Registry

    win = _module_window
    win.runner.cancel_all()
    win.runner.wait(5000)
    qtbot.wait(1)
    for box in list(win._boxes):
        box.close()
    win.notifications.clear()
    win.settings.clear()
    win._registry = Registry()
    win.act_volume.setChecked(False)
    win.act_slices3d.setChecked(True)
    win.set_dxa_mode("bone")
    if win._maximized is not None:
        win.toggle_maximize(win._maximized)
    win.set_document(Document.empty())
    yield win
    win.runner.cancel_all()
    win.runner.wait(5000)
    qtbot.wait(1)

class Ui:
    """Helpers to drive views with real Qt events and read their pixels back."""

    @staticmethod
    def grab(view) -> np.ndarray:
        """(h, w, 3) uint8 pixels of a VTK view, row 0 at the top."""
        from intus.app.views.vtk_utils import grab_pixels

        view.render_now()
        return grab_pixels(view.GetRenderWindow())

    @staticmethod
    def pixel(view, pos) -> np.ndarray:
        px = Ui.grab(view)
        return px[int(round(pos.y())), int(round(pos.x()))].astype(int)

    @staticmethod
    def mouse(view, kind: str, pos, button=None, buttons=None, modifiers=None) -> None:
        from PySide6.QtCore import QEvent, QPointF, Qt
        from PySide6.QtGui import QMouseEvent
        from PySide6.QtWidgets import QApplication

        t = {"press": QEvent.MouseButtonPress, "release": QEvent.MouseButtonRelease,
             "move": QEvent.MouseMove}[kind]
        button = Qt.NoButton if button is None else button
        buttons = (button if kind == "press" else Qt.NoButton) if buttons is None else buttons
        p = QPointF(pos)
        ev = QMouseEvent(t, p, view.mapToGlobal(p), button, buttons, modifiers or Qt.NoModifier)
        QApplication.sendEvent(view, ev)

    @staticmethod
    def drag(view, start, end, button, steps: int = 5) -> None:
        from PySide6.QtCore import QPointF

        Ui.mouse(view, "press", start, button)
        for n in range(1, steps + 1):
            p = QPointF(start) + (QPointF(end) - QPointF(start)) * (n / steps)
            Ui.mouse(view, "move", p, buttons=button)
        Ui.mouse(view, "release", end, button, buttons=None)

    @staticmethod
    def click(view, pos) -> None:
        from PySide6.QtCore import Qt

        Ui.mouse(view, "press", pos, Qt.LeftButton)
        Ui.mouse(view, "release", pos, Qt.LeftButton)

    @staticmethod
    def wheel(view, pos, delta_y: int, modifiers=None) -> None:
        from PySide6.QtCore import QPoint, QPointF, Qt
        from PySide6.QtGui import QWheelEvent
        from PySide6.QtWidgets import QApplication

        p = QPointF(pos)
        ev = QWheelEvent(p, view.mapToGlobal(p), QPoint(0, 0), QPoint(0, delta_y), Qt.NoButton,
                         modifiers or Qt.NoModifier, Qt.NoScrollPhase, False)
        QApplication.sendEvent(view, ev)

    @staticmethod
    def slice_pixels(window, qtbot, layer, index: int) -> tuple[np.ndarray, np.ndarray]:
        """(labels, rgba): ``layer``'s label values on the axial slice ``index`` as drawn, and
        the axial view's drawn pixels (int, (h, w, 4)) of that slice, the other label layers
        hidden."""
        for other in window.doc.layers:
            if other.kind == "labels" and other is not layer:
                other.visible = False
        axial = window.axial
        axial.set_slice(index)
        qtbot.wait(50)
        axial.render_now()
        sc = axial.scene
        return sc.plane("axial").extract(sc.canonical(layer), axial.index), axial._rgba.astype(int)

    @staticmethod
    def is_gray(rgb, tol: int = 6) -> bool:
        return int(max(rgb) - min(rgb)) <= tol


@pytest.fixture
def ui() -> type[Ui]:
    return Ui


@pytest.fixture
def anny_point_fit():
    """A factory of fitted bodies: ``anny_point_fit(shape)`` is the Anny body of ``shape`` (model
    pose, at the origin, its real joints) as a :class:`PointFit` result, as if fitted to an MRI
    (no optimisation: a few seconds)."""
    def make(shape):
        import torch

        from intus.engine.body.model import WorldTransform
        from intus.engine.fitting.points import PointFit
        from intus.engine.fitting.store import BodyFitResult
        from intus.plugins.skel.predictor import FittedBody, _body_model, body_surface

        model = _body_model("anny")
        verts, faces = body_surface(FittedBody("anny", dict(shape), None, None, None, None, np.zeros(3)), model)
        with torch.no_grad():
            joints = model(model.shape_from_dict(shape)).joints[0].double().numpy()  # zero pose, as body_surface
        pose = model.zero_pose()[0].detach().to(torch.float64).numpy()
        fit = PointFit("anny", dict(shape), pose, np.zeros(3), WorldTransform(), verts, joints, faces,
                       metrics={"mean_mm": 0.0, "p95_mm": 0.0, "volume_diff_pct": 0.0}, tight_vertices=verts.copy())
        return BodyFitResult.of(fit, source={"item": "Demo T1 MRI", "mask": "threshold"})

    return make
