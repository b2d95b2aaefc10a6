"""The ruler: a distance (mm, between two LPS points) on a slice or the DXA. Drag from one
end to the other, or click both ends; drag an end to move it."""
from __future__ import annotations

from .measure import PointsTool


class RulerTool(PointsTool):
    name = "ruler"
    title = "&Ruler"
    shortcut = "M"
    tip = "Measure a distance: drag from one end to the other (or click both ends); drag an end to move it"
    kind = "distance"
