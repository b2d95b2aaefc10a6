"""The demo study: an analytic whole-body MRI + DXA phantom with ground truth.

A supine subject is built from signed-distance primitives in LPS mm (x Left, y Posterior,
z Superior; soles at z = 0, the table plane at y = ``TABLE_Y``): an elliptic trunk whose
cross-section follows a height profile, head, neck, shoulders, arms at the sides with the
hands palm down beside the thighs, legs and feet, combined with a smooth union and
flattened where the body lies on the table. Inside the body surface (depth ``d``):

* skin: ``0 > d > -SKIN_MM``;
* subcutaneous fat (SAT): down to ``-(SKIN_MM + t)``, ``t`` a smooth regional thickness
  (abdomen, hips, buttocks, thighs, ...) scaled by the subject's fat factor;
* lean tissue (LT) inside, holding the bones (femur, tibia, fibula, patella, humerus, radius,
  ulna, hand and foot bones, vertebrae with spinous processes, ribs, sternum, clavicles,
  scapulae, a pelvis-like bowl, sacrum, skull) each with a cortical shell and marrow, two
  lungs (empty) in the thorax, a brain, and visceral fat (IMVAT: blobs of a smooth random
  field) in the abdominal cavity.

Everything is computed on a fine 3 x 3 x 3 mm grid, slab by slab, as partial-volume
*fractions* of each material from the distance functions (a linear ramp one voxel wide);
the MRI voxels (3 x 3 x 6 mm) average two fine sub-slices, so partial volume is right along
all axes. The MRI is T1-like (fat ~900, marrow ~700, skin ~500, muscle ~350, cortical bone
~60, lungs and air ~10), times a smooth multiplicative bias field, with Rician noise, as
int16. The tissue truth is the material with the largest fraction in each MRI voxel
(``LabelTable.named("tissues")``: BT=1, LT=2, SAT=3, IMVAT=4, Skin=5, 0 = E).

DXA (simulated dual energy): the fine grid gives per pixel (3 x 3 mm, columns +L, rows
inferior) the areal densities of soft tissue and bone mineral (g/cm^2) along A-P; their
low/high-energy Beer-Lambert attenuations (approximate mass attenuation coefficients at
40 and 70 keV, ``MU_SOFT`` / ``MU_MINERAL``) are turned into photon counts with Poisson
(Gaussian-approximated) noise, and the two log-attenuations are decomposed back into the
two materials. So ``dxa.soft`` is the measured soft-tissue areal density and ``dxa.bone``
the bone mineral areal density (g/cm^2), both float32, on the grid of
:func:`engine.dxa.coronal_geometry` aligned with the MRI volume in x and z. Sex, height
(the phantom's stature) and weight (its mass from the tissue densities) are set.

Everything is deterministic given ``seed``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from .dxa import DxaScan, coronal_geometry
from .errors import InputError, ModelError
from .geometry import Geometry
from .image import Image
from .jobs import CancelToken, Progress, no_progress
from .labels import LabelMap, LabelTable
from .mesh import Mesh
from .phantom.render_dxa import (DXA_PHOTONS, MINERAL_DENSITY, MU_MINERAL, MU_SOFT,  # noqa: F401
                                SOFT_DENSITY, dual_energy)
from .phantom.render_mri import NOISE_SIGMA, T1, bias_field, rician, t1_signal, to_int16  # noqa: F401
from .study import Study

# -- grid and physics constants ---------------------------------------------------------------
SHAPE = (310, 112, 200)  #: MRI array shape (nz, ny, nx)
SPACING = (3.0, 3.0, 6.0)  #: MRI voxel size (i, j, k) = (x, y, z) mm
ORIGIN = (-298.5, -165.0, -30.0)  #: centre of MRI voxel 0 (LPS mm)
FINE_MM = 3.0  #: the fine grid (and DXA pixel) size
TABLE_Y = 125.0  #: the table plane (y, mm): the subject lies on it (posterior side)
SKIN_MM = 2.0

# the scanner physics (T1, NOISE_SIGMA, SOFT_DENSITY, MINERAL_DENSITY, MU_SOFT, MU_MINERAL,
# DXA_PHOTONS) is shared with the anatomical phantoms: engine.phantom.render_mri / render_dxa

_BIG = np.float32(1.0e4)
_CLASSES = ("E", "BT", "LT", "SAT", "IMVAT", "Skin")  # index = label value


# -- signed-distance primitives (float32, broadcasting x (1,1,nx), y (1,ny,1), z (nz,1,1)) -----
class _Prim:
    lo: NDArray[np.float64]
    hi: NDArray[np.float64]

    def sdf(self, x: NDArray, y: NDArray, z: NDArray) -> NDArray:  # pragma: no cover
        raise NotImplementedError


class _Capsule(_Prim):
    """Segment a-b with a radius varying linearly from ``ra`` to ``rb`` (approximate SDF)."""

    def __init__(self, a: Sequence[float], b: Sequence[float], ra: float, rb: float | None = None):
        self.a = [float(v) for v in a]
        self.ab = [float(bv - av) for av, bv in zip(a, b)]
        self.ra, self.rb = float(ra), float(ra if rb is None else rb)
        self.l2 = max(sum(v * v for v in self.ab), 1e-9)
        r = max(self.ra, self.rb)
        pts = np.array([a, b], dtype=np.float64)
        self.lo, self.hi = pts.min(0) - r, pts.max(0) + r

    def sdf(self, x, y, z):
        px, py, pz = x - self.a[0], y - self.a[1], z - self.a[2]
        bx, by, bz = self.ab
        t = np.clip((px * bx + py * by + pz * bz) * (1.0 / self.l2), 0.0, 1.0)
        qx, qy, qz = px - t * bx, py - t * by, pz - t * bz
        return np.sqrt(qx * qx + qy * qy + qz * qz) - (self.ra + t * (self.rb - self.ra))


def _rotation(axis: Sequence[float]) -> NDArray[np.float64]:
    """A rotation whose local y axis is ``axis`` (local x stays as horizontal as possible)."""
    u = np.asarray(axis, dtype=np.float64)
    u = u / np.linalg.norm(u)
    ref = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    xl = ref - u * (ref @ u)
    xl /= np.linalg.norm(xl)
    zl = np.cross(xl, u)
    return np.stack([xl, u, zl], axis=1)  # columns: local x, y, z in world


class _Ellipsoid(_Prim):
    """Ellipsoid with semi-axes ``r`` along the columns of ``rot`` (approximate SDF)."""

    def __init__(self, c: Sequence[float], r: Sequence[float], rot: NDArray | None = None):
        self.c = [float(v) for v in c]
        self.r = [float(v) for v in r]
        self.rot = None if rot is None else np.asarray(rot, dtype=np.float64)
        if self.rot is None:
            ext = np.asarray(self.r)
        else:
            ext = np.sqrt(((self.rot * np.asarray(self.r)[None, :]) ** 2).sum(1))
        self.lo, self.hi = np.asarray(c) - ext, np.asarray(c) + ext

    def local(self, x, y, z):
        px, py, pz = x - self.c[0], y - self.c[1], z - self.c[2]
        if self.rot is None:
            return px, py, pz
        R = self.rot
        return (px * float(R[0, 0]) + py * float(R[1, 0]) + pz * float(R[2, 0]),
                px * float(R[0, 1]) + py * float(R[1, 1]) + pz * float(R[2, 1]),
                px * float(R[0, 2]) + py * float(R[1, 2]) + pz * float(R[2, 2]))

    def sdf(self, x, y, z):
        qx, qy, qz = self.local(x, y, z)
        rx, ry, rz = self.r
        return _ell_sdf(qx, qy, qz, rx, ry, rz, min(self.r))


def _ell_sdf(qx, qy, qz, rx, ry, rz, rmin):
    ux, uy, uz = qx * (1.0 / rx), qy * (1.0 / ry), qz * (1.0 / rz)
    k0 = np.sqrt(ux * ux + uy * uy + uz * uz)
    vx, vy, vz = ux * (1.0 / rx), uy * (1.0 / ry), uz * (1.0 / rz)
    k1 = np.sqrt(vx * vx + vy * vy + vz * vz)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = k0 * (k0 - 1.0) / k1
    return np.where(k0 > 1e-6, d, np.float32(-rmin))


class _Shell(_Prim):
    """A shell of ``thickness`` centred ``inset`` mm inside an ellipsoid, cut by half-spaces.

    ``cuts``: functions ``(x, y, z) -> sdf`` of regions removed from the shell.
    """

    def __init__(self, ell: _Ellipsoid, inset: float, thickness: float,
                 cuts: Sequence[Callable] = ()):
        self.ell, self.inset, self.half = ell, float(inset), float(thickness) / 2
        self.cuts = list(cuts)
        self.lo, self.hi = ell.lo, ell.hi

    def sdf(self, x, y, z):
        d = np.abs(self.ell.sdf(x, y, z) + self.inset) - self.half
        for cut in self.cuts:
            d = np.maximum(d, -cut(x, y, z))
        return d


class _Trunk(_Prim):
    """Elliptic cylinder along z with a height profile, capped with rounded edges."""

    def __init__(self, zk, ax, ay, cy, z0: float, z1: float, round_mm: float):
        self.zk, self.ax, self.ay, self.cy = (np.asarray(v, dtype=np.float64) for v in (zk, ax, ay, cy))
        self.z0, self.z1, self.r = float(z0), float(z1), float(round_mm)
        self.lo = np.array([-self.ax.max(), (self.cy - self.ay).min(), z0])
        self.hi = np.array([self.ax.max(), (self.cy + self.ay).max(), z1])

    def profile(self, z: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        zf = np.asarray(z, dtype=np.float64)
        return tuple(np.interp(zf, self.zk, v).astype(np.float32) for v in (self.ax, self.ay, self.cy))

    def sdf(self, x, y, z):
        ax, ay, cy = self.profile(z)
        ux, uy = x / ax, (y - cy) / ay
        k0 = np.sqrt(ux * ux + uy * uy)
        vx, vy = ux / ax, uy / ay
        k1 = np.sqrt(vx * vx + vy * vy)
        with np.errstate(invalid="ignore", divide="ignore"):
            d2 = np.where(k0 > 1e-6, k0 * (k0 - 1.0) / k1, -np.minimum(ax, ay))
        dz = np.maximum(self.z0 - z, z - self.z1)
        wa, wb = d2 + self.r, dz + self.r
        out = np.minimum(np.maximum(wa, wb), 0.0) + np.sqrt(np.maximum(wa, 0.0) ** 2 + np.maximum(wb, 0.0) ** 2)
        return out - self.r


class _Rib(_Prim):
    """Half a rib ring: an elliptic curve in a plane tilted down anteriorly, tube radius ``r``."""

    def __init__(self, side: int, z_back: float, cy: float, ax: float, ay: float, r: float,
                 slope: float, floating: bool):
        self.side, self.zb, self.cy, self.ax, self.ay, self.r = side, z_back, cy, ax, ay, r
        self.slope, self.floating = slope, floating
        self.yb = cy + ay
        z_front = z_back - slope * 2 * ay
        xs = sorted([0.0, side * (ax + r)])
        self.lo = np.array([xs[0] - r, cy - ay - r, z_front - r - 5])
        self.hi = np.array([xs[1] + r, cy + ay + r, z_back + r + 5])

    def sdf(self, x, y, z):
        ux, uy = x / self.ax, (y - self.cy) / self.ay
        k0 = np.sqrt(ux * ux + uy * uy)
        k1 = np.sqrt((ux / self.ax) ** 2 + (uy / self.ay) ** 2)
        with np.errstate(invalid="ignore", divide="ignore"):
            d2 = np.where(k0 > 1e-6, k0 * (k0 - 1.0) / k1, -min(self.ax, self.ay))
        inv = 1.0 / math.sqrt(1.0 + self.slope ** 2)
        dp = (z - (self.zb + self.slope * (y - self.yb))) * inv
        d = np.sqrt(d2 * d2 + dp * dp) - self.r
        d = np.maximum(d, -(self.side * x))  # this side only
        # no bone in front of the sternum gap; floating ribs stop half way
        d = np.maximum(d, np.minimum(28.0 - np.abs(x), self.cy - y))
        if self.floating:
            d = np.maximum(d, (self.cy - 0.1 * self.ay) - y)
        return d


class _Clipped(_Prim):
    """``prim`` cut to the slab ``zmin <= z <= zmax`` (either side may be open)."""

    def __init__(self, prim: _Prim, zmin: float | None = None, zmax: float | None = None):
        self.prim, self.zmin, self.zmax = prim, zmin, zmax
        self.lo, self.hi = prim.lo.copy(), prim.hi.copy()
        if zmin is not None:
            self.lo[2] = max(self.lo[2], zmin)
        if zmax is not None:
            self.hi[2] = min(self.hi[2], zmax)

    def sdf(self, x, y, z):
        d = self.prim.sdf(x, y, z)
        if self.zmin is not None:
            d = np.maximum(d, self.zmin - z)
        if self.zmax is not None:
            d = np.maximum(d, z - self.zmax)
        return d


# -- the subject ------------------------------------------------------------------------------
@dataclass(frozen=True)
class DemoSubject:
    """Parameters drawn from the seed: sex, stature (mm), fat factors, build."""

    seed: int
    sex: str
    height_mm: float
    fat: float  #: subcutaneous fat factor (1 = average)
    visceral: float  #: visceral fat factor
    build: float  #: width factor
    fat_jitter: tuple[float, ...] = field(default=(1.0,) * 9)

    def to_dict(self) -> dict[str, Any]:
        return {"seed": self.seed, "sex": self.sex, "height_mm": round(self.height_mm, 2),
                "fat": round(self.fat, 4), "visceral": round(self.visceral, 4),
                "build": round(self.build, 4)}


def _seed_sequences(seed: int) -> list[np.random.SeedSequence]:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"the demo seed must be a non-negative integer, got {seed!r}")
    return np.random.SeedSequence([int(seed), 0x1475]).spawn(4)


def demo_subject(seed: int = 0) -> DemoSubject:
    """The subject parameters the demo uses for ``seed``."""
    rng = np.random.default_rng(_seed_sequences(seed)[0])
    sex = "F" if rng.random() < 0.5 else "M"
    height = float(np.clip(rng.normal(1635.0, 45.0), 1520.0, 1760.0) if sex == "F"
                   else np.clip(rng.normal(1750.0, 50.0), 1620.0, 1800.0))
    fat = float(np.clip(rng.normal(1.0, 0.18), 0.65, 1.45))
    visceral = float(np.clip(rng.normal(1.0, 0.25), 0.5, 1.6))
    build = float(np.clip(rng.normal(1.0, 0.035), 0.92, 1.08))
    jitter = tuple(float(v) for v in rng.uniform(0.8, 1.2, size=9))
    return DemoSubject(int(seed), sex, height, fat, visceral, build, jitter)


@dataclass
class _Anatomy:
    body: list[tuple[_Prim, float]]
    bones: list[tuple[_Prim, float]]
    lungs: list[_Prim]
    brain: _Prim
    cavity: _Ellipsoid
    fat_bumps: list[tuple[float, tuple[float, float, float], tuple[float, float, float]]]
    fat_base: float


def _anatomy(s: DemoSubject) -> _Anatomy:
    """Primitives of the body, the bones, lungs, brain, visceral cavity and fat map (mm)."""
    H = s.height_mm
    F = s.sex == "F"
    sh = H / 1700.0  # length scale
    sw = sh * s.build  # width scale
    g = 1.07 + 0.18 * (s.fat - 1.0)  # girth (fat people are bigger)
    sb = sh * (0.92 if F else 1.0)  # bone size
    yt = TABLE_Y

    # trunk profile (fractions of stature; semi-axes mm for a 1.70 m subject)
    zk = np.array([0.465, 0.50, 0.535, 0.575, 0.615, 0.66, 0.71, 0.755, 0.79, 0.815]) * H
    if F:
        ax = np.array([160, 182, 178, 150, 135, 140, 148, 152, 138, 110.0])
        ay = np.array([105, 115, 110, 98, 92, 98, 110, 108, 95, 75.0])
    else:
        ax = np.array([150, 170, 168, 152, 145, 152, 162, 168, 152, 120.0])
        ay = np.array([100, 110, 108, 100, 98, 104, 112, 112, 100, 80.0])
    ax, ay = ax * sw * g, ay * sw * g
    cy = yt + 6.0 - ay  # the back rests on (and is pressed 6 mm into) the table
    trunk = _Trunk(zk, ax, ay, cy, zk[0], zk[-1], round_mm=40.0 * sw)
    tax = lambda z: float(np.interp(z, zk, ax))  # noqa: E731
    tay = lambda z: float(np.interp(z, zk, ay))  # noqa: E731
    tcy = lambda z: float(np.interp(z, zk, cy))  # noqa: E731

    # head and neck
    shd = sh ** 0.4
    hr = np.array([72.0, 96.0, 112.0]) * shd
    head_c = (0.0, yt - hr[1] + 4.0, H - hr[2])
    head = _Ellipsoid(head_c, hr)
    neck_r = (46.0 if F else 53.0) * sw * g
    neck_y = 35.0
    neck = _Capsule((0, neck_y + 5, 0.79 * H), (0, neck_y, H - 185 * shd), neck_r)

    # shoulders and arms (side +1 = left, x > 0)
    x_sh = (166.0 if F else 184.0) * sw
    z_sh, z_el, z_wr = 0.805 * H, 0.625 * H, 0.485 * H
    ua = (np.array([42.0, 33.0]) if F else np.array([46.0, 36.0])) * sw * g
    fa = (np.array([34.0, 23.0]) if F else np.array([38.0, 26.0])) * sw * g
    hand_r = (np.array([38.0, 13.0, 82.0]) if F else np.array([42.0, 15.0, 90.0])) * np.array([sw, sw, sh])
    # legs
    x_hip = (95.0 if F else 90.0) * sw
    x_kn = (80.0 if F else 85.0) * sw
    x_an = x_kn
    y_hip, y_kn, y_an = (45.0 if F else 40.0), yt - 58.0, yt - 55.0
    th = (np.array([90.0, 52.0]) if F else np.array([86.0, 52.0])) * sw * g
    calf_r = (53.0 if F else 57.0) * sw * g
    ank_r = (28.0 if F else 30.0) * sw
    foot_r = (np.array([40.0, 115.0, 32.0]) if F else np.array([45.0, 125.0, 35.0])) * np.array([sw, sh, sw])
    foot_rot = _rotation((0.0, -1.0, -0.25))  # toes anterior, a little plantar flexion
    foot_ext_z = float(np.sqrt(((foot_rot * foot_r[None, :]) ** 2).sum(1))[2])
    # the sole touches z = 0; the ankle joint sits above the heel
    z_hip, z_kn, z_an = 0.525 * H, 0.285 * H, foot_ext_z + 45.0 * sh

    body: list[tuple[_Prim, float]] = [(trunk, 0.0), (neck, 25.0), (head, 20.0),
                                       (_Capsule((-(x_sh - 40 * sw), 55, 0.795 * H),
                                                 (x_sh - 40 * sw, 55, 0.795 * H), 48.0 * sw * g), 20.0)]
    bones: list[tuple[_Prim, float]] = []
    for side in (-1, 1):
        sx = float(side)
        shoulder = (sx * x_sh, 50.0, z_sh)
        elbow = (sx * (x_sh + 22 * sw), yt - 38.0, z_el)
        wrist = (sx * (x_sh + 30 * sw), yt - 27.0, z_wr)
        body += [
            (_Ellipsoid((sx * (x_sh + 8 * sw), 50.0, z_sh - 35 * sh), np.array([45.0, 52.0, 85.0]) * sw * g), 15.0),
            (_Capsule(shoulder, elbow, ua[0], ua[1]), 10.0),
            (_Capsule(elbow, wrist, fa[0], fa[1]), 8.0),
            (_Ellipsoid((sx * (x_sh + 35 * sw), yt - hand_r[1], z_wr - 0.95 * hand_r[2]), hand_r), 10.0),
        ]
        hip = (sx * x_hip, y_hip, z_hip)
        knee = (sx * x_kn, y_kn, z_kn)
        calf = (sx * x_kn, yt - 53.0, 0.20 * H)
        ankle = (sx * x_an, y_an, z_an)
        foot_c = np.array([sx * x_an, y_an - 50.0 * sh, foot_ext_z])
        body += [
            (_Capsule(hip, knee, th[0], th[1]), 30.0),
            (_Capsule(knee, calf, th[1], calf_r), 15.0),
            (_Capsule(calf, ankle, calf_r, ank_r), 10.0),
            (_Ellipsoid(foot_c, foot_r, foot_rot), 15.0),
        ]
        # bones of the limbs
        bones += [
            # femur: head, neck, shaft, condyles; patella
            (_Ellipsoid(hip, np.full(3, 24.0 * sb)), 0.0),
            (_Capsule(hip, (sx * (x_hip + 45 * sb), y_hip + 3, z_hip - 30 * sb), 15.0 * sb), 6.0),
            (_Capsule((sx * (x_hip + 42 * sb), y_hip + 5, z_hip - 45 * sb),
                      (sx * x_kn, y_kn - 4, z_kn + 45 * sb), 14.0 * sb, 13.0 * sb), 8.0),
            (_Ellipsoid((sx * x_kn, y_kn + 2, z_kn + 15 * sb), np.array([40.0, 30.0, 24.0]) * sb), 8.0),
            (_Ellipsoid((sx * x_kn, y_kn - 34 * sb, z_kn + 28 * sb), np.array([21.0, 9.0, 23.0]) * sb), 0.0),
            # tibia: plateau, shaft, distal end; fibula
            (_Ellipsoid((sx * x_kn, y_kn, z_kn - 16 * sb), np.array([37.0, 28.0, 15.0]) * sb), 0.0),
            (_Capsule((sx * x_kn, y_kn - 6, z_kn - 25 * sb), (sx * x_an, y_an - 6, z_an + 30 * sb),
                      14.0 * sb, 11.0 * sb), 8.0),
            (_Ellipsoid((sx * (x_an - 5 * sb), y_an - 4, z_an + 18 * sb), np.array([22.0, 20.0, 15.0]) * sb), 6.0),
            (_Capsule((sx * (x_kn + 30 * sb), y_kn + 12, z_kn - 30 * sb),
                      (sx * (x_an + 18 * sb), y_an + 6, z_an + 8 * sb), 6.0 * sb), 0.0),
            # foot: talus + calcaneus, metatarsals
            (_Ellipsoid((sx * x_an, y_an + 20 * sb, z_an - 38 * sb), np.array([22.0, 42.0, 20.0]) * sb, foot_rot), 6.0),
            (_Ellipsoid(foot_c + foot_rot @ np.array([0.0, 45.0 * sh, 0.0]),
                        np.array([30.0, 55.0, 8.0]) * sb, foot_rot), 6.0),
            # humerus: head, shaft, condyles; ulna, radius; hand
            (_Ellipsoid(shoulder, np.full(3, 22.0 * sb)), 0.0),
            (_Capsule(shoulder, (elbow[0], elbow[1] - 2, z_el + 28 * sb), 11.0 * sb, 10.0 * sb), 6.0),
            (_Ellipsoid((elbow[0], elbow[1], z_el + 8 * sb), np.array([30.0, 16.0, 14.0]) * sb), 6.0),
            (_Capsule((elbow[0] - sx * 10 * sb, elbow[1] + 5, z_el - 5 * sb),
                      (wrist[0] + sx * 12 * sb, wrist[1], z_wr + 8 * sb), 7.0 * sb, 6.0 * sb), 3.0),
            (_Capsule((elbow[0] + sx * 12 * sb, elbow[1] - 4, z_el - 12 * sb),
                      (wrist[0] - sx * 12 * sb, wrist[1] - 4, z_wr + 8 * sb), 6.0 * sb, 8.0 * sb), 3.0),
            (_Ellipsoid((sx * (x_sh + 35 * sw), yt - hand_r[1] - 2, z_wr - 55 * sh),
                        np.array([26.0, 6.5, 45.0]) * sb), 0.0),
        ]

    # trunk bones: spine (vertebral bodies + spinous processes), sacrum, pelvis, ribs, sternum,
    # clavicles, scapulae; skull
    z_bot, z_top = 0.575 * H, H - 190.0 * shd
    kinds = ["L"] * 5 + ["T"] * 12 + ["C"] * 7  # bottom (L5) to top (C1)
    unit = {"L": 36.0, "T": 24.0, "C": 16.0}
    heights = np.array([unit[k] for k in kinds])
    heights *= (z_top - z_bot) / heights.sum()
    zc_v = z_bot + np.cumsum(heights) - heights / 2
    t_levels: list[float] = []
    for n, (kind, hgt, zc) in enumerate(zip(kinds, heights, zc_v)):
        if kind == "L":
            R, y_v, sp_len, sp_r, drop = 24.0 * sb, tcy(zc) + 0.30 * tay(zc), 30.0 * sb, 7.0 * sb, 5.0
        elif kind == "T":
            i = n - 5  # T1 = 11 ... T12 = 0 from the bottom
            R = (20.0 - 6.0 * (i / 11.0)) * sb
            y_v, sp_len, sp_r, drop = tcy(zc) + 0.45 * tay(zc), 26.0 * sb, 5.5 * sb, 16.0
            t_levels.append(zc)
        else:
            R, y_v, sp_len, sp_r, drop = 11.0 * sb, neck_y + 6.0, 22.0 * sb, 5.0 * sb, 5.0
        bones.append((_Ellipsoid((0.0, y_v, zc), (R, 0.8 * R, 0.40 * hgt)), 0.0))
        y0 = y_v + 0.8 * R
        bones.append((_Capsule((0.0, y0 - 3, zc), (0.0, y0 + sp_len, zc - drop), sp_r), 2.0))
    t_levels = t_levels[::-1]  # T1 first
    z_s = z_hip + 0.03 * H
    bones.append((_Ellipsoid((0.0, tcy(z_s) + 0.50 * tay(z_s), z_s), np.array([45.0, 17.0, 60.0]) * sb), 4.0))
    # pelvis: a bowl (ellipsoid shell) open anteriorly above the hips and at the floor
    pcy = float(y_hip)
    pell = _Ellipsoid((0.0, pcy, z_hip + 40.0 * sb), (x_hip + 48.0 * sb, 62.0 * sb, 80.0 * sb))
    zh = float(z_hip)

    def _front_open(x, y, z):  # the bowl is open in front above the hip joints
        return np.maximum(y - (pcy - 25.0), (zh + 10.0) - z)

    def _floor_hole(x, y, z):  # ... and at the pelvic floor
        ux, uy = x / (55.0 * sb), (y - pcy - 10.0) / (30.0 * sb)
        return np.maximum((np.sqrt(ux * ux + uy * uy) - 1.0) * 30.0 * sb, z - (zh - 5.0))

    def _behind_sacrum(x, y, z):  # no wall behind the sacrum
        return np.maximum(np.abs(x) - 40.0 * sb, (pcy + 10.0) - y)

    def _obturator(x, y, z):  # the two obturator foramina (holes along A-P)
        ux, uz = (np.abs(x) - 50.0 * sb) / (20.0 * sb), (z - (zh - 22.0 * sb)) / (17.0 * sb)
        return (np.sqrt(ux * ux + uz * uz) - 1.0) * 17.0 * sb + 0.0 * y

    pelvis = _Shell(pell, inset=0.0, thickness=9.0 * sb,
                    cuts=[_front_open, _floor_hole, _behind_sacrum, _obturator])
    bones.append((_Clipped(pelvis, zmin=z_hip - 45.0 * sb, zmax=z_hip + 100.0 * sb), 4.0))
    for n, zb in enumerate(t_levels):
        zr = zb - 30.0
        rax = tax(zr) - 26.0 * sw
        ray = tay(zr) - 24.0 * sw
        for side in (-1, 1):
            bones.append((_Rib(side, zb, tcy(zr) + 4.0, rax, ray, 5.0 * sb, 0.32, floating=n >= 10), 0.0))
    z_st = 0.725 * H
    bones.append((_Ellipsoid((0.0, tcy(z_st) - tay(z_st) + 24.0, z_st), np.array([17.0, 7.0, 85.0]) * sb), 0.0))
    z_cl = 0.808 * H
    for side in (-1, 1):
        sx = float(side)
        bones.append((_Capsule((sx * 22.0, tcy(z_cl) - tay(z_cl) + 25.0, z_cl),
                               (sx * (x_sh - 12.0), 40.0, 0.818 * H), 7.0 * sb), 0.0))
        z_sc = 0.745 * H
        bones.append((_Ellipsoid((sx * 0.55 * tax(z_sc), tcy(z_sc) + tay(z_sc) - 22.0, z_sc),
                                 np.array([48.0, 7.0, 72.0]) * sb), 0.0))
    hz = head_c[2]
    skull_base = float(hz - 0.55 * hr[2])
    skull_cut = lambda x, y, z: z - skull_base  # noqa: E731  (no skull below its base)
    bones.append((_Shell(head, inset=9.5, thickness=7.0, cuts=[skull_cut]), 0.0))
    brain = _Clipped(_Ellipsoid(head_c, hr - 14.0), zmin=float(hz - 0.5 * hr[2]))

    # lungs, abdominal cavity
    z_lu = 0.73 * H
    lungs = []
    for side in (-1, 1):
        sx = float(side)
        scale = 0.9 if side > 0 else 1.0  # the heart takes room on the left
        lungs.append(_Ellipsoid((sx * 0.45 * tax(z_lu), tcy(z_lu) + 8.0, z_lu),
                                (0.35 * tax(z_lu) * scale, 0.62 * tay(z_lu), 0.068 * H)))
    z_v = 0.585 * H
    cavity = _Ellipsoid((0.0, tcy(z_v) - 5.0, z_v), (0.70 * tax(z_v), 0.58 * tay(z_v), 0.065 * H))

    # subcutaneous fat thickness: base + separable Gaussian bumps (amplitude mm, centre, sigma)
    j = s.fat_jitter
    f = s.fat * (1.15 if F else 1.0)
    bumps: list[tuple[float, tuple[float, float, float], tuple[float, float, float]]] = [
        (10.0 * f * j[0], (0.0, 20.0, 0.64 * H), (200.0, 200.0, 0.12 * H)),
        ((12.0 if F else 18.0) * f * j[1], (0.0, -110.0, 0.58 * H), (130.0, 60.0, 0.06 * H)),
    ]
    for side in (-1, 1):
        sx = float(side)
        bumps += [
            ((14.0 if F else 8.0) * f * j[2], (sx * 150.0, 40.0, 0.53 * H), (60.0, 80.0, 0.05 * H)),
            ((15.0 if F else 10.0) * f * j[3], (sx * 80.0, 130.0, 0.49 * H), (80.0, 40.0, 0.04 * H)),
            ((12.0 if F else 7.0) * f * j[4], (sx * (x_hip + 10.0), 35.0, 0.42 * H), (70.0, 90.0, 0.07 * H)),
            ((7.0 if F else 4.0) * f * j[5], (sx * (x_sh + 15.0), 70.0, 0.72 * H), (45.0, 50.0, 0.06 * H)),
            (3.0 * f * j[6], (sx * x_kn, 70.0, 0.20 * H), (50.0, 50.0, 0.06 * H)),
        ]
        if F:
            bumps.append((15.0 * f * j[7], (sx * 85.0, tcy(0.72 * H) - tay(0.72 * H), 0.72 * H),
                          (50.0, 40.0, 0.04 * H)))
    return _Anatomy(body=body, bones=bones, lungs=lungs, brain=brain, cavity=cavity,
                    fat_bumps=bumps, fat_base=3.5 * (0.8 + 0.2 * s.fat))


# -- evaluation on slabs ----------------------------------------------------------------------
def _smin_into(acc: NDArray, d: NDArray, k: float) -> None:
    """``acc = smooth_min(acc, d)`` in place (polynomial smooth minimum of width ``k`` mm)."""
    if k <= 0:
        np.minimum(acc, d, out=acc)
        return
    h = np.clip(0.5 + 0.5 * (d - acc) / k, 0.0, 1.0)
    acc[...] = d + (acc - d) * h - k * h * (1.0 - h)


def _union(prims: Sequence[tuple[_Prim, float]], xs, ys, zs, pad: float) -> NDArray[np.float32]:
    """Smooth union of ``prims`` on the grid ``zs x ys x xs`` (values beyond ``pad`` clipped)."""
    acc = np.full((len(zs), len(ys), len(xs)), _BIG, dtype=np.float32)
    for prim, k in prims:
        win = _window(prim, xs, ys, zs, pad + k)
        if win is None:
            continue
        (z0, z1), (y0, y1), (x0, x1) = win
        d = prim.sdf(xs[None, None, x0:x1], ys[None, y0:y1, None], zs[z0:z1, None, None])
        d = np.broadcast_to(d, (z1 - z0, y1 - y0, x1 - x0)).astype(np.float32, copy=False)
        _smin_into(acc[z0:z1, y0:y1, x0:x1], d, k)
    return acc


def _window(prim: _Prim, xs, ys, zs, pad: float):
    out = []
    for coords, a in ((zs, 2), (ys, 1), (xs, 0)):
        i0 = int(np.searchsorted(coords, prim.lo[a] - pad, "left"))
        i1 = int(np.searchsorted(coords, prim.hi[a] + pad, "right"))
        if i1 <= i0:
            return None
        out.append((i0, i1))
    return out


def _ramp(d: NDArray, level: float = 0.0, width: float = FINE_MM) -> NDArray[np.float32]:
    """Fraction of a voxel of size ``width`` on the ``d < level`` side of the level set."""
    return np.clip(0.5 - (d - level) * (1.0 / width), 0.0, 1.0).astype(np.float32, copy=False)


def _gauss1d(coords: NDArray, c: float, sigma: float) -> NDArray[np.float32]:
    return np.exp(-0.5 * ((coords - c) / sigma) ** 2).astype(np.float32)


@dataclass
class DemoData:
    """Everything the demo generator computes, before anything is written."""

    subject: DemoSubject
    mri: Image
    tissues: LabelMap
    dxa: DxaScan
    dxa_masks: LabelMap
    body_fraction: NDArray[np.uint8]  #: body fraction x 255 on the MRI grid (for the skin mesh)
    bone_fraction: NDArray[np.uint8]  #: bone fraction x 255 on the MRI grid (for the bone mesh)
    meshes: list[Mesh] = field(default_factory=list)


def _as_progress(progress: Progress | Callable[[float, str], None] | None) -> Progress:
    """A :class:`Progress` from a Progress, a plain ``callback(fraction, message)`` or None."""
    if progress is None:
        return no_progress()
    return progress if isinstance(progress, Progress) else Progress(progress)


def mri_geometry() -> Geometry:
    """The demo MRI grid: axial, LPS identity direction."""
    return Geometry(origin=ORIGIN, spacing=SPACING, direction=np.eye(3))


def simulate(seed: int = 0, progress: Progress | Callable[[float, str], None] | None = None,
             cancel: CancelToken | None = None) -> DemoData:
    """Compute the demo phantom (MRI, tissue truth, DXA, DXA masks, meshes) in memory.

    ``progress`` is a :class:`Progress` or a ``callback(fraction, message)``; ``cancel`` is
    checked between slabs (raises :class:`~engine.errors.JobCancelled`).
    """
    progress = _as_progress(progress)
    cancel = cancel or CancelToken()
    seqs = _seed_sequences(seed)
    subj = demo_subject(seed)
    anat = _anatomy(subj)
    rng_mri = np.random.default_rng(seqs[1])
    rng_dxa = np.random.default_rng(seqs[2])
    rng_vat = np.random.default_rng(seqs[3])

    nz, ny, nx = SHAPE
    xs = (ORIGIN[0] + SPACING[0] * np.arange(nx)).astype(np.float32)
    ys = (ORIGIN[1] + SPACING[1] * np.arange(ny)).astype(np.float32)
    zc = ORIGIN[2] + SPACING[2] * np.arange(nz)
    zf = np.stack([zc - SPACING[2] / 4, zc + SPACING[2] / 4], axis=1).reshape(-1).astype(np.float32)
    nzf = len(zf)

    # visceral fat field: smooth Gaussian noise on the fine grid around the abdominal cavity
    from scipy.ndimage import gaussian_filter
    from scipy.special import ndtri

    cw = _window(anat.cavity, xs, ys, zf, 6.0)
    if cw is None:  # cannot happen for the subjects demo_subject draws
        raise ModelError("the demo phantom's abdomen lies outside its grid")
    (cz0, cz1), (cy0, cy1), (cx0, cx1) = cw
    vat_field = gaussian_filter(rng_vat.standard_normal((cz1 - cz0, cy1 - cy0, cx1 - cx0)), sigma=3.0)
    vat_field = (vat_field / vat_field.std()).astype(np.float32)
    p_vat = float(np.clip((0.28 if subj.sex == "F" else 0.40) * subj.visceral, 0.1, 0.65))
    vat_thr = float(ndtri(1.0 - p_vat))

    # smooth multiplicative bias field (separable, within about +-20 % over the body)
    bias_x, bias_y, bias_z = bias_field(rng_mri, xs, ys, zc.astype(np.float32),
                                        centre=(0.0, 0.0, 880.0), half_extent=(300.0, 170.0, 900.0))

    mri = np.empty(SHAPE, dtype=np.int16)
    labels = np.empty(SHAPE, dtype=np.uint8)
    body_u8 = np.empty(SHAPE, dtype=np.uint8)
    bone_u8 = np.empty(SHAPE, dtype=np.uint8)
    soft_areal = np.empty((nzf, nx), dtype=np.float64)  # g/cm^2, fine z order (ascending)
    mineral_areal = np.empty((nzf, nx), dtype=np.float64)
    body_len = np.empty((nzf, nx), dtype=np.float32)  # mm of body along the ray
    bone_len = np.empty((nzf, nx), dtype=np.float32)
    dy_cm = SPACING[1] / 10.0
    c = 3.5  # cortical thickness (mm)
    slab = 8  # MRI slices per slab
    n_slabs = math.ceil(nz / slab)
    for si in range(n_slabs):
        cancel.raise_if_cancelled()
        k0, k1 = si * slab, min(nz, (si + 1) * slab)
        f0, f1 = 2 * k0, 2 * k1
        zs = zf[f0:f1]
        d_body = _union(anat.body, xs, ys, zs, pad=12.0)
        d_body = np.maximum(d_body, ys[None, :, None] - np.float32(TABLE_Y))
        d_bone = _union(anat.bones, xs, ys, zs, pad=8.0)
        d_lung = _union([(p, 0.0) for p in anat.lungs], xs, ys, zs, pad=6.0)
        d_brain = _union([(anat.brain, 0.0)], xs, ys, zs, pad=6.0)
        # subcutaneous fat thickness t (mm)
        t = np.full((len(zs), 1, 1), anat.fat_base, dtype=np.float32)
        for amp, (cx_, cy_, cz_), (sx_, sy_, sz_) in anat.fat_bumps:
            gz = _gauss1d(zs, cz_, sz_)
            if gz.max() < 1e-3:
                continue
            t = t + np.float32(amp) * (gz[:, None, None] * _gauss1d(ys, cy_, sy_)[None, :, None]
                                       * _gauss1d(xs, cx_, sx_)[None, None, :])
        # visceral fat fraction inside the cavity
        fv = np.zeros(d_body.shape, dtype=np.float32)
        lo, hi = max(f0, cz0), min(f1, cz1)
        if hi > lo:
            sub = (slice(lo - f0, hi - f0), slice(cy0, cy1), slice(cx0, cx1))
            field_ = vat_field[lo - cz0:hi - cz0]
            dcav = anat.cavity.sdf(xs[None, None, cx0:cx1], ys[None, cy0:cy1, None], zs[lo - f0:hi - f0, None, None])
            fv[sub] = np.clip(0.5 + (field_ - vat_thr) / 0.4, 0.0, 1.0) * _ramp(dcav, -2.0)

        fb = _ramp(d_body)
        fin = _ramp(d_body, -SKIN_MM)
        skin = fb - fin
        fbone = _ramp(d_bone) * fin
        marrow = _ramp(d_bone, -c) * fin
        cortical = fbone - marrow
        rest = fin - fbone
        lung = rest * _ramp(d_lung)
        rest = rest - lung
        core = rest * _ramp(d_body + SKIN_MM + t)
        sat = rest - core
        vat = core * fv
        lean = core - vat
        brain = lean * _ramp(d_brain)
        air = 1.0 - fb
        fat = sat + vat

        intensity = t1_signal({"air": air, "skin": skin, "fat": fat, "muscle": lean - brain, "brain": brain,
                               "cortical": cortical, "marrow": marrow, "lung": lung})
        soft_rho = (skin * SOFT_DENSITY["skin"] + fat * SOFT_DENSITY["fat"] + lean * SOFT_DENSITY["muscle"]
                    + cortical * SOFT_DENSITY["cortical"] + marrow * SOFT_DENSITY["marrow"]
                    + lung * SOFT_DENSITY["lung"])
        min_rho = cortical * MINERAL_DENSITY["cortical"] + marrow * MINERAL_DENSITY["marrow"]
        soft_areal[f0:f1] = soft_rho.sum(axis=1, dtype=np.float64) * dy_cm
        mineral_areal[f0:f1] = min_rho.sum(axis=1, dtype=np.float64) * dy_cm
        body_len[f0:f1] = fb.sum(axis=1) * SPACING[1]
        bone_len[f0:f1] = fbone.sum(axis=1) * SPACING[1]

        def pair_mean(a: NDArray) -> NDArray:
            return 0.5 * (a[0::2] + a[1::2])

        # MRI: average the two fine sub-slices, bias, Rician noise
        sig = pair_mean(intensity) * (bias_z[k0:k1, None, None] * bias_y[None, :, None] * bias_x[None, None, :])
        mri[k0:k1] = to_int16(rician(sig, NOISE_SIGMA, rng_mri))
        # truth: the class with the largest fraction
        stack = np.stack([pair_mean(air + lung), pair_mean(fbone), pair_mean(lean), pair_mean(sat),
                          pair_mean(vat), pair_mean(skin)])
        labels[k0:k1] = np.argmax(stack, axis=0).astype(np.uint8)
        body_u8[k0:k1] = np.rint(pair_mean(fb) * 255).astype(np.uint8)
        bone_u8[k0:k1] = np.rint(pair_mean(fbone) * 255).astype(np.uint8)
        progress(0.85 * (si + 1) / n_slabs, f"phantom slab {si + 1}/{n_slabs}")

    cancel.raise_if_cancelled()
    geom = mri_geometry()
    mri_img = Image(mri, geom, name="Demo T1 MRI", modality="MR",
                    metadata={"description": "Demo T1 whole body", "phantom": subj.to_dict(),
                              "units": "arbitrary (T1-like)"})
    tissues = LabelMap(labels, geom, LabelTable.named("tissues"), name="Tissues (truth)",
                       provenance={"method": "demo phantom ground truth", "seed": subj.seed})

    # DXA: rows from the top (superior) down, columns +L, dual-energy simulation + decomposition
    top = nzf - 1
    As, Am = soft_areal[::-1], mineral_areal[::-1]
    soft_meas, bone_meas = dual_energy(As, Am, rng_dxa)
    dxa_origin = (float(xs[0]), float(ORIGIN[1] + SPACING[1] * (ny - 1) / 2), float(zf[top]))
    dg = coronal_geometry((FINE_MM, SPACING[0]), origin=dxa_origin)
    pixel_cm2 = (FINE_MM / 10.0) * (SPACING[0] / 10.0)
    weight_kg = float((soft_areal.sum() + mineral_areal.sum()) * pixel_cm2 / 1000.0)
    dxa_meta = {"units": "g/cm^2", "soft": "soft-tissue areal density", "bone": "bone mineral areal density",
                "simulation": "dual-energy Beer-Lambert (40/70 keV) with Poisson noise, two-material "
                              "decomposition", "phantom": subj.to_dict()}
    soft = Image(soft_meas.astype(np.float32)[None], dg, name="DXA soft tissue", modality="DXA",
                 metadata={"units": "g/cm^2"})
    bone = Image(bone_meas.astype(np.float32)[None], dg, name="DXA bone", modality="DXA",
                 metadata={"units": "g/cm^2"})
    dxa = DxaScan(soft, bone, sex=subj.sex, height_m=round(subj.height_mm / 1000.0, 4),
                  weight_kg=round(weight_kg, 2), metadata=dxa_meta)
    masks = np.zeros(As.shape, dtype=np.uint8)
    masks[body_len[::-1] > SPACING[1] / 2] = 1
    masks[bone_len[::-1] > SPACING[1] / 2] = 2
    dxa_masks = LabelMap(masks[None], dg, LabelTable.named("dxa"), name="DXA masks (truth)",
                         provenance={"method": "demo phantom ground truth", "seed": subj.seed})
    progress(0.9, "meshes")
    meshes = _meshes(body_u8, bone_u8, geom)
    progress(1.0, "phantom done")
    return DemoData(subj, mri_img, tissues, dxa, dxa_masks, body_u8, bone_u8, meshes)


def _meshes(body_u8: NDArray[np.uint8], bone_u8: NDArray[np.uint8], geom: Geometry) -> list[Mesh]:
    """Light meshes: the skin on a 6 mm grid (2x2 in-plane block means), bones on the MRI grid."""
    from .surface import mask_surface

    nz, ny, nx = body_u8.shape
    b = body_u8[:, : ny // 2 * 2, : nx // 2 * 2].astype(np.float32) / 255.0
    b = b.reshape(nz, ny // 2, 2, nx // 2, 2).mean(axis=(2, 4))
    g6 = Geometry(origin=geom.index_to_world((0.5, 0.5, 0.0)), spacing=geom.spacing * (2, 2, 1),
                  direction=geom.direction)
    skin = mask_surface(b, g6, name="Skin", color=(177, 122, 101))
    bones = mask_surface(bone_u8.astype(np.float32) / 255.0, geom, name="Bones", color=(241, 214, 145))
    return [skin, bones]


# -- the study on disk ------------------------------------------------------------------------
def make_demo_study(folder: str | Path, seed: int = 0,
                    progress: Progress | Callable[[float, str], None] | None = None,
                    cancel: CancelToken | None = None) -> Study:
    """Generate the demo phantom into ``folder`` and return its (saved) :class:`Study`.

    Files: ``mri.nii.gz``, ``mri_dicom/`` (MR series), ``dxa/`` (DICOM soft + bone pair),
    ``truth/tissues.nii.gz``, ``truth/dxa_masks.nii.gz``, and the study itself
    (``study.json`` with ``images/``, ``labels/``, ``meshes/``, ``dxa/*.nii.gz``).
    """
    from pydicom.uid import generate_uid

    from .io.dicom_write import write_dxa, write_series
    from .io.nifti import write_image, write_labels

    progress = _as_progress(progress)
    cancel = cancel or CancelToken()
    root = Path(folder)
    if root.exists() and not root.is_dir():
        raise InputError("the demo needs a folder, but this is a file", root)
    data = simulate(seed, progress=progress.sub(0.0, 0.7), cancel=cancel)
    cancel.raise_if_cancelled()
    root.mkdir(parents=True, exist_ok=True)
    subj = data.subject
    patient = {"name": "Demo^Phantom", "id": f"INTUSDEMO{subj.seed:04d}", "sex": subj.sex,
               "height_m": data.dxa.height_m, "weight_kg": data.dxa.weight_kg}
    study_uid = generate_uid(entropy_srcs=["intus-demo", str(subj.seed)])
    write_image(data.mri, root / "mri.nii.gz")
    progress(0.74, "MRI written")
    cancel.raise_if_cancelled()
    write_series(data.mri, root / "mri_dicom", description="Demo T1 whole body", modality="MR",
                 patient=patient, study_uid=study_uid)
    progress(0.84, "DICOM series written")
    cancel.raise_if_cancelled()
    write_dxa(data.dxa, root / "dxa", patient=patient, study_uid=study_uid)
    write_labels(data.tissues, root / "truth" / "tissues.nii.gz")
    write_labels(data.dxa_masks, root / "truth" / "dxa_masks.nii.gz")
    progress(0.88, "truth written")
    cancel.raise_if_cancelled()
    study = Study(
        name=f"Intus demo (seed {subj.seed})",
        images=[data.mri],
        labels=[data.tissues, data.dxa_masks],
        meshes=data.meshes,
        dxa=data.dxa,
        files={"mri_nifti": "mri.nii.gz", "mri_dicom": "mri_dicom", "dxa_dicom": "dxa",
               "truth_tissues": "truth/tissues.nii.gz", "truth_dxa_masks": "truth/dxa_masks.nii.gz"},
        provenance={"generator": "intus.engine.demo.make_demo_study", "seed": subj.seed,
                    "subject": subj.to_dict()},
    )
    study.save(root)
    progress(1.0, "demo study ready")
    return study
