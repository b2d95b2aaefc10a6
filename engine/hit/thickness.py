"""Projected tissue thickness: a 3-D tissue label map seen as a DXA sees it (A-P projection).

For every pixel of a coronal image (a DXA scan's grid) and every tissue class ``k``, the
projected thickness is the length (mm) of tissue ``k`` met along the anterior-posterior line
through that pixel: ``t_k(x, z) = spacing_AP * #{voxels of class k on the A-P column}``,
computed on the label map's own (x, z) columns and read at the DXA pixel centres
(bilinear; 0 outside the label map). The label map must have one array axis along world
A-P (LPS y; any axis-aligned grid, e.g. an axial MRI grid or a prediction's mm grid).

Which label map to project is the caller's choice: the DXA is taken supine, an MRI prone,
so the map should be the prediction for the DXA-fitted body (or any body in the DXA's frame).
Units: mm of tissue; world frame LPS mm.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError
from ..geometry import Geometry
from ..image import Image
from ..labels import LabelMap


def _ap_axis(geometry: Geometry) -> int:
    """The index axis (0 = i, 1 = j, 2 = k) of a grid that runs along world A-P (y)."""
    d = np.asarray(geometry.direction, float)
    a = int(np.argmax(np.abs(d[1])))
    if abs(d[1, a]) < 0.999:
        raise InputError("the tissue label map is oblique: none of its axes runs anterior-posterior, "
                         "so it cannot be projected onto the DXA (resample it onto an axial grid first)")
    return a


def projected_thickness(labels: LabelMap, geometry: Geometry, shape: Sequence[int],
                        classes: dict[str, int] | None = None) -> dict[str, NDArray[np.float32]]:
    """``{class name: (rows, cols) float32 mm}`` on the coronal grid ``geometry`` of an image of
    ``shape`` ``(1, rows, cols)`` (or ``(rows, cols)``), from the 3-D ``labels``;
    ``classes``: name -> label value (default: every label of the map's table).
    Also ``"body"``: all non-zero labels together."""
    from scipy import ndimage

    if labels.shape[0] == 1:
        raise InputError(f"{labels.name!r} is a 2-D map: projecting needs a 3-D tissue label map")
    shp = tuple(int(s) for s in shape)
    rows, cols = shp[-2], shp[-1]
    if classes is None:
        classes = {lab.name: lab.value for lab in labels.table}
    g = labels.geometry
    ax = _ap_axis(g)  # index axis (i, j, k) along A-P
    arr_axis = 2 - ax  # the label array is [k, j, i]
    step = float(g.spacing[ax])
    jj, ii = np.mgrid[0:rows, 0:cols]
    ijk = np.stack([ii.ravel(), jj.ravel(), np.zeros(ii.size)], 1).astype(float)
    world = geometry.index_to_world(ijk)
    idx = g.world_to_index(world)  # (n, 3) fractional (i, j, k) of the label grid
    keep = [a for a in (2, 1, 0) if a != ax]  # the remaining index axes in array order
    coords = idx[:, keep].T
    arr = labels.array
    out: dict[str, NDArray[np.float32]] = {}
    wanted = dict(classes)
    wanted.setdefault("body", -1)
    for name, value in wanted.items():
        hit = arr > 0 if value == -1 else arr == int(value)
        column = hit.sum(axis=arr_axis, dtype=np.float32) * step
        vals = ndimage.map_coordinates(column, coords, order=1, mode="constant", cval=0.0)
        out[name] = vals.reshape(rows, cols).astype(np.float32)
    return out


def thickness_images(labels: LabelMap, dxa: Any, classes: dict[str, int] | None = None,
                     prefix: str = "HIT", visible: str = "SAT") -> dict[str, Image]:
    """:func:`projected_thickness` on a DXA scan's grid as images (one per class, ``(1, rows,
    cols)`` float32 mm, the DXA's geometry), named ``"{prefix} {class} thickness (mm)"``;
    ``metadata["display"]`` asks the workbench for a heat map over the DXA, shown for
    ``visible`` (default SAT; the others start hidden: one heat map at a time reads best)."""
    ref = dxa.soft
    maps = projected_thickness(labels, ref.geometry, ref.shape, classes)
    return {name: Image(t[None], ref.geometry, name=f"{prefix} {name} thickness (mm)", modality="DXA",
                        metadata={"units": "mm", "quantity": f"projected A-P thickness of {name}",
                                  "source": labels.name,
                                  "display": {"colormap": "hot", "opacity": 0.6, "space": "dxa",
                                              "visible": name == visible}})
            for name, t in maps.items()}
