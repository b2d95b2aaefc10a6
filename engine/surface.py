"""Surface meshes from label maps and binary masks, in the world frame (LPS, mm).

Extraction: marching cubes (scikit-image, Lewiner: consistent topology, closed where the
mask is closed; the mask is padded so it is also closed at the grid border) or surface
nets (VTK ``vtkSurfaceNets3D``). The surfaces of a label map's labels come from one
multi-label surface-nets pass (:func:`shared_label_surfaces`): touching labels share the
faces between them, so their meshes never cross or z-fight. Optional smoothing with VTK's windowed-sinc filter
(``vtkWindowedSincPolyDataFilter``, a low-pass filter that barely shrinks the surface:
volume-preserving to within about a percent for the pass bands used here) and quadric
decimation (``vtkQuadricDecimation`` with volume preservation). Only VTK filter modules
are used, never rendering.

Faces are oriented outward (normals point out of the mask): the enclosed signed volume is
checked and the winding flipped if it came out negative.
"""
from __future__ import annotations

from pathlib import Path
from typing import Literal, Sequence

import numpy as np
from numpy.typing import NDArray

from .errors import InputError
from .geometry import Geometry
from .labels import LabelMap
from .mesh import Mesh

Method = Literal["marching_cubes", "surface_nets"]


def signed_volume(vertices: NDArray, faces: NDArray) -> float:
    """Signed enclosed volume (mm³) of a closed triangle mesh; positive when faces point out."""
    if not len(faces):
        return 0.0
    v = np.asarray(vertices, dtype=np.float64)
    c = v.mean(axis=0)  # shifting keeps the sum exact for closed meshes and helps rounding
    a, b, d = v[faces[:, 0]] - c, v[faces[:, 1]] - c, v[faces[:, 2]] - c
    return float(np.einsum("ij,ij->i", a, np.cross(b, d)).sum() / 6.0)


def _crop(m: NDArray, inside: NDArray[np.bool_]) -> tuple[NDArray, NDArray[np.int64]]:
    """``m`` cropped to the box of ``inside`` grown by one voxel; returns (crop, start kji)."""
    start, stop = [], []
    for ax in range(3):
        other = tuple(a for a in range(3) if a != ax)
        idx = np.flatnonzero(inside.any(axis=other))
        start.append(max(int(idx[0]) - 1, 0))
        stop.append(min(int(idx[-1]) + 2, m.shape[ax]))
    sl = tuple(slice(a, b) for a, b in zip(start, stop))
    return m[sl], np.array(start, dtype=np.int64)


def _marching_cubes(field: NDArray, level: float) -> tuple[NDArray, NDArray]:
    from skimage.measure import marching_cubes

    padded = np.pad(field.astype(np.float32, copy=False), 1)
    verts, faces, _, _ = marching_cubes(padded, level=level, allow_degenerate=False)
    return verts - 1.0, faces.astype(np.int64)  # (k, j, i) continuous indices


def _to_polydata(verts: NDArray, faces: NDArray):
    from vtkmodules.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray
    from vtkmodules.vtkCommonCore import vtkPoints
    from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData

    pts = vtkPoints()
    pts.SetData(numpy_to_vtk(np.ascontiguousarray(verts, dtype=np.float64), deep=True))
    cells = vtkCellArray()
    offsets = np.arange(0, 3 * len(faces) + 1, 3, dtype=np.int64)
    cells.SetData(numpy_to_vtkIdTypeArray(offsets, deep=True),
                  numpy_to_vtkIdTypeArray(np.ascontiguousarray(faces.ravel(), dtype=np.int64), deep=True))
    poly = vtkPolyData()
    poly.SetPoints(pts)
    poly.SetPolys(cells)
    return poly


def _from_polydata(poly) -> tuple[NDArray, NDArray]:
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkFiltersCore import vtkTriangleFilter

    tri = vtkTriangleFilter()
    tri.SetInputData(poly)
    tri.PassVertsOff()
    tri.PassLinesOff()
    tri.Update()
    out = tri.GetOutput()
    if out.GetPoints() is None or out.GetNumberOfPolys() == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    v = vtk_to_numpy(out.GetPoints().GetData()).astype(np.float64).reshape(-1, 3)
    conn = vtk_to_numpy(out.GetPolys().GetConnectivityArray()).astype(np.int64).reshape(-1, 3)
    return v, conn


def _surface_nets(mask: NDArray[np.bool_]) -> tuple[NDArray, NDArray]:
    """Surface nets of a binary mask: vertices in (k, j, i) index units, faces pointing out."""
    v, f, pairs = _multi_label_nets(np.asarray(mask, dtype=np.uint8), [1])
    flip = pairs[:, 0] != 1  # orient every face the same way relative to the mask
    f[flip] = f[flip][:, ::-1]
    return v, f


