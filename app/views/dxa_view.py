"""The DXA view: the bone and soft-tissue images of a DXA scan, one at a time or side by
side, with label overlays on the DXA grid and a linked cursor (coronal display: patient
left on screen right, superior up)."""
from __future__ import annotations

from PySide6.QtWidgets import QHBoxLayout, QWidget

from intus.engine.colours import DXA_CROSSHAIR, unit

from ..model.scene import GridScene
from .slice_view import SliceView

DXA_MODES = ("bone", "soft", "side")
DXA_CROSS_COLOR = unit(DXA_CROSSHAIR)  # engine.colours: apart from the agreement maps and outlines
DXA_MODE_TITLES = {"bone": "Bone", "soft": "Soft tissue", "side": "Side by side"}


class DxaView(QWidget):
    """Two coronal slice views on the DXA scene: ``bone_view`` and ``soft_view``."""

    def __init__(self, scene: GridScene | None = None, parent=None) -> None:
        super().__init__(parent)
        lay = QHBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.setSpacing(2)
        self.bone_view = SliceView("coronal", scene, self, title="DXA bone",
                                   layer_filter=lambda l: getattr(l, "role", "") != "dxa_soft",
                                   cross_color=DXA_CROSS_COLOR)
        self.soft_view = SliceView("coronal", scene, self, title="DXA soft tissue",
                                   layer_filter=lambda l: getattr(l, "role", "") != "dxa_bone",
                                   cross_color=DXA_CROSS_COLOR)
        lay.addWidget(self.bone_view)
        lay.addWidget(self.soft_view)
        self.mode = "bone"
        self.set_mode("bone")

    @property
    def views(self) -> list[SliceView]:
        return [self.bone_view, self.soft_view]

    def visible_views(self) -> list[SliceView]:
        return [v for v in self.views if not v.isHidden()]

    def set_scene(self, scene: GridScene | None) -> None:
        for v in self.views:
            v.set_scene(scene)

    def set_mode(self, mode: str) -> None:
        """``"bone"``, ``"soft"`` or ``"side"`` (side by side)."""
        if mode not in DXA_MODES:
            raise ValueError(f"unknown DXA mode {mode!r}")
        self.mode = mode
        self.bone_view.setVisible(mode in ("bone", "side"))
        self.soft_view.setVisible(mode in ("soft", "side"))
        for v in self.visible_views():
            v.reset_camera()
            v.request_render()

    def next_mode(self) -> str:
        m = DXA_MODES[(DXA_MODES.index(self.mode) + 1) % len(DXA_MODES)]
        self.set_mode(m)
        return m
