"""The ``skel`` predictor: place, scale and pose the BSM skeleton inside a fitted body.

Input ``inputs["fitted_body"]`` (kind ``body_fit``; :func:`as_fitted_body` accepts each of
these):

* a :class:`~engine.fitting.base.BodyFit` (``DxaFit``, ``PointFit``, ``MeshFit``) or a
  ``BodyFitResult`` wrapping one, or the folder one was saved to (``fit.json`` +
  ``fit.npz``, as ``intus fit`` writes);
* a dict with ``model`` (``"anny"``), ``shape`` (``{phenotype: value}``) and either
  ``vertices`` ((N, 3) LPS mm) or ``mesh`` (an :class:`engine.mesh.Mesh` of the fitted
  body), or ``pose`` ((J, 3) axis-angle), ``transform`` (a ``WorldTransform`` or its dict)
  and ``translation_mm`` (with neither vertices nor pose: the body model's zero pose);
* a :class:`FittedBody`.

The body model's rig for that shape (:func:`engine.skeleton.rig.build_rig`) is fitted to
the body's posed surface (:func:`engine.skeleton.fit.fit_to_mesh`; vertex correspondence
when the surface has the model's topology, nearest points otherwise). Outputs:
``bone_meshes`` (posed, world LPS mm), ``joint_centres`` (``{BSM joint: (3,) mm}``),
``pose`` (``{DOF: value}``, rad / m), and besides: ``q`` (49,), ``skeleton`` (the
:class:`~engine.skeleton.placement.SubjectSkeleton`, placed in the body's world frame),
``skin`` (the rig's posed skin as a Mesh) and ``metrics`` (fit distances and times).
:func:`export_result` writes them (``.osim`` + ``.mot`` + meshes).

Published SKEL: with the setting ``model_file`` (:data:`MODEL_FILE`, "SKEL model file"; the
GUI's skel settings), ``SkelPredictor(published_model="skel_male.pkl")`` or
``inputs["skel_model"]`` set, the user's SKEL pickle is run through ``body-models``
(``pip install 'intus[skel-published]'``; :mod:`plugins.skel.published`). Given a
``fitted_body`` (any form above; its surface of any topology) SKEL is registered to the
body's surface, with the Intus BSM joint centres of the same body (the path above with the
rule-based placement, whose joints follow that surface; SKEL's 24 bones carry BSM's names) as
joint targets unless ``inputs["skel_joint_targets"]`` is
given (``{bone: (3,) mm}``, or ``False`` for none); ``inputs["skel_vertices"]`` (N, 3)
(+ ``skel_faces``) is fitted the same way, by vertex correspondence when it has SKEL's
vertex count. Without a surface it is posed from ``inputs["skel_betas"]`` (10,),
``inputs["skel_pose"]`` (``{DOF: rad}``, SKEL's 46 names) and
``inputs["skel_translation_mm"]`` (LPS). Outputs ``bone_meshes``, ``joint_centres``
(``{bone: (3,) mm}``), ``pose``, ``skin``, ``betas``, ``bone_scales`` and ``metrics``
(surface distances both ways, mm); :func:`export_result` writes the posed bones, SKEL's
parameters, the joints and the metrics. ``InputError`` when there is neither a surface
nor a pose or shape.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from numpy.typing import NDArray

from intus.engine.errors import InputError, ModelError
from intus.engine.fitting.base import BodyFit
from intus.engine.jobs import CancelToken, Progress
from intus.engine.mesh import Mesh
from intus.engine.predictors import ChoiceSetting, FileSetting


@dataclass
class FittedBody:
    """What the predictor needs of a fitted body: the model, its shape and the posed surface
    (world LPS mm); ``transform`` / ``translation_mm`` place the model (rotation part used
    to bring the surface into the rig's frame)."""

    model: str
    shape: dict[str, float]
    vertices: NDArray[np.float64] | None = None
    faces: NDArray[np.int64] | None = None
    pose: NDArray[np.float64] | None = None
    transform: Any = None
    translation_mm: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))


def _load_fit_folder(folder: Path) -> Any:
    """The body fit (DXA, MRI or mesh) saved in ``folder`` by ``intus fit`` or a study."""
    from intus.engine.fitting.store import load_fit

    if not (folder / "fit.json").is_file():
        raise InputError("not a fitted-body folder (no fit.json)", folder)
    return load_fit(folder)


