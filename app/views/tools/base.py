"""Mouse tools of the slice views (the DXA view's included), napari style.

A :class:`Tool` is a small object the :class:`ToolHost` hands the mouse events of the slice
views it is attached to. One tool at a time is *active* (chosen from a checkable action
with a shortcut; Esc, or another tool, ends it); *passive* tools (``passive = True``, e.g.
drag handles drawn over a prediction) are asked too, after the active one, whatever tool is
chosen, so long as the segment editor is not painting.

Protocol of :meth:`Tool.press`: return ``None`` (or ``False``) to leave the event to the
next tool and then to the view (cursor, window/level...); ``True`` to consume a click;
or a *generator* to own the drag: the host calls ``next()`` on it at once, then
``send(ev)`` with each following ``"move"`` event and finally the ``"release"`` event,
and closes it if the view is left or the tool ends::

    def press(self, ev):
        start = ev.world
        while True:
            ev = yield
            if ev.type == "release":
                break
            ...  # follow ev.world

Points are in the view's scene: ``ev.zyx`` continuous canonical index (slice axis = the
view's current slice), ``ev.world`` DICOM LPS mm, ``ev.plane`` display mm ``(X, Y)`` in the
slice plane (what ``view.renderer`` draws in: actors put at ``(X, Y, 0.3)`` lie over the
image), ``ev.space`` the scene's space (``"volume"`` or ``"dxa"``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Generator

import numpy as np
from PySide6.QtCore import QEvent, QObject, QPointF, Qt, Signal
from PySide6.QtGui import QAction, QKeySequence

#: height above the image (display mm, towards the camera) where tools draw
OVERLAY_Z = 0.3

_MOUSE = {QEvent.MouseButtonPress: "press", QEvent.MouseMove: "move", QEvent.MouseButtonRelease: "release"}


@dataclass
class ToolEvent:
    """One mouse event of a slice view, with its position in the view's scene."""

    type: str  #: "press", "move" or "release"
    view: Any  #: the SliceView
    pos: QPointF  #: widget position (px)
    button: Any  #: Qt.MouseButton (for "move": the buttons held)
    modifiers: Any  #: Qt.KeyboardModifiers
    zyx: np.ndarray | None  #: continuous canonical (z, y, x); None without an image
    world: np.ndarray | None  #: DICOM LPS mm; None without an image
    plane: tuple[float, float] | None  #: display mm (X, Y) in the slice plane
    space: str  #: "volume" or "dxa"

    @classmethod
    def of(cls, kind: str, view, qev) -> "ToolEvent":
        pos = qev.position()
        zyx = view.canonical_at(pos) if view.scene is not None and not view.scene.empty else None
        world = view.scene.canonical_to_world(zyx) if zyx is not None else None
        plane = view.plane_point(pos) if zyx is not None else None
        button = qev.button() if kind != "move" else qev.buttons()
        return cls(kind, view, QPointF(pos), button, qev.modifiers(), zyx, world, plane,
                   getattr(view.scene, "space", ""))


class Tool:
    """Base of a mouse tool. Subclasses set ``name`` (unique key), ``title`` (menu text),
    ``shortcut`` (a QKeySequence string, or "") and ``tip``, and override what they need."""

    name = ""
    title = ""
    shortcut = ""
    tip = ""
    #: asked for every press whatever tool is active (handles), after the active tool
    passive = False

    def __init__(self) -> None:
        self.host: ToolHost | None = None

    # -- life ------------------------------------------------------------------------------
    def attached(self, host: "ToolHost") -> None:
        """Added to ``host`` (its views: ``host.views``)."""
        self.host = host

    def view_attached(self, view) -> None:
        """A view joined the host (add actors to ``view.renderer`` here)."""

    def activate(self) -> None:
        """Chosen as the active tool."""

    def deactivate(self) -> None:
        """No longer the active tool (Esc, another tool); end any half-made drawing."""

    # -- events ----------------------------------------------------------------------------
    def press(self, ev: ToolEvent) -> Generator[None, ToolEvent, None] | bool | None:
        """A left press in a view (see the module docstring for what to return)."""
        return None

    def hover(self, ev: ToolEvent) -> None:
        """The mouse moved with no drag owned (active tool only)."""

    def key(self, view, qev) -> bool:
        """A key pressed in a view while active; ``True``: consumed."""
        return False


