"""HIT inference: a body fit -> its tissues on a grid (:class:`~engine.hit.prediction.TissuePrediction`).

:func:`predict_tissues` evaluates the tissue network (:mod:`engine.hit.network`) coarse to
fine (HIT's MISE idea): first at the nodes of a grid of about ``coarse_mm`` (8 mm: the
target grid sub-sampled by a power of two per axis, 1 along an axis already coarser), then,
level by level down to the target grid, only at the new nodes whose enclosing coarser nodes
(the edge, face or cell a new node lies in) do not all have the same most likely class;
elsewhere the new nodes take the probabilities of the coarser node before them (whose class
all the enclosing nodes share). Points farther than ``margin_mm`` outside the fitted body's surface are E
without being evaluated (signed distance to the nearest surface vertex along its normal).
Target grids: the MRI's (:func:`predict_on_image`) or an axial mm grid around the body
(:func:`mm_grid`). Meshes: marching cubes of ``l_k = p_k / (p_k + max_{j != k} p_j)`` at 0.5
per body class (:func:`engine.surface.mask_surface`), on the target grid sub-sampled by
``mesh_step``, each on the box of its class.

Speed (``benchmarks/hit_speed.py``): the network runs with the body's shape code folded into
its weights (:class:`BodyNet`, the same numbers to float32 rounding); the scan -> canonical map
is evaluated exactly on an 8 mm lattice of the target grid and interpolated trilinearly in
the lattice cells that pass a smoothness check, exactly elsewhere (:class:`LatticeMap`;
``lattice_mm=0``: exact everywhere, the labels of the plain algorithm); levels are
up-sampled by strided copies and their labels carried along instead of arg-maxes of the
whole probability array. Against the exact dense computation on a 4 mm grid (phantom
202/0): Dice >= 0.993 per class (template map), >= 0.998 (anny-rest).
"""
from __future__ import annotations

import contextlib
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from ..errors import InputError
from ..geometry import Geometry
from ..image import Image
from ..jobs import CancelToken, Progress, no_progress
from ..labels import LabelMap, LabelTable
from ..mesh import Mesh
from .network import TissueNet
from .prediction import CLASSES, TissuePrediction, volumes_and_fractions

#: shipped weights (``resources/hit/hit_tissues.npz``)
def default_model_path() -> Path:
    from ..paths import resources_dir

    return resources_dir() / "hit" / "hit_tissues.npz"


_MODELS: dict[tuple[str, float], TissueNet] = {}


def load_model(path: str | Path | None = None) -> TissueNet:
    """The tissue network at ``path`` (default: the shipped one), cached by path and mtime."""
    p = Path(path) if path else default_model_path()
    if not p.is_file():
        from ..errors import ModelError

        raise ModelError(f"no HIT tissue model at {p}: train one with 'intus train hit --out DIR' "
                         "and choose DIR/hit_tissues.npz")
    key = (str(p.resolve()), p.stat().st_mtime)
    if key not in _MODELS:
        _MODELS.clear()
        _MODELS[key] = TissueNet.load(p)
    return _MODELS[key]


@contextlib.contextmanager
def _threads(n: int | None) -> Iterator[None]:
    import torch

    if not n:
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(old)


def mm_grid(fit: Any, spacing_mm: float = 2.0, margin_mm: float = 10.0) -> tuple[Geometry, tuple[int, int, int]]:
    """An axial LPS grid of ``spacing_mm`` voxels around the fitted body (its model and tight
    surfaces) plus ``margin_mm``: ``(geometry, (nz, ny, nx))``."""
    from ..phantom.voxelize import grid_for_bounds

    v = _surface(fit)
    allv = np.concatenate([v, np.asarray(fit.vertices, float)])
    return grid_for_bounds(allv.min(0), allv.max(0), (spacing_mm,) * 3, margin_mm)


def _surface(fit: Any) -> NDArray[np.float64]:
    tight = getattr(fit, "tight_vertices", None)
    return np.asarray(tight if tight is not None else fit.vertices, float)


