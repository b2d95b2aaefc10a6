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
``mesh_step``.
"""
from __future__ import annotations

import contextlib
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage as ndi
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


class _Evaluator:
    """Probabilities at grid nodes ``kji`` (crop-relative voxel indices) of one body."""

    def __init__(self, net: TissueNet, cmap: Any, code: NDArray | None, geometry: Geometry, start_kji: NDArray,
                 surface: NDArray, faces: NDArray, margin_mm: float) -> None:
        from ..phantom.tissues import vertex_normals

        self.net, self.cmap, self.code = net, cmap, code
        self.geometry, self.start = geometry, np.asarray(start_kji, np.int64)
        self.tree = cKDTree(surface)
        self.surface = surface
        self.normals = vertex_normals(surface, faces)
        self.margin = float(margin_mm)
        self.evaluated = 0
        self.seconds_map = 0.0
        self.seconds_net = 0.0

    def __call__(self, kji: NDArray) -> NDArray[np.float32]:
        k = len(CLASSES)
        out = np.zeros((len(kji), k), np.float32)
        out[:, 0] = 1.0
        if not len(kji):
            return out
        world = self.geometry.index_to_world((kji + self.start)[:, ::-1].astype(np.float64))
        _, i = self.tree.query(world)
        sd = np.einsum("pc,pc->p", world - self.surface[i], self.normals[i])
        near = sd <= self.margin
        if near.any():
            t = time.perf_counter()
            x = self.cmap.to_canonical(world[near])
            t1 = time.perf_counter()
            out[near] = self.net.probabilities(x, self.code)
            self.seconds_map += t1 - t
            self.seconds_net += time.perf_counter() - t1
            self.evaluated += int(near.sum())
        return out


def _refine_mask(p: NDArray, rep: NDArray, size: tuple[int, int, int]) -> NDArray[np.bool_]:
    """Nodes of the finer level (``size``; ``rep`` 2 along the halved axes, 1 otherwise) to
    evaluate: those whose enclosing coarser nodes (1, 2, 4 or 8 of them: the node itself, the
    edge, face or cell it lies in) do not all have the same most likely class. The others
    take that class's coarse probabilities; nodes on coarse nodes are exact already."""
    lab = p.argmax(0).astype(np.int8)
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
                    meshes: bool = True, mesh_step: int = 1, threads: int | None = None, name: str = "HIT tissues",
                    progress: Progress | None = None, cancel: CancelToken | None = None) -> TissuePrediction:
    """HIT's tissues of the fitted body on the grid ``geometry`` / ``shape`` (nz, ny, nx)
    (module docstring). ``sex`` ``"F"``/``"M"`` for the shape code (default: from the fit);
    ``threads``: torch threads for the network. ``info`` of the result: timings (s),
    evaluated points, levels."""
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
    ev = _Evaluator(net, cmap, code, geometry, lo, surf, np.asarray(fit.faces, np.int64), margin_mm)
    if min(crop) > 0 and np.all(hi > lo):
        f = _factors(np.asarray(geometry.spacing), coarse_mm)[::-1].copy()  # (fz, fy, fx)
        with _threads(threads):
            nodes = [np.arange(0, c, fa) for c, fa in zip(crop, f)]
            grid = np.stack(np.meshgrid(*nodes, indexing="ij"), axis=-1).reshape(-1, 3)
            p = ev(grid).T.reshape(k, *(len(n) for n in nodes))
            levels.append({"step": f.tolist(), "nodes": int(len(grid)), "evaluated": int(len(grid))})
            n_level = int(np.log2(f.max()))
            for li in range(n_level):
                cancel.raise_if_cancelled()
                progress(0.1 + 0.7 * (li + 1) / (n_level + 1), f"refining: level {li + 1} of {n_level}")
                nf = np.maximum(f // 2, 1)
                rep = f // nf  # 2 where halved, 1 otherwise
                new_nodes = [np.arange(0, c, fa) for c, fa in zip(crop, nf)]
                size = tuple(len(n) for n in new_nodes)
                um = _refine_mask(p, rep, size)
                up = p
                for ax in range(3):
                    if rep[ax] > 1:
                        up = np.repeat(up, rep[ax], axis=ax + 1)
                up = up[:, :size[0], :size[1], :size[2]]
                # nodes that were coarse nodes are exact already
                exact = np.zeros(size, bool)
                exact[tuple(slice(0, None, int(r)) for r in rep)] = True
                todo = np.argwhere(um & ~exact)
                if len(todo):
                    kji = todo * nf
                    up[:, todo[:, 0], todo[:, 1], todo[:, 2]] = ev(kji).T
                p, f = np.ascontiguousarray(up), nf
                levels.append({"step": f.tolist(), "nodes": int(np.prod(size)), "evaluated": int(len(todo))})
        probs[:, lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = p
    cancel.raise_if_cancelled()
    t_grid = time.perf_counter() - t0
    labels = probs.argmax(0).astype(np.uint8)
    lm = LabelMap(labels, geometry, LabelTable.named("tissues"), name=name,
                  provenance={"method": "hit", "model": spec.training.get("data", {}), "canonical": spec.canonical,
                              "use_shape": spec.use_shape})
    vols, fr = volumes_and_fractions(labels, float(np.prod(geometry.spacing)))
    out_meshes: dict[str, Mesh] = {}
    t1 = time.perf_counter()
    if meshes:
        progress(0.85, "tissue meshes")
        out_meshes = tissue_meshes(probs[:, lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]], geometry, lo, mesh_step)
    t_mesh = time.perf_counter() - t1
    info = {"seconds": time.perf_counter() - t0, "seconds_setup": t_map, "seconds_grid": t_grid - t_map,
            "seconds_meshes": t_mesh, "seconds_canonical": ev.seconds_map, "seconds_network": ev.seconds_net,
            "evaluated_points": ev.evaluated, "target_voxels": int(np.prod(shape)), "levels": levels,
            "spacing_mm": np.asarray(geometry.spacing).tolist(), "canonical": spec.canonical}
    progress(1.0, f"tissues predicted in {info['seconds']:.1f} s")
    return TissuePrediction(lm, probs, CLASSES, vols, fr, out_meshes, info)


def level_function(probs: NDArray, k: int) -> NDArray[np.float32]:
    """HIT's per-class occupancy ``l_k = p_k / (p_k + max_{j != k} p_j)`` (> 0.5 where class
    ``k`` is the most likely) of a (K, ...) probability array."""
    others = np.delete(probs, k, axis=0).max(0)
    return (probs[k] / np.maximum(probs[k] + others, 1e-12)).astype(np.float32)


def tissue_meshes(probs: NDArray, geometry: Geometry, start_kji: Any = (0, 0, 0), step: int = 1) -> dict[str, Mesh]:
    """Per body class the marching-cubes surface ``l_k = 0.5`` (:func:`level_function`) of a
    (K, z, y, x) probability block whose voxel (0, 0, 0) is ``start_kji`` of ``geometry``,
    sub-sampled by ``step``; world LPS mm."""
    from ..surface import mask_surface

    lut = LabelTable.named("tissues")
    step = max(1, int(step))
    s = np.asarray(start_kji, float)
    origin = geometry.index_to_world(s[::-1][None])[0]
    sub = Geometry(origin, np.asarray(geometry.spacing) * step, geometry.direction)
    out: dict[str, Mesh] = {}
    for k, name in enumerate(CLASSES):
        if not k:
            continue
        lk = level_function(probs[:, ::step, ::step, ::step], k)
        if not (lk > 0.5).any():
            continue
        lab = lut.by_value(k)
        out[name] = mask_surface(lk, sub, name=f"HIT {name}", color=lab.color if lab else (200, 200, 200), level=0.5)
    return out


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
