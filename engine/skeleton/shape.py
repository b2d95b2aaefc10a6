"""Stretching a placed skeleton so that its ANSUR bony measurements change by given amounts.

:func:`stretch_skeleton` takes a :class:`~engine.skeleton.placement.SubjectSkeleton` and
per-quantity changes (mm) of :data:`QUANTITIES` (the names of
:meth:`~engine.skeleton.placement.SubjectSkeleton.measurements_mm`) and returns a copy whose
long bones are scaled along their joint axes, whose pelvis is widened and whose shoulder
blades are moved sideways. It is the map from the skeleton shape vector of
:mod:`engine.skeleton.learned` to the skeleton, and the phantoms' individual bone-length
variation (:func:`engine.phantom.bones.apply_bone_residuals`). Model frame (OpenSim axes, m).
"""
from __future__ import annotations

from dataclasses import replace
from typing import Any, Mapping

import numpy as np
from numpy.typing import NDArray

from .bsm import BsmMesh, BsmModel
from .kinematics import ConstantCurvatureJoint, KinematicTree

#: the quantities a stretch changes (mm), in the order of the skeleton shape vector
QUANTITIES = ("femur", "tibia", "humerus", "forearm", "biacromial", "bicristal")
#: the vertical shifts a stretch applies (mm, up; see :func:`stretch_skeleton`), in the order of the skeleton shape vector
SHIFTS = ("ankle", "knee", "pelvis", "acromion")
#: the bodies of each length segment (scaled together about the proximal joint) and its end joints
LENGTH_SEGMENTS = {
    "femur": (("femur",), "hip", "walker_knee"),
    "tibia": (("tibia",), "walker_knee", "ankle"),
    "humerus": (("humerus",), "acromial", "elbow"),
    "forearm": (("ulna", "radius"), "elbow", "radius_hand"),
}


def affine_about(point: NDArray, axis: NDArray, k: float) -> tuple[NDArray, NDArray]:
    """(A, b) of x -> A x + b: scale by ``k`` along unit ``axis`` about ``point``."""
    u = axis / np.linalg.norm(axis)
    a = np.eye(3) + (k - 1.0) * np.outer(u, u)
    return a, point - a @ point



def measure_bony(p: Mapping[str, NDArray]) -> dict[str, float]:
    """:meth:`~engine.skeleton.placement.SubjectSkeleton.measurements_mm` of bony landmarks ``p`` (model frame, m)."""
    s = "r"
    return {
        "femur": 1000 * float(p[f"trochanterion_{s}"][1] - p[f"femoral_epicondyle_lat_{s}"][1]),
        "tibia": 1000 * float(p[f"tibiale_{s}"][1] - p[f"malleolus_lat_{s}"][1]),
        "humerus": 1000 * float(np.linalg.norm(p[f"acromion_{s}"] - p[f"radiale_{s}"])),
        "forearm": 1000 * float(np.linalg.norm(p[f"radiale_{s}"] - p[f"radial_styloid_{s}"])),
        "biacromial": 1000 * float(np.linalg.norm(p["acromion_r"] - p["acromion_l"])),
        "bicristal": 1000 * float(np.linalg.norm(p["bicristale_r"] - p["bicristale_l"])),
    }


#: ANSUR II bony heights (column name -> bony landmark, right side) of :func:`bony_heights_mm`
HEIGHTS = {"trochanterionheight": "trochanterion_r", "lateralfemoralepicondyleheight": "femoral_epicondyle_lat_r",
           "tibialheight": "tibiale_r", "lateralmalleolusheight": "malleolus_lat_r",
           "iliocristaleheight": "iliocristale_r", "acromialheight": "acromion_r"}


#: the leg bodies :func:`ansur_points` turns (the shank about the ankle, the thigh about the knee)
_SHANK_BODIES = ("tibia",)
_THIGH_BODIES = ("femur", "patella")
_FOOT_BODIES = ("talus", "calcn", "toes")
#: the femur's mechanical axis (hip -> knee centre) from the vertical in two-legged stance, the
#: knee medial of the hip (deg; Moreland et al. 1987: the limb's mechanical axis ~3 deg)
FEMUR_STANCE_DEG = 3.0


