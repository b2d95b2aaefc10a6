"""One rig for skin and bones: a body model's surface re-rigged to the BSM kinematic tree.

For one body shape, :class:`Rig` holds the subject's skeleton (:func:`place_skeleton`, the
BSM placed inside the body's rest surface) and skins the body's rest surface (the shape in
the body model's zero pose, world LPS mm) to the skeleton's bodies by linear blend skinning,
as SKEL does (thesis eq. 4.5, 4.6)::

    v(q) = sum_b W[v, b] * T_b(q) @ inv(T_b(q_rest)) @ v_rest

``T_b(q)`` are the skeleton's body transforms (model frame) and ``q_rest`` is the
skeleton's pose of the rest surface, so ``v(q_rest) = v_rest`` and ``(shape, q)`` poses skin,
bones and joints together. ``q`` is BSM's: the 46 pose DOF (:data:`~engine.skeleton.bsm.
POSE_DOF`) then the root translation (m); knee flexion is one DOF (the Walker knee's
couplings included), forearm pronation / supination its own DOF (``pro_sup``).

Skinning weights are carried over from the body model's own rig by mapping its bones to
skeleton bodies (:data:`ANNY_TO_BSM`: each Anny bone's weight goes to one body or is split
between two). The forearm is split by position instead: a forearm vertex's weight goes to the
radius in proportion to its position from the elbow (0) to the wrist (1) and to the ulna for
the rest, so that pronation twists the distal forearm and leaves the elbow.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
import torch
from numpy.typing import NDArray

from ..errors import ModelError
from ..mesh import Mesh
from .bsm import POSE_DOF, ROOT_TRANSLATION
from .geometry import MODEL_TO_MM
from .kinematics import CompiledTree, fk  # noqa: F401  (CompiledTree: also importable from here)
from .landmarks import LandmarkSet, landmarks_for
from .placement import GenericSkeleton, SubjectSkeleton, place_skeleton

N_Q = len(POSE_DOF) + len(ROOT_TRANSLATION)


def _anny_map() -> dict[str, dict[str, float]]:
    m: dict[str, dict[str, float]] = {
        "root": {"pelvis": 1.0}, "spine05": {"pelvis": 1.0}, "spine04": {"pelvis": 0.5, "lumbar_body": 0.5},
        "spine03": {"lumbar_body": 1.0}, "spine02": {"lumbar_body": 0.5, "thorax": 0.5},
        "spine01": {"thorax": 1.0}, "neck01": {"thorax": 0.5, "head": 0.5},
        "neck02": {"thorax": 0.25, "head": 0.75}, "neck03": {"head": 1.0}, "head": {"head": 1.0},
        "eye": {"head": 1.0}, "jaw": {"head": 1.0},
    }
    for s, b in (("L", "l"), ("R", "r")):
        m.update({
            f"pelvis.{s}": {"pelvis": 1.0}, f"upperleg01.{s}": {f"femur_{b}": 1.0},
            f"upperleg02.{s}": {f"femur_{b}": 1.0}, f"lowerleg01.{s}": {f"tibia_{b}": 1.0},
            f"lowerleg02.{s}": {f"tibia_{b}": 1.0}, f"foot.{s}": {f"calcn_{b}": 1.0},
            f"toe.{s}": {f"toes_{b}": 1.0},
            f"clavicle.{s}": {"thorax": 0.5, f"scapula_{b}": 0.5}, f"shoulder01.{s}": {f"scapula_{b}": 1.0},
            f"upperarm01.{s}": {f"humerus_{b}": 1.0}, f"upperarm02.{s}": {f"humerus_{b}": 1.0},
            f"lowerarm01.{s}": {f"forearm_{b}": 1.0}, f"lowerarm02.{s}": {f"forearm_{b}": 1.0},
            f"wrist.{s}": {f"hand_{b}": 1.0}, f"finger.{s}": {f"hand_{b}": 1.0},
            f"metacarpal.{s}": {f"hand_{b}": 1.0}, f"eye.{s}": {"head": 1.0},
        })
    return m


#: Anny bone (stem: digits and ``-k`` parts dropped for toes, fingers, metacarpals) -> BSM
#: bodies with shares; ``forearm_*`` is split between ulna and radius by position
ANNY_TO_BSM: dict[str, dict[str, float]] = _anny_map()


def _anny_key(bone: str) -> str:
    side = bone[-2:] if bone.endswith((".L", ".R")) else ""
    stem = bone[:-2] if side else bone
    for prefix in ("toe", "finger", "metacarpal"):
        if stem.startswith(prefix):
            return prefix + side
    return bone


def skin_weights(model: Any, skeleton: SubjectSkeleton, rest_vertices_mm: NDArray) -> NDArray[np.float64]:
    """``(N, n_bodies)`` skinning weights on the skeleton's bodies, carried over from the
    body model's weights (see the module docstring). Rows sum to 1."""
    if getattr(model, "name", "") != "anny":
        raise ModelError(f"no bone mapping from body model {getattr(model, 'name', model)!r} to the skeleton")
    w = model.skinning_weights.detach().cpu().double().numpy()
    bodies = skeleton.tree.body_names
    out = np.zeros((w.shape[0], len(bodies)))
    forearm = {"r": np.zeros(w.shape[0]), "l": np.zeros(w.shape[0])}
    for j, bone in enumerate(model.joint_names):
        key = _anny_key(bone)
        if key not in ANNY_TO_BSM:
            raise ModelError(f"Anny bone {bone!r} has no skeleton body to go to")
        for body, share in ANNY_TO_BSM[key].items():
            if body.startswith("forearm_"):
                forearm[body[-1]] += share * w[:, j]
            else:
                out[:, bodies.index(body)] += share * w[:, j]
    centres = skeleton.joint_centres_mm()
    for s, fw in forearm.items():
        e, wr = centres[f"elbow_{s}"], centres[f"radius_hand_{s}"]
        axis = wr - e
        t = np.clip((rest_vertices_mm - e) @ axis / (axis @ axis), 0.0, 1.0)
        out[:, bodies.index(f"ulna_{s}")] += (1 - t) * fw
        out[:, bodies.index(f"radius_{s}")] += t * fw
    out /= np.maximum(out.sum(1, keepdims=True), 1e-12)
    return out


