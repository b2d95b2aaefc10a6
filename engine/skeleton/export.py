"""Exports of a placed skeleton: bone meshes, the subject-scaled OpenSim model, the pose.

* :func:`write_bone_meshes` -- posed bone meshes (world LPS mm) as OBJ, PLY, STL (through
  :func:`engine.io.mesh.write_mesh`) and GLB (:func:`write_glb`, a small glTF 2.0 binary
  writer: one node and mesh per bone, positions in metres in glTF's +Y-up frame).
* :func:`write_osim` -- the subject's skeleton as an OpenSim model (3.x file layout, the one
  of the Rajagopal 2015 model, read by OpenSim, nimblephysics and
  :func:`engine.skeleton.osim.load_osim`), with its bone meshes (body frames, m) in
  ``Geometry/`` beside it as ASCII ``.vtp`` (OpenSim's reader takes only ascii DataArrays)
  and ``.vtp.ply`` (the file nimblephysics loads for a ``.vtp``) and its bony landmarks as
  markers. Every joint is a
  ``CustomJoint``; BSM's own joints become CustomJoints too:

  - spine (constant curvature): the three rotations exactly (X bending, Z extension,
    Y twist, as BSM composes them); the arc's translation as SimmSplines of single
    coordinates (x and y of extension, z of bending): exact for extension and twist, while
    bending leaves out the arc's shortening (``L a^2 / 6``: 4 mm for a 25 cm thorax bent
    0.3 rad); the vertebrae ride rigidly on their segment's end body (BSM spreads them along
    the arc);
  - scapulothoracic (ellipsoid): the parent frame carries the ellipsoid's mobiliser frame,
    the rotations are exact and turn the scapula about the ellipsoid's centre (the body sits
    the rest contact distance out along the surface normal: exact for a sphere); what the
    ellipsoid adds is a small remainder, each axis a SimmSpline of the coordinate that moves
    it most, the other angle held at a chosen pose's value (the exported pose, else
    ``q_rest``): exact at that elevation for any abduction and upward rotation, off by about
    45 mm per rad of elevation away from it (the test rig: 4.5 mm at the hand for 0.1 rad). Which point is the "joint": OpenSim's scapulothoracic joint
    frame (its child frame) is the centre of that sphere, while Intus's joint centre (FK's
    ``joint_centres``, ``joints.json``) is the scapula's contact point on the ellipsoid, the
    contact distance (about 0.15-0.2 m) further out along that frame's z axis.

  Spline multipliers (the bone scales of the knee's translation functions) are folded into
  the spline values, so no ``MultiplierFunction`` is needed.
* :func:`write_points` / :func:`read_points` -- named points (joint centres, landmarks; LPS mm)
  as ``.json`` or ``.csv``.
* :func:`write_mot` -- poses as an OpenSim motion file (``.mot``: rotations in degrees,
  translations in metres, one row per frame).
"""
from __future__ import annotations

import json
import struct
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import torch
from numpy.typing import NDArray

from ..atomic import write_text_atomic, write_with
from ..errors import InputError, ModelError
from ..mesh import Mesh
from .bsm import POSE_DOF, ROOT_TRANSLATION
from .functions import (Constant, Function, LinearFunction, MultiplierFunction, NaturalCubicSpline,
                        PiecewiseLinearFunction, PolynomialFunction, SimmSpline)
from .kinematics import ConstantCurvatureJoint, EllipsoidJoint, SpatialJoint
from .placement import SubjectSkeleton

COORDS = tuple(POSE_DOF) + tuple(ROOT_TRANSLATION)
MESH_FORMATS = ("obj", "ply", "stl", "glb")
_TRANSLATIONAL = set(ROOT_TRANSLATION)
#: share of the Rajagopal torso's mass given to each body cut from it
_TORSO_SHARE = {"lumbar_body": 0.22, "thorax": 0.52, "head": 0.2, "scapula_r": 0.03, "scapula_l": 0.03}


