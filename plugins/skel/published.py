"""The published SKEL model (``skel_male.pkl`` / ``skel_female.pkl``), run through the
Apache-2.0 ``body-models`` package (optional extra ``intus[skel-published]``).

The licensed files are never shipped: the user points to one
(``SkelPredictor(published_model=path)`` or ``inputs["skel_model"] = path``).

SKEL's native frame is OpenSim's (m; +X anterior, +Y up, +Z right); outputs are converted
to the Intus world (LPS mm, :func:`engine.skeleton.geometry.opensim_to_lps`).

**Skin and joints** are body-models' (thesis eq. 4.5-4.7). **Bones** (eq. 4.8, 4.9) are
posed here, as body-models stops at the joint frames: each template bone vertex ``v``
(``skel_template_v``, zero shape, zero pose) is taken into its bone's unposed frame (parent
joint ``J_k(0)`` at the origin), scaled and aligned there, and posed by the joint frame
``G_k(beta, q)``::

    M_k = G_k(beta, q) @ [A_k(beta) S_k(beta) | 0] @ T(-J_k(0)),   v' = sum_k W[v, k] M_k v

``W`` = ``skel_weights`` (boolean per bone, interpolated on the spine and rib cage as in
eq. 4.8; rows normalised, ``skel_weights_rigid`` where a row is empty). The per-bone scale
``s(J(beta))`` comes from the regressed rest joints ``J(beta)`` (:class:`BoneScaling`):

* a bone with a far end (:data:`AXIS_END`: femur -> knee, tibia -> ankle, humerus -> elbow,
  ulna and radius -> wrist, lumbar -> thorax, ...) is scaled isotropically by the ratio ``r``
  of its shaped to its template parent-to-far-end distance, and turned by ``A_k`` (the
  shortest rotation from the template's to the shaped direction), so that both its joints
  stay on the shaped joints;
* the pelvis and thorax (:data:`WIDTH_PAIR`) are scaled per axis in a frame of their own:
  along their axis (pelvis -> lumbar, thorax -> head) by that length ratio, laterally by the
  ratio of the hip (shoulder-blade) joint distance, antero-posteriorly by the mean of the two;
* leaf bones (toes, hands, head) and bones whose far end is closer than 1 cm take their
  parent's mean factor, isotropically;
* every factor is clamped to [0.5, 2].

At the zero shape every ``M_k`` is ``G_k(0, q) G_k(0, 0)^-1``, so the template is reproduced
exactly at the zero pose. The thesis defines ``s(J(beta))`` only as "a per-bone 3-D scaling
factor defined by the regressed joint locations, namely the limb lengths": the rule above
is ours (the published SKEL code is non-commercial and not used).

**Fits.** :func:`fit_to_vertices` fits shape, pose and global transform to a surface of
SKEL's topology (vertex correspondence). :func:`fit_to_surface` registers SKEL's skin to a
surface of any topology (an Anny fitted body, a scan; LPS mm, patient frame, so the body is
upright along S and faces A): SKEL starts at the surface's bounding-box centre (or the
joint targets' centroid); with joint targets (the Intus BSM joint centres of the same body:
SKEL's 24 bones carry BSM's names) LBFGS first fits shape, pose and global transform to
them alone; then rounds of LBFGS (2 with the pose held, 8 with everything free, then more at
the final robust scale until a round lowers the energy by less than 0.2 %, at most 24) on symmetric
point-to-plane distances (:class:`engine.fitting.points.SurfaceTerms`: target samples ->
SKEL surface and SKEL vertices -> target, nearest compatible pairs rebuilt each round,
robust Geman-McClure weights annealed from 150 to 10 mm, pairs over 150 mm or with normals
over 60 degrees apart dropped), Gaussian priors on betas and pose, the joint targets kept
with a small weight. Metrics: exact point-to-triangle distances both ways (mean, p95, max,
mm). Without joint targets a strongly bent limb (an elbow flexed by more than about 45
degrees) can stay in a local minimum; the predictor supplies the targets for fitted bodies.

Checked only on stand-in pickles with SKEL's structure (``tests/plugins/skel``: a
tetrahedron per bone, and a human one built from Anny and the BSM rig), never on the
licensed files: the stand-ins' DOF axes, bone frames and shape spaces are ours, so values
(and how well the rule above suits SKEL's own bone meshes) are untested on the real model.
"""
from __future__ import annotations

import contextlib
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from intus.engine.errors import InputError, ModelError
from intus.engine.mesh import Mesh
from intus.engine.skeleton.bsm import POSE_DOF
from intus.engine.skeleton.geometry import opensim_to_lps

#: keys of a SKEL pickle that body-models reads
REQUIRED_KEYS: tuple[str, ...] = (
    "skin_template_v", "skin_template_f", "shapedirs", "posedirs", "skin_weights", "J_regressor_osim",
    "J_regressor", "osim_kintree_table", "skel_template_v", "skel_template_f", "skel_weights",
    "skel_weights_rigid", "apose_rel_transfo", "per_joint_rot", "bone_names",
)
INSTALL_HINT = "pip install 'intus[skel-published]'"
NUM_BETAS = 10


