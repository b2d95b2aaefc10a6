"""Fit a body model to the skin point cloud of an MRI body mask (HIT, thesis section 5.3.2).

Four steps, all in world LPS mm:

1. **initial fit** ``S1``: shape, pose (started from the lying reference pose, with its
   prior) and translation minimising point-to-plane distances scan -> model and
   model -> scan (pairs farther apart than ``max_pair_mm`` are ignored, so a partial field
   of view is fine);
2. **free-form tight fit** ``f1``: per-vertex offsets on ``S1`` with Laplacian
   regularisation, fitted to every point; its volume ``V0`` estimates the subject's volume;
3. **volume-preserving fit** ``S``: from ``S1``, points weighted by
   ``sigmoid(k n_p . n_table)`` (skin pressed on the table, whose normal points away from
   the table toward the body, gets little weight) plus ``|V0 - V| / V0``;
4. **free-form tight fit** ``f`` from ``S``: ``compression_mm = f - S`` per vertex, the
   table-compression displacement stored with the fit.

``n_table`` is the table's normal pointing into the body: anterior ``(0, -1, 0)`` for a
supine subject (the table under the back), posterior ``(0, 1, 0)`` for prone. Metrics: mean
and 95th-percentile point-to-surface distance (mm) of the scan points to ``S`` and to ``f``,
and the volume difference ``(V(S) - V0) / V0`` in percent.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from ..errors import InputError
from ..geometry import Geometry
from ..jobs import CancelToken, Job, Progress, no_progress
from ..mesh import Mesh
from ..body.model import BodyModel, cpu_fit_mode
from .common import (POSE_SIGMA, Convergence, lying_pose, pose_sigma_native, shape_prior, vertex_normals,
                     volume_torch)
from .base import BodyFit, read_fit_folder, write_fit_folder


@dataclass
class PointFitOptions:
    """Schedule and weights of :func:`fit_points`."""

    initial_iterations: int = 80
    free_iterations: int = 60
    volume_iterations: int = 80
    lr_shape: float = 0.02
    lr_pose: float = 0.03
    lr_translation_mm: float = 3.0
    lr_offsets_mm: float = 1.0
    w_model_to_scan: float = 0.5
    w_shape: float = 0.02
    w_pose: float = 0.02
    w_volume: float = 1.0
    volume_tolerance: float = 0.01  # |V - V0| / V0 that costs as much as a 10 mm residual
    w_laplacian: float = 5.0
    w_tangential: float = 0.2
    table_sharpness: float = 1.0  # k in sigmoid(k n_p . n_table); 1 as published
    max_pair_mm: float = 60.0
    max_points: int = 8000
    normal_refresh: int = 10
    flag_mean_mm: float = 15.0  # fits whose mean point-to-surface distance exceeds this are flagged
    flag_p95_mm: float = 40.0  # ... or whose 95th percentile exceeds this


@dataclass
class PointFit(BodyFit):
    """A body fitted to an MRI skin point cloud (:class:`BodyFit`, kind ``"mri"``; LPS mm).

    ``vertices``: the volume-preserving model fit ``S``; ``tight_vertices``: the free-form
    tight fit ``f``; ``compression_mm`` = ``tight_vertices - vertices`` (N, 3);
    ``metrics``: ``mean_mm`` / ``p95_mm`` (scan points -> ``S``), ``tight_mean_mm`` /
    ``tight_p95_mm`` (-> ``f``), ``volume_diff_pct``, ``volume_l``, ``tight_volume_l``,
    ``seconds``. ``flagged`` (with a ``reason``) when the distances exceed
    :attr:`PointFitOptions.flag_mean_mm` / ``flag_p95_mm``.
    """

    kind = "mri"

    tight_vertices: NDArray[np.float64] = field(kw_only=True)

    @property
    def compression_mm(self) -> NDArray[np.float64]:
        return self.tight_vertices - self.vertices

    def tight_mesh(self, name: str = "skin (tight fit)") -> Mesh:
        return Mesh(self.tight_vertices, self.faces, name=name)

    def save(self, folder: str | Path) -> None:
        arrays = dict(self.base_arrays(), tight_vertices=self.tight_vertices)
        write_fit_folder(folder, self.base_params(), arrays, {"body.ply": self.mesh(), "skin_tight.ply": self.tight_mesh()},
                         self.metrics)

    @classmethod
    def load(cls, folder: str | Path) -> "PointFit":
        params, a, metrics = read_fit_folder(folder, "the point-cloud fit")
        try:
            return cls(**cls.base_fields(params, a), tight_vertices=a["tight_vertices"], metrics=metrics)
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"cannot read the point-cloud fit ({exc})", Path(folder)) from exc


# -- point clouds and distances -----------------------------------------------------------------

def skin_points(mask: NDArray, geometry: Geometry, max_points: int = 8000, seed: int = 0
                ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Skin points (P, 3) and outward unit normals (P, 3), LPS mm, from a 3-D body mask."""
    from ..surface import mask_surface

    mesh = mask_surface(mask, geometry, name="skin", smoothing=15)
    n = vertex_normals(mesh.vertices, mesh.faces)
    v = mesh.vertices
    if len(v) > max_points:
        keep = np.random.default_rng(seed).choice(len(v), max_points, replace=False)
        v, n = v[keep], n[keep]
    return v, n


