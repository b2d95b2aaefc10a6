"""Small analytic phantoms with known tissues: a T1-like MRI volume and a DXA pair."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from intus.engine.dxa import DxaScan, coronal_geometry
from intus.engine.geometry import Geometry
from intus.engine.image import Image

# truth classes (HIT): 0 E, 1 BT, 2 LT, 3 SAT, 4 IMVAT
E, BT, LT, SAT, IMVAT = 0, 1, 2, 3, 4
#: T1-like intensities (fat bright)
INTENSITY = {"fat": 1.0, "marrow": 0.92, "muscle": 0.33, "organ": 0.42, "skin": 0.5,
             "cortex": 0.05, "lung": 0.04}


@dataclass
class MriPhantom:
    image: Image
    truth: np.ndarray  # [k, j, i] uint8 HIT classes
    field: np.ndarray  # [k, j, i] multiplicative bias field applied


def _ellipse(x, y, cx, cy, ax, ay):
    return ((x - cx) / ax) ** 2 + ((y - cy) / ay) ** 2 <= 1.0


def make_mri_phantom(seed: int = 0, shape=(40, 80, 128), spacing_zyx=(6.0, 3.0, 3.0),
                     bias: float = 0.3, noise: float = 0.025) -> MriPhantom:
    """Legs (z < 16) and a trunk with arms and lungs (z >= 16), LPS identity direction.

    Rings from outside in: skin 3 mm (LT), SAT, muscle (LT) with intermuscular fat
    (IMVAT), and in the limbs a long bone (cortex + fatty marrow, BT); in the trunk a
    muscle wall around organs (LT) with visceral fat (IMVAT), lungs (E) on top.
    """
    rng = np.random.default_rng(seed)
    nz, ny, nx = shape
    sz, sy, sx = spacing_zyx
    y, x = np.mgrid[0:ny, 0:nx].astype(np.float64)
    y = (y - (ny - 1) / 2) * sy  # mm, + posterior
    x = (x - (nx - 1) / 2) * sx  # mm, + left
    inten = np.zeros(shape, dtype=np.float64)
    truth = np.zeros(shape, dtype=np.uint8)

    def limb(z, cx, r, sat, bone_r, cortex, blobs):
        rr = np.hypot(x - cx, y)
        sl_i, sl_t = inten[z], truth[z]
        m = rr <= r
        sl_i[m], sl_t[m] = INTENSITY["skin"], LT
        m = rr <= r - 3
        sl_i[m], sl_t[m] = INTENSITY["fat"], SAT
        m = rr <= r - 3 - sat
        sl_i[m], sl_t[m] = INTENSITY["muscle"], LT
        for (bx, by, br) in blobs:
            m = np.hypot(x - cx - bx, y - by) <= br
            sl_i[m], sl_t[m] = INTENSITY["fat"], IMVAT
        m = rr <= bone_r
        sl_i[m], sl_t[m] = INTENSITY["cortex"], BT
        m = rr <= bone_r - cortex
        sl_i[m], sl_t[m] = INTENSITY["marrow"], BT

    z_trunk = nz * 2 // 5
    z_lung = nz * 7 // 10
    for z in range(nz):
        if z < z_trunk:
            for side in (-1, 1):
                limb(z, side * 80.0, 62.0, 12.0, 15.0, 5.0,
                     [(side * 25.0, -25.0, 6.0), (-side * 20.0, 28.0, 5.0)])
        else:
            sl_i, sl_t = inten[z], truth[z]
            m = _ellipse(x, y, 0, 0, 140, 95)
            sl_i[m], sl_t[m] = INTENSITY["skin"], LT
            m = _ellipse(x, y, 0, 0, 137, 92)
            sl_i[m], sl_t[m] = INTENSITY["fat"], SAT
            m = _ellipse(x, y, 0, 0, 117, 72)
            sl_i[m], sl_t[m] = INTENSITY["muscle"], LT
            m = _ellipse(x, y, 0, 0, 102, 60)
            sl_i[m], sl_t[m] = INTENSITY["organ"], LT
            for (bx, by, ax_, ay_) in ((-50, 20, 22, 14), (45, -15, 18, 12), (5, 35, 25, 10)):
                m = _ellipse(x, y, bx, by, ax_, ay_)
                sl_i[m], sl_t[m] = INTENSITY["fat"], IMVAT
            if z >= z_lung:
                for side in (-1, 1):
                    m = _ellipse(x, y, side * 50, 0, 38, 40)
                    sl_i[m], sl_t[m] = INTENSITY["lung"], E
            for side in (-1, 1):
                limb(z, side * 165.0, 24.0, 6.0, 9.0, 3.5, [])
    # acquisition: slight blur (PSF), smooth multiplicative bias, Rician noise
    from scipy import ndimage as ndi

    inten = ndi.gaussian_filter(inten, sigma=(0.3, 0.6, 0.6))
    zz, yy, xx = np.meshgrid(np.linspace(-1, 1, nz), np.linspace(-1, 1, ny), np.linspace(-1, 1, nx),
                             indexing="ij")
    field = np.exp(bias * (0.6 * xx + 0.5 * yy - 0.4 * zz + 0.3 * xx * zz))
    sig = inten * field
    sig = np.hypot(sig + rng.normal(0, noise, shape), rng.normal(0, noise, shape))
    geo = Geometry(origin=(-(nx - 1) / 2 * sx, -(ny - 1) / 2 * sy, -500.0),
                   spacing=(sx, sy, sz))
    img = Image((sig * 1000).astype(np.float32), geo, name="phantom T1", modality="MR")
    return MriPhantom(img, truth, field)


@dataclass
class DxaPhantom:
    scan: DxaScan
    body: np.ndarray  # (ny, nx) bool truth
    bone: np.ndarray  # (ny, nx) bool truth
    lung_holes: np.ndarray  # pixels made dark inside the chest
    gap: np.ndarray  # enclosed background between arm and trunk (must stay outside)
    earring: np.ndarray  # small bright spot in the bone image (must be removed)


def make_dxa_phantom(seed: int = 0, sex: str | None = "M", noise: float = 0.01) -> DxaPhantom:
    """A coronal DXA pair (rows inferior, columns left) of a stick figure, 2 mm pixels.

    Soft values follow the elliptic thickness profile of each part (cm of tissue), bone
    values the thickness of bones; the left hand touches the thigh, enclosing a gap.
    """
    rng = np.random.default_rng(seed)
    ny, nx = 300, 180
    r, c = np.mgrid[0:ny, 0:nx].astype(np.float64)
    thick = np.zeros((ny, nx))
    bone = np.zeros((ny, nx))

    def part(arr, cr, cc, ar, ac, depth):
        q = ((r - cr) / ar) ** 2 + ((c - cc) / ac) ** 2
        t = np.where(q < 1, depth * np.sqrt(np.clip(1 - q, 0, 1)), 0)
        np.maximum(arr, t, out=arr)

    def capsule(arr, r0, c0, r1, c1, rad, depth):
        p0, p1 = np.array([r0, c0], float), np.array([r1, c1], float)
        d = p1 - p0
        t = np.clip(((r - r0) * d[0] + (c - c0) * d[1]) / (d @ d), 0, 1)
        dist = np.hypot(r - (r0 + t * d[0]), c - (c0 + t * d[1]))
        prof = np.where(dist < rad, depth * np.sqrt(np.clip(1 - (dist / rad) ** 2, 0, 1)), 0)
        np.maximum(arr, prof, out=arr)

    part(thick, 25, 90, 20, 16, 18)            # head
    capsule(thick, 45, 90, 55, 90, 9, 12)      # neck
    part(thick, 110, 90, 60, 42, 26)           # trunk
    capsule(thick, 60, 52, 160, 40, 9, 8)      # right arm (image left)
    capsule(thick, 60, 128, 160, 152, 9, 8)    # left arm
    capsule(thick, 160, 152, 200, 124, 8, 6)   # left forearm/hand bends in to the thigh
    capsule(thick, 160, 72, 285, 68, 16, 16)   # right leg
    capsule(thick, 160, 108, 285, 112, 16, 16) # left leg
    body = thick > 0
    capsule(bone, 55, 90, 165, 90, 6, 3)       # spine
    part(bone, 165, 90, 14, 30, 3)             # pelvis
    capsule(bone, 172, 72, 280, 68, 5, 3)      # femur/tibia
    capsule(bone, 172, 108, 280, 112, 5, 3)
    capsule(bone, 68, 50, 155, 41, 3.5, 2)     # humeri
    capsule(bone, 68, 130, 155, 150, 3.5, 2)
    part(bone, 25, 90, 16, 13, 1.5)            # skull
    bone *= body
    truth_bone = bone > 0
    # dark lung pixels: small low-intensity patches inside the chest
    lungs = np.zeros((ny, nx), dtype=bool)
    for (lr, lc) in ((85, 75), (88, 105), (100, 80), (97, 110)):
        lungs |= (r - lr) ** 2 + (c - lc) ** 2 <= 9
    soft = thick * 1.0
    soft[lungs] = 0.0
    gap = ~body & (r > 90) & (r < 200) & (c > 110) & (c < 160)
    from scipy import ndimage as ndi

    gap_lab, _ = ndi.label(~body)
    gap = gap & (gap_lab != gap_lab[0, 0])
    earring = ((r - 30) ** 2 + (c - 80) ** 2 <= 4) & body
    bone_img = bone + 0.3 * thick / thick.max()  # soft tissue bleeds slightly into the bone image
    bone_img[earring] = 5.0
    soft = soft + rng.normal(0, noise * soft.max(), soft.shape)
    bone_img = bone_img + rng.normal(0, noise * bone_img.max(), bone_img.shape)
    geo = coronal_geometry((2.0, 2.0), origin=(-180.0, 0.0, 900.0))
    scan = DxaScan(Image(soft[None].astype(np.float32), geo, "soft", "DX"),
                   Image(bone_img[None].astype(np.float32), geo, "bone", "DX"), sex=sex)
    return DxaPhantom(scan, body, truth_bone, lungs, gap, earring)


@pytest.fixture(scope="session")
def mri_phantom() -> MriPhantom:
    return make_mri_phantom()


@pytest.fixture(scope="session")
def dxa_phantom() -> DxaPhantom:
    return make_dxa_phantom()


@dataclass
class Demo:
    study: "object"  # engine.study.Study as loaded back from its folder
    tissues: np.ndarray  # truth/tissues.nii.gz array
    dxa_masks: np.ndarray  # truth/dxa_masks.nii.gz array


@pytest.fixture(scope="session")
def demo(tmp_path_factory) -> Demo:
    """The demo study (seed 0) written once per session, loaded back, with its truth."""
    from intus.engine.demo import make_demo_study
    from intus.engine.io.nifti import read_labels
    from intus.engine.study import Study

    folder = tmp_path_factory.mktemp("demo") / "study"
    make_demo_study(folder, seed=0)
    study = Study.load(folder)
    return Demo(study, read_labels(folder / "truth" / "tissues.nii.gz").array,
                read_labels(folder / "truth" / "dxa_masks.nii.gz").array)