def _factors(spacing: NDArray, coarse_mm: float) -> NDArray[np.int64]:
    """Per axis (i, j, k) the largest power of two f with spacing * f <= coarse_mm (>= 1)."""
    f = np.ones(3, np.int64)
    for a in range(3):
        while spacing[a] * f[a] * 2 <= coarse_mm + 1e-6:
            f[a] *= 2
    return f


class BodyNet:
    """The tissue network for one body: its shape code folded into the weights, for fast
    inference (identical maths to :meth:`TissueNet.probabilities`, float32).

    With a fixed code ``z`` every FiLM modulation ``h <- (W h + b) (1 + gamma) + beta`` is a
    plain affine layer ``W' = diag(1 + gamma) W``, ``b' = (1 + gamma) b + beta``, and the
    code's columns of the input layer add ``W_z z`` to its bias: the network becomes a plain
    MLP over the Fourier features (no per-point code, no per-point FiLM), about 4x faster.
    ``probabilities(points_mm)``: (P, K) float32 of canonical points (P, 3) mm."""

    def __init__(self, net: TissueNet, code: NDArray | None) -> None:
        import torch

        self.spec = net.spec
        self.centre = net.centre.detach().clone()
        self.scale = float(net.spec.scale_mm)
        self.frequencies = int(net.spec.frequencies)
        layers = [net.inp, *net.hidden]
        with torch.no_grad():
            z = None
            if net.film is not None:
                if code is None:
                    raise InputError("this HIT tissue model needs the body's shape code")
                z = net.normalise_code(torch.as_tensor(np.asarray(code, np.float32))[None])  # (1, C)
            self.weights: list[tuple[Any, Any]] = []
            for i, lin in enumerate(layers):
                w, b = lin.weight.detach().clone(), lin.bias.detach().clone()
                if i == 0 and z is not None:  # the code's input columns -> bias
                    nf = w.shape[1] - z.shape[1]
                    b = b + w[:, nf:] @ z[0]
                    w = w[:, :nf]
                if z is not None:
                    g, beta = net.film[i](z)[0].chunk(2)
                    w, b = w * (1.0 + g)[:, None], b * (1.0 + g) + beta
                self.weights.append((w.t().contiguous(), b.contiguous()))
            self.weights.append((net.out.weight.detach().t().contiguous(), net.out.bias.detach().clone()))

    def probabilities(self, points_mm: NDArray, code: Any = None, batch: int = 16384) -> NDArray[np.float32]:
        """Class probabilities (P, K) float32 at canonical points (P, 3) mm (``code`` ignored:
        it is folded in)."""
        import torch

        from .network import fourier_features

        pts = np.asarray(points_mm, np.float32).reshape(-1, 3)
        out = np.empty((len(pts), len(self.spec.classes)), np.float32)
        silu = torch.nn.functional.silu
        with torch.inference_mode():
            for s in range(0, len(pts), batch):
                x = (torch.from_numpy(pts[s:s + batch]) - self.centre) / self.scale
                h = fourier_features(x, self.frequencies)
                for w, b in self.weights[:-1]:
                    h = silu(torch.addmm(b, h, w), inplace=True)
                w, b = self.weights[-1]
                out[s:s + batch] = torch.softmax(torch.addmm(b, h, w), dim=1).numpy()
        return out



def _kji_to_world(geometry: Geometry, kji: NDArray) -> NDArray[np.float64]:
    """World LPS mm of voxel indices ``kji`` (N, 3) in (k, j, i) order (as
    :meth:`Geometry.index_to_world` of the (i, j, k) indices, without a BLAS call on a 3-wide
    matrix)."""
    m = np.asarray(geometry.direction, float) * np.asarray(geometry.spacing, float)[None, :]
    kji = np.asarray(kji, np.float64)
    out = kji[:, 2:3] * m[:, 0]
    out += kji[:, 1:2] * m[:, 1]
    out += kji[:, 0:1] * m[:, 2]
    out += np.asarray(geometry.origin, float)
    return out


