"""Landmark points (fiducials): each click places a named point (F-1, F-2...; rename in the
Measurements panel); drag one to move it."""
from __future__ import annotations

from .measure import PointsTool


class FiducialTool(PointsTool):
    name = "fiducial"
    title = "&Landmark"
    shortcut = "L"
    tip = "Place landmark points (fiducials): click; drag a point to move it"
    kind = "point"