def _import_body_models() -> Any:
    try:
        from body_models.skel.torch import SKEL
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ModelError(f"running the published SKEL needs the body-models package ({INSTALL_HINT})") from exc
    return SKEL


_BODY_MODELS_IO = threading.Lock()


@contextlib.contextmanager
def _body_models_reads(path: Path, data: dict[str, Any]) -> Iterator[None]:
    """While body-models builds its SKEL, hand it ``data`` (the dict :func:`validate_pickle`
    read safely from ``path``) instead of letting it unpickle the file itself.

    body-models' loader (``body_models.skel._io.load_model_data``) opens the file and calls
    a plain ``pickle.load``; here that module's ``pickle`` name is bound to a reader that
    returns ``data`` for ``path`` (the same file, even if it was swapped since the check) and
    runs the restricted unpickler on any other file. A body-models version that reads the
    file some other way is refused (``ModelError``) rather than trusted."""
    import pickle
    import types

    from body_models.skel import _io, _model

    from intus.engine.io.safe_pickle import load_pickle_file

    if getattr(_io, "pickle", None) is not pickle or getattr(_model, "load_model_data", None) is not _io.load_model_data:
        raise ModelError("the installed body-models reads SKEL files in a way Intus cannot check (it could run "
                         f"code from the file); install the version Intus was tested with ({INSTALL_HINT})")

    def load(fh: Any, *args: Any, **kwargs: Any) -> Any:
        name = getattr(fh, "name", None)
        try:
            same = isinstance(name, (str, Path)) and os.path.samefile(name, path)
        except OSError:
            same = False
        return data if same else load_pickle_file(fh, str(name))

    with _BODY_MODELS_IO:
        _io.pickle = types.SimpleNamespace(load=load)  # type: ignore[attr-defined]
        try:
            yield
        finally:
            _io.pickle = pickle  # type: ignore[attr-defined]


def validate_pickle(path: Path) -> dict[str, Any]:
    """Read a SKEL pickle with the restricted unpickler (:func:`engine.io.safe_pickle.load_pickle`:
    numpy / scipy.sparse arrays in plain containers, nothing from the file runs) and check its
    keys; returns the raw dict. ``InputError`` naming the file when it is missing, unreadable,
    names code (``UnsupportedFormatError``) or lacks keys."""
    from intus.engine.io.safe_pickle import load_pickle

    if not path.is_file():
        raise InputError("SKEL model file not found", path)
    data = load_pickle(path)
    if not isinstance(data, Mapping):
        raise InputError(f"not a SKEL model pickle (a {type(data).__name__}, not a dict)", path)
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise InputError(f"not a SKEL model pickle: missing {', '.join(missing)}", path)
    nb = len(data["bone_names"])
    if nb != 24 or np.asarray(data["osim_kintree_table"]).shape != (2, 24):
        raise InputError(f"SKEL model pickle with {nb} bones (expected 24)", path)
    if np.asarray(data["shapedirs"]).shape[-1] < NUM_BETAS:
        raise InputError(f"SKEL model pickle with fewer than {NUM_BETAS} shape components", path)
    return dict(data)


#: per bone: the joint(s) whose mean is its far end; bone axis = its joint -> far end
AXIS_END: dict[str, tuple[str, ...]] = {
    "pelvis": ("lumbar_body",), "lumbar_body": ("thorax",), "thorax": ("head",),
    **{f"{b}_{s}": (f"{e}_{s}",) for s in ("r", "l") for b, e in (
        ("femur", "tibia"), ("tibia", "talus"), ("talus", "calcn"), ("calcn", "toes"),
        ("scapula", "humerus"), ("humerus", "ulna"), ("ulna", "hand"), ("radius", "hand"))},
}
#: bones also scaled across their axis: the joint pair whose distance sets the width
WIDTH_PAIR: dict[str, tuple[str, str]] = {"pelvis": ("femur_r", "femur_l"), "thorax": ("scapula_r", "scapula_l")}
SCALE_RANGE = (0.5, 2.0)
MIN_AXIS_M = 0.01


def _skew(v: Any) -> Any:
    import torch

    z = torch.zeros((), dtype=v.dtype)
    return torch.stack([torch.stack([z, -v[2], v[1]]), torch.stack([v[2], z, -v[0]]),
                        torch.stack([-v[1], v[0], z])])


def _rotation_between(a: Any, b: Any) -> Any:
    """Shortest rotation taking direction ``a`` to ``b`` (torch (3,), differentiable; the two
    never point apart here: a shape moves a bone's direction a few degrees)."""
    import torch

    a, b = a / torch.linalg.norm(a), b / torch.linalg.norm(b)
    k = _skew(torch.linalg.cross(a, b))
    return torch.eye(3, dtype=a.dtype) + k + k @ k / (1.0 + (a * b).sum())


