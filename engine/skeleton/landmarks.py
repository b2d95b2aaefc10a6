"""Anatomical landmarks on a body model's surface, defined once as weighted vertex sets.

A landmark is ``p = sum_i w_i v_i`` over a few vertices ``v_i`` of the body mesh (weights sum
to 1), so every landmark -- and every regressor built on landmarks -- is linear in the
vertices and follows the body for every shape and pose of the same topology. The sets for
Anny ship in ``resources/landmarks/anny.json``; they were chosen once, by geometry, on Anny's
template (default phenotype, zero pose) with :func:`build_anny_landmarks`::

    python -m intus.engine.skeleton.landmarks build [--out resources/landmarks/anny.json] [--png check.png]

Each rule finds a point on the template surface (the extreme of a plane section in a
direction, the first hit of a ray from inside the body, or the mean of a vertex patch) and
stores it as the barycentric weights of the triangle it lies on (3 vertices), or as the
vertex patch with equal weights. The rules use the template's own joints (Anny bone heads)
only to place sections and rays. ``--png`` renders the template with the landmarks (front,
left, back and right views of the whole body and of the pelvis, knees, feet, shoulders and
arms) for a visual check.

The build is deterministic: the template is evaluated with torch on one thread (float
summation order, hence the template's last bits, depends on the thread count), every
ranking of the picks (extreme vertices and section points, nearest triangles, the ear's
vertex patch) treats scores within :data:`TIE_MM` of each other as ties broken by vertex
index, and each landmark stores its vertices in ascending order.

Frame: world LPS mm (+x the subject's left, +y posterior, +z superior). Landmarks are skin
points: bony landmarks lie deeper by the soft-tissue thickness, which the joint-centre
methods of :mod:`engine.skeleton.placement` account for where they need it.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError, ModelError
from ..paths import resources_dir

RESOURCES = resources_dir() / "landmarks"
#: scores (mm) closer than this are ties in the builder's rankings (above float32 rounding
#: of template coordinates, about 1e-4 mm; far below any anatomical difference)
TIE_MM = 1e-3

#: the landmarks every body-model definition provides (``.L`` / ``.R``: subject's left / right)
SIDED = (
    "ASIS", "PSIS", "iliocristale", "trochanter",
    "femoral_epicondyle_lat", "femoral_epicondyle_med", "malleolus_lat", "malleolus_med",
    "heel", "toe", "MT1", "MT5",
    "acromion", "humeral_epicondyle_lat", "humeral_epicondyle_med",
    "radial_styloid", "ulnar_styloid", "MCP3", "ear",
)
CENTRAL = ("C7", "suprasternale", "vertex")
LANDMARKS: tuple[str, ...] = tuple(f"{n}.{s}" for s in ("L", "R") for n in SIDED) + CENTRAL


@dataclass(frozen=True)
class Landmark:
    """One landmark: ``sum(weights[i] * v[vertices[i]])``."""

    name: str
    vertices: tuple[int, ...]
    weights: tuple[float, ...]
    description: str = ""
    rule: str = ""


@dataclass(frozen=True, eq=False)
class LandmarkSet:
    """Landmarks of one body-model topology (``n_vertices`` vertices)."""

    model: str
    n_vertices: int
    landmarks: tuple[Landmark, ...]

    @property
    def names(self) -> list[str]:
        return [lm.name for lm in self.landmarks]

    def index(self, name: str) -> int:
        for i, lm in enumerate(self.landmarks):
            if lm.name == name:
                return i
        raise ModelError(f"landmark set {self.model!r} has no landmark {name!r}")

    def matrix(self) -> NDArray[np.float64]:
        """Dense ``(L, N)`` regressor: ``landmarks = matrix @ vertices``."""
        m = np.zeros((len(self.landmarks), self.n_vertices))
        for i, lm in enumerate(self.landmarks):
            np.add.at(m[i], list(lm.vertices), list(lm.weights))
        return m

    def _padded(self) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        k = max(len(lm.vertices) for lm in self.landmarks)
        idx = np.zeros((len(self.landmarks), k), np.int64)
        w = np.zeros((len(self.landmarks), k))
        for i, lm in enumerate(self.landmarks):
            idx[i, : len(lm.vertices)] = lm.vertices
            w[i, : len(lm.weights)] = lm.weights
        return idx, w

    def positions(self, vertices: Any) -> Any:
        """Landmark positions for vertices ``(N, 3)`` or ``(B, N, 3)`` (numpy or torch, same
        units and frame as the vertices) -> ``(L, 3)`` / ``(B, L, 3)``; differentiable."""
        idx, w = self._padded()
        if vertices.shape[-2] != self.n_vertices:
            raise ModelError(f"landmark set {self.model!r} is defined on {self.n_vertices} vertices, "
                             f"got a mesh with {vertices.shape[-2]}")
        try:
            import torch
            if isinstance(vertices, torch.Tensor):
                ti = torch.as_tensor(idx, device=vertices.device)
                tw = torch.as_tensor(w, dtype=vertices.dtype, device=vertices.device)
                return (vertices[..., ti, :] * tw[..., None]).sum(-2)
        except ImportError:  # pragma: no cover - torch is a dependency
            pass
        v = np.asarray(vertices, dtype=np.float64)
        return (v[..., idx, :] * w[..., None]).sum(-2)

    def as_dict(self, vertices: Any) -> dict[str, Any]:
        """``{name: position}`` for one mesh ``(N, 3)``."""
        p = self.positions(vertices)
        return {n: p[i] for i, n in enumerate(self.names)}

    # -- persistence ------------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        return {"model": self.model, "n_vertices": self.n_vertices, "frame": "world LPS mm (template)",
                "landmarks": [{"name": lm.name, "vertices": list(lm.vertices),
                               "weights": [round(float(w), 6) for w in lm.weights],
                               "description": lm.description, "rule": lm.rule} for lm in self.landmarks]}

    @classmethod
    def from_json(cls, data: dict[str, Any], path: Path | None = None) -> "LandmarkSet":
        try:
            n = int(data["n_vertices"])
            lms = []
            for e in data["landmarks"]:
                v = tuple(int(i) for i in e["vertices"])
                w = np.asarray(e["weights"], float)
                if len(v) != len(w) or not v or min(v) < 0 or max(v) >= n:
                    raise ValueError(f"landmark {e.get('name')!r}: bad vertex list")
                lms.append(Landmark(str(e["name"]), v, tuple((w / w.sum()).tolist()),
                                    str(e.get("description", "")), str(e.get("rule", ""))))
            return cls(str(data["model"]), n, tuple(lms))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"not a landmark definition file ({exc})", path) from exc


def load_landmarks(path: str | Path) -> LandmarkSet:
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read the landmark definitions ({exc})", p) from exc
    return LandmarkSet.from_json(data, p)


@lru_cache(maxsize=4)
def landmarks_for(model_name: str) -> LandmarkSet:
    """The shipped landmark set of a body model (``resources/landmarks/<name>.json``)."""
    p = RESOURCES / f"{model_name}.json"
    if not p.is_file():
        raise ModelError(f"no anatomical landmark definitions for body model {model_name!r} "
                         f"(expected {p})")
    lms = load_landmarks(p)
    missing = [n for n in LANDMARKS if n not in lms.names]
    if missing:
        raise ModelError(f"{p}: landmarks {missing} are missing")
    return lms


def anny_landmarks() -> LandmarkSet:
    return landmarks_for("anny")


# -- building (once, on the template) -----------------------------------------------------
def _unit(a: Any) -> NDArray[np.float64]:
    a = np.asarray(a, float)
    return a / np.linalg.norm(a)


def closest_point_on_triangles(p: NDArray, tri: NDArray) -> tuple[NDArray, NDArray]:
    """Closest points to ``p`` (3,) on triangles ``tri`` (M, 3, 3): (points (M, 3), barycentric (M, 3))."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(1), (ac * ap).sum(1)
    bp = p - b
    d3, d4 = (ab * bp).sum(1), (ac * bp).sum(1)
    cp = p - c
    d5, d6 = (ab * cp).sum(1), (ac * cp).sum(1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    m = len(tri)
    bary = np.zeros((m, 3))
    # interior
    den = np.where(np.abs(va + vb + vc) < 1e-30, 1e-30, va + vb + vc)
    v_, w_ = vb / den, vc / den
    bary[:] = np.stack([1 - v_ - w_, v_, w_], 1)
    # edge / vertex regions (Ericson, Real-Time Collision Detection 5.1.5)
    reg = [
        ((d1 <= 0) & (d2 <= 0), lambda: np.stack([np.ones(m), np.zeros(m), np.zeros(m)], 1)),
        ((d3 >= 0) & (d4 <= d3), lambda: np.stack([np.zeros(m), np.ones(m), np.zeros(m)], 1)),
        ((d6 >= 0) & (d5 <= d6), lambda: np.stack([np.zeros(m), np.zeros(m), np.ones(m)], 1)),
    ]
    t_ab = d1 / np.where(np.abs(d1 - d3) < 1e-30, 1e-30, d1 - d3)
    t_ac = d2 / np.where(np.abs(d2 - d6) < 1e-30, 1e-30, d2 - d6)
    t_bc = (d4 - d3) / np.where(np.abs((d4 - d3) + (d5 - d6)) < 1e-30, 1e-30, (d4 - d3) + (d5 - d6))
    e_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    e_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    e_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    for mask, val in ((e_bc, np.stack([np.zeros(m), 1 - t_bc, t_bc], 1)),
                      (e_ac, np.stack([1 - t_ac, np.zeros(m), t_ac], 1)),
                      (e_ab, np.stack([1 - t_ab, t_ab, np.zeros(m)], 1))):
        bary[mask] = val[mask]
    for mask, fn in reversed(reg):
        bary[mask] = fn()[mask]
    pts = (bary[:, :, None] * tri).sum(1)
    return pts, bary


def _ranked(score: NDArray, *keys: NDArray, tol: float = TIE_MM) -> NDArray[np.int64]:
    """Indices sorting ``score`` ascending, scores within ``tol`` of each other counting as
    equal (quantised to ``tol``) and ties broken by ``keys`` (e.g. vertex indices), so that
    rounding-level differences of the inputs do not reorder near-ties."""
    q = np.floor(np.asarray(score, float) / tol)
    return np.lexsort(tuple(np.asarray(k) for k in reversed(keys)) + (q,))


def _best(score: NDArray, key: NDArray, tol: float = TIE_MM) -> int:
    """Index of the largest ``score``; the candidates within ``tol`` of it are ties, broken
    by the smallest ``key``."""
    score = np.asarray(score, float)
    cand = np.flatnonzero(score >= score.max() - tol)
    return int(cand[np.lexsort((cand, np.asarray(key)[cand]))[0]])


def _canonical(verts: Sequence[int], weights: Sequence[float]) -> tuple[tuple[int, ...], tuple[float, ...]]:
    """A landmark's vertices in ascending order (weights along)."""
    order = np.argsort(np.asarray(verts), kind="stable")
    return tuple(int(verts[i]) for i in order), tuple(float(weights[i]) for i in order)


def _snap(point: NDArray, v: NDArray, f: NDArray, faces_ok: NDArray | None = None
          ) -> tuple[tuple[int, ...], tuple[float, ...], float]:
    """Barycentric encoding of the surface point nearest ``point``: (vertices ascending,
    weights, distance). Triangles as near as each other (within :data:`TIE_MM`: a point on an
    edge or a vertex is on every triangle around it) go to the lowest face index."""
    face_ids = np.arange(len(f)) if faces_ok is None else np.flatnonzero(faces_ok)
    ff = f[face_ids]
    centre = v[ff].mean(1)
    near = _ranked(np.linalg.norm(centre - point, axis=1), face_ids)[:200]
    pts, bary = closest_point_on_triangles(point, v[ff[near]])
    dist = np.linalg.norm(pts - point, axis=1)
    k = _best(-dist, face_ids[near])
    keep = bary[k] > 1e-4  # smaller weights (within rounding of an edge or a vertex) move it < 0.01 mm
    verts = [int(i) for i in ff[near[k]][keep]]
    w = bary[k][keep] / bary[k][keep].sum()
    cv, cw = _canonical(verts, [float(x) for x in w])
    return cv, cw, float(dist[k])


def _section_points(v: NDArray, f: NDArray, origin: NDArray, normal: NDArray, faces_ok: NDArray,
                    edges: bool = False) -> Any:
    """Points where the plane (origin, normal) crosses the edges of the allowed faces;
    ``edges``: also the crossed edges (M, 2) (vertex indices, ascending), as ``(points, edges)``."""
    n = _unit(normal)
    d = (v - origin) @ n
    ff = f[faces_ok]
    out, ids = [], []
    for a, b in ((0, 1), (1, 2), (2, 0)):
        ia, ib = ff[:, a], ff[:, b]
        cross = (d[ia] > 0) != (d[ib] > 0)
        t = d[ia[cross]] / (d[ia[cross]] - d[ib[cross]])
        out.append(v[ia[cross]] + t[:, None] * (v[ib[cross]] - v[ia[cross]]))
        ids.append(np.sort(np.stack([ia[cross], ib[cross]], 1), 1))
    pts = np.concatenate(out) if out else np.zeros((0, 3))
    if edges:
        return pts, (np.concatenate(ids) if ids else np.zeros((0, 2), np.int64))
    return pts


def _ray_hit(v: NDArray, f: NDArray, origin: NDArray, direction: NDArray, faces_ok: NDArray) -> NDArray:
    """First intersection (t > 0) of a ray with the allowed faces (Moeller-Trumbore)."""
    d = _unit(direction)
    tri = v[f[faces_ok]]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(d, e2)
    det = (e1 * p).sum(1)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin - tri[:, 0]
    u = (s * p).sum(1) * inv
    q = np.cross(s, e1)
    w = (q @ d) * inv
    t = (q * e2).sum(1) * inv
    hit = ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (t > 1e-6)
    if not hit.any():
        raise ModelError(f"landmark ray from {origin.round(1)} along {d.round(2)} misses the body")
    return origin + t[hit].min() * d


def build_anny_landmarks(model: Any | None = None) -> LandmarkSet:
    """Choose the landmark vertex sets on Anny's template (default phenotype, zero pose)."""
    import torch

    if model is None:
        from ..body.anny_model import anny_model
        model = anny_model()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the template's last bits must not depend on the thread count
    try:
        with torch.no_grad():
            out = model(model.default_shape(), model.zero_pose())
    finally:
        torch.set_num_threads(threads)
    v = out.vertices[0].double().numpy()
    jt = out.joints[0].double().numpy()
    f = np.asarray(model.faces)
    names = list(model.joint_names)
    labels = np.asarray(model.part_labels)
    weights = model.skinning_weights.numpy()
    return _build(v, f, {n: jt[i] for i, n in enumerate(names)}, labels, weights, names, model.name)


def _build(v: NDArray, f: NDArray, joint: dict[str, NDArray], labels: NDArray, skin_w: NDArray,
           bone_names: list[str], model_name: str) -> LandmarkSet:
    ant, post, sup = np.array([0.0, -1.0, 0.0]), np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])
    lms: list[Landmark] = []

    def faces_of(*parts: str, where: NDArray | None = None) -> NDArray:
        vm = np.isin(labels, parts)
        if where is not None:
            vm &= where
        return vm[f].all(1)

    def add_point(name: str, p: NDArray, ok: NDArray, desc: str, rule: str) -> NDArray:
        verts, w, dist = _snap(p, v, f, ok)
        if dist > 1.0:
            raise ModelError(f"landmark {name}: rule point is {dist:.1f} mm off the surface")
        lms.append(Landmark(name, verts, w, desc, rule))
        return (v[list(verts)] * np.array(w)[:, None]).sum(0)

    def add_patch(name: str, idx: NDArray, desc: str, rule: str) -> NDArray:
        idx = np.sort(np.asarray(idx, np.int64))
        lms.append(Landmark(name, tuple(int(i) for i in idx), tuple([1.0 / len(idx)] * len(idx)), desc, rule))
        return v[idx].mean(0)

    def section_extreme(origin: NDArray, normal: NDArray, direction: NDArray, ok: NDArray,
                        keep: Any = None) -> NDArray:
        pts, edges = _section_points(v, f, np.asarray(origin, float), normal, ok, edges=True)
        if keep is not None:
            sel = keep(pts)
            pts, edges = pts[sel], edges[sel]
        if len(pts) == 0:
            raise ModelError(f"landmark section at {np.round(origin, 1)} is empty")
        # near-ties (an edge crossed from both of its faces, flat spots) go to the lowest edge
        key = edges[:, 0] * len(v) + edges[:, 1]
        return pts[_best(pts @ _unit(direction), key)]

    def vertex_extreme(idx: NDArray, direction: NDArray) -> int:
        idx = np.asarray(idx)
        return int(idx[_best(v[idx] @ _unit(direction), idx)])

    for s, sg in (("L", 1.0), ("R", -1.0)):
        lat = np.array([sg, 0.0, 0.0])
        mine = (v[:, 0] * sg) > 0
        hip, knee, ankle = joint[f"upperleg01.{s}"], joint[f"lowerleg01.{s}"], joint[f"foot.{s}"]
        sh, el, wr = joint[f"upperarm01.{s}"], joint[f"lowerarm01.{s}"], joint[f"wrist.{s}"]
        trunk = faces_of("pelvis", "torso", f"thigh.{s}", where=mine)
        z_asis = hip[2] + 72.0
        asis = add_point(f"ASIS.{s}", section_extreme(np.r_[0, 0, z_asis], sup, ant + 0.8 * lat, trunk),
                         trunk, "anterior superior iliac spine (skin)",
                         "section 72 mm above the template hip joint; extreme toward anterior + 0.8 lateral")
        x_psis = 0.36 * abs(asis[0])
        add_point(f"PSIS.{s}", _ray_hit(v, f, np.r_[sg * x_psis, 0.0, asis[2] + 17.0], post, trunk), trunk,
                  "posterior superior iliac spine (skin dimple)",
                  "ray toward posterior at 36 % of the ASIS lateral offset, 17 mm above the ASIS "
                  "(Rajagopal 2015 marker proportions)")
        add_point(f"iliocristale.{s}", section_extreme(np.r_[0, 0, asis[2] + 45.0], sup, lat, trunk), trunk,
                  "iliac crest, most lateral point (skin)", "section 45 mm above the ASIS; lateral extreme")
        thigh = faces_of("pelvis", "torso", f"thigh.{s}", where=mine)
        add_point(f"trochanter.{s}", section_extreme(hip - 25.0 * sup, sup, lat, thigh), thigh,
                  "greater trochanter (trochanterion, skin)", "section 25 mm below the hip joint; lateral extreme")
        leg = faces_of(f"thigh.{s}", f"shank.{s}")
        add_point(f"femoral_epicondyle_lat.{s}", section_extreme(knee + 15.0 * sup, sup, lat, leg), leg,
                  "lateral femoral epicondyle (skin)", "section 15 mm above the knee joint; lateral extreme")
        add_point(f"femoral_epicondyle_med.{s}", section_extreme(knee + 15.0 * sup, sup, -lat, leg), leg,
                  "medial femoral epicondyle (skin)", "section 15 mm above the knee joint; medial extreme")
        shank = faces_of(f"shank.{s}", f"foot.{s}")
        add_point(f"malleolus_lat.{s}", section_extreme(ankle - 10.0 * sup, sup, lat, shank), shank,
                  "lateral malleolus (skin)", "section 10 mm below the ankle joint; lateral extreme")
        add_point(f"malleolus_med.{s}", section_extreme(ankle, sup, -lat, shank), shank,
                  "medial malleolus (skin)", "section at the ankle joint; medial extreme")
        foot_v = np.flatnonzero(labels == f"foot.{s}")
        foot = faces_of(f"foot.{s}")
        low = foot_v[v[foot_v, 2] < ankle[2] - 30.0]
        i = vertex_extreme(low, post)
        add_point(f"heel.{s}", v[i], foot, "heel, most posterior point (skin)",
                  "most posterior foot vertex 30 mm or more below the ankle joint")
        i = vertex_extreme(foot_v, ant)
        add_point(f"toe.{s}", v[i], foot, "tip of the longest toe", "most anterior foot vertex")
        y0, y1 = v[foot_v, 1].min(), v[foot_v, 1].max()
        length = y1 - y0
        band = foot_v[(v[foot_v, 1] > y0 + 0.22 * length) & (v[foot_v, 1] < y0 + 0.32 * length)]
        add_point(f"MT1.{s}", v[vertex_extreme(band, -lat)], foot, "first metatarsal head (medial, skin)",
                  "most medial foot vertex 22-32 % of the foot length behind the toe tip")
        band = foot_v[(v[foot_v, 1] > y0 + 0.32 * length) & (v[foot_v, 1] < y0 + 0.42 * length)]
        add_point(f"MT5.{s}", v[vertex_extreme(band, lat)], foot, "fifth metatarsal head (lateral, skin)",
                  "most lateral foot vertex 32-42 % of the foot length behind the toe tip")
        shoulder = faces_of("torso", f"upper_arm.{s}", "neck", where=mine)
        add_point(f"acromion.{s}",
                  section_extreme(sh, post, 0.6 * lat + sup, shoulder,
                                  keep=lambda p: (p[:, 0] * sg > 0.6 * abs(sh[0])) & (p[:, 2] > sh[2] - 20)),
                  shoulder, "acromion, lateral tip (skin)",
                  "coronal section through the shoulder joint; extreme toward 0.6 lateral + superior (the "
                  "top of the shoulder, about 15 mm lateral to the template's shoulder joint, as the "
                  "acromion's tip lies over the humeral head)")
        u = _unit(el - sh)
        fa = _unit(wr - el)
        e = _unit(np.cross(u, fa))
        if e @ np.array([sg, 0.0, 1.0]) < 0:
            e = -e
        arm = faces_of(f"upper_arm.{s}", f"forearm.{s}")
        near_el = lambda p: np.linalg.norm(p - el, axis=1) < 70  # noqa: E731
        add_point(f"humeral_epicondyle_lat.{s}", section_extreme(el, u, e, arm, keep=near_el), arm,
                  "lateral humeral epicondyle (skin)",
                  "section normal to the humerus at the elbow joint; extreme along the flexion axis")
        add_point(f"humeral_epicondyle_med.{s}", section_extreme(el, u, -e, arm, keep=near_el), arm,
                  "medial humeral epicondyle (skin)",
                  "section normal to the humerus at the elbow joint; extreme against the flexion axis")
        thumb_bones = [bone_names.index(n) for n in (f"finger1-1.{s}", f"finger1-2.{s}", f"finger1-3.{s}",
                                                      f"metacarpal1.{s}")]
        thumb = np.flatnonzero(skin_w[:, thumb_bones].sum(1) > 0.5)
        r = v[thumb].mean(0) - wr
        r = _unit(r - (r @ fa) * fa)
        wrist = faces_of(f"forearm.{s}", f"hand.{s}")
        near_wr = lambda p: np.linalg.norm(p - wr, axis=1) < 60  # noqa: E731
        add_point(f"radial_styloid.{s}", section_extreme(wr - 10.0 * fa, fa, r, wrist, keep=near_wr), wrist,
                  "radial styloid (skin)",
                  "section normal to the forearm 10 mm proximal to the wrist joint; extreme toward the thumb")
        add_point(f"ulnar_styloid.{s}", section_extreme(wr - 10.0 * fa, fa, -r, wrist, keep=near_wr), wrist,
                  "ulnar styloid (skin)",
                  "section normal to the forearm 10 mm proximal to the wrist joint; extreme away from the thumb")
        hand_v = np.flatnonzero(labels == f"hand.{s}")
        m3 = joint[f"finger3-1.{s}"]
        add_patch(f"MCP3.{s}", hand_v[np.linalg.norm(v[hand_v] - m3, axis=1) < 14.0],
                  "third metacarpophalangeal joint (mean of the skin around it)",
                  "hand vertices within 14 mm of the template's finger3-1 bone head")
        head_v = np.flatnonzero((labels == "head") & mine)
        add_patch(f"ear.{s}", head_v[_ranked(-(v[head_v] @ lat), head_v)[:30]],
                  "ear (centroid of the auricle's most lateral vertices)", "the 30 most lateral head vertices")

    neck = joint["neck01"]
    mid = np.abs(v[:, 0]) < 40
    back = faces_of("neck", "torso", where=mid)
    c7 = add_point("C7", section_extreme(np.zeros(3), np.array([1.0, 0, 0]), post + 0.3 * sup, back,
                                         keep=lambda p: (p[:, 2] > neck[2] - 40) & (p[:, 2] < neck[2] + 30)),
                   back, "C7 spinous process (vertebra prominens, skin)",
                   "mid-sagittal section; extreme toward posterior + 0.3 superior within -40..+30 mm of the neck joint")
    add_point("suprasternale", _ray_hit(v, f, np.r_[0.0, 0.0, c7[2] - 40.0], ant, back), back,
              "jugular (suprasternal) notch (skin)",
              "ray toward anterior in the mid-sagittal plane 40 mm below C7 (the neck-chest junction "
              "on the template)")
    head = faces_of("head")
    add_point("vertex", _ray_hit(v, f, joint["head"], sup, head), head, "top of the head (vertex)",
              "ray upward from the head joint")
    order = {n: i for i, n in enumerate(LANDMARKS)}
    lms.sort(key=lambda lm: order.get(lm.name, len(order)))
    return LandmarkSet(model_name, len(v), tuple(lms))


