"""The skeleton inside the body: joint centres from surface landmarks, a subject-scaled BSM.

Two steps, both for one body shape in its rest pose (vertices in world LPS mm):

1. :func:`joint_centres` -- anatomical joint centres from the skin landmarks of
   :mod:`engine.skeleton.landmarks`, with standard biomechanics methods:

   * **Pelvis frame** (ISB, Wu et al. 2002, J Biomech 35:543): origin midway between the
     ASIS, z from the left to the right ASIS, x anterior in the plane of both ASIS and the
     PSIS midpoint, y = z x x (superior). The skin landmarks are moved onto the bone by the
     mean soft-tissue thickness measured on CT by Mantovani et al. 2016 (Gait Posture
     44:48): 9.7 mm over the ASIS (posteriorly), 19.6 mm over the PSIS (anteriorly).
   * **Hip joint centre**: Harrington et al. 2007 (J Biomech 40:595), the single-variable
     regressions they propose, in the pelvis frame (mm): ``x = -0.24 PD - 9.9``,
     ``y = -0.30 PW - 10.9``, ``z = +-(0.33 PW + 7.3)``; PW = distance between the ASIS,
     PD = distance between the ASIS and PSIS midpoints along x (bony landmarks).
   * **Knee / ankle / elbow / wrist**: midpoints of the femoral epicondyles, the malleoli,
     the humeral epicondyles and the radial and ulnar styloids (ISB: Wu et al. 2002 for the
     lower limb, Wu et al. 2005, J Biomech 38:981, for the upper limb). Skin over both
     landmarks of a pair is thin and roughly symmetric, so the midpoint needs no
     soft-tissue correction. The ankle's height is the BSM's: its talocrural centre lies in
     the talus, ~12 mm below its lateral malleolus (scaled with the foot), not at the
     intermalleolar point, so the ankle is put that far below the skin lateral malleolus
     (ANSUR's landmark), across and along the foot at the intermalleolar point.
   * **Lumbosacral joint (L5/S1)**: the generic model's L5/S1 point in its own ISB pelvis
     frame, scaled by the subject's PD (x) and PW (y, z) -- the scaled-generic-model method
     of OpenSim's Scale tool (Delp et al. 2007, IEEE TBME 54:1940) applied in the ISB frame.
   * **Glenohumeral centre**: the generic model's offset from the bony acromion to its
     humeral-head centre, in the trunk frame (z between the acromions, y superior), scaled
     per axis as the shoulder blade that carries both (:func:`thorax_scale`: bi-acromial
     breadth across, thorax height up, C7 -> jugular notch depth; same scaled-generic
     method); the skin acromion is moved 8 mm into the body first (assumed thickness).
   * **C7/T1 joint**: from the C7 spinous process and the jugular notch skin landmarks, as
     in Reed et al. 1999 (SAE 1999-01-0959): the joint's position in the sagittal frame of
     the C7 -> notch segment, normalised by its length, taken from the Rajagopal 2015 model's
     C7 and CLAV markers and BSM's C7/T1 point.
   * **T12/L1 and C1 (head)**: the BSM points in the sagittal frames of L5/S1 -> C7/T1 and
     C7/T1 -> top of the skull (the skin vertex 6 mm lower, assumed scalp), normalised.
   * **Subtalar joint**: the generic model's offset from the ankle centre in the foot frame
     (heel -> toe), scaled by foot length along and across the foot and by the foot's height
     vertically (the ankle above the calcaneus on a loaded heel pad of 12 mm, assumed, when
     the body's floor is known; :func:`bone_scales` gives the talus, calcaneus and toes the
     same vertical scale). **MTP**: midpoint of the first and fifth
     metatarsal heads. **Hand end**: the third metacarpophalangeal joint.

   Thicknesses marked "assumed" are Intus' choices, not published values
   (:data:`SOFT_TISSUE_MM`).

2. :func:`place_skeleton` -- the BSM skeleton (:mod:`engine.skeleton.bsm`) placed, scaled and
   oriented inside the body, as SKEL does (thesis section 4.5.1), in three moves:

   * **Per-bone scale** ``S_b`` (3 axes, bone frame): lengths from joint-to-joint distances
     (pelvis height: ASIS above the hip centres; depth: PD)
     (femur hip -> knee, tibia knee -> ankle, humerus shoulder -> elbow, forearm elbow ->
     wrist, lumbar L5/S1 -> T12/L1, thorax T12/L1 -> C7/T1, head C1 -> skull top, foot heel
     -> toe, hand wrist -> MCP3; head width from the ears), widths from skeletal breadths measured on the body (skin
     breadth minus twice the soft tissue): bicristal (pelvis width), bi-acromial (thorax
     width; the scapulae take the thorax' three scales, as they lie on it, and their
     ellipsoid joint keeps its rest contact where the scaled thorax puts it),
     bi-trochanteric (femur), knee (patella), elbow and wrist breadths;
     the tibia (which carries the fibula) spans two breadths and takes the geometric mean
     of the knee and bimalleolar scales (a knee-only scale, the old rule, widened the
     distal shank ~1.5x on a wide-kneed body and pushed the malleoli through the skin).
   * **Rest pose** ``q_rest``: inverse kinematics of the scaled skeleton onto the joint
     centres (plus the bony pelvis and acromion points and the epicondylar, malleolar and
     styloid axes, which fix the long-bone twists; the thorax, the lumbar twist and the
     shoulder blades, which these barely determine, held near neutral; Levenberg-Marquardt
     to convergence, deterministic), so that ``q = 0`` keeps its anatomical
     meaning (Rajagopal's upright pose) and the body's own rest pose (Anny's A-pose) is a
     pose ``q_rest`` of the subject's skeleton.
   * **Exact joints**: going down the tree, each joint frame on the parent is moved so that
     its joint centre lands on the regressed one at ``q_rest``, and turned by the smallest
     rotation that aligns the bone's parent -> child joint segment with the regressed
     segment (SKEL's shape-dependent rotation ``R^beta``; the base rotation is the BSM
     bone frame, as the joints' axes follow the bones).

   The result, :class:`SubjectSkeleton`, is a BSM model (same 46 pose DOF, same bodies) in
   the model frame (OpenSim axes, m) with the world transform into LPS mm.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Callable, Mapping

import numpy as np
import torch
from numpy.typing import NDArray

from ..body.model import WorldTransform
from ..errors import InputError, ModelError
from ..mesh import Mesh
from .bsm import POSE_DOF, BsmMesh, BsmModel, SpineSegment, ScapulaJoint, default_bsm
from .functions import MultiplierFunction
from .geometry import MODEL_TO_MM, OPENSIM_TO_LPS, lps_to_opensim, opensim_to_lps, rotation_between
from .kinematics import (CompiledTree, ConstantCurvatureJoint, EllipsoidJoint, JointMotion, KinematicTree,
                         SpatialJoint, fk)
from .landmarks import LandmarkSet
from .lm import LMResult, levenberg_marquardt, torch_threads
from .shape import ansur_points, measure_bony

#: soft-tissue thickness (mm) between a skin landmark and the bone under it; see the module docstring
SOFT_TISSUE_MM: dict[str, float] = {
    "ASIS": 9.7, "PSIS": 19.6,              # Mantovani et al. 2016 (CT, mean)
    "iliocristale": 15.0, "trochanter": 25.0, "acromion": 8.0,   # assumed
    "femoral_epicondyle": 6.0, "humeral_epicondyle": 4.0, "styloid": 3.0, "malleolus": 3.0,  # assumed
    "C7": 5.0, "suprasternale": 5.0, "vertex": 6.0, "heel": 15.0, "toe": 5.0,  # assumed
    # the loaded plantar heel pad under the calcaneal tuberosity, standing (assumed: unloaded
    # pads measure ~15-20 mm and compress to about two thirds under body weight)
    "heel_pad": 12.0,
}
SIDES = (("r", "R"), ("l", "L"))  # (BSM suffix, landmark suffix)
#: regressed joint centres (BSM joint names, plus the L5/S1 point and the hand end)
JOINT_TARGETS = (
    "lumbosacral", "lumbar_spine", "thorax_spine", "head_spine",
    *[f"{j}_{s}" for s, _ in SIDES for j in ("hip", "walker_knee", "ankle", "subtalar", "mtp",
                                             "acromial", "elbow", "radius_hand", "hand_end")],
)
_SCALE_RANGE = (0.5, 2.0)
#: sign of ``shoulder_*_x`` that lifts the arm sideways (abduction), both sides
_ABDUCTION_SIGN = -1.0


def _unit(a: Any) -> NDArray[np.float64]:
    a = np.asarray(a, float)
    n = np.linalg.norm(a)
    if n < 1e-12:
        raise ModelError("degenerate landmark geometry (two landmarks coincide)")
    return a / n


def _frame(origin: NDArray, x_hint: NDArray, z_axis: NDArray) -> NDArray[np.float64]:
    """4x4 frame with ``z`` along ``z_axis`` and ``x`` the part of ``x_hint`` normal to it."""
    z = _unit(z_axis)
    x = _unit(x_hint - (x_hint @ z) * z)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, :3] = np.stack([x, y, z], 1)
    m[:3, 3] = origin
    return m


# -- the generic skeleton's bony landmarks -----------------------------------------------
@dataclass(frozen=True, eq=False)
class GenericSkeleton:
    """The BSM with its bony landmarks (picked on its meshes) and generic reference values.

    ``bony[name] = (body, point in the body frame (m))``; ``rest[name]``: the same point in
    the model frame at ``q = 0`` (m); ``joints``: BSM joint centres at ``q = 0``.
    """

    bsm: BsmModel
    bony: dict[str, tuple[str, NDArray[np.float64]]]
    rest: dict[str, NDArray[np.float64]]
    joints: dict[str, NDArray[np.float64]]
    markers: dict[str, NDArray[np.float64]]  # Rajagopal skin markers used here, model frame at q = 0
    skull_width: float = 0.14  # m, lateral extent of the skull mesh

    def point(self, name: str) -> NDArray[np.float64]:
        return self.rest[name]


def _pick_bony(bsm: BsmModel) -> tuple[dict, dict]:
    """Bony landmarks on the BSM meshes: the vertex sets of :mod:`engine.skeleton.bony`
    (``resources/skeleton/bony_landmarks.json``), as ``{name: (body, point in the body frame)}``
    and ``{name: point in the model frame at q = 0}`` (m)."""
    from .bony import landmark_points

    out = landmark_points(bsm)
    res = bsm.fk(torch.zeros(1, len(POSE_DOF), dtype=torch.float64))
    rest = {}
    for name, (body, p) in out.items():
        t = res.body(body)[0].numpy()
        rest[name] = t[:3, :3] @ p + t[:3, 3]
    return out, rest


@lru_cache(maxsize=1)
def generic_skeleton() -> GenericSkeleton:
    """The default BSM with its bony landmarks (cached; treat as read-only)."""
    from .data import load_rajagopal
    from .kinematics import tree_from_osim

    bsm = default_bsm()
    bony, rest = _pick_bony(bsm)
    res = bsm.fk(torch.zeros(1, len(POSE_DOF), dtype=torch.float64))
    joints = {n: res.joint(n)[0].numpy().copy() for n in res.joint_names}
    seg = bsm.spine["lumbar"]
    raj = load_rajagopal()
    rt = tree_from_osim(raj)
    r0 = fk(rt, torch.as_tensor(rt.defaults[None], dtype=torch.float64))
    torso = r0.body("torso")[0].numpy()
    markers = {}
    for mk in raj.markers:
        if mk.name in ("C7", "CLAV") and mk.body == "torso":
            markers[mk.name] = (torso @ np.r_[mk.location, 1.0])[:3]
    if set(markers) != {"C7", "CLAV"}:
        raise ModelError("the Rajagopal model lacks its C7 / CLAV markers")
    joints["lumbosacral"] = (torso @ np.r_[seg.base, 1.0])[:3]
    joints["hand_end_r"] = rest["MCP3_r"]
    joints["hand_end_l"] = rest["MCP3_l"]
    skull = next(m for m in bsm.meshes if m.name == "hat_skull")
    width = float(np.ptp(skull.vertices[:, 2]))
    return GenericSkeleton(bsm, bony, rest, joints, markers, width)


# -- joint centres --------------------------------------------------------------------------
@dataclass
class JointCentres:
    """Regressed joint centres and bony landmarks of one body (model frame, m; OpenSim axes).

    ``joints``: names of :data:`JOINT_TARGETS`; ``bony``: bony landmark estimates (skin
    landmark moved by the soft tissue); ``pelvis``: ISB pelvis frame (4x4); ``breadths``:
    skeletal breadths (m); ``axes``: unit anatomical axes (lateral for the right side) used to
    orient the long bones.
    """

    joints: dict[str, NDArray[np.float64]]
    bony: dict[str, NDArray[np.float64]]
    pelvis: NDArray[np.float64]
    breadths: dict[str, float]
    axes: dict[str, NDArray[np.float64]]
    skin: dict[str, NDArray[np.float64]] = field(default_factory=dict)

    def world_mm(self, translation_mm: Any = (0.0, 0.0, 0.0)) -> dict[str, NDArray[np.float64]]:
        """Joint centres in world LPS mm."""
        return {k: opensim_to_lps(v, translation_mm) for k, v in self.joints.items()}


def _pelvis_frame(asis_r: NDArray, asis_l: NDArray, psis_r: NDArray, psis_l: NDArray) -> NDArray:
    o = 0.5 * (asis_r + asis_l)
    return _frame(o, o - 0.5 * (psis_r + psis_l), asis_r - asis_l)


def _sagittal(a: NDArray, b: NDArray, lateral: NDArray) -> tuple[NDArray, NDArray]:
    """Unit ``e1`` from a to b and ``e2`` normal to it in the plane normal to ``lateral``
    (sign: ``e2 = lateral x e1``)."""
    lat = _unit(lateral)
    e1 = b - a
    e1 = _unit(e1 - (e1 @ lat) * lat)
    return e1, np.cross(lat, e1)


def _coords(p: NDArray, a: NDArray, b: NDArray, lateral: NDArray) -> NDArray:
    e1, e2 = _sagittal(a, b, lateral)
    d = np.linalg.norm(b - a)
    return np.array([(p - a) @ e1 / d, (p - a) @ e2 / d, (p - a) @ _unit(lateral) / d])


def _uncoords(c: NDArray, a: NDArray, b: NDArray, lateral: NDArray) -> NDArray:
    e1, e2 = _sagittal(a, b, lateral)
    d = np.linalg.norm(b - a)
    return a + d * (c[0] * e1 + c[1] * e2 + c[2] * _unit(lateral))


def joint_centres(landmarks_mm: Mapping[str, Any], generic: GenericSkeleton | None = None,
                  translation_mm: Any = (0.0, 0.0, 0.0), floor_mm: float | None = None) -> JointCentres:
    """Joint centres from skin landmarks ``{name: (3,) world LPS mm}`` (see the module
    docstring for each method). ``translation_mm`` is the world position of the model-frame
    origin (the skeleton's placement); ``floor_mm`` the body's floor (world z, mm: its lowest
    vertex), which sets the feet's height scale (the calcaneus on the heel pad,
    ``breadths["foot_height_r"]`` / ``"_l"``); without it the feet scale uniformly."""
    g = generic or generic_skeleton()
    lm = {k: lps_to_opensim(np.asarray(v, float), translation_mm) for k, v in landmarks_mm.items()}
    t = {k: v / MODEL_TO_MM for k, v in SOFT_TISSUE_MM.items()}
    up = np.array([0.0, 1.0, 0.0])
    # pelvis (ISB) from the bony ASIS / PSIS
    fr = _pelvis_frame(lm["ASIS.R"], lm["ASIS.L"], lm["PSIS.R"], lm["PSIS.L"])
    x_p = fr[:3, 0]
    bony = {
        "ASIS_r": lm["ASIS.R"] - t["ASIS"] * x_p, "ASIS_l": lm["ASIS.L"] - t["ASIS"] * x_p,
        "PSIS_r": lm["PSIS.R"] + t["PSIS"] * x_p, "PSIS_l": lm["PSIS.L"] + t["PSIS"] * x_p,
    }
    pel = _pelvis_frame(bony["ASIS_r"], bony["ASIS_l"], bony["PSIS_r"], bony["PSIS_l"])
    r_p, o_p = pel[:3, :3], pel[:3, 3]
    pw = float(np.linalg.norm(bony["ASIS_r"] - bony["ASIS_l"]))
    pd = float((o_p - 0.5 * (bony["PSIS_r"] + bony["PSIS_l"])) @ r_p[:, 0])
    joints: dict[str, NDArray] = {}
    pw_mm, pd_mm = 1000 * pw, 1000 * pd
    for s, _ in SIDES:
        sg = 1.0 if s == "r" else -1.0
        local = np.array([-0.24 * pd_mm - 9.9, -0.30 * pw_mm - 10.9, sg * (0.33 * pw_mm + 7.3)]) / 1000.0
        joints[f"hip_{s}"] = o_p + r_p @ local
    # the generic pelvis in its own ISB frame
    gp = _pelvis_frame(g.rest["ASIS_r"], g.rest["ASIS_l"], g.rest["PSIS_r"], g.rest["PSIS_l"])
    g_pw = float(np.linalg.norm(g.rest["ASIS_r"] - g.rest["ASIS_l"]))
    g_pd = float((gp[:3, 3] - 0.5 * (g.rest["PSIS_r"] + g.rest["PSIS_l"])) @ gp[:3, 0])
    ls = gp[:3, :3].T @ (g.joints["lumbosacral"] - gp[:3, 3])
    joints["lumbosacral"] = o_p + r_p @ (ls * np.array([pd / g_pd, pw / g_pw, 0.0]))
    lateral = r_p[:, 2]  # subject's right
    for s, S in SIDES:
        joints[f"walker_knee_{s}"] = 0.5 * (lm[f"femoral_epicondyle_lat.{S}"] + lm[f"femoral_epicondyle_med.{S}"])
        bony[f"heel_{s}"] = lm[f"heel.{S}"] + t["heel"] * _unit(lm[f"toe.{S}"] - lm[f"heel.{S}"])
        bony[f"toe_{s}"] = lm[f"toe.{S}"] - t["toe"] * _unit(lm[f"toe.{S}"] - lm[f"heel.{S}"])
        # ankle: ISB's intermalleolar point across and along the foot; its height from the
        # lateral malleolus (ANSUR's landmark) by the generic joint's offset below the bony one
        # (~12 mm), scaled as the foot (heel -> toe length) -- the BSM's talocrural centre lies
        # in the talus, below its malleoli, not between them (at the intermalleolar point the
        # tibia and fibula stood ~15 mm high and the lateral malleolus ~30 mm above ANSUR's)
        ml, mm_ = lm[f"malleolus_lat.{S}"], lm[f"malleolus_med.{S}"]
        g_ml = g.rest[f"malleolus_lat_{s}"]
        s_len = float(np.linalg.norm(bony[f"toe_{s}"] - bony[f"heel_{s}"])
                      / np.linalg.norm(g.rest[f"toe_{s}"] - g.rest[f"heel_{s}"]))
        im = 0.5 * (ml + mm_)
        joints[f"ankle_{s}"] = im + up * (float(ml @ up) + _clamp(s_len) * float((g.joints[f"ankle_{s}"] - g_ml) @ up)
                                          - float(im @ up))
        joints[f"elbow_{s}"] = 0.5 * (lm[f"humeral_epicondyle_lat.{S}"] + lm[f"humeral_epicondyle_med.{S}"])
        joints[f"radius_hand_{s}"] = 0.5 * (lm[f"radial_styloid.{S}"] + lm[f"ulnar_styloid.{S}"])
        joints[f"mtp_{s}"] = 0.5 * (lm[f"MT1.{S}"] + lm[f"MT5.{S}"])
        joints[f"hand_end_{s}"] = lm[f"MCP3.{S}"]
    # trunk frame: z between the acromions (right), y up
    trunk = _frame(0.5 * (lm["acromion.R"] + lm["acromion.L"]), np.cross(up, lm["acromion.R"] - lm["acromion.L"]),
                   lm["acromion.R"] - lm["acromion.L"])
    r_t = trunk[:3, :3]
    for s, S in SIDES:
        sg = 1.0 if s == "r" else -1.0
        inward = -_unit(r_t @ np.array([0.0, 1.0, 0.6 * sg]))  # the landmark rule's direction
        bony[f"acromion_{s}"] = lm[f"acromion.{S}"] + t["acromion"] * inward
    biacromial = float(np.linalg.norm(bony["acromion_r"] - bony["acromion_l"]))
    # spine
    c7_b = lm["C7"] - t["C7"] * r_t[:, 0] * -1.0  # C7 skin is posterior: move anteriorly
    ij_b = lm["suprasternale"] - t["suprasternale"] * r_t[:, 0]
    bony["C7"], bony["suprasternale"] = c7_b, ij_b
    c = _coords(g.joints["thorax_spine"], g.markers["C7"], g.markers["CLAV"], np.array([0, 0, 1.0]))
    joints["thorax_spine"] = _uncoords(c, lm["C7"], lm["suprasternale"], lateral)
    c = _coords(g.joints["lumbar_spine"], g.joints["lumbosacral"], g.joints["thorax_spine"], np.array([0, 0, 1.0]))
    joints["lumbar_spine"] = _uncoords(c, joints["lumbosacral"], joints["thorax_spine"], lateral)
    # glenohumeral centres: the generic offset acromion -> humeral head (generic trunk axes =
    # model axes) scaled per axis as the scapula that carries both is (:func:`thorax_scale`)
    s_scap = thorax_scale(g, lm["C7"], lm["suprasternale"], joints["lumbar_spine"], joints["thorax_spine"],
                          biacromial)
    for s, _ in SIDES:
        d = g.joints[f"acromial_{s}"] - g.rest[f"acromion_{s}"]
        joints[f"acromial_{s}"] = bony[f"acromion_{s}"] + r_t @ (d * s_scap)
    bony["skull_top"] = lm["vertex"] - t["vertex"] * up
    c = _coords(g.joints["head_spine"], g.joints["thorax_spine"], g.rest["skull_top"], np.array([0, 0, 1.0]))
    joints["head_spine"] = _uncoords(c, joints["thorax_spine"], bony["skull_top"], lateral)
    # subtalar: generic offset from the ankle in the foot frame (heel -> toe), scaled by foot
    # length along and across the foot and by the foot's height (ankle above the calcaneus on
    # its heel pad, when the floor is known) vertically
    floor_y = None if floor_mm is None else float(lps_to_opensim(np.array([0.0, 0.0, floor_mm]), translation_mm) @ up)
    foot_h: dict[str, float] = {}
    for s, _ in SIDES:
        gh, gt = g.rest[f"heel_{s}"], g.rest[f"toe_{s}"]
        c = _coords(g.joints[f"subtalar_{s}"], gh, gt, np.array([0, 0, 1.0]))
        off = _coords(g.joints[f"ankle_{s}"], gh, gt, np.array([0, 0, 1.0]))
        dc = c - off
        if floor_y is not None:
            foot_h[f"foot_height_{s}"] = float(joints[f"ankle_{s}"] @ up) - floor_y - t["heel_pad"]
            s_len = float(np.linalg.norm(bony[f"toe_{s}"] - bony[f"heel_{s}"]) / np.linalg.norm(gt - gh))
            dc[1] *= _foot_height_scale(g, s, foot_h[f"foot_height_{s}"]) / s_len
        a = _uncoords(dc, bony[f"heel_{s}"], bony[f"toe_{s}"], lateral) - bony[f"heel_{s}"]
        joints[f"subtalar_{s}"] = joints[f"ankle_{s}"] + a
    # skeletal breadths (skin minus soft tissue on both sides)
    def br(a: str, b: str, tissue: str) -> float:
        return float(np.linalg.norm(lm[a] - lm[b])) - 2 * t[tissue]
    breadths = {
        "pelvis_width": pw, "pelvis_depth": pd, "biacromial": biacromial,
        "bicristal": br("iliocristale.R", "iliocristale.L", "iliocristale"),
        "bitrochanteric": br("trochanter.R", "trochanter.L", "trochanter"), **foot_h,
    }
    axes: dict[str, NDArray] = {}
    for s, S in SIDES:
        breadths[f"knee_{s}"] = br(f"femoral_epicondyle_lat.{S}", f"femoral_epicondyle_med.{S}", "femoral_epicondyle")
        breadths[f"elbow_{s}"] = br(f"humeral_epicondyle_lat.{S}", f"humeral_epicondyle_med.{S}", "humeral_epicondyle")
        breadths[f"wrist_{s}"] = br(f"radial_styloid.{S}", f"ulnar_styloid.{S}", "styloid")
        breadths[f"ankle_{s}"] = br(f"malleolus_lat.{S}", f"malleolus_med.{S}", "malleolus")
        breadths[f"foot_{s}"] = float(np.linalg.norm(bony[f"toe_{s}"] - bony[f"heel_{s}"]))
        sg = 1.0 if s == "r" else -1.0  # axes point to +Z (right) in the generic rest pose
        axes[f"femur_{s}"] = sg * _unit(lm[f"femoral_epicondyle_lat.{S}"] - lm[f"femoral_epicondyle_med.{S}"])
        axes[f"tibia_{s}"] = sg * _unit(lm[f"malleolus_lat.{S}"] - lm[f"malleolus_med.{S}"])
        axes[f"humerus_{s}"] = sg * _unit(lm[f"humeral_epicondyle_lat.{S}"] - lm[f"humeral_epicondyle_med.{S}"])
        axes[f"radius_{s}"] = sg * _unit(lm[f"radial_styloid.{S}"] - lm[f"ulnar_styloid.{S}"])
        axes[f"calcn_{s}"] = _unit(bony[f"toe_{s}"] - bony[f"heel_{s}"])
    return JointCentres(joints, bony, pel, breadths, axes, lm)


# -- the subject-scaled skeleton ------------------------------------------------------------
#: generic axes (bony-landmark pairs) matching JointCentres.axes
_AXIS_POINTS = {
    "femur": ("femoral_epicondyle_lat", "femoral_epicondyle_med"),
    "tibia": ("malleolus_lat", "malleolus_med"),
    "humerus": ("humeral_epicondyle_lat", "humeral_epicondyle_med"),
    "radius": ("radial_styloid", "ulnar_styloid"),
    "calcn": ("toe", "heel"),
}
#: bone -> (joint at its proximal end, joint at its distal end) for length scales / alignment
_SEGMENTS = {
    **{f"femur_{s}": (f"hip_{s}", f"walker_knee_{s}") for s in "rl"},
    **{f"tibia_{s}": (f"walker_knee_{s}", f"ankle_{s}") for s in "rl"},
    **{f"calcn_{s}": (f"subtalar_{s}", f"mtp_{s}") for s in "rl"},
    **{f"humerus_{s}": (f"acromial_{s}", f"elbow_{s}") for s in "rl"},
    **{f"ulna_{s}": (f"elbow_{s}", f"radius_hand_{s}") for s in "rl"},
    **{f"radius_{s}": (f"radioulnar_{s}", f"radius_hand_{s}") for s in "rl"},
    **{f"hand_{s}": (f"radius_hand_{s}", f"hand_end_{s}") for s in "rl"},
}


@dataclass(eq=False)
class SubjectSkeleton:
    """A BSM skeleton placed inside one body (see the module docstring).

    ``model`` is a :class:`~engine.skeleton.bsm.BsmModel` with the subject's tree, scaled
    meshes and spine / scapula geometry: pose it with ``model.fk(pose46, trans3)`` in the
    model frame (m). ``q_rest`` (49,) is the pose of the body's rest surface; ``world`` maps
    the model frame to LPS mm. ``scales[body]`` (3,) the per-axis bone scale; ``centres``
    the regressed joint centres the skeleton was built on (model frame, m); ``bony``: the
    bony landmarks of the generic skeleton, now on the subject's bones (body, local m);
    ``ik_residual_mm`` the rms joint residual of ``q_rest`` and ``ik`` its solver's report
    (:meth:`~engine.skeleton.lm.LMResult.report`: energy, iterations, gradient, step, stop).
    """

    model: BsmModel
    q_rest: NDArray[np.float64]
    world: WorldTransform
    scales: dict[str, NDArray[np.float64]]
    centres: JointCentres
    bony: dict[str, tuple[str, NDArray[np.float64]]]
    ik_residual_mm: float = 0.0
    ik: dict[str, float | str] = field(default_factory=dict)
    #: "rules" or "learned" (:mod:`engine.skeleton.learned`); ``shape_vector``: the learned
    #: correction applied to the rule skeleton (None for the rules)
    placement: str = "rules"
    shape_vector: NDArray[np.float64] | None = None
    #: the body's floor (its lowest rest vertex, world z mm; ANSUR's bony heights are measured
    #: from it, :func:`engine.skeleton.shape.bony_heights_mm`); None when not known
    floor_mm: float | None = None

    @property
    def tree(self) -> KinematicTree:
        return self.model.tree

    def q(self, pose: Any = None, trans: Any = None) -> torch.Tensor:
        """``(B, 49)`` tree coordinates; defaults: the rest pose."""
        if pose is None:
            return torch.as_tensor(self.q_rest[None], dtype=torch.float64)
        return self.model.q(pose, trans if trans is not None else
                            torch.as_tensor(self.q_rest[None, len(POSE_DOF):], dtype=torch.float64))

    def joint_centres_mm(self, q: Any = None) -> dict[str, NDArray[np.float64]]:
        """BSM joint centres in world LPS mm for tree coordinates ``q`` (49,) (default rest)."""
        qt = torch.as_tensor(self.q_rest if q is None else q, dtype=torch.float64).reshape(1, -1)
        res = fk(self.tree, qt)
        c = res.joint_centres[0].numpy()
        return {n: self.world.apply_np(c[i]) for i, n in enumerate(res.joint_names)}

    def bony_points(self, q: Any = None) -> dict[str, NDArray[np.float64]]:
        """Bony landmarks (model frame, m) for tree coordinates ``q`` (default rest)."""
        return self.rest_frames(q)[2]

    def rest_frames(self, q: Any = None) -> tuple[NDArray[np.float64], dict[str, NDArray[np.float64]],
                                                  dict[str, NDArray[np.float64]]]:
        """Body transforms ``(n_bodies, 4, 4)``, joint centres ``{joint: (3,)}`` and bony
        landmarks ``{name: (3,)}`` (model frame, m) for tree coordinates ``q`` (default rest),
        by the vectorised forward kinematics (:class:`~engine.skeleton.kinematics.CompiledTree`,
        compiled once per skeleton)."""
        from .kinematics import CompiledTree

        ct = self.__dict__.get("_compiled")
        if ct is None or ct.tree is not self.tree:
            ct = self.__dict__["_compiled"] = CompiledTree(self.tree)
        qt = torch.as_tensor(self.q_rest if q is None else q, dtype=torch.float64).reshape(1, -1)
        with torch.no_grad():
            tr, c = ct(qt)
        world = tr[0].numpy()
        centres = {n: c[0, i].numpy() for i, n in enumerate(self.tree.joint_names)}
        index = {n: i for i, n in enumerate(self.tree.body_names)}
        out = {}
        for k, (body, p) in self.bony.items():
            t = world[index[body]]
            out[k] = t[:3, :3] @ p + t[:3, 3]
        return world, centres, out

    def bone_meshes(self, q: Any = None) -> list[Mesh]:
        """Posed bone meshes in world LPS mm (default: rest pose), placed by :attr:`world`
        like :meth:`joint_centres_mm` (its rotation included: a skeleton fitted to a turned body)."""
        qt = torch.as_tensor(self.q_rest if q is None else q, dtype=torch.float64).reshape(1, -1)
        n = len(POSE_DOF)
        w = self.world
        if np.allclose(w.rotation, OPENSIM_TO_LPS) and w.scale == MODEL_TO_MM:
            return self.model.world_meshes(qt[:, :n], qt[:, n:], translation_mm=w.translation_mm)
        meshes = self.model.world_meshes(qt[:, :n], qt[:, n:])  # 1000 OPENSIM_TO_LPS model
        a = (w.scale / MODEL_TO_MM) * (np.asarray(w.rotation, float) @ OPENSIM_TO_LPS.T)
        return [Mesh(m.vertices @ a.T + w.translation_mm, m.faces, name=m.name, color=m.color) for m in meshes]

    def measurements_mm(self, q: Any = None) -> dict[str, float]:
        """ANSUR-style bony measurements of the skeleton (mm), heights along +Y (up):
        femur = trochanterion - lateral femoral epicondyle height, tibia = tibiale - lateral
        malleolus height, humerus = acromion-radiale, forearm = radiale-stylion, bi-acromial
        and bicristal breadth (right side for the limbs). Default: in ANSUR's standing posture
        (heels together, :func:`engine.skeleton.shape.ansur_points`) from the rest pose;
        ``q``: at that pose as it is."""
        if q is None:
            return measure_bony(ansur_points(self, self.rest_frames()))
        return measure_bony(self.bony_points(q))


def _clamp(x: float) -> float:
    return float(np.clip(x, *_SCALE_RANGE))


def _foot_height_scale(g: GenericSkeleton, side: str, height: float) -> float:
    """The feet's vertical scale: ``height`` (m; the ankle centre above the calcaneus on its heel
    pad) over the generic ankle centre's height above its lowest calcaneal vertex (model +Y)."""
    return _clamp(height / float(g.joints[f"ankle_{side}"][1] - g.rest[f"calcaneus_bottom_{side}"][1]))


