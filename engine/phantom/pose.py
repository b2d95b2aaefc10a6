"""Posed phantoms: the subject's body and true skeleton moved together out of the lying pose.

A phantom is built in the lying pose (:data:`engine.phantom.tissues.LYING_POSE`: arms about
16 degrees from the trunk, legs straight, head straight) and its true skeleton is the rig fit
to that skin (:func:`engine.phantom.bones.skeleton_bones_in_body`, BSM coordinates ``q``).
A *posed* phantom (``PhantomSettings(pose="random")``) changes ``q`` by a seeded draw
(:func:`draw_pose`) and moves everything with the skeleton's kinematics:

* the bones are the skeleton posed at the new ``q`` (rigid per BSM body, about the
  skeleton's own joint centres);
* the skin and the lean surface follow by linear blend skinning *from the lying state*,
  with the rig's skinning weights (Anny's own weights carried over to the BSM bodies,
  :func:`engine.skeleton.rig.skin_weights`)::

      v' = sum_b W[v, b] G_b v,   G_b = M T_b(q') T_b(q)^-1 M^-1

  (``T_b`` the body frames in the model frame, m; ``M`` the skeleton's model -> world LPS mm
  similarity), so bones and skin stay consistent by construction;
* Anny's landmark joints move with the BSM body of their parent bone;
* the organs and fat depots (lungs, VAT, IMAT) are then made in the posed body (they depend
  on the trunk only), and the tables, MRI and DXA follow as for any phantom.

The draw (:func:`draw_pose`, degrees, independently per side): each upper arm abducted
5-60 degrees further from the trunk in the coronal plane, each elbow flexed 0-25 degrees,
each leg abducted 0-12.5 degrees (the legs 0-25 degrees apart), the head turned -30..30
degrees about the body axis and tilted -10..10 degrees sideways. Every increment goes on a
BSM coordinate (shoulder abduction ``shoulder_*_x``, ``elbow_flexion_*``,
``hip_adduction_*``, ``head_twist``, ``head_bending``) and is clipped to the joint limits;
the realised angles are measured back from the posed joint centres
(:func:`engine.fitting.dxa_pose.coronal_angles`) and saved with the truth.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Any, Mapping

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError, ModelError
from ..mesh import Mesh
from .tissues import COLORS, BodyTissues

#: the pose options of :class:`~engine.phantom.generate.PhantomSettings` (None: the lying pose)
POSES = ("random",)
#: ranges (degrees) of the random pose, per side where a limb has one
ARM_ABDUCTION_DEG = (5.0, 60.0)
ELBOW_FLEXION_DEG = (0.0, 25.0)
LEG_ABDUCTION_DEG = (0.0, 12.5)
HEAD_TURN_DEG = (-30.0, 30.0)
HEAD_TILT_DEG = (-10.0, 10.0)
#: BSM joint centre -> the joint name used by the coronal angles (Anny landmark names)
BSM_JOINTS = {"acromial_l": "shoulder.L", "acromial_r": "shoulder.R", "elbow_l": "elbow.L",
              "elbow_r": "elbow.R", "radius_hand_l": "wrist.L", "radius_hand_r": "wrist.R",
              "hip_l": "hip.L", "hip_r": "hip.R", "walker_knee_l": "knee.L", "walker_knee_r": "knee.R",
              "ankle_l": "ankle.L", "ankle_r": "ankle.R", "head_spine": "neck"}


def check_pose(pose: str | None) -> None:
    """Raise :class:`InputError` unless ``pose`` is None or one of :data:`POSES`."""
    if pose is not None and pose not in POSES:
        raise InputError(f"the phantom pose must be None (lying pose) or one of {list(POSES)}, not {pose!r}")


def _lateral_sign(skeleton: Any, q: NDArray, dof: str, joint: str, side: str) -> float:
    """+1 or -1: the sign of a change of ``dof`` that moves ``joint`` away from the midline."""
    from ..skeleton.fit import COORDS

    q1 = np.array(q, float)
    q1[COORDS.index(dof)] += 0.05
    a, b = skeleton.joint_centres_mm(q)[joint], skeleton.joint_centres_mm(q1)[joint]
    lateral = 1.0 if side == "l" else -1.0  # +x is the subject's left (LPS)
    return 1.0 if (b[0] - a[0]) * lateral > 0 else -1.0


def draw_pose(rng: np.random.Generator) -> dict[str, float]:
    """One random pose as increments (degrees) of named movements: ``arm_abduction_l/r``,
    ``elbow_flexion_l/r``, ``leg_abduction_l/r``, ``head_turn``, ``head_tilt`` (ranges in
    the module docstring; left drawn before right)."""
    out: dict[str, float] = {}
    for s in ("l", "r"):
        out[f"arm_abduction_{s}"] = float(rng.uniform(*ARM_ABDUCTION_DEG))
        out[f"elbow_flexion_{s}"] = float(rng.uniform(*ELBOW_FLEXION_DEG))
        out[f"leg_abduction_{s}"] = float(rng.uniform(*LEG_ABDUCTION_DEG))
    out["head_turn"] = float(rng.uniform(*HEAD_TURN_DEG))
    out["head_tilt"] = float(rng.uniform(*HEAD_TILT_DEG))
    return out


def posed_q(skeleton: Any, q: NDArray, movements_deg: Mapping[str, float]) -> NDArray[np.float64]:
    """The skeleton coordinates ``q`` (49,) with the movements (:func:`draw_pose`) applied
    and clipped to the joint limits. Abductions move the distal joint laterally whatever the
    coordinate's sign convention (checked on the skeleton)."""
    from ..skeleton.fit import COORDS

    out = np.array(q, float)
    ranges = np.asarray(skeleton.tree.ranges, float)

    def add(dof: str, deg: float, sign: float = 1.0) -> None:
        i = COORDS.index(dof)
        out[i] = float(np.clip(out[i] + sign * np.radians(deg), ranges[i, 0], ranges[i, 1]))

    for s in ("l", "r"):
        if f"arm_abduction_{s}" in movements_deg:
            add(f"shoulder_{s}_x", movements_deg[f"arm_abduction_{s}"],
                _lateral_sign(skeleton, q, f"shoulder_{s}_x", f"elbow_{s}", s))
        if f"elbow_flexion_{s}" in movements_deg:
            add(f"elbow_flexion_{s}", movements_deg[f"elbow_flexion_{s}"])
        if f"leg_abduction_{s}" in movements_deg:
            add(f"hip_adduction_{s}", movements_deg[f"leg_abduction_{s}"],
                _lateral_sign(skeleton, q, f"hip_adduction_{s}", f"walker_knee_{s}", s))
    if "head_turn" in movements_deg:
        add("head_twist", movements_deg["head_turn"])
    if "head_tilt" in movements_deg:
        add("head_bending", movements_deg["head_tilt"])
    return out


