"""Small VTK helpers: numpy -> VTK objects, pixel read-back."""
from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from vtkmodules.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray
from vtkmodules.vtkCommonCore import vtkPoints
from vtkmodules.vtkCommonMath import vtkMatrix4x4
from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData
from vtkmodules.vtkRenderingCore import vtkRenderWindow, vtkWindowToImageFilter

from intus.engine.mesh import Mesh


def mesh_to_polydata(mesh: Mesh) -> vtkPolyData:
    """A vtkPolyData of ``mesh`` (points in LPS mm) with point normals."""
    from vtkmodules.vtkFiltersCore import vtkPolyDataNormals

    pts = vtkPoints()
    pts.SetData(numpy_to_vtk(np.ascontiguousarray(mesh.vertices, dtype=np.float32), deep=True))
    faces = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    cells = vtkCellArray()
    offsets = np.arange(0, 3 * len(faces) + 1, 3, dtype=np.int64)
    cells.SetData(numpy_to_vtkIdTypeArray(offsets, deep=True),
                  numpy_to_vtkIdTypeArray(faces.reshape(-1), deep=True))
    poly = vtkPolyData()
    poly.SetPoints(pts)
    poly.SetPolys(cells)
    normals = vtkPolyDataNormals()
    normals.SetInputData(poly)
    normals.SplittingOff()
    normals.ConsistencyOff()
    normals.AutoOrientNormalsOff()
    normals.Update()
    return normals.GetOutput()


def to_vtk_matrix(m: NDArray) -> vtkMatrix4x4:
    vm = vtkMatrix4x4()
    for r in range(4):
        for c in range(4):
            vm.SetElement(r, c, float(m[r, c]))
    return vm


def grab_pixels(render_window: vtkRenderWindow) -> NDArray[np.uint8]:
    """Render ``render_window`` and read its pixels back as an (h, w, 3) uint8 array with
    row 0 at the top of the screen."""
    from vtkmodules.util.numpy_support import vtk_to_numpy

    f = vtkWindowToImageFilter()
    f.SetInput(render_window)
    f.SetInputBufferTypeToRGB()
    f.ReadFrontBufferOff()
    f.ShouldRerenderOn()
    f.Update()
    img = f.GetOutput()
    w, h, _ = img.GetDimensions()
    a = vtk_to_numpy(img.GetPointData().GetScalars()).reshape(h, w, -1)
    return np.ascontiguousarray(a[::-1, :, :3])