def thorax_scale(g: GenericSkeleton, c7_skin: NDArray, ij_skin: NDArray, lumbar_spine: NDArray,
                 thorax_spine: NDArray, biacromial: float) -> NDArray[np.float64]:
    """Scale (x depth, y height, z width; m / m) of the thorax and of the shoulder blades on
    it: depth from the C7 -> jugular notch skin distance (generic: Rajagopal's C7 -> CLAV
    markers), height from the T12/L1 -> C7/T1 joint distance, width from the bony
    bi-acromial breadth (model frame points, m)."""
    def dist(a: NDArray, b: NDArray) -> float:
        return float(np.linalg.norm(np.asarray(a) - np.asarray(b)))

    s_depth = _clamp(dist(c7_skin, ij_skin) / dist(g.markers["C7"], g.markers["CLAV"]))
    s_height = _clamp(dist(thorax_spine, lumbar_spine) / dist(g.joints["thorax_spine"], g.joints["lumbar_spine"]))
    s_width = _clamp(biacromial / dist(g.rest["acromion_r"], g.rest["acromion_l"]))
    return np.array([s_depth, s_height, s_width])


def bone_scales(jc: JointCentres, g: GenericSkeleton) -> dict[str, NDArray[np.float64]]:
    """Per-bone, per-axis scale factors (bone frame axes x, y, z) from joint-to-joint lengths
    and skeletal breadths (see the module docstring)."""
    b, gj, gr = jc.breadths, g.joints, g.rest
    J = jc.joints

    def length(a: str, c: str, pa: Mapping = J, ga: Mapping = gj) -> float:
        return _clamp(float(np.linalg.norm(pa[c] - pa[a]) / np.linalg.norm(ga[c] - ga[a])))

    def dist(a: NDArray, c: NDArray) -> float:
        return float(np.linalg.norm(a - c))

    out: dict[str, NDArray] = {}
    g_pd = float(np.linalg.norm(0.5 * (gr["ASIS_r"] + gr["ASIS_l"]) - 0.5 * (gr["PSIS_r"] + gr["PSIS_l"])))
    sx = _clamp(b["pelvis_depth"] / g_pd)
    sz = _clamp(b["bicristal"] / dist(gr["bicristale_r"], gr["bicristale_l"]))
    # height: ASIS above the hip joint centres (Harrington's y), subject vs generic
    y_p = jc.pelvis[:3, 1]
    asis = 0.5 * (jc.bony["ASIS_r"] + jc.bony["ASIS_l"])
    hips = 0.5 * (J["hip_r"] + J["hip_l"])
    g_isb = _pelvis_frame(gr["ASIS_r"], gr["ASIS_l"], gr["PSIS_r"], gr["PSIS_l"])
    g_hips = 0.5 * (gj["hip_r"] + gj["hip_l"])
    sy = _clamp(float((asis - hips) @ y_p) / float((g_isb[:3, 3] - g_hips) @ g_isb[:3, 1]))
    out["pelvis"] = np.array([sx, sy, sz])
    s_lumbar = length("lumbosacral", "lumbar_spine")
    out["lumbar_body"] = np.array([s_lumbar, s_lumbar, s_lumbar])
    out["thorax"] = thorax_scale(g, jc.skin["C7"], jc.skin["suprasternale"], J["lumbar_spine"], J["thorax_spine"],
                                 b["biacromial"])
    # head: height C1 -> skull top, width from the ears (auricle centroids about 10 mm outside
    # the skull, plus 6 mm scalp: assumed)
    s_head_h = _clamp(dist(J["head_spine"], jc.bony["skull_top"]) / dist(gj["head_spine"], gr["skull_top"]))
    s_head_w = _clamp((dist(jc.skin["ear.R"], jc.skin["ear.L"]) - 2 * 0.016) / g.skull_width)
    out["head"] = np.array([s_head_w, s_head_h, s_head_w])
    # bi-trochanteric: the trochanter's lateral offset from the hip centre sets the femur width
    lat_p = jc.pelvis[:3, 2]
    for s, _ in SIDES:
        sg = 1.0 if s == "r" else -1.0
        troch_off = 0.5 * b["bitrochanteric"] - sg * float((J[f"hip_{s}"] - jc.pelvis[:3, 3]) @ lat_p)
        g_off = sg * float(gr[f"trochanter_{s}"][2] - gj[f"hip_{s}"][2])
        s_fw = _clamp(troch_off / g_off)
        out[f"femur_{s}"] = np.array([s_fw, length(f"hip_{s}", f"walker_knee_{s}"), s_fw])
        s_kw = _clamp(b[f"knee_{s}"] / dist(gr[f"femoral_epicondyle_lat_{s}"], gr[f"femoral_epicondyle_med_{s}"]))
        # the tibia (with the fibula on it) spans the knee and the ankle: its cross-section
        # scale is the geometric mean of the knee (plateau ~ femoral condyles) and the
        # bimalleolar (distal tibia + fibula) bone-breadth scales, not the knee's alone
        s_aw = _clamp(b[f"ankle_{s}"] / dist(gr[f"malleolus_lat_{s}"], gr[f"malleolus_med_{s}"]))
        s_tw = float(np.sqrt(s_kw * s_aw))
        out[f"tibia_{s}"] = np.array([s_tw, length(f"walker_knee_{s}", f"ankle_{s}"), s_tw])
        out[f"patella_{s}"] = np.full(3, s_kw)
        s_foot = _clamp(b[f"foot_{s}"] / dist(gr[f"heel_{s}"], gr[f"toe_{s}"]))
        # height (bone frame y, up): the ankle above the calcaneus on its heel pad (when the
        # floor is known); a uniform scale from the foot's length put the calcaneus of long-footed
        # bodies near the floor or, with the ankle at its anatomical height, through it
        s_fy = _foot_height_scale(g, s, b[f"foot_height_{s}"]) if f"foot_height_{s}" in b else s_foot
        for body in (f"talus_{s}", f"calcn_{s}", f"toes_{s}"):
            out[body] = np.array([s_foot, s_fy, s_foot])
        # the shoulder blade lies on the ribcage and takes the thorax' scale: bi-acromial
        # across, the thorax height up (a uniform bi-acromial scale, the old rule, raised
        # the acromions above the scaled thorax by (s_biac - s_thorax) x 0.1 m, 15-40 mm on
        # Anny bodies, which the IK met by sliding the scapulae out and down the ellipsoid)
        out[f"scapula_{s}"] = out["thorax"].copy()
        s_ew = _clamp(b[f"elbow_{s}"] / dist(gr[f"humeral_epicondyle_lat_{s}"], gr[f"humeral_epicondyle_med_{s}"]))
        out[f"humerus_{s}"] = np.array([s_ew, length(f"acromial_{s}", f"elbow_{s}"), s_ew])
        s_ww = _clamp(b[f"wrist_{s}"] / dist(gr[f"radial_styloid_{s}"], gr[f"ulnar_styloid_{s}"]))
        s_fa = length(f"elbow_{s}", f"radius_hand_{s}")
        out[f"ulna_{s}"] = np.array([s_ww, s_fa, s_ww])
        out[f"radius_{s}"] = np.array([s_ww, s_fa, s_ww])
        out[f"hand_{s}"] = np.full(3, length(f"radius_hand_{s}", f"hand_end_{s}"))
    return out


