"""Scan space <-> canonical space of a fitted body, without per-point root finding (HIT, thesis 5.3).

HIT (thesis Fig. 5.14) chains four spaces; Intus keeps three of them, all ``R^3`` in mm:

* **scan** space ``x_m``: world LPS mm of the scan (the MRI's patient frame), the body as it
  lies, pressed on the table;
* **posed** space ``x_p``: the same frame without the table compression,
  ``x_m = x_p + d(x_p)``; ``d`` is the fit's compression field (:class:`~intus.engine.fitting.
  points.PointFit`: ``tight_vertices - vertices`` per vertex, interpolated into the volume);
* **canonical** space ``x_c``: the fitted shape in the body model's zero pose (for Anny its
  reference pose, the rest surface of :mod:`intus.engine.skeleton.rig` too), LPS axes, mm,
  the root bone head (pelvis) at the origin: independent of where the subject lay in the
  scanner, so points of different subjects compare (the shape still differs: the network is
  conditioned on it). ``x_p = A(x_c) [x_c; 1]`` with ``A`` the fit's linear blend skinning.

**Skinning field.** For each body vertex ``i`` the LBS transform that carries the zero pose to
the fitted pose, in world mm, is an affine 3 x 4 matrix ``A_i = T_fit (sum_j w_ij M_j(theta))
(sum_j w_ij M_j(0))^-1 T_canon^-1`` (``M_j`` the model's bone transforms, ``T`` the native ->
mm placements). Off the surface, ``A(x)`` is a blend of the ``A_i`` of the ``k`` nearest
canonical vertices, weights ``(1 / (d + 1 mm)) (1 - d / d_k)^2`` (``d_k`` the distance to the
next nearest vertex: continuous in ``x``; on a vertex its own transform dominates, the
neighbours moving it by well under a millimetre). Posing (:meth:`CanonicalMap.pose`) is one such
blend; **unposing** (:meth:`CanonicalMap.unpose`) starts from the blend of the nearest
*posed* vertices and takes a few fixed-point steps ``x_c <- A(x_c)^-1 [x_p; 1]`` (HIT's
"initialise the root finding with the closest vertex's weights", with the root finding
replaced by this fixed point), so that unposing inverts posing exactly where it converges.
Points that still miss (beside strongly bent joints, where the fixed point cycles) go on with
damped steps, then a damped Newton iteration; a point clearly inside the posed body that
lands clearly outside the canonical one took a wrong root (a thigh point carried off by the
hand pressed into the thigh) and restarts from the nearest vertex of each other body part.
Where the skinning itself folds (the armpit, the inside of a bent elbow) several canonical
points share one posed point and the map keeps one of them.

**Compression field.** ``d`` is the biharmonic (``-r`` kernel, degree-1 polynomial) radial
basis interpolation of the per-vertex compression, sampled on a ``grid_mm`` grid around the
body and read back trilinearly; a second such field, from the compressed vertices, starts
the fixed point ``x_p <- x_m - d(x_p)`` of :meth:`CanonicalMap.decompress`. Fits without a
compression (DXA, mesh fits) get ``d = 0``.

Everything is numpy, vectorised and chunked (``chunk`` points at a time); no Qt, no torch at
mapping time (torch only builds the transforms in :meth:`CanonicalMap.from_fit`).

**Accuracy** (``benchmarks/hit_mapping.py`` -> ``benchmarks/results/hit_mapping.json``, the
phantoms' ideal fits): round trip scan -> canonical -> scan over every voxel inside the body
under 0.5 mm (p95 < 0.001 mm); skin vertices against their true zero-pose position median
0.01 mm (lying) / 0.3 mm (posed, p95 2 mm); bone vertices against the true skeleton at rest
median 0.4-0.5 mm in the legs, 3 mm in the trunk, 16-22 mm in the arms, where the phantoms'
skeleton itself misses the arm skin by ~17 mm.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from ..errors import InputError, ModelError

#: points mapped per block (bounds the memory: about 1 kB per point and neighbour count)
CHUNK = 65536


def _points(points_mm: Any) -> NDArray[np.float64]:
    p = np.asarray(points_mm, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"points must be an (N, 3) array of LPS mm coordinates, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise InputError("points contain NaN or infinite coordinates")
    return p


def _apply(a: NDArray, x: NDArray) -> NDArray[np.float64]:
    """Row-wise affine ``a`` (N, 3, 4) applied to ``x`` (N, 3)."""
    return np.einsum("nij,nj->ni", a[:, :, :3], x) + a[:, :, 3]


def _apply_inverse(a: NDArray, y: NDArray) -> NDArray[np.float64]:
    """Row-wise solution ``x`` of ``a [x; 1] = y``."""
    return np.linalg.solve(a[:, :, :3], (y - a[:, :, 3])[..., None])[..., 0]


def _affine_inverse(a: NDArray) -> NDArray[np.float64]:
    """Inverses (N, 3, 4) of affine maps (N, 3, 4)."""
    r = np.linalg.inv(a[:, :, :3])
    return np.concatenate([r, -np.einsum("nij,nj->ni", r, a[:, :, 3])[..., None]], axis=2)


@dataclass
class GridField:
    """A field sampled on an axis-aligned grid, read back trilinearly (clamped at the border).
    ``origin`` (3,) mm of node (0, 0, 0), ``spacing`` mm, ``values`` (nx, ny, nz, C) (C = 3: a
    displacement in mm), ``[i, j, k]`` at ``origin + spacing * (i, j, k)``."""

    origin: NDArray[np.float64]
    spacing: float
    values: NDArray[np.float32]

    def __call__(self, points: NDArray) -> NDArray[np.float64]:
        n = np.array(self.values.shape[:3])
        f = (np.asarray(points, float) - self.origin) / self.spacing
        f = np.clip(f, 0.0, n - 1.000001)
        i0 = f.astype(np.int64)
        t = f - i0
        v = self.values
        out = np.zeros((len(f), v.shape[3]))
        for dx in (0, 1):
            wx = t[:, 0] if dx else 1.0 - t[:, 0]
            for dy in (0, 1):
                wy = t[:, 1] if dy else 1.0 - t[:, 1]
                for dz in (0, 1):
                    wz = t[:, 2] if dz else 1.0 - t[:, 2]
                    out += (wx * wy * wz)[:, None] * v[i0[:, 0] + dx, i0[:, 1] + dy, i0[:, 2] + dz]
        return out

    @classmethod
    def interpolate(cls, sites: NDArray, values: NDArray, bounds: tuple[NDArray, NDArray],
                    spacing: float, surface: tuple[NDArray, NDArray] | None = None, band_mm: float = 45.0,
                    max_sites: int = 600, smoothing: float = 1e-3) -> "GridField":
        """The biharmonic RBF interpolation of ``values`` (n, 3) mm given at ``sites`` (n, 3) mm
        (at most ``max_sites`` of them, spread evenly: :func:`_spread`), sampled on a grid of
        ``spacing`` mm covering ``bounds`` (low, high corners, mm). With ``surface``
        (vertices, faces) of a closed body, only the nodes inside it or within ``band_mm`` of
        its vertices are computed; the others take their nearest computed node's value."""
        from scipy import ndimage

        sites, values = np.asarray(sites, float), np.asarray(values, float)
        lo, hi = np.asarray(bounds[0], float), np.asarray(bounds[1], float)
        n = np.maximum(np.ceil((hi - lo) / spacing).astype(int) + 1, 2)
        axes = [lo[d] + spacing * np.arange(n[d]) for d in range(3)]
        nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        need = np.ones(len(nodes), bool)
        if surface is not None:
            need = _near_or_inside(nodes, n, lo, spacing, surface, band_mm)
        keep = _spread(sites, max_sites) if len(sites) > max_sites else np.arange(len(sites))
        rbf = _Biharmonic(sites[keep], values[keep], smoothing)
        grid = np.zeros((len(nodes), values.shape[1]))
        grid[need] = rbf(nodes[need])
        grid = grid.reshape(*n, values.shape[1])
        if not need.all():
            idx = ndimage.distance_transform_edt(~need.reshape(n), return_distances=False, return_indices=True)
            grid = grid[idx[0], idx[1], idx[2]]
        return cls(lo, float(spacing), grid.astype(np.float32))