class LatticeMap:
    """A scan -> canonical map evaluated exactly on a coarse lattice of a target grid and
    interpolated trilinearly in between, where that is safe; exact elsewhere.

    The lattice nodes are the grid nodes (crop-relative voxel indices ``kji``) at multiples of
    ``step`` (per axis k, j, i; e.g. every 4th node of a 2 mm grid: an 8 mm lattice). A point
    between nodes lies in one lattice cell; the cell is **interpolated** when, with the exact
    map at its 8 corners and its centre, (1) the trilinear value at the centre (the corners'
    mean) is within ``tolerance_mm`` of the exact centre, and (2) every one of its 12 edges
    keeps its length within a factor ``stretch`` in canonical space (a fold or a jump between
    two roots of the skinning, e.g. arm and trunk, stretches or shrinks an edge far more than
    the smooth map does). Other cells' points are mapped exactly. Nodes and cell verdicts are
    cached, so every level of a coarse-to-fine evaluation reuses them. ``cmap``: any map with
    ``to_canonical(world (N, 3) mm) -> (N, 3) mm`` (:func:`engine.hit.train.canonical_map`).
    Counters: ``exact_points`` (points and nodes sent to ``cmap``), ``interpolated_points``,
    ``cells_interpolated`` / ``cells_exact``."""

    def __init__(self, cmap: Any, geometry: Geometry, start_kji: Any, shape_kji: Any, step_kji: Any,
                 tolerance_mm: float = 0.5, stretch: float = 3.0) -> None:
        self.cmap, self.geometry = cmap, geometry
        self.start = np.asarray(start_kji, np.int64).reshape(3)
        self.step = np.maximum(np.asarray(step_kji, np.int64).reshape(3), 1)
        shape = np.asarray(shape_kji, np.int64).reshape(3)
        self.n = (shape - 1) // self.step + 2  # nodes per axis, one beyond the grid
        self.tolerance, self.stretch = float(tolerance_mm), float(stretch)
        self._node = np.full((int(np.prod(self.n)), 3), np.nan)
        self._cell = np.zeros(int(np.prod(self.n - 1)), np.int8)  # 0 unknown, 1 interpolate, 2 exact
        self.exact_points = self.interpolated_points = 0
        self.cells_interpolated = self.cells_exact = 0

    def _exact(self, kji: NDArray) -> NDArray[np.float64]:
        """The exact map at crop-relative (fractional) indices ``kji``."""
        if not len(kji):
            return np.zeros((0, 3))
        self.exact_points += len(kji)
        world = _kji_to_world(self.geometry, np.asarray(kji, np.float64) + self.start)
        return np.asarray(self.cmap.to_canonical(world), np.float64)

    def _nodes(self, q: NDArray) -> NDArray[np.float64]:
        """Canonical mm at lattice nodes ``q`` (M, 3), computing the missing ones."""
        flat = np.ravel_multi_index(tuple(q.T), tuple(self.n))
        missing = np.unique(flat[np.isnan(self._node[flat, 0])])
        if len(missing):
            mq = np.stack(np.unravel_index(missing, tuple(self.n)), 1)
            self._node[missing] = self._exact(mq * self.step)
        return self._node[flat]

    def _classify(self, cells: NDArray) -> None:
        """Decide interpolate / exact for the unknown lattice cells ``cells`` (flat indices)."""
        q = np.stack(np.unravel_index(cells, tuple(self.n - 1)), 1)
        corners = np.stack([self._nodes(q + np.array(c)) for c in _CORNERS], 1)  # (M, 8, 3)
        centre = self._exact((q + 0.5) * self.step)
        ok = np.linalg.norm(corners.mean(1) - centre, axis=1) <= self.tolerance
        h = self.step * np.abs(np.asarray(self.geometry.spacing, float)[::-1])  # cell edge lengths (k, j, i) mm
        for a, b in _EDGES:
            ax = int(np.flatnonzero(np.array(_CORNERS[a]) != np.array(_CORNERS[b]))[0])
            ratio = np.linalg.norm(corners[:, a] - corners[:, b], axis=1) / h[ax]
            ok &= (ratio <= self.stretch) & (ratio >= 1.0 / self.stretch)
        self._cell[cells] = np.where(ok, 1, 2)
        self.cells_interpolated += int(ok.sum())
        self.cells_exact += int((~ok).sum())

    def to_canonical(self, kji: NDArray) -> NDArray[np.float64]:
        """Canonical mm (N, 3) of crop-relative integer grid indices ``kji`` (N, 3)."""
        kji = np.asarray(kji, np.int64).reshape(-1, 3)
        out = np.empty((len(kji), 3))
        q, r = np.divmod(kji, self.step)
        on = ~r.any(1)
        out[on] = self._nodes(q[on])
        rest = np.flatnonzero(~on)
        if not len(rest):
            return out
        flat = np.ravel_multi_index(tuple(q[rest].T), tuple(self.n - 1))
        unknown = np.unique(flat[self._cell[flat] == 0])
        if len(unknown):
            self._classify(unknown)
        interp = self._cell[flat] == 1
        ex = rest[~interp]
        out[ex] = self._exact(kji[ex])
        it = rest[interp]
        if len(it):
            base = np.ravel_multi_index(tuple(q[it].T), tuple(self.n))
            t = r[it] / self.step
            w = [(1.0 - t[:, a], t[:, a]) for a in range(3)]
            stride = (int(self.n[1] * self.n[2]), int(self.n[2]), 1)
            acc = np.zeros((len(it), 3))
            for c in _CORNERS:
                acc += (w[0][c[0]] * w[1][c[1]] * w[2][c[2]])[:, None] * self._node[base + np.dot(c, stride)]
            out[it] = acc
            self.interpolated_points += len(it)
        return out


