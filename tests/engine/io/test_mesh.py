"""Mesh files: PLY (binary, ASCII, polygons), OBJ, STL round trips, trimesh interop, errors."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from intus.engine.errors import InputError, UnsupportedFormatError
from intus.engine.io.mesh import read_mesh, write_mesh
from intus.engine.mesh import Mesh


def _box_mesh() -> Mesh:
    tm = trimesh.creation.box(extents=(30.0, 20.0, 10.0))
    tm.apply_translation((-120.25, 35.5, 910.125))  # LPS mm, far from the origin
    return Mesh(np.asarray(tm.vertices), np.asarray(tm.faces), name="femur L", color=(10, 200, 30))


def _same_surface(a: Mesh, b: Mesh, tol: float) -> None:
    """Same triangles (as sets of vertex positions), independent of vertex numbering."""
    ta = np.sort(np.round(a.vertices[a.faces] / tol).astype(np.int64).reshape(len(a.faces), -1), axis=0)
    tb = np.sort(np.round(b.vertices[b.faces] / tol).astype(np.int64).reshape(len(b.faces), -1), axis=0)
    assert ta.shape == tb.shape
    assert np.abs(ta - tb).max() <= 1


@pytest.mark.parametrize("suffix,binary", [(".ply", True), (".ply", False), (".obj", True),
                                           (".stl", True), (".stl", False)])
def test_round_trip_and_trimesh_reads_it(tmp_path, suffix, binary):
    m = _box_mesh()
    path = tmp_path / f"box{suffix}"
    write_mesh(m, path, binary=binary)
    back = read_mesh(path)
    tol = 1e-9 if suffix == ".ply" else 1e-4  # PLY doubles are exact; STL is float32
    _same_surface(m, back, tol)
    if suffix == ".ply":
        assert back.name == "femur L" and back.color == (10, 200, 30)
        np.testing.assert_array_equal(back.faces, m.faces)
    tm = trimesh.load(path, force="mesh", process=True)
    assert tm.is_watertight
    np.testing.assert_allclose(tm.volume, 30 * 20 * 10, rtol=1e-5)
    np.testing.assert_allclose(tm.bounds, m.bounds(), atol=1e-3)
    # outward orientation survives the trip
    assert trimesh.Trimesh(back.vertices, back.faces, process=True).volume > 0


def test_ply_polygons_are_triangulated(tmp_path):
    # a cube of 6 quads, ASCII PLY as many tools write it
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]],
                 float) * 10
    quads = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    lines = ["ply", "format ascii 1.0", "element vertex 8", "property float x", "property float y",
             "property float z", "element face 6", "property list uchar int vertex_indices", "end_header"]
    lines += [" ".join(str(x) for x in row) for row in v]
    lines += ["4 " + " ".join(str(i) for i in q) for q in quads]
    path = tmp_path / "quads.ply"
    path.write_text("\n".join(lines) + "\n")
    m = read_mesh(path)
    assert m.faces.shape == (12, 3)
    tm = trimesh.Trimesh(m.vertices, m.faces, process=True)
    assert tm.is_watertight
    np.testing.assert_allclose(abs(tm.volume), 1000.0, rtol=1e-6)
    # binary PLY with quads goes through the general reader too
    tmq = trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)
    tmq.export(tmp_path / "tri.ply", encoding="binary")
    assert read_mesh(tmp_path / "tri.ply").faces.shape == (2, 3)


def test_obj_with_quads_and_trimesh_written_files(tmp_path):
    path = tmp_path / "q.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n")
    m = read_mesh(path)
    assert m.faces.shape == (2, 3)
    np.testing.assert_allclose(m.vertices, [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=50.0)
    for suffix in (".ply", ".stl", ".obj"):
        sphere.export(tmp_path / f"s{suffix}")
        back = read_mesh(tmp_path / f"s{suffix}")
        assert len(back.faces) == len(sphere.faces)
        np.testing.assert_allclose(np.linalg.norm(back.vertices, axis=1), 50.0, rtol=1e-5)


def test_written_files_are_atomic_and_replace(tmp_path):
    m = _box_mesh()
    path = tmp_path / "m.ply"
    write_mesh(m, path)
    small = Mesh(m.vertices[:3], [[0, 1, 2]], name="tri")
    write_mesh(small, path)
    assert read_mesh(path).faces.shape == (1, 3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.ply"]  # no temporary files left


def test_bad_files_raise_input_error(tmp_path):
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"this is not a mesh at all")
    with pytest.raises(InputError, match="bad.ply"):
        read_mesh(bad)
    trunc = tmp_path / "trunc.ply"
    write_mesh(_box_mesh(), trunc)
    trunc.write_bytes(trunc.read_bytes()[:-40])
    with pytest.raises(InputError, match="truncated"):
        read_mesh(trunc)
    stl = tmp_path / "bad.stl"
    stl.write_bytes(b"\x00" * 100)
    with pytest.raises(InputError, match="bad.stl"):
        read_mesh(stl)
    obj = tmp_path / "empty.obj"
    obj.write_text("# nothing here\n")
    with pytest.raises(InputError, match="empty.obj"):
        read_mesh(obj)
    with pytest.raises(InputError):
        read_mesh(tmp_path / "missing.ply")
    with pytest.raises(UnsupportedFormatError):
        write_mesh(_box_mesh(), tmp_path / "m.vtk")
