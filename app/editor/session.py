"""One label map being edited (:class:`EditSession`). Qt-free."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from intus.engine.labels import LabelMap

from ..model.layers import ImageLayer, LabelLayer
from ..model.scene import GridScene

if TYPE_CHECKING:  # pragma: no cover - engine.editing (scipy) loads with the first session
    from intus.engine.editing import Autosaver, SegmentEditor


@dataclass(eq=False)
class EditSession:
    """A label layer being edited: its scene, editor, the image it thresholds on, the file
    it came from / was saved to, and the recovery file it was restored from."""

    layer: LabelLayer
    scene: GridScene
    editor: "SegmentEditor"
    image_layer: ImageLayer | None = None
    path: Path | None = None
    recovered_from: Path | None = None

    @property
    def modified(self) -> bool:
        return self.editor.modified

    @property
    def labelmap(self) -> LabelMap:
        return self.layer.labelmap

    @property
    def autosaver(self) -> "Autosaver | None":
        return self.editor.autosaver