# -- meshes ----------------------------------------------------------------------------------
def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def write_glb(meshes: Sequence[Mesh], path: str | Path) -> Path:
    """Write meshes (LPS mm) as one binary glTF 2.0 file: a node per mesh, positions in m in
    glTF axes (+X left, +Y up, +Z anterior: LPS -> (x, z, -y))."""
    p = Path(path)
    if not meshes:
        raise InputError("no meshes to write", p)
    chunks: list[bytes] = []
    views, accessors, gl_meshes, nodes, materials = [], [], [], [], []
    offset = 0
    for k, m in enumerate(meshes):
        v = np.asarray(m.vertices, float) / 1000.0
        pos = np.stack([v[:, 0], v[:, 2], -v[:, 1]], 1).astype(np.float32)
        idx = np.asarray(m.faces, np.uint32).reshape(-1)
        for data, target in ((pos.tobytes(), 34962), (idx.tobytes(), 34963)):
            pad = (-len(data)) % 4
            views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(data), "target": target})
            chunks.append(data + b"\0" * pad)
            offset += len(data) + pad
        accessors.append({"bufferView": 2 * k, "componentType": 5126, "count": len(pos), "type": "VEC3",
                          "min": pos.min(0).tolist(), "max": pos.max(0).tolist()})
        accessors.append({"bufferView": 2 * k + 1, "componentType": 5125, "count": len(idx), "type": "SCALAR"})
        rgb = [c / 255.0 for c in m.color] + [1.0]
        materials.append({"pbrMetallicRoughness": {"baseColorFactor": rgb, "metallicFactor": 0.0}})
        gl_meshes.append({"name": m.name, "primitives": [{"attributes": {"POSITION": 2 * k}, "indices": 2 * k + 1,
                                                          "material": k}]})
        nodes.append({"name": m.name, "mesh": k})
    binary = b"".join(chunks)
    doc = {"asset": {"version": "2.0", "generator": "Intus"}, "scene": 0,
           "scenes": [{"nodes": list(range(len(nodes)))}], "nodes": nodes, "meshes": gl_meshes,
           "materials": materials, "accessors": accessors, "bufferViews": views,
           "buffers": [{"byteLength": len(binary)}]}
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * ((-len(js)) % 4)
    total = 12 + 8 + len(js) + 8 + len(binary)
    blob = (struct.pack("<III", 0x46546C67, 2, total) + struct.pack("<II", len(js), 0x4E4F534A) + js
            + struct.pack("<II", len(binary), 0x004E4942) + binary)
    write_with(p, lambda tmp: tmp.write_bytes(blob))
    return p


def write_bone_meshes(meshes: Sequence[Mesh], folder: str | Path, formats: Iterable[str] = MESH_FORMATS,
                      prefix: str = "", glb_name: str = "bones") -> list[Path]:
    """One file per mesh and format (``<prefix><name>.<ext>``, names made file-safe); GLB:
    one file with all meshes (``<prefix><glb_name>.glb``). Returns the written paths."""
    from ..io.mesh import write_mesh

    out_dir = Path(folder)
    out_dir.mkdir(parents=True, exist_ok=True)
    fmts = [f.lower().lstrip(".") for f in formats]
    bad = [f for f in fmts if f not in MESH_FORMATS]
    if bad:
        raise InputError(f"unknown mesh formats {bad}; choose from {', '.join(MESH_FORMATS)}", out_dir)
    paths = []
    for f in fmts:
        if f == "glb":
            paths.append(write_glb(meshes, out_dir / f"{prefix}{glb_name}.glb"))
            continue
        for m in meshes:
            p = out_dir / f"{prefix}{_safe(m.name)}.{f}"
            write_mesh(m, p)
            paths.append(p)
    return paths