class BoneScaling:
    """SKEL's per-bone scale ``s(J(beta))`` (eq. 4.8) and the bones' alignment to the shaped
    joints, from the template's rest joints ``j0`` (24, 3) (rule: the module docstring)."""

    def __init__(self, names: Sequence[str], parents: Sequence[int], j0: NDArray[np.float64]) -> None:
        self.names, self.parents = list(names), list(parents)
        self.rules: list[tuple] = []
        index = {n: i for i, n in enumerate(self.names)}
        for k, name in enumerate(self.names):
            end = [index[e] for e in AXIS_END.get(name, ()) if e in index]
            d0 = j0[end].mean(0) - j0[k] if end else np.zeros(3)
            if not end or np.linalg.norm(d0) < MIN_AXIS_M:
                self.rules.append(("leaf",))
                continue
            pair = [index[p] for p in WIDTH_PAIR.get(name, ()) if p in index]
            w0 = j0[pair[0]] - j0[pair[1]] if len(pair) == 2 else np.zeros(3)
            e1 = d0 / np.linalg.norm(d0)
            e2 = w0 - (w0 @ e1) * e1
            if np.linalg.norm(e2) < MIN_AXIS_M:
                self.rules.append(("axis", end, d0))
                continue
            e2 /= np.linalg.norm(e2)
            basis = np.stack([e1, e2, np.cross(e1, e2)], 1)
            self.rules.append(("frame", end, d0, pair, float(np.linalg.norm(w0)), basis))
        def depth(k: int) -> int:
            d = 0
            while self.parents[k] >= 0 and d <= len(self.parents):
                k, d = self.parents[k], d + 1
            return d

        self.order = sorted(range(len(self.names)), key=depth)  # parents before their children

    def __call__(self, j: Any) -> tuple[Any, Any]:
        """Rest joints of a shape ``j`` (24, 3) (torch) -> (linear maps (24, 3, 3): scale then
        align, in the bone's unposed frame; scale factors (24, 3): along the axis, across
        (lateral), across (antero-posterior))."""
        import torch

        lo, hi = SCALE_RANGE
        eye = torch.eye(3, dtype=j.dtype)
        lin: list[Any] = [None] * len(self.names)
        fac: list[Any] = [None] * len(self.names)
        for k in self.order:
            rule = self.rules[k]
            if rule[0] == "leaf":
                p = self.parents[k]
                r = torch.ones((), dtype=j.dtype) if p < 0 else fac[p].mean()
                fac[k], lin[k] = r.expand(3), r * eye
                continue
            d0 = torch.as_tensor(rule[2], dtype=j.dtype)
            d = j[list(rule[1])].mean(0) - j[k]
            align = _rotation_between(d0, d)
            r = (torch.linalg.norm(d) / torch.linalg.norm(d0)).clamp(lo, hi)
            if rule[0] == "axis":
                fac[k], lin[k] = r.expand(3), r * align
                continue
            a, b = rule[3]
            rw = (torch.linalg.norm(j[a] - j[b]) / rule[4]).clamp(lo, hi)
            s = torch.stack([r, rw, 0.5 * (r + rw)])
            basis = torch.as_tensor(rule[5], dtype=j.dtype)
            fac[k], lin[k] = s, align @ (basis * s) @ basis.T
        return torch.stack(lin), torch.stack(fac)


@dataclass
class SkelOutput:
    """Posed published SKEL, world LPS mm; ``bone_scales[bone]`` (3,): the bone's scale
    factors (along its axis, lateral, antero-posterior; see :class:`BoneScaling`)."""

    skin: Mesh
    bone_meshes: list[Mesh]
    joint_centres: dict[str, NDArray[np.float64]]
    pose: dict[str, float]
    betas: NDArray[np.float64]
    bone_scales: dict[str, NDArray[np.float64]]


def _dense(m: Any) -> NDArray[np.float64]:
    return np.asarray(m.toarray() if hasattr(m, "toarray") else m, np.float64)


