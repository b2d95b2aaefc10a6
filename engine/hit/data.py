"""Training data for HIT: (study -> MRI, tissue labels, body fit) and point samples.

One **example** (:class:`Example`) is what the trainer and the benchmark need of a study:
the tissue label map (values E 0, BT 1, LT 2, SAT 3, IMVAT 4 on the MRI grid), the MRI
(optional, for the classical segmentation in the benchmark), the body fit (a
:class:`~engine.fitting.points.PointFit`: model surface ``S`` and tight fit ``f``, world LPS
mm) and the subject's sex. Where examples come from:

* :func:`phantom_example`: phantom ``index`` of ``seed`` (:func:`engine.phantom.generate.simulate_phantom`,
  :data:`PHANTOM_SETTINGS` by default). Its fit is the phantom's **known body**
  (:func:`phantom_truth_fit`): the Anny shape it was made from, in its lying pose, with the
  prone table surface as the tight fit -- not an MRI fit. Cached as NPZ under a cache folder
  (:func:`cache_dir`) so reruns do not simulate again;
* :func:`study_example`: a study folder (or :class:`~engine.study.Study`) with a 3-D MRI, a
  tissue label map on its grid (the table ``tissues``: any label named BT / LT / SAT / IMVAT)
  and a body fit (``study.fits``; a phantom folder's ``truth/``; otherwise the MRI fit is run,
  :func:`engine.fitting.run.fit_input`).

:func:`sample_points` draws training points from a label map: near class boundaries and
uniform in the body and its box, deterministically from a seed.
"""
from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage as ndi

from ..errors import InputError
from ..geometry import Geometry
from ..image import Image
from ..jobs import CancelToken, Progress, no_progress
from ..labels import LabelMap, LabelTable
from .prediction import CLASSES

log = logging.getLogger(__name__)

#: phantom settings of the default training cohort: 4 x 4 x 10 mm MRI, 6 mm tissue grid
#: (about 6-10 s per phantom on one core)
PHANTOM_SETTINGS = dict(mri_spacing=(4.0, 4.0, 10.0), mri_supersample=(1, 2), dxa_pixel_mm=4.0,
                        tissue_coarse_mm=6.0, table_grid_mm=10.0, table_gap_mm=10.0, table_outer=5)
CACHE_VERSION = 1