def relative_transforms_mm(skeleton: Any, q_from: NDArray, q_to: NDArray) -> NDArray[np.float64]:
    """``(n_bodies, 4, 4)`` world (LPS mm) transforms carrying each BSM body from its place
    at ``q_from`` to its place at ``q_to`` (rigid): ``M T_b(q_to) T_b(q_from)^-1 M^-1``."""
    from ..skeleton.geometry import MODEL_TO_MM

    t0 = skeleton.rest_frames(q_from)[0]
    t1 = skeleton.rest_frames(q_to)[0]
    w = skeleton.world
    m = np.eye(4)
    m[:3, :3] = MODEL_TO_MM * np.asarray(w.rotation, float)
    m[:3, 3] = np.asarray(w.translation_mm, float)
    return m @ t1 @ np.linalg.inv(t0) @ np.linalg.inv(m)


def skin_points(points: NDArray, weights: NDArray, transforms: NDArray) -> NDArray[np.float64]:
    """Linear blend skinning of ``points`` (N, 3) with ``weights`` (N, n_bodies) under the
    world transforms (n_bodies, 4, 4)."""
    p = np.asarray(points, float)
    blended = np.einsum("nb,bij->nij", np.asarray(weights, float), transforms[:, :3, :])  # (N, 3, 4)
    return np.einsum("nij,nj->ni", blended[:, :, :3], p) + blended[:, :, 3]


def _joint_weights(model: Any, joint_names: list[str], body_names: list[str]) -> dict[str, NDArray[np.float64]]:
    """Per Anny landmark joint: the BSM body shares of its parent bone (a joint turns with
    its parent)."""
    from ..skeleton.rig import ANNY_TO_BSM, _anny_key

    index = {n: i for i, n in enumerate(model.joint_names)}
    out = {}
    for name in joint_names:
        j = model.landmarks.get(name, index.get(name))
        w = np.zeros(len(body_names))
        if j is None:
            out[name] = w
            continue
        parent = model.joint_parents[int(j)]
        bone = model.joint_names[parent if parent >= 0 else int(j)]
        for body, share in ANNY_TO_BSM.get(_anny_key(bone), {"pelvis": 1.0}).items():
            if body.startswith("forearm_"):
                body = f"ulna_{body[-1]}"
            w[body_names.index(body)] += share
        out[name] = w / max(w.sum(), 1e-12)
    return out


def pose_body(model: Any, tissues: BodyTissues, skeleton: Any, weights: NDArray, q_from: NDArray,
              q_to: NDArray) -> BodyTissues:
    """The skin, lean surface and landmark joints of ``tissues`` (no regions or bones yet)
    moved from the skeleton pose ``q_from`` to ``q_to`` (see the module docstring);
    ``weights`` (N_skin, n_bodies) the rig's skinning weights."""
    if len(weights) != len(tissues.skin.vertices):
        raise ModelError("the skinning weights and the phantom skin have different vertex counts")
    g = relative_transforms_mm(skeleton, q_from, q_to)
    skin = skin_points(tissues.skin.vertices, weights, g)
    lean_w = weights[tissues.lean_index] if tissues.lean_index is not None else None
    if lean_w is None or len(lean_w) != len(tissues.lean.vertices):
        raise ModelError("the phantom's lean surface has no skin correspondence to pose it with")
    lean = skin_points(tissues.lean.vertices, lean_w, g)
    bodies = list(skeleton.tree.body_names)
    jw = _joint_weights(model, list(tissues.joints), bodies)
    joints = {k: skin_points(np.asarray(v, float)[None], jw[k][None], g)[0] if jw[k].any() else np.asarray(v, float)
              for k, v in tissues.joints.items()}
    return replace(tissues, skin=Mesh(skin, tissues.skin.faces, name=tissues.skin.name, color=tissues.skin.color),
                   lean=Mesh(lean, tissues.lean.faces, name=tissues.lean.name, color=tissues.lean.color),
                   joints=joints)