#: the 8 corners (k, j, i offsets) of a lattice cell and its 12 edges (corner index pairs)
_CORNERS = [(a, b, c) for a in (0, 1) for b in (0, 1) for c in (0, 1)]
_EDGES = [(i, j) for i in range(8) for j in range(i + 1, 8)
          if sum(x != y for x, y in zip(_CORNERS[i], _CORNERS[j])) == 1]


class _Evaluator:
    """Probabilities at grid nodes ``kji`` (crop-relative voxel indices) of one body: E where a
    node is farther than ``margin_mm`` outside the surface, else ``net.probabilities`` of its
    canonical point (through ``lattice``, a :class:`LatticeMap` of ``cmap`` on this crop, when
    given; ``cmap.to_canonical`` exactly otherwise)."""

    def __init__(self, net: Any, cmap: Any, code: NDArray | None, geometry: Geometry, start_kji: NDArray,
                 surface: NDArray, faces: NDArray, margin_mm: float, lattice: "LatticeMap | None" = None) -> None:
        from ..phantom.tissues import vertex_normals

        self.net, self.cmap, self.code, self.lattice = net, cmap, code, lattice
        self.geometry, self.start = geometry, np.asarray(start_kji, np.int64)
        self.tree = cKDTree(surface)
        self.surface = surface
        self.normals = vertex_normals(surface, faces)
        self.margin = float(margin_mm)
        self.evaluated = 0
        self.seconds_map = 0.0
        self.seconds_net = 0.0
        self.seconds_near = 0.0

    def __call__(self, kji: NDArray) -> NDArray[np.float32]:
        k = len(CLASSES)
        out = np.zeros((len(kji), k), np.float32)
        out[:, 0] = 1.0
        if not len(kji):
            return out
        t = time.perf_counter()
        world = _kji_to_world(self.geometry, kji + self.start)
        _, i = self.tree.query(world, workers=-1)
        sd = np.einsum("pc,pc->p", world - self.surface[i], self.normals[i])
        near = np.flatnonzero(sd <= self.margin)
        self.seconds_near += time.perf_counter() - t
        if len(near):
            t = time.perf_counter()
            if self.lattice is not None:
                x = self.lattice.to_canonical(kji[near])
            else:
                x = self.cmap.to_canonical(world[near])
            t1 = time.perf_counter()
            out[near] = self.net.probabilities(x, self.code)
            self.seconds_map += t1 - t
            self.seconds_net += time.perf_counter() - t1
            self.evaluated += int(len(near))
        return out


