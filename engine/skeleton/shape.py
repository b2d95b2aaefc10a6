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
        "bicristal": 1000 * float(np.linalg.norm(p["iliocristale_r"] - p["iliocristale_l"])),
    }


#: ANSUR II bony heights (column name -> bony landmark, right side) of :func:`bony_heights_mm`
HEIGHTS = {"trochanterionheight": "trochanterion_r", "lateralfemoralepicondyleheight": "femoral_epicondyle_lat_r",
           "tibialheight": "tibiale_r", "lateralmalleolusheight": "malleolus_lat_r",
           "iliocristaleheight": "iliocristale_r", "acromialheight": "acromion_r"}


def bony_heights_mm(skeleton: Any, floor_mm: float) -> dict[str, float]:
    """ANSUR's bony landmark heights (:data:`HEIGHTS`, mm) of a placed skeleton at rest: the
    landmarks' world height (LPS +z) above ``floor_mm`` (the body's sole, e.g. its lowest
    vertex; ANSUR measures standing, from the floor)."""
    p = skeleton.bony_points()
    w = skeleton.world.apply_np(np.array([p[n] for n in HEIGHTS.values()]))
    return {k: float(z - floor_mm) for k, z in zip(HEIGHTS, w[:, 2])}


def stretch_skeleton(skeleton: Any, residuals_mm: Mapping[str, float], meshes: bool = True) -> Any:
    """A copy of a :class:`~engine.skeleton.placement.SubjectSkeleton` whose bones carry the
    residuals (mm, :data:`QUANTITIES`), as per-segment scale factors ``(L + r) / L``
    (``L`` the skeleton's own :meth:`~engine.skeleton.placement.SubjectSkeleton.measurements_mm`):

    * femur, tibia (with the fibula, one body), humerus, forearm (ulna and radius): stretched along the
      proximal -> distal joint axis (at the rest pose) about the proximal joint, both sides;
      the joints below follow (the knee moves with the femur, the foot with the tibia, ...);
    * bicristal breadth: the pelvis (bones, hip joints and bony points) stretched laterally
      about its mid-plane;
    * bi-acromial breadth: each scapula (with the arm below it) moved sideways by ``r / 2``.

    ``meshes=False`` leaves the bone meshes as they are (for measuring only: faster).
    """
    tree: KinematicTree = skeleton.tree
    names = tree.body_names
    world, centres, bony = skeleton.rest_frames()
    meas = measure_bony(bony)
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
    mid = 0.5 * (bony["iliocristale_r"] + bony["iliocristale_l"])
    maps[pel] = affine_about(mid, bony["iliocristale_r"] - bony["iliocristale_l"], k)
    lateral = bony["acromion_r"] - bony["acromion_l"]
    lateral /= np.linalg.norm(lateral)
    shift = {s: sg * 0.5e-3 * residuals_mm.get("biacromial", 0.0) * lateral for s, sg in (("r", 1.0), ("l", -1.0))}

    def local(i: int) -> tuple[NDArray, NDArray]:
        """The body's map in its own frame at rest: x_local -> A x_local + b."""
        a, b = maps[i]
        t = world[i]
        r, p = t[:3, :3], t[:3, 3]
        return r.T @ a @ r, r.T @ (a @ p + b - p)

    x_pf = tree.parent_offsets.copy()
    for j, p in enumerate(tree.parents):
        if p in maps:
            a, b = local(p)
            x_pf[j, :3, 3] = a @ x_pf[j, :3, 3] + b
        if names[j] in ("scapula_r", "scapula_l"):
            r_p = world[p][:3, :3]
            x_pf[j, :3, 3] += r_p.T @ shift[names[j][-1]]
    # the legs' change moves the feet (their bones lie within ~20 mm of the sole): given the
    # stature, longer legs mean a shorter trunk, so the pelvis is moved by the mean ankle shift
    # the other way and the lumbar arc takes up the difference -- feet, thorax, arms and head
    # stay where the body has them
    joints = list(tree.joints)
    spine = dict(skeleton.model.spine)
    ankle = {}
    for s in ("r", "l"):
        a_f, b_f = maps[names.index(f"femur_{s}")]
        knee = a_f @ centres[f"walker_knee_{s}"] + b_f
        a_t, b_t = maps[names.index(f"tibia_{s}")]
        ankle[s] = knee + a_t @ (centres[f"ankle_{s}"] - centres[f"walker_knee_{s}"])
    delta = 0.5 * ((ankle["r"] - centres["ankle_r"]) + (ankle["l"] - centres["ankle_l"]))  # m, model frame
    root = tree.parents.index(-1)
    x_pf[root, :3, 3] -= delta
    i_lum = names.index("lumbar_body")
    lum = joints[i_lum]
    if isinstance(lum, ConstantCurvatureJoint):
        base = world[tree.parents[i_lum]] @ tree.parent_offsets[i_lum]
        chord = centres["lumbar_spine"] - base[:3, 3]  # L5/S1 -> T12/L1
        d = float(np.linalg.norm(chord))
        new_len = lum.length * max(d - float(-delta @ (chord / d)), 0.3 * d) / d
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
                           skeleton.shape_vector)