def cache_dir() -> Path:
    """Where simulated phantom examples are kept: ``$INTUS_HIT_CACHE`` or
    ``~/.cache/intus/hit_phantoms``."""
    env = os.environ.get("INTUS_HIT_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "intus" / "hit_phantoms"


def phantom_settings(**overrides: Any):  # type: ignore[no-untyped-def]
    """:class:`~engine.phantom.generate.PhantomSettings` of :data:`PHANTOM_SETTINGS` (+ overrides)."""
    from ..phantom.generate import PhantomSettings
    from ..phantom.table import TableSettings
    from ..phantom.tissues import TissueModel

    s = {**PHANTOM_SETTINGS, **overrides}
    return PhantomSettings(mri_spacing=tuple(s["mri_spacing"]), mri_supersample=tuple(s["mri_supersample"]),
                           bones=str(s.get("bones", "skeleton")),
                           dxa_pixel_mm=float(s["dxa_pixel_mm"]), tissue=TissueModel(coarse_mm=float(s["tissue_coarse_mm"])),
                           table=TableSettings(grid_mm=float(s["table_grid_mm"]), gap_mm=float(s["table_gap_mm"]),
                                               outer=int(s["table_outer"])))


@dataclass(eq=False)
class Example:
    """One subject for training / evaluation (module docstring). ``name`` identifies it;
    ``labels`` on the MRI grid; ``mri`` (may be None); ``fit`` a body fit (LPS mm); ``sex``
    ``"F"`` / ``"M"`` / None; ``long_bone_mask``: for phantoms, the voxels of HIT's BT bones
    (long bones + hip) among the truth's BT (None when unknown); ``info``: facts (seed, index)."""

    name: str
    labels: LabelMap
    fit: Any
    mri: Image | None = None
    sex: str | None = None
    info: dict[str, Any] = field(default_factory=dict)


# -- phantoms --------------------------------------------------------------------------------------
def phantom_truth_fit(model, phenotype: dict[str, float], free_vertices: NDArray, prone_vertices: NDArray,  # type: ignore[no-untyped-def]
                      pose: NDArray | None = None, model_vertices: bool = False,
                      metrics: dict[str, Any] | None = None):
    """The phantom's known body as a :class:`~engine.fitting.points.PointFit`: the body
    model with the phantom's phenotype in ``pose`` (default the phantom's lying pose; model
    placement, no translation); ``vertices`` = the free surface (``model_vertices``: the
    model's own surface in that pose instead), ``tight_vertices`` = the surface pressed on
    the MRI table (world LPS mm). Also :func:`engine.hit.truth.phantom_fit`'s core."""
    import torch

    from ..body.model import cpu_fit_mode
    from ..fitting.points import PointFit
    from ..phantom.tissues import lying_pose

    shape = model.shape_from_dict(phenotype)
    pose_t = lying_pose(model) if pose is None else torch.as_tensor(np.asarray(pose)[None], dtype=torch.float32)
    with cpu_fit_mode(1), torch.no_grad():
        out = model(shape, pose_t)
    full = {n: float(v) for n, v in zip(model.shape_names, shape[0].tolist())}
    verts = out.vertices[0].double().numpy() if model_vertices else np.asarray(free_vertices, float)
    return PointFit(model_name=model.name, shape=full,
                    pose=pose_t[0].double().numpy() if pose is None else np.asarray(pose, float),
                    translation_mm=np.zeros(3), transform=model.native_transform, vertices=verts,
                    joints=out.joints[0].double().numpy(), faces=np.asarray(model.faces, np.int64),
                    tight_vertices=np.asarray(prone_vertices, float),
                    metrics=metrics or {"source": "phantom truth (known shape, lying pose, prone table surface)"})


def _phantom_arrays(seed: int, index: int, settings_overrides: dict[str, Any], cancel: CancelToken) -> dict[str, Any]:
    from ..phantom.generate import _bone_union, simulate_phantom
    from ..segmentation.mri import HIP_BONE_NAMES, LONG_BONE_NAMES
    from ..phantom import voxelize as vx

    data = simulate_phantom(seed, index, settings=phantom_settings(**settings_overrides), cancel=cancel)
    lab = data.labels
    geom = lab.geometry
    t = data.mri_tissues
    xs, zs = vx.sub_rays(geom, lab.shape, (1, 1))
    groups = [[m for m in t.bones if m.name in LONG_BONE_NAMES | HIP_BONE_NAMES],
              [m for m in t.bones if m.name not in LONG_BONE_NAMES | HIP_BONE_NAMES]]
    f = np.stack([vx.fractions(_bone_union(g, xs, zs), geom, lab.shape, (1, 1)) for g in groups])
    # truth BT voxels that belong to HIT's BT bones (long bones + hip) rather than the others
    long_mask = (lab.array == 1) & (f[0] >= f[1])
    return {"labels": lab.array, "mri": data.mri.array.astype(np.int16), "affine": geom.affine,
            "phenotype": json.dumps(data.fit.phenotype), "sex": data.subject.sex,
            "free": data.tissues.skin.vertices.astype(np.float32), "prone": data.mri_tissues.skin.vertices.astype(np.float32),
            "long_bones": long_mask, "subject": json.dumps(data.subject.to_dict()),
            "composition": json.dumps(data.composition, default=float)}


def phantom_example(seed: int, index: int, *, cache: Path | None = None, model=None,  # type: ignore[no-untyped-def]
                    cancel: CancelToken | None = None, **settings_overrides: Any) -> Example:
    """Phantom ``index`` of ``seed`` as an :class:`Example` (simulated once, then read from
    ``cache``; default :func:`cache_dir`)."""
    from ..body.anny_model import anny_model

    cancel = cancel or CancelToken()
    cache = cache_dir() if cache is None else Path(cache)
    tag = "" if not settings_overrides else "_" + "_".join(f"{k}{v}" for k, v in sorted(settings_overrides.items()))
    path = cache / f"v{CACHE_VERSION}" / f"phantom_{seed}_{index:03d}{tag}.npz".replace(" ", "").replace(",", "x")
    arrays: dict[str, Any] | None = None
    if path.is_file():
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError):
            arrays = None
    if arrays is None:
        arrays = _phantom_arrays(seed, index, settings_overrides, cancel)
        path.parent.mkdir(parents=True, exist_ok=True)
        from ..atomic import write_with

        def w(tmp: Path) -> None:
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, **{k: np.asarray(v) for k, v in arrays.items()})

        write_with(path, w)
    geom = Geometry.from_affine(np.asarray(arrays["affine"], float))
    model = model or anny_model()
    fit = phantom_truth_fit(model, json.loads(str(arrays["phenotype"])), arrays["free"], arrays["prone"])
    labels = LabelMap(np.asarray(arrays["labels"], np.uint8), geom, LabelTable.named("tissues"),
                      name="Tissues (truth)")
    mri = Image(np.asarray(arrays["mri"]), geom, name="Phantom T1 MRI", modality="MR")
    info = {"seed": seed, "index": index, "subject": json.loads(str(arrays["subject"])),
            "composition": json.loads(str(arrays["composition"])), "long_bones": np.asarray(arrays["long_bones"], bool)}
    return Example(f"phantom_{seed}_{index:03d}", labels, fit, mri, str(arrays["sex"]), info)