def ansur_points(skeleton: Any, frames: tuple | None = None) -> dict[str, NDArray[np.float64]]:
    """The skeleton's bony landmarks (model frame, m) in ANSUR's standing posture, heels together,
    from its rest pose, in the frontal plane (turns about the model's anterior axis): each
    shank (tibia with the fibula) turned about its ankle joint centre until it (knee -> ankle
    centre) is vertical, so that the knee joint line is level (Moreland et al. 1987, JBJS
    69-A:745: about parallel to the floor in two-legged stance; the BSM upright, q = 0, has its
    shank vertical and its epicondyles within 4 mm of level); each thigh (femur, patella) carried
    to the turned knee and turned about it until its mechanical axis (hip -> knee) stands
    :data:`FEMUR_STANCE_DEG` from the vertical, the knee medial; the feet stay planted; the
    pelvis and everything above rise by the mean rise of the two hips. For heights only: the
    turned hips no longer meet the pelvis across (a few cm), which no height or length here
    measures.

    A body's rest pose is Anny's A-pose, legs abducted 6-10 deg at the hip -> ankle axis (ankles
    ~440 mm apart): measured there (rule skeletons of 60 ANSUR training bodies), the lateral
    femoral epicondyle stands ~5 mm higher and the (medial) tibiale ~7 mm lower than standing
    (ANSUR's epicondyle - tibiale 12 mm too large), the trochanterion and the lateral malleolus
    ~5 mm higher, the hips ~8 mm lower (:func:`stance_lift_mm`). ``frames``: the skeleton's
    :meth:`~engine.skeleton.placement.SubjectSkeleton.rest_frames` when already at hand."""
    _, centres, bony = frames if frames is not None else skeleton.rest_frames()
    shank_turn, thigh_turn, lift = _stance_turns(centres)
    out = {}
    for name, p in bony.items():
        body = skeleton.bony[name][0]
        base, side = (body[:-2], body[-1]) if body[-2:] in ("_r", "_l") else (body, "")
        if base in _SHANK_BODIES:
            ankle, r = shank_turn[side]
            out[name] = ankle + r @ (p - ankle)
        elif base in _THIGH_BODIES:
            knee, knee2, r = thigh_turn[side]
            out[name] = knee2 + r @ (p - knee)
        elif base in _FOOT_BODIES:
            out[name] = p
        else:
            out[name] = p + lift
    return out


def stance_lift_mm(skeleton: Any, frames: tuple | None = None) -> float:
    """How much higher the pelvis and everything above it stand in ANSUR's posture than at rest
    (mm; :func:`ansur_points`): the straightening of the A-pose legs. A body fitted to a
    stature measured at rest is this much taller standing."""
    _, centres, _ = frames if frames is not None else skeleton.rest_frames()
    return 1000.0 * float(_stance_turns(centres)[2][1])


def _stance_turns(centres: Mapping[str, NDArray]) -> tuple[dict, dict, NDArray]:
    """The turns of :func:`ansur_points` from the rest joint centres (model frame, m): per side
    ``(ankle, R)`` of the shank and ``(knee, turned knee, R)`` of the thigh, and the lift (3,)."""
    from .geometry import rotation_between

    up = np.array([0.0, 1.0, 0.0])
    a = np.radians(FEMUR_STANCE_DEG)
    shank_turn, thigh_turn, rise = {}, {}, []
    for s, sg in (("r", 1.0), ("l", -1.0)):
        hip, knee, ankle = centres[f"hip_{s}"], centres[f"walker_knee_{s}"], centres[f"ankle_{s}"]
        r_s = rotation_between(np.array([0.0, (knee - ankle)[1], (knee - ankle)[2]]), up)
        knee2 = ankle + r_s @ (knee - ankle)
        r_f = rotation_between(np.array([0.0, (hip - knee)[1], (hip - knee)[2]]), np.array([0.0, np.cos(a), sg * np.sin(a)]))
        shank_turn[s], thigh_turn[s] = (ankle, r_s), (knee, knee2, r_f)
        rise.append(float((knee2 + r_f @ (hip - knee) - hip) @ up))
    return shank_turn, thigh_turn, float(np.mean(rise)) * up