# -- motion ----------------------------------------------------------------------------------
def write_mot(path: str | Path, q: Any, times: Sequence[float] | None = None,
              names: Sequence[str] = COORDS, name: str = "intus_pose") -> Path:
    """OpenSim motion file of poses ``q`` (T, 49) or (49,) (rad / m, BSM order):
    rotational coordinates in degrees, translations in metres."""
    arr = np.atleast_2d(np.asarray(q, dtype=np.float64))
    if arr.shape[1] != len(names):
        raise InputError(f"poses must have {len(names)} coordinates, got {arr.shape[1]}", Path(path))
    t = np.arange(len(arr), dtype=float) if times is None else np.asarray(times, float)
    deg = np.array([n not in _TRANSLATIONAL for n in names])
    vals = np.where(deg, np.degrees(arr), arr)
    lines = [name, "version=1", f"nRows={len(arr)}", f"nColumns={len(names) + 1}", "inDegrees=yes", "endheader",
             "\t".join(["time", *names])]
    lines += ["\t".join([f"{t[i]:.6f}", *(f"{x:.8f}" for x in vals[i])]) for i in range(len(arr))]
    p = Path(path)
    write_text_atomic(p, "\n".join(lines) + "\n")
    return p


def read_mot(path: str | Path) -> tuple[list[str], NDArray[np.float64], NDArray[np.float64]]:
    """(names, times (T,), values (T, n) in rad / m) of a ``.mot`` written by :func:`write_mot`
    (or OpenSim)."""
    p = Path(path)
    try:
        lines = p.read_text().splitlines()
        end = next(i for i, s in enumerate(lines) if s.strip().lower() == "endheader")
        header = {k.strip(): v.strip() for k, v in (s.split("=", 1) for s in lines[:end] if "=" in s)}
        names = lines[end + 1].split("\t")
        data = np.array([[float(x) for x in s.split()] for s in lines[end + 2:] if s.strip()])
    except (OSError, StopIteration, ValueError, IndexError) as exc:
        raise InputError(f"not a readable motion file ({exc})", p) from exc
    vals = data[:, 1:]
    if header.get("inDegrees", "no").lower() == "yes":
        rot = np.array([n not in _TRANSLATIONAL for n in names[1:]])
        vals = np.where(rot, np.radians(vals), vals)
    return names[1:], data[:, 0], vals


# -- OpenSim model ---------------------------------------------------------------------------
def _bake(fn: Function, scale: float = 1.0) -> Function:
    """Fold multipliers into the function (spline values scale exactly)."""
    if isinstance(fn, MultiplierFunction):
        return _bake(fn.function, scale * float(fn.scale))
    if scale == 1.0:
        return fn
    if isinstance(fn, Constant):
        return Constant(scale * fn.value)
    if isinstance(fn, LinearFunction):
        return LinearFunction(scale * fn.slope, scale * fn.intercept)
    if isinstance(fn, (SimmSpline, NaturalCubicSpline, PiecewiseLinearFunction)):
        return type(fn)(tuple(fn.x), tuple(scale * np.asarray(fn.y)))
    if isinstance(fn, PolynomialFunction):
        return PolynomialFunction(tuple(scale * np.asarray(fn.coefficients)))
    raise ModelError(f"cannot export a {type(fn).__name__}")


def _fmt(a: Iterable[float]) -> str:
    return " ".join(f"{float(x):.10g}" for x in a)


def _function_element(holder: ET.Element, fn: Function) -> None:
    """Append ``fn`` (multipliers folded in) to ``holder`` as an OpenSim function element."""
    fn = _bake(fn)
    if isinstance(fn, Constant):
        ET.SubElement(ET.SubElement(holder, "Constant"), "value").text = f"{fn.value:.10g}"
    elif isinstance(fn, LinearFunction):
        ET.SubElement(ET.SubElement(holder, "LinearFunction"), "coefficients").text = _fmt([fn.slope, fn.intercept])
    elif isinstance(fn, (SimmSpline, NaturalCubicSpline, PiecewiseLinearFunction)):
        el = ET.SubElement(holder, type(fn).__name__)
        ET.SubElement(el, "x").text = _fmt(fn.x)
        ET.SubElement(el, "y").text = _fmt(fn.y)
    elif isinstance(fn, PolynomialFunction):
        ET.SubElement(ET.SubElement(holder, "PolynomialFunction"), "coefficients").text = _fmt(fn.coefficients)
    else:  # pragma: no cover - _bake raised already
        raise ModelError(f"cannot export a {type(fn).__name__}")