def _scaled_motion(joint: JointMotion, r_pf: NDArray, s_parent: NDArray, s_body: NDArray,
                   length: float | None = None) -> JointMotion:
    """The joint's motion for scaled bones: translations scale with the parent bone (in the
    joint frame), spine arcs take a new length, the scapular ellipsoid the thorax' scale."""
    if isinstance(joint, SpatialJoint):
        m = r_pf.T @ np.diag(s_parent) @ r_pf
        axes = []
        for a in joint.axes:
            if not a.rotation:
                v = m @ a.axis
                k = float(np.linalg.norm(v))
                axes.append((False, v / k, a.index, MultiplierFunction(a.function, k)))
            else:
                axes.append((True, a.axis, a.index, a.function))
        return SpatialJoint(axes)
    if isinstance(joint, ConstantCurvatureJoint):
        return ConstantCurvatureJoint(joint.indices, joint.length if length is None else length)
    if isinstance(joint, EllipsoidJoint):
        return _scaled_ellipsoid(joint, s_parent)[0]
    raise ModelError(f"cannot scale a {type(joint).__name__}")


def _scaled_ellipsoid(joint: EllipsoidJoint, s_parent: NDArray) -> tuple[EllipsoidJoint, NDArray[np.float64]]:
    """The scapulothoracic joint on the parent's scaled thorax (its frame is the thorax'
    frame): the ellipsoid scaled per axis, radii ``a S``, and the rest mobiliser frame turned
    so that at ``q = 0`` the scapula sits at the scaled rest contact ``S p0``, where the scaled
    thorax puts the generic contact ``p0``. The joint keeps ``M``'s z on the surface normal,
    which at ``S p0`` is ``unit(n0 / S)``, not the generic ``n0``: without the turn the
    scapula slid to the scaled surface's point with normal ``n0``, which lies out along the
    most stretched axis by about ``S^2`` instead of ``S`` (on Anny bodies the thorax is scaled
    ~1.15-1.35 in width and ~0.9-1.0 in height and depth: acromions 5-10 mm too lateral on
    each side, the scapulae more abducted than the IK's neutral prior lets it undo).
    Returns the joint and ``R``, the turn (thorax frame), which the child offset takes too so
    that the scapula's rest orientation stays the generic one."""
    s = np.asarray(s_parent, float)
    n0 = joint.frame[:, 2]
    n1 = _unit(n0 / s)
    turn = rotation_between(n0, n1)
    return EllipsoidJoint(joint.indices, joint.radii * s, turn @ joint.frame, tuple(joint.signs)), turn


