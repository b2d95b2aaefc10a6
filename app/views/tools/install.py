"""Put the mouse tools into a main window: ``win.tools`` (the :class:`~.base.ToolHost` of
every slice view, the DXA's included), ``win.measure`` (the measurements of the open study),
the ruler / angle / landmark tools with their shortcuts (M, A, L; Esc ends), an Edit >
Measure menu, toolbar buttons and the Measurements dock."""
from __future__ import annotations

from PySide6.QtCore import Qt
from PySide6.QtGui import QAction
from PySide6.QtWidgets import QToolBar

from .angle import AngleTool
from .base import ToolHost
from .fiducials import FiducialTool
from .measure import MeasureController, PointsTool, UndoKeys
from .ruler import RulerTool


def install_tools(win) -> ToolHost:
    """Tools and measurements of main window ``win`` (after its editor and menus exist)."""
    ed = win.editor
    win.measure = MeasureController(win)
    host = win.tools = ToolHost(win, can_take=lambda: ed.tool == "navigate")
    for v in win.all_slice_views:  # after the editor's filter: the host sees events first
        host.attach_view(v)
    for tool in (RulerTool(win.measure), AngleTool(win.measure), FiducialTool(win.measure)):
        host.add_tool(tool)
    measuring = lambda: isinstance(host.active, PointsTool)  # noqa: E731
    win._measure_undo_keys = UndoKeys(host, win.measure, measuring)
    for v in win.all_slice_views:
        v.installEventFilter(win._measure_undo_keys)

    # one tool at a time across the editor and the host: choosing one ends the other
    def on_tool(name) -> None:
        if name is not None and ed.tool != "navigate":
            ed.set_tool("navigate")
        if name is not None:
            win.statusBar().showMessage(f"{host.tools[name].tip}. Esc ends.", 8000)

    def on_editor() -> None:
        if ed.tool != "navigate" and host.active is not None:
            host.set_tool(None)

    host.tool_changed.connect(on_tool)
    ed.state_changed.connect(on_editor)
    ed.tool_actions["navigate"].triggered.connect(lambda _c=False: host.set_tool(None))  # Esc

    win.act_measure_undo = QAction("Undo measurement", win)
    win.act_measure_undo.triggered.connect(lambda _c=False: win.measure.undo())
    win.act_measure_redo = QAction("Redo measurement", win)
    win.act_measure_redo.triggered.connect(lambda _c=False: win.measure.redo())
    win.act_export_measurements = QAction("Export &measurements (CSV/JSON)…", win)
    win.act_export_measurements.triggered.connect(lambda _c=False: win.measurements_panel.export_dialog())

    from ...panels.measurements_panel import MeasurementsPanel

    win.measurements_panel = MeasurementsPanel(win)
    win.addDockWidget(Qt.LeftDockWidgetArea, win.measurements_panel)
    if getattr(win, "stats_panel", None) is not None:
        win.tabifyDockWidget(win.stats_panel, win.measurements_panel)
    if getattr(win, "layer_panel", None) is not None:
        win.layer_panel.raise_()

    menu = getattr(win, "edit_menu", None)
    if menu is not None:
        m = menu.addMenu("&Measure")
        for a in host.actions.values():
            m.addAction(a)
        m.addSeparator()
        m.addAction(win.act_measure_undo)
        m.addAction(win.act_measure_redo)
        m.addAction(win.act_export_measurements)
    em = getattr(win, "export_menu", None)  # File > Export measurements, after File > Export
    if em is not None:
        file_menu = win.menuBar().actions()[0].menu()
        acts = file_menu.actions()
        i = acts.index(em.menuAction()) if em.menuAction() in acts else len(acts) - 1
        file_menu.insertAction(acts[i + 1] if i + 1 < len(acts) else None, win.act_export_measurements)
    win.measure.changed.connect(lambda: _sync_actions(win))
    tb = win.findChild(QToolBar, "main_toolbar")
    if tb is not None:
        tb.addSeparator()
        for a in host.actions.values():
            tb.addAction(a)
    win.measure.set_model(win.doc.measurements)
    return host


def _sync_actions(win) -> None:
    model = win.measure.model
    win.act_measure_undo.setEnabled(model is not None and model.can_undo)
    win.act_measure_redo.setEnabled(model is not None and model.can_redo)
    win.act_export_measurements.setEnabled(model is not None and len(model) > 0)
