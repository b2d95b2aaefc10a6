"""The bone groups of the OSSO refinement (a stitched puppet of the BSM skeleton) and the
joints that stitch them.

A group is a set of BSM bone meshes (:meth:`engine.skeleton.placement.SubjectSkeleton.bone_meshes`
names) that moves as one in the refinement: femur (+ patella), tibia + fibula, foot (talus,
calcaneus, toes), scapula, humerus, radius + ulna, hand (carpals, metacarpals, phalanges) on
each side, and the pelvis (hip bones + sacrum), lumbar spine, thorax (T1-T12 + ribs) and head
(C1-C7, skull, jaw). A stitch is a BSM joint centre shared by two groups (``hip_r``: pelvis
and right femur, ...): the refinement keeps the two groups' images of it together.
"""
from __future__ import annotations

from typing import Iterable

#: group -> the left/right partner (symmetric shape term); groups without one are central
SIDED_GROUPS = ("femur", "tibia", "foot", "scapula", "humerus", "forearm", "hand")
CENTRAL_GROUPS = ("pelvis", "lumbar", "thorax", "head")
#: every group, in drawing order (the projected-skeleton label value is the index + 1)
GROUPS: tuple[str, ...] = CENTRAL_GROUPS + tuple(f"{g}_{s}" for s in ("r", "l") for g in SIDED_GROUPS)

#: stitches: (BSM joint, proximal group, distal group); "{s}" is the side
_SIDED_STITCHES = (("hip_{s}", "pelvis", "femur_{s}"), ("walker_knee_{s}", "femur_{s}", "tibia_{s}"),
                   ("ankle_{s}", "tibia_{s}", "foot_{s}"), ("scapulothoracic_{s}", "thorax", "scapula_{s}"),
                   ("acromial_{s}", "scapula_{s}", "humerus_{s}"), ("elbow_{s}", "humerus_{s}", "forearm_{s}"),
                   ("radius_hand_{s}", "forearm_{s}", "hand_{s}"))
STITCHES: tuple[tuple[str, str, str], ...] = (
    ("lumbar_spine", "pelvis", "lumbar"), ("thorax_spine", "lumbar", "thorax"), ("head_spine", "thorax", "head"),
) + tuple(tuple(x.format(s=s) for x in st) for s in ("r", "l") for st in _SIDED_STITCHES)  # type: ignore[misc]

#: left/right group pairs
SYMMETRIC_PAIRS: tuple[tuple[str, str], ...] = tuple((f"{g}_r", f"{g}_l") for g in SIDED_GROUPS)


def group_of(mesh_name: str) -> str | None:
    """The group of a BSM bone mesh name (``r_femur`` -> ``femur_r``, ``capitate_lvs`` ->
    ``hand_l``, ``hat_spine_T4`` -> ``thorax``), or ``None`` when it is no known bone."""
    n = mesh_name
    if n in ("r_pelvis", "l_pelvis", "sacrum"):
        return "pelvis"
    if n.startswith("hat_spine_"):
        level = n[len("hat_spine_"):]
        return {"L": "lumbar", "T": "thorax", "C": "head"}.get(level[:1])
    if n == "hat_ribs":
        return "thorax"
    if n in ("hat_skull", "hat_jaw"):
        return "head"
    if n in ("scapula_r", "scapula_l"):
        return n
    for side in ("r", "l"):
        if n.startswith(f"{side}_"):
            bone = n[2:]
            g = {"femur": "femur", "patella": "femur", "tibia": "tibia", "fibula": "tibia", "talus": "foot",
                 "foot": "foot", "bofoot": "foot"}.get(bone)
            return None if g is None else f"{g}_{side}"
        if n.endswith(f"_{side}v"):
            g = {"humerus": "humerus", "ulna": "forearm", "radius": "forearm"}.get(n[:-3])
            return None if g is None else f"{g}_{side}"
        if n.endswith(f"_{side}vs"):
            return f"hand_{side}"
    return None


def grouped(names: Iterable[str]) -> dict[str, list[int]]:
    """``{group: [indices into names]}`` of the known groups present (names of no group are
    left out: they are not moved by the refinement)."""
    out: dict[str, list[int]] = {}
    for i, n in enumerate(names):
        g = group_of(n)
        if g is not None:
            out.setdefault(g, []).append(i)
    return {g: out[g] for g in GROUPS if g in out}