def _tree(base: KinematicTree, x_pf: list, x_cm: list, joints: list) -> KinematicTree:
    return KinematicTree(
        name="BSM (subject)", body_names=list(base.body_names), joint_names=list(base.joint_names),
        parents=list(base.parents), parent_offsets=np.stack(x_pf), child_offsets=np.stack(x_cm),
        joints=joints, coordinate_names=list(base.coordinate_names), ranges=base.ranges.copy(),
        defaults=base.defaults.copy(), dependent_names=list(base.dependent_names),
        dependent=list(base.dependent))


def _scaled_tree(g: GenericSkeleton, scales: Mapping[str, NDArray]) -> KinematicTree:
    """The BSM with every bone scaled (joint locations scaled with their bones)."""
    t = g.bsm.tree
    x_pf, x_cm, joints = [], [], []
    for i, name in enumerate(t.body_names):
        p = t.parents[i]
        sp = np.ones(3) if p < 0 else scales[t.body_names[p]]
        sb = scales[name]
        pf = t.parent_offsets[i].copy()
        pf[:3, 3] = sp * pf[:3, 3]
        cm = t.child_offsets[i].copy()
        cm[:3, 3] = sb * cm[:3, 3]
        j = t.joints[i]
        length = j.length * scales[name][1] if isinstance(j, ConstantCurvatureJoint) else None
        if isinstance(j, EllipsoidJoint) and p >= 0:  # the turned rest frame (:func:`_scaled_ellipsoid`)
            turn = _scaled_ellipsoid(j, sp)[1]
            cm[:3, :3] = cm[:3, :3] @ j.frame.T @ turn @ j.frame
        joints.append(j if p < 0 else _scaled_motion(j, t.parent_offsets[i][:3, :3], sp, sb, length))
        x_pf.append(pf)
        x_cm.append(cm)
    return _tree(t, x_pf, x_cm, joints)