# -- visual check ---------------------------------------------------------------------------
_VIEWS = {  # image x, image up, toward the viewer (LPS)
    "front": ((1, 0, 0), (0, 0, 1), (0, -1, 0)), "left": ((0, 1, 0), (0, 0, 1), (1, 0, 0)),
    "back": ((-1, 0, 0), (0, 0, 1), (0, 1, 0)), "right": ((0, -1, 0), (0, 0, 1), (-1, 0, 0)),
}


def render_check(vertices: NDArray, faces: NDArray, points: NDArray, labels: Sequence[str],
                 mm_per_px: float = 2.5, region: tuple[NDArray, NDArray] | None = None,
                 extra: Sequence[tuple[NDArray, tuple[int, int, int]]] = ()):  # -> PIL.Image
    """Flat-shaded orthographic views (painter's algorithm) with labelled points, as a PIL
    image. ``region`` (lo, hi) crops to a box (mm); ``extra``: further (points, colour) sets."""
    from PIL import Image, ImageDraw

    v = np.asarray(vertices, float)
    f = np.asarray(faces)
    lo, hi = (v.min(0), v.max(0)) if region is None else (np.asarray(region[0]), np.asarray(region[1]))
    inside = np.all((v[f] >= lo - 1) & (v[f] <= hi + 1), axis=(1, 2))
    ff = f[inside]
    panels = []
    for name, (ex, ey, ez) in _VIEWS.items():
        ex, ey, ez = (np.asarray(a, float) for a in (ex, ey, ez))
        box = np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])])
        x0, y1 = (box @ ex).min(), (box @ ey).max()
        w = int(((box @ ex).max() - x0) / mm_per_px) + 20
        h = int((y1 - (box @ ey).min()) / mm_per_px) + 20
        img = Image.new("RGB", (w, h), (255, 255, 255))
        d = ImageDraw.Draw(img)
        px = (v @ ex - x0) / mm_per_px + 10
        py = (y1 - v @ ey) / mm_per_px + 10
        n = np.cross(v[ff[:, 1]] - v[ff[:, 0]], v[ff[:, 2]] - v[ff[:, 0]])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        facing = n @ ez
        for i in np.argsort((v[ff] @ ez).mean(1)):
            if facing[i] <= 0:
                continue
            c = int(50 + 200 * min(1.0, 0.2 + 0.8 * facing[i]))
            t = ff[i]
            d.polygon([(px[t[k]], py[t[k]]) for k in range(3)], fill=(c, c, int(c * 0.92)))
        for pts, col in [(np.asarray(points, float), (220, 0, 0))] + [(np.asarray(p, float), c) for p, c in extra]:
            for k, p in enumerate(pts.reshape(-1, 3)):
                x, y = (p @ ex - x0) / mm_per_px + 10, (y1 - p @ ey) / mm_per_px + 10
                d.ellipse([x - 3, y - 3, x + 3, y + 3], outline=col, width=2)
                if col == (220, 0, 0) and k < len(labels):
                    d.text((x + 5, y - 6), labels[k], fill=(0, 0, 180))
        d.text((4, 4), name, fill=(0, 0, 0))
        panels.append(img)
    out = Image.new("RGB", (sum(p.width for p in panels), max(p.height for p in panels)), (255, 255, 255))
    x = 0
    for p in panels:
        out.paste(p, (x, 0))
        x += p.width
    return out