def _near_or_inside(nodes: NDArray, n: NDArray, lo: NDArray, spacing: float,
                    surface: tuple[NDArray, NDArray], band_mm: float) -> NDArray[np.bool_]:
    """Which grid ``nodes`` ((nx ny nz), 3; shape ``n``, node 0 at ``lo``) lie inside the closed
    ``surface`` or within ``band_mm`` of its vertices."""
    from ..geometry import Geometry
    from ..phantom.voxelize import voxel_fractions

    v, f = np.asarray(surface[0], float), np.asarray(surface[1], np.int64)
    geom = Geometry(origin=lo, spacing=(spacing,) * 3)
    inside = voxel_fractions(v, f, geom, (int(n[2]), int(n[1]), int(n[0])), (1, 1)) > 0
    near = cKDTree(v).query(nodes, k=1, distance_upper_bound=band_mm, workers=-1)[0] < band_mm
    return near | inside.transpose(2, 1, 0).reshape(-1)


def occupancy_grid(vertices: NDArray, faces: NDArray, spacing: float = 5.0, margin_mm: float = 10.0
                   ) -> GridField:
    """Inside fraction (0..1, C = 1) of a closed surface on a ``spacing`` mm grid around it."""
    from ..geometry import Geometry
    from ..phantom.voxelize import voxel_fractions

    v = np.asarray(vertices, float)
    lo = v.min(0) - margin_mm
    n = np.ceil((v.max(0) + margin_mm - lo) / spacing).astype(int) + 1
    frac = voxel_fractions(v, np.asarray(faces, np.int64), Geometry(origin=lo, spacing=(spacing,) * 3),
                           (int(n[2]), int(n[1]), int(n[0])), (1, 1))
    return GridField(lo, float(spacing), np.ascontiguousarray(frac.transpose(2, 1, 0)[..., None]))