#: weights of the rest-pose IK energy (:func:`_ik`): joint centres and bony points in m^2,
#: anatomical axes (unit vectors), prior toward ``q = 0`` (m^2 / rad^2; ``neutral``: that of
#: :data:`_IK_NEUTRAL`), joint-limit penalty
_IK_WEIGHTS = {"joints": 1.0, "points": 0.3, "axes": 0.002, "prior": 1e-5, "neutral": 1e-2, "limits": 10.0}
#: DOF held near neutral (``q = 0``, Rajagopal's upright pose) by the stronger prior: the
#: targets barely determine them -- the thorax has no bony point of its own (its joints fix
#: only its chord) and the shoulder blades have only the acromion and the glenohumeral
#: centre. With the weak prior alone the converged rest pose (checked on Anny bodies)
#: pitched the thorax up to its 45 deg limit against the lumbar spine and the head, and
#: twisted it 10-20 deg against scapulae slid to their abduction limits (skull, ribs and
#: shoulder blades through the skin), trading anatomy for a third less residual (joint rms
#: 9.2 instead of 11.3 mm over 30 adult bodies; the former LBFGS, never converged, stayed
#: near the upright start at 11.9 mm). 0.1 rad costs as much as a 10 mm joint-centre error.
_IK_NEUTRAL = ("scapula_", "thorax_", "lumbar_twist")
#: the IK stops before a step that would lower the energy by this fraction of it or less
#: (near its rounding; the exact Newton step left is then below about 1e-5 rad)
_IK_PTOL = 1e-12


