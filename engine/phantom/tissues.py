"""The tissues of a phantom subject, as closed meshes in the world frame (LPS mm).

Everything starts from the subject's Anny body in a lying pose (:func:`lying_pose`: arms
lowered to about 16 degrees from the trunk, elbows straight), before any table contact:

* **skin**: Anny's surface (all of it: the eye and mouth shells fill their sockets);
* **lean surface** (inner boundary of SAT): the skin moved inward along its normals by a
  thickness ``t = base(sex) + gain * max(0, (skin - lean0) . n)``, Laplacian-smoothed, where
  ``lean0`` is the *same subject at Anny weight 0* (same pose, gender, age, muscle, height,
  proportions): Anny's own weight blend shapes say where a body stores its subcutaneous fat,
  sex-specific (hips, thighs and breasts in women, the abdomen in men). ``base`` is the
  minimum thickness (men 3.4 mm, women 6.25 mm) and ``gain`` 0.46; these three constants were
  fitted once (least squares on 40 ANSUR draws of seed 11) so that the whole-body fat of the
  phantoms follows the Deurenberg et al. (1991) BF% equation; the tests check it on other
  subjects.
* **lungs**: inside the lean surface at least ``lung_wall_mm`` deep (chest wall and ribs),
  in the thorax between a domed diaphragm (lower at the back and at the sides) and rounded
  apices just above the clavicles (levels from Anny's pelvis, neck and clavicle joints),
  minus the mediastinum (a band about the midline, wider low and to the left: the heart);
  smoothed, the two largest parts;
* **visceral fat (VAT)**: blobs of a smooth random field inside the abdominal cavity (inside
  the lean surface below the diaphragm and above the pelvic floor, in front of the spine and
  back muscles), the threshold set so that the fat volume is
  ``VAT_L = max(0.3, 0.8 + 0.22 (BMI - 20) + 0.045 (age - 25))`` for men and
  ``max(0.2, 0.3 + 0.14 (BMI - 20) + 0.03 (age - 25))`` for women (litres; rising with
  adiposity and age, e.g. Kuk et al. 2005; typical 1-4 L);
* **intra-muscular fat (IMAT)**: thin streaks, elongated along the body axis, of a second
  random field in the lean tissue of trunk and limbs,
  ``IMAT_L = max(0.3, 0.6 + 0.08 (BMI - 22) + 0.02 (age - 25))`` (Gallagher et al. 2005:
  about 1 kg in young adults, more with age and adiposity); for both fat depots the
  threshold is corrected on the enclosed volume of the final surface (thin structures lose
  volume to the marching-cubes interpolation);
* **bones**: given by the caller as meshes in world mm (:mod:`engine.phantom.bones`); each
  gets a marrow surface ``cortical_mm`` inside it.

The region meshes (lungs, VAT, IMAT) are marching-cubes surfaces of masks computed on a
coarse grid (``coarse_mm``). Being meshes, all of them move with the body when it is pressed
on a table (:mod:`engine.phantom.table`) and are rasterised at any resolution by
:mod:`engine.phantom.voxelize`.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from ..errors import ModelError
from ..geometry import Geometry
from ..jobs import CancelToken, Progress, no_progress
from ..mesh import Mesh
from .subjects import PhenotypeFit, Subject
from .voxelize import grid_for_bounds, voxel_fractions

#: the lying pose: Anny bone -> axis-angle (rad, native axes): arms lowered, elbows straight
LYING_POSE: dict[str, tuple[float, float, float]] = {
    "upperarm01.L": (0.0, 0.45, 0.0), "upperarm01.R": (0.0, -0.45, 0.0),
    "lowerarm01.L": (0.77, 0.0, 0.0), "lowerarm01.R": (0.77, 0.0, 0.0),
}

#: mesh colours (RGB) of the tissue classes, as in resources/labels/tissues.json
COLORS = {"skin": (177, 122, 101), "lean": (192, 104, 88), "lungs": (120, 170, 230),
          "vat": (255, 150, 40), "imat": (255, 190, 90), "bone": (241, 214, 145), "marrow": (200, 120, 90)}


@dataclass(frozen=True)
class TissueModel:
    """Constants of the tissue model (mm, litres); see the module docstring."""

    sat_base_mm: tuple[float, float] = (6.25, 3.4)  # (female, male)
    sat_gain: float = 0.46
    smooth_iterations: int = 10
    lung_wall_mm: float = 16.0
    vat_wall_mm: float = 12.0
    coarse_mm: float = 4.0
    cortical_mm: float = 2.5
    vat_sigma_mm: float = 7.0
    imat_sigma_mm: tuple[float, float, float] = (4.0, 4.0, 12.0)  # (x, y, z)

    def sat_base(self, sex: str) -> float:
        return self.sat_base_mm[0] if sex == "F" else self.sat_base_mm[1]

    @staticmethod
    def vat_litres(sex: str, bmi: float, age: float) -> float:
        if sex == "M":
            return max(0.3, 0.8 + 0.22 * (bmi - 20.0) + 0.045 * (age - 25.0))
        return max(0.2, 0.3 + 0.14 * (bmi - 20.0) + 0.03 * (age - 25.0))

    @staticmethod
    def imat_litres(bmi: float, age: float) -> float:
        return max(0.3, 0.6 + 0.08 * (bmi - 22.0) + 0.02 * (age - 25.0))


@dataclass
class BodyTissues:
    """One subject's anatomy in the lying pose (LPS mm), before or after a table contact.

    ``skin``: Anny's surface (the body-model truth, Anny's topology); ``lean``: the inner
    surface of SAT, made from the main component of the skin (``lean_index``: the skin
    vertex of each lean vertex); ``lungs``, ``vat``, ``imat``: region surfaces (or None);
    ``bones`` and ``marrow``: outer and marrow surfaces of each bone (same order);
    ``joints``: Anny landmark joints; ``sat_mm``: SAT thickness per lean vertex; ``info``:
    volumes and targets.
    """

    skin: Mesh
    lean: Mesh
    lungs: Mesh | None
    vat: Mesh | None
    imat: Mesh | None
    bones: list[Mesh] = field(default_factory=list)
    marrow: list[Mesh] = field(default_factory=list)
    joints: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    lean_index: NDArray[np.int64] | None = None
    sat_mm: NDArray[np.float64] | None = None
    info: dict[str, Any] = field(default_factory=dict)

    def all_meshes(self) -> list[Mesh]:
        """Every mesh, in a fixed order (see :meth:`with_vertices`)."""
        out = [self.skin, self.lean]
        out += [m for m in (self.lungs, self.vat, self.imat) if m is not None]
        return out + list(self.bones) + list(self.marrow)

    def with_vertices(self, vertices: Sequence[NDArray]) -> "BodyTissues":
        """A copy whose meshes (in :meth:`all_meshes` order) have the given vertices."""
        it = iter(vertices)

        def mv(m: Mesh | None) -> Mesh | None:
            return None if m is None else Mesh(next(it), m.faces, name=m.name, color=m.color)

        skin, lean = mv(self.skin), mv(self.lean)
        lungs, vat, imat = mv(self.lungs), mv(self.vat), mv(self.imat)
        bones = [mv(m) for m in self.bones]
        marrow = [mv(m) for m in self.marrow]
        return replace(self, skin=skin, lean=lean, lungs=lungs, vat=vat, imat=imat,
                       bones=bones, marrow=marrow)


# -- mesh helpers -------------------------------------------------------------------------
def vertex_normals(vertices: NDArray, faces: NDArray) -> NDArray[np.float64]:
    """Area-weighted unit vertex normals (outward for an outward-wound mesh)."""
    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for c in range(3):
        np.add.at(n, f[:, c], fn)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(norm, 1e-12)


def _adjacency(faces: NDArray, n: int):  # type: ignore[no-untyped-def]
    import scipy.sparse as sp

    f = np.asarray(faces, np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    a = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    a = ((a + a.T) > 0).astype(np.float64)
    deg = np.asarray(a.sum(axis=1)).ravel()
    return sp.diags(1.0 / np.maximum(deg, 1.0)) @ a


def smooth_on_mesh(values: NDArray, faces: NDArray, iterations: int) -> NDArray[np.float64]:
    """``iterations`` of neighbour averaging (0.5 self + 0.5 mean of neighbours)."""
    x = np.asarray(values, float)
    if iterations <= 0:
        return x.copy()
    w = _adjacency(faces, len(x))
    for _ in range(iterations):
        x = 0.5 * x + 0.5 * (w @ x)
    return x


def main_component(faces: NDArray, n_vertices: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(vertex indices, re-indexed faces) of the largest connected component of a mesh."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(faces, np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]])
    g = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices))
    _, lab = connected_components(g, directed=False)
    big = np.bincount(lab[f[:, 0]]).argmax()
    keep = np.flatnonzero(lab == big)
    remap = -np.ones(n_vertices, np.int64)
    remap[keep] = np.arange(len(keep))
    fk = f[lab[f[:, 0]] == big]
    return keep, remap[fk]


def inset_mesh(mesh: Mesh, distance_mm: float, name: str | None = None,
               color: tuple[int, int, int] | None = None) -> Mesh:
    """``mesh`` moved ``distance_mm`` inward along its vertex normals (same faces).

    Where the solid is thinner than twice the distance the moved surface turns inside out;
    the winding-number rasteriser reads those parts as outside, as they should be.
    """
    n = vertex_normals(mesh.vertices, mesh.faces)
    return Mesh(mesh.vertices - distance_mm * n, mesh.faces, name=name or f"{mesh.name} (inset)",
                color=color or mesh.color)


# -- the body -----------------------------------------------------------------------------
def lying_pose(model):  # type: ignore[no-untyped-def]
    """Anny pose tensor (1, J, 3) of :data:`LYING_POSE`."""
    import torch

    pose = model.zero_pose()
    for bone, aa in LYING_POSE.items():
        pose[0, model.joint_index(bone)] = torch.tensor(aa, dtype=pose.dtype)
    return pose


@functools.lru_cache(maxsize=4)
def _main_component_cached(key: int, faces_bytes: bytes, n: int) -> tuple[NDArray, NDArray]:
    faces = np.frombuffer(faces_bytes, dtype=np.int64).reshape(-1, 3)
    return main_component(faces, n)


def body_surfaces(model, fit: PhenotypeFit, sex: str, tm: TissueModel | None = None  # type: ignore[no-untyped-def]
                  ) -> tuple[Mesh, Mesh, NDArray[np.int64], NDArray[np.float64], dict[str, NDArray[np.float64]]]:
    """(skin = Anny surface, lean surface, skin vertex of each lean vertex, SAT thickness per
    lean vertex (mm), landmark joints)."""
    import torch

    from ..body.model import cpu_fit_mode

    tm = tm or TissueModel()
    shape = model.shape_from_dict(fit.phenotype)
    lean_shape = shape.clone()
    lean_shape[0, model.shape_names.index("weight")] = 0.0
    pose = lying_pose(model)
    with cpu_fit_mode(1), torch.no_grad():
        out = model(torch.cat([shape, lean_shape]), pose)
    v_all = out.vertices[0].double().numpy()
    v0_all = out.vertices[1].double().numpy()
    joints = {k: out.joints[0, j].double().numpy() for k, j in model.landmarks.items()}
    for extra in ("spine01", "spine02", "neck01", "clavicle.L", "clavicle.R", "head", "root"):
        if extra in model.joint_names:
            joints[extra] = out.joints[0, model.joint_index(extra)].double().numpy()
    faces = np.asarray(model.faces, np.int64)
    keep, fk = _main_component_cached(id(model), faces.tobytes(), len(v_all))
    v, v0 = v_all[keep], v0_all[keep]
    n = vertex_normals(v, fk)
    raw = np.maximum(np.einsum("ij,ij->i", v - v0, n), 0.0)
    t = tm.sat_base(sex) + tm.sat_gain * smooth_on_mesh(raw, fk, tm.smooth_iterations)
    skin = Mesh(v_all, faces, name="Skin", color=COLORS["skin"])
    lean = Mesh(v - t[:, None] * n, fk, name="Lean surface", color=COLORS["lean"])
    return skin, lean, keep, t, joints


# -- regions inside the lean surface ------------------------------------------------------
def _surface(values: NDArray, geom: Geometry, name: str, color: tuple[int, int, int]) -> Mesh | None:
    """Marching-cubes surface of the ``values > 0`` region of a scalar field (None if empty)."""
    from ..surface import mask_surface

    if not (values > 0).any():
        return None
    return mask_surface(values.astype(np.float32), geom, name=name, color=color, level=0.0)


def _keep_largest(mask: NDArray[np.bool_], n: int) -> NDArray[np.bool_]:
    from scipy.ndimage import label

    lab, k = label(mask)
    if k <= n:
        return mask
    sizes = np.bincount(lab.ravel())[1:]
    keep = np.argsort(sizes)[::-1][:n] + 1
    return np.isin(lab, keep)


def _threshold_for_fraction(values: NDArray, fraction: float) -> float:
    if values.size == 0:
        return np.inf
    fraction = float(np.clip(fraction, 0.0, 1.0))
    return float(np.quantile(values, 1.0 - fraction)) if fraction > 0 else np.inf


def _calibrated_surface(field_: NDArray, region: NDArray[np.bool_], target_l: float, geom: Geometry,
                        name: str, color: tuple[int, int, int], iterations: int = 3
                        ) -> tuple[Mesh | None, float]:
    """Surface of ``{field > threshold} & region`` whose enclosed volume is ``target_l``.

    The threshold starts from the voxel count and is corrected on the surface's own volume
    (thin structures lose volume to the marching-cubes interpolation). Returns the mesh and
    its volume (litres).
    """
    from ..body.measure import volume_mm3

    values = field_[region]
    region_l = values.size * float(np.prod(geom.spacing)) / 1e6
    if region_l <= 0 or target_l <= 0:
        return None, 0.0
    frac = min(target_l / region_l, 0.95)
    mesh, vol = None, 0.0
    for _ in range(iterations + 1):
        thr = _threshold_for_fraction(values, frac)
        mesh = _surface(np.where(region, field_ - thr, -1.0).astype(np.float32), geom, name, color)
        vol = 0.0 if mesh is None else volume_mm3(mesh.vertices, mesh.faces) / 1e6
        if abs(vol / target_l - 1.0) < 0.03 or frac >= 0.95:
            break
        frac = min(0.95, frac * (2.0 if vol <= 0 else target_l / vol))
    return mesh, vol


@dataclass
class _Levels:
    """Landmark heights and the trunk's lateral limit (mm) used by the region masks."""

    z_diaphragm: float
    z_apex: float
    z_pelvic_floor: float
    z_neck: float
    x_mid: float
    half_width: float  # |x - x_mid| limit of the trunk (excludes the arms)
    stature: float