def _smooth(verts: NDArray, faces: NDArray, iterations: int, passband: float) -> NDArray:
    from vtkmodules.vtkFiltersCore import vtkWindowedSincPolyDataFilter

    poly = _to_polydata(verts, faces)
    f = vtkWindowedSincPolyDataFilter()
    f.SetInputData(poly)
    f.SetNumberOfIterations(int(iterations))
    f.SetPassBand(float(passband))
    f.NormalizeCoordinatesOn()
    f.BoundarySmoothingOff()
    f.FeatureEdgeSmoothingOff()
    f.NonManifoldSmoothingOn()
    f.Update()
    from vtkmodules.util.numpy_support import vtk_to_numpy

    return vtk_to_numpy(f.GetOutput().GetPoints().GetData()).astype(np.float64).reshape(-1, 3)


def _decimate(verts: NDArray, faces: NDArray, reduction: float) -> tuple[NDArray, NDArray]:
    from vtkmodules.vtkFiltersCore import vtkQuadricDecimation

    poly = _to_polydata(verts, faces)
    d = vtkQuadricDecimation()
    d.SetInputData(poly)
    d.SetTargetReduction(float(reduction))
    d.VolumePreservationOn()
    d.Update()
    return _from_polydata(d.GetOutput())


def mask_surface(mask: NDArray, geometry: Geometry, name: str = "surface",
                 color: tuple[int, int, int] = (220, 200, 180), level: float = 0.5, *,
                 method: Method = "marching_cubes", smoothing: int = 0, passband: float = 0.1,
                 decimate: float = 0.0) -> Mesh:
    """Closed surface of ``mask[k, j, i]`` (binary, or a scalar field cut at ``level``).

    ``method``: ``"marching_cubes"`` (any field) or ``"surface_nets"`` (binary: ``mask >
    level``). ``smoothing``: windowed-sinc iterations (0 = none; 15-30 is typical) with
    pass band ``passband`` (smaller = smoother). ``decimate``: fraction of triangles to
    remove (0..0.95). Vertices in LPS mm on ``geometry``; faces point out of the mask.
    """
    m = np.asarray(mask)
    if m.ndim != 3:
        raise InputError(f"mask for {name!r} must be 3-D, got shape {m.shape}")
    inside = m > level if m.dtype != np.bool_ else m
    if not inside.any():
        raise InputError(f"mask for {name!r} is empty: no surface to extract")
    if not 0.0 <= decimate < 1.0:
        raise InputError(f"decimate must be a fraction in [0, 1), got {decimate}")
    crop, start = _crop(m, inside)
    if method == "marching_cubes":
        kji, faces = _marching_cubes(crop.astype(np.float32) if crop.dtype == np.bool_ else crop, level)
    elif method == "surface_nets":
        kji, faces = _surface_nets(crop > level if crop.dtype != np.bool_ else crop)
    else:
        raise InputError(f"unknown surface method {method!r} (marching_cubes or surface_nets)")
    kji = kji + start[None, :]
    world = geometry.index_to_world(kji[:, ::-1])
    if signed_volume(world, faces) < 0:
        faces = faces[:, ::-1].copy()
    if smoothing > 0 and len(faces):
        world = _smooth(world, faces, smoothing, passband)
    if decimate > 0 and len(faces):
        world, faces = _decimate(world, faces, decimate)
        if signed_volume(world, faces) < 0:
            faces = faces[:, ::-1].copy()
    return Mesh(world, np.ascontiguousarray(faces, dtype=np.int64), name=name, color=color)


def label_surface(labels: LabelMap, value: int, **options) -> Mesh:
    """Surface of one label of ``labels``, named and coloured from its table.

    ``options`` go to :func:`label_surfaces` (``smoothing``, ``decimate``...; a ``method``
    other than surface nets extracts it on its own with :func:`mask_surface`).
    """
    got = label_surfaces(labels, [int(value)], **options)
    if not got:
        raise InputError(f"label {value} of {labels.name!r} is empty: no surface to extract")
    return got[0]