def as_fitted_body(obj: Any) -> FittedBody:
    """Normalise the accepted input forms (see the module docstring)."""
    from intus.engine.body.model import WorldTransform
    from intus.engine.fitting.store import BodyFitResult

    if isinstance(obj, FittedBody):
        return obj
    if isinstance(obj, (str, Path)):
        obj = _load_fit_folder(Path(obj))
    if isinstance(obj, BodyFitResult):
        obj = obj.fit
    if isinstance(obj, BodyFit):
        return FittedBody(obj.model_name, dict(obj.shape), np.asarray(obj.vertices, float),
                          np.asarray(obj.faces, np.int64), np.asarray(obj.pose, float), obj.transform,
                          np.asarray(obj.translation_mm, float))
    if isinstance(obj, Mapping):
        d = dict(obj)
        model = str(d.get("model", d.get("model_name", "anny")))
        shape = d.get("shape", d.get("phenotype"))
        if not isinstance(shape, Mapping):
            raise InputError("the fitted body needs its shape as {phenotype: value} ('shape')")
        mesh = d.get("mesh")
        verts = d.get("vertices", None if mesh is None else mesh.vertices)
        faces = d.get("faces", None if mesh is None else mesh.faces)
        tr = d.get("transform")
        if isinstance(tr, Mapping):
            tr = WorldTransform.from_dict(tr)
        return FittedBody(model, {k: float(v) for k, v in shape.items()},
                          None if verts is None else np.asarray(verts, float),
                          None if faces is None else np.asarray(faces, np.int64),
                          None if d.get("pose") is None else np.asarray(d["pose"], float), tr,
                          np.asarray(d.get("translation_mm", np.zeros(3)), float))
    raise InputError(f"cannot read a fitted body from a {type(obj).__name__}")


def _body_model(name: str) -> Any:
    if name != "anny":
        raise ModelError(f"the skel predictor rigs the Anny body model, not {name!r}")
    from intus.engine.body.anny_model import anny_model
    return anny_model()


def body_models_available() -> bool:
    """Whether the ``body-models`` package (needed to *run* a published SKEL) is installed."""
    import importlib.util

    return importlib.util.find_spec("body_models") is not None


def check_model_file(path: Path) -> str | None:
    """The validator of the "SKEL model file" setting: ``path`` must be a SKEL pickle
    (:func:`plugins.skel.published.validate_pickle`, read with the restricted unpickler;
    ``InputError`` naming the file otherwise). Returns a warning when running it needs the
    missing ``body-models`` package."""
    from .published import INSTALL_HINT, validate_pickle

    validate_pickle(path)
    if not body_models_available():
        return f"{path.name} is set as the SKEL model, but running it needs the body-models package: {INSTALL_HINT}"
    return None


#: the published SKEL pickle (licensed, never shipped); unset: Intus's own BSM skeleton
MODEL_FILE = FileSetting(
    "model_file", "SKEL model file",
    help="A published SKEL pickle (skel_male.pkl / skel_female.pkl) to run instead of Intus's own BSM skeleton",
    filter="SKEL model (*.pkl);;All files (*)", validator=check_model_file, empty="Intus BSM skeleton")

#: which Intus skeleton (engine.skeleton.placement.place_skeleton's ``skeleton``)
SKELETON = ChoiceSetting(
    "skeleton", "Skeleton placement",
    help="Learned from ANSUR II (default) or the rule-based placement it corrects", default="learned",
    choices=(("learned", "learned from ANSUR II"),
             ("learned-lengths", "learned bone lengths and breadths only (no vertical shifts)"),
             ("learned-heights", "learned, with unbounded vertical shifts (ANSUR's bony heights; not anatomical)"),
             ("rules", "rule-based placement")))


def check_learned_model(path: Path) -> str | None:
    """The validator of the "Learned skeleton model" setting: ``path`` must be weights written
    by ``intus train skeleton`` (NPZ without pickled objects, for this skeleton vector)."""
    from intus.engine.skeleton.learned import LearnedSkeleton

    LearnedSkeleton.load(path)
    return None


#: a learned skeleton trained by ``intus train skeleton`` (``--model`` on ``intus predict``)
LEARNED_MODEL = FileSetting(
    "model", "Learned skeleton model",
    help="Weights written by 'intus train skeleton' (learned_skeleton.npz) to use instead of the shipped ones",
    filter="Learned skeleton (*.npz);;All files (*)", validator=check_learned_model,
    empty="shipped with Intus (resources/skeleton)")