class PublishedSkel:
    """A published SKEL pickle loaded through body-models (torch, CPU)."""

    def __init__(self, path: str | Path, gender: str | None = None) -> None:
        import torch

        self.path = Path(path)
        data = validate_pickle(self.path)
        if gender is None:
            gender = "female" if "female" in self.path.name.lower() else "male"
        SKEL = _import_body_models()
        try:
            with _body_models_reads(self.path, data):
                self.model = SKEL(model_path=self.path, gender=gender)
        except ModelError:
            raise
        except Exception as exc:  # noqa: BLE001 - inconsistent arrays inside a well-keyed pickle
            raise InputError(f"body-models cannot load this SKEL model ({exc})", self.path) from exc
        self.bone_names: list[str] = [str(n) for n in data["bone_names"]]
        self.bone_vertices = np.asarray(data["skel_template_v"], np.float64)
        self.bone_faces = np.asarray(data["skel_template_f"], np.int64)
        rigid = _dense(data["skel_weights_rigid"])
        self.bone_of_vertex = rigid.argmax(1)
        w = _dense(data["skel_weights"])
        if w.shape != rigid.shape:
            w = rigid
        total = w.sum(1, keepdims=True)
        w = np.where(total > 1e-9, w / np.maximum(total, 1e-12), rigid)
        self._bone_w = torch.as_tensor(w, dtype=torch.float32)
        self._bone_v = torch.as_tensor(self.bone_vertices, dtype=torch.float32)
        with torch.no_grad():
            self._g0 = self._skeleton(torch.zeros(NUM_BETAS), torch.zeros(len(POSE_DOF)), torch.zeros(3))
        self._j0 = self._g0[:, :3, 3].clone()
        kin = np.asarray(data["osim_kintree_table"], np.int64)
        col = {int(c): i for i, c in enumerate(kin[1])}
        self.parents = [-1] + [col[int(p)] for p in kin[0, 1:]]
        self.scaling = BoneScaling(self.bone_names, self.parents, self._j0.double().numpy())
        self.skin_faces = np.asarray(self.model.faces.numpy(), np.int64)
        from intus.engine.surface import signed_volume

        rest = np.asarray(self.model.rest_vertices.numpy(), float)
        flip = signed_volume(rest, self.skin_faces) < 0
        #: the skin's triangles wound outwards (for normals)
        self.skin_faces_out = self.skin_faces[:, ::-1].copy() if flip else self.skin_faces

    @property
    def num_skin_vertices(self) -> int:
        return int(self.model.num_vertices)

    def _skeleton(self, betas: Any, pose: Any, trans_m: Any, rot: Any = None) -> Any:
        """Joint frames (24, 4, 4), model frame m (torch float32)."""
        import torch
        from body_models.skel._pose import unpack_pose

        body, head = unpack_pose(torch, pose.float()[None])
        return self.model.forward_skeleton(body, head, shape=betas.float()[None],
                                           global_rotation=None if rot is None else rot.float()[None],
                                           global_translation=trans_m.float()[None])[0]

    def skin_torch(self, betas: Any, pose: Any, trans_m: Any, rot: Any = None) -> Any:
        """Differentiable skin vertices (V, 3), model frame m."""
        import torch
        from body_models.skel._pose import unpack_pose

        body, head = unpack_pose(torch, pose.float()[None])
        return self.model.forward_vertices(body, head, shape=betas.float()[None],
                                           global_rotation=None if rot is None else rot.float()[None],
                                           global_translation=trans_m.float()[None])[0]

    def bone_transforms(self, betas: Any, pose: Any, trans_m: Any, rot: Any = None) -> tuple[Any, Any, Any]:
        """Per bone, the affine map of its template vertices to the shaped, posed skeleton
        ``M_k`` (24, 4, 4) (module docstring), its scale factors (24, 3) and the posed joint
        frames ``G_k`` (24, 4, 4); model frame m, differentiable."""
        import torch

        g = self._skeleton(betas, pose, trans_m, rot)
        j = self._skeleton(betas, torch.zeros(len(POSE_DOF)), torch.zeros(3))[:, :3, 3]
        lin, fac = self.scaling(j)
        m = g[:, :3, :3] @ lin
        t = g[:, :3, 3] - (m @ self._j0[:, :, None])[..., 0]
        bottom = torch.zeros(len(m), 1, 4, dtype=m.dtype)
        bottom[:, 0, 3] = 1.0
        return torch.cat([torch.cat([m, t[..., None]], 2), bottom], 1), fac, g

    def forward_torch(self, betas: Any, pose: Any, trans_m: Any, rot: Any = None) -> tuple[Any, Any, Any]:
        """Differentiable: skin vertices (V, 3), bone vertices (Vs, 3), joints (24, 3); model m.
        ``rot``: optional global rotation (axis-angle, model frame)."""
        import torch

        skin = self.skin_torch(betas, pose, trans_m, rot)
        m, _, g = self.bone_transforms(betas, pose, trans_m, rot)
        t = torch.einsum("vj,jab->vab", self._bone_w.to(m.dtype), m[:, :3, :])
        v = self._bone_v.to(m.dtype)
        bones = (t[:, :, :3] @ v[:, :, None])[:, :, 0] + t[:, :, 3]
        return skin, bones, g[:, :3, 3]

    def forward(self, betas: Sequence[float] | None = None, pose: Mapping[str, float] | Sequence[float] | None = None,
                translation_m: Sequence[float] = (0.0, 0.0, 0.0), translation_mm: Sequence[float] = (0.0, 0.0, 0.0),
                rotation: Sequence[float] | None = None) -> SkelOutput:
        """Pose SKEL: ``betas`` (10,), ``pose`` as ``{DOF: rad}`` (SKEL's 46 names) or (46,),
        ``translation_m`` / ``rotation`` (axis-angle) in the model frame; ``translation_mm``
        added in LPS."""
        import torch

        q = pose_vector(pose)
        b = np.zeros(NUM_BETAS) if betas is None else np.asarray(betas, float).reshape(-1)
        if b.shape != (NUM_BETAS,):
            raise InputError(f"SKEL takes {NUM_BETAS} shape coefficients, got {b.size}")
        args = (torch.as_tensor(b), torch.as_tensor(q), torch.as_tensor(np.asarray(translation_m, float)),
                None if rotation is None else torch.as_tensor(np.asarray(rotation, float)))
        with torch.no_grad():
            skin, bones, joints = self.forward_torch(*args)
            fac = self.bone_transforms(*args)[1].double().numpy()
        skin_w = opensim_to_lps(skin.double().numpy(), translation_mm)
        bones_w = opensim_to_lps(bones.double().numpy(), translation_mm)
        joints_w = opensim_to_lps(joints.double().numpy(), translation_mm)
        return SkelOutput(Mesh(skin_w, self.skin_faces, name="skel skin"), self._split_bones(bones_w),
                          {n: joints_w[i] for i, n in enumerate(self.bone_names)},
                          dict(zip(POSE_DOF, map(float, q))), b,
                          {n: fac[i] for i, n in enumerate(self.bone_names)})

    def _split_bones(self, verts: NDArray[np.float64]) -> list[Mesh]:
        """One mesh per bone (faces whose first vertex belongs to it)."""
        out = []
        owner = self.bone_of_vertex[self.bone_faces[:, 0]]
        for j, name in enumerate(self.bone_names):
            f = self.bone_faces[owner == j]
            if not len(f):
                continue
            used = np.unique(f)
            remap = np.full(len(verts), -1, np.int64)
            remap[used] = np.arange(len(used))
            out.append(Mesh(verts[used], remap[f], name=name))
        return out