class ToolHost(QObject):
    """The tools of a window and the slice views they act in.

    ``can_take()`` (default: always) says whether tools may take events now (the main
    window returns False while the segment editor paints). Signals ``tool_changed(name or
    None)``."""

    tool_changed = Signal(object)

    def __init__(self, parent=None, can_take: Callable[[], bool] | None = None) -> None:
        super().__init__(parent)
        self.tools: dict[str, Tool] = {}
        self.actions: dict[str, QAction] = {}
        self.views: list = []
        self.active: Tool | None = None
        self.can_take = can_take or (lambda: True)
        self._drag: tuple[Any, Generator] | None = None  # (view, generator)

    def add_tool(self, tool: Tool) -> QAction | None:
        """Register ``tool``; an active (non-passive) tool gets a checkable action, added to
        the parent widget so its shortcut works anywhere in the window."""
        if tool.name in self.tools:
            raise ValueError(f"tool {tool.name!r} is already registered")
        self.tools[tool.name] = tool
        tool.attached(self)
        for v in self.views:
            tool.view_attached(v)
        if tool.passive:
            return None
        a = QAction(tool.title or tool.name, self.parent() if isinstance(self.parent(), QObject) else self)
        a.setCheckable(True)
        if tool.shortcut:
            a.setShortcut(QKeySequence(tool.shortcut))
        if tool.tip:
            a.setToolTip(tool.tip)
            a.setStatusTip(tool.tip)
        a.triggered.connect(lambda checked, n=tool.name: self.set_tool(n if checked else None))
        parent = self.parent()
        if hasattr(parent, "addAction"):
            parent.addAction(a)
        self.actions[tool.name] = a
        return a

    def attach_view(self, view) -> None:
        if view in self.views:
            return
        self.views.append(view)
        view.installEventFilter(self)
        view.setMouseTracking(True)
        for t in self.tools.values():
            t.view_attached(view)

    def set_tool(self, name: str | None) -> None:
        """Make tool ``name`` active (``None``: none, the viewer's own mouse)."""
        new = self.tools[name] if name is not None else None
        if new is not None and new.passive:
            raise ValueError(f"tool {name!r} is passive: it cannot be chosen")
        if new is self.active:
            self._sync_actions()
            return
        self.cancel_drag()
        old, self.active = self.active, new
        if old is not None:
            old.deactivate()
        if new is not None:
            new.activate()
        self._sync_actions()
        self.tool_changed.emit(name)

    def _sync_actions(self) -> None:
        for n, a in self.actions.items():
            a.setChecked(self.active is not None and n == self.active.name)

    def cancel_drag(self) -> None:
        if self._drag is not None:
            _, gen = self._drag
            self._drag = None
            gen.close()

    # -- dispatch --------------------------------------------------------------------------
    def eventFilter(self, obj, ev) -> bool:  # noqa: C901 - one switch over event types
        if obj not in self.views:
            return False
        t = ev.type()
        if t == QEvent.KeyPress:
            if ev.key() == Qt.Key_Escape and (self.active is not None or self._drag is not None):
                self.cancel_drag()  # a drag ends first (a passive tool's too)
                self.set_tool(None)
                return True
            return bool(self.active is not None and self.active.key(obj, ev))
        if t == QEvent.MouseButtonDblClick:
            return self._drag is not None or (self.active is not None and ev.button() == Qt.LeftButton)
        kind = _MOUSE.get(t)
        if kind is None:
            return False
        if self._drag is not None:
            view, gen = self._drag
            if view is not obj:
                return False
            if kind == "press":
                return True
            tev = ToolEvent.of(kind, obj, ev)
            try:
                gen.send(tev)
            except StopIteration:
                self._drag = None
            if kind == "release" and self._drag is not None:
                self.cancel_drag()
            if kind == "move":
                obj.hovered.emit(obj.hover_info(tev.pos))
            return True
        if kind == "move":
            if self.active is not None and self.can_take():
                self.active.hover(ToolEvent.of(kind, obj, ev))
            return False
        if kind != "press" or ev.button() != Qt.LeftButton or not self.can_take():
            return False
        if ev.modifiers() & Qt.ShiftModifier and self.active is not None:
            return False  # Shift: the viewer's own interaction, as in the editor
        tev = ToolEvent.of(kind, obj, ev)
        order = ([self.active] if self.active is not None else []) + [
            t for t in self.tools.values() if t.passive]
        for tool in order:
            r = tool.press(tev)
            if r is None or r is False:
                continue
            obj.setFocus(Qt.MouseFocusReason)
            if r is True:
                return True
            try:
                next(r)
            except StopIteration:
                return True
            self._drag = (obj, r)
            return True
        return False

    def shutdown(self) -> None:
        self.cancel_drag()
        for v in self.views:
            v.removeEventFilter(self)
        self.views.clear()
