"""Triangle meshes on disk: PLY (binary and ASCII), OBJ and STL, chosen by extension.

Vertices are stored as they are held: LPS millimetres (the Intus world frame); nothing is
converted on the way in or out. Writing is atomic (:mod:`engine.atomic`).

* PLY: written binary little-endian with ``double`` coordinates (exact) and the mesh name
  and colour in ``comment`` lines; read with a numpy fast path for binary triangle meshes,
  else through VTK's PLY reader (ASCII, polygons, odd layouts), polygons triangulated.
* OBJ: written as text (``%.9g``, 1-based faces, ``o NAME``); read through VTK, polygons
  triangulated.
* STL: written binary (float32, as the format defines, face normals included); read
  through VTK (binary or ASCII) with coincident points merged.

Every reader raises :class:`~engine.errors.InputError` naming the file when it cannot
make a mesh of it. Only VTK IO and core filter modules are used, never rendering.
"""
from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ..atomic import write_with
from ..errors import InputError, UnsupportedFormatError
from ..mesh import Mesh
from .limits import require_regular_file, typed_read_errors

SUFFIXES = (".ply", ".obj", ".stl")

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _suffix(path: Path) -> str:
    s = path.suffix.lower()
    if s not in SUFFIXES:
        raise UnsupportedFormatError(f"mesh files must end in {', '.join(SUFFIXES)}, not {s or 'nothing'!r}",
                                     path)
    return s


# -- writing -------------------------------------------------------------------------------
def write_mesh(mesh: Mesh, path: str | Path, *, binary: bool = True) -> None:
    """Write ``mesh`` (LPS mm) to ``path`` as PLY, OBJ or STL by extension, atomically.

    ``binary`` applies to PLY and STL (ASCII otherwise); OBJ is always text.
    """
    p = Path(path)
    kind = _suffix(p)
    v = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    f = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    if kind == ".ply":
        data = _ply_bytes(mesh, v, f, binary)
    elif kind == ".obj":
        data = _obj_bytes(mesh, v, f)
    else:
        data = _stl_bytes(mesh, v, f, binary)
    write_with(p, lambda tmp: tmp.write_bytes(data))


def _clean(text: str) -> str:
    return re.sub(r"[\r\n]+", " ", str(text)).strip() or "mesh"


def _ply_bytes(mesh: Mesh, v: NDArray, f: NDArray, binary: bool) -> bytes:
    fmt = "binary_little_endian" if binary else "ascii"
    r, g, b = (int(c) for c in mesh.color)
    header = (
        "ply\n"
        f"format {fmt} 1.0\n"
        "comment written by Intus; vertices in LPS millimetres\n"
        f"comment intus name {_clean(mesh.name)}\n"
        f"comment intus color {r} {g} {b}\n"
        f"element vertex {len(v)}\n"
        "property double x\nproperty double y\nproperty double z\n"
        f"element face {len(f)}\n"
        "property list uchar int vertex_indices\n"
        "end_header\n"
    ).encode("ascii", "replace")
    if binary:
        face_rec = np.empty(len(f), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
        face_rec["n"] = 3
        face_rec["idx"] = f
        return header + v.astype("<f8").tobytes() + face_rec.tobytes()
    lines = [" ".join(repr(float(x)) for x in row) for row in v]
    lines += [f"3 {a} {b_} {c}" for a, b_, c in f.tolist()]
    return header + ("\n".join(lines) + "\n").encode("ascii")


def _obj_bytes(mesh: Mesh, v: NDArray, f: NDArray) -> bytes:
    out = [f"# written by Intus; vertices in LPS millimetres\no {_clean(mesh.name)}\n"]
    if len(v):
        out.append("\n".join("v %.9g %.9g %.9g" % tuple(row) for row in v.tolist()) + "\n")
    if len(f):
        out.append("\n".join("f %d %d %d" % tuple(row) for row in (f + 1).tolist()) + "\n")
    return "".join(out).encode("utf-8")


def _face_normals(v: NDArray, f: NDArray) -> NDArray:
    if not len(f):
        return np.zeros((0, 3))
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)