_REGIONS = {  # template crops (LPS mm) for the check images
    "pelvis": ((-200, -150, -120), (200, 150, 200)), "knee": ((30, -120, -520), (230, 100, -300)),
    "foot": ((80, -220, -880), (260, 120, -720)), "shoulder": ((-200, -150, 350), (380, 120, 780)),
    "arm": ((250, -350, 40), (560, 60, 300)),
}


def _main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Build or check the Anny landmark definitions")
    ap.add_argument("command", choices=["build", "check"])
    ap.add_argument("--out", default=str(RESOURCES / "anny.json"))
    ap.add_argument("--png", default=None, help="render the template with the landmarks (PNG prefix)")
    args = ap.parse_args(argv)
    import torch

    from ..atomic import write_text_atomic
    from ..body.anny_model import anny_model

    model = anny_model()
    lms = build_anny_landmarks(model) if args.command == "build" else load_landmarks(args.out)
    if args.command == "build":
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(Path(args.out), json.dumps(lms.to_json(), indent=1) + "\n")
        print(f"wrote {len(lms.landmarks)} landmarks to {args.out}")
    if args.png:
        with torch.no_grad():
            out = model(model.default_shape(), model.zero_pose())
        v = out.vertices[0].double().numpy()
        p = lms.positions(v)
        render_check(v, model.faces, p, lms.names).save(f"{args.png}_body.png")
        for name, (lo, hi) in _REGIONS.items():
            render_check(v, model.faces, p, lms.names, 0.7, (np.array(lo, float), np.array(hi, float))
                         ).save(f"{args.png}_{name}.png")
        print(f"wrote {args.png}_*.png")
    return 0


if __name__ == "__main__":
    sys.exit(_main())