def surface_samples(vertices: NDArray, faces: NDArray, count: int, seed: int = 0
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``count`` area-uniform random points on a mesh and their face normals."""
    v, f = np.asarray(vertices, float), np.asarray(faces, np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cr = np.cross(b - a, c - a)
    area = np.linalg.norm(cr, axis=1)
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(f), count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    p = (1 - s)[:, None] * a[idx] + (s * (1 - r2))[:, None] * b[idx] + (s * r2)[:, None] * c[idx]
    return p, cr[idx] / np.maximum(area[idx], 1e-12)[:, None]


def _segment_t(p: NDArray, a: NDArray, b: NDArray) -> NDArray:
    ab = b - a
    return np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18), 0, 1)


def closest_on_triangles(p: NDArray, a: NDArray, b: NDArray, c: NDArray
                         ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Closest points on triangles, row by row (all (M, 3)): (distance (M,), barycentric (M, 3))."""
    n = np.cross(b - a, c - a)
    nn = np.maximum(np.linalg.norm(n, axis=1), 1e-18)
    dplane = np.einsum("ij,ij->i", p - a, n) / nn
    q = p - (dplane / nn)[:, None] * n  # projection on the plane
    v0, v1, v2 = b - a, c - a, q - a
    d00, d01, d11 = (np.einsum("ij,ij->i", x, y) for x, y in ((v0, v0), (v0, v1), (v1, v1)))
    d20, d21 = np.einsum("ij,ij->i", v2, v0), np.einsum("ij,ij->i", v2, v1)
    den = np.maximum(d00 * d11 - d01 * d01, 1e-18)
    bv = (d11 * d20 - d01 * d21) / den
    bw = (d00 * d21 - d01 * d20) / den
    inside = (bv >= 0) & (bw >= 0) & (bv + bw <= 1)
    bary = np.stack([1 - bv - bw, bv, bw], 1)
    dist = np.abs(dplane)
    # outside: the nearest of the three edges
    edges = ((a, b, 0, 1), (b, c, 1, 2), (c, a, 2, 0))
    best = np.full(len(p), np.inf)
    ebary = np.zeros_like(bary)
    for e0, e1, i0, i1 in edges:
        t = _segment_t(p, e0, e1)
        d = np.linalg.norm(p - (e0 + t[:, None] * (e1 - e0)), axis=1)
        better = d < best
        best = np.where(better, d, best)
        eb = np.zeros_like(bary)
        eb[:, i0], eb[:, i1] = 1 - t, t
        ebary = np.where(better[:, None], eb, ebary)
    return np.where(inside, dist, best), np.where(inside[:, None], bary, ebary)


def point_triangle_distance(p: NDArray, a: NDArray, b: NDArray, c: NDArray) -> NDArray[np.float64]:
    """Exact distance from points to triangles, row by row (all (M, 3))."""
    return closest_on_triangles(p, a, b, c)[0]


def _incident_faces(faces: NDArray, n: int) -> NDArray[np.int64]:
    """(n, max valence) face indices around each vertex, padded with -1."""
    f = np.asarray(faces, np.int64)
    order = np.argsort(f.ravel(), kind="stable")
    vid = f.ravel()[order]
    fid = order // 3
    counts = np.bincount(vid, minlength=n)
    start = np.concatenate([[0], np.cumsum(counts)])
    table = np.full((n, max(int(counts.max()) if len(counts) else 1, 1)), -1, np.int64)
    table[vid, np.arange(len(vid)) - start[vid]] = fid
    return table


def closest_faces(points: NDArray, vertices: NDArray, faces: NDArray, k: int = 4,
                  incident: NDArray | None = None, chunk: int = 1024
                  ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """For each point: (face index, barycentric coordinates (3,), distance) of the closest
    point on the mesh, searched over the triangles around the ``k`` nearest vertices (each
    triangle once; among equally close triangles the first found wins). Vectorised over
    all (point, triangle) pairs, ``chunk`` points at a time."""
    v, f = np.asarray(vertices, float), np.asarray(faces, np.int64)
    p = np.asarray(points, float)
    table = _incident_faces(f, len(v)) if incident is None else incident
    _, nn = cKDTree(v).query(p, k=min(k, len(v)))
    best = np.full(len(p), np.inf)
    face = np.zeros(len(p), np.int64)
    bary = np.zeros((len(p), 3))
    for c0 in range(0, len(p), chunk):
        cand = table[nn[c0:c0 + chunk].reshape(-1)].reshape(min(chunk, len(p) - c0), -1)
        # repeated triangles (shared by the nearest vertices) are tested once: the first occurrence
        order = np.argsort(cand, axis=1, kind="stable")
        srt = np.take_along_axis(cand, order, 1)
        dup_sorted = np.zeros(srt.shape, bool)
        dup_sorted[:, 1:] = srt[:, 1:] == srt[:, :-1]
        dup = np.zeros_like(dup_sorted)
        np.put_along_axis(dup, order, dup_sorted, 1)
        rows, cols = np.nonzero((cand >= 0) & ~dup)  # row-major: per point, candidates in order
        if not len(rows):
            continue
        fc = cand[rows, cols]
        tri = f[fc]
        d, b = closest_on_triangles(p[c0 + rows], v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]])
        starts = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
        group = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(rows)]))
        mins = np.fmin.reduceat(d, starts)  # NaN (degenerate triangles) never wins
        hit = np.flatnonzero(d == mins[group])
        first = hit[np.r_[True, group[hit[1:]] != group[hit[:-1]]]]
        sel = c0 + rows[first]
        best[sel], face[sel], bary[sel] = d[first], fc[first], b[first]
    return face, bary, best