def _upsample(src: NDArray, dst: NDArray, rep: NDArray) -> None:
    """``dst[..., z, y, x] = src[..., z // rz, y // ry, x // rx]`` (``rep`` = (rz, ry, rx), 1 or
    2; the last three axes): ``src`` repeated along x, then one strided copy per (z, y)
    parity, every copy row-contiguous (numpy is slow at short inner loops and broadcasts)."""
    if src.ndim > 3:  # one channel at a time: the x-repeated copy stays small
        for c in range(src.shape[0]):
            _upsample(src[c], dst[c], rep)
        return
    rz, ry, rx = (int(x) for x in rep)
    nz, ny, nx = dst.shape[-3:]
    rows = np.repeat(src, rx, axis=-1)[..., :nx] if rx > 1 else src[..., :nx]
    for a in range(rz):
        for b in range(ry):
            dst[..., a::rz, b::ry, :] = rows[..., :len(range(a, nz, rz)), :len(range(b, ny, ry)), :]


def _refine_mask(lab: NDArray, rep: NDArray, size: tuple[int, int, int]) -> NDArray[np.bool_]:
    """Nodes of the finer level (``size``; ``rep`` 2 along the halved axes, 1 otherwise) to
    evaluate: those whose enclosing coarser nodes (1, 2, 4 or 8 of them: the node itself, the
    edge, face or cell it lies in) do not all have the same most likely class (``lab``, the
    coarse level's arg-max classes). The others take that class's coarse probabilities;
    nodes on coarse nodes are exact already."""
    out = np.zeros(size, bool)
    halved = [ax for ax in range(3) if rep[ax] > 1]
    for mask_bits in range(1, 2 ** len(halved)):
        odd = [ax for n, ax in enumerate(halved) if mask_bits >> n & 1]
        lo, hi = lab, lab
        for ax in odd:  # min / max over the pair (c, c + 1) along each odd axis
            a = [slice(None)] * 3
            b = [slice(None)] * 3
            a[ax], b[ax] = slice(0, -1), slice(1, None)
            lo = np.minimum(lo[tuple(a)], lo[tuple(b)])
            hi = np.maximum(hi[tuple(a)], hi[tuple(b)])
        disagree = lo != hi
        sl = tuple(slice(1 if ax in odd else 0, None, int(rep[ax])) for ax in range(3))
        tgt = out[sl]
        n = tuple(min(t, d) for t, d in zip(tgt.shape, disagree.shape))
        tgt[:n[0], :n[1], :n[2]] |= disagree[:n[0], :n[1], :n[2]]
    return out