def pose_vector(pose: Mapping[str, float] | Sequence[float] | None) -> NDArray[np.float64]:
    """SKEL's 46-vector from ``{DOF: value}`` (unknown names rejected) or a sequence."""
    q = np.zeros(len(POSE_DOF))
    if pose is None:
        return q
    if isinstance(pose, Mapping):
        index = {n: i for i, n in enumerate(POSE_DOF)}
        bad = [k for k in pose if k not in index]
        if bad:
            raise InputError(f"unknown SKEL pose DOF: {', '.join(bad)}")
        for k, v in pose.items():
            q[index[k]] = float(v)
        return q
    q = np.asarray(pose, float).reshape(-1)
    if q.shape != (len(POSE_DOF),):
        raise InputError(f"a SKEL pose has {len(POSE_DOF)} values, got {q.size}")
    return q


def predict_published(model: PublishedSkel, inputs: Mapping[str, Any], cancel: Any = None,
                      progress: Any = None) -> dict[str, Any]:
    """The predictor's outputs. With ``inputs["skel_vertices"]`` ((N, 3) LPS mm, a body
    surface; ``inputs["skel_faces"]`` its triangles, optional), SKEL is fitted to it: by
    vertex correspondence when it has SKEL's vertex count (:func:`fit_to_vertices`), else by
    surface registration (:func:`fit_to_surface`, joint targets from
    ``inputs["skel_joint_targets"]`` = ``{bone: (3,) mm}`` when given). Otherwise it is posed
    from ``inputs["skel_betas"]`` / ``["skel_pose"]`` / ``["skel_translation_mm"]`` (missing
    ones: mean shape, zero pose, origin); ``InputError`` when neither a surface nor a pose
    or shape is given."""
    metrics: dict[str, Any] = {}
    if inputs.get("skel_vertices") is not None:
        verts = np.asarray(inputs["skel_vertices"], float)
        if verts.ndim == 2 and len(verts) == model.num_skin_vertices:
            fit = fit_to_vertices(model, verts, cancel=cancel)
        else:
            targets = inputs.get("skel_joint_targets") or None
            fit = fit_to_surface(model, verts, inputs.get("skel_faces"), targets, progress=progress, cancel=cancel)
        out = model.forward(fit.betas, fit.pose, translation_m=fit.translation_m, rotation=fit.rotation)
        metrics = {"mean_mm": fit.mean_mm, "max_mm": fit.max_mm, **fit.metrics}
    elif any(inputs.get(k) is not None for k in ("skel_betas", "skel_pose")):
        out = model.forward(inputs.get("skel_betas"), inputs.get("skel_pose"),
                            translation_mm=inputs.get("skel_translation_mm", (0.0, 0.0, 0.0)))
    else:
        raise InputError("the published SKEL needs a fitted body (inputs 'fitted_body'), a body surface "
                         "('skel_vertices') or a pose / shape ('skel_pose', 'skel_betas')", model.path)
    return {"bone_meshes": out.bone_meshes, "joint_centres": out.joint_centres, "pose": out.pose,
            "skin": out.skin, "betas": out.betas, "bone_scales": out.bone_scales,
            "model_file": str(model.path), "metrics": metrics}