def phantom_examples(seed: int, indices: Sequence[int], progress: Progress | None = None,
                     cancel: CancelToken | None = None, cache: Path | None = None, **overrides: Any) -> list[Example]:
    """:func:`phantom_example` for each index (progress per phantom)."""
    from ..body.anny_model import anny_model

    progress = progress or no_progress()
    model = anny_model()
    out = []
    for n, i in enumerate(indices):
        progress(n / max(len(indices), 1), f"phantom {seed}/{i} ({n + 1} of {len(indices)})")
        out.append(phantom_example(seed, int(i), cache=cache, model=model, cancel=cancel, **overrides))
    return out


# -- studies -----------------------------------------------------------------------------------------
def _tissue_labels(labels: Sequence[LabelMap], image: Image) -> LabelMap:
    """The study's tissue label map on the MRI's grid, with values remapped to E/BT/LT/SAT/IMVAT."""
    for lab in labels:
        if lab.shape != image.shape or not lab.geometry.isclose(image.geometry):
            continue
        names = {l.name.upper(): l.value for l in lab.table}
        if not {"LT", "SAT"} <= set(names):
            continue
        lut = np.zeros(256, np.uint8)
        for k, name in enumerate(CLASSES):
            if k and name in names:
                lut[names[name]] = k
        return LabelMap(lut[lab.array], lab.geometry, LabelTable.named("tissues"), name=lab.name)
    raise InputError(f"no tissue label map (labels named BT, LT, SAT, IMVAT) on the grid of {image.name!r}: "
                     "segment the MRI (intus segment) or correct one in the editor first")