class SkelPredictor:
    """BSM skeleton inside a fitted body (see the module docstring)."""

    name = "skel"
    title = "Biomechanical skeleton (SKEL-style BSM in the body)"
    inputs = ("fitted_body",)  # kind body_fit (its old name: also the key callers pass)
    outputs = ("bone_meshes", "joint_centres", "pose")
    settings = (MODEL_FILE, SKELETON, LEARNED_MODEL)

    def __init__(self, options: Any = None, published_model: str | Path | None = None,
                 pin_shoulders: bool = False) -> None:
        self.options = options
        self.published_model = published_model
        #: refit with the glenohumeral centres held where the scapulae at rest put them
        #: (:func:`pinned_shoulder_fit`; the OSSO chain sets it)
        self.pin_shoulders = pin_shoulders
        self._rigs: dict[tuple, Any] = {}
        self._published: Any = None

    def published(self, path: str | Path) -> Any:
        """The published SKEL of ``path`` (:class:`plugins.skel.published.PublishedSkel`, cached)."""
        from .published import PublishedSkel

        if self._published is None or self._published.path != Path(path):
            self._published = PublishedSkel(path)
        return self._published

    def export(self, result: Mapping[str, Any], folder: str | Path) -> dict[str, Any]:
        """Write a prediction to ``folder`` (see :func:`export_result`)."""
        return export_result(result, folder)

    def rig_for(self, model: Any, shape: Mapping[str, float], skeleton: str = "learned",
                model_path: Any = None) -> Any:
        """The rig of a shape (cached per predictor instance); ``skeleton``: the placement
        (``"learned"`` or ``"rules"``); ``model_path``: trained learned-skeleton weights."""
        from intus.engine.skeleton.rig import build_rig

        key = (model.name, tuple(sorted((k, round(float(v), 6)) for k, v in shape.items())), skeleton,
               str(model_path) if model_path else None)
        if key not in self._rigs:
            self._rigs.clear()  # one subject at a time
            self._rigs[key] = build_rig(model, dict(shape), skeleton=skeleton, model_path=model_path)
        return self._rigs[key]

    def check_settings(self, settings: Mapping[str, Any]) -> None:
        """A published SKEL file runs only with the body-models package (``ModelError``
        saying how to install it, or to go back to the Intus skeleton)."""
        p = settings.get(MODEL_FILE.key)
        if p is not None and not body_models_available():
            from .published import INSTALL_HINT

            raise ModelError(f"running the published SKEL ({Path(p).name}) needs the body-models package: "
                             f"{INSTALL_HINT}; or clear the {MODEL_FILE.label} to use the Intus skeleton")

    def predict(self, inputs: Mapping[str, Any], settings: Mapping[str, Any] | None = None,
                progress: Progress | None = None, cancel: CancelToken | None = None) -> dict[str, Any]:
        """Settings: ``model_file`` (a published SKEL pickle or ``None``), ``skeleton``
        (``"learned"``, the default, or ``"rules"``: the Intus skeleton's placement), ``model``
        (learned-skeleton weights from ``intus train skeleton``; ``None``: the shipped ones). The older call
        ``predict(inputs, progress, cancel)`` still works (``inputs["skel_model"]``)."""
        if isinstance(settings, Progress):  # the older predict(inputs, progress, cancel)
            settings, progress, cancel = None, settings, progress
        progress = progress or Progress()
        cancel = cancel or CancelToken()
        model_file = (settings or {}).get(MODEL_FILE.key) or inputs.get("skel_model", self.published_model)
        if model_file is not None:  # the user's published SKEL pickle (plugins/skel/published.py)
            return self._predict_published(Path(model_file), inputs, progress, cancel)
        if "fitted_body" not in inputs:
            raise ModelError("the skel predictor needs a fitted body")
        placement = SKELETON.check((settings or {}).get(SKELETON.key) or SKELETON.default)
        return self._predict_intus(as_fitted_body(inputs["fitted_body"]), progress, cancel, placement,
                                   (settings or {}).get(LEARNED_MODEL.key))

    def _predict_published(self, model_file: Path, inputs: Mapping[str, Any], progress: Progress,
                           cancel: CancelToken) -> dict[str, Any]:
        from .published import predict_published

        skel = self.published(model_file)
        run = dict(inputs)
        start = 0.05
        if inputs.get("fitted_body") is not None and inputs.get("skel_vertices") is None:
            body = as_fitted_body(inputs["fitted_body"])
            verts, faces = body_surface(body)
            run.update(skel_vertices=verts, skel_faces=faces)
            targets = inputs.get("skel_joint_targets")
            if targets is None and body.model == "anny":
                progress(0.02, "placing the Intus skeleton for SKEL's joint targets")
                # the rule placement: its joints follow the surface SKEL is fitted to (the learned
                # skeleton's follow ANSUR's bones, e.g. wrists ~60 mm beyond Anny's short forearms)
                intus = self._predict_intus(body, progress.sub(0.02, 0.4), cancel, "rules")
                targets, start = bone_joint_targets(intus), 0.4
            run["skel_joint_targets"] = targets or None
        progress(start, f"published SKEL of {model_file.name}")
        res = predict_published(skel, run, cancel, progress.sub(start, 1.0))
        progress(1.0, "published SKEL fitted" if res["metrics"] else "published SKEL posed")
        return res

    def _predict_intus(self, body: FittedBody, progress: Progress, cancel: CancelToken,
                       skeleton: str = "learned", model_path: Any = None) -> dict[str, Any]:
        from intus.engine.body.model import cpu_fit_mode
        from intus.engine.skeleton.fit import fit_to_mesh

        model = _body_model(body.model)
        progress(0.02, "placing the skeleton in the body")
        cancel.raise_if_cancelled()
        with cpu_fit_mode(1):
            rig = self.rig_for(model, body.shape, skeleton, model_path)
            cancel.raise_if_cancelled()
            verts, _ = body_surface(body, model)
            # the rig lives in the model's native placement: bring the surface there (rotation
            # of the fit's transform undone about the centroid), fit, and map the results back
            rot = np.eye(3) if body.transform is None else np.asarray(body.transform.rotation, float)
            native = np.asarray(model.native_transform.rotation, float)
            a = rot @ native.T  # rig frame -> body frame (rotation)
            c = verts.mean(0)
            local = (verts - c) @ a + c
            progress(0.3, "fitting the skeleton pose")
            fit = fit_to_mesh(rig, local, progress=progress.sub(0.3, 0.95), cancel=cancel)
            if self.pin_shoulders and len(local) == rig.n_vertices:
                fit = pinned_shoulder_fit(rig, local, fit.q, cancel)
        world = rig.skeleton.world
        t_new = a @ (world.translation_mm - c) + c
        placed = dataclasses.replace(rig.skeleton, world=type(world)(a @ world.rotation, t_new, world.scale))
        skin_local = rig.skin_mesh(fit.q, name="skel skin")
        skin = Mesh((skin_local.vertices - c) @ a.T + c, skin_local.faces, name="skel skin")
        bones = placed.bone_meshes(fit.q)
        joints = placed.joint_centres_mm(fit.q)
        progress(1.0, f"skeleton fitted: mean distance {fit.mean_mm:.1f} mm")
        return {"bone_meshes": bones, "joint_centres": joints, "pose": fit.pose, "q": fit.q,
                "skeleton": placed, "skin": skin, "metrics": {**fit.metrics(), "ik_residual_mm": rig.skeleton.ik_residual_mm}}