def _local_point(g: GenericSkeleton, body: str, p_local: NDArray, scales: Mapping[str, NDArray]) -> NDArray:
    return scales[body] * p_local


@lru_cache(maxsize=4)
def _bone_axes(g: GenericSkeleton) -> dict[str, NDArray[np.float64]]:
    """The anatomical axes of :data:`_AXIS_POINTS` in their bones' frames (generic skeleton,
    unit; lateral on both sides as :attr:`JointCentres.axes`), cached per generic skeleton."""
    rest = None
    out = {}
    for s, _ in SIDES:
        for bone, (a, b) in _AXIS_POINTS.items():
            body_a, pa = g.bony[f"{a}_{s}"]
            body_b, pb = g.bony[f"{b}_{s}"]
            body = f"{bone}_{s}"
            if body_a != body or body_b != body:  # both points must be on the oriented bone
                if rest is None:
                    rest = g.bsm.fk(torch.zeros(1, len(POSE_DOF), dtype=torch.float64))
                loc = rest.body(body)[0, :3, :3].numpy().T @ (g.rest[f"{a}_{s}"] - g.rest[f"{b}_{s}"])
            else:
                loc = pa - pb
            local = loc if bone == "calcn" else (1.0 if s == "r" else -1.0) * loc
            out[body] = local / np.linalg.norm(local)
    return out