def bony_heights_mm(skeleton: Any, floor_mm: float, points: Mapping[str, NDArray] | None = None) -> dict[str, float]:
    """ANSUR's bony landmark heights (:data:`HEIGHTS`, mm) of a placed skeleton: the
    landmarks' world height (LPS +z) above ``floor_mm`` (the body's sole, e.g. its lowest
    vertex; ANSUR measures standing, heels together, from the floor) in ANSUR's posture
    (:func:`ansur_points` of the rest pose). ``points``: those points when already at hand."""
    p = ansur_points(skeleton) if points is None else points
    w = skeleton.world.apply_np(np.array([p[n] for n in HEIGHTS.values()]))
    return {k: float(z - floor_mm) for k, z in zip(HEIGHTS, w[:, 2])}


def stretch_skeleton(skeleton: Any, residuals_mm: Mapping[str, float], meshes: bool = True,
                     shifts_mm: Mapping[str, float] | None = None, frames: tuple | None = None,
                     measured: Mapping[str, float] | None = None) -> Any:
    """A copy of a :class:`~engine.skeleton.placement.SubjectSkeleton` whose bones carry the
    residuals (mm, :data:`QUANTITIES`), as per-segment scale factors ``(L + r) / L``
    (``L`` the skeleton's own :meth:`~engine.skeleton.placement.SubjectSkeleton.measurements_mm`):

    * femur, tibia (with the fibula, one body), humerus, forearm (ulna and radius): stretched along the
      proximal -> distal joint axis (at the rest pose) about the proximal joint, both sides;
      the joints below follow (the knee moves with the femur, the foot with the tibia, ...);
    * bicristal breadth: the pelvis (bones, hip joints and bony points) stretched laterally
      about its mid-plane;
    * bi-acromial breadth: each scapula (with the arm below it) moved sideways by ``r / 2``;

    and the vertical shifts ``shifts_mm`` (:data:`SHIFTS`, mm, model +Y = world +z, up):

    * ``ankle``: the tibia and everything above it rise by the shift; the feet (talus,
      calcaneus, toes) are stretched vertically about the floor (``skeleton.floor_mm``; without
      it the feet's lowest bone vertex) so that their soles stay;
    * ``knee``: the femur and everything above it rise against the tibia (the knee joint
      offset in the femur moves down: the lateral femoral epicondyle -> tibiale gap grows);
    * ``pelvis``: the pelvis stretched vertically about its hip joint centres so that the
      iliac crests rise by the shift (hips, legs and the spine's base stay);
    * ``acromion``: each scapula (with the arm) rises by the shift.

    Whatever moves the pelvis (the legs' lengths, ``ankle``, ``knee``) is taken up by the
    lumbar arc: the thorax, arms and head stay where the body has them (``acromion`` apart).
    ``meshes=False`` leaves the bone meshes as they are (for measuring only: faster);
    ``frames``: the skeleton's own :meth:`~engine.skeleton.placement.SubjectSkeleton.rest_frames`
    when already at hand; ``measured``: its :func:`measure_bony` of :func:`ansur_points`, likewise.
    """
    shifts = {k: 1e-3 * float((shifts_mm or {}).get(k, 0.0)) for k in SHIFTS}  # m
    up = np.array([0.0, 1.0, 0.0])  # model frame (OpenSim +Y = world +z)
    tree: KinematicTree = skeleton.tree
    names = tree.body_names
    world, centres, bony = frames if frames is not None else skeleton.rest_frames()
    meas = measured if measured is not None else measure_bony(ansur_points(skeleton, (world, centres, bony)))
    # per body: an affine map (model frame at rest) applied to its meshes, bony points and child joints
    maps: dict[int, tuple[NDArray, NDArray]] = {}
    for key, (bodies, prox, dist) in LENGTH_SEGMENTS.items():
        k = (meas[key] + residuals_mm.get(key, 0.0)) / meas[key]
        for s in ("r", "l"):
            a, b = affine_about(centres[f"{prox}_{s}"], centres[f"{dist}_{s}"] - centres[f"{prox}_{s}"], k)
            for body in bodies:
                maps[names.index(f"{body}_{s}")] = (a, b)
    pel = names.index("pelvis")
    k = (meas["bicristal"] + residuals_mm.get("bicristal", 0.0)) / meas["bicristal"]
    mid = 0.5 * (bony["bicristale_r"] + bony["bicristale_l"])
    a1, b1 = affine_about(mid, bony["bicristale_r"] - bony["bicristale_l"], k)
    hips = 0.5 * (centres["hip_r"] + centres["hip_l"])
    h_crest = float((0.5 * (bony["iliocristale_r"] + bony["iliocristale_l"]) - hips) @ up)
    a2, b2 = affine_about(hips, up, (h_crest + shifts["pelvis"]) / h_crest)
    maps[pel] = (a2 @ a1, a2 @ b1 + b2)
    lateral = bony["acromion_r"] - bony["acromion_l"]
    lateral /= np.linalg.norm(lateral)
    shift = {s: sg * 0.5e-3 * residuals_mm.get("biacromial", 0.0) * lateral + shifts["acromion"] * up
             for s, sg in (("r", 1.0), ("l", -1.0))}

    def local(i: int) -> tuple[NDArray, NDArray]:
        """The body's map in its own frame at rest: x_local -> A x_local + b."""
        return _local(maps[i], world[i])

    # the legs' change moves the feet (their bones lie within ~20 mm of the sole): given the
    # stature, longer legs mean a shorter trunk, so the pelvis is moved by the mean ankle shift
    # the other way (and up by the ankle shift) and the lumbar arc takes up the difference --
    # feet, thorax, arms and head stay where the body has them
    joints = list(tree.joints)
    spine = dict(skeleton.model.spine)
    a_p, b_p = maps[pel]
    ankle = {}
    for s in ("r", "l"):
        hip = a_p @ centres[f"hip_{s}"] + b_p
        a_f, _ = maps[names.index(f"femur_{s}")]
        knee = hip + a_f @ (centres[f"walker_knee_{s}"] - centres[f"hip_{s}"]) - shifts["knee"] * up
        a_t, _ = maps[names.index(f"tibia_{s}")]
        ankle[s] = knee + a_t @ (centres[f"ankle_{s}"] - centres[f"walker_knee_{s}"])
    delta = 0.5 * ((ankle["r"] - centres["ankle_r"]) + (ankle["l"] - centres["ankle_l"]))  # m, model frame
    move = shifts["ankle"] * up - delta  # the pelvis' (root's) move
    # the feet: stretched vertically (about each body's own joint: one map of the whole foot)
    # so that the ankle follows the tibia while the sole stays on the floor
    floor_y = _floor_y(skeleton, world)
    for s in ("r", "l"):
        h = float((centres[f"ankle_{s}"] @ up) - floor_y)
        rise = float((ankle[s] + move - centres[f"ankle_{s}"]) @ up)
        if abs(rise) > 1e-12 and h > 1e-3:
            for body in ("talus", "calcn", "toes"):
                i = names.index(f"{body}_{s}")
                maps[i] = affine_about(centres[tree.joint_names[i]], up, max(h + rise, 0.2 * h) / h)
    i_lum = names.index("lumbar_body")
    x_pf = tree.parent_offsets.copy()
    for j, p in enumerate(tree.parents):
        if p in maps:
            # the spine's base (L5/S1) takes the pelvis' widening only: the crests' rise over the hips
            # is the ilium's, and the lumbar arc would otherwise have to give up what it takes
            a, b = local(p) if not (p == pel and j == i_lum) else _local((a1, b1), world[p])
            x_pf[j, :3, 3] = a @ x_pf[j, :3, 3] + b
        if names[j] in ("scapula_r", "scapula_l"):
            r_p = world[p][:3, :3]
            x_pf[j, :3, 3] += r_p.T @ shift[names[j][-1]]
        if names[j] in ("tibia_r", "tibia_l"):  # the knee shift: the tibia down against the femur
            x_pf[j, :3, 3] -= world[p][:3, :3].T @ (shifts["knee"] * up)
    root = tree.parents.index(-1)
    x_pf[root, :3, 3] += move
    lum = joints[i_lum]
    if isinstance(lum, ConstantCurvatureJoint):
        base = world[tree.parents[i_lum]] @ tree.parent_offsets[i_lum]
        chord = centres["lumbar_spine"] - base[:3, 3]  # L5/S1 -> T12/L1
        d = float(np.linalg.norm(chord))
        base_move = a1 @ base[:3, 3] + b1 - base[:3, 3] + move  # the pelvis' widening, then the root's move
        new_len = lum.length * max(d - float(base_move @ (chord / d)), 0.3 * d) / d
        joints[i_lum] = ConstantCurvatureJoint(lum.indices, new_len)
        for key, seg in spine.items():
            if seg.body == "lumbar_body":
                spine[key] = replace(seg, length=new_len)
    new_tree = KinematicTree(
        name=tree.name, body_names=list(names), joint_names=list(tree.joint_names), parents=list(tree.parents),
        parent_offsets=x_pf, child_offsets=tree.child_offsets.copy(), joints=joints,
        coordinate_names=list(tree.coordinate_names), ranges=tree.ranges.copy(), defaults=tree.defaults.copy(),
        dependent_names=list(tree.dependent_names), dependent=list(tree.dependent))
    new_meshes = []
    for m in skeleton.model.meshes:
        i = names.index(m.body)
        v = m.vertices
        if meshes and i in maps and m.segment is None:
            a, b = local(i)
            v = v @ a.T + b
        new_meshes.append(BsmMesh(m.name, m.body, v, m.faces, m.segment, m.level))
    new_bony = {}
    for kname, (body, p) in skeleton.bony.items():
        i = names.index(body)
        if i in maps:
            a, b = local(i)
            p = a @ p + b
        new_bony[kname] = (body, p)
    model = BsmModel(skeleton.model.source, new_tree, spine, skeleton.model.scapulae, new_meshes,
                     dict(skeleton.model.rest_in_torso))
    return type(skeleton)(model, skeleton.q_rest.copy(), skeleton.world, dict(skeleton.scales), skeleton.centres,
                           new_bony, skeleton.ik_residual_mm, dict(skeleton.ik), skeleton.placement,
                           skeleton.shape_vector, getattr(skeleton, "floor_mm", None))