def _multi_label_nets(arr: NDArray, values: Sequence[int]) -> tuple[NDArray, NDArray, NDArray]:
    """One surface-nets extraction of every label in ``values`` of ``arr[k, j, i]``.

    Returns vertices (k, j, i index units), faces (M, 3) and ``pairs`` (M, 2): the labels on
    either side of each face (0 = background or a label not in ``values``); a face's normal
    points away from ``pairs[:, 0]``. A face between two labels exists once, so the labels'
    meshes cut from it share their boundary exactly. VTK's own (Laplacian) smoothing is off:
    it shrinks small labels (a 6 mm ball loses ~20 % of its volume); the caller smooths with
    the volume-preserving windowed sinc instead.
    """
    from vtkmodules.util.numpy_support import numpy_to_vtk, vtk_to_numpy
    from vtkmodules.vtkCommonDataModel import vtkImageData
    from vtkmodules.vtkFiltersCore import vtkSurfaceNets3D

    keep = np.isin(arr, np.asarray(values, dtype=arr.dtype))
    padded = np.pad(np.where(keep, arr, 0).astype(np.uint16), 1)
    img = vtkImageData()
    nk, nj, ni = padded.shape
    img.SetDimensions(ni, nj, nk)
    img.SetOrigin(-1.0, -1.0, -1.0)
    img.GetPointData().SetScalars(numpy_to_vtk(padded.ravel(), deep=True))
    nets = vtkSurfaceNets3D()
    nets.SetInputData(img)
    nets.SetNumberOfLabels(len(values))
    for n, v in enumerate(values):
        nets.SetLabel(n, int(v))
    nets.SetBackgroundLabel(0)
    nets.SetOutputMeshTypeToTriangles()
    nets.SmoothingOff()
    nets.Update()
    out = nets.GetOutput()
    if out.GetNumberOfPolys() == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), np.zeros((0, 2), dtype=np.int64)
    v = vtk_to_numpy(out.GetPoints().GetData()).astype(np.float64).reshape(-1, 3)[:, ::-1]
    f = vtk_to_numpy(out.GetPolys().GetConnectivityArray()).astype(np.int64).reshape(-1, 3)
    pairs = vtk_to_numpy(out.GetCellData().GetArray("BoundaryLabels")).astype(np.int64).reshape(-1, 2)
    return v, f, pairs


def _decimate_patch(verts: NDArray, faces: NDArray, reduction: float) -> tuple[NDArray, NDArray]:
    """Decimate one open patch keeping its boundary vertices (so neighbouring patches that
    share that boundary still fit exactly); returns its (vertices, faces)."""
    from vtkmodules.vtkFiltersCore import vtkDecimatePro

    d = vtkDecimatePro()
    d.SetInputData(_to_polydata(verts, faces))
    d.SetTargetReduction(float(reduction))
    d.PreserveTopologyOn()
    d.SplittingOff()
    d.BoundaryVertexDeletionOff()
    d.Update()
    return _from_polydata(d.GetOutput())


def _inset(verts: NDArray, faces: NDArray, distance: float) -> NDArray:
    """``verts`` moved ``distance`` (mm) against their area-weighted vertex normals (inward
    for an outward-wound closed mesh)."""
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkFiltersCore import vtkPolyDataNormals

    f = vtkPolyDataNormals()
    f.SetInputData(_to_polydata(verts, faces))
    f.SplittingOff()
    f.ConsistencyOff()
    f.AutoOrientNormalsOff()
    f.ComputePointNormalsOn()
    f.ComputeCellNormalsOff()
    f.Update()
    n = vtk_to_numpy(f.GetOutput().GetPointData().GetNormals()).astype(np.float64).reshape(-1, 3)
    return verts - distance * n