def predict_tissues(net: TissueNet, fit: Any, geometry: Geometry, shape: tuple[int, int, int], *,
                    sex: str | None = None, coarse_mm: float = 8.0, margin_mm: float = 8.0,
                    lattice_mm: float | None = 8.0, lattice_tolerance_mm: float = 0.5,
                    meshes: bool = True, mesh_step: int = 1, threads: int | None = None, name: str = "HIT tissues",
                    progress: Progress | None = None, cancel: CancelToken | None = None) -> TissuePrediction:
    """HIT's tissues of the fitted body on the grid ``geometry`` / ``shape`` (nz, ny, nx)
    (module docstring). ``sex`` ``"F"``/``"M"`` for the shape code (default: from the fit);
    ``threads``: torch threads for the network; ``lattice_mm``: spacing of the
    :class:`LatticeMap` the canonical map is read from (the target grid's nodes at powers of
    two, at most this; 0 or None: the exact map at every point), ``lattice_tolerance_mm`` its
    check. ``info`` of the result: timings (s), evaluated points, levels, lattice counts."""
    from .train import canonical_map, shape_code

    progress = progress or no_progress()
    cancel = cancel or CancelToken()
    t0 = time.perf_counter()
    shape = tuple(int(s) for s in shape)
    if len(shape) != 3 or min(shape) < 1:
        raise InputError(f"the HIT target grid must be 3-D, got shape {shape}")
    spec = net.spec
    progress(0.0, "mapping the body to canonical space")
    cmap = canonical_map(fit, spec.canonical)
    code = shape_code(fit, sex, spec.code_names) if spec.use_shape else None
    t_map = time.perf_counter() - t0
    cancel.raise_if_cancelled()
    surf = _surface(fit)
    # crop: the body's box (both surfaces) plus the margin, in voxel indices [k, j, i]
    allv = np.concatenate([surf, np.asarray(fit.vertices, float)])
    corners = np.array([[x, y, z] for x in (allv[:, 0].min(), allv[:, 0].max()) for y in (allv[:, 1].min(), allv[:, 1].max())
                        for z in (allv[:, 2].min(), allv[:, 2].max())])
    ijk = geometry.world_to_index(corners)
    pad = margin_mm / np.asarray(geometry.spacing) + 1
    lo = np.clip(np.floor(ijk.min(0) - pad), 0, np.array(shape[::-1]) - 1).astype(int)[::-1]
    hi = np.clip(np.ceil(ijk.max(0) + pad) + 1, 1, np.array(shape[::-1])).astype(int)[::-1]
    crop = tuple(int(h - l) for l, h in zip(lo, hi))
    k = len(CLASSES)
    probs = np.zeros((k, *shape), np.float32)
    probs[0] = 1.0
    levels: list[dict[str, Any]] = []
    f = _factors(np.asarray(geometry.spacing), coarse_mm)[::-1].copy()  # (fz, fy, fx)
    lattice = None
    if lattice_mm and min(crop) > 0:
        step = _factors(np.asarray(geometry.spacing), lattice_mm)[::-1]
        lattice = LatticeMap(cmap, geometry, lo, crop, step, lattice_tolerance_mm)
    body_net = BodyNet(net, code) if isinstance(net, TissueNet) else net
    ev = _Evaluator(body_net, cmap, code, geometry, lo, surf, np.asarray(fit.faces, np.int64), margin_mm, lattice)
    labels = np.zeros(shape, np.uint8)
    if min(crop) > 0 and np.all(hi > lo):
        box = (slice(None), *(slice(int(a), int(b)) for a, b in zip(lo, hi)))
        with _threads(threads):
            nodes = [np.arange(0, c, fa) for c, fa in zip(crop, f)]
            grid = np.stack(np.meshgrid(*nodes, indexing="ij"), axis=-1).reshape(-1, 3)
            n_level = int(np.log2(f.max()))
            p = ev(grid).T.reshape(k, *(len(n) for n in nodes))
            if not n_level:  # the target grid is the coarse grid
                probs[box] = p
                p = probs[box]
            lab = p.argmax(0).astype(np.uint8)
            levels.append({"step": f.tolist(), "nodes": int(len(grid)), "evaluated": int(len(grid))})
            for li in range(n_level):
                cancel.raise_if_cancelled()
                progress(0.1 + 0.7 * (li + 1) / (n_level + 1), f"refining: level {li + 1} of {n_level}")
                nf = np.maximum(f // 2, 1)
                rep = f // nf  # 2 where halved, 1 otherwise
                new_nodes = [np.arange(0, c, fa) for c, fa in zip(crop, nf)]
                size = tuple(len(n) for n in new_nodes)
                um = _refine_mask(lab, rep, size)
                # every new node starts as the coarse node before it (index // rep); the last
                # level is written straight into the output array
                up = probs[box] if li == n_level - 1 else np.empty((k, *size), np.float32)
                lab_up = np.empty(size, np.uint8)
                _upsample(p, up, rep)
                _upsample(lab, lab_up, rep)
                # nodes that were coarse nodes are exact already
                um[tuple(slice(0, None, int(r)) for r in rep)] = False
                todo = np.argwhere(um)
                del um
                if len(todo):
                    pr = ev(todo * nf)
                    up[:, todo[:, 0], todo[:, 1], todo[:, 2]] = pr.T
                    lab_up[todo[:, 0], todo[:, 1], todo[:, 2]] = pr.argmax(1)
                p, lab, f = up, lab_up, nf
                levels.append({"step": f.tolist(), "nodes": int(np.prod(size)), "evaluated": int(len(todo))})
        labels[box[1:]] = lab
    cancel.raise_if_cancelled()
    t_grid = time.perf_counter() - t0
    lm = LabelMap(labels, geometry, LabelTable.named("tissues"), name=name,
                  provenance={"method": "hit", "model": spec.training.get("data", {}), "canonical": spec.canonical,
                              "use_shape": spec.use_shape})
    vols, fr = volumes_and_fractions(labels, float(np.prod(geometry.spacing)))
    out_meshes: dict[str, Mesh] = {}
    t1 = time.perf_counter()
    if meshes:
        progress(0.85, "tissue meshes")
        out_meshes = tissue_meshes(probs[:, lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]], geometry, lo, mesh_step,
                                    labels[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]])
    t_mesh = time.perf_counter() - t1
    info = {"seconds": time.perf_counter() - t0, "seconds_setup": t_map, "seconds_grid": t_grid - t_map,
            "seconds_meshes": t_mesh, "seconds_canonical": ev.seconds_map, "seconds_network": ev.seconds_net,
            "evaluated_points": ev.evaluated, "target_voxels": int(np.prod(shape)), "levels": levels,
            "spacing_mm": np.asarray(geometry.spacing).tolist(), "canonical": spec.canonical,
            "seconds_near": ev.seconds_near, "lattice_mm": float(lattice_mm or 0.0)}
    if lattice is not None:
        info["lattice"] = {"step": lattice.step.tolist(), "tolerance_mm": lattice.tolerance,
                           "exact_points": lattice.exact_points, "interpolated_points": lattice.interpolated_points,
                           "cells_interpolated": lattice.cells_interpolated, "cells_exact": lattice.cells_exact}
    progress(1.0, f"tissues predicted in {info['seconds']:.1f} s")
    return TissuePrediction(lm, probs, CLASSES, vols, fr, out_meshes, info)