@dataclass
class PublishedFit:
    """SKEL fitted to a body surface: ``betas`` (10,), ``pose`` (46,) rad, ``rotation``
    (axis-angle, model frame), ``translation_m`` (model frame); distances in mm:
    ``mean_mm`` / ``max_mm`` (vertex to vertex for :func:`fit_to_vertices`, target to SKEL
    surface for :func:`fit_to_surface`), ``metrics`` the rest."""

    betas: NDArray[np.float64]
    pose: NDArray[np.float64]
    rotation: NDArray[np.float64]
    translation_m: NDArray[np.float64]
    mean_mm: float
    max_mm: float
    metrics: dict[str, Any] = field(default_factory=dict)


def fit_to_vertices(model: PublishedSkel, vertices_mm: NDArray[np.float64], iters: int = 150,
                    beta_weight: float = 1e-8, cancel: Any = None) -> PublishedFit:
    """Fit SKEL's shape, pose and global transform to a body surface in SKEL's topology
    (vertex correspondence; world LPS mm, upright, facing anterior) with torch LBFGS.
    Surfaces of other topologies: :func:`fit_to_surface`."""
    from intus.engine.body.model import cpu_fit_mode

    with cpu_fit_mode(1):  # small tensors: one thread is faster than two on a shared machine
        return _fit_to_vertices(model, vertices_mm, iters, beta_weight, cancel)