def _local(m: tuple[NDArray, NDArray], t: NDArray) -> tuple[NDArray, NDArray]:
    """A model-frame map ``x -> A x + b`` in the frame ``t`` (4x4, at rest) of a body."""
    a, b = m
    r, p = t[:3, :3], t[:3, 3]
    return r.T @ a @ r, r.T @ (a @ p + b - p)


def _floor_y(skeleton: Any, world: NDArray) -> float:
    """The floor's height in the model frame (m, +Y): ``skeleton.floor_mm`` (world z, mm), or
    without it the lowest foot bone vertex at rest (or the lowest foot bony point / joint)."""
    z0 = float(skeleton.world.apply_np(np.zeros(3))[2])
    dz = float(skeleton.world.apply_np(np.array([0.0, 1.0, 0.0]))[2]) - z0  # mm per m
    floor = getattr(skeleton, "floor_mm", None)
    if floor is not None:
        return (float(floor) - z0) / dz
    names = skeleton.tree.body_names
    feet = {names.index(f"{b}_{s}") for b in ("calcn", "toes") for s in ("r", "l")}
    ys = [float((world[names.index(m.body)][:3, :3] @ m.vertices.T)[1].min() + world[names.index(m.body)][1, 3])
          for m in skeleton.model.meshes if names.index(m.body) in feet and len(m.vertices)]
    if not ys:
        ys = [float(world[i][1, 3]) for i in feet]
    return min(ys)