def _stl_bytes(mesh: Mesh, v: NDArray, f: NDArray, binary: bool) -> bytes:
    normals = _face_normals(v, f)
    name = _clean(mesh.name)
    if not binary:
        out = [f"solid {name}\n"]
        for n, tri in zip(normals.tolist(), f.tolist()):
            out.append("  facet normal %.9g %.9g %.9g\n    outer loop\n" % tuple(n))
            for vi in tri:
                out.append("      vertex %.9g %.9g %.9g\n" % tuple(v[vi]))
            out.append("    endloop\n  endfacet\n")
        out.append(f"endsolid {name}\n")
        return "".join(out).encode("ascii", "replace")
    # the 80-byte header must not start with "solid" (readers would take it for ASCII)
    head = f"Intus mesh {name} (LPS mm)".encode("ascii", "replace")[:80].ljust(80, b" ")
    rec = np.zeros(len(f), dtype=[("n", "<f4", (3,)), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    rec["n"] = normals
    rec["v"] = v[f] if len(f) else np.zeros((0, 3, 3))
    return head + struct.pack("<I", len(f)) + rec.tobytes()


# -- reading -------------------------------------------------------------------------------
def read_mesh(path: str | Path) -> Mesh:
    """Read a PLY, OBJ or STL file as a triangle :class:`Mesh` (vertices as stored: LPS mm).

    Polygon faces are triangulated; the mesh is named after the file (or the name a PLY
    written by Intus carries) and coloured from such a PLY's comment when present.
    """
    p = Path(path)
    kind = _suffix(p)
    require_regular_file(p, "mesh file")
    with typed_read_errors(p, f"{kind[1:].upper()} mesh file"):
        return _read_mesh(p, kind)


def _read_mesh(p: Path, kind: str) -> Mesh:
    name, color = p.name[: -len(p.suffix)] or "mesh", None
    if kind == ".ply":
        head = _ply_header(p)
        name = head.get("name", name)
        color = head.get("color")
        fast = _read_ply_fast(p, head)
        v, f = fast if fast is not None else _read_ply_general(p, head)
    else:
        v, f = _read_vtk(p, kind)
    mesh = Mesh(v, f, name=name)
    if color is not None:
        mesh.color = color
    return mesh


def _ply_header(p: Path) -> dict:
    """Parse a PLY header: format, elements (name, count, properties), comments, data offset."""
    with open(p, "rb") as fh:
        raw = fh.read(65536)
    if not raw.startswith(b"ply"):
        raise InputError("not a PLY file (no 'ply' magic)", p)
    end = raw.find(b"end_header")
    if end < 0:
        raise InputError("PLY header has no end_header line", p)
    nl = raw.find(b"\n", end)
    if nl < 0:
        raise InputError("PLY header is truncated", p)
    text = raw[:end].decode("ascii", "replace").splitlines()
    out: dict = {"offset": nl + 1, "elements": []}
    for line in text[1:]:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format" and len(parts) >= 2:
            out["format"] = parts[1]
        elif parts[0] == "comment" and len(parts) >= 3 and parts[1] == "intus":
            if parts[2] == "name" and len(parts) > 3:
                out["name"] = " ".join(parts[3:])
            elif parts[2] == "color" and len(parts) == 6:
                try:
                    out["color"] = tuple(int(np.clip(int(c), 0, 255)) for c in parts[3:6])
                except ValueError:
                    pass
        elif parts[0] == "element" and len(parts) == 3:
            try:
                out["elements"].append({"name": parts[1], "count": int(parts[2]), "props": []})
            except ValueError:
                raise InputError(f"PLY header line {line!r} is malformed", p) from None
        elif parts[0] == "property" and out["elements"]:
            out["elements"][-1]["props"].append(parts[1:])
    if "format" not in out:
        raise InputError("PLY header has no format line", p)
    _check_ply_counts(p, out)
    return out


def _check_ply_counts(p: Path, head: dict) -> None:
    """Element counts the data after the header cannot hold (checked before any reader
    allocates for them): each record needs at least one byte per scalar property and per
    list count when binary, two characters per property when ASCII."""
    if head["format"] not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"PLY format {head['format']!r} is not ascii or binary", p)
    for el in head["elements"]:
        for pr in el["props"]:
            # VTK's PLY reader crashes on malformed property lines: check them here
            ok = (len(pr) == 2 and pr[0] in _PLY_TYPES) or (
                len(pr) == 4 and pr[0] == "list" and pr[1] in _PLY_TYPES and pr[2] in _PLY_TYPES
                and _PLY_TYPES[pr[1]][0] in "iu" and _PLY_TYPES[pr[2]][0] in "iu")
            if not ok:
                raise InputError(f"PLY header line 'property {' '.join(pr)}' is malformed", p)
    size = p.stat().st_size - head["offset"]
    binary = head["format"] != "ascii"
    need = 0
    for el in head["elements"]:
        if el["count"] < 0:
            raise InputError(f"PLY element {el['name']!r} has a negative count", p)
        per = 0
        for pr in el["props"]:
            if binary:
                t = pr[1] if pr and pr[0] == "list" and len(pr) > 1 else (pr[0] if pr else "")
                per += int(_PLY_TYPES.get(t, "u1")[1])
            else:
                per += 2
        need += el["count"] * max(per, 1)
    if need > size:
        raise InputError(f"PLY file is truncated or corrupt: its header declares at least "
                         f"{need} bytes of data, the file holds {size}", p)


def _read_ply_fast(p: Path, head: dict) -> tuple[NDArray, NDArray] | None:
    """Binary PLY with a fixed-size vertex element and an all-triangle face element, in
    numpy; ``None`` when the file needs the general (VTK) reader."""
    fmt = head["format"]
    if fmt not in ("binary_little_endian", "binary_big_endian"):
        return None
    end = "<" if fmt == "binary_little_endian" else ">"
    els = head["elements"]
    names = [e["name"] for e in els]
    if names[:2] != ["vertex", "face"] or len(els) > 2 and any(
            any(pr[0] == "list" for pr in e["props"]) for e in els[2:]):
        return None
    vert, face = els[0], els[1]
    fields = []
    for pr in vert["props"]:
        if pr[0] == "list" or len(pr) != 2 or pr[0] not in _PLY_TYPES:
            return None
        fields.append((pr[1], end + _PLY_TYPES[pr[0]]))
    if not {"x", "y", "z"} <= {n for n, _ in fields}:
        return None
    lists = [pr for pr in face["props"] if pr[0] == "list"]
    if len(face["props"]) != 1 or len(lists) != 1 or len(lists[0]) != 4:
        return None
    _, ctype, itype, pname = lists[0]
    if pname not in ("vertex_indices", "vertex_index") or ctype not in _PLY_TYPES or itype not in _PLY_TYPES:
        return None
    vdt = np.dtype(fields)
    fdt = np.dtype([("n", end + _PLY_TYPES[ctype]), ("idx", end + _PLY_TYPES[itype], (3,))])
    nv, nf = vert["count"], face["count"]
    need = head["offset"] + nv * vdt.itemsize + nf * fdt.itemsize
    size = p.stat().st_size
    if size < need:
        raise InputError(f"PLY file is truncated ({size} bytes, {need} expected)", p)
    with open(p, "rb") as fh:
        fh.seek(head["offset"])
        vrec = np.fromfile(fh, dtype=vdt, count=nv)
        frec = np.fromfile(fh, dtype=fdt, count=nf)
    if nf and not np.all(frec["n"] == 3):
        return None  # polygons: let VTK triangulate
    v = np.stack([vrec["x"], vrec["y"], vrec["z"]], axis=1).astype(np.float64)
    f = frec["idx"].astype(np.int64).reshape(-1, 3)
    if f.size and (f.min() < 0 or f.max() >= nv):
        raise InputError(f"PLY face indices out of range 0..{nv - 1}", p)
    return v, f


def _read_ply_general(p: Path, head: dict) -> tuple[NDArray, NDArray]:
    """Any ASCII or binary PLY with a ``vertex`` element (x, y, z) and a ``face`` element
    holding one list property; other elements are skipped. Polygons are split into
    triangle fans. Face indices are checked against the vertex count (VTK's PLY reader
    crashes on out-of-range indices, so it is not used)."""
    data = p.read_bytes()[head["offset"]:]
    fmt = head["format"]
    verts: NDArray | None = None
    faces: list[NDArray] = []
    if fmt == "ascii":
        tokens = data.split()
        pos = 0
        for el in head["elements"]:
            props, count = el["props"], el["count"]
            lists = [pr for pr in props if pr[0] == "list"]
            if not lists:
                n = count * len(props)
                if pos + n > len(tokens):
                    raise InputError(f"PLY file is truncated (element {el['name']!r})", p)
                if el["name"] == "vertex":
                    try:
                        block = np.array(tokens[pos:pos + n], dtype=np.float64).reshape(count, len(props))
                    except ValueError:
                        raise InputError("PLY vertex data is not numeric", p) from None
                    verts = _ply_xyz(block, [pr[1] for pr in props], p)
                pos += n
                continue
            if el["name"] != "face" or len(props) != 1:
                raise UnsupportedFormatError(f"PLY element {el['name']!r} with list properties "
                                             "is not supported", p)
            for _ in range(count):
                if pos >= len(tokens):
                    raise InputError("PLY file is truncated (face data)", p)
                try:
                    k = int(tokens[pos])
                    idx = np.array(tokens[pos + 1:pos + 1 + k], dtype=np.int64)
                except ValueError:
                    raise InputError("PLY face data is not integer", p) from None
                if k < 0 or len(idx) != k:
                    raise InputError("PLY face data is truncated or malformed", p)
                faces.append(idx)
                pos += 1 + k
    else:
        end = "<" if fmt == "binary_little_endian" else ">"
        pos = 0
        for el in head["elements"]:
            props, count = el["props"], el["count"]
            if not any(pr[0] == "list" for pr in props):
                dt = np.dtype([(pr[1], end + _PLY_TYPES[pr[0]]) for pr in props])
                n = count * dt.itemsize
                if pos + n > len(data):
                    raise InputError(f"PLY file is truncated (element {el['name']!r})", p)
                if el["name"] == "vertex":
                    rec = np.frombuffer(data, dtype=dt, count=count, offset=pos)
                    names = [pr[1] for pr in props]
                    block = np.stack([rec[nm].astype(np.float64) for nm in names], axis=1) \
                        if count else np.zeros((0, len(names)))
                    verts = _ply_xyz(block, names, p)
                pos += n
                continue
            if el["name"] != "face" or len(props) != 1:
                raise UnsupportedFormatError(f"PLY element {el['name']!r} with list properties "
                                             "is not supported", p)
            _, ctype, itype, _name = props[0]
            cdt, idt = np.dtype(end + _PLY_TYPES[ctype]), np.dtype(end + _PLY_TYPES[itype])
            for _ in range(count):
                if pos + cdt.itemsize > len(data):
                    raise InputError("PLY file is truncated (face data)", p)
                k = int(np.frombuffer(data, dtype=cdt, count=1, offset=pos)[0])
                pos += cdt.itemsize
                if k < 0 or pos + k * idt.itemsize > len(data):
                    raise InputError("PLY face data is truncated or malformed", p)
                faces.append(np.frombuffer(data, dtype=idt, count=k, offset=pos).astype(np.int64))
                pos += k * idt.itemsize
    if verts is None or not len(verts):
        raise InputError("file holds no mesh vertices", p)
    tris = [np.stack([np.full(len(f) - 2, f[0]), f[1:-1], f[2:]], axis=1) for f in faces if len(f) >= 3]
    f = np.concatenate(tris).astype(np.int64) if tris else np.zeros((0, 3), dtype=np.int64)
    if f.size and (f.min() < 0 or f.max() >= len(verts)):
        raise InputError(f"PLY face indices out of range 0..{len(verts) - 1}", p)
    return verts, f


def _ply_xyz(block: NDArray, names: list[str], p: Path) -> NDArray:
    try:
        cols = [names.index(c) for c in ("x", "y", "z")]
    except ValueError:
        raise InputError("PLY vertices have no x, y, z properties", p) from None
    return np.ascontiguousarray(block[:, cols], dtype=np.float64)


class _ErrorCatcher:
    """VTK ErrorEvent observer that keeps the message instead of printing it."""

    def __init__(self) -> None:
        self.messages: list[str] = []

    def __call__(self, obj, event, calldata=None) -> None:  # noqa: ANN001
        self.messages.append(str(calldata) if calldata is not None else event)


def _read_vtk(p: Path, kind: str) -> tuple[NDArray, NDArray]:
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkCommonCore import vtkCommand
    from vtkmodules.vtkFiltersCore import vtkTriangleFilter

    if kind == ".ply":
        from vtkmodules.vtkIOPLY import vtkPLYReader

        reader = vtkPLYReader()
    elif kind == ".obj":
        from vtkmodules.vtkIOGeometry import vtkOBJReader

        reader = vtkOBJReader()
    else:
        from vtkmodules.vtkIOGeometry import vtkSTLReader

        reader = vtkSTLReader()
        reader.MergingOn()
    if kind == ".stl":
        _check_stl(p)
    catcher = _ErrorCatcher()
    reader.AddObserver(vtkCommand.ErrorEvent, catcher)
    reader.SetFileName(str(p))
    tri = vtkTriangleFilter()
    tri.AddObserver(vtkCommand.ErrorEvent, catcher)
    tri.PassVertsOff()
    tri.PassLinesOff()
    tri.SetInputConnection(reader.GetOutputPort())
    tri.Update()
    if catcher.messages:
        msg = catcher.messages[0].strip().splitlines()[-1] if catcher.messages[0].strip() else "read error"
        raise InputError(f"cannot read mesh: {msg}", p)
    poly = tri.GetOutput()
    pts = poly.GetPoints()
    if pts is None or pts.GetNumberOfPoints() == 0:
        raise InputError("file holds no mesh vertices", p)
    v = vtk_to_numpy(pts.GetData()).astype(np.float64).reshape(-1, 3)
    polys = poly.GetPolys()
    if polys.GetNumberOfCells():
        offsets = vtk_to_numpy(polys.GetOffsetsArray())
        conn = vtk_to_numpy(polys.GetConnectivityArray())
        if not np.all(np.diff(offsets) == 3):
            raise InputError("mesh faces could not be triangulated", p)
        f = conn.astype(np.int64).reshape(-1, 3)
    else:
        f = np.zeros((0, 3), dtype=np.int64)
    return v, f


def _check_stl(p: Path) -> None:
    """Cheap sanity check so a random file is reported instead of read as garbage."""
    size = p.stat().st_size
    with open(p, "rb") as fh:
        head = fh.read(84)
    if head[:5].lower() == b"solid":
        with open(p, "rb") as fh:
            text = fh.read(4096).lower()
        if b"facet" in text or b"endsolid" in text:
            return
    if len(head) < 84:
        raise InputError("not an STL file (too short)", p)
    (n,) = struct.unpack("<I", head[80:84])
    if size != 84 + 50 * n:
        raise InputError(f"not a binary STL file ({size} bytes for {n} triangles)", p)