@dataclass
class RigOutput:
    """A posed rig, world LPS mm: ``vertices`` (B, N', 3) (the requested subset),
    ``joints`` (B, n_bodies, 3) BSM joint centres, ``transforms`` (B, n_bodies, 4, 4) body
    frames in the model frame (m)."""

    vertices: torch.Tensor
    joints: torch.Tensor
    transforms: torch.Tensor


@dataclass(eq=False)
class Rig:
    """Skin and skeleton of one body shape on one kinematic tree (see the module docstring).

    ``rest_vertices_mm`` (N, 3) the rest surface (world LPS mm), ``faces`` its triangles,
    ``skeleton`` the placed BSM, ``weights`` (N, n_bodies).
    """

    skeleton: SubjectSkeleton
    rest_vertices_mm: NDArray[np.float64]
    faces: NDArray[np.int64]
    weights: NDArray[np.float64]
    landmarks: LandmarkSet | None = None
    body_model: str = ""
    shape: dict[str, float] = field(default_factory=dict)
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def n_vertices(self) -> int:
        return len(self.rest_vertices_mm)

    @property
    def q_rest(self) -> NDArray[np.float64]:
        return self.skeleton.q_rest

    @property
    def joint_names(self) -> list[str]:
        return list(self.skeleton.tree.joint_names)

    @property
    def body_names(self) -> list[str]:
        return list(self.skeleton.tree.body_names)

    def _consts(self, dtype: torch.dtype) -> dict[str, torch.Tensor]:
        """Bind transforms (inverse rest body frames), weights, rest vertices (model frame, m)
        and the world rotation / translation, in ``dtype`` (cached)."""
        if dtype not in self._cache:
            qr = torch.as_tensor(self.q_rest[None], dtype=torch.float64)
            rest_t = fk(self.skeleton.tree, qr).transforms[0]
            w = self.skeleton.world
            self._cache[dtype] = {
                "bind": torch.linalg.inv(rest_t).to(dtype),
                "weights": torch.as_tensor(self.weights, dtype=dtype),
                "rest": torch.as_tensor(w.inverse_np(self.rest_vertices_mm), dtype=dtype),
                "rotation": torch.as_tensor(w.rotation, dtype=dtype),
                "translation": torch.as_tensor(w.translation_mm, dtype=dtype),
            }
        return self._cache[dtype]

    def to_world(self, points_m: torch.Tensor) -> torch.Tensor:
        """Model-frame points (m) -> world LPS mm (keeps dtype, differentiable)."""
        c = self._consts(points_m.dtype)
        return MODEL_TO_MM * (points_m @ c["rotation"].T) + c["translation"]

    def q(self, values: Mapping[str, float] | None = None, batch: int = 1) -> torch.Tensor:
        """``(batch, 49)`` float64 coordinates: the rest pose with the named DOF replaced."""
        q = torch.as_tensor(np.tile(self.q_rest, (batch, 1)), dtype=torch.float64)
        names = list(POSE_DOF) + list(ROOT_TRANSLATION)
        for k, v in (values or {}).items():
            if k not in names:
                raise ModelError(f"unknown skeleton coordinate {k!r}")
            q[:, names.index(k)] = float(v)
        return q

    def forward(self, q: Any, vertex_indices: Any = None) -> RigOutput:
        """Pose skin and joints: ``q`` (B, 49) (or (49,)) -> :class:`RigOutput` (world mm);
        ``vertex_indices`` restricts the skinned vertices (e.g. a subset for fitting)."""
        qt = torch.as_tensor(q) if not isinstance(q, torch.Tensor) else q
        if qt.ndim == 1:
            qt = qt[None]
        if qt.shape[-1] != N_Q:
            raise ModelError(f"skeleton coordinates must be (B, {N_Q}), got {tuple(qt.shape)}")
        if not qt.is_floating_point():
            qt = qt.double()
        transforms, centres = self.compiled_fk(qt)
        v = self.skin(self.skin_matrix(vertex_indices, qt.dtype), transforms, world=True)
        return RigOutput(v, self.to_world(centres), transforms)

    def compiled_fk(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Body transforms (B, nb, 4, 4) and joint centres (B, nb, 3) (model frame, m) of
        ``q`` (B, 49) by :class:`CompiledTree` (built once, cached)."""
        if "fk" not in self._cache:
            self._cache["fk"] = CompiledTree(self.skeleton.tree)
        return self._cache["fk"](q)

    def skin_matrix(self, vertex_indices: Any = None, dtype: torch.dtype = torch.float64) -> torch.Tensor:
        """The linear blend skinning of the vertices (all or ``vertex_indices``) as one
        matrix ``A`` (N', n_bodies * 4): ``A[v, 4 b + k] = W[v, b] * (v_rest, 1)[k]`` (rest
        vertices in the model frame, m), so that :meth:`skin` is one matrix product (that of
        all vertices is cached)."""
        key = ("skin", dtype)
        if vertex_indices is None and key in self._cache:
            return self._cache[key]
        c = self._consts(dtype)
        w, v_m = c["weights"], c["rest"]
        if vertex_indices is not None:
            idx = torch.as_tensor(vertex_indices, dtype=torch.long)
            w, v_m = w[idx], v_m[idx]
        vh = torch.cat([v_m, torch.ones(len(v_m), 1, dtype=dtype)], 1)
        a = (w[:, :, None] * vh[:, None, :]).reshape(len(w), -1)
        if vertex_indices is None:
            self._cache[key] = a
        return a

    def skin(self, a: torch.Tensor, transforms: torch.Tensor, world: bool = False) -> torch.Tensor:
        """Posed vertices (B, N', 3) of the skin matrix ``a`` (:meth:`skin_matrix`) under body
        ``transforms`` (B, nb, 4, 4) (from :meth:`compiled_fk`), in the model frame (m) or,
        with ``world``, in world LPS mm: ``v = sum_b W[v, b] T_b(q) inv(T_b(q_rest)) (v_rest, 1)``."""
        c = self._consts(transforms.dtype)
        g = transforms[:, :, :3, :] @ c["bind"]  # (B, nb, 3, 4) rest -> posed
        if world:  # the world rotation and scale folded into the transforms (v is linear in them)
            g = (MODEL_TO_MM * c["rotation"]) @ g
        b, nb = g.shape[:2]
        gp = g.permute(1, 3, 0, 2).reshape(nb * 4, b * 3)
        v = (a @ gp).reshape(len(a), b, 3).transpose(0, 1)
        return v + c["translation"] if world else v

    __call__ = forward

    def skin_mesh(self, q: Any = None, name: str = "skin") -> Mesh:
        """The posed skin as a :class:`~engine.mesh.Mesh` (default: rest pose)."""
        with torch.no_grad():
            out = self.forward(self.q() if q is None else q)
        return Mesh(out.vertices[0].double().numpy(), self.faces, name=name)

    def bone_meshes(self, q: Any = None) -> list[Mesh]:
        """Posed bone meshes (world LPS mm); default: rest pose."""
        return self.skeleton.bone_meshes(_as_q(q))

    def joint_centres_mm(self, q: Any = None) -> dict[str, NDArray[np.float64]]:
        """BSM joint centres (world LPS mm); default: rest pose."""
        return self.skeleton.joint_centres_mm(_as_q(q))


def _as_q(q: Any) -> NDArray[np.float64] | None:
    if q is None:
        return None
    t = q.detach() if isinstance(q, torch.Tensor) else torch.as_tensor(np.asarray(q, float))
    return t.reshape(-1)[:N_Q].double().numpy()


def rest_surface(model: Any, shape: Any = None) -> tuple[torch.Tensor, NDArray[np.float64]]:
    """(shape ``(1, S)``, rest surface ``(N, 3)`` world LPS mm) of a body-model shape
    (``(1, S)``, ``{name: value}`` or None for the model's default): the body in its zero
    pose placed by the model's native transform."""
    if isinstance(shape, Mapping):
        shape_t = model.shape_from_dict(dict(shape))
    elif shape is None:
        shape_t = model.default_shape()
    else:
        shape_t = torch.as_tensor(shape, dtype=model.dtype).reshape(1, -1)
    with torch.no_grad():
        out = model(shape_t, model.zero_pose())
    return shape_t, out.vertices[0].double().numpy()


def build_rig(model: Any, shape: Any = None, landmarks: LandmarkSet | None = None,
              generic: GenericSkeleton | None = None, ik_iterations: int = 60, skeleton: str = "learned",
              model_path: Any = None) -> Rig:
    """The rig of ``shape`` (body-model shape ``(1, S)`` or ``{name: value}``; default the
    model's default shape). The rest surface is the body in its zero pose placed by the
    model's native transform (LPS mm); the skeleton's model-frame origin is the world
    origin. ``skeleton``: the placement (:func:`~engine.skeleton.placement.place_skeleton`:
    ``"learned"``, the default, or ``"rules"``; ``model_path``: a trained learned skeleton
    instead of the shipped one). The learned placement is given the body's own measurements and
    sex (:func:`~engine.skeleton.learned.body_measurements`, ~0.1 s)."""
    shape_t, rest = rest_surface(model, shape)
    lms = landmarks or landmarks_for(model.name)
    body = None
    if skeleton != "rules":  # the learned model reads the body's own measurements and sex
        from .learned import body_measurements

        body = body_measurements(model, shape_t)
        body = body if all(np.isfinite(list(body.values()))) else None  # e.g. no sex parameter: surface only
    sk = place_skeleton(rest, lms, generic, ik_iterations=ik_iterations, skeleton=skeleton, model_path=model_path,
                        body=body)
    w = skin_weights(model, sk, rest)
    return Rig(sk, rest, np.asarray(model.faces, np.int64), w, lms, model.name, model.shape_to_dict(shape_t))


def rig_vertex_subset(rig: Rig, count: int, seed: int = 0) -> NDArray[np.int64]:
    """About ``count`` vertices spread over the body (area-uniform by part), for fast fits:
    the vertices are sampled per skeleton body in proportion to their number, at least 8 per
    body that owns skin."""
    rng = np.random.default_rng(seed)
    owner = rig.weights.argmax(1)
    n = rig.n_vertices
    out = []
    for b in np.unique(owner):
        idx = np.flatnonzero(owner == b)
        k = max(8, int(round(count * len(idx) / n)))
        out.append(rng.choice(idx, size=min(k, len(idx)), replace=False))
    return np.sort(np.concatenate(out))