def level_function(probs: NDArray, k: int, top_two: tuple[NDArray, NDArray] | None = None,
                   out: NDArray | None = None) -> NDArray[np.float32]:
    """HIT's per-class occupancy ``l_k = p_k / (p_k + max_{j != k} p_j)`` (> 0.5 where class
    ``k`` is the most likely) of a (K, ...) probability array. ``top_two``: the largest and
    second largest probability per voxel (:func:`_top_two`), when already known: then
    ``max_{j != k} p_j`` is the second where ``p_k`` is the largest, else the largest (the same
    numbers, without a pass over every class). ``out``: a float32 array of that shape to
    write into."""
    pk = probs[k]
    if top_two is None:
        others = np.delete(probs, k, axis=0).max(0).astype(np.float32)
    else:
        m1, m2 = top_two
        others = out if out is not None else np.empty(pk.shape, np.float32)
        np.copyto(others, m1)
        np.copyto(others, m2, where=pk >= m1)
    np.add(others, pk, out=others)
    np.maximum(others, 1e-12, out=others)
    res = out if out is not None else others
    return np.divide(pk, others, out=res)


def _top_two(probs: NDArray) -> tuple[NDArray, NDArray]:
    """Per voxel the largest and the second largest (equal to it on ties) of a (K, ...) array."""
    m1 = probs[0].copy()
    m2 = np.full_like(m1, -np.inf)
    tmp = np.empty_like(m1)
    for j in range(1, probs.shape[0]):
        np.minimum(m1, probs[j], out=tmp)
        np.maximum(m2, tmp, out=m2)
        np.maximum(m1, probs[j], out=m1)
    return m1, m2


