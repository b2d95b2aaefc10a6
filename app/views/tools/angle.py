"""The angle tool: the angle (degrees) at a vertex between two rays. Click the end of the
first ray (or drag it from its end to the vertex), the vertex, then the end of the second."""
from __future__ import annotations

from .measure import PointsTool


class AngleTool(PointsTool):
    name = "angle"
    title = "&Angle"
    shortcut = "A"
    tip = "Measure an angle: click the end of one arm, the vertex, then the end of the other arm"
    kind = "angle"
