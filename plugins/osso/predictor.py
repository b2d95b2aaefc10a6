"""The ``osso`` predictor: DXA -> masks -> body fit -> skeleton in the body -> refinement to
the bone mask -> bones, joints, landmarks, projection, agreement and metrics.

Input ``inputs["dxa"]`` (kind ``dxa``): a :class:`~engine.dxa.DxaScan`, a
:class:`~engine.study.Study` holding one, or a path :func:`engine.io.open_path` reads into
one (a DXA pair, a two-frame DICOM, a study folder). The chain (:func:`run_chain`):

1. the skin and bone masks M_S, M_B (:func:`engine.segmentation.dxa.dxa_masks`, OSSO's rule);
2. the body model fitted to M_S (:func:`engine.fitting.dxa.fit_dxa`);
3. the skeleton placed and posed in the fitted body (the ``skel`` predictor's Intus path:
   :func:`engine.skeleton.placement.place_skeleton`, learned by default, and the rig fit,
   refitted with the glenohumeral centres held where the scapulae at rest put them:
   :func:`plugins.skel.predictor.pinned_shoulder_fit`);
4. with the setting ``refine`` (default on), the bones refined to the bone region R_B
   (:func:`engine.osso.region.bone_region_mask`: the bone image above a low threshold; it
   holds M_B) by :func:`engine.osso.refine.refine_skeleton`: per bone group an in-plane rotation,
   translation and scale; depth kept, but for the forearms, which turn out of the image
   plane by the rise their foreshortening asks for: :func:`engine.osso.refine.forearm_depth`.

Outputs: ``bone_meshes`` (refined, world LPS mm), ``joint_centres`` (``{BSM joint: (3,) mm}``),
``label_map`` (the agreement map -- green prediction only, orange bone mask only, white both --
and the projected skeleton, one label per bone group, both on the DXA grid), ``landmarks_mm``
(the 43 bony landmarks, 3-D) and ``landmarks_px`` (their (column, row) on the DXA grid),
``metrics`` (:func:`engine.osso.metrics.projection_metrics` of the refined and the unrefined
skeleton, the body fit's IoU, the refinement's report, times) and, not saved with a study,
``skeleton`` + ``q`` (the placed kinematic skeleton and its pose), from which, with the
refinement's group transforms (``metrics["refinement"]["groups"]``), the ``.osim`` + ``.mot``
of the refined skeleton are built (:func:`refined_kinematic_skeleton`).
:func:`export_result` writes them.
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from intus.engine.dxa import DxaScan
from intus.engine.errors import InputError
from intus.engine.jobs import CancelToken, Progress
from intus.engine.predictors import BoolSetting, Input

#: refine the skeleton to the bone mask (off: the skeleton as placed in the fitted body)
REFINE = BoolSetting("refine", "Refine to the bone mask",
                     help="Fit each bone group's in-plane position, rotation and scale to the DXA bone mask",
                     default=True)


def _settings() -> tuple[Any, ...]:
    from intus.plugins.skel.predictor import LEARNED_MODEL, SKELETON

    return (REFINE, SKELETON, LEARNED_MODEL)


def as_dxa(obj: Any) -> tuple[DxaScan, Path | None]:
    """The DXA scan of ``obj`` (a DxaScan, a Study with one, or a path) and the path it was
    read from (``None`` for objects)."""
    from intus.engine.study import Study

    if isinstance(obj, DxaScan):
        return obj, None
    path = None
    if isinstance(obj, (str, Path)):
        from intus.engine.io import open_path

        path = Path(obj)
        obj = open_path(path)
    if isinstance(obj, Study):
        if obj.dxa is None:
            raise InputError("the input holds no DXA scan (OSSO needs the soft-tissue and bone images)", path)
        return obj.dxa, path
    raise InputError(f"OSSO needs a DXA scan, not a {type(obj).__name__}")


def projection_labelmap(bones: Any, geometry: Any, shape: tuple[int, int], name: str = "OSSO skeleton projection"):  # type: ignore[no-untyped-def]
    """The A-P projection of ``bones`` on the DXA grid as a label map ``(1, ny, nx)``: one
    label per bone group (:data:`engine.osso.groups.GROUPS`, value = index + 1), later groups
    over earlier ones where they overlap."""
    from intus.engine.labels import Label, LabelMap, LabelTable
    from intus.engine.osso.groups import GROUPS, grouped
    from intus.engine.osso.metrics import projection_mask

    bones = list(bones)
    arr = np.zeros(shape, np.uint8)
    members = grouped([m.name for m in bones])
    labels = []
    rng = np.random.default_rng(11)
    for v, g in enumerate(GROUPS, start=1):
        color = tuple(int(c) for c in rng.integers(60, 256, size=3))
        labels.append(Label(v, g.replace("_", " "), color))
        if g in members:
            arr[projection_mask([bones[i] for i in members[g]], geometry, shape)] = v
    return LabelMap(arr[None], geometry, LabelTable(labels), name=name,
                    provenance={"method": "osso-projection", "frame": "A-P orthographic projection"})


def run_chain(dxa: DxaScan, refine: bool = True, skeleton: str = "learned", model_path: Any = None,
              progress: Progress | None = None, cancel: CancelToken | None = None,
              refine_options: Any = None, keep_unrefined: bool = False) -> dict[str, Any]:
    """The OSSO chain on ``dxa`` (module docstring); ``keep_unrefined``: also return the
    unrefined bones as ``unrefined_bones`` (a list of meshes; the benchmark's baseline)."""
    from intus.engine.fitting.dxa import fit_dxa
    from intus.engine.osso.landmarks import bony_landmarks_mm, landmarks_2d
    from intus.engine.osso.metrics import agreement_labelmap, projection_mask, projection_metrics
    from intus.engine.osso.refine import refine_skeleton
    from intus.engine.osso.region import bone_region_mask
    from intus.engine.segmentation.dxa import dxa_masks
    from intus.plugins.skel.predictor import SkelPredictor

    progress = progress or Progress()
    cancel = cancel or CancelToken()
    times: dict[str, float] = {}
    t = time.monotonic()
    masks = dxa_masks(dxa, progress=progress.sub(0.0, 0.03), cancel=cancel)
    ms, mb = masks.array[0] >= 1, masks.array[0] == 2
    times["masks_s"] = time.monotonic() - t
    t = time.monotonic()
    fit = fit_dxa(ms, dxa.geometry, sex=dxa.sex, height_m=dxa.height_m, progress=progress.sub(0.03, 0.6),
                  cancel=cancel)
    times["body_fit_s"] = time.monotonic() - t
    t = time.monotonic()
    skel = SkelPredictor(pin_shoulders=True).predict(
        {"fitted_body": fit}, {"skeleton": skeleton, "model": model_path, "model_file": None},
        progress.sub(0.6, 0.7), cancel)
    times["skeleton_s"] = time.monotonic() - t
    bones, joints = skel["bone_meshes"], skel["joint_centres"]
    sp = np.asarray(dxa.geometry.spacing, float)
    spacing_rc = (sp[1], sp[0])
    shape = mb.shape
    before = projection_metrics(projection_mask(bones, dxa.geometry, shape), mb, spacing_rc)
    report: dict[str, Any] = {}
    refined_bones, refined_joints = bones, joints
    if refine:
        t = time.monotonic()
        region = bone_region_mask(dxa.bone.array[0], ms, mb)
        r = refine_skeleton(bones, joints, mb, dxa.geometry, ms, refine_options, progress.sub(0.7, 0.95), cancel,
                            skin_surface=fit.mesh(), bone_region=region)
        times["refine_s"] = time.monotonic() - t
        refined_bones, refined_joints, report = r.bones, r.joint_centres, r.metrics()
        report["bone_region_px"] = int(region.sum())
    proj = projection_labelmap(refined_bones, dxa.geometry, shape)
    after = projection_metrics(proj.array[0] > 0, mb, spacing_rc)
    agree = agreement_labelmap(proj.array[0] > 0, mb, dxa.geometry, provenance={
        "method": "osso-agreement", "refined": bool(refine), **{k: after[k] for k in ("intersection_ratio", "hd_px")}})
    lm = bony_landmarks_mm(refined_bones)
    progress(1.0, f"OSSO: {after['intersection_ratio']:.1f} % of the bone mask covered, HD {after['hd_px']:.1f} px")
    metrics = {**after, "refined": bool(refine), "unrefined": before, "body_fit_iou": float(fit.iou),
               "refinement": report, "times_s": times, "pixel_spacing_mm": list(spacing_rc),
               "bone_mask_source": masks.provenance.get("method", "dxa-osso")}
    out = {"bone_meshes": refined_bones, "joint_centres": refined_joints, "label_map": [agree, proj],
           "landmarks_mm": lm, "landmarks_px": landmarks_2d(lm, dxa.geometry), "metrics": metrics,
           "skeleton": skel["skeleton"], "q": skel["q"], "body_fit": fit}
    if keep_unrefined:
        out["unrefined_bones"] = bones
    return out


class OssoPredictor:
    """The skeleton from a DXA scan, refined to its bone mask (see the module docstring)."""

    name = "osso"
    title = "OSSO: skeleton from a DXA scan (refined to the bone mask)"
    inputs = (Input("dxa", "dxa", help="the whole-body DXA scan (soft-tissue and bone images)"),)
    outputs = ("bone_meshes", "joint_centres", "label_map")

    def __init__(self) -> None:
        self.settings = _settings()

    def predict(self, inputs: Mapping[str, Any], settings: Mapping[str, Any] | None = None,
                progress: Progress | None = None, cancel: CancelToken | None = None) -> dict[str, Any]:
        """Settings: ``refine`` (bool, default on), ``skeleton`` (``"learned"`` / ``"rules"``),
        ``model`` (learned-skeleton weights; ``None``: the shipped ones)."""
        if "dxa" not in inputs:
            raise InputError("the osso predictor needs a DXA scan")
        s = dict(settings or {})
        dxa, path = as_dxa(inputs["dxa"])
        out = run_chain(dxa, bool(s.get("refine", REFINE.default)), s.get("skeleton") or "learned", s.get("model"),
                        progress, cancel)
        if path is not None:
            out["source_path"] = str(path)
        return out

    def export(self, result: Mapping[str, Any], folder: str | Path) -> dict[str, Any]:
        return export_result(result, folder)

    def opensim(self, result: Mapping[str, Any]) -> tuple[Any, np.ndarray]:
        """What the GUI's "Export scaled OpenSim model" writes: the refined skeleton."""
        return refined_kinematic_skeleton(result)


def refined_kinematic_skeleton(result: Mapping[str, Any]) -> tuple[Any, np.ndarray]:
    """The refined skeleton of an OSSO ``result`` as a kinematic skeleton and its pose (49,)
    (:func:`engine.osso.kinematic.refined_skeleton` of its ``skeleton``, ``q``, the
    refinement's group transforms -- ``group_transforms`` if given, else the refinement
    report's ``groups``; none without the refinement -- and ``joint_centres``): what the
    ``.osim`` + ``.mot`` are written from."""
    from intus.engine.osso.kinematic import refined_skeleton

    transforms = result.get("group_transforms")
    if transforms is None:
        transforms = (result.get("metrics") or {}).get("refinement", {}).get("groups", {})
    return refined_skeleton(result["skeleton"], np.asarray(result["q"], float).reshape(-1), transforms,
                            result["joint_centres"])


def export_result(result: Mapping[str, Any], folder: str | Path, formats: Any = ("obj", "ply", "stl", "glb")
                  ) -> dict[str, Any]:
    """Write an OSSO prediction into ``folder``: ``meshes/`` (the refined bones in each of
    ``formats``, LPS mm), ``joints.json`` / ``joints.csv`` (refined joint centres, LPS mm),
    ``landmarks.json`` (3-D, LPS mm) and ``landmarks_2d.json`` (DXA (column, row) pixels),
    ``projection.nii.gz`` (the projected skeleton by bone group) and ``agreement.nii.gz``,
    ``projection.dcm`` (a DICOM-SEG on the DXA images, when the input was DICOM),
    ``metrics.json``, and ``osso.osim`` + ``osso.mot``: the refined skeleton as an OpenSim
    model and its pose (:func:`engine.osso.kinematic.refined_skeleton`: the groups' scales in
    the bones, their in-plane moves in the pose where a joint can make them and in the joint
    offsets where not; the model's frame is the DXA's LPS frame in OpenSim axes and metres,
    so the model posed by the ``.mot`` lands on the refined bones and its joint centres on
    ``joints.json``). Returns the paths."""
    from intus.engine.atomic import write_text_atomic
    from intus.engine.io.nifti import write_labels
    from intus.engine.skeleton.export import write_bone_meshes, write_mot, write_osim, write_points

    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Any] = {"meshes": write_bone_meshes(result["bone_meshes"], out / "meshes", formats)}
    joints = {k: np.asarray(v, float) for k, v in result["joint_centres"].items()}
    paths["joints"] = write_points(joints, out / "joints.json", {"point": "BSM joint centres after the refinement"})
    paths["joints_csv"] = write_points(joints, out / "joints.csv")
    paths["landmarks"] = write_points(result.get("landmarks_mm", {}), out / "landmarks.json",
                                      {"point": "bony landmarks (engine.skeleton.bony) on the refined bones"})
    lm2 = {k: [float(x) for x in np.asarray(v, float)] for k, v in result.get("landmarks_px", {}).items()}
    write_text_atomic(out / "landmarks_2d.json", json.dumps({"frame": "DXA pixel (column, row)", "landmarks": lm2},
                                                            indent=1))
    paths["landmarks_2d"] = out / "landmarks_2d.json"
    agree, proj = result["label_map"]
    write_labels(proj, out / "projection.nii.gz")
    write_labels(agree, out / "agreement.nii.gz")
    paths["projection"], paths["agreement"] = out / "projection.nii.gz", out / "agreement.nii.gz"
    src = result.get("source_path")
    if src is not None:
        from intus.engine.io.labels import write_dicom_seg

        try:
            paths["projection_seg"] = write_dicom_seg(proj, out / "projection.dcm", src, deidentify=True)
        except InputError as e:  # not a DICOM input, or no source image of the DXA's size
            paths["projection_seg_skipped"] = str(e)
    write_text_atomic(out / "metrics.json", json.dumps(result.get("metrics", {}), indent=1, default=float))
    paths["metrics"] = out / "metrics.json"
    if result.get("skeleton") is not None:
        skeleton, q = refined_kinematic_skeleton(result)
        paths["osim"] = write_osim(skeleton, out / "osso.osim", name="osso", exact_at=q)
        paths["mot"] = write_mot(out / "osso.mot", q[None], name="osso")
    return paths