def _ik_problem(tree: KinematicTree, g: GenericSkeleton, jc: JointCentres, scales: Mapping[str, NDArray]
                ) -> tuple[Callable[[torch.Tensor], torch.Tensor], NDArray, NDArray, int]:
    """The rest-pose IK as least squares (:func:`_ik`): ``(residuals, lo, hi, n_joints)``,
    ``residuals`` ``(B, 49) -> (B, M)`` (joint centres first, ``3 n_joints`` rows in m, then
    the bony points, the axes and the prior, each row scaled by the square root of its
    :data:`_IK_WEIGHTS` weight; without the limit term), ``lo``, ``hi`` (49,) the joint
    limits (none on the root translation)."""
    names = tree.body_names
    jn = tree.joint_names
    targets = [(jn.index(k), v) for k, v in jc.joints.items() if k in jn]
    hand_end = [(names.index(f"hand_{s}"), _local_point(g, f"hand_{s}", g.bony[f"MCP3_{s}"][1], scales),
                 jc.joints[f"hand_end_{s}"]) for s, _ in SIDES]
    points = []
    for k in ("ASIS_r", "ASIS_l", "PSIS_r", "PSIS_l", "acromion_r", "acromion_l", "skull_top"):
        body, p = g.bony[k]
        points.append((names.index(body), _local_point(g, body, p, scales), jc.bony[k]))
    axis_t = [(names.index(body), local, jc.axes[body]) for body, local in _bone_axes(g).items()]
    dt = torch.float64
    ji = torch.tensor([i for i, _ in targets])
    jt = torch.tensor(np.array([v for _, v in targets]), dtype=dt)
    allp = points + hand_end
    pb = torch.tensor([i for i, _, _ in allp])
    pl = torch.tensor(np.array([p for _, p, _ in allp]), dtype=dt)
    pt = torch.tensor(np.array([v for _, _, v in allp]), dtype=dt)
    ab = torch.tensor([i for i, _, _ in axis_t])
    al = torch.tensor(np.array([a for _, a, _ in axis_t]), dtype=dt)
    at = torch.tensor(np.array([a for _, _, a in axis_t]), dtype=dt)
    n = len(POSE_DOF)
    w = {k: float(np.sqrt(v)) for k, v in _IK_WEIGHTS.items()}
    prior = torch.as_tensor([w["neutral" if c.startswith(_IK_NEUTRAL) else "prior"] for c in POSE_DOF], dtype=dt)

    fast = CompiledTree(tree)  # vectorised fk

    def residuals(q: torch.Tensor) -> torch.Tensor:
        b = q.shape[0]
        tr, centres = fast(q)
        wp = (tr[:, pb, :3, :3] @ pl[..., None])[..., 0] + tr[:, pb, :3, 3]
        wa = (tr[:, ab, :3, :3] @ al[..., None])[..., 0]
        return torch.cat([w["joints"] * (centres[:, ji] - jt).reshape(b, -1),
                          w["points"] * (wp - pt).reshape(b, -1),
                          w["axes"] * (wa - at).reshape(b, -1), prior * q[:, :n]], 1)

    lo, hi = np.full(len(tree.ranges), -np.inf), np.full(len(tree.ranges), np.inf)
    lo[:n], hi[:n] = tree.ranges[:n, 0], tree.ranges[:n, 1]
    return residuals, lo, hi, len(targets)


def _ik(tree: KinematicTree, g: GenericSkeleton, jc: JointCentres, scales: Mapping[str, NDArray],
        q0: NDArray, iterations: int = 60) -> tuple[NDArray, float, LMResult]:
    """Rest pose of the scaled skeleton: least squares on joint centres, bony points and
    anatomical axes with a prior toward ``q = 0`` (weak, stronger on :data:`_IK_NEUTRAL`) and
    the joint-limit penalty (:func:`_ik_problem`, weights :data:`_IK_WEIGHTS`), solved to
    convergence (:data:`_IK_PTOL`) by Levenberg-Marquardt (:func:`~engine.skeleton.lm.
    levenberg_marquardt`: all 49 coordinates, one batched forward kinematics per iteration,
    with the secant second-order term: the residuals stay large, about 10 mm, and
    Gauss-Newton alone needs more iterations), on one torch thread so that the result does
    not depend on the caller's thread count: 8-20 iterations, about 0.04 s. Returns (q, rms
    joint residual in mm, the solver's report)."""
    residuals, lo, hi, n_joints = _ik_problem(tree, g, jc, scales)
    with torch_threads(1):
        res = levenberg_marquardt(residuals, torch.as_tensor(q0, dtype=torch.float64), range(len(q0)), lo, hi,
                                  _IK_WEIGHTS["limits"], iterations, ptol=_IK_PTOL, secant=True)
        with torch.no_grad():
            r = residuals(res.x[None])[0, : 3 * n_joints].reshape(-1, 3)
    rms = float(torch.sqrt((r ** 2).sum(-1).mean())) * 1000
    return res.x.numpy().copy(), rms, res


def _initial_pose(tree: KinematicTree, jc: JointCentres, g: GenericSkeleton) -> NDArray:
    """IK start: the generic pose with the pelvis origin where the subject's pelvis frame puts
    it and the arms lowered about as the body's are (abduction from shoulder -> elbow)."""
    q = tree.defaults.copy()
    n = len(POSE_DOF)
    g_isb = _pelvis_frame(g.rest["ASIS_r"], g.rest["ASIS_l"], g.rest["PSIS_r"], g.rest["PSIS_l"])
    q[n:] = jc.pelvis[:3, 3] + (g.joints["ground_pelvis"] - g_isb[:3, 3])
    for s, _ in SIDES:
        d = jc.joints[f"elbow_{s}"] - jc.joints[f"acromial_{s}"]
        sg = 1.0 if s == "r" else -1.0
        abd = float(np.arctan2(sg * d[2], -d[1]))  # from hanging down, in the frontal plane
        q[tree.coordinate_index(f"shoulder_{s}_x")] = _ABDUCTION_SIGN * abd
    return q


#: the skeleton placements :func:`place_skeleton` offers
PLACEMENTS = ("learned", "learned-lengths", "learned-heights", "rules")


def place_skeleton(rest_vertices_mm: Any, landmarks: LandmarkSet, generic: GenericSkeleton | None = None,
                   translation_mm: Any = (0.0, 0.0, 0.0), ik_iterations: int = 60,
                   skeleton: str = "learned", model_path: Any = None,
                   body: Mapping[str, float] | None = None) -> SubjectSkeleton:
    """Place, scale and orient the BSM inside a body given its rest surface ``(N, 3)``
    (world LPS mm) and the landmark definitions of its topology. ``translation_mm`` is where
    the model-frame origin lies in the world (the default puts both origins together).
    ``skeleton``: ``"learned"`` (default) corrects the rule-based skeleton's bone lengths and
    breadths by the model learned from ANSUR II and moves its feet, knees, iliac crests and
    shoulder girdles vertically within anatomical bounds towards ANSUR's bony heights
    (:func:`engine.skeleton.learned.learned_skeleton`, ``shifts="bounded"``);
    ``"learned-lengths"`` applies the lengths and breadths only; ``"learned-heights"`` the
    vertical shifts without bounds (the knee's moves the femur against the tibia); ``"rules"``
    keeps the rule-based placement described in the module docstring. ``model_path``: a
    learned skeleton trained by ``intus train skeleton`` (``learned_skeleton.npz``) instead of
    the shipped one. ``body``: the body's own measurements and sex
    (:func:`engine.skeleton.learned.body_measurements` of its model and shape), which the
    learned model reads beside the surface (without them it predicts from the surface alone)."""
    if skeleton not in PLACEMENTS:
        raise InputError(f"unknown skeleton placement {skeleton!r}: use one of {', '.join(PLACEMENTS)}")
    g = generic or generic_skeleton()
    v = np.asarray(rest_vertices_mm, dtype=np.float64)
    skin = landmarks.as_dict(v)
    sk = _place_rules(v, skin, g, translation_mm, ik_iterations)
    sk.floor_mm = float(v[:, 2].min())
    if skeleton != "rules":
        from .learned import learned_model, learned_skeleton

        shifts = {"learned": "bounded", "learned-lengths": "none", "learned-heights": "free"}[skeleton]
        sk = learned_skeleton(sk, v, skin, learned_model(str(model_path)) if model_path else None,
                              shifts=shifts, body=body)
    return sk