def study_example(study_or_folder: Any, *, progress: Progress | None = None, cancel: CancelToken | None = None,
                  model=None) -> Example:  # type: ignore[no-untyped-def]
    """A study (folder or :class:`~engine.study.Study`) as an :class:`Example` (module docstring)."""
    from ..study import Study

    progress = progress or no_progress()
    cancel = cancel or CancelToken()
    study = study_or_folder if isinstance(study_or_folder, Study) else Study.load(study_or_folder)
    root = Path(getattr(study, "root", None) or (study_or_folder if not isinstance(study_or_folder, Study) else "."))
    images = [im for im in study.images if not im.is_2d]
    if not images:
        raise InputError("HIT training needs a 3-D MRI in each study", root)
    mri = images[0]
    truth = root / "truth" / "tissues.nii.gz"
    labels = None
    if truth.is_file():
        from ..io.nifti import read_labels

        t = read_labels(truth)
        if t.shape == mri.shape:
            labels = _tissue_labels([t], mri)
    if labels is None:
        labels = _tissue_labels(study.labels, mri)
    sex = None
    if study.dxa is not None and study.dxa.sex in ("F", "M"):
        sex = study.dxa.sex
    fit = None
    ph = root / "truth" / "phantom.json"
    if study.fits:
        fit = study.fits[0].fit
    elif ph.is_file() and (root / "truth" / "compression.npz").is_file():
        from ..body.anny_model import anny_model

        man = json.loads(ph.read_text())
        with np.load(root / "truth" / "compression.npz", allow_pickle=False) as z:
            free, disp = z["body_free"].astype(float), z["body_mri_displacement"].astype(float)
        fit = phantom_truth_fit(model or anny_model(), man["phenotype_fit"]["phenotype"], free, free + disp)
        sex = man.get("subject", {}).get("sex", sex)
    else:
        from ..fitting.run import fit_input

        progress(0.0, f"fitting the body to {mri.name} (no fit in the study)")
        fit = fit_input(study, kind="mri", progress=progress.sub(0.0, 1.0), cancel=cancel).fit
    return Example(str(getattr(study, "name", root.name)), labels, fit, mri, sex, {"folder": str(root)})


# -- points ------------------------------------------------------------------------------------------
def boundary_mask(labels: NDArray) -> NDArray[np.bool_]:
    """Voxels with a 6-neighbour of another class."""
    a = np.asarray(labels)
    m = np.zeros(a.shape, bool)
    for ax in range(3):
        d = np.diff(a, axis=ax) != 0
        sl_lo = [slice(None)] * 3
        sl_hi = [slice(None)] * 3
        sl_lo[ax] = slice(0, -1)
        sl_hi[ax] = slice(1, None)
        m[tuple(sl_lo)] |= d
        m[tuple(sl_hi)] |= d
    return m


def sample_points(labels: LabelMap, count: int, rng: np.random.Generator, boundary: float = 0.5,
                  body: float = 0.35) -> tuple[NDArray[np.float64], NDArray[np.uint8]]:
    """``count`` points (world LPS mm) and their classes from a label map: a ``boundary``
    share at voxels next to another class (and their neighbours), a ``body`` share uniform in
    the body (label > 0, dilated by one voxel), the rest uniform in the whole grid; each point
    jittered uniformly inside its voxel and labelled with that voxel's class."""
    a = labels.array
    bnd = ndi.binary_dilation(boundary_mask(a), iterations=1)
    inside = ndi.binary_dilation(a > 0, iterations=1)
    n_b = int(round(count * boundary))
    n_in = int(round(count * body))
    n_all = count - n_b - n_in
    picks = []
    for mask, n in ((bnd, n_b), (inside, n_in)):
        idx = np.flatnonzero(mask)
        if len(idx) and n:
            picks.append(idx[rng.integers(0, len(idx), n)])
    if n_all:
        picks.append(rng.integers(0, a.size, n_all))
    flat = np.concatenate(picks) if picks else np.zeros(0, np.int64)
    kji = np.stack(np.unravel_index(flat, a.shape), axis=1).astype(np.float64)
    cls = a.reshape(-1)[flat].astype(np.uint8)
    ijk = kji[:, ::-1] + rng.uniform(-0.5, 0.5, size=(len(flat), 3))
    return labels.geometry.index_to_world(ijk), cls