#: coordinates :func:`pinned_shoulder_fit` holds at the rig's rest values besides the
#: scapulae's: the forearms' pronation-supination, which a silhouette does not show (the body
#: fit's arm twist is an artefact of its reference pose; the rig fit turned it into 20-70
#: degrees of pronation against a humerus turned the other way on posed DXA phantoms)
PINNED_AT_REST = ("pro_sup_r", "pro_sup_l")


def pinned_shoulder_fit(rig: Any, target: NDArray, q: NDArray, cancel: CancelToken | None = None,
                        at_rest: tuple[str, ...] = PINNED_AT_REST) -> Any:
    """The rig fit :func:`engine.skeleton.fit.fit_to_mesh` again, warm from ``q`` (49,) with
    the scapula coordinates back at the rig's rest values, the glenohumeral centres
    (``acromial_r/l``) as joint targets where that pose puts them (with the pose-robust
    regressed joints of ``target``, (N, 3) mm of the rig's topology, in the rig's frame) and
    the coordinates ``at_rest`` held at their rest values. The vertex fit alone slides the
    scapulae with an arm moved away from the trunk: on posed DXA phantoms it protracted them
    ~17 degrees, the acromia 40-50 mm anterior of the truth (the phantom's own placement
    holds the same centres, :func:`engine.phantom.bones.skeleton_bones_in_body`). The
    scapulae stay free to turn (an arm raised far turns its scapula upward: holding them at
    rest cost 4 mm of the vertex fit on an Anny body with the arms raised 35 degrees)."""
    from intus.engine.skeleton.fit import COORDS, fit_to_mesh, regressed_joints

    idx = [i for i, c in enumerate(COORDS) if c.startswith("scapula_") or c in at_rest]
    q0 = np.array(q, float)
    q0[idx] = rig.q_rest[idx]
    held = rig.skeleton.joint_centres_mm(q0)
    targets = {**regressed_joints(rig, target), **{k: held[k] for k in ("acromial_r", "acromial_l") if k in held}}
    return fit_to_mesh(rig, target, q_init=q0, target_joints=targets, warm=True, cancel=cancel, hold=at_rest)