class _Biharmonic:
    """``f(x) = sum_j w_j (-|x - s_j|) + c_0 + c . x`` through ``values`` at ``sites`` (the 3-D
    biharmonic spline, least bending), ``smoothing`` added to the kernel's diagonal; coordinates
    are centred and scaled to metres-like units for conditioning; evaluated with BLAS."""

    def __init__(self, sites: NDArray, values: NDArray, smoothing: float) -> None:
        self.centre = sites.mean(0)
        self.scale = max(float(np.abs(sites - self.centre).max()), 1e-9)
        s = (sites - self.centre) / self.scale
        m = len(s)
        k = -self._dist(s, s)
        k[np.diag_indices(m)] += smoothing
        p = np.concatenate([np.ones((m, 1)), s], 1)
        a = np.block([[k, p], [p.T, np.zeros((4, 4))]])
        rhs = np.concatenate([values, np.zeros((4, values.shape[1]))])
        sol = np.linalg.solve(a, rhs)
        self.sites, self.w, self.c = s, sol[:m], sol[m:]

    @staticmethod
    def _dist(x: NDArray, s: NDArray) -> NDArray[np.float64]:
        d2 = x @ (-2.0 * s.T)  # |x|^2 + |s|^2 - 2 x.s, in place (one block-sized array)
        d2 += (x * x).sum(1)[:, None]
        d2 += (s * s).sum(1)[None]
        np.maximum(d2, 0.0, out=d2)
        return np.sqrt(d2, out=d2)

    def __call__(self, points: NDArray) -> NDArray[np.float64]:
        x = (np.asarray(points, float) - self.centre) / self.scale
        out = np.empty((len(x), self.w.shape[1]))
        step = max(1, 2 ** 22 // len(self.sites))  # about 32 MB of kernel values per block
        for i in range(0, len(x), step):
            xi = x[i:i + step]
            out[i:i + step] = self.c[0] + xi @ self.c[1:] - self._dist(xi, self.sites) @ self.w
        return out


def _spread(points: NDArray, count: int) -> NDArray[np.int64]:
    """At most ``count`` indices of ``points`` spread over the set: one point (the first) per
    cell of the coarsest cubic grid that leaves at least ``count`` / 2 cells (deterministic)."""
    p = np.asarray(points, float)
    size = float(np.ptp(p, axis=0).max()) / 4.0
    keep = np.arange(min(len(p), 1))
    while size > 1e-6:
        _, first = np.unique(np.floor(p / size).astype(np.int64), axis=0, return_index=True)
        if len(first) > count:
            break
        keep = np.sort(first)
        size /= 1.25
    return keep


def _vertex_transforms(model: Any, shape: Any, pose: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """Anny's per-vertex LBS for ``shape`` (1, S) and ``pose`` (J, 3): (``A0``, ``A``, ``bind``)
    with ``A0`` (V, 3, 4) carrying the bind-pose vertices ``bind`` (V, 3) (native metres) to the
    zero pose and ``A`` (V, 3, 4) to the pose, float64."""
    import torch

    from ..body.lbs import rodrigues

    npheno = len(model.phenotype_names)
    poses = torch.stack([torch.zeros(model.num_joints, 3, dtype=torch.float64),
                         torch.as_tensor(np.asarray(pose, float), dtype=torch.float64)])
    deltas = torch.zeros(2, model.num_joints, 4, 4, dtype=torch.float64)
    deltas[..., :3, :3] = rodrigues(poses)
    deltas[..., 3, 3] = 1.0
    shape = torch.as_tensor(shape, dtype=torch.float32).reshape(1, -1)
    with torch.no_grad():
        out = model.anny(pose_parameters=deltas.float(), phenotype_kwargs=shape[:, :npheno],
                         local_changes_kwargs=shape[:, npheno:] if model.local_change_names else None)
        bone = out["bone_poses"].double() @ torch.linalg.inv(out["rest_bone_poses"].double())  # (2, J, 4, 4)
        a = torch.einsum("nj,bjik->bnik", model.skinning_weights.double(), bone)[..., :3, :]
        bind = out["rest_vertices"][0].double()
        check = torch.einsum("nij,nj->ni", a[1, :, :, :3], bind) + a[1, :, :, 3]
        err_mm = float((check - out["vertices"][1].double()).abs().max()) * 1000.0
    if err_mm > 0.1:
        raise ModelError(f"the body model's skinning could not be reproduced ({err_mm:.2f} mm): "
                         "the installed Anny version is not the one Intus knows")
    return a[0].numpy(), a[1].numpy(), bind.numpy()


def _similarity(rotation: NDArray, scale: float, translation: NDArray) -> NDArray[np.float64]:
    """(3, 4) matrix of ``x -> scale R x + t``."""
    return np.concatenate([scale * np.asarray(rotation, float), np.asarray(translation, float)[:, None]], 1)


def _compose(a: NDArray, b: NDArray) -> NDArray[np.float64]:
    """(…, 3, 4) affine ``a o b``."""
    return np.concatenate([a[..., :3] @ b[..., :3], a[..., :3] @ b[..., 3:] + a[..., 3:]], -1)


@dataclass(eq=False)
class CanonicalMap:
    """The mapping between a fitted body's scan space and its canonical space (module docstring).

    ``canonical_vertices`` (V, 3) the body in canonical space (mm), ``posed_vertices`` (V, 3)
    the fitted body before compression and ``scan_vertices`` (V, 3) after (world LPS mm; the
    same as ``posed_vertices`` for fits without compression), ``faces`` (F, 3),
    ``transforms`` (V, 3, 4) the per-vertex skinning canonical -> posed (mm),
    ``compression`` / ``decompression`` the fields ``d`` (posed space) and its start for the
    inverse (scan space), None without compression. ``neighbours``: vertices blended per
    point; ``iterations``: the most fixed-point steps; ``tolerance_mm``: a point stops
    iterating once its step is below this; ``vertex_parts`` (V,) a body-part code per vertex
    (the body model's parts), used to restart unposing from other parts when a root is wrong.
    """

    canonical_vertices: NDArray[np.float64]
    posed_vertices: NDArray[np.float64]
    scan_vertices: NDArray[np.float64]
    faces: NDArray[np.int64]
    transforms: NDArray[np.float64]
    compression: GridField | None = None
    decompression: GridField | None = None
    neighbours: int = 8
    iterations: int = 10
    tolerance_mm: float = 0.01
    vertex_parts: NDArray[np.int64] | None = None
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._canon_tree = cKDTree(self.canonical_vertices)
        self._posed_tree = cKDTree(self.posed_vertices)
        self._inverse = _affine_inverse(self.transforms)
        self._canon_occ: GridField | None = None
        self._posed_occ: GridField | None = None

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def from_fit(cls, fit: Any, model: Any = None, *, grid_mm: float = 15.0, margin_mm: float = 45.0,
                 **options: Any) -> "CanonicalMap":
        """The map of a :class:`~intus.engine.fitting.base.BodyFit` (Anny). Uses the fit's
        ``shape``, ``pose``, ``transform``, ``translation_mm`` and, when it has them (an MRI
        :class:`~intus.engine.fitting.points.PointFit`), its ``tight_vertices`` as the
        compressed surface. ``grid_mm`` / ``margin_mm``: the compression field's grid spacing
        and its margin around the body. ``options``: :class:`CanonicalMap` fields
        (``neighbours``, ``iterations``, ``tolerance_mm``)."""
        name = getattr(fit, "model_name", None)
        if name != "anny":
            raise ModelError(f"the canonical mapping knows the Anny body model, not {name!r}: fit the body with Anny")
        if model is None:
            from ..body.anny_model import anny_model

            model = anny_model()
        pose = np.asarray(fit.pose, float)
        if pose.shape != (model.num_joints, 3):
            raise InputError(f"this fit's pose has shape {pose.shape}, not the body model's ({model.num_joints}, 3): "
                             "fit the body again")
        shape = model.shape_from_dict(fit.shape)
        a0, a, bind = _vertex_transforms(model, shape, pose)
        nat = model.native_transform
        to_canon = _similarity(nat.rotation, nat.scale, nat.translation_mm)  # native -> canonical mm
        tr = fit.transform
        to_world = _similarity(tr.rotation, tr.scale, np.asarray(tr.translation_mm) + np.asarray(fit.translation_mm))
        # canonical mm -> native zero pose -> native bind -> native posed -> world mm
        from_canon = _affine_inverse(to_canon[None])[0]
        per_vertex = _compose(to_world[None], _compose(a, _compose(_affine_inverse(a0), from_canon[None])))
        zero = np.einsum("nij,nj->ni", a0[:, :, :3], bind) + a0[:, :, 3]
        canonical = zero @ to_canon[:, :3].T + to_canon[:, 3]
        posed = _apply(per_vertex, canonical)
        faces = np.asarray(model.faces, np.int64)
        tight = getattr(fit, "tight_vertices", None)
        comp = decomp = None
        scan = posed
        info: dict[str, Any] = {"fit_kind": getattr(fit, "kind", ""),
                                "fit_vs_model_mm": float(np.abs(np.asarray(fit.vertices, float) - posed).max())
                                if np.shape(fit.vertices) == posed.shape else None}
        if tight is not None:
            tight = np.asarray(tight, float)
            if tight.shape != posed.shape:
                raise InputError(f"the fit's tight surface has {len(tight)} vertices, not {len(posed)}")
            disp = tight - posed
            info["compression_max_mm"] = float(np.linalg.norm(disp, axis=1).max())
            if info["compression_max_mm"] > 1e-3:
                both = np.concatenate([posed, tight])
                bounds = (both.min(0) - margin_mm, both.max(0) + margin_mm)
                comp = GridField.interpolate(posed, disp, bounds, grid_mm, (posed, faces), 3 * grid_mm)
                decomp = GridField.interpolate(tight, -disp, bounds, grid_mm, (tight, faces), 3 * grid_mm)
                scan = tight
        _, parts = np.unique(np.asarray(model.part_labels), return_inverse=True)
        options.setdefault("vertex_parts", parts.astype(np.int64))
        return cls(canonical, posed, scan, faces, per_vertex, comp, decomp, info=info, **options)

    # -- the skinning part ----------------------------------------------------------------------
    def _blend(self, tree: cKDTree, points: NDArray, inverse: bool = False) -> NDArray[np.float64]:
        """The blended per-point transform (N, 3, 4) from the ``neighbours`` nearest vertices
        of ``tree`` (``inverse``: the vertices' inverse transforms)."""
        k = self.neighbours
        d, idx = tree.query(points, k=k + 1, workers=-1)
        far = d[:, -1:]
        w = (1.0 / (d[:, :k] + 1.0)) * np.clip(1.0 - d[:, :k] / np.maximum(far, 1e-9), 0.0, None) ** 2
        s = w.sum(1, keepdims=True)
        w = np.where(s > 0, w / np.where(s > 0, s, 1.0), 1.0 / k)
        src = self._inverse if inverse else self.transforms
        return np.einsum("nk,nkij->nij", w, src[idx[:, :k]])

    def pose(self, points_mm: Any, chunk: int = CHUNK) -> NDArray[np.float64]:
        """Canonical (N, 3) mm -> posed space (world LPS mm, no compression)."""
        c = _points(points_mm)
        out = np.empty_like(c)
        for i in range(0, len(c), chunk):
            x = c[i:i + chunk]
            out[i:i + chunk] = _apply(self._blend(self._canon_tree, x), x)
        return out

    def _fixed_point(self, y: NDArray, x: NDArray, damping: float, steps: int) -> NDArray[np.float64]:
        """``steps`` of ``x <- x + damping (A(x)^-1 [y; 1] - x)``, each point stopping once its
        step is below :attr:`tolerance_mm`."""
        x = x.copy()
        active = np.arange(len(y))
        for _ in range(steps):
            xa = x[active]
            new = xa + damping * (_apply_inverse(self._blend(self._canon_tree, xa), y[active]) - xa)
            step = np.linalg.norm(new - xa, axis=1)
            x[active] = new
            active = active[step > self.tolerance_mm]
            if not len(active):
                break
        return x

    def _newton(self, y: NDArray, x: NDArray, steps: int, h: float = 0.5) -> NDArray[np.float64]:
        """Damped Newton on ``pose(x) = y`` with a central-difference Jacobian (``h`` mm): for
        the few points where the fixed point cycles (beside strongly bent joints)."""
        x = x.copy()

        def f(z: NDArray) -> NDArray[np.float64]:
            return _apply(self._blend(self._canon_tree, z), z)

        for _ in range(steps):
            fx = f(x)
            err = fx - y
            norm = np.linalg.norm(err, axis=1)
            if (norm < self.tolerance_mm).all():
                break
            jac = np.empty((len(x), 3, 3))
            for d in range(3):
                e = np.zeros(3)
                e[d] = h
                jac[:, :, d] = (f(x + e) - f(x - e)) / (2 * h)
            ok = np.abs(np.linalg.det(jac)) > 1e-6
            delta = np.zeros_like(x)
            delta[ok] = np.linalg.solve(jac[ok], err[ok][..., None])[..., 0]
            t = np.ones(len(x))
            for _ in range(6):  # backtrack where the step does not reduce the miss
                trial = x - t[:, None] * delta
                worse = np.linalg.norm(f(trial) - y, axis=1) > norm
                if not worse.any():
                    break
                t[worse] *= 0.5
            x = x - t[:, None] * delta
        return x

    def _residual(self, x: NDArray, y: NDArray) -> NDArray[np.float64]:
        return np.linalg.norm(_apply(self._blend(self._canon_tree, x), x) - y, axis=1)

    def unpose(self, points_mm: Any, chunk: int = CHUNK, return_residual: bool = False) -> Any:
        """Posed space (N, 3) world LPS mm -> canonical mm: the fixed point of
        ``x_c = A(x_c)^-1 [x_p; 1]`` started from the nearest posed vertices' blended inverse
        skinning; points whose ``pose(x_c)`` still misses ``x_p`` by more than
        ``10 tolerance_mm`` go on damped (half steps), then restart from each of their
        nearest posed vertices' own inverse skinning, keeping the best. With
        ``return_residual`` also that miss (N,) mm."""
        p = _points(points_mm)
        out = np.empty_like(p)
        res = np.empty(len(p))
        limit = 10.0 * self.tolerance_mm
        for i in range(0, len(p), chunk):
            y = p[i:i + chunk]
            x = self._fixed_point(y, _apply(self._blend(self._posed_tree, y, inverse=True), y), 1.0,
                                  self.iterations)
            r = self._residual(x, y)
            bad = np.flatnonzero(r > limit)
            if len(bad):
                xb = self._fixed_point(y[bad], x[bad], 0.5, 2 * self.iterations)
                rb = self._residual(xb, y[bad])
                better = rb < r[bad]
                x[bad[better]], r[bad[better]] = xb[better], rb[better]
                bad = bad[r[bad] > limit]
            if len(bad):
                _, near = self._posed_tree.query(y[bad], k=4, workers=-1)
                for c in [None, *range(near.shape[1])]:
                    x0 = x[bad] if c is None else _apply(self._inverse[near[:, c]], y[bad])
                    xb = self._newton(y[bad], x0, 2 * self.iterations)
                    rb = self._residual(xb, y[bad])
                    better = rb < r[bad]
                    x[bad[better]], r[bad[better]] = xb[better], rb[better]
                    still = r[bad] > limit
                    bad, near = bad[still], near[still]
                    if not len(bad):
                        break
            self._other_roots(y, x, r, limit)
            out[i:i + chunk] = x
            res[i:i + chunk] = r
        return (out, res) if return_residual else out

    def _other_roots(self, y: NDArray, x: NDArray, r: NDArray, limit: float, candidates: int = 8) -> None:
        """Where a point clearly inside the posed body (inside fraction > 0.9) unposed to clearly
        outside the canonical body (< 0.1, and more than 5 mm from its surface): a wrong root,
        e.g. a thigh point taken along by the hand pressed into the thigh; restart from the
        inverse skinning of its nearest posed vertex of each body part (``candidates`` parts,
        nearest first: :meth:`_candidates`) and keep the first root inside the canonical body
        (``x``, ``r`` updated in place)."""
        wrong = np.flatnonzero((self.posed_occupancy(y)[:, 0] > 0.9) & (self.canonical_occupancy(x)[:, 0] < 0.1))
        if len(wrong):  # ... and off the canonical surface (thin parts: fingers, read as outside)
            wrong = wrong[self._canon_tree.query(x[wrong], k=1, workers=-1)[0] > 5.0]
        if not len(wrong):
            return
        near = self._candidates(y[wrong], candidates)
        for c in range(near.shape[1]):
            ok = near[:, c] >= 0
            if not ok.any():
                break
            near, wrong = near[ok], wrong[ok]
            x0 = _apply(self._inverse[near[:, c]], y[wrong])
            xb = self._fixed_point(y[wrong], x0, 1.0, self.iterations)
            rb = self._residual(xb, y[wrong])
            good = (rb < limit) & (self.canonical_occupancy(xb)[:, 0] >= 0.5)
            x[wrong[good]], r[wrong[good]] = xb[good], rb[good]
            wrong, near = wrong[~good], near[~good]
            if not len(wrong):
                break

    def _candidates(self, y: NDArray, count: int, pool: int = 256) -> NDArray[np.int64]:
        """(n, count) posed vertices to restart from: of the ``pool`` nearest, the nearest of
        each body part (:attr:`vertex_parts`), in order of distance, -1 padded (a hand pressed
        into the thigh must not hide the thigh); without parts the ``count`` nearest."""
        if self.vertex_parts is None:
            return self._posed_tree.query(y, k=min(count, len(self.posed_vertices)), workers=-1)[1]
        _, near = self._posed_tree.query(y, k=min(pool, len(self.posed_vertices)), workers=-1)
        out = np.full((len(y), count), -1, np.int64)
        parts = self.vertex_parts[near]
        for r in range(len(y)):
            _, first = np.unique(parts[r], return_index=True)
            keep = near[r, np.sort(first)][:count]
            out[r, :len(keep)] = keep
        return out

    def canonical_occupancy(self, points_mm: Any) -> NDArray[np.float64]:
        """(N, 1) inside fraction 0..1 of the canonical body at canonical points (5 mm grid)."""
        if self._canon_occ is None:
            self._canon_occ = occupancy_grid(self.canonical_vertices, self.faces)
        return self._canon_occ(points_mm)

    def posed_occupancy(self, points_mm: Any) -> NDArray[np.float64]:
        """(N, 1) inside fraction 0..1 of the posed (uncompressed) body at posed points."""
        if self._posed_occ is None:
            self._posed_occ = occupancy_grid(self.posed_vertices, self.faces)
        return self._posed_occ(points_mm)

    # -- the compression part -------------------------------------------------------------------
    def compress(self, points_mm: Any) -> NDArray[np.float64]:
        """Posed space -> scan space (both world LPS mm): ``x_m = x_p + d(x_p)``."""
        p = _points(points_mm)
        if self.compression is None:
            return p.copy()
        return p + self.compression(p)

    def decompress(self, points_mm: Any) -> NDArray[np.float64]:
        """Scan space -> posed space (world LPS mm): the fixed point of ``x_p = x_m - d(x_p)``,
        started from the inverse field."""
        m = _points(points_mm)
        if self.compression is None or self.decompression is None:
            return m.copy()
        x = m + self.decompression(m)
        active = np.arange(len(m))
        for _ in range(self.iterations):
            new = m[active] - self.compression(x[active])
            step = np.linalg.norm(new - x[active], axis=1)
            x[active] = new
            active = active[step > self.tolerance_mm]
            if not len(active):
                break
        return x

    # -- the whole map --------------------------------------------------------------------------
    def to_canonical(self, points_mm: Any, chunk: int = CHUNK) -> NDArray[np.float64]:
        """Scan space (N, 3) world LPS mm -> canonical space (N, 3) mm (decompress, then unpose)."""
        return self.unpose(self.decompress(points_mm), chunk)

    def to_scan(self, points_mm: Any, chunk: int = CHUNK) -> NDArray[np.float64]:
        """Canonical space (N, 3) mm -> scan space (N, 3) world LPS mm (pose, then compress)."""
        return self.compress(self.pose(points_mm, chunk))