def tissue_meshes(probs: NDArray, geometry: Geometry, start_kji: Any = (0, 0, 0), step: int = 1,
                  labels: NDArray | None = None) -> dict[str, Mesh]:
    """Per body class the marching-cubes surface ``l_k = 0.5`` (:func:`level_function`) of a
    (K, z, y, x) probability block whose voxel (0, 0, 0) is ``start_kji`` of ``geometry``,
    sub-sampled by ``step``; world LPS mm. Each class's ``l_k`` is built only on the box of
    its voxels (plus one), where its surface lies; ``labels``: the block's arg-max classes,
    when known (saves a pass)."""
    from ..surface import mask_surface

    lut = LabelTable.named("tissues")
    step = max(1, int(step))
    s = np.asarray(start_kji, float)
    p = probs[:, ::step, ::step, ::step]
    lab = np.asarray(labels)[::step, ::step, ::step] if labels is not None else p.argmax(0)
    boxes = {k: _box(lab == k) for k in range(1, len(CLASSES))}
    union = _union([b for b in boxes.values() if b is not None])
    out: dict[str, Mesh] = {}
    if union is None:
        return out
    m1, m2 = _top_two(p[(slice(None), *union)])
    buf = np.empty(m1.size, np.float32)
    for k, name in enumerate(CLASSES):
        box = boxes.get(k)
        if not k or box is None:
            continue
        rel = tuple(slice(b.start - u.start, b.stop - u.start) for b, u in zip(box, union))
        shape = tuple(b.stop - b.start for b in box)
        lk = level_function(p[(slice(None), *box)], k, (m1[rel], m2[rel]), buf[:int(np.prod(shape))].reshape(shape))
        if not (lk > 0.5).any():  # a class only tied for the most likely
            continue
        corner = s + step * np.array([b.start for b in box], float)
        origin = geometry.index_to_world(corner[::-1][None])[0]
        sub = Geometry(origin, np.asarray(geometry.spacing) * step, geometry.direction)
        entry = lut.by_value(k)
        out[name] = mask_surface(lk, sub, name=f"HIT {name}", color=entry.color if entry else (200, 200, 200),
                                 level=0.5)
    return out


def _union(boxes: list[tuple[slice, slice, slice]]) -> tuple[slice, slice, slice] | None:
    """The box around several boxes (None for none)."""
    if not boxes:
        return None
    return tuple(slice(min(b[a].start for b in boxes), max(b[a].stop for b in boxes)) for a in range(3))  # type: ignore


def _box(mask: NDArray[np.bool_]) -> tuple[slice, slice, slice] | None:
    """The bounding box of a 3-D mask grown by one voxel (None when empty)."""
    out = []
    for ax in range(3):
        idx = np.flatnonzero(mask.any(axis=tuple(a for a in range(3) if a != ax)))
        if not len(idx):
            return None
        out.append(slice(max(int(idx[0]) - 1, 0), min(int(idx[-1]) + 2, mask.shape[ax])))
    return tuple(out)  # type: ignore[return-value]


class _ChanceNet:
    """A chance baseline (:func:`engine.hit.train.chance_occupancy`) behind the network's
    ``probabilities(points, code)``."""

    def __init__(self, chance: Any) -> None:
        self.chance = chance

    def probabilities(self, points: NDArray, code: Any = None) -> NDArray[np.float32]:
        from .train import chance_probabilities

        return chance_probabilities(self.chance, points)


def chance_labels(chance: Any, fit: Any, geometry: Geometry, shape: tuple[int, int, int], canonical: str,
                  margin_mm: float = 8.0) -> NDArray[np.uint8]:
    """The chance baseline's most likely class at every voxel of a grid (E farther than
    ``margin_mm`` outside the body), through the same canonical map as the network."""
    from .train import canonical_map

    ev = _Evaluator(_ChanceNet(chance), canonical_map(fit, canonical), None, geometry, np.zeros(3, np.int64),
                    _surface(fit), np.asarray(fit.faces, np.int64), margin_mm)
    out = np.zeros(tuple(shape), np.uint8)
    kji = np.argwhere(np.ones(tuple(shape), bool))
    flat = out.reshape(-1)
    for s in range(0, len(kji), 500000):
        flat[s:s + 500000] = ev(kji[s:s + 500000]).argmax(1)
    return out


def predict_on_image(net: TissueNet, fit: Any, image: Image, **kwargs: Any) -> TissuePrediction:
    """:func:`predict_tissues` on the grid of ``image`` (an MRI volume)."""
    if image.is_2d:
        raise InputError(f"HIT predicts on a 3-D grid; {image.name!r} is 2-D")
    return predict_tissues(net, fit, image.geometry, image.shape, **kwargs)
