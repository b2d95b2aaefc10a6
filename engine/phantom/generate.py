"""Anatomical phantom studies: subject -> tissues -> table contact -> MRI and DXA, with truth.

One phantom (:func:`simulate_phantom`):

1. a subject from ANSUR II and its Anny phenotype (:mod:`.subjects`);
2. its tissues in a lying pose as meshes (:mod:`.tissues`) and bones (:mod:`.bones`: by
   default the subject's skeleton-in-body posed like the body, with bone-length residuals
   drawn from ANSUR II's spread given stature and weight);
3. two table contacts (:mod:`.table`): **prone for the MRI** (as in the published HIT
   protocol; the trunk and thighs rest on the table, the head and feet are supported
   separately) and **supine for the DXA**, each pressing the body ``depth`` mm flat
   (``10 + 0.8 (BMI - 22)`` mm, 6..25 mm);
4. MRI: material fractions on the MRI grid (2 x 2 x 10 mm by default; exact along A-P,
   supersampled 2 x 5 in x and z) -> T1-like intensities, bias field, Rician noise
   (:mod:`.render_mri`); truth labels = the class with the largest fraction
   (``LabelTable.named("tissues")``: BT 1, LT 2, SAT 3, IMVAT 4, E 0; no skin class);
5. DXA: A-P path lengths of each tissue on a 1 mm pixel grid -> soft-tissue and bone-mineral
   areal densities -> dual-energy simulation and decomposition (:mod:`.render_dxa`); truth
   masks (``LabelTable.named("dxa")``: body 1, bone 2).

:func:`write_phantom` writes one study folder::

    study.json, images/, labels/, meshes/, dxa/      the Study (engine.study), for the app
    mri.nii.gz, mri_dicom/                           what a scanner gives: the MRI ...
    dxa_dicom/, dxa_soft.png, dxa_bone.png           ... and the DXA pair
    truth/tissues.nii.gz, truth/dxa_masks.nii.gz     ground truth, kept apart
    truth/phantom.json                               subject, phenotype fit, composition,
                                                     tables, joints, skeleton (joint centres
                                                     mm, q, residuals), provenance
    truth/body.ply, truth/body_mri.ply, truth/body_dxa.ply    Anny surface: free, prone, supine
    truth/bones.ply, truth/bones_mri.ply, truth/bones_dxa.ply all bones, merged
    truth/tissues/*.ply                              lean surface, lungs, VAT, IMAT (free)
    truth/compression.npz                            per-vertex displacement of the Anny
                                                     surface and bones on each table

:func:`generate` makes ``count`` of them (``DIR/phantom_{seed}_{index:03d}``); subject
``index`` of ``seed`` is the same whatever ``count`` is. Deterministic by seed.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from ..dxa import DxaScan, coronal_geometry
from ..errors import InputError
from ..geometry import Geometry
from ..image import Image
from ..jobs import CancelToken, Progress, no_progress
from ..labels import LabelMap, LabelTable
from ..mesh import Mesh
from ..study import Study, json_default
from . import voxelize as vx
from .render_dxa import MINERAL_DENSITY, SOFT_DENSITY, dual_energy
from .render_mri import NOISE_SIGMA, bias_field, rician, t1_signal, to_int16
from .subjects import PhenotypeFit, Subject, normalise_sex, sample_subject, seed_sequence
from .table import Compression, TableSettings, press_on_table
from .tissues import BodyTissues, TissueModel

#: truth class order (index = label value of ``LabelTable.named("tissues")``)
CLASSES = ("E", "BT", "LT", "SAT", "IMVAT")
#: mass densities (g/cm^3) of the truth classes (soft part + mineral where bone)
CLASS_DENSITY = {"fat": SOFT_DENSITY["fat"], "lean": SOFT_DENSITY["muscle"], "lung": SOFT_DENSITY["lung"],
                 "cortical": SOFT_DENSITY["cortical"] + MINERAL_DENSITY["cortical"],
                 "marrow": SOFT_DENSITY["marrow"] + MINERAL_DENSITY["marrow"]}


@dataclass(frozen=True)
class PhantomSettings:
    """Resolution and options of a phantom (mm).

    ``mri_spacing`` (x, y, z); ``mri_supersample`` sub-rays per voxel in (x, z);
    ``dxa_pixel_mm``; ``bones``: ``"skeleton"`` (default: the subject's skeleton-in-body
    with ANSUR bone-length residuals, :func:`engine.phantom.bones.skeleton_bones_in_body`),
    ``"rough"`` (the old interim approximation, :func:`~engine.phantom.bones.rough_bones_in_body`)
    or ``"none"``;
    ``compression_mm``: fixed table depth, or None for the BMI rule;
    ``pose``: None (the lying pose) or ``"random"`` (a seeded pose drawn per subject: arms
    abducted, elbows flexed, legs apart, head turned; body and bones moved together,
    :mod:`engine.phantom.pose`; needs ``bones`` ``"skeleton"`` or ``"none"``);
    ``placement``: how the true skeleton is placed in the body before its bone-length residuals
    (:func:`engine.skeleton.placement.place_skeleton`: ``"learned"``, the default, or ``"rules"``).
    """

    mri_spacing: tuple[float, float, float] = (2.0, 2.0, 10.0)
    mri_supersample: tuple[int, int] = (2, 5)
    dxa_pixel_mm: float = 1.0
    margin_mm: float = 20.0
    bones: str = "skeleton"
    compression_mm: float | None = None
    tissue: TissueModel = field(default_factory=TissueModel)
    table: TableSettings = field(default_factory=TableSettings)
    pose: str | None = None
    placement: str = "learned"


def compression_depth(bmi: float) -> float:
    """How far the table presses into the body (mm): more for heavier subjects."""
    return float(np.clip(10.0 + 0.8 * (bmi - 22.0), 6.0, 25.0))


@dataclass
class PhantomData:
    """Everything one phantom holds before it is written (all geometry LPS mm)."""

    subject: Subject
    fit: PhenotypeFit
    tissues: BodyTissues  #: free (no table)
    mri_tissues: BodyTissues  #: prone on the MRI table
    dxa_tissues: BodyTissues  #: supine on the DXA table
    mri_table: dict[str, Any]
    dxa_table: dict[str, Any]
    mri: Image
    labels: LabelMap
    dxa: DxaScan
    dxa_masks: LabelMap
    composition: dict[str, Any]
    provenance: dict[str, Any]
    #: the true skeleton (``bones="skeleton"``): joint centres (mm), q, residuals (PlacedSkeleton.truth)
    skeleton: dict[str, Any] | None = None
    #: a posed phantom's pose truth (:func:`engine.phantom.pose.pose_truth`); None: lying pose
    pose: dict[str, Any] | None = None


def _as_progress(progress: Progress | Callable[[float, str], None] | None) -> Progress:
    if progress is None:
        return no_progress()
    return progress if isinstance(progress, Progress) else Progress(progress)


# -- compositing -----------------------------------------------------------------------------
def _bone_union(meshes: Sequence[Mesh], xs: NDArray, zs: NDArray) -> vx.Intervals:
    parts = [vx.intervals(m.vertices, m.faces, xs, zs, rule="parity") for m in meshes]
    return vx.union(parts) if parts else vx.Intervals(np.zeros(0, np.int64), np.zeros(0), np.zeros(0),
                                                      (len(zs), len(xs)))


def mri_fractions(t: BodyTissues, geometry: Geometry, shape: tuple[int, int, int],
                  supersample: tuple[int, int] = (2, 5), cancel: CancelToken | None = None
                  ) -> dict[str, NDArray[np.float32]]:
    """Material fractions (sum 1 per voxel): air, lung, fat_sat, fat_vat, fat_imat, lean,
    cortical, marrow on the grid (axial LPS)."""
    cancel = cancel or CancelToken()
    xs, zs = vx.sub_rays(geometry, shape, supersample)

    def frac(iv: vx.Intervals) -> NDArray[np.float32]:
        cancel.raise_if_cancelled()
        return vx.fractions(iv, geometry, shape, supersample)

    def mesh_frac(m: Mesh | None) -> NDArray[np.float32] | None:
        return None if m is None else frac(vx.intervals(m.vertices, m.faces, xs, zs))

    fb = mesh_frac(t.skin)
    fl = np.minimum(mesh_frac(t.lean), fb)
    fbone = np.minimum(frac(_bone_union(t.bones, xs, zs)), fb) if t.bones else np.zeros_like(fb)
    fmar = np.minimum(frac(_bone_union(t.marrow, xs, zs)), fbone) if t.marrow else np.zeros_like(fb)
    bone_in_lean = np.minimum(fbone, fl)
    inner = fl - bone_in_lean
    out: dict[str, NDArray[np.float32]] = {}
    rest = inner
    for name, m in (("lung", t.lungs), ("fat_vat", t.vat), ("fat_imat", t.imat)):
        f = mesh_frac(m)
        part = np.zeros_like(fb) if f is None else np.minimum(f, rest)
        out[name] = part
        rest = rest - part
    out["lean"] = rest
    out["fat_sat"] = np.maximum(fb - fl - (fbone - bone_in_lean), 0.0)
    out["cortical"] = fbone - fmar
    out["marrow"] = fmar
    out["air"] = 1.0 - fb
    return out


def labels_from_fractions(fr: dict[str, NDArray]) -> NDArray[np.uint8]:
    """Truth labels: the class (E, BT, LT, SAT, IMVAT) with the largest fraction."""
    stack = np.stack([fr["air"] + fr["lung"], fr["cortical"] + fr["marrow"], fr["lean"], fr["fat_sat"],
                      fr["fat_vat"] + fr["fat_imat"]])
    return np.argmax(stack, axis=0).astype(np.uint8)


def composition_from_fractions(fr: dict[str, NDArray], voxel_mm3: float) -> dict[str, float]:
    """Volumes (L) and masses (kg) of the tissues, and the body-fat percentage (by mass)."""
    litre = voxel_mm3 / 1e6
    vol = {k: float(v.sum(dtype=np.float64) * litre) for k, v in fr.items() if k != "air"}
    fat_l = vol["fat_sat"] + vol["fat_vat"] + vol["fat_imat"]
    mass = {"fat": fat_l * CLASS_DENSITY["fat"], "lean": vol["lean"] * CLASS_DENSITY["lean"],
            "lung": vol["lung"] * CLASS_DENSITY["lung"], "cortical": vol["cortical"] * CLASS_DENSITY["cortical"],
            "marrow": vol["marrow"] * CLASS_DENSITY["marrow"]}
    total = sum(mass.values())
    return {**{f"{k}_l": v for k, v in vol.items()}, **{f"{k}_kg": v for k, v in mass.items()},
            "body_l": sum(vol.values()), "mass_kg": total, "body_fat_percent": 100.0 * mass["fat"] / total}


def render_mri(t: BodyTissues, rng: np.random.Generator, spacing: Sequence[float] = (2.0, 2.0, 10.0),
               supersample: tuple[int, int] = (2, 5), margin_mm: float = 20.0,
               cancel: CancelToken | None = None) -> tuple[Image, LabelMap, dict[str, float]]:
    """(MRI image, truth labels, composition) of the tissues on an axial grid around the body."""
    v = t.skin.vertices
    geom, shape = vx.grid_for_bounds(v.min(0), v.max(0), spacing, margin_mm)
    fr = mri_fractions(t, geom, shape, supersample, cancel)
    comp = composition_from_fractions(fr, float(np.prod(geom.spacing)))
    labels = labels_from_fractions(fr)
    signal = t1_signal({"air": fr["air"], "lung": fr["lung"],
                        "fat": fr["fat_sat"] + fr["fat_vat"] + fr["fat_imat"], "muscle": fr["lean"],
                        "cortical": fr["cortical"], "marrow": fr["marrow"]})
    del fr
    nz, ny, nx = shape
    xs = (geom.origin[0] + geom.spacing[0] * np.arange(nx)).astype(np.float32)
    ys = (geom.origin[1] + geom.spacing[1] * np.arange(ny)).astype(np.float32)
    zs = (geom.origin[2] + geom.spacing[2] * np.arange(nz)).astype(np.float32)
    centre = 0.5 * (v.min(0) + v.max(0))
    half = np.maximum(0.5 * (v.max(0) - v.min(0)), 1.0)
    bx, by, bz = bias_field(rng, xs, ys, zs, centre, half)
    signal *= bz[:, None, None] * by[None, :, None] * bx[None, None, :]
    mri = to_int16(rician(signal, NOISE_SIGMA, rng))
    img = Image(mri, geom, name="Phantom T1 MRI", modality="MR",
                metadata={"description": "Phantom T1 whole body (prone)", "units": "arbitrary (T1-like)",
                          "position": "prone"})
    lab = LabelMap(labels, geom, LabelTable.named("tissues"), name="Tissues (truth)",
                   provenance={"method": "anatomical phantom ground truth (largest fraction per voxel)"})
    return img, lab, comp


def render_dxa(t: BodyTissues, rng: np.random.Generator, pixel_mm: float = 1.0, margin_mm: float = 20.0,
               cancel: CancelToken | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                                           NDArray[np.uint8], Geometry]:
    """(soft, bone) measured areal densities (g/cm^2), truth masks, and the coronal geometry."""
    cancel = cancel or CancelToken()
    v = t.skin.vertices
    lo, hi = v.min(0) - margin_mm, v.max(0) + margin_mm
    x0 = np.floor(lo[0] / pixel_mm) * pixel_mm
    z_top = np.ceil(hi[2] / pixel_mm) * pixel_mm
    nx = int(np.ceil((hi[0] - x0) / pixel_mm)) + 1
    nz = int(np.ceil((z_top - lo[2]) / pixel_mm)) + 1
    xs = x0 + pixel_mm * np.arange(nx)
    zs = z_top - pixel_mm * (nz - 1) + pixel_mm * np.arange(nz)  # ascending

    def length(m: Mesh | None) -> NDArray[np.float64]:
        cancel.raise_if_cancelled()
        if m is None:
            return np.zeros((nz, nx))
        return vx.lengths(vx.intervals(m.vertices, m.faces, xs, zs))

    lb = length(t.skin)
    ll = np.minimum(length(t.lean), lb)
    lbone = np.minimum(vx.lengths(_bone_union(t.bones, xs, zs)), lb) if t.bones else np.zeros_like(lb)
    lmar = np.minimum(vx.lengths(_bone_union(t.marrow, xs, zs)), lbone) if t.marrow else np.zeros_like(lb)
    inner = np.maximum(ll - lbone, 0.0)
    lung = np.minimum(length(t.lungs), inner)
    vat = np.minimum(length(t.vat), inner - lung)
    imat = np.minimum(length(t.imat), inner - lung - vat)
    lean = inner - lung - vat - imat
    sat = np.maximum(lb - lbone - inner, 0.0)
    cortical = lbone - lmar
    cm = 0.1
    soft_true = cm * ((sat + vat + imat) * SOFT_DENSITY["fat"] + lean * SOFT_DENSITY["muscle"]
                      + lung * SOFT_DENSITY["lung"] + cortical * SOFT_DENSITY["cortical"]
                      + lmar * SOFT_DENSITY["marrow"])
    mineral = cm * (cortical * MINERAL_DENSITY["cortical"] + lmar * MINERAL_DENSITY["marrow"])
    # image rows run from the top (superior) down
    soft, bone = dual_energy(soft_true[::-1], mineral[::-1], rng)
    masks = np.zeros((nz, nx), np.uint8)
    masks[lb[::-1] > 0.5] = 1
    masks[lbone[::-1] > 1.0] = 2
    y_mid = float(0.5 * (v[:, 1].min() + v[:, 1].max()))
    geom = coronal_geometry((pixel_mm, pixel_mm), origin=(float(xs[0]), y_mid, float(z_top)))
    return soft, bone, masks, geom


# -- one phantom ---------------------------------------------------------------------------------
def _press(t: BodyTissues, side: str, depth: float, settings: TableSettings, contact_z, progress, cancel
           ) -> tuple[BodyTissues, Compression]:
    meshes = t.all_meshes()
    comp = press_on_table([m.vertices for m in meshes], t.skin.vertices, t.skin.faces, side=side,
                          depth_mm=depth, settings=settings, contact_z=contact_z, progress=progress,
                          cancel=cancel)
    return t.with_vertices(comp.vertices), comp


def _table_info(comp: Compression, before: BodyTissues) -> dict[str, Any]:
    from ..body.measure import volume_mm3

    v0 = volume_mm3(before.skin.vertices, before.skin.faces)
    return {"side": comp.side, "table_y_mm": comp.table_y, "depth_mm": comp.depth_mm,
            "residual_mm": comp.residual_mm, "protrusion_history_mm": comp.history,
            "volume_change_percent": 100.0 * (volume_mm3(comp.vertices[0], before.skin.faces) / v0 - 1.0)}


def simulate_phantom(seed: int, index: int = 0, sex: str | None = None,
                     settings: PhantomSettings | None = None, model=None,  # type: ignore[no-untyped-def]
                     progress: Progress | Callable[[float, str], None] | None = None,
                     cancel: CancelToken | None = None, pose: str | None = None) -> PhantomData:
    """Compute phantom ``index`` of ``seed`` in memory (see the module docstring).

    ``pose`` overrides ``settings.pose`` when given (None: the lying pose, unchanged)."""
    from ..body.anny_model import anny_model
    from .bones import (ROUGH_PLACEMENT, SKELETON_PLACEMENT, draw_bone_residuals, rough_bones_in_body,
                        skeleton_bones_in_body)
    from .pose import check_pose
    from .subjects import fit_phenotype
    from .tissues import attach_bones, build_tissues

    cfg = settings or PhantomSettings()
    if pose is not None:
        cfg = replace(cfg, pose=pose)
    if cfg.bones not in ("skeleton", "rough", "none"):
        raise InputError(f"phantom bones must be 'skeleton', 'rough' or 'none', not {cfg.bones!r}")
    check_pose(cfg.pose)
    from ..skeleton.placement import PLACEMENTS

    if cfg.placement not in PLACEMENTS:
        raise InputError(f"a phantom's skeleton placement is one of {', '.join(PLACEMENTS)}, not {cfg.placement!r}")
    if cfg.pose is not None and cfg.bones == "rough":
        raise InputError("a posed phantom needs the skeleton bones (or none), not the rough placement")
    progress = _as_progress(progress)
    cancel = cancel or CancelToken()
    kids = seed_sequence(seed, index).spawn(5)  # 0: the subject (subjects.sample_subject)
    rng_tissue, rng_mri, rng_dxa, rng_bones = (np.random.default_rng(k) for k in kids[1:])
    subject = sample_subject(seed, index, sex)
    model = model or anny_model()
    progress(0.0, f"subject {index}: {subject.sex}, {subject.age_years:.0f} y, "
                  f"{subject.stature_mm:.0f} mm, {subject.weight_kg:.1f} kg")
    fit = fit_phenotype(subject, model, cancel)
    progress(0.08, "phenotype fitted")
    posing = None
    if cfg.pose is not None:
        from .pose import Posing

        posing = Posing(model, fit.phenotype, draw_bone_residuals(subject.sex, rng_bones),
                        np.random.default_rng(seed_sequence(seed, index).spawn(6)[5]), cfg.pose, cancel,
                        cfg.placement)
    free = build_tissues(subject, fit, rng_tissue, model=model, tm=cfg.tissue,
                         progress=progress.sub(0.08, 0.2), cancel=cancel, deform=posing)
    bones_note = "none"
    skeleton = None
    if posing is not None:
        if cfg.bones == "skeleton":
            skeleton = posing.placed
            free = attach_bones(free, skeleton.bones, cfg.tissue)
            bones_note = SKELETON_PLACEMENT
    elif cfg.bones == "skeleton":
        skeleton = skeleton_bones_in_body(model, fit.phenotype, free, draw_bone_residuals(subject.sex, rng_bones),
                                          cancel, cfg.placement)
        free = attach_bones(free, skeleton.bones, cfg.tissue)
        bones_note = SKELETON_PLACEMENT
    elif cfg.bones == "rough":
        free = attach_bones(free, rough_bones_in_body(free, subject.sex), cfg.tissue)
        bones_note = ROUGH_PLACEMENT
    progress(0.22, "bones placed")
    depth = cfg.compression_mm if cfg.compression_mm is not None else compression_depth(subject.bmi)
    j = free.joints
    # prone: trunk, thighs and shins rest on the table; head and feet are supported apart
    prone_z = (float(0.5 * (j["ankle.L"][2] + j["ankle.R"][2])) + 80.0, float(j["neck"][2]))
    mri_t, mri_c = _press(free, "anterior", depth, cfg.table, prone_z, progress.sub(0.22, 0.38), cancel)
    dxa_t, dxa_c = _press(free, "posterior", depth, cfg.table, None, progress.sub(0.38, 0.54), cancel)
    mri_info, dxa_info = _table_info(mri_c, free), _table_info(dxa_c, free)
    mri_info["contact_z_mm"] = list(prone_z)
    mri, labels, comp = render_mri(mri_t, rng_mri, cfg.mri_spacing, cfg.mri_supersample, cfg.margin_mm, cancel)
    progress(0.85, "MRI rendered")
    soft, bone, masks, dgeom = render_dxa(dxa_t, rng_dxa, cfg.dxa_pixel_mm, cfg.margin_mm, cancel)
    progress(0.97, "DXA rendered")
    facts = {"phantom": {"seed": subject.seed, "index": subject.index, "sex": subject.sex}}
    dxa = DxaScan(Image(soft.astype(np.float32)[None], dgeom, name="DXA soft tissue", modality="DXA",
                        metadata={"units": "g/cm^2"}),
                  Image(bone.astype(np.float32)[None], dgeom, name="DXA bone", modality="DXA",
                        metadata={"units": "g/cm^2"}),
                  sex=subject.sex, height_m=round(subject.stature_mm / 1000.0, 4),
                  weight_kg=round(subject.weight_kg, 2),
                  metadata={"units": "g/cm^2", "soft": "soft-tissue areal density",
                            "bone": "bone mineral areal density", "position": "supine",
                            "simulation": "dual-energy Beer-Lambert (40/70 keV) with Poisson noise, "
                                          "two-material decomposition", **facts})
    dxa_masks = LabelMap(masks[None], dgeom, LabelTable.named("dxa"), name="DXA masks (truth)",
                         provenance={"method": "anatomical phantom ground truth", **facts["phantom"]})
    labels.provenance.update(facts["phantom"])
    mri.metadata.update(facts)
    provenance = {"generator": "intus.engine.phantom.generate", "seed": int(seed), "index": int(index),
                  "bones": bones_note, "settings": _settings_dict(cfg),
                  **({"bone_length_residuals_mm": skeleton.residuals_mm} if skeleton is not None else {}),
                  "body_model": getattr(model, "name", "body")}
    pose_truth = None
    if posing is not None:
        pose_truth = posing.truth
        provenance["pose"] = cfg.pose
        dxa.metadata["pose"] = cfg.pose
    progress(1.0, "phantom ready")
    return PhantomData(subject, fit, free, mri_t, dxa_t, mri_info, dxa_info, mri, labels, dxa, dxa_masks,
                       comp, provenance, None if skeleton is None else skeleton.truth(), pose_truth)


def _settings_dict(cfg: PhantomSettings) -> dict[str, Any]:
    d = asdict(cfg)
    if d.get("pose") is None:  # the lying pose: the settings read as before the pose option
        d.pop("pose", None)
    if d.get("placement") == "learned":  # the default: read as before the placement option
        d.pop("placement", None)
    return json.loads(json.dumps(d, default=lambda o: list(o) if isinstance(o, tuple) else str(o)))


# -- on disk -------------------------------------------------------------------------------------
def write_phantom(data: PhantomData, folder: str | Path,
                  progress: Progress | Callable[[float, str], None] | None = None,
                  cancel: CancelToken | None = None) -> Study:
    """Write one phantom study folder (layout in the module docstring); returns the saved Study."""
    from pydicom.uid import generate_uid

    from ..atomic import write_text_atomic, write_with
    from ..io.dicom_write import write_dxa, write_series
    from ..io.mesh import write_mesh
    from ..io.nifti import write_image, write_labels
    from ..io.raster import write_png
    from .bones import merge_meshes

    progress = _as_progress(progress)
    cancel = cancel or CancelToken()
    root = Path(folder)
    if root.exists() and not root.is_dir():
        raise InputError("a phantom study needs a folder, but this is a file", root)
    root.mkdir(parents=True, exist_ok=True)
    s = data.subject
    patient = {"name": f"Phantom^{s.seed}^{s.index}", "id": f"INTUSPH{s.seed:05d}{s.index:03d}", "sex": s.sex,
               "height_m": round(s.stature_mm / 1000.0, 4), "weight_kg": round(s.weight_kg, 2),
               "age": s.age_years}
    study_uid = generate_uid(entropy_srcs=["intus-phantom", str(s.seed), str(s.index)])
    write_image(data.mri, root / "mri.nii.gz")
    cancel.raise_if_cancelled()
    write_series(data.mri, root / "mri_dicom", description="Phantom T1 whole body (prone)", modality="MR",
                 patient=patient, study_uid=study_uid, patient_position="HFP")
    progress(0.4, "MRI written")
    cancel.raise_if_cancelled()
    write_dxa(data.dxa, root / "dxa_dicom", patient=patient, study_uid=study_uid)
    write_png(data.dxa.soft, root / "dxa_soft.png")
    write_png(data.dxa.bone, root / "dxa_bone.png")
    progress(0.5, "DXA written")
    cancel.raise_if_cancelled()
    truth = root / "truth"
    write_labels(data.labels, truth / "tissues.nii.gz")
    write_labels(data.dxa_masks, truth / "dxa_masks.nii.gz")
    free, prone, supine = data.tissues, data.mri_tissues, data.dxa_tissues
    write_mesh(free.skin, truth / "body.ply")
    write_mesh(Mesh(prone.skin.vertices, prone.skin.faces, name="Body (MRI, prone)"), truth / "body_mri.ply")
    write_mesh(Mesh(supine.skin.vertices, supine.skin.faces, name="Body (DXA, supine)"), truth / "body_dxa.ply")
    files = {"mri_nifti": "mri.nii.gz", "mri_dicom": "mri_dicom", "dxa_dicom": "dxa_dicom",
             "dxa_soft_png": "dxa_soft.png", "dxa_bone_png": "dxa_bone.png",
             "truth_tissues": "truth/tissues.nii.gz", "truth_dxa_masks": "truth/dxa_masks.nii.gz",
             "truth_phantom": "truth/phantom.json", "truth_body": "truth/body.ply",
             "truth_body_mri": "truth/body_mri.ply", "truth_body_dxa": "truth/body_dxa.ply",
             "truth_compression": "truth/compression.npz"}
    arrays: dict[str, NDArray] = {
        "body_faces": free.skin.faces,
        "body_free": free.skin.vertices.astype(np.float32),
        "body_mri_displacement": (prone.skin.vertices - free.skin.vertices).astype(np.float32),
        "body_dxa_displacement": (supine.skin.vertices - free.skin.vertices).astype(np.float32)}
    study_meshes = [Mesh(prone.skin.vertices, prone.skin.faces, name="Body (MRI)", color=free.skin.color)]
    if free.bones:
        for tag, t in (("", free), ("_mri", prone), ("_dxa", supine)):
            write_mesh(merge_meshes(t.bones, "Bones"), truth / f"bones{tag}.ply")
            files[f"truth_bones{tag}"] = f"truth/bones{tag}.ply"
        bones_free = merge_meshes(free.bones, "Bones")
        arrays["bones_free"] = bones_free.vertices.astype(np.float32)
        arrays["bones_faces"] = bones_free.faces
        arrays["bones_mri_displacement"] = (merge_meshes(prone.bones, "b").vertices - bones_free.vertices).astype(np.float32)
        arrays["bones_dxa_displacement"] = (merge_meshes(supine.bones, "b").vertices - bones_free.vertices).astype(np.float32)
        study_meshes.append(merge_meshes(prone.bones, "Bones (MRI)"))
    for m in (free.lean, free.lungs, free.vat, free.imat):
        if m is not None:
            rel = f"truth/tissues/{m.name.lower().replace(' ', '_').replace('-', '_')}.ply"
            write_mesh(m, root / rel)
            files[f"truth_{Path(rel).stem}"] = rel
    write_with(truth / "compression.npz", lambda p: _savez(p, arrays))
    progress(0.75, "truth written")
    cancel.raise_if_cancelled()
    manifest = {
        "subject": s.to_dict(), "phenotype_fit": data.fit.to_dict(), "composition": data.composition,
        "tissue_info": free.info, "table_mri": data.mri_table, "table_dxa": data.dxa_table,
        "joints_free_mm": {k: np.asarray(v).tolist() for k, v in free.joints.items()},
        "bone_names": [b.name for b in free.bones], "skeleton": data.skeleton, "provenance": data.provenance,
        "deurenberg_body_fat_percent": deurenberg(s.bmi, s.age_years, s.sex)}
    if data.pose is not None:
        manifest["pose"] = data.pose
    write_text_atomic(truth / "phantom.json", json.dumps(manifest, indent=2, default=json_default))
    study = Study(name=f"Intus phantom (seed {s.seed}, subject {s.index})", images=[data.mri],
                  labels=[data.labels, data.dxa_masks], meshes=study_meshes, dxa=data.dxa, files=files,
                  provenance={**data.provenance, "subject": s.to_dict(),
                              # ground truth, hidden when the study is opened (app.model.layers.is_truth)
                              "truth_layers": [m.name for m in study_meshes] + [data.labels.name, data.dxa_masks.name]})
    study.save(root)
    progress(1.0, "phantom study written")
    return study


def _savez(path: Path, arrays: dict[str, NDArray]) -> None:
    with open(path, "wb") as fh:  # a file object: numpy must not append ".npz" to the temp name
        np.savez_compressed(fh, **arrays)


def deurenberg(bmi: float, age: float, sex: str) -> float:
    """Body-fat percentage predicted by Deurenberg et al. (1991): 1.2 BMI + 0.23 age - 10.8 male - 5.4."""
    return 1.2 * bmi + 0.23 * age - 10.8 * (1.0 if sex == "M" else 0.0) - 5.4


def generate(out_dir: str | Path, seed: int, sex: str | None = None, count: int = 1,
             progress: Progress | Callable[[float, str], None] | None = None,
             cancel: CancelToken | None = None, settings: PhantomSettings | None = None,
             pose: str | None = None) -> list[Study]:
    """Generate ``count`` phantom studies into ``out_dir/phantom_{seed}_{index:03d}``.

    ``pose``: None (the lying pose, or ``settings.pose``) or ``"random"`` (a seeded pose per
    subject, :mod:`engine.phantom.pose`).

    ``sex``: ``'female'``/``'male'`` (or ``F``/``M``) for all subjects, None for 50/50.
    ``progress`` is a :class:`~engine.jobs.Progress` or ``callback(fraction, message)``;
    ``cancel`` is checked between steps (raises :class:`~engine.errors.JobCancelled`; the
    subject being made is left incomplete, earlier ones stay). Returns the saved studies.
    """
    from .subjects import sample_subjects

    progress = _as_progress(progress)
    cancel = cancel or CancelToken()
    sex = normalise_sex(sex)
    subjects = sample_subjects(seed, count, sex)  # validates seed and count
    root = Path(out_dir)
    if root.exists() and not root.is_dir():
        raise InputError("phantoms are written into a folder, but this is a file", root)
    studies = []
    for i, _ in enumerate(subjects):
        p = progress.sub(i / count, (i + 1) / count)
        data = simulate_phantom(seed, i, sex, settings, progress=p.sub(0.0, 0.85), cancel=cancel, pose=pose)
        studies.append(write_phantom(data, root / f"phantom_{seed}_{i:03d}", p.sub(0.85, 1.0), cancel))
    return studies


def make_phantom_study(folder: str | Path, seed: int = 0, sex: str | None = None,
                       progress: Progress | Callable[[float, str], None] | None = None,
                       cancel: CancelToken | None = None) -> Study:
    """One phantom subject (index 0 of ``seed``) written straight into ``folder``: the demo
    study of ``intus demo`` and of the app's *Generate phantom* menu."""
    progress = _as_progress(progress)
    data = simulate_phantom(seed, 0, sex, progress=progress.sub(0.0, 0.8), cancel=cancel)
    return write_phantom(data, folder, progress=progress.sub(0.8, 1.0), cancel=cancel)