def _fit_to_vertices(model: PublishedSkel, vertices_mm: NDArray[np.float64], iters: int, beta_weight: float,
                     cancel: Any) -> PublishedFit:
    import torch

    from intus.engine.skeleton.geometry import lps_to_opensim

    t0 = time.monotonic()
    target = lps_to_opensim(np.asarray(vertices_mm, float))
    n_skin = model.num_skin_vertices
    if target.shape != (n_skin, 3):
        raise InputError(f"fitting the published SKEL by vertex correspondence needs a surface with its {n_skin} "
                         f"vertices (got {len(target)}); register other meshes with fit_to_surface", model.path)
    tgt = torch.as_tensor(target, dtype=torch.float32)
    betas = torch.zeros(NUM_BETAS, requires_grad=True)
    pose = torch.zeros(len(POSE_DOF), requires_grad=True)
    rot = torch.zeros(3, requires_grad=True)
    with torch.no_grad():
        rest = model.skin_torch(betas, pose, torch.zeros(3))
    trans = (tgt.mean(0) - rest.mean(0)).clone().requires_grad_(True)
    opt = torch.optim.LBFGS([betas, pose, rot, trans], lr=1.0, max_iter=iters, line_search_fn="strong_wolfe")

    def closure() -> Any:
        if cancel is not None:
            cancel.raise_if_cancelled()
        opt.zero_grad()
        loss = ((model.skin_torch(betas, pose, trans, rot) - tgt) ** 2).sum(1).mean() + beta_weight * (betas ** 2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        d = np.linalg.norm(model.skin_torch(betas, pose, trans, rot).double().numpy() - target, axis=1)
    return PublishedFit(betas.detach().double().numpy(), pose.detach().double().numpy(),
                        rot.detach().double().numpy(), trans.detach().double().numpy(),
                        float(1000 * d.mean()), float(1000 * d.max()),
                        {"correspondence": "vertex", "seconds": time.monotonic() - t0})


@dataclass
class SurfaceFitOptions:
    """Schedule and weights of :func:`fit_to_surface` (distances in mm; energies are means of
    ``(r / 10 mm)^2``, so a weight of 0.01 costs as much as 1 mm of mean residual)."""

    samples: int = 5000  # target points the fit sees
    joint_iterations: int = 60  # LBFGS on the joint targets alone (when there are any)
    placement_rounds: int = 2  # rounds with the pose held (shape and global transform)
    rounds: int = 8  # rounds with everything free, the robust scale annealed to its end
    iterations: int = 12  # LBFGS iterations per round (at most)
    max_polish_rounds: int = 24  # then rounds at the final scale until converged, at most this many
    polish_iterations: int = 25  # LBFGS iterations per such round (at most)
    tolerance: float = 2e-3  # converged: a round lowers the energy by less than this fraction
    w_betas: float = 0.005  # per unit beta^2 (betas ~ N(0, 1))
    w_pose: float = 0.02  # per rad^2
    w_joints: float = 0.05  # joint targets during the surface rounds (1 in the joint stage)
    joint_tau_mm: float = 20.0
    robust_start_mm: float = 150.0
    robust_end_mm: float = 10.0
    max_pair_mm: float = 150.0
    max_normal_angle_deg: float = 60.0
    point_weight: float = 0.1  # point-to-point share of the residual (stops sliding)
    metric_samples: int = 10000


def check_surface(vertices_mm: Any, faces: Any = None) -> tuple[NDArray[np.float64], NDArray[np.int64] | None]:
    """A body surface (LPS mm) as arrays; ``InputError`` when it is no body: too few
    points, non-finite, flat, not 0.4-2.8 m tall along S, or triangles with no area."""
    v = np.asarray(vertices_mm, float)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 100:
        raise InputError(f"a body surface needs at least 100 points (N, 3) in LPS mm, got shape {v.shape}")
    if not np.isfinite(v).all():
        raise InputError("the body surface has non-finite coordinates")
    ext = np.ptp(v, axis=0)
    if ext.min() < 50.0:
        raise InputError(f"the body surface is flat or collapsed (extent {np.round(ext, 1).tolist()} mm)")
    if not 400.0 <= ext[2] <= 2800.0:
        raise InputError(f"the body surface is {ext[2]:.0f} mm tall along S: not a body in LPS mm")
    if faces is None:
        return v, None
    f = np.asarray(faces, np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or not len(f) or f.min() < 0 or f.max() >= len(v):
        raise InputError(f"the body surface's triangles do not index its {len(v)} vertices")
    area = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    if not area.sum() > 0:
        raise InputError("the body surface's triangles have no area")
    return v, f[area > 0]


def fit_to_surface(model: PublishedSkel, vertices_mm: Any, faces: Any = None,
                   joints_mm: Mapping[str, Any] | None = None, options: SurfaceFitOptions | None = None,
                   progress: Any = None, cancel: Any = None) -> PublishedFit:
    """Register SKEL's skin to a body surface of any topology (module docstring): vertices
    (N, 3) world LPS mm (patient frame: head to S, face to A), optional triangles ``faces``
    (without them the points are matched point to point), optional ``joints_mm`` =
    ``{SKEL bone: (3,) mm}`` targets for the bones' joints."""
    from intus.engine.body.model import cpu_fit_mode

    with cpu_fit_mode(1):  # small tensors: one thread is faster than two on a shared machine
        return _fit_to_surface(model, vertices_mm, faces, joints_mm, options or SurfaceFitOptions(), progress, cancel)


def _fit_to_surface(model: PublishedSkel, vertices_mm: Any, faces: Any, joints_mm: Mapping[str, Any] | None,
                    opts: SurfaceFitOptions, progress: Any, cancel: Any) -> PublishedFit:
    import torch

    from intus.engine.fitting.points import SurfaceTerms, point_to_surface, surface_samples
    from intus.engine.skeleton.geometry import OPENSIM_TO_LPS
    from intus.engine.surface import signed_volume
    from scipy.spatial import cKDTree

    t0 = time.monotonic()
    tv, tf = check_surface(vertices_mm, faces)
    rng = np.random.default_rng(0)
    if tf is not None:
        pts, nrm = surface_samples(tv, tf, opts.samples, seed=0)
        if signed_volume(tv, tf) < 0:
            nrm = -nrm
        normal_deg: float | None = opts.max_normal_angle_deg
        point_w = opts.point_weight
    else:  # points only: point to point
        pts = tv[rng.choice(len(tv), opts.samples, replace=False)] if len(tv) > opts.samples else tv
        nrm, normal_deg, point_w = np.zeros_like(pts), None, 1.0
    faces_out = model.skin_faces_out
    terms = SurfaceTerms(pts, nrm, faces_out, model.num_skin_vertices, max_pair_mm=opts.max_pair_mm,
                         refresh=1 << 30, robust_mm=opts.robust_start_mm, point_weight=point_w,
                         max_normal_angle_deg=normal_deg)
    targets = {n: np.asarray(x, float) for n, x in (joints_mm or {}).items() if n in model.bone_names}
    names = list(targets)
    j_idx = torch.as_tensor([model.bone_names.index(n) for n in names], dtype=torch.long)
    j_tgt = torch.as_tensor(np.array([targets[n] for n in names]).reshape(-1, 3), dtype=torch.float32)

    betas = torch.zeros(NUM_BETAS)
    pose = torch.zeros(len(POSE_DOF))
    rot = torch.zeros(3)
    with torch.no_grad():
        if names:  # start on the joints' centroid
            j0 = opensim_to_lps(model._skeleton(betas, pose, torch.zeros(3))[j_idx, :3, 3]).double().numpy()
            shift = j_tgt.double().numpy().mean(0) - j0.mean(0)
        else:  # on the bounding-box centre
            rest = opensim_to_lps(model.skin_torch(betas, pose, torch.zeros(3))).double().numpy()
            shift = 0.5 * (tv.min(0) + tv.max(0)) - 0.5 * (rest.min(0) + rest.max(0))
    trans_dm = torch.as_tensor((shift @ OPENSIM_TO_LPS) / 100.0, dtype=torch.float32)  # model frame, dm

    def trans_m() -> Any:
        return trans_dm / 10.0

    def priors() -> Any:
        return opts.w_betas * (betas ** 2).sum() + opts.w_pose * (pose ** 2).sum()

    def joint_energy() -> Any:
        j = opensim_to_lps(model._skeleton(betas, pose, trans_m(), rot)[j_idx, :3, 3])
        return ((j - j_tgt) ** 2).sum(1).mean() / opts.joint_tau_mm ** 2

    def skin_lps() -> Any:
        return opensim_to_lps(model.skin_torch(betas, pose, trans_m(), rot))

    def run(params: list[Any], energy: Any, iterations: int) -> float:
        for p in (betas, pose, rot, trans_dm):
            p.requires_grad_(any(p is q for q in params))
        opt = torch.optim.LBFGS(params, lr=1.0, max_iter=iterations, line_search_fn="strong_wolfe",
                                tolerance_grad=1e-10, tolerance_change=1e-12)

        def closure() -> Any:
            if cancel is not None:
                cancel.raise_if_cancelled()
            opt.zero_grad()
            e = energy()
            e.backward()
            return e

        opt.step(closure)
        with torch.no_grad():  # the energy where the round ended (LBFGS returns where it began)
            return float(energy())

    def report(f: float, msg: str) -> None:
        if progress is not None:
            progress(f, msg)

    if names and opts.joint_iterations:
        report(0.05, f"SKEL: {len(names)} joint targets")
        run([betas, pose, rot, trans_dm], lambda: joint_energy() + priors(), opts.joint_iterations)
    w_j = opts.w_joints if names else 0.0

    def energy() -> Any:
        e1, e2 = terms(skin_lps(), 1)
        e = e1 + e2 + priors()
        return e + w_j * joint_energy() if w_j else e

    def fit_round(placing: bool, robust_mm: float, iterations: int) -> float:
        """Closest points refreshed, then LBFGS on them; the energy where the round ended."""
        terms.robust_mm = robust_mm
        with torch.no_grad():
            terms.correspondences(skin_lps())
        return run([betas, rot, trans_dm] if placing else [betas, pose, rot, trans_dm], energy, iterations)

    # the robust scale annealed from coarse to fine, then rounds at the final scale until a round
    # no longer lowers the energy: a fixed schedule stopped short (a limb left bent ~25 mm off)
    total = opts.placement_rounds + opts.rounds
    energy_val = float("nan")
    for r in range(total):
        placing = r < opts.placement_rounds
        f = 0.0 if placing else (r - opts.placement_rounds) / max(opts.rounds - 1, 1)
        robust_mm = opts.robust_start_mm * (opts.robust_end_mm / opts.robust_start_mm) ** f
        energy_val = fit_round(placing, robust_mm, opts.iterations)
        report(0.1 + 0.6 * (r + 1) / total, f"SKEL surface fit {r + 1}/{total}: energy {energy_val:.3f}")
    converged, polish = False, 0
    while not converged and polish < opts.max_polish_rounds:
        prev = energy_val
        energy_val = fit_round(False, opts.robust_end_mm, opts.polish_iterations)
        polish += 1
        converged = prev - energy_val <= opts.tolerance * abs(energy_val)
        report(0.7 + 0.2 * polish / opts.max_polish_rounds, f"SKEL surface fit, refining: energy {energy_val:.4f}")

    with torch.no_grad():
        v = skin_lps().double().numpy()
        joints = opensim_to_lps(model._skeleton(betas, pose, trans_m(), rot)[:, :3, 3]).double().numpy()
    report(0.95, "SKEL surface fit: scoring")
    ts = surface_samples(tv, tf, opts.metric_samples, seed=1)[0] if tf is not None else tv
    d_ts = point_to_surface(ts, v, model.skin_faces)
    ss = surface_samples(v, model.skin_faces, opts.metric_samples, seed=2)[0]
    d_st = point_to_surface(ss, tv, tf) if tf is not None else cKDTree(tv).query(ss)[0]
    metrics: dict[str, Any] = {
        "correspondence": "surface",
        "target_to_skel_mean_mm": float(d_ts.mean()), "target_to_skel_p95_mm": float(np.percentile(d_ts, 95)),
        "target_to_skel_max_mm": float(d_ts.max()),
        "skel_to_target_mean_mm": float(d_st.mean()), "skel_to_target_p95_mm": float(np.percentile(d_st, 95)),
        "skel_to_target_max_mm": float(d_st.max()),
        "energy": energy_val, "joint_targets": len(names), "seconds": time.monotonic() - t0,
        "converged": converged, "rounds": total + polish,
    }
    if names:
        metrics["joint_target_mean_mm"] = float(np.linalg.norm(joints[j_idx.numpy()] - j_tgt.double().numpy(), axis=1).mean())
    return PublishedFit(betas.detach().double().numpy(), pose.detach().double().numpy(),
                        rot.detach().double().numpy(), trans_m().detach().double().numpy(),
                        metrics["target_to_skel_mean_mm"], metrics["target_to_skel_max_mm"], metrics)