def _place_rules(v: NDArray, skin: Mapping[str, Any], g: GenericSkeleton, translation_mm: Any,
                 ik_iterations: int) -> SubjectSkeleton:
    jc = joint_centres(skin, g, translation_mm, float(v[:, 2].min()))
    scales = bone_scales(jc, g)
    scaled = _scaled_tree(g, scales)
    q_rest, rms, ik = _ik(scaled, g, jc, scales, _initial_pose(scaled, jc, g), ik_iterations)
    hand = {f"hand_{s}": scales[f"hand_{s}"] * g.bony[f"MCP3_{s}"][1] for s, _ in SIDES}
    tree = _exact_tree(scaled, scales, jc, q_rest, hand)
    model = _subject_bsm(g.bsm, tree, scales)
    bony = {k: (b, scales[b] * p) for k, (b, p) in g.bony.items()}
    world = WorldTransform(OPENSIM_TO_LPS, np.asarray(translation_mm, float), MODEL_TO_MM)
    return SubjectSkeleton(model, q_rest, world, scales, jc, bony, rms, ik.report())


def _exact_tree(scaled: KinematicTree, scales: Mapping[str, NDArray], jc: JointCentres,
                q_rest: NDArray, hand_ends: Mapping[str, NDArray]) -> KinematicTree:
    """Move and turn each joint frame so that the joints land on the regressed centres at
    ``q_rest`` and each bone's segment points at its regressed distal joint."""
    names, jn = scaled.body_names, scaled.joint_names
    qf = scaled.expand(torch.as_tensor(q_rest[None], dtype=torch.float64))
    x_pf = [m.copy() for m in scaled.parent_offsets]
    x_cm = [m.copy() for m in scaled.child_offsets]
    joints = list(scaled.joints)
    world: list[NDArray] = []
    targets = jc.joints
    for i, name in enumerate(names):
        p = scaled.parents[i]
        t_p = np.eye(4) if p < 0 else world[p]
        joint = joints[i]
        r_pf = x_pf[i][:3, :3]
        cm_inv = np.linalg.inv(x_cm[i])
        jname = jn[i]
        if isinstance(joint, ConstantCurvatureJoint):
            # base: L5/S1 for the lumbar segment, the parent's origin (previous segment end) otherwise
            base_w = targets["lumbosacral"] if jname == "lumbar_spine" else t_p[:3, 3]
            end_w = targets[jname]
            chord_p = t_p[:3, :3].T @ (end_w - base_w)
            unit_j = ConstantCurvatureJoint(joint.indices, 1.0).transform(qf)[0].numpy()
            f_q = unit_j[:3, 3]
            length = float(np.linalg.norm(chord_p) / np.linalg.norm(f_q))
            joints[i] = ConstantCurvatureJoint(joint.indices, length)
            qrot = rotation_between(r_pf @ f_q, chord_p)
            x_pf[i][:3, :3] = qrot @ r_pf
            x_pf[i][:3, 3] = (np.linalg.inv(t_p) @ np.r_[base_w, 1.0])[:3]
        elif isinstance(joint, SpatialJoint) and p >= 0 and jname in targets:
            xj = joint.transform(qf)[0].numpy()
            qrot = np.eye(3)
            if name in _SEGMENTS:
                _, dist_joint = _SEGMENTS[name]
                # the distal joint's centre in this body's frame (scaled generic), via the chain
                d_local = (hand_ends[name] if name in hand_ends else
                           _chain_point(scaled, x_pf, x_cm, joints, qf, i, jn.index(dist_joint)))
                v1 = r_pf @ xj[:3, :3] @ cm_inv[:3, :3] @ (d_local - (-cm_inv[:3, :3].T @ cm_inv[:3, 3]))
                v2 = t_p[:3, :3].T @ (targets[dist_joint] - targets[jname])
                qrot = rotation_between(v1, v2)
            x_pf[i][:3, :3] = qrot @ r_pf
            loc_p = (np.linalg.inv(t_p) @ np.r_[targets[jname], 1.0])[:3]
            x_pf[i][:3, 3] = loc_p - x_pf[i][:3, :3] @ xj[:3, 3]
        elif jname.startswith("patellofemoral_"):  # the patella hangs where the knee joint does
            knee = jn.index(jname.replace("patellofemoral_", "walker_knee_"))
            x_pf[i][:3, :3] = x_pf[knee][:3, :3] @ scaled.parent_offsets[knee][:3, :3].T @ r_pf
            x_pf[i][:3, 3] = x_pf[knee][:3, 3] + x_pf[i][:3, :3] @ r_pf.T @ (
                scaled.parent_offsets[i][:3, 3] - scaled.parent_offsets[knee][:3, 3])
        elif isinstance(joint, SpatialJoint) and p >= 0 and name in _SEGMENTS:
            # joint not regressed (radioulnar): keep its scaled location, align the bone only
            xj = joint.transform(qf)[0].numpy()
            _, dist_joint = _SEGMENTS[name]
            k = jn.index(dist_joint)
            d_local = _chain_point(scaled, x_pf, x_cm, joints, qf, i, k)
            origin_local = -cm_inv[:3, :3].T @ cm_inv[:3, 3]
            v1 = r_pf @ xj[:3, :3] @ cm_inv[:3, :3] @ (d_local - origin_local)
            centre_w = (t_p @ x_pf[i] @ xj)[:3, 3]
            v2 = t_p[:3, :3].T @ (targets[dist_joint] - centre_w)
            qrot = rotation_between(v1, v2)
            loc_p = x_pf[i][:3, 3] + r_pf @ xj[:3, 3]
            x_pf[i][:3, :3] = qrot @ r_pf
            x_pf[i][:3, 3] = loc_p - x_pf[i][:3, :3] @ xj[:3, 3]
        xm = t_p @ x_pf[i] @ joints[i].transform(qf)[0].numpy()
        world.append(xm @ np.linalg.inv(x_cm[i]))
    return _tree(scaled, x_pf, x_cm, joints)


def _chain_point(tree: KinematicTree, x_pf: list, x_cm: list, joints: list, qf: torch.Tensor,
                 i: int, k: int) -> NDArray:
    """Position of joint ``k``'s centre (a descendant of body ``i``) in body ``i``'s frame."""
    chain = []
    j = k
    while j != i:
        if j < 0:
            raise ModelError(f"joint {tree.joint_names[k]!r} is not below body {tree.body_names[i]!r}")
        chain.append(j)
        j = tree.parents[j]
    t = np.eye(4)
    for j in reversed(chain):
        xm = t @ x_pf[j] @ joints[j].transform(qf)[0].numpy()
        if j == k:
            return xm[:3, 3]
        t = xm @ np.linalg.inv(x_cm[j])
    raise ModelError("empty joint chain")  # pragma: no cover


def _subject_bsm(bsm: BsmModel, tree: KinematicTree, scales: Mapping[str, NDArray]) -> BsmModel:
    meshes = [BsmMesh(m.name, m.body, m.vertices * scales[m.body], m.faces, m.segment, m.level)
              for m in bsm.meshes]
    spine = {}
    for s, seg in bsm.spine.items():
        i = tree.body_index(seg.body)
        j = tree.joints[i]
        assert isinstance(j, ConstantCurvatureJoint)
        sc = scales[seg.body]
        spine[s] = SpineSegment(seg.name, seg.body, seg.parent, seg.levels, seg.base * sc, seg.end * sc, j.length)
    scap = {}
    for side, sj in bsm.scapulae.items():
        sc = scales["thorax"]
        ej = tree.joints[tree.body_index(f"scapula_{side}")]
        frame = ej.frame if isinstance(ej, EllipsoidJoint) else sj.frame  # turned (:func:`_scaled_ellipsoid`)
        scap[side] = ScapulaJoint(sj.side, sj.centre * sc, sj.radii * sc, sj.contact * sc, frame)
    return BsmModel(bsm.source, tree, spine, scap, meshes, dict(bsm.rest_in_torso))
