"""Bone meshes of a skeleton model: loading, posing, and the way into the Intus world frame.

Model frame (OpenSim ground, checked on the Rajagopal 2015 model): metres, **+X anterior**
(the feet point to +X), **+Y up** (``pelvis_ty`` defaults to 0.94 m), **+Z to the subject's
right** (``r_pelvis`` / ``femur_r`` lie at +Z). Intus' world frame is DICOM LPS in mm
(+x patient left, +y posterior, +z superior), so::

    world_mm = 1000 * OPENSIM_TO_LPS @ model_m + translation_mm

with ``OPENSIM_TO_LPS`` the proper rotation whose columns are the model axes in LPS:
X (anterior) -> (0, -1, 0), Y (up) -> (0, 0, 1), Z (right) -> (-1, 0, 0). It is the
``rotation`` of an ``engine.body.model.WorldTransform(rotation, translation_mm, 1000)``.

Mesh files are read with :func:`engine.io.mesh.read_mesh` (a numpy fast path for plain
binary PLY, VTK's reader for the rest; polygons are triangulated): some of the Rajagopal
PLY files (``hat_spine``, ``r_foot`` ...) have quad / polygon faces and are not read by
trimesh's PLY loader.
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch
from numpy.typing import NDArray

from ..errors import InputError, ModelError
from ..mesh import Mesh
from .osim import OsimModel

#: columns: model (OpenSim) axes X, Y, Z expressed in LPS
OPENSIM_TO_LPS = np.array([[0.0, 0.0, -1.0],
                           [-1.0, 0.0, 0.0],
                           [0.0, 1.0, 0.0]])
#: metres -> millimetres
MODEL_TO_MM = 1000.0


def opensim_to_lps(points_m: Any, translation_mm: Sequence[float] = (0.0, 0.0, 0.0)) -> Any:
    """Model points ``(..., 3)`` (m, OpenSim axes) -> LPS mm. Keeps torch tensors as torch."""
    if isinstance(points_m, torch.Tensor):
        r = torch.as_tensor(OPENSIM_TO_LPS, dtype=points_m.dtype, device=points_m.device)
        t = torch.as_tensor(np.asarray(translation_mm, float), dtype=points_m.dtype, device=points_m.device)
        return MODEL_TO_MM * (points_m @ r.T) + t
    p = np.asarray(points_m, dtype=np.float64)
    return MODEL_TO_MM * (p @ OPENSIM_TO_LPS.T) + np.asarray(translation_mm, float)


def lps_to_opensim(points_mm: Any, translation_mm: Sequence[float] = (0.0, 0.0, 0.0)) -> NDArray[np.float64]:
    """Inverse of :func:`opensim_to_lps` (numpy)."""
    p = np.asarray(points_mm, dtype=np.float64) - np.asarray(translation_mm, float)
    return (p @ OPENSIM_TO_LPS) / MODEL_TO_MM


def opensim_to_lps_matrix(translation_mm: Sequence[float] = (0.0, 0.0, 0.0)) -> NDArray[np.float64]:
    """4x4 homogeneous matrix of :func:`opensim_to_lps` (model m -> LPS mm)."""
    m = np.eye(4)
    m[:3, :3] = MODEL_TO_MM * OPENSIM_TO_LPS
    m[:3, 3] = np.asarray(translation_mm, float)
    return m


@dataclass(eq=False)
class BoneMesh:
    """A triangle mesh fixed to a body: ``vertices`` (N, 3) in the body frame (m), scale
    factors and geometry offset already applied; ``faces`` (M, 3)."""

    name: str
    body: str
    vertices: NDArray[np.float64]
    faces: NDArray[np.int64]


def read_mesh_arrays(path: Any) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Vertices (file units) and triangle faces of a PLY / OBJ / STL / VTP file."""
    from pathlib import Path

    p = Path(path)
    if p.suffix.lower() == ".vtp":
        from vtkmodules.util.numpy_support import vtk_to_numpy
        from vtkmodules.vtkFiltersCore import vtkTriangleFilter
        from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

        r = vtkXMLPolyDataReader()
        r.SetFileName(str(p))
        tri = vtkTriangleFilter()
        tri.SetInputConnection(r.GetOutputPort())
        tri.Update()
        pd = tri.GetOutput()
        if pd is None or pd.GetNumberOfPoints() == 0:
            raise InputError("VTP file holds no points", p)
        v = vtk_to_numpy(pd.GetPoints().GetData()).astype(np.float64)
        f = vtk_to_numpy(pd.GetPolys().GetConnectivityArray()).reshape(-1, 3).astype(np.int64)
        return v, f
    from ..io.mesh import read_mesh

    m = read_mesh(p)
    return m.vertices, m.faces


