"""The ``hit`` predictor: tissues (E, BT, LT, SAT, IMVAT) of a body from its fit and MRI grid.

Inputs: ``mri`` (a 3-D :class:`~engine.image.Image`: the grid the tissues are predicted on)
and ``fitted_body`` (a :class:`~engine.fitting.base.BodyFit`, optional: without one the body
is fitted to the MRI first, :func:`engine.fitting.run.fit_input`, about a minute). Either may
also be a path: a study folder (its first 3-D image, its latest fit), a fit folder
(``fit.json``; then there is no MRI and the grid is the mm grid) or an image file -- what
``intus predict hit FIT_OR_STUDY`` passes to both.

Settings: ``model`` (weights written by ``intus train hit``; default the shipped
``resources/hit/hit_tissues.npz``), ``grid`` (``"mri"``: the MRI's voxels, ``"mm"``: an
axial grid of ``spacing_mm`` around the body), ``spacing_mm``, ``meshes`` (tissue surfaces).

Outputs (:func:`engine.hit.infer.predict_tissues`): ``label_map`` (the tissues as a label
map), ``meshes`` (one surface per body class, l_k = 0.5), what
:func:`engine.hit.products.extras` adds (``uncertainty``: a graded overlay where the two
likeliest classes are close; ``dxa_thickness`` with the optional ``dxa`` input),
``volumes_l``, ``fractions``, ``metrics`` (timings, points evaluated) and ``tissues`` (the
:class:`~engine.hit.prediction.TissuePrediction`, not saved with a study).
:func:`export_result` writes ``tissues.nii.gz``, ``tissues.seg.nrrd``, ``tissues.dcm`` (a DICOM-SEG
on the source MRI series, its identifiers pseudonymised, when the input was a DICOM series or a
study holding it and the grid is the MRI's), ``meshes/`` (each tissue surface as OBJ, PLY and
STL, all of them in one ``tissues.glb``; LPS mm) and
:func:`engine.hit.products.write_products`' probability maps, uncertainty and volumes
(JSON / CSV).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from intus.engine.errors import InputError
from intus.engine.image import Image
from intus.engine.jobs import CancelToken, Progress
from intus.engine.predictors import BoolSetting, ChoiceSetting, FileSetting, Input, NumberSetting


def check_model(path: Path) -> str | None:
    """Validator of the "HIT model" setting: weights written by ``intus train hit``."""
    from intus.engine.hit.network import TissueNet

    TissueNet.load(path)
    return None


MODEL = FileSetting("model", "HIT model", help="Weights written by 'intus train hit' (hit_tissues.npz) "
                    "to use instead of the shipped ones", filter="HIT model (*.npz);;All files (*)",
                    validator=check_model, empty="shipped with Intus (resources/hit)")
GRID = ChoiceSetting("grid", "Grid", help="Predict on the MRI's voxels or on an axial mm grid around the body",
                     default="mri", choices=(("mri", "the MRI's grid"), ("mm", "mm grid around the body")))
SPACING = NumberSetting("spacing_mm", "mm grid spacing", help="Voxel size of the mm grid", default=2.0,
                        minimum=0.5, maximum=20.0, unit="mm", decimals=1)
MESHES = BoolSetting("meshes", "Tissue meshes", help="Marching-cubes surfaces of the tissues", default=True)


def _resolve(value: Any) -> tuple[Image | None, Any]:
    """(MRI, fit) from a path or an object (module docstring)."""
    from intus.engine.fitting.base import BodyFit
    from intus.engine.fitting.store import BodyFitResult

    if isinstance(value, BodyFitResult):
        return None, value.fit
    if isinstance(value, (BodyFit,)):
        return None, value
    if isinstance(value, Image):
        return value, None
    if isinstance(value, (str, Path)):
        p = Path(value)
        if (p / "fit.json").is_file():
            from intus.engine.fitting.store import load_fit

            return None, load_fit(p)
        from intus.engine.io import open_path
        from intus.engine.study import Study

        obj = open_path(p)
        if isinstance(obj, Study):
            images = [im for im in obj.images if not im.is_2d]
            fit = obj.fits[-1].fit if obj.fits else None
            return (images[0] if images else None), fit
        if isinstance(obj, Image):
            return obj, None
        raise InputError("HIT needs a study, an MRI volume or a body-fit folder", p)
    if value is None:
        return None, None
    raise InputError(f"HIT cannot use a {type(value).__name__} as its input")


class HitPredictor:
    """HIT tissues (module docstring)."""

    name = "hit"
    title = "Tissues from the body shape (HIT)"
    inputs = (Input("mri", "mri", label="the MRI (grid of the tissues)"),
              Input("fitted_body", "body_fit", help="the body fitted to this MRI (fitted first when absent)",
                    optional=True),
              Input("dxa", "dxa", help="a DXA scan to project the tissue thickness onto", optional=True))
    outputs = ("label_map", "meshes")
    settings = (MODEL, GRID, SPACING, MESHES)

    def export(self, result: Mapping[str, Any], folder: str | Path) -> dict[str, Any]:
        return export_result(result, folder)

    def predict(self, inputs: Mapping[str, Any], settings: Mapping[str, Any] | None = None,
                progress: Progress | None = None, cancel: CancelToken | None = None) -> dict[str, Any]:
        from intus.engine.hit.infer import load_model, mm_grid, predict_tissues

        progress = progress or Progress()
        cancel = cancel or CancelToken()
        settings = dict(settings or {})
        mri, fit = _resolve(inputs.get("mri"))
        mri2, fit2 = _resolve(inputs.get("fitted_body")) if inputs.get("fitted_body") is not inputs.get("mri") else (None, None)
        mri, fit = mri or mri2, fit2 or fit
        if fit is None and mri is None:
            raise InputError("HIT needs an MRI or a fitted body")
        net = load_model(settings.get(MODEL.key))
        start = 0.0
        if fit is None:
            from intus.engine.fitting.run import fit_input

            progress(0.0, "fitting the body to the MRI (no body fit given)")
            fit = fit_input(mri, kind="mri", progress=progress.sub(0.0, 0.5), cancel=cancel).fit
            start = 0.5
        grid = settings.get(GRID.key) or GRID.default
        note = ""
        if grid == "mri" and mri is None:
            grid, note = "mm", "no MRI given: predicted on the mm grid"
        if grid == "mri":
            geometry, shape = mri.geometry, mri.shape
        else:
            geometry, shape = mm_grid(fit, float(settings.get(SPACING.key) or SPACING.default))
        sex = None
        md = getattr(mri, "metadata", None) or {}
        ph = md.get("phantom") if isinstance(md, dict) else None
        if isinstance(ph, dict) and ph.get("sex") in ("F", "M"):
            sex = ph["sex"]
        pred = predict_tissues(net, fit, geometry, shape, sex=sex,
                               meshes=bool(settings.get(MESHES.key, True) if settings.get(MESHES.key) is not None else True),
                               progress=progress.sub(start, 1.0), cancel=cancel)
        from intus.engine.hit.products import extras

        dxa = inputs.get("dxa")
        dxa = dxa if dxa is not None and hasattr(dxa, "soft") else None
        metrics = {k: v for k, v in pred.info.items() if k != "levels"}
        metrics.update({"grid": grid, **({"note": note} if note else {})})
        out = {"label_map": pred.labels, "meshes": list(pred.meshes.values()), **extras(pred, dxa),
               "volumes_l": pred.volumes_l, "fractions": pred.fractions, "metrics": metrics, "tissues": pred}
        src = inputs.get("mri")
        if isinstance(src, (str, Path)) and grid == "mri":  # a DICOM-SEG export references its series
            out["source_path"] = str(src)
        return out


def export_result(result: Mapping[str, Any], folder: str | Path, formats: Any = ("obj", "ply", "stl", "glb")
                  ) -> dict[str, Any]:
    """Write a HIT prediction (module docstring); the tissue meshes in each of ``formats``
    (``meshes/<tissue>.<ext>``, one ``meshes/tissues.glb``); returns the files written by output."""
    from dataclasses import replace

    from intus.engine.io.labels import write_labels_any
    from intus.engine.skeleton.export import write_bone_meshes

    root = Path(folder)
    root.mkdir(parents=True, exist_ok=True)
    written: dict[str, Any] = {}
    lab = result["label_map"]
    written["label_map"] = [str(write_labels_any(lab, root / "tissues.nii.gz")),
                            str(write_labels_any(lab, root / "tissues.seg.nrrd"))]
    pred = result.get("tissues")
    if pred is not None:  # probability maps, uncertainty, volumes (engine.hit.products)
        from intus.engine.hit.products import write_products

        for key, paths in write_products(pred, root).items():
            written[key] = [str(x) for x in paths]
    tissues = [replace(m, name=m.name.replace("HIT ", "").replace(" ", "_")) for m in result.get("meshes") or []]
    written["meshes"] = ([str(p) for p in write_bone_meshes(tissues, root / "meshes", formats, glb_name="tissues")]
                         if tissues else [])
    src = result.get("source_path")
    if src is not None:  # a DICOM-SEG on the source MRI series, identifiers pseudonymised
        from intus.engine.io.labels import write_dicom_seg

        try:
            written["label_map_dicom_seg"] = [str(write_dicom_seg(lab, root / "tissues.dcm", src, deidentify=True))]
        except InputError as e:  # not DICOM, or no series on the label map's grid
            written["label_map_dicom_seg_skipped"] = str(e)
    return written