def euler_from_matrix(r: NDArray) -> NDArray[np.float64]:
    """X-Y-Z body-fixed Euler angles (rad) of ``r`` (``Rx(a) Ry(b) Rz(c)``, OpenSim's)."""
    r = np.asarray(r, float)
    b = float(np.arcsin(np.clip(r[0, 2], -1.0, 1.0)))
    if abs(r[0, 2]) < 1 - 1e-10:
        a = float(np.arctan2(-r[1, 2], r[2, 2]))
        c = float(np.arctan2(-r[0, 1], r[0, 0]))
    else:  # gimbal lock: put everything in a
        a = float(np.arctan2(r[2, 1], r[1, 1]))
        c = 0.0
    return np.array([a, b, c])


def _spline(fn, lo: float, hi: float, n: int = 25) -> SimmSpline:  # type: ignore[no-untyped-def]
    """SimmSpline through ``n`` samples of a numeric function on [lo, hi] (a 15 % margin)."""
    m = 0.15 * (hi - lo)
    x = np.linspace(lo - m, hi + m, n)
    return SimmSpline(tuple(x.tolist()), tuple(float(fn(v)) for v in x))


def _joint_axes(tree: Any, i: int, hold: NDArray | None = None
                ) -> tuple[list[tuple], NDArray[np.float64], NDArray[np.float64]]:
    """CustomJoint axes ``[(rotation, axis, coordinate index or -1, function)] * 6``, an
    extra rotation of the parent offset frame and the child offset frame (4x4) to write.
    ``hold`` (independent coordinates, rad): where an ellipsoid joint's splines hold the
    angle they do not follow (default 0), i.e. where they are exact."""
    joint = tree.joints[i]
    full = tree.full_coordinate_names
    x_cm = tree.child_offsets[i].copy()
    if isinstance(joint, SpatialJoint):
        return [(a.rotation, a.axis, a.index, a.function) for a in joint.axes], np.eye(3), x_cm
    kw = {"dtype": torch.float64}
    nf = len(full)

    def at(values: dict[int, float]) -> NDArray:
        qf = torch.zeros(1, nf, **kw)
        for k, v in values.items():
            qf[0, k] = v
        return joint.transform(qf)[0].numpy()

    if isinstance(joint, ConstantCurvatureJoint):
        ib, ie, it = joint.indices  # bending (x), extension (z), twist (y)
        rb, re_ = tree.ranges[ib], tree.ranges[ie]
        axes = [(True, np.array([1.0, 0, 0]), ib, LinearFunction(1.0, 0.0)),
                (True, np.array([0, 0, 1.0]), ie, LinearFunction(1.0, 0.0)),
                (True, np.array([0, 1.0, 0]), it, LinearFunction(1.0, 0.0)),
                (False, np.array([1.0, 0, 0]), ie, _spline(lambda v: at({ie: v})[0, 3], *re_)),
                (False, np.array([0, 1.0, 0]), ie, _spline(lambda v: at({ie: v})[1, 3], *re_)),
                (False, np.array([0, 0, 1.0]), ib, _spline(lambda v: at({ib: v})[2, 3], *rb))]
        return axes, np.eye(3), x_cm
    if isinstance(joint, EllipsoidJoint):
        # rotate about the ellipsoid centre (exact for a sphere of radius r: the body sits r
        # out along M's normal, put in the child offset); splines carry the small remainder
        e = joint.frame
        idx = joint.indices
        r = float(np.linalg.norm(at({})[:3, 3]))

        held = {k: float(hold[k]) if hold is not None and k < len(hold) else 0.0 for k in idx[:2]}

        def rest(values: dict[int, float]) -> NDArray:
            xm = at({**held, **values})
            return e.T @ xm[:3, 3] - r * (e.T @ xm[:3, :3])[:, 2]

        axes = [(True, np.eye(3)[k], idx[k], LinearFunction(float(joint.signs[k]), 0.0)) for k in range(3)]
        for k in range(3):  # translation along the mobiliser frame's axis k
            spans = []
            for c in (0, 1):
                lo, hi = tree.ranges[idx[c]]
                spans.append(float(np.ptp([rest({idx[c]: v})[k] for v in np.linspace(lo, hi, 9)])))
            c = int(np.argmax(spans))
            lo, hi = tree.ranges[idx[c]]
            axes.append((False, np.eye(3)[k], idx[c], _spline(lambda v, c=c, k=k: rest({idx[c]: v})[k], lo, hi)))
        x_cm[:3, 3] = x_cm[:3, :3] @ np.array([0.0, 0.0, -r]) + x_cm[:3, 3]
        return axes, e, x_cm
    raise ModelError(f"cannot export joint {tree.joint_names[i]!r} ({type(joint).__name__})")