def body_surface(body: FittedBody, model: Any = None) -> tuple[NDArray[np.float64], NDArray[np.int64] | None]:
    """The fitted body's posed surface (world LPS mm) and its triangles (the body model's
    when the vertex count is the model's; ``None`` when unknown): its vertices, or the body
    model posed from its shape, pose (the model's zero pose when it has none: a body given by
    its shape alone, e.g. fitted to measurements) and placement."""
    import torch

    verts = body.vertices
    if verts is None:
        model = model or _body_model(body.model)
        pose = model.zero_pose() if body.pose is None else torch.as_tensor(body.pose[None], dtype=model.dtype)
        with torch.no_grad():
            out = model(model.shape_from_dict(body.shape), pose,
                        transform=body.transform,
                        translation_mm=torch.as_tensor(body.translation_mm[None], dtype=model.dtype))
        verts = out.vertices[0].double().numpy()
    verts = np.asarray(verts, float)
    faces = body.faces
    if faces is None and body.model == "anny":
        model = model or _body_model(body.model)
        if len(verts) == model.num_vertices:
            faces = np.asarray(model.faces, np.int64)
    return verts, None if faces is None else np.asarray(faces, np.int64)


def bone_joint_targets(result: Mapping[str, Any]) -> dict[str, NDArray[np.float64]]:
    """``{SKEL bone: (3,) mm}`` from an Intus prediction: each BSM bone's joint (the one that
    moves it) is SKEL's joint of the same bone (the patellae have none in SKEL)."""
    from intus.engine.skeleton.bsm import BSM_BONES

    tree = result["skeleton"].tree
    joints = result["joint_centres"]
    return {b: np.asarray(joints[j], float) for j, b in zip(tree.joint_names, tree.body_names)
            if b in BSM_BONES and j in joints}


def export_result(result: Mapping[str, Any], folder: str | Path, formats: Any = ("obj", "ply", "stl", "glb"),
                  name: str = "skel") -> dict[str, Any]:
    """Write a prediction: ``<name>.osim`` (+ ``Geometry/``), ``<name>.mot``, ``meshes/``
    (posed bones), ``joints.json`` and ``joints.csv`` (LPS mm) and ``metrics.json``; a published-SKEL prediction
    (no OpenSim model) writes ``meshes/``, ``skel_params.json`` (betas, pose in rad, the
    model file) and the two JSON files. Returns the paths."""
    from intus.engine.atomic import write_text_atomic
    from intus.engine.skeleton.export import export_skeleton, write_bone_meshes, write_points

    out = Path(folder)
    if "skeleton" in result:
        paths = export_skeleton(result["skeleton"], out, q=result["q"], formats=formats, name=name)
    else:
        paths = {"meshes": write_bone_meshes(result["bone_meshes"], out / "meshes", formats)}
        params = {"betas": np.asarray(result.get("betas", []), float).tolist(),
                  "pose_rad": {k: float(v) for k, v in result.get("pose", {}).items()},
                  "model_file": result.get("model_file")}
        write_text_atomic(out / "skel_params.json", json.dumps(params, indent=1))
        paths["params"] = out / "skel_params.json"
    joints = {k: np.asarray(v, float).round(3).tolist() for k, v in result["joint_centres"].items()}
    meta = {"frame": "LPS mm"}
    if "skeleton" in result:  # which point each joint is (engine/skeleton/export.py)
        meta["point"] = ("origin of each joint's child-side frame, as in the .osim; except "
                         "scapulothoracic_r/l: here the scapula's contact point on the thorax "
                         "ellipsoid, in the .osim the centre of the sphere the scapula turns about, "
                         "the contact distance further in along that joint frame's z axis")
    paths["joints"] = write_points(joints, out / "joints.json", meta)
    paths["joints_csv"] = write_points(joints, out / "joints.csv")
    write_text_atomic(out / "metrics.json", json.dumps(result.get("metrics", {}), indent=1, default=float))
    paths["metrics"] = out / "metrics.json"
    return paths
