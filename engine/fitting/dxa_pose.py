"""Pose of a lying subject in the coronal (DXA) plane: angle conventions and an estimate from
the skin silhouette.

**Angles** (:func:`coronal_angles`, degrees) are measured in the coronal plane, i.e. on the
(x, z) = (left, superior) coordinates of world LPS points, or on the same axes of a DXA
image (columns -> +L, rows -> inferior, :func:`engine.dxa.coronal_geometry`). The trunk axis
``u`` runs from the hip-joint midpoint to the shoulder midpoint; ``l`` is ``u`` turned a
quarter to the subject's left. A limb segment ``a -> b`` of side ``s`` has the angle
``atan2(lateral, down)`` with ``down = -(b - a) . u`` and ``lateral = +-(b - a) . l`` (+ for
the left side, - for the right), so 0 is along the body axis and positive is away from the
midline (abduction):

* ``shoulder_abduction_l/r`` shoulder -> elbow, ``forearm_abduction_l/r`` elbow -> wrist,
  ``elbow_l/r`` = forearm - upper arm (the in-plane bend at the elbow);
* ``hip_abduction_l/r`` hip -> knee, ``shank_abduction_l/r`` knee -> ankle, ``knee_l/r``
  = shank - thigh;
* ``head_tilt``: neck -> head against ``u``, positive toward the subject's left;
  ``trunk_tilt``: ``u`` against the image's superior axis, positive toward the left.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Mapping

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError
from ..geometry import Geometry

if TYPE_CHECKING:
    import torch

#: the joints of the coronal angles (Anny landmark names)
POSE_JOINTS = ("shoulder.L", "shoulder.R", "elbow.L", "elbow.R", "wrist.L", "wrist.R", "hip.L", "hip.R",
               "knee.L", "knee.R", "ankle.L", "ankle.R", "neck", "head")
#: limb segments: (angle name, proximal joint, distal joint) with {s} / {S} the side
LIMB_SEGMENTS = (("shoulder_abduction_{s}", "shoulder.{S}", "elbow.{S}"),
                 ("forearm_abduction_{s}", "elbow.{S}", "wrist.{S}"),
                 ("hip_abduction_{s}", "hip.{S}", "knee.{S}"),
                 ("shank_abduction_{s}", "knee.{S}", "ankle.{S}"))


def _xz(p: NDArray) -> NDArray[np.float64]:
    a = np.asarray(p, float).reshape(-1)
    if a.size == 3:
        return a[[0, 2]]
    if a.size == 2:
        return a
    raise InputError(f"a joint must be a 3-D (LPS) or 2-D (x, z) point, got {a.size} values")


def trunk_axes(joints: Mapping[str, NDArray]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(u, l): unit trunk axis (hips -> shoulders) and the subject's left, in (x, z) mm."""
    for k in ("shoulder.L", "shoulder.R", "hip.L", "hip.R"):
        if k not in joints:
            raise InputError(f"the coronal angles need the joint {k!r}")
    sh = 0.5 * (_xz(joints["shoulder.L"]) + _xz(joints["shoulder.R"]))
    hp = 0.5 * (_xz(joints["hip.L"]) + _xz(joints["hip.R"]))
    u = sh - hp
    n = float(np.linalg.norm(u))
    if n < 1e-6:
        raise InputError("the shoulders and hips coincide: no trunk axis")
    u = u / n
    return u, np.array([u[1], -u[0]])


def segment_angle(a: NDArray, b: NDArray, u: NDArray, l: NDArray, side: str) -> float:
    """Angle (deg) of the segment ``a -> b`` of ``side`` 'l' / 'r' (see the module docstring)."""
    d = _xz(b) - _xz(a)
    lat = float(d @ l) * (1.0 if side == "l" else -1.0)
    return math.degrees(math.atan2(lat, -float(d @ u)))