def _body_meshes(skeleton: SubjectSkeleton) -> dict[str, list[tuple[str, NDArray, NDArray]]]:
    """Bone meshes in their body frames (m); spine levels fixed where they sit at q = 0."""
    model = skeleton.model
    q0 = torch.zeros(1, len(POSE_DOF), dtype=torch.float64)
    q = model.q(q0, torch.as_tensor(skeleton.q_rest[None, len(POSE_DOF):]))
    from .kinematics import fk
    res = fk(model.tree, q)
    levels = {s: model.level_transforms(res, q, s) for s in model.spine}
    out: dict[str, list] = {}
    for m in model.meshes:
        v = m.vertices
        if m.segment is not None:
            t_body = res.body(m.body)[0].numpy()
            t_lvl = levels[m.segment][m.level][0].numpy()
            rel = np.linalg.inv(t_body) @ t_lvl
            v = v @ rel[:3, :3].T + rel[:3, 3]
        out.setdefault(m.body, []).append((m.name, v, m.faces))
    return out


def write_vtp(vertices: NDArray, faces: NDArray, path: str | Path) -> Path:
    """A triangle mesh as ASCII VTK XML PolyData (``.vtp``), atomically.

    OpenSim reads ``.vtp`` through Simbody's ``PolygonalMesh::loadVtpFile``, which accepts
    only ``format="ascii"`` DataArrays holding plain values (no ``InformationKey`` children,
    as VTK's own writer adds): so the file is written here, minimal, and VTK reads it too.
    Vertices are written as given (body frame, m) to 10 significant digits (< 1e-10 m).
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(v) == 0 or len(f) == 0:
        raise InputError("a VTP mesh needs vertices and faces", Path(path))
    if f.min() < 0 or f.max() >= len(v):
        raise InputError("VTP mesh faces index vertices that do not exist", Path(path))

    def rows(a: NDArray, fmt: str) -> str:  # one C-level format call for the whole array
        line = " ".join([fmt] * a.shape[1]) + "\n"
        return ((line * len(a)) % tuple(a.ravel().tolist())).rstrip("\n")

    text = (
        '<?xml version="1.0"?>\n'
        '<VTKFile type="PolyData" version="0.1" byte_order="LittleEndian">\n'
        "  <PolyData>\n"
        f'    <Piece NumberOfPoints="{len(v)}" NumberOfVerts="0" NumberOfLines="0" '
        f'NumberOfStrips="0" NumberOfPolys="{len(f)}">\n'
        "      <Points>\n"
        '        <DataArray type="Float64" NumberOfComponents="3" format="ascii">\n'
        f"{rows(v, '%.10g')}\n"
        "        </DataArray>\n"
        "      </Points>\n"
        "      <Polys>\n"
        '        <DataArray type="Int64" Name="connectivity" format="ascii">\n'
        f"{rows(f, '%d')}\n"
        "        </DataArray>\n"
        '        <DataArray type="Int64" Name="offsets" format="ascii">\n'
        f"{rows(np.arange(3, 3 * len(f) + 1, 3).reshape(-1, 1), '%d')}\n"
        "        </DataArray>\n"
        "      </Polys>\n"
        "    </Piece>\n"
        "  </PolyData>\n"
        "</VTKFile>\n")
    p = Path(path)
    write_text_atomic(p, text)
    return p


def write_float_ply(vertices: NDArray, faces: NDArray, path: str | Path) -> Path:
    """Binary PLY with float32 vertices (the variant nimblephysics' loader reads)."""
    v = np.ascontiguousarray(vertices, dtype="<f4")
    f = np.asarray(faces, np.int64)
    head = ("ply\nformat binary_little_endian 1.0\ncomment written by Intus (body frame, m)\n"
            f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
            f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n").encode()
    rec = np.empty(len(f), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    rec["n"] = 3
    rec["idx"] = f
    data = head + v.tobytes() + rec.tobytes()
    p = Path(path)
    write_with(p, lambda tmp: tmp.write_bytes(data))
    return p


def write_osim(skeleton: SubjectSkeleton, path: str | Path, name: str = "intus_subject",
               markers: bool = True, exact_at: Any = None) -> Path:
    """Write the subject-scaled skeleton as an OpenSim model (see the module docstring).
    Bone meshes go to ``Geometry/`` beside ``path``. ``exact_at``: tree coordinates (49,)
    whose scapular elevation the scapulothoracic splines hold (default ``q_rest``; the
    model is exact there). Returns ``path``."""
    p = Path(path)
    if p.suffix.lower() != ".osim":
        raise InputError("an OpenSim model file must end in .osim", p)
    geo = p.parent / "Geometry"
    geo.mkdir(parents=True, exist_ok=True)
    tree = skeleton.tree
    src = skeleton.model.source
    full = tree.full_coordinate_names
    n_pose = len(POSE_DOF)
    defaults = np.zeros(tree.n_coordinates)
    defaults[n_pose:] = skeleton.q_rest[n_pose:]
    meshes = _body_meshes(skeleton)
    owner: dict[int, int] = {}  # coordinate index -> joint index using it first
    joint_axes = {}
    for i in range(len(tree.body_names)):
        axes, extra, cm = _joint_axes(tree, i, np.asarray(skeleton.q_rest if exact_at is None else exact_at, float))
        joint_axes[i] = (axes, extra, cm)
        for a in axes:
            if a[2] >= 0:
                owner.setdefault(a[2], i)
    dep = {tree.n_coordinates + k for k in range(len(tree.dependent_names))}

    doc = ET.Element("OpenSimDocument", Version="30000")
    model = ET.SubElement(doc, "Model", name=name)
    ET.SubElement(model, "credits").text = "Intus: BSM skeleton (Rajagopal 2015 + SKEL-style spine and scapulae) scaled to a subject"
    ET.SubElement(model, "length_units").text = "meters"
    ET.SubElement(model, "force_units").text = "N"
    ET.SubElement(model, "gravity").text = "0 -9.80665 0"
    bodyset = ET.SubElement(ET.SubElement(model, "BodySet"), "objects")

    def inertial(el: ET.Element, mass: float, com: NDArray, diag: NDArray) -> None:
        ET.SubElement(el, "mass").text = f"{mass:.8g}"
        ET.SubElement(el, "mass_center").text = _fmt(com)
        for k, v in zip(("xx", "yy", "zz"), diag):
            ET.SubElement(el, f"inertia_{k}").text = f"{max(float(v), 1e-6):.8g}"
        for k in ("xy", "xz", "yz"):
            ET.SubElement(el, f"inertia_{k}").text = "0"

    ground = ET.SubElement(bodyset, "Body", name="ground")
    inertial(ground, 0.0, np.zeros(3), np.zeros(3))
    ET.SubElement(ground, "Joint")
    src_bodies = {b.name: b for b in src.bodies}
    torso = src_bodies.get("torso")
    for i, bname in enumerate(tree.body_names):
        body = ET.SubElement(bodyset, "Body", name=bname)
        s = skeleton.scales[bname]
        vol = float(np.prod(s))
        if bname in src_bodies:
            b = src_bodies[bname]
            inertial(body, b.mass * vol, s * b.mass_center, np.diag(b.inertia) * vol * float(np.mean(s)) ** 2)
        else:
            share = _TORSO_SHARE.get(bname, 0.05)
            mass = (torso.mass if torso is not None else 26.0) * share * vol
            inertial(body, mass, np.zeros(3), np.full(3, mass * 0.01))
        holder = ET.SubElement(body, "Joint")
        jel = ET.SubElement(holder, "CustomJoint", name=tree.joint_names[i])
        p_idx = tree.parents[i]
        ET.SubElement(jel, "parent_body").text = "ground" if p_idx < 0 else tree.body_names[p_idx]
        axes, extra, x_cm = joint_axes[i]
        x_pf = tree.parent_offsets[i].copy()
        x_pf[:3, :3] = x_pf[:3, :3] @ extra
        ET.SubElement(jel, "location_in_parent").text = _fmt(x_pf[:3, 3])
        ET.SubElement(jel, "orientation_in_parent").text = _fmt(euler_from_matrix(x_pf[:3, :3]))
        ET.SubElement(jel, "location").text = _fmt(x_cm[:3, 3])
        ET.SubElement(jel, "orientation").text = _fmt(euler_from_matrix(x_cm[:3, :3]))
        cset = ET.SubElement(ET.SubElement(jel, "CoordinateSet"), "objects")
        for k in sorted({a[2] for a in axes if a[2] >= 0 and owner[a[2]] == i}):
            c = ET.SubElement(cset, "Coordinate", name=full[k])
            if k in dep:
                mt, default, rng = "coupled", 0.0, (-np.pi, np.pi)
            else:
                mt = "translational" if full[k] in _TRANSLATIONAL else "rotational"
                default = float(defaults[k])
                rng = (-5.0, 5.0) if mt == "translational" else tuple(tree.ranges[k])
            ET.SubElement(c, "motion_type").text = mt
            ET.SubElement(c, "default_value").text = f"{default:.10g}"
            ET.SubElement(c, "range").text = _fmt(rng)
            ET.SubElement(c, "clamped").text = "true" if mt == "rotational" else "false"
            ET.SubElement(c, "locked").text = "false"
        ET.SubElement(jel, "reverse").text = "false"
        st = ET.SubElement(jel, "SpatialTransform")
        for k, (rot, axis, idx, fn) in enumerate(axes):
            ta = ET.SubElement(st, "TransformAxis", name=f"rotation{k + 1}" if k < 3 else f"translation{k - 2}")
            ET.SubElement(ta, "coordinates").text = full[idx] if idx >= 0 else ""
            ET.SubElement(ta, "axis").text = _fmt(axis)
            _function_element(ET.SubElement(ta, "function"), fn if idx >= 0 else Constant(float(fn(np.zeros(1))[0])))
        vo = ET.SubElement(body, "VisibleObject")
        gset = ET.SubElement(vo, "GeometrySet")
        objs = ET.SubElement(gset, "objects")
        for mname, v, f in meshes.get(bname, []):
            fname = f"{_safe(bname)}__{_safe(mname)}.vtp"
            write_vtp(v, f, geo / fname)
            write_float_ply(v, f, geo / (fname + ".ply"))  # what nimblephysics loads for a .vtp
            dg = ET.SubElement(objs, "DisplayGeometry")
            ET.SubElement(dg, "geometry_file").text = fname
            ET.SubElement(dg, "color").text = "1 1 1"
            ET.SubElement(dg, "texture_file")
            ET.SubElement(dg, "transform").text = "0 0 0 0 0 0"
            ET.SubElement(dg, "scale_factors").text = "1 1 1"
            ET.SubElement(dg, "display_preference").text = "4"
            ET.SubElement(dg, "opacity").text = "1"
        ET.SubElement(gset, "groups")
        ET.SubElement(vo, "scale_factors").text = "1 1 1"
        ET.SubElement(vo, "transform").text = "0 0 0 0 0 0"
        ET.SubElement(vo, "show_axes").text = "false"
        ET.SubElement(vo, "display_preference").text = "4"
    cons = ET.SubElement(ET.SubElement(model, "ConstraintSet"), "objects")
    for k, (ind, fn, sf) in enumerate(tree.dependent):
        cc = ET.SubElement(cons, "CoordinateCouplerConstraint", name=f"{tree.dependent_names[k]}_con")
        ET.SubElement(cc, "isDisabled").text = "false"
        _function_element(ET.SubElement(cc, "coupled_coordinates_function"), fn)
        ET.SubElement(cc, "independent_coordinate_names").text = tree.coordinate_names[ind]
        ET.SubElement(cc, "dependent_coordinate_name").text = tree.dependent_names[k]
        ET.SubElement(cc, "scale_factor").text = f"{sf:.10g}"
    if markers:
        ms = ET.SubElement(ET.SubElement(model, "MarkerSet"), "objects")
        for mname, (bname, loc) in sorted(skeleton.bony.items()):
            mk = ET.SubElement(ms, "Marker", name=mname)
            ET.SubElement(mk, "body").text = bname
            ET.SubElement(mk, "location").text = _fmt(loc)
            ET.SubElement(mk, "fixed").text = "false"
    ET.indent(doc, space="  ")
    text = '<?xml version="1.0" encoding="UTF-8" ?>\n' + ET.tostring(doc, encoding="unicode") + "\n"
    write_text_atomic(p, text)
    return p


def write_points(points: dict[str, Any], path: str | Path, meta: dict[str, Any] | None = None) -> Path:
    """Named 3-D points (joint centres, landmarks: ``{name: (3,) mm}``, world = DICOM LPS) to
    ``path``: ``.json`` -> ``{**meta, "frame": "LPS mm", "joints": {name: [x, y, z]}}``;
    ``.csv`` -> a header ``name,x_mm,y_mm,z_mm`` and one row a point (LPS mm, 3 decimals).
    ``InputError`` for another suffix or a point that is not 3 numbers. Atomic."""
    p = Path(path)
    rows = {}
    for k, v in points.items():
        a = np.asarray(v, float).reshape(-1)
        if a.shape != (3,) or not np.isfinite(a).all():
            raise InputError(f"point {k!r} is not three finite coordinates (mm)", p)
        rows[str(k)] = a.round(3)
    suffix = p.suffix.lower()
    if suffix == ".json":
        text = json.dumps({"frame": "LPS mm", **(meta or {}), "joints": {k: a.tolist() for k, a in rows.items()}},
                          indent=1)
    elif suffix == ".csv":
        text = "name,x_mm,y_mm,z_mm\n" + "".join(
            f"{k if ',' not in k else chr(34) + k + chr(34)},{a[0]:.3f},{a[1]:.3f},{a[2]:.3f}\n"
            for k, a in rows.items())
    else:
        raise InputError(f"points are written as .json or .csv, not {p.suffix or 'no suffix'!r}", p)
    p.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(p, text + ("\n" if suffix == ".json" else ""))
    return p


def read_points(path: str | Path) -> dict[str, NDArray[np.float64]]:
    """``{name: (3,) mm}`` from a file :func:`write_points` wrote (``.json`` or ``.csv``)."""
    import csv

    p = Path(path)
    if p.suffix.lower() == ".json":
        return {k: np.asarray(v, float) for k, v in json.loads(p.read_text())["joints"].items()}
    with open(p, newline="") as fh:
        return {r["name"]: np.array([float(r["x_mm"]), float(r["y_mm"]), float(r["z_mm"])])
                for r in csv.DictReader(fh)}


def export_skeleton(skeleton: SubjectSkeleton, folder: str | Path, q: Any = None,
                    formats: Iterable[str] = MESH_FORMATS, name: str = "intus_subject") -> dict[str, Any]:
    """Everything at once into ``folder``: ``<name>.osim`` (+ ``Geometry/``), ``<name>.mot``
    with the pose(s) ``q`` ((T, 49) or (49,); default the rest pose) and the posed bone meshes
    of the first pose in ``meshes/`` in each of ``formats``; the ``.osim`` is exact at the
    first pose (``write_osim``'s ``exact_at``). Returns the paths."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    qs = np.atleast_2d(skeleton.q_rest if q is None else np.asarray(q, float))
    osim = write_osim(skeleton, out / f"{name}.osim", name=name, exact_at=qs[0])
    mot = write_mot(out / f"{name}.mot", qs, name=name)
    meshes = write_bone_meshes(skeleton.bone_meshes(qs[0]), out / "meshes", formats)
    return {"osim": osim, "mot": mot, "meshes": meshes}

