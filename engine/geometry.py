"""Image geometry in the one world frame: DICOM patient coordinates (LPS, millimetres).

Conventions (the same as ITK / SimpleITK):

* an image array has shape ``(nz, ny, nx)`` and is indexed ``array[k, j, i]``;
* ``spacing``, ``origin`` and the columns of ``direction`` are given in ``(i, j, k)`` order;
* ``world = origin + direction @ (spacing * [i, j, k])`` for a voxel centre ``(i, j, k)``.

World axes: +x towards the patient's Left, +y Posterior, +z Superior (LPS).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import InputError


def _vec3(v: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise InputError(f"{name} must be three finite numbers, got {v!r}")
    return a


@dataclass(frozen=True)
class Geometry:
    """Voxel grid placement: ``origin`` (mm, centre of voxel 0), ``spacing`` (mm), ``direction``."""

    origin: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    spacing: NDArray[np.float64] = field(default_factory=lambda: np.ones(3))
    direction: NDArray[np.float64] = field(default_factory=lambda: np.eye(3))

    def __post_init__(self) -> None:
        object.__setattr__(self, "origin", _vec3(self.origin, "origin"))
        sp = _vec3(self.spacing, "spacing")
        if np.any(sp <= 0):
            raise InputError(f"spacing must be positive, got {sp.tolist()}")
        object.__setattr__(self, "spacing", sp)
        d = np.asarray(self.direction, dtype=np.float64).reshape(3, 3)
        norms = np.linalg.norm(d, axis=0)
        if np.any(norms < 1e-6) or abs(np.linalg.det(d / norms)) < 1e-3:
            raise InputError(f"direction cosines are degenerate: {d.tolist()}")
        object.__setattr__(self, "direction", d / norms)

    # -- affine ---------------------------------------------------------------------------
    @property
    def affine(self) -> NDArray[np.float64]:
        """4x4 matrix mapping homogeneous ``(i, j, k, 1)`` to LPS mm."""
        a = np.eye(4)
        a[:3, :3] = self.direction * self.spacing[None, :]
        a[:3, 3] = self.origin
        return a

    @classmethod
    def from_affine(cls, affine: ArrayLike) -> "Geometry":
        """Geometry from a 4x4 ``(i, j, k) -> LPS mm`` affine."""
        a = np.asarray(affine, dtype=np.float64)
        m = a[:3, :3]
        spacing = np.linalg.norm(m, axis=0)
        return cls(origin=a[:3, 3], spacing=spacing, direction=m / spacing)

    def index_to_world(self, ijk: ArrayLike) -> NDArray[np.float64]:
        """Continuous voxel indices ``(..., 3)`` in ``(i, j, k)`` order to LPS mm."""
        p = np.asarray(ijk, dtype=np.float64)
        return p @ (self.direction * self.spacing[None, :]).T + self.origin

    def world_to_index(self, xyz: ArrayLike) -> NDArray[np.float64]:
        """LPS mm ``(..., 3)`` to continuous voxel indices in ``(i, j, k)`` order."""
        p = np.asarray(xyz, dtype=np.float64) - self.origin
        m = self.direction * self.spacing[None, :]
        return np.linalg.solve(m, p.reshape(-1, 3).T).T.reshape(p.shape)

    def isclose(self, other: "Geometry", tol: float = 1e-4) -> bool:
        """Same grid placement within ``tol`` (mm for origin/spacing, cosine for direction)."""
        return bool(
            np.allclose(self.origin, other.origin, atol=tol)
            and np.allclose(self.spacing, other.spacing, atol=tol)
            and np.allclose(self.direction, other.direction, atol=tol)
        )

    def to_dict(self) -> dict[str, list]:
        return {
            "origin": self.origin.tolist(),
            "spacing": self.spacing.tolist(),
            "direction": self.direction.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Geometry":
        return cls(origin=d["origin"], spacing=d["spacing"], direction=d["direction"])


def orientation_code(direction: ArrayLike) -> str:
    """Three-letter code of the patient direction each of the ``i, j, k`` axes points to,
    e.g. ``"LPS"`` for an identity direction, ``"LIP"`` for a coronal DXA image."""
    d = np.asarray(direction, dtype=np.float64)
    letters = (("R", "L"), ("A", "P"), ("I", "S"))
    out = []
    for c in range(3):
        ax = int(np.argmax(np.abs(d[:, c])))
        out.append(letters[ax][int(d[ax, c] > 0)])
    return "".join(out)


@dataclass(frozen=True)
class CanonicalView:
    """How to view an array ``[k, j, i]`` as an array ``[z, y, x]`` whose axes follow
    +S, +P, +L (the nearest LPS-aligned permutation and flips of the voxel axes).

    ``axes[a]`` is the array axis (0=k, 1=j, 2=i) that becomes canonical axis ``a``
    (0=z/S, 1=y/P, 2=x/L); ``flips[a]`` says whether it is reversed.
    """

    axes: tuple[int, int, int]
    flips: tuple[bool, bool, bool]

    def apply(self, array: NDArray) -> NDArray:
        """A view (no copy) of ``array`` in canonical ``[z, y, x]`` order."""
        v = np.transpose(array, tuple(self.axes) + tuple(range(3, np.ndim(array))))  # trailing: RGB
        sl = tuple(slice(None, None, -1) if f else slice(None) for f in self.flips)
        return v[sl]

    def canonical_to_ijk(self, zyx: ArrayLike, shape: tuple[int, int, int]) -> NDArray[np.float64]:
        """Canonical continuous index ``(z, y, x)`` to original ``(i, j, k)`` index.

        ``shape`` is the original array shape ``(nk, nj, ni)``.
        """
        zyx = np.asarray(zyx, dtype=np.float64)
        kji = np.empty(zyx.shape, dtype=np.float64)
        for a in range(3):
            src = self.axes[a]
            val = zyx[..., a]
            if self.flips[a]:
                val = shape[src] - 1 - val
            kji[..., src] = val
        return kji[..., ::-1]

    def ijk_to_canonical(self, ijk: ArrayLike, shape: tuple[int, int, int]) -> NDArray[np.float64]:
        """Original ``(i, j, k)`` index to canonical ``(z, y, x)`` index."""
        kji = np.asarray(ijk, dtype=np.float64)[..., ::-1]
        zyx = np.empty(kji.shape, dtype=np.float64)
        for a in range(3):
            src = self.axes[a]
            val = kji[..., src]
            if self.flips[a]:
                val = shape[src] - 1 - val
            zyx[..., a] = val
        return zyx

    def spacing(self, geometry: Geometry) -> NDArray[np.float64]:
        """Voxel spacing (mm) along canonical ``(z, y, x)``."""
        sp_kji = geometry.spacing[::-1]
        return np.array([sp_kji[self.axes[a]] for a in range(3)])


def canonical_view(geometry: Geometry) -> CanonicalView:
    """The permutation/flip that brings a grid nearest to S-P-L ``[z, y, x]`` order."""
    d = geometry.direction  # columns: i, j, k directions
    # world axis (0=x L,1=y P,2=z S) each voxel axis mostly points along
    used: set[int] = set()
    world_of_col = [-1, -1, -1]
    for c in np.argsort(-np.max(np.abs(d), axis=0)):
        order = np.argsort(-np.abs(d[:, c]))
        for w in order:
            if w not in used:
                world_of_col[c] = int(w)
                used.add(int(w))
                break
    axes = [0, 0, 0]
    flips = [False, False, False]
    for c in range(3):  # c: 0=i,1=j,2=k ; array axis = 2 - c
        w = world_of_col[c]
        canon = 2 - w  # world x -> canonical axis 2, z -> 0
        axes[canon] = 2 - c
        flips[canon] = bool(d[w, c] < 0)
    return CanonicalView(axes=tuple(axes), flips=tuple(flips))  # type: ignore[arg-type]