def shared_label_surfaces(labels: LabelMap, values: Sequence[int] | None = None, *, smoothing: int = 0,
                          passband: float = 0.1, decimate: float = 0.0,
                          inset: float | None = None) -> list[Mesh]:
    """One closed, outward mesh per label whose boundaries with touching labels are shared.

    One multi-label surface-nets extraction (VTK ``vtkSurfaceNets3D``) over the label map:
    the face between two labels is made once and given to both, so touching labels' meshes
    meet where they touch and never cross (separate extractions, smoothed separately, cross
    each other along the boundary: the 3-D view shows their colours speckled there).
    ``smoothing`` (windowed-sinc iterations, pass band ``passband``) runs on the joined mesh,
    so shared vertices move once; ``decimate`` removes that fraction of triangles per
    boundary patch (one patch per pair of labels) with patch boundaries kept, so the sharing
    survives. Each label's mesh is then moved ``inset`` mm inward along its normals (default
    1 % of the smallest voxel spacing, about 0.4 % of a 6 mm ball's volume; 0: exactly
    shared faces): the two copies of a shared face are then 2 x ``inset`` apart, so the
    depth test orders them the same way at every pixel (identical triangles wound opposite
    ways tie, and ties speckle). Default ``values``: every label present. Vertices in LPS mm
    on the label map's geometry; empty labels give no mesh.
    """
    arr = np.asarray(labels.array)
    if not 0.0 <= decimate < 1.0:
        raise InputError(f"decimate must be a fraction in [0, 1), got {decimate}")
    present = set(np.unique(arr).tolist()) - {0}
    chosen = [int(v) for v in (values if values is not None else sorted(present)) if int(v) in present]
    if not chosen:
        return []
    crop, start = _crop(arr, np.isin(arr, chosen))
    kji, faces, pairs = _multi_label_nets(crop, chosen)
    world = labels.geometry.index_to_world((kji + start[None, :])[:, ::-1])
    if smoothing > 0 and len(faces):
        world = _smooth(world, faces, smoothing, passband)
    if decimate > 0 and len(faces):
        key = np.sort(pairs, axis=1)  # a patch's faces all pointing away from its smaller label
        faces = np.where((pairs[:, 0] != key[:, 0])[:, None], faces[:, ::-1], faces)
        pieces_v, pieces_f, pieces_p, offset = [], [], [], 0
        for pair in np.unique(key, axis=0):
            sel = np.flatnonzero((key == pair).all(axis=1))
            used, local = np.unique(faces[sel], return_inverse=True)
            pv, pf = _decimate_patch(world[used], local.reshape(-1, 3), decimate)
            pieces_v.append(pv)
            pieces_f.append(pf + offset)
            pieces_p.append(np.repeat(pair[None, :], len(pf), axis=0))
            offset += len(pv)
        world, faces, pairs = np.concatenate(pieces_v), np.concatenate(pieces_f), np.concatenate(pieces_p)
        # the patches' copies of a boundary vertex sit at the same place: weld them
        world, inverse = np.unique(np.round(world, 9), axis=0, return_inverse=True)
        faces = inverse.reshape(-1)[faces]
    if inset is None:
        inset = 0.01 * float(np.min(labels.geometry.spacing))
    out = []
    for v in chosen:
        sel = (pairs == v).any(axis=1)
        if not sel.any():
            continue
        f = faces[sel].copy()
        flip = pairs[sel, 0] != v
        f[flip] = f[flip][:, ::-1]
        used, local = np.unique(f, return_inverse=True)
        local = local.reshape(-1, 3).astype(np.int64)
        verts = world[used] if not inset else _inset(world[used], local, float(inset))
        lab = labels.table.by_value(v)
        out.append(Mesh(verts, local, name=lab.name if lab else f"label {v}",
                        color=lab.color if lab else (200, 200, 200)))
    return out


def label_surfaces(labels: LabelMap, values: Sequence[int] | None = None, *, shared: bool | None = None,
                   **options) -> list[Mesh]:
    """One surface per label (default: every label present).

    ``shared`` (the default unless ``method`` names another extraction than surface nets):
    :func:`shared_label_surfaces`, touching labels share their boundary (``options``:
    ``smoothing``, ``passband``, ``decimate``, ``inset``). ``shared=False``: each label
    extracted on its own from its own box with :func:`mask_surface` (``method``...).
    """
    method = options.get("method")
    if shared is None:
        shared = method in (None, "surface_nets")
    if shared:
        if method not in (None, "surface_nets"):
            raise InputError(f"shared label surfaces are made by surface nets, not {method!r}: "
                             "pass shared=False for separate surfaces")
        options.pop("method", None)
        return shared_label_surfaces(labels, values, **options)
    from scipy import ndimage

    arr = labels.array
    boxes = ndimage.find_objects(arr)
    chosen = values if values is not None else [v + 1 for v, b in enumerate(boxes) if b is not None]
    out = []
    for v in chosen:
        box = boxes[v - 1] if 0 < v <= len(boxes) else None
        if box is None:
            continue
        lab = labels.table.by_value(v)
        # cut the box (the surface is translated back through the sub-grid's origin)
        start = [s.start for s in box]
        sub_g = Geometry(labels.geometry.index_to_world(start[::-1]), labels.geometry.spacing,
                         labels.geometry.direction)
        out.append(mask_surface(arr[box] == v, sub_g, name=lab.name if lab else f"label {v}",
                                color=lab.color if lab else (200, 200, 200), **options))
    return out


def export_surfaces(labels: LabelMap, folder: str | Path, fmt: str = "ply",
                    values: Sequence[int] | None = None, **options) -> list[Path]:
    """Write one mesh file per label (``NAME.ply``/``.obj``/``.stl``, LPS mm) into ``folder``."""
    from .io.mesh import write_mesh

    fmt = fmt.lower().lstrip(".")
    if fmt not in ("ply", "obj", "stl"):
        raise InputError(f"meshes are exported as ply, obj or stl, not {fmt!r}")
    folder = Path(folder)
    paths = []
    for mesh in label_surfaces(labels, values, **options):
        slug = "".join(c if c.isalnum() or c in "-_" else "_" for c in mesh.name) or "label"
        p = folder / f"{slug}.{fmt}"
        write_mesh(mesh, p)
        paths.append(p)
    return paths