def posed_bones(skeleton: Any, q: NDArray, faces: Mapping[str, NDArray] | None = None) -> list[Mesh]:
    """The skeleton's bone meshes at ``q`` (LPS mm), with the outward-wound faces given."""
    faces = faces or {}
    return [Mesh(m.vertices, faces.get(m.name, m.faces), name=m.name, color=COLORS["bone"])
            for m in skeleton.bone_meshes(q)]


#: length (mm) of the head axis whose end is the ``head`` point of :func:`skeleton_joints`
HEAD_AXIS_MM = 150.0


def skeleton_joints(skeleton: Any, q: NDArray) -> dict[str, NDArray[np.float64]]:
    """The joints of the coronal angles (:data:`BSM_JOINTS` names, plus ``head``: the neck
    joint moved :data:`HEAD_AXIS_MM` along the head segment's axis, so that turning the head
    about its axis leaves it, and tilting moves it) of the skeleton at ``q`` (LPS mm)."""
    jc = skeleton.joint_centres_mm(q)
    out = {name: np.asarray(jc[k], float) for k, name in BSM_JOINTS.items() if k in jc}
    names = list(skeleton.tree.body_names)
    if "head" in names and "neck" in out:
        t = skeleton.rest_frames(q)[0][names.index("head")]
        axis = np.asarray(skeleton.world.rotation, float) @ t[:3, 1]
        out["head"] = out["neck"] + HEAD_AXIS_MM * axis / np.linalg.norm(axis)
    return out


def pose_truth(skeleton: Any, q_lying: NDArray, q_posed: NDArray, movements_deg: Mapping[str, float],
               kind: str) -> dict[str, Any]:
    """JSON-ready truth of a posed phantom: the drawn movements (deg), the lying and posed
    ``q`` (rad / m), the posed joints (LPS mm) and the coronal angles (deg,
    :func:`engine.fitting.dxa_pose.coronal_angles`) of the lying and the posed skeleton."""
    from ..fitting.dxa_pose import coronal_angles

    j_lying, j_posed = skeleton_joints(skeleton, q_lying), skeleton_joints(skeleton, q_posed)
    return {"pose": kind, "movements_deg": {k: float(v) for k, v in movements_deg.items()},
            "q_lying": [float(v) for v in q_lying], "q_posed": [float(v) for v in q_posed],
            "joints_mm": {k: [float(x) for x in v] for k, v in j_posed.items()},
            "coronal_angles_deg": coronal_angles(j_posed),
            "coronal_angles_lying_deg": coronal_angles(j_lying),
            "frame": "joints in world LPS mm of the free (untabled) body; angles in the coronal (x-z) plane"}


class Posing:
    """The ``deform`` step of :func:`engine.phantom.tissues.build_tissues` for a posed
    phantom: given the lying skin, lean surface and joints, it places the true skeleton
    (:func:`engine.phantom.bones.skeleton_bones_in_body`, with ``residuals_mm``), draws the
    pose from ``rng`` (:func:`draw_pose`) and returns the posed body (:func:`pose_body`).
    Afterwards ``placed`` holds the posed skeleton (q, bones, joint centres, ``pose``) and
    ``truth`` the pose truth (:func:`pose_truth`)."""

    def __init__(self, model: Any, phenotype: Mapping[str, float], residuals_mm: Mapping[str, float],
                 rng: np.random.Generator, kind: str = "random", cancel: Any = None,
                 placement: str = "learned") -> None:
        check_pose(kind)
        self.model, self.phenotype, self.residuals = model, dict(phenotype), dict(residuals_mm)
        self.placement = placement
        self.rng, self.kind, self.cancel = rng, kind, cancel
        self.placed: Any = None
        self.truth: dict[str, Any] | None = None

    def __call__(self, lying: BodyTissues) -> BodyTissues:
        from .bones import rajagopal_rest_bones, skeleton_bones_in_body

        placed = skeleton_bones_in_body(self.model, self.phenotype, lying, self.residuals, self.cancel,
                                        self.placement)
        movements = draw_pose(self.rng)
        sk = placed.skeleton
        q1 = posed_q(sk, placed.q, movements)
        posed = pose_body(self.model, lying, sk, placed.rig.weights, placed.q, q1)
        faces = {n: fc for n, _, _, fc in rajagopal_rest_bones()[0]}
        self.truth = pose_truth(sk, placed.q, q1, movements, self.kind)
        self.placed = replace(placed, q=q1, bones=posed_bones(sk, q1, faces), joints_mm=sk.joint_centres_mm(q1),
                              pose=self.truth)
        return posed