def point_to_surface(points: NDArray, vertices: NDArray, faces: NDArray, k: int = 6) -> NDArray[np.float64]:
    """Distance (mm) from each point to a triangle mesh (exact over the triangles around the
    ``k`` nearest vertices, which contain the closest triangle on ordinary meshes)."""
    return closest_faces(points, vertices, faces, k)[2]


def _laplacian(faces: NDArray, n: int) -> torch.Tensor:
    """Uniform graph Laplacian L = I - D^-1 A (sparse, n x n) of the mesh edges."""
    f = np.asarray(faces, np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    i = np.concatenate([e[:, 0], e[:, 1]])
    j = np.concatenate([e[:, 1], e[:, 0]])
    deg = np.bincount(i, minlength=n).astype(np.float64)
    w = -1.0 / np.maximum(deg[i], 1)
    rows = np.concatenate([np.arange(n), i])
    cols = np.concatenate([np.arange(n), j])
    vals = np.concatenate([np.ones(n), w])
    return torch.sparse_coo_tensor(np.stack([rows, cols]), vals, (n, n), dtype=torch.float32,
                                   check_invariants=False).coalesce()


# -- shared energies: symmetric point-to-plane data, free-form tight fit -------------------------

class SurfaceTerms:
    """Symmetric point-to-plane energies between a moving mesh and a fixed oriented point set.

    The mesh has a fixed topology ``faces`` (the body model's); ``points`` (P, 3) with unit
    ``normals`` (P, 3) sample the observed surface (LPS mm). ``terms(v, it, w_scan)`` returns
    ``(e1, e2)``:

    * ``e1`` (scan -> mesh): each point to its closest point on the mesh (face + barycentric
      correspondences, refreshed when ``it % refresh == 0`` or after :meth:`reset`), along
      that face's normal; weighted by ``w_scan`` (P,) (default 1);
    * ``e2`` (mesh -> scan): each vertex to the tangent plane of its nearest point, weighted
      by that point's ``w_scan``.

    Pairs farther apart than ``max_pair_mm`` are ignored (a partial field of view is fine).
    A residual ``r`` (mm) costs ``(r / tau)^2``; with ``point_weight`` ``w`` the squared
    point-to-point distance adds ``w |d|^2`` (stops sliding); with ``robust_mm`` ``c`` the cost
    is the Geman-McClure ``(r / tau)^2 c^2 / (c^2 + r^2)``, which caps outliers (scan
    clutter, wrong correspondences of a far-off start) at ``(c / tau)^2``. With
    ``max_normal_angle_deg`` a pair counts only when the two outward normals agree within
    that angle (a hand pressed into a thigh does not match the thigh's skin), and each
    vertex takes the nearest *compatible* of its 8 nearest points. Both terms are weighted
    means over the accepted pairs.
    """

    def __init__(self, points: NDArray, normals: NDArray, faces: NDArray, num_vertices: int, *,
                 max_pair_mm: float = 60.0, refresh: int = 10, tau: float = 10.0,
                 robust_mm: float | None = None, point_weight: float = 0.0,
                 max_normal_angle_deg: float | None = None) -> None:
        self.pts = np.asarray(points, float)
        self.faces = np.asarray(faces, np.int64)
        self.pts_t = torch.as_tensor(self.pts, dtype=torch.float32)
        self.nrm_t = torch.as_tensor(np.asarray(normals, float), dtype=torch.float32)
        self.tree = cKDTree(self.pts)
        self.incident = _incident_faces(self.faces, num_vertices)
        self.max_pair_mm, self.refresh, self.tau = float(max_pair_mm), max(1, int(refresh)), float(tau)
        self.robust_mm, self.point_weight = robust_mm, float(point_weight)
        self.normal_cos = None if max_normal_angle_deg is None else float(np.cos(np.radians(max_normal_angle_deg)))
        self.nrm = np.asarray(normals, float)
        self.uniform = torch.ones(len(self.pts))
        self._corr: dict[str, torch.Tensor] | None = None

    def reset(self) -> None:
        """Recompute the correspondences at the next call."""
        self._corr = None

    def _cost(self, r: torch.Tensor) -> torch.Tensor:
        q = (r / self.tau) ** 2
        if self.robust_mm is None:
            return q
        c2 = float(self.robust_mm) ** 2
        return q * (c2 / (c2 + r ** 2))

    def correspondences(self, v: torch.Tensor) -> None:
        vd = v.detach().double().numpy()
        fi, bc, dist = closest_faces(self.pts, vd, self.faces, 4, self.incident)
        tri = self.faces[fi]
        fn = np.cross(vd[tri[:, 1]] - vd[tri[:, 0]], vd[tri[:, 2]] - vd[tri[:, 0]])
        fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
        ok1 = dist < self.max_pair_mm
        if self.normal_cos is None:
            d2, i2 = self.tree.query(vd)
        else:
            ok1 &= np.einsum("ij,ij->i", fn, self.nrm) > self.normal_cos
            vn = vertex_normals(vd, self.faces)
            dk, ik = self.tree.query(vd, k=min(8, len(self.pts)))
            good = np.einsum("vkj,vj->vk", self.nrm[ik], vn) > self.normal_cos
            first = np.argmax(good, axis=1)
            rows = np.arange(len(vd))
            i2 = ik[rows, first]
            d2 = np.where(good[rows, first], dk[rows, first], np.inf)
        self._corr = dict(tri=torch.as_tensor(tri), bc=torch.as_tensor(bc, dtype=torch.float32),
                          fn=torch.as_tensor(fn, dtype=torch.float32),
                          ok1=torch.as_tensor(ok1),
                          i2=torch.as_tensor(i2), ok2=torch.as_tensor(d2 < self.max_pair_mm))

    def __call__(self, v: torch.Tensor, it: int, w_scan: torch.Tensor | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        if self._corr is None or it % self.refresh == 0:
            self.correspondences(v)
        c = self._corr
        assert c is not None
        w_scan = self.uniform if w_scan is None else w_scan
        x = (v[c["tri"]] * c["bc"][..., None]).sum(1)  # the corresponding surface points, differentiable
        d1 = self.pts_t - x
        r1 = (d1 * c["fn"]).sum(1)
        i2 = c["i2"]
        d2 = v - self.pts_t[i2]
        r2 = (d2 * self.nrm_t[i2]).sum(1)
        if self.point_weight > 0:  # point-to-plane plus a fraction of point-to-point
            r1 = torch.sqrt(r1 ** 2 + self.point_weight * (d1 ** 2).sum(1) + 1e-12)
            r2 = torch.sqrt(r2 ** 2 + self.point_weight * (d2 ** 2).sum(1) + 1e-12)
        w1 = w_scan * c["ok1"]
        e1 = (w1 * self._cost(r1)).sum() / w1.sum().clamp_min(1.0)
        w2 = w_scan[i2] * c["ok2"]
        e2 = (w2 * self._cost(r2)).sum() / w2.sum().clamp_min(1.0)
        return e1, e2


def free_form_fit(base: torch.Tensor, terms: SurfaceTerms, iterations: int, *, lr_mm: float = 1.0,
                  w_model_to_scan: float = 0.5, w_laplacian: float = 5.0, w_tangential: float = 0.2,
                  cancel: CancelToken | None = None, tick: Any = None,
                  convergence: Convergence | None = None) -> torch.Tensor:
    """Free-form tight fit: per-vertex offsets ``o`` (N, 3) mm on ``base`` (N, 3) (the
    mesh of ``terms.faces``) minimising ``e1 + w_model_to_scan e2`` of ``terms`` plus
    ``w_laplacian`` mean ``|L o / tau|^2`` (uniform graph Laplacian: smooth offsets) plus
    ``w_tangential`` mean ``|o_tangential / tau|^2`` (point-to-plane data cannot see sliding
    along the surface). Adam, at most ``iterations`` steps, stopped once the energy is flat
    (``convergence``, default :class:`Convergence`, holds the count); ``tick(energy)`` after
    each. Returns ``base + o`` (detached)."""
    cancel = cancel or CancelToken()
    faces, tau = terms.faces, terms.tau
    lap = _laplacian(faces, len(base))
    off = torch.zeros_like(base, requires_grad=True)
    base_n = torch.as_tensor(vertex_normals(base.double().numpy(), faces), dtype=torch.float32)
    opt = torch.optim.Adam([off], lr=lr_mm)
    conv = convergence if convergence is not None else Convergence()
    terms.reset()
    for it in range(iterations):
        cancel.raise_if_cancelled()
        opt.zero_grad()
        v = base + off
        e1, e2 = terms(v, it)
        lo_ = torch.sparse.mm(lap, off)
        e = e1 + w_model_to_scan * e2 + w_laplacian * ((lo_ / tau) ** 2).sum(1).mean()
        # sliding along the surface is invisible to point-to-plane data: keep it small
        normal_part = (off * base_n).sum(1, keepdim=True) * base_n
        e = e + w_tangential * (((off - normal_part) / tau) ** 2).sum(1).mean()
        e.backward()
        opt.step()
        if tick is not None:
            tick(float(e.detach()))
        if conv(float(e.detach())):
            break
    return (base + off).detach()


# -- the fit ------------------------------------------------------------------------------------

def fit_points(points: NDArray, normals: NDArray, model: BodyModel | None = None, sex: str | None = None,
               table_normal: tuple[float, float, float] = (0.0, -1.0, 0.0),
               options: PointFitOptions | None = None, progress: Progress | None = None,
               cancel: CancelToken | None = None) -> PointFit:
    """Fit ``model`` (default Anny) to skin ``points`` (P, 3) with outward ``normals`` (P, 3), LPS mm.

    ``table_normal``: the scanner table's normal pointing into the body (supine: anterior
    ``(0, -1, 0)``); ``sex`` 'F'/'M' when known.
    """
    with cpu_fit_mode(threads=1):
        return _fit_points(points, normals, model, sex, table_normal, options, progress, cancel)


def _fit_points(points, normals, model, sex, table_normal, options, progress, cancel) -> PointFit:  # type: ignore[no-untyped-def]
    t0 = time.monotonic()
    opts = options or PointFitOptions()
    progress = progress or no_progress()
    cancel = cancel or CancelToken()
    pts = np.asarray(points, float)
    nrm = np.asarray(normals, float)
    if pts.ndim != 2 or pts.shape[1] != 3 or nrm.shape != pts.shape:
        raise InputError(f"skin points and normals must both be (P, 3), got {pts.shape} and {nrm.shape}")
    if len(pts) < 100:
        raise InputError(f"only {len(pts)} skin points: too few to fit a body")
    nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    if len(pts) > opts.max_points:
        keep = np.random.default_rng(0).choice(len(pts), opts.max_points, replace=False)
        pts, nrm = pts[keep], nrm[keep]
    if model is None:
        from ..body.anny_model import anny_model

        model = anny_model()
    n_t = np.asarray(table_normal, float)
    n_t = n_t / np.linalg.norm(n_t)
    tau = 10.0
    faces = model.faces
    faces_t = torch.as_tensor(faces)

    # -- priors and the start -------------------------------------------------------------------
    names = model.shape_names
    s0, prior_mu, prior_sigma = shape_prior(model, sex)
    lo = torch.as_tensor(model.shape_ranges[:, 0], dtype=torch.float32)
    hi = torch.as_tensor(model.shape_ranges[:, 1], dtype=torch.float32)
    span = (hi - lo)[None]
    ref_pose = lying_pose(model, s0)
    joint_names = [k for k in POSE_SIGMA if k in model.landmarks]
    pose_joints = [model.landmarks[k] for k in joint_names]
    pose_sig = pose_sigma_native(model, joint_names)
    transform = model.native_transform

    def posed(shape, dpose, trans):
        pose = ref_pose.clone()
        pose[0, pose_joints] = pose[0, pose_joints] + dpose
        return model(shape.clamp(lo, hi), pose, transform, trans[None])

    zero_dp = torch.zeros(len(pose_joints), 3)
    with torch.no_grad():
        z = pts[:, 2]
        extent = float(z.max() - z.min())
        if "height" in names and extent > 1200.0:  # looks like a whole body: match its length
            hi_idx = names.index("height")
            a, b = float(lo[hi_idx]), float(hi[hi_idx])
            for _ in range(12):
                s0[0, hi_idx] = 0.5 * (a + b)
                vz = posed(s0, zero_dp, torch.zeros(3)).vertices[0, :, 2]
                if float(vz.max() - vz.min()) < extent:
                    a = float(s0[0, hi_idx])
                else:
                    b = float(s0[0, hi_idx])
            prior_mu[0, hi_idx] = s0[0, hi_idx]
        v = posed(s0, zero_dp, torch.zeros(3)).vertices[0].double().numpy()
        shift = np.zeros(3)
        shift[2] = z.max() - v[:, 2].max()  # head tops together (scans start at the head)
        band = (v[:, 2] + shift[2] > z.min()) & (v[:, 2] + shift[2] < z.max())
        shift[:2] = pts[:, :2].mean(0) - (v[band, :2].mean(0) if band.any() else v[:, :2].mean(0))

    shape_p = s0.clone().requires_grad_(True)
    dpose = torch.zeros(len(pose_joints), 3, requires_grad=True)
    trans = torch.as_tensor(shift, dtype=torch.float32).requires_grad_(True)
    uniform = torch.ones(len(pts))
    table_w = torch.as_tensor(1.0 / (1.0 + np.exp(-opts.table_sharpness * (nrm @ n_t))), dtype=torch.float32)

    terms = SurfaceTerms(pts, nrm, faces, model.num_vertices, max_pair_mm=opts.max_pair_mm,
                         refresh=opts.normal_refresh, tau=tau)

    def priors(dp: torch.Tensor) -> torch.Tensor:
        s = shape_p
        e = opts.w_shape * (((s - prior_mu) / (prior_sigma * span)) ** 2).sum()
        e = e + 100.0 * ((s - s.clamp(lo, hi)) ** 2).sum()
        return e + opts.w_pose * ((dp / pose_sig) ** 2).sum()

    total_steps = opts.initial_iterations + 2 * opts.free_iterations + opts.volume_iterations
    step = [0]

    def tick(stage: str, energy: float) -> None:
        step[0] += 1
        if step[0] % 5 == 0:
            progress(0.95 * step[0] / max(total_steps, 1), f"{stage}: energy {energy:.3f}")

    def param_fit(n: int, w_scan: torch.Tensor, v0: float | None, stage: str) -> None:
        opt = torch.optim.Adam([{"params": [shape_p], "lr": opts.lr_shape},
                                {"params": [dpose], "lr": opts.lr_pose},
                                {"params": [trans], "lr": opts.lr_translation_mm}])
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(n, 1), eta_min=0.1 * opts.lr_pose)
        conv = Convergence()  # n stays the cap
        terms.reset()
        for it in range(n):
            cancel.raise_if_cancelled()
            opt.zero_grad()
            v = posed(shape_p, dpose, trans).vertices[0]
            e1, e2 = terms(v, it, w_scan)
            e = e1 + opts.w_model_to_scan * e2 + priors(dpose)
            if v0 is not None:
                vol = volume_torch(v, faces_t)
                e = e + opts.w_volume * (((vol - v0) / v0) / opts.volume_tolerance) ** 2
            e.backward()
            opt.step()
            sched.step()
            tick(stage, float(e.detach()))
            if conv(float(e.detach())):
                break
        stages.append({"stage": stage, "iterations": conv.steps, "converged": conv.converged})

    def free_fit(base: torch.Tensor, n: int, stage: str) -> torch.Tensor:
        conv = Convergence()
        out = free_form_fit(base, terms, n, lr_mm=opts.lr_offsets_mm, w_model_to_scan=opts.w_model_to_scan,
                            w_laplacian=opts.w_laplacian, w_tangential=opts.w_tangential, cancel=cancel,
                            tick=lambda e: tick(stage, e), convergence=conv)
        stages.append({"stage": stage, "iterations": conv.steps, "converged": conv.converged})
        return out

    stages: list[dict[str, Any]] = []

    # 1. initial fit, 2. tight fit -> V0, 3. volume-preserving weighted fit, 4. tight fit
    param_fit(opts.initial_iterations, uniform, None, "initial fit")
    with torch.no_grad():
        s1 = posed(shape_p, dpose, trans).vertices[0]
    f1 = free_fit(s1, opts.free_iterations, "tight fit")
    v0 = float(volume_torch(f1, faces_t))
    param_fit(opts.volume_iterations, table_w, v0, "volume-preserving fit")
    with torch.no_grad():
        out = posed(shape_p, dpose, trans)
        s = out.vertices[0]
    f = free_fit(s, opts.free_iterations, "tight fit")

    progress(0.97, "scoring the fit")
    sv, fv = s.double().numpy(), f.double().numpy()
    d_s = point_to_surface(pts, sv, faces)
    d_f = point_to_surface(pts, fv, faces)
    vol_s = float(volume_torch(s, faces_t))
    pose = ref_pose.clone()
    pose[0, pose_joints] += dpose.detach()
    metrics = {
        "mean_mm": float(d_s.mean()), "p95_mm": float(np.percentile(d_s, 95)),
        "tight_mean_mm": float(d_f.mean()), "tight_p95_mm": float(np.percentile(d_f, 95)),
        "volume_l": vol_s * 1e-6, "tight_volume_l": v0 * 1e-6,
        "volume_diff_pct": 100.0 * (vol_s - v0) / v0, "points": int(len(pts)),
        "seconds": time.monotonic() - t0, "stages": stages,
        "converged": all(x["converged"] for x in stages if x["iterations"]),
    }
    flagged, reason = distance_flag(metrics["mean_mm"], metrics["p95_mm"], opts.flag_mean_mm, opts.flag_p95_mm,
                                    "the skin points")
    progress(1.0, f"mean distance {metrics['mean_mm']:.1f} mm")
    return PointFit(model.name, model.shape_to_dict(shape_p.detach().clamp(lo, hi)), pose[0].double().numpy(),
                    trans.detach().double().numpy(), transform, sv, out.joints[0].double().numpy(),
                    np.asarray(faces, np.int64), flagged, reason, metrics, tight_vertices=fv)


def distance_flag(mean_mm: float, p95_mm: float, max_mean_mm: float, max_p95_mm: float, what: str
                  ) -> tuple[bool, str]:
    """(flagged, reason) of a surface fit whose mean / 95th-percentile distance (mm) to
    ``what`` exceed ``max_mean_mm`` / ``max_p95_mm``."""
    if not (mean_mm <= max_mean_mm and p95_mm <= max_p95_mm):  # NaN is flagged too
        return True, (f"mean distance {mean_mm:.1f} mm / 95th percentile {p95_mm:.1f} mm to {what} exceed "
                      f"{max_mean_mm:.0f} / {max_p95_mm:.0f} mm: the body model does not match (check the "
                      "body mask or surface, the field of view, or an unusual body shape)")
    return False, ""


def fit_points_job(points: NDArray, normals: NDArray, **kwargs: Any) -> Job[PointFit]:
    """:func:`fit_points` as a job (progress + cancel)."""
    return Job("Fit the body to the MRI skin",
               lambda progress, cancel: fit_points(points, normals, progress=progress, cancel=cancel, **kwargs))