def _levels(joints: dict[str, NDArray], skin: Mesh) -> _Levels:
    def j(name: str) -> NDArray:
        if name not in joints:
            raise ModelError(f"the body model has no {name!r} joint needed by the phantom tissues")
        return joints[name]

    z_root = float(j("pelvis")[2])
    z_neck = float(j("neck")[2])
    span = z_neck - z_root
    clav = [joints[k][2] for k in ("clavicle.L", "clavicle.R") if k in joints]
    z_clav = float(np.mean(clav)) if clav else z_root + 0.87 * span
    hips = 0.5 * (j("hip.L") + j("hip.R"))
    sh = 0.5 * abs(float(j("shoulder.L")[0] - j("shoulder.R")[0]))
    stature = float(skin.vertices[:, 2].max() - skin.vertices[:, 2].min())
    return _Levels(z_diaphragm=z_root + 0.53 * span, z_apex=z_clav + 0.01 * stature,
                   z_pelvic_floor=float(hips[2]) + 0.05 * span, z_neck=z_neck,
                   x_mid=float(hips[0]), half_width=0.92 * sh, stature=stature)


def region_meshes(lean: Mesh, joints: dict[str, NDArray], skin: Mesh, sex: str, bmi: float, age: float,
                  rng: np.random.Generator, tm: TissueModel | None = None,
                  cancel: CancelToken | None = None) -> tuple[Mesh | None, Mesh | None, Mesh | None, dict[str, Any]]:
    """(lungs, VAT, IMAT) surfaces and an info dict (volumes in litres)."""
    from scipy.ndimage import distance_transform_edt, gaussian_filter

    tm = tm or TissueModel()
    cancel = cancel or CancelToken()
    lv = _levels(joints, skin)
    h = tm.coarse_mm
    geom, shape = grid_for_bounds(lean.vertices.min(0), lean.vertices.max(0), (h, h, h), margin_mm=2 * h)
    inside = voxel_fractions(lean.vertices, lean.faces, geom, shape, (1, 1)) > 0.5
    cancel.raise_if_cancelled()
    nz, ny, nx = shape
    x = geom.origin[0] + h * np.arange(nx)
    y = geom.origin[1] + h * np.arange(ny)
    z = geom.origin[2] + h * np.arange(nz)
    X = x[None, None, :]
    Y = y[None, :, None]
    Z = z[:, None, None]
    voxel_l = h ** 3 / 1e6
    info: dict[str, Any] = {}
    trunk_x = np.abs(X - lv.x_mid) < lv.half_width

    # the trunk slab (pelvic floor .. lung apices) with its depth below the lean surface
    k0 = int(np.searchsorted(z, lv.z_pelvic_floor - 2 * h))
    k1 = int(np.searchsorted(z, lv.z_apex + 2 * h))
    slab = inside[k0:k1] & trunk_x
    depth = distance_transform_edt(slab, sampling=(h, h, h))
    Zs = Z[k0:k1]
    # front / back of the trunk per slice (for the A-P position of the spine)
    prof = slab.any(axis=2)  # (nz', ny)
    y_front = np.where(prof.any(1), y[np.argmax(prof, axis=1)], np.nan)[:, None, None]
    y_back = np.where(prof.any(1), y[ny - 1 - np.argmax(prof[:, ::-1], axis=1)], np.nan)[:, None, None]
    dep = np.nan_to_num(y_back - y_front, nan=1.0)
    rel = (Y - y_front) / np.maximum(dep, 1.0)  # 0 front .. 1 back

    # lungs: domed bases (the diaphragm, lower at the back and at the sides), rounded apices,
    # the chest wall (depth), minus the mediastinum (wider low and to the left: the heart)
    x_l = 0.45 * lv.half_width  # lateral offset of each lung's axis
    a_l = 0.6 * lv.half_width  # lateral half-extent
    u = np.minimum(((np.abs(X - lv.x_mid) - x_l) / a_l) ** 2, 1.5)
    h_lung = max(lv.z_apex - lv.z_diaphragm, 1.0)
    zd = (lv.z_diaphragm + 0.02 * lv.stature * (1.0 - u) - 0.03 * lv.stature * (rel - 0.3))
    z_top = lv.z_apex - 0.45 * h_lung * u
    frac = np.clip((Zs - lv.z_diaphragm) / h_lung, 0.0, 1.0)
    mediast = (0.018 + 0.024 * (1.0 - frac)) * lv.stature
    heart_shift = 0.014 * lv.stature * (1.0 - frac)  # the heart lies to the left (+x)
    lungs = (slab & (depth > tm.lung_wall_mm) & (Zs > zd) & (Zs < z_top)
             & (np.abs(X - lv.x_mid - heart_shift) > mediast) & (rel < 0.85))
    lungs_f = gaussian_filter(_keep_largest(lungs, 2).astype(np.float32), 1.5)
    lungs = lungs_f > 0.5
    info["lungs_l"] = float(lungs.sum() * voxel_l)
    cancel.raise_if_cancelled()

    # abdominal cavity and visceral fat
    cavity = (slab & (depth > tm.vat_wall_mm) & (Zs < zd - 0.01 * lv.stature) & (rel < 0.7))
    cavity &= ~lungs
    vat_l = tm.vat_litres(sex, bmi, age)
    noise = gaussian_filter(rng.standard_normal(cavity.shape).astype(np.float32), tm.vat_sigma_mm / h)
    full = np.zeros(shape, np.float32)
    full[k0:k1] = noise
    region = np.zeros(shape, bool)
    region[k0:k1] = cavity
    m_vat, got_vat = _calibrated_surface(full, region, vat_l, geom, "Visceral fat", COLORS["vat"])
    info.update(cavity_l=float(cavity.sum() * voxel_l), vat_target_l=vat_l, vat_l=got_vat)
    cancel.raise_if_cancelled()

    # intra-muscular fat: streaks in the lean tissue of trunk and limbs (not in the cavity,
    # lungs, head and neck)
    imat_region = inside.copy()
    imat_region[k0:k1] &= ~((cavity | lungs) | (slab & (depth > tm.vat_wall_mm) & (Zs >= zd)))
    imat_region &= Z < lv.z_neck
    sig = tuple(s / h for s in tm.imat_sigma_mm[::-1])  # (z, y, x)
    field2 = gaussian_filter(rng.standard_normal(inside.shape).astype(np.float32), sig)
    imat_l = tm.imat_litres(bmi, age)
    m_imat, got_imat = _calibrated_surface(field2, imat_region, imat_l, geom, "Intra-muscular fat",
                                           COLORS["imat"])
    info.update(imat_target_l=imat_l, imat_l=got_imat)

    full = np.full(shape, -1.0, np.float32)
    full[k0:k1] = lungs_f - 0.5
    m_lungs = _surface(full, geom, "Lungs", COLORS["lungs"])
    return m_lungs, m_vat, m_imat, info