_MESHES: "weakref.WeakKeyDictionary[OsimModel, list[BoneMesh]]" = weakref.WeakKeyDictionary()


def load_bone_meshes(model: OsimModel, *, missing_ok: bool = False) -> list[BoneMesh]:
    """Every mesh attached to the model's bodies, in body frames (cached per model).

    Raises :class:`ModelError` naming the file when a mesh file is missing (unless
    ``missing_ok``: then it is skipped).
    """
    if model in _MESHES:
        return _MESHES[model]
    out: list[BoneMesh] = []
    for body in model.bodies:
        for att in body.meshes:
            if att.path is None:
                if missing_ok:
                    continue
                raise ModelError(f"{model.path}: mesh file {att.file!r} of body {body.name!r} not found")
            v, f = read_mesh_arrays(att.path)
            v = (v * att.scale) @ att.offset[:3, :3].T + att.offset[:3, 3]
            stem = att.file.replace("\\", "/").split("/")[-1].split(".")[0]
            out.append(BoneMesh(stem, body.name, v, f))
    _MESHES[model] = out
    return out


def pose_vertices(meshes: Sequence[BoneMesh], transforms: torch.Tensor, body_names: Sequence[str]
                  ) -> list[torch.Tensor]:
    """Posed vertices ``(B, N, 3)`` (model frame, m) of each mesh, from body transforms
    ``(B, n_bodies, 4, 4)`` (e.g. ``fk(...).transforms``) named by ``body_names``."""
    out = []
    for m in meshes:
        t = transforms[:, list(body_names).index(m.body)]
        v = torch.as_tensor(m.vertices, dtype=transforms.dtype, device=transforms.device)
        out.append(v @ t[:, :3, :3].transpose(1, 2) + t[:, None, :3, 3])
    return out


def world_meshes(meshes: Sequence[BoneMesh], posed: Sequence[torch.Tensor], batch_index: int = 0,
                 translation_mm: Sequence[float] = (0.0, 0.0, 0.0),
                 color: tuple[int, int, int] = (235, 225, 200)) -> list[Mesh]:
    """Posed vertices (model frame, m) -> :class:`~engine.mesh.Mesh` list in LPS mm.

    Converting changes handedness per axis but the transform is a proper rotation, so
    triangle winding (outward normals) is kept.
    """
    out = []
    for m, v in zip(meshes, posed):
        w = opensim_to_lps(v[batch_index].detach().cpu().to(torch.float64).numpy(), translation_mm)
        out.append(Mesh(w, m.faces, name=m.name, color=color))
    return out


def rotation_between(a: Any, b: Any) -> NDArray[np.float64]:
    """Smallest rotation (3x3) taking direction ``a`` to direction ``b`` (axis ``a x b``; a
    half turn about a perpendicular axis when they are opposite)."""
    a, b = (np.asarray(x, float) for x in (a, b))
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    if na < 1e-12 or nb < 1e-12:
        raise ModelError("degenerate landmark geometry (two landmarks coincide)")
    a, b = a / na, b / nb
    v = np.cross(a, b)
    s, c = np.linalg.norm(v), float(a @ b)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        perp = perp / np.linalg.norm(perp)
        return 2 * np.outer(perp, perp) - np.eye(3)
    k = v / s
    kk = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kk + (1 - c) * (kk @ kk)
