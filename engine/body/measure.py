"""Anthropometric measurements of a body surface mesh (vertices in LPS mm).

The body's long axis ``up`` (unit vector toward the head) is +z (superior) for any body in
DICOM patient coordinates, standing or lying. Circumferences are taken on plane sections:
the closed contour of the mesh cut by a plane, the loop around a given centre point chosen;
``tape`` circumferences are the perimeter of that loop's convex hull (what a tape measure
spans), ``contour`` the loop length. Definitions (after ANSUR II where they exist):

* stature: extent along ``up``;
* volume: signed tetrahedron sum over the (closed) surface; mass = volume x 985 kg/m^3;
* chest: the largest torso circumference (plane normal to ``up``) between halfway from the
  waist to the chest landmark and the chest landmark (armpits), at levels where the arms are
  not merged into the torso loop (bust);
* waist: the smallest torso circumference between the hip joints and the chest (natural
  waist); for a model with a waist vertex ring (Anny) the ring's closed length, as Anny's
  own anthropometry measures it (the ring is not planar: it runs 1-2 % longer than a
  planar tape at that level);
* hip: the largest torso circumference between 25 % of the hip-knee distance below the hip
  joints and halfway to the waist (buttocks);
* thigh: plane normal to the femur axis, one third of the way from hip to knee;
* upper arm: plane normal to the humerus axis at mid shoulder-elbow;
* segment lengths: distances between joint centres.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import ConvexHull, QhullError

from ..surface import signed_volume

BODY_DENSITY_KG_M3 = 985.0


def stature_mm(vertices: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> float:
    """Extent of the body along ``up`` (mm)."""
    h = np.asarray(vertices, float) @ _unit(up)
    return float(h.max() - h.min())


def volume_mm3(vertices: ArrayLike, faces: ArrayLike) -> float:
    """Enclosed volume (mm^3) of a closed triangle mesh: |sum of signed tetrahedra|."""
    return abs(signed_volume(np.asarray(vertices, float), np.asarray(faces, np.int64)))


def mass_kg(volume_mm3_: float, density_kg_m3: float = BODY_DENSITY_KG_M3) -> float:
    return volume_mm3_ * 1e-9 * density_kg_m3


def bmi(mass: float, stature_mm_: float) -> float:
    return mass / (stature_mm_ / 1000.0) ** 2


def _unit(v: ArrayLike) -> NDArray[np.float64]:
    v = np.asarray(v, float).reshape(3)
    n = np.linalg.norm(v)
    if n == 0:
        raise ValueError("zero direction vector")
    return v / n


def plane_basis(normal: ArrayLike) -> tuple[NDArray, NDArray]:
    """Two unit vectors spanning the plane of ``normal``."""
    n = _unit(normal)
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


def section_loops(vertices: ArrayLike, faces: ArrayLike, origin: ArrayLike, normal: ArrayLike
                  ) -> list[NDArray[np.float64]]:
    """Closed contours (each (K, 3), mm) of the mesh cut by the plane through ``origin``.

    Open chains (the plane crossing a hole in the mesh) are returned too, as they are.
    """
    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    n = _unit(normal)
    d = (v - np.asarray(origin, float)) @ n
    d = np.where(d == 0.0, 1e-9, d)  # nothing exactly on the plane
    s = d[f] > 0
    cut = s.any(1) & ~s.all(1)
    fc = f[cut]
    if len(fc) == 0:
        return []
    # the two crossed edges of each cut face
    e = np.stack([fc[:, [0, 1]], fc[:, [1, 2]], fc[:, [2, 0]]], 1)  # (M, 3, 2)
    crossed = (d[e[..., 0]] > 0) != (d[e[..., 1]] > 0)  # (M, 3), two True per row
    pairs = np.sort(e[crossed].reshape(-1, 2, 2), axis=2)  # (M, 2, 2)
    flat = pairs.reshape(-1, 2)
    keys, inv = np.unique(flat[:, 0] * (len(v) + 1) + flat[:, 1], return_inverse=True)
    inv = inv.reshape(-1, 2)
    i0, i1 = keys // (len(v) + 1), keys % (len(v) + 1)
    t = d[i0] / (d[i0] - d[i1])
    pts = v[i0] + t[:, None] * (v[i1] - v[i0])
    # adjacency: each edge point links to the other edge point of each face it belongs to
    nbrs: list[list[int]] = [[] for _ in range(len(keys))]
    for a, b in inv:
        nbrs[a].append(b)
        nbrs[b].append(a)
    seen = np.zeros(len(keys), bool)
    loops = []
    # start open chains at their ends first, then the closed loops
    starts = [k for k in range(len(keys)) if len(nbrs[k]) == 1] + list(range(len(keys)))
    for s0 in starts:
        if seen[s0]:
            continue
        chain = [s0]
        seen[s0] = True
        cur, prev = s0, -1
        while True:
            nxt = next((x for x in nbrs[cur] if x != prev and not seen[x]), None)
            if nxt is None:
                break
            chain.append(nxt)
            seen[nxt] = True
            prev, cur = cur, nxt
        if len(chain) >= 3:
            loops.append(pts[chain])
    return loops


def _to_plane(points: NDArray, origin: NDArray, normal: NDArray) -> NDArray:
    e1, e2 = plane_basis(normal)
    q = points - origin
    return np.stack([q @ e1, q @ e2], -1)


def _inside(poly: NDArray, p: NDArray) -> bool:
    """Point-in-polygon (even-odd) in 2-D."""
    x, y = p
    xs, ys = poly[:, 0], poly[:, 1]
    xn, yn = np.roll(xs, -1), np.roll(ys, -1)
    cond = (ys > y) != (yn > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = xs + (y - ys) * (xn - xs) / (yn - ys)
    return bool(np.count_nonzero(cond & (x < xint)) % 2)


def loop_length(loop: NDArray, closed: bool = True) -> float:
    seg = np.diff(np.vstack([loop, loop[:1]]) if closed else loop, axis=0)
    return float(np.linalg.norm(seg, axis=1).sum())


def hull_perimeter(points2d: NDArray) -> float:
    """Perimeter of the 2-D convex hull (mm)."""
    try:
        return float(ConvexHull(points2d).area)  # in 2-D, 'area' is the perimeter
    except (QhullError, ValueError):
        return 0.0


def band_tape(vertices: ArrayLike, level_mm: float, centre: ArrayLike, half_width_mm: float,
              band_mm: float = 8.0) -> float:
    """Horizontal tape (mm) of a surface given by its vertices only (no faces; world LPS mm,
    +z up): the perimeter of the convex hull, in the x-y plane, of the vertices within
    ``band_mm`` of height ``level_mm`` and within ``half_width_mm`` of ``centre`` along x
    (left-right; what keeps hanging arms out of a torso girth). 0 when too few vertices."""
    v = np.asarray(vertices, float)
    c = np.asarray(centre, float)
    sel = (np.abs(v[:, 2] - level_mm) < band_mm) & (np.abs(v[:, 0] - c[0]) < half_width_mm)
    return hull_perimeter(v[sel, :2]) if np.count_nonzero(sel) >= 3 else 0.0


@dataclass
class Section:
    """One plane-section loop: ``tape`` = convex-hull perimeter, ``contour`` = loop length (mm)."""

    tape: float
    contour: float
    level: NDArray[np.float64]
    loop: NDArray[np.float64]


def circumference(vertices: ArrayLike, faces: ArrayLike, origin: ArrayLike, normal: ArrayLike,
                  around: ArrayLike | None = None, require_inside: bool = True) -> Section | None:
    """The section loop around ``around`` (default ``origin``) in the plane (origin, normal).

    Returns None when no loop encloses the point (``require_inside``) or the plane misses.
    Without ``require_inside`` the loop whose centroid is nearest is used.
    """
    o = np.asarray(origin, float)
    n = _unit(normal)
    c = o if around is None else np.asarray(around, float)
    c = c - ((c - o) @ n) * n  # onto the plane
    loops = section_loops(vertices, faces, o, n)
    if not loops:
        return None
    c2 = _to_plane(c[None], o, n)[0]
    best = None
    for lp in loops:
        p2 = _to_plane(lp, o, n)
        if _inside(p2, c2):
            if best is None or hull_perimeter(p2) < hull_perimeter(_to_plane(best, o, n)):
                best = lp  # innermost enclosing loop
    if best is None:
        if require_inside:
            return None
        best = min(loops, key=lambda lp: float(np.linalg.norm(lp.mean(0) - c)))
    p2 = _to_plane(best, o, n)
    return Section(hull_perimeter(p2), loop_length(best), o, best)


@dataclass
class BodyMeasurements:
    """Measurements of one body (lengths mm, volume litres, mass kg, BMI kg/m^2)."""

    stature_mm: float
    volume_l: float
    mass_kg: float
    bmi: float
    chest_mm: float | None = None
    waist_mm: float | None = None
    hip_mm: float | None = None
    thigh_mm: dict[str, float] = field(default_factory=dict)
    upper_arm_mm: dict[str, float] = field(default_factory=dict)
    segments_mm: dict[str, float] = field(default_factory=dict)
    levels_mm: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


_SEGMENTS = {
    "upper_arm": ("shoulder", "elbow"), "forearm": ("elbow", "wrist"),
    "thigh": ("hip", "knee"), "shank": ("knee", "ankle"),
}


def _scan(vertices, faces, up, centre, lo, hi, steps, pick, accept=None):
    """Torso circumference scan between heights lo..hi (along up) choosing min or max tape."""
    best = None
    for h in np.linspace(lo, hi, steps):
        o = centre + (h - centre @ up) * up
        s = circumference(vertices, faces, o, up)
        if s is not None and accept is not None and not accept(s):
            continue
        if s is not None and (best is None or pick(s.tape, best.tape)):
            best = s
    return best


def measure_body(vertices: ArrayLike, faces: ArrayLike, landmarks: dict[str, ArrayLike],
                 up: ArrayLike = (0.0, 0.0, 1.0),
                 waist_plane: tuple[ArrayLike, ArrayLike] | None = None,
                 waist_ring: ArrayLike | None = None,
                 density_kg_m3: float = BODY_DENSITY_KG_M3, scan_steps: int = 15) -> BodyMeasurements:
    """All measurements of a body mesh.

    ``landmarks`` maps :data:`engine.body.model.LANDMARK_NAMES` to joint centres (mm); the
    circumferences need ``pelvis``, ``chest``, ``hip.*``, ``knee.*``, ``shoulder.*``,
    ``elbow.*`` and are left out when a landmark is missing. The waist is, in order of
    preference: the closed length of the vertex ring ``waist_ring`` (indices; a model's own
    waist ring, following the skin), the tape on ``waist_plane`` (point, normal), the minimum
    scan.
    """
    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    u = _unit(up)
    lm = {k: np.asarray(p, float) for k, p in landmarks.items()}
    st = stature_mm(v, u)
    vol = volume_mm3(v, f)
    m = mass_kg(vol, density_kg_m3)
    out = BodyMeasurements(st, vol * 1e-6, m, bmi(m, st))
    have_hips = all(k in lm for k in ("hip.L", "hip.R", "knee.L", "knee.R", "pelvis"))
    if have_hips and "chest" in lm:
        hip_c = (lm["hip.L"] + lm["hip.R"]) / 2
        centre = lm["pelvis"]
        h_hip, h_chest = float(hip_c @ u), float(lm["chest"] @ u)
        if waist_ring is not None:
            ring = v[np.asarray(waist_ring, np.int64)]
            out.waist_mm = loop_length(ring)
            out.levels_mm["waist"] = float((ring @ u).mean())
            s = None
        elif waist_plane is not None:
            s = circumference(v, f, waist_plane[0], waist_plane[1], around=(centre + lm["chest"]) / 2)
        else:
            s = _scan(v, f, u, (centre + lm["chest"]) / 2, h_hip + 0.2 * (h_chest - h_hip),
                      h_chest - 0.1 * (h_chest - h_hip), scan_steps, lambda a, b: a < b)
        if s is not None:
            out.waist_mm = s.tape
            out.levels_mm["waist"] = float(s.level @ u)
        h_waist = out.levels_mm.get("waist", h_hip + 0.5 * (h_chest - h_hip))
        if "shoulder.L" in lm and "shoulder.R" in lm:
            lateral = lm["shoulder.L"] - lm["shoulder.R"]
            lateral -= (lateral @ u) * u
            half = 0.5 * float(np.linalg.norm(lateral))
            lateral /= max(2 * half, 1e-9)

            def torso_only(sec: Section) -> bool:  # arms not merged into the loop
                w = (sec.loop - lm["chest"]) @ lateral
                return float(np.abs(w).max()) < 1.05 * half
        else:
            def torso_only(sec: Section) -> bool:
                return True
        s = _scan(v, f, u, lm["chest"], h_waist + 0.5 * (h_chest - h_waist), h_chest, scan_steps,
                  lambda a, b: a > b, accept=torso_only)
        if s is not None:
            out.chest_mm = s.tape
            out.levels_mm["chest"] = float(s.level @ u)
        h_knee = float((lm["knee.L"] + lm["knee.R"]) @ u / 2)
        s = _scan(v, f, u, centre, h_hip - 0.25 * (h_hip - h_knee), h_hip + 0.5 * (h_waist - h_hip),
                  scan_steps, lambda a, b: a > b)
        if s is not None:
            out.hip_mm = s.tape
            out.levels_mm["hip"] = float(s.level @ u)
    for side in ("L", "R"):
        hip, knee = lm.get(f"hip.{side}"), lm.get(f"knee.{side}")
        if hip is not None and knee is not None:
            p = hip + (knee - hip) / 3
            s = circumference(v, f, p, knee - hip)
            if s is not None:
                out.thigh_mm[side] = s.tape
        sh, el = lm.get(f"shoulder.{side}"), lm.get(f"elbow.{side}")
        if sh is not None and el is not None:
            s = circumference(v, f, (sh + el) / 2, el - sh)
            if s is not None:
                out.upper_arm_mm[side] = s.tape
        for name, (a, b) in _SEGMENTS.items():
            pa, pb = lm.get(f"{a}.{side}"), lm.get(f"{b}.{side}")
            if pa is not None and pb is not None:
                out.segments_mm[f"{name}.{side}"] = float(np.linalg.norm(pb - pa))
    if "shoulder.L" in lm and "shoulder.R" in lm:
        out.segments_mm["shoulder_width"] = float(np.linalg.norm(lm["shoulder.L"] - lm["shoulder.R"]))
    if "hip.L" in lm and "hip.R" in lm:
        out.segments_mm["hip_width"] = float(np.linalg.norm(lm["hip.L"] - lm["hip.R"]))
    if "pelvis" in lm and "neck" in lm:
        out.segments_mm["torso"] = float(np.linalg.norm(lm["neck"] - lm["pelvis"]))
    return out


def measure_model(model, shape=None, pose=None) -> BodyMeasurements:  # type: ignore[no-untyped-def]
    """Measure a :class:`~engine.body.model.BodyModel` body (rest pose unless ``pose``)."""
    import torch

    with torch.no_grad():
        out = model(shape, pose)
    verts = (out.rest_vertices if pose is None else out.vertices)[0].double().numpy()
    joints = (out.rest_joints if pose is None else out.joints)[0].double().numpy()
    lm = {k: joints[j] for k, j in model.landmarks.items()}
    up = np.array([0.0, 0.0, 1.0])  # superior, in LPS
    ring = getattr(model, "waist_ring", None)
    ring = ring if ring is not None and len(ring) >= 3 else None
    return measure_body(verts, model.faces, lm, up=up, waist_ring=ring)


def ring_plane(points: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> tuple[NDArray, NDArray]:
    """Least-squares plane (centroid, unit normal pointing along ``up``) of a vertex ring."""
    p = np.asarray(points, float)
    c = p.mean(0)
    n = np.linalg.svd(p - c)[2][-1]
    return c, n if n @ _unit(up) >= 0 else -n