def coronal_angles(joints: Mapping[str, NDArray]) -> dict[str, float]:
    """The coronal angles (deg, module docstring) of ``joints`` ({:data:`POSE_JOINTS` name:
    LPS mm point, or (x, z)}); angles whose joints are missing are left out."""
    u, l = trunk_axes(joints)
    out: dict[str, float] = {}
    for s in ("l", "r"):
        S = s.upper()
        for name, a, b in LIMB_SEGMENTS:
            a, b = a.format(S=S), b.format(S=S)
            if a in joints and b in joints:
                out[name.format(s=s)] = segment_angle(joints[a], joints[b], u, l, s)
        for joint, prox, dist in (("elbow", "shoulder_abduction", "forearm_abduction"),
                                  ("knee", "hip_abduction", "shank_abduction")):
            if f"{prox}_{s}" in out and f"{dist}_{s}" in out:
                out[f"{joint}_{s}"] = out[f"{dist}_{s}"] - out[f"{prox}_{s}"]
    if "neck" in joints and "head" in joints:
        d = _xz(joints["head"]) - _xz(joints["neck"])
        out["head_tilt"] = math.degrees(math.atan2(float(d @ l), float(d @ u)))
    out["trunk_tilt"] = math.degrees(math.atan2(float(u[0]), float(u[1])))
    return out


# -- the estimate from the silhouette ------------------------------------------------------------
#: body proportions (fractions of the stature) of the anatomical joint centres (BSM:
#: glenohumeral, elbow, wrist, hip, knee, ankle centres, the head segment's base) measured on
#: the true skeletons of 8 posed phantoms (seed 21; mean, sd <= 0.011): joint depths below the
#: head top, half-distances from the midline, segment lengths (joint to joint)
PROPORTIONS = {"shoulder_depth": 0.199, "shoulder_half": 0.128, "hip_depth": 0.4666, "hip_half": 0.0519,
               "upper_arm": 0.1718, "forearm": 0.1651, "thigh": 0.236, "shank": 0.2653, "neck_depth": 0.108}
#: the limb widths (fractions of the stature) assumed where a limb touches the trunk or the
#: other limb and its own width cannot be measured
ASSUMED_WIDTH = {"upper_arm": 0.05, "forearm": 0.04, "thigh": 0.085, "shank": 0.06}
#: the polar search: radii (fractions of the segment length) and angles (deg from down)
_RADII = np.linspace(0.35, 0.9, 12)
_ARM_PHI = np.arange(-20.0, 140.01, 0.5)
_LEG_PHI = np.arange(-60.0, 70.01, 0.5)


@dataclass
class DxaPose:
    """A pose estimated from a DXA skin mask (:func:`estimate_dxa_pose`).

    ``joints``: {:data:`POSE_JOINTS` name: (x, z)} in mm on the world's left / superior axes
    (LPS x and z of the image plane); ``angles``: the coronal angles (deg, module docstring);
    ``stature_mm``: the stature used for the proportions; ``limbs``: per segment
    (``"upper_arm_l"``, ...) ``"free"`` when its silhouette was apart from the rest on most
    radii, ``"touching"`` when its axis came from its outer edge and an assumed width,
    ``"prior"`` when nothing was found (the lying reference angle kept).
    """

    joints: dict[str, NDArray[np.float64]]
    angles: dict[str, float]
    stature_mm: float
    limbs: dict[str, str] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"joints_mm": {k: [float(x) for x in v] for k, v in self.joints.items()},
                "angles_deg": dict(self.angles), "stature_mm": self.stature_mm, "limbs": dict(self.limbs)}

    def anny_pose(self, model: Any, shape: Any = None) -> "torch.Tensor":
        """(1, J, 3) body-model pose with these segment angles (anatomical, turned into the
        model's joint chains by :func:`to_model_angles`; :func:`pose_from_angles`)."""
        return pose_from_angles(model, to_model_angles(model, self.angles), shape)