def attach_bones(tissues: BodyTissues, bones: Sequence[Mesh], tm: TissueModel | None = None) -> BodyTissues:
    """A copy of ``tissues`` with these bone surfaces (world mm) and their marrow surfaces."""
    tm = tm or TissueModel()
    bone_list = list(bones)
    marrow = [inset_mesh(b, tm.cortical_mm, name=f"{b.name} marrow", color=COLORS["marrow"]) for b in bone_list]
    return replace(tissues, bones=bone_list, marrow=marrow)


def build_tissues(subject: Subject, fit: PhenotypeFit, rng: np.random.Generator,
                  bones: Sequence[Mesh] | None = None, model=None, tm: TissueModel | None = None,  # type: ignore[no-untyped-def]
                  progress: Progress | None = None, cancel: CancelToken | None = None,
                  deform: Callable[[BodyTissues], BodyTissues] | None = None) -> BodyTissues:
    """The subject's :class:`BodyTissues` (lying pose, no table contact yet).

    ``bones``: bone surfaces in world mm placed in this body (e.g. from
    :func:`engine.phantom.bones.rough_bones_in_body`); None or empty: no bone tissue.
    ``deform``: applied to the skin, lean surface and joints (no regions yet) before the
    organs and fat depots are made in them (a posed phantom, :mod:`engine.phantom.pose`).
    """
    from ..body.anny_model import anny_model

    tm = tm or TissueModel()
    progress = progress or no_progress()
    cancel = cancel or CancelToken()
    model = model or anny_model()
    skin, lean, keep, t, joints = body_surfaces(model, fit, subject.sex, tm)
    progress(0.3, "subcutaneous fat")
    cancel.raise_if_cancelled()
    if deform is not None:
        posed = deform(BodyTissues(skin, lean, None, None, None, [], [], joints, keep, t, {}))
        skin, lean, joints = posed.skin, posed.lean, posed.joints
        cancel.raise_if_cancelled()
    bmi = fit.mass_kg / (fit.stature_mm / 1000.0) ** 2
    lungs, vat, imat, info = region_meshes(lean, joints, skin, subject.sex, bmi, subject.age_years,
                                           rng, tm, cancel)
    progress(0.9, "organs and fat depots")
    info.update(sat_mm_median=float(np.median(t)), sat_mm_p95=float(np.percentile(t, 95)), bmi=bmi)
    progress(1.0, "tissues ready")
    out = BodyTissues(skin, lean, lungs, vat, imat, [], [], joints, keep, t, info)
    return attach_bones(out, bones, tm) if bones else out