def _affine(geometry: Geometry) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(A (2, 2), b (2,)): image (column, row) -> world (x, z) mm."""
    o = np.asarray(geometry.index_to_world([0.0, 0.0, 0.0]), float)
    ci = np.asarray(geometry.index_to_world([1.0, 0.0, 0.0]), float) - o
    rj = np.asarray(geometry.index_to_world([0.0, 1.0, 0.0]), float) - o
    a = np.array([[ci[0], rj[0]], [ci[2], rj[2]]])
    if abs(np.linalg.det(a)) < 1e-9:
        raise InputError("the DXA grid is not a coronal projection: its axes do not span left and superior")
    return a, o[[0, 2]]


class _Sampler:
    """Nearest-pixel lookup of the mask at world (x, z) points (outside the grid: outside)."""

    def __init__(self, mask: NDArray[np.bool_], geometry: Geometry) -> None:
        self.mask = mask
        a, b = _affine(geometry)
        self.inv, self.b = np.linalg.inv(a), b

    def __call__(self, p: NDArray) -> NDArray[np.bool_]:
        ij = (np.asarray(p, float) - self.b) @ self.inv.T
        c, r = np.rint(ij[..., 0]).astype(int), np.rint(ij[..., 1]).astype(int)
        ok = (c >= 0) & (r >= 0) & (c < self.mask.shape[1]) & (r < self.mask.shape[0])
        out = np.zeros(c.shape, bool)
        out[ok] = self.mask[r[ok], c[ok]]
        return out


def _runs(inside: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """(start, stop) index ranges of the True runs of a 1-D array."""
    d = np.diff(np.r_[0, inside.astype(np.int8), 0])
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def _segment(sample: _Sampler, centre: NDArray, u: NDArray, lat: NDArray, length: float, width: float,
             phis: NDArray, prior: float, keep_side: Callable[[NDArray], NDArray] | None,
             outer: str, line: bool = True) -> tuple[float, str, NDArray[np.float64]]:
    """(angle (deg from down, + lateral), how it was found, the foot of ``centre`` on the axis)
    of the limb segment leaving ``centre``, from the mask on circles about it (see
    :func:`estimate_dxa_pose`). ``outer``: ``"lateral"`` (arms: the limb is the outermost
    part) or ``"nearest"`` (legs: the run nearest the prior). The axis is the line through
    the segment's points on the circles (total least squares, points more than 10 degrees
    off their median dropped), so a misplaced ``centre`` does not turn it."""
    est, radii, free = [], [], 0
    ph = np.radians(phis)
    dirs = -np.cos(ph)[:, None] * u[None] + np.sin(ph)[:, None] * lat[None]
    for k in _RADII:
        r = k * length
        pts = centre[None] + r * dirs
        inside = sample(pts)
        if keep_side is not None:
            inside &= keep_side(pts)
        runs = _runs(inside)
        if not runs:
            continue
        if outer == "lateral":
            a, b = runs[-1]  # the most lateral run
        else:
            j0 = int(np.argmin(np.abs(phis - prior)))
            a, b = min(runs, key=lambda ab: 0 if ab[0] <= j0 < ab[1] else min(abs(ab[0] - j0), abs(ab[1] - 1 - j0)))
        span = math.radians(phis[b - 1] - phis[a]) * r  # arc length of the run (mm)
        half = math.degrees(math.asin(min(1.0, 0.5 * width / r)))
        bounded = a > 0 and b < len(phis)  # the run ends inside the search range on both sides
        radii.append(r)
        if bounded and span < 1.6 * width:
            est.append(0.5 * (phis[a] + phis[b - 1]))
            free += 1
        elif outer == "lateral":
            est.append(phis[b - 1] - half)  # outer edge, half a limb inward
        else:  # the leg touches something: its edge nearest the prior, half a limb over
            lo_edge, hi_edge = phis[a], phis[b - 1]
            est.append(lo_edge + half if abs(lo_edge - prior) < abs(hi_edge - prior) else hi_edge - half)
    how = "free" if free > len(est) / 2 else "touching"
    if not est:
        return prior, "prior", np.asarray(centre, float)
    e, rad = np.array(est), np.array(radii)
    keep = np.abs(e - np.median(e)) <= 10.0
    e, rad = e[keep], rad[keep]
    if len(e) < 3 or not line:
        return float(np.median(e)), how, np.asarray(centre, float)
    er = np.radians(e)
    pts = centre[None] + rad[:, None] * (-np.cos(er)[:, None] * u[None] + np.sin(er)[:, None] * lat[None])
    mean = pts.mean(0)
    d = np.linalg.svd(pts - mean)[2][0]
    if d @ (mean - centre) < 0:
        d = -d
    foot = mean + ((centre - mean) @ d) * d
    return math.degrees(math.atan2(float(d @ lat), -float(d @ u))), how, foot


def _row_centres(sample: _Sampler, xline: NDArray, zs: NDArray, x_near: float) -> NDArray[np.float64]:
    """(k, 2) centres (x, z) of the run nearest ``x_near`` on each row ``z`` (rows without
    any run are skipped)."""
    out = []
    for z in zs:
        runs = _runs(sample(np.stack([xline, np.full_like(xline, z)], 1)))
        if runs:
            s, e = min(runs, key=lambda ab: 0.0 if xline[ab[0]] <= x_near <= xline[ab[1] - 1]
                       else min(abs(xline[ab[0]] - x_near), abs(xline[ab[1] - 1] - x_near)))
            out.append((0.5 * (xline[s] + xline[e - 1]), z))
    return np.array(out).reshape(-1, 2)


def _theil_sen(t: NDArray, y: NDArray) -> tuple[float, float]:
    """Robust line ``y = slope t + intercept``: the median of the pairwise slopes."""
    i, j = np.triu_indices(len(t), 1)
    dt = t[j] - t[i]
    ok = np.abs(dt) > 1e-9
    slope = float(np.median((y[j] - y[i])[ok] / dt[ok])) if ok.any() else 0.0
    return slope, float(np.median(y - slope * t))


def clean_mask(mask: NDArray) -> NDArray[np.bool_]:
    """The largest connected part of a skin mask, holes filled."""
    from scipy import ndimage

    m = np.asarray(mask)
    m = (m[0] if m.ndim == 3 else m).astype(bool)
    lab, n = ndimage.label(m)
    if n > 1:
        sizes = ndimage.sum(m, lab, range(1, n + 1))
        m = lab == (1 + int(np.argmax(sizes)))
    return ndimage.binary_fill_holes(m)


def estimate_dxa_pose(mask: NDArray, geometry: Geometry, height_m: float | None = None) -> DxaPose:
    """Estimate the coronal pose of the body in a DXA skin mask (classical, no learning).

    ``mask`` (ny, nx) (or (1, ny, nx)) bool on ``geometry`` (any pixel size); ``height_m``
    from the DXA header when known (else the silhouette's extent). Steps:

    1. the midline: the median centre of the neck's rows (12-16 % of the height below the
       head top; an arm never touches it); the trunk axis is the image's superior axis (a
       DXA protocol lays the subject straight along the table; ``u`` up, ``l`` left);
    2. shoulder and hip centres at the lying body's proportions (:data:`PROPORTIONS`) from
       the head top along ``u`` and across ``l``;
    3. each limb segment from its proximal joint: on circles at 35-90 % of its length the
       mask is sampled by angle; the segment's run (arms: the most lateral one; legs: the
       one nearest the lying prior, the other leg's side of the midline cut off) gives the
       axis as its middle when it stands apart and narrower than 1.6 limb widths, else as
       its outer edge less half an assumed width (:data:`ASSUMED_WIDTH`); the median over
       the circles is the angle (for the shank, the line through the points instead:
       measured on the phantoms, the better rule for it; the arm's cone at the shoulder and
       the thigh's at the crotch bias such a line), the distal joint lies a segment length
       along it and the next segment is searched from there (shoulder -> elbow -> wrist,
       hip -> knee -> ankle);
    4. the head tilt: a robust line (Theil-Sen) through the centres of the head's rows
       (1.5-9 % of the height below the top), from the neck level to the top.

    Raises :class:`InputError` for an empty mask or a grid that is not coronal.
    """
    m = clean_mask(mask)
    if m.sum() < 100:
        raise InputError(f"the DXA skin mask has only {int(m.sum())} pixels: no body to estimate a pose from")
    a, b = _affine(geometry)
    rr, cc = np.nonzero(m)
    xz = np.stack([cc, rr], 1).astype(float) @ a.T + b
    top, bottom = float(xz[:, 1].max()), float(xz[:, 1].min())
    stature = float(height_m) * 1000.0 if height_m else top - bottom
    if stature < 300.0:
        raise InputError(f"the DXA silhouette is only {stature:.0f} mm tall: no body to estimate a pose from")
    sample = _Sampler(m, geometry)
    # 1. the midline: the head's row centres, then the neck's (never touched by an arm)
    xs_lo, xs_hi = float(xz[:, 0].min()) - 10.0, float(xz[:, 0].max()) + 10.0
    step = max(0.5, 0.5 * float(min(np.abs(np.linalg.eigvals(a)))))
    xline = np.arange(xs_lo, xs_hi, step)
    u, l = np.array([0.0, 1.0]), np.array([1.0, 0.0])
    head_c = _row_centres(sample, xline, np.linspace(top - 0.09 * stature, top - 0.015 * stature, 16),
                          float(np.median(xz[xz[:, 1] > top - 0.09 * stature, 0])))
    if len(head_c) < 4:
        raise InputError("no head found at the top of the DXA skin mask")
    neck_c = _row_centres(sample, xline, np.linspace(top - 0.16 * stature, top - 0.12 * stature, 8),
                          float(np.median(head_c[:, 0])))
    x_mid = float(np.median((neck_c if len(neck_c) >= 3 else head_c)[:, 0]))
    head_top = np.array([x_mid, top])
    p = PROPORTIONS
    joints: dict[str, NDArray[np.float64]] = {}
    for s, sg in (("L", 1.0), ("R", -1.0)):
        joints[f"shoulder.{s}"] = head_top - p["shoulder_depth"] * stature * u + sg * p["shoulder_half"] * stature * l
        joints[f"hip.{s}"] = head_top - p["hip_depth"] * stature * u + sg * p["hip_half"] * stature * l
    mid_point = 0.5 * (joints["hip.L"] + joints["hip.R"])
    angles: dict[str, float] = {}
    limbs: dict[str, str] = {}
    # lying reference angles (deg) where a segment is not found: the fit's default lying pose
    prior = {"upper_arm": 8.0, "forearm": 12.0, "thigh": 4.0, "shank": 4.0}
    for s, sg in (("l", 1.0), ("r", -1.0)):
        S = s.upper()
        lat = sg * l

        def own_side(pts: NDArray, lat: NDArray = lat) -> NDArray[np.bool_]:
            return (pts - mid_point) @ lat > 0.0

        chains = (("shoulder", "elbow", "wrist", "upper_arm", "forearm", _ARM_PHI, "lateral", None),
                  ("hip", "knee", "ankle", "thigh", "shank", _LEG_PHI, "nearest", own_side))
        for j0, j1, j2, seg1, seg2, phis, outer, keep in chains:
            start = joints[f"{j0}.{S}"]
            for seg, jn in ((seg1, j1), (seg2, j2)):
                length, width = p[seg] * stature, ASSUMED_WIDTH[seg] * stature
                phi, how, foot = _segment(sample, start, u, lat, length, width, phis, prior[seg], keep, outer,
                                          line=seg == "shank")
                limbs[f"{seg}_{s}"] = how
                ph = math.radians(phi)
                if seg == seg1:  # the proximal joint moved onto the limb's axis
                    joints[f"{j0}.{S}"] = foot
                joints[f"{jn}.{S}"] = foot + length * (-math.cos(ph) * u + math.sin(ph) * lat)
                start = joints[f"{jn}.{S}"]
    # 4. head: the line through the head's row centres, from the neck level to the top
    slope, icpt = _theil_sen(head_c[:, 1], head_c[:, 0])
    z_neck = top - p["neck_depth"] * stature
    joints["neck"] = np.array([slope * z_neck + icpt, z_neck])
    joints["head"] = np.array([slope * top + icpt, top])
    angles = coronal_angles(joints)
    return DxaPose(joints, angles, stature, limbs)


#: anatomical segment angle (between the skeleton's joint centres, as :func:`estimate_dxa_pose`
#: and the phantoms' truth give them) -> the same segment's angle between Anny's joints,
#: ``anny = a * anatomical + b`` (deg): Anny's shoulder joint lies about 55 mm medial to the
#: glenohumeral centre. Least squares on 12 phantoms of seed 21 (8 posed, 4 lying; residual
#: sd <= 2.1 deg), Anny's posed joints against the true skeleton's in the same bodies.
ANATOMICAL_TO_ANNY = {"shoulder_abduction": (0.92, 13.8), "forearm_abduction": (1.0, -6.0),
                      "hip_abduction": (1.0, -1.9), "shank_abduction": (1.0, -1.1)}


def to_model_angles(model: Any, angles: Mapping[str, float]) -> dict[str, float]:
    """Anatomical coronal angles turned into the body model's joint-chain angles
    (:data:`ANATOMICAL_TO_ANNY` for Anny; other models unchanged)."""
    out = {k: float(v) for k, v in angles.items()}
    if getattr(model, "name", "") != "anny":
        return out
    for k, v in angles.items():
        stem = k[:-2]
        if stem in ANATOMICAL_TO_ANNY and k[-2:] in ("_l", "_r"):
            a, b = ANATOMICAL_TO_ANNY[stem]
            out[k] = a * float(v) + b
    return out


def pose_from_angles(model: Any, angles: Mapping[str, float], shape: Any = None) -> "torch.Tensor":
    """(1, J, 3) pose of a lying body whose limb segments make the given coronal angles
    between the *model's* joints (deg, :func:`coronal_angles` names; missing ones take the
    lying defaults of :func:`engine.fitting.common.lying_pose`: arms 8, forearms 12, legs 4)
    with the trunk along the world's superior axis and the head tilted by ``head_tilt``
    about the A-P axis; built from the model's own joints like
    :func:`~engine.fitting.common.lying_pose`. Anatomical angles (an estimate's) go through
    :func:`to_model_angles` first (:meth:`DxaPose.anny_pose` does)."""
    import torch

    from ..body.lbs import rotmat_to_rotvec
    from .common import _align

    with torch.no_grad():
        out = model(shape, model.zero_pose())
    j = out.joints[0].double().numpy()
    rw = model.native_transform.rotation
    pose = np.zeros((model.num_joints, 3))
    lm = model.landmarks
    default = {"shoulder_abduction": 8.0, "forearm_abduction": 12.0, "hip_abduction": 4.0, "shank_abduction": 4.0}

    def down(side: str, deg: float) -> NDArray:
        sg = 1.0 if side == "L" else -1.0
        t = math.radians(deg)
        return np.array([sg * math.sin(t), 0.0, -math.cos(t)])

    for side in ("L", "R"):
        s = side.lower()
        for a, b_, c, n1, n2 in (("shoulder", "elbow", "wrist", "shoulder_abduction", "forearm_abduction"),
                                 ("hip", "knee", "ankle", "hip_abduction", "shank_abduction")):
            ia, ib, ic = lm.get(f"{a}.{side}"), lm.get(f"{b_}.{side}"), lm.get(f"{c}.{side}")
            if ia is None or ib is None or ic is None:
                continue
            d1 = float(angles.get(f"{n1}_{s}", default[n1]))
            d2 = float(angles.get(f"{n2}_{s}", default[n2]))
            q1 = _align(j[ib] - j[ia], down(side, d1))
            q2 = _align(q1 @ (j[ic] - j[ib]), down(side, d2))
            pose[ia] = rotmat_to_rotvec(torch.as_tensor(rw.T @ q1 @ rw)).numpy()
            pose[ib] = rotmat_to_rotvec(torch.as_tensor(rw.T @ (q1.T @ q2 @ q1) @ rw)).numpy()
    tilt = float(angles.get("head_tilt", 0.0))
    if "neck" in lm and abs(tilt) > 0.0:
        t = math.radians(tilt)
        ry = np.array([[math.cos(t), 0.0, math.sin(t)], [0.0, 1.0, 0.0], [-math.sin(t), 0.0, math.cos(t)]])
        pose[lm["neck"]] = rotmat_to_rotvec(torch.as_tensor(rw.T @ ry @ rw)).numpy()
    return torch.as_tensor(pose, dtype=model.dtype)[None]
