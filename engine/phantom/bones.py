"""Bones of a phantom: the subject's skeleton-in-body, or the old rough placement.

The phantom's bone tissue (BT) comes from bone surfaces in world mm placed inside the
subject's lying body; :func:`engine.phantom.tissues.build_tissues` takes them as a plain list
of :class:`~engine.mesh.Mesh`.

**Default** (:func:`skeleton_bones_in_body`, :data:`SKELETON_PLACEMENT`): the skeleton-in-body
of :mod:`engine.skeleton` -- the BSM placed in the subject's rest body (joint centres from
Anny landmarks, per-bone scale and orientation, :func:`engine.skeleton.rig.build_rig`), posed
in the lying pose by the rig fit to the lying skin -- with individual variation: bone-length
residuals drawn from ANSUR II's conditional spread given stature and weight
(:func:`bone_regression`, :func:`draw_bone_residuals`) and applied as per-segment scale
factors (:func:`apply_bone_residuals`).

**The old approximation** (``PhantomSettings(bones="rough")``): :func:`rough_bones_in_body`,
the interim placement used before the skeleton-in-body existed (:data:`ROUGH_PLACEMENT`);
kept for comparison, not to be trusted as anatomy:

* the Rajagopal 2015 bones (BSM split, :func:`engine.skeleton.bsm.default_bsm`, rest pose
  ``q = 0``: upright, arms hanging) in LPS mm;
* trunk (pelvis, spine, ribs, scapulae): one axis-aligned anisotropic scaling -- height from
  Anny's hip-to-shoulder joint distance, width and depth from the lean-surface section at
  chest level (a 12 mm wall left around the rib cage), width capped by the lean section at
  the iliac crests -- anchored at the hip-joint midpoint and the chest centre;
* limbs: per segment, the minimal rotation and the length scale that carry the model's
  joint-to-joint segment onto Anny's (thigh: the trunk-mapped hip centre to Anny's knee;
  shank: knee to ankle; foot: ankle to the toe joints; upper arm: the trunk-mapped shoulder
  to Anny's elbow; forearm: elbow to wrist; hand: wrist to the middle finger), widths scaled
  by stature (x 0.93 for women);
* skull and jaw: one uniform scale fitting the skull in Anny's head (6 mm scalp).

Bone tissue is always clipped to the body by the compositing, so a bone that pokes out of
this rough placement cannot create bone outside the skin.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from ..errors import ModelError
from ..mesh import Mesh
from ..skeleton.geometry import rotation_between
from .tissues import COLORS, BodyTissues

#: provenance note of the interim bone placement
ROUGH_PLACEMENT = ("interim rough placement of the Rajagopal 2015 bones by Anny joint segments and "
                   "trunk sections (engine.phantom.bones.rough_bones_in_body); to be replaced by the "
                   "skeleton-in-body of the skeleton issue")
_RAJ_STATURE_MM = 1675.0

_TRUNK = {"pelvis", "lumbar_body", "thorax", "scapula_r", "scapula_l"}
_HEAD = {"hat_skull", "hat_jaw"}


def _segment_map(a_src: NDArray, b_src: NDArray, a_dst: NDArray, b_dst: NDArray, width: float):
    """x -> a_dst + R (s_axial P + width (I - P)) (x - a_src), P the projector on the source axis."""
    d_src, d_dst = b_src - a_src, b_dst - a_dst
    l_src = float(np.linalg.norm(d_src))
    if l_src < 1e-9 or np.linalg.norm(d_dst) < 1e-9:
        raise ModelError("a bone segment of zero length cannot be placed")
    u = d_src / l_src
    p = np.outer(u, u)
    s_axial = float(np.linalg.norm(d_dst)) / l_src
    m = rotation_between(d_src, d_dst) @ (s_axial * p + width * (np.eye(3) - p))
    return lambda x: (np.asarray(x) - a_src) @ m.T + a_dst


def _section(vertices: NDArray, z: float, x_mid: float, half: float, band: float = 8.0
             ) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max) of the surface points within ``band`` mm of height ``z``
    and within ``half`` mm of ``x_mid`` (the trunk, not the arms)."""
    sel = (np.abs(vertices[:, 2] - z) < band) & (np.abs(vertices[:, 0] - x_mid) < half)
    if sel.sum() < 8:
        raise ModelError(f"the body has no trunk section at z = {z:.0f} mm to place the bones in")
    p = vertices[sel]
    return float(p[:, 0].min()), float(p[:, 0].max()), float(p[:, 1].min()), float(p[:, 1].max())


@lru_cache(maxsize=1)
def rajagopal_rest_bones() -> tuple[list[tuple[str, str, NDArray[np.float64], NDArray[np.int64]]],
                                    dict[str, NDArray[np.float64]]]:
    """The BSM bones at ``q = 0`` as (name, body, vertices LPS mm, faces), and joint centres (mm).

    Faces are re-wound consistently outward (several Rajagopal meshes -- vertebrae, skull --
    mix orientations; some also have holes, which the parity rasteriser tolerates). Cached:
    treat the arrays as read-only.
    """
    import torch

    from ..skeleton.bsm import POSE_DOF, default_bsm
    from ..skeleton.geometry import opensim_to_lps

    bsm = default_bsm()
    q = torch.zeros(1, len(POSE_DOF), dtype=torch.float64)
    posed = bsm.pose_meshes(q)
    res = bsm.fk(q)
    joints = {n: opensim_to_lps(p) for n, p in zip(res.joint_names, res.joint_centres[0].numpy())}
    bones = []
    for m, v in zip(bsm.meshes, posed):
        v_ = opensim_to_lps(v[0].numpy())
        bones.append((m.name, m.body, v_, orient_outward(v_, np.asarray(m.faces, np.int64))))
    return bones, joints


def rough_bones_in_body(tissues: BodyTissues, sex: str) -> list[Mesh]:
    """The interim bone placement (see the module docstring) in the lying body of ``tissues``.

    Uses ``tissues.joints`` (Anny landmarks) and the lean surface; returns one mesh per bone
    (LPS mm), named after the Rajagopal mesh files.
    """
    bones, rj = rajagopal_rest_bones()
    aj = tissues.joints
    lean = tissues.lean.vertices
    skin = tissues.skin.vertices

    def a(name: str) -> NDArray:
        if name not in aj:
            raise ModelError(f"the body model has no {name!r} joint needed to place the bones")
        return np.asarray(aj[name], float)

    hip_a = 0.5 * (a("hip.L") + a("hip.R"))
    sh_a = 0.5 * (a("shoulder.L") + a("shoulder.R"))
    hip_r = 0.5 * (rj["hip_l"] + rj["hip_r"])
    acr_r = 0.5 * (rj["acromial_l"] + rj["acromial_r"])
    x_mid = float(hip_a[0])
    half = 0.92 * 0.5 * abs(float(a("shoulder.L")[0] - a("shoulder.R")[0]))
    # Rajagopal rib cage and pelvis extents
    ribs = next(v for n, b, v, f in bones if n == "hat_ribs")
    pel = np.concatenate([v for n, b, v, f in bones if b == "pelvis"])
    z_chest = float(a("chest")[2])
    x0, x1, y0, y1 = _section(lean, z_chest, x_mid, half)
    sx = (x1 - x0 - 24.0) / float(np.ptp(ribs[:, 0]))
    sy = (y1 - y0 - 24.0) / float(np.ptp(ribs[:, 1]))
    z_crest_r = float(pel[:, 2].max())
    sz = float(sh_a[2] - hip_a[2]) / float(acr_r[2] - hip_r[2])
    z_crest_a = float(hip_a[2] + sz * (z_crest_r - hip_r[2]))
    px0, px1, _, _ = _section(lean, z_crest_a - 10.0, x_mid, half)
    sx = min(sx, (px1 - px0 - 30.0) / float(np.ptp(pel[:, 0])))
    if min(sx, sy, sz) <= 0:
        raise ModelError("the body is too small to place the skeleton in")
    scale = np.array([sx, sy, sz])
    c_ribs_r = 0.5 * (ribs.min(0) + ribs.max(0))
    origin_r = np.array([0.0, c_ribs_r[1], hip_r[2]])
    origin_a = np.array([x_mid, 0.5 * (y0 + y1), hip_a[2]])

    def trunk(x: NDArray) -> NDArray:
        return (np.asarray(x) - origin_r) * scale + origin_a

    stature = float(skin[:, 2].max() - skin[:, 2].min())
    width = stature / _RAJ_STATURE_MM * (0.93 if sex == "F" else 1.0)
    maps = {}
    for s, side in (("r", "R"), ("l", "L")):
        hip = trunk(rj[f"hip_{s}"])
        maps[f"femur_{s}"] = _segment_map(rj[f"hip_{s}"], rj[f"walker_knee_{s}"], hip, a(f"knee.{side}"), width)
        shank = _segment_map(rj[f"walker_knee_{s}"], rj[f"ankle_{s}"], a(f"knee.{side}"), a(f"ankle.{side}"), width)
        maps[f"tibia_{s}"] = maps[f"patella_{s}"] = shank
        toes = [n for n in aj if n.startswith("toe") and n.endswith(f".{side}")]
        toe_a = np.mean([aj[n] for n in toes], axis=0) if toes else None
        if toe_a is None:
            foot = shank
        else:
            foot = _segment_map(rj[f"ankle_{s}"], rj[f"mtp_{s}"], a(f"ankle.{side}"), toe_a, width)
        maps[f"talus_{s}"] = maps[f"calcn_{s}"] = maps[f"toes_{s}"] = foot
        sh = trunk(rj[f"acromial_{s}"])
        maps[f"humerus_{s}"] = _segment_map(rj[f"acromial_{s}"], rj[f"elbow_{s}"], sh, a(f"elbow.{side}"), width)
        fore = _segment_map(rj[f"elbow_{s}"], rj[f"radius_hand_{s}"], a(f"elbow.{side}"), a(f"wrist.{side}"), width)
        maps[f"ulna_{s}"] = maps[f"radius_{s}"] = fore
        tip = [v for n, b, v, f in bones if n == f"middle_distal_{s}vs"]
        finger = aj.get(f"finger3-3.{side}")
        if tip and finger is not None:
            maps[f"hand_{s}"] = _segment_map(rj[f"radius_hand_{s}"], tip[0].mean(0), a(f"wrist.{side}"),
                                             np.asarray(finger, float), width)
        else:
            maps[f"hand_{s}"] = fore
    # skull and jaw: uniform scale into the head (6 mm scalp)
    head_r = np.concatenate([v for n, b, v, f in bones if n in _HEAD])
    z_neck = float(a("neck")[2])
    head_pts = skin[skin[:, 2] > z_neck + 0.35 * (skin[:, 2].max() - z_neck)]
    hx = np.array([np.ptp(head_pts[:, 0]), np.ptp(head_pts[:, 1])])
    s_head = float(min((hx - 12.0) / np.array([np.ptp(head_r[:, 0]), np.ptp(head_r[:, 1])])))
    top_a = float(skin[:, 2].max()) - 6.0
    c_head_a = np.array([0.5 * (head_pts[:, 0].min() + head_pts[:, 0].max()),
                         0.5 * (head_pts[:, 1].min() + head_pts[:, 1].max()), top_a])
    c_head_r = np.array([0.5 * (head_r[:, 0].min() + head_r[:, 0].max()),
                         0.5 * (head_r[:, 1].min() + head_r[:, 1].max()), head_r[:, 2].max()])

    def head(x: NDArray) -> NDArray:
        return (np.asarray(x) - c_head_r) * s_head + c_head_a

    out = []
    for name, body, v, f in bones:
        if name in _HEAD:
            w = head(v)
        elif body in _TRUNK or body == "head":
            w = trunk(v)
        elif body in maps:
            w = maps[body](v)
        else:
            raise ModelError(f"no placement rule for bone {name!r} of body {body!r}")
        out.append(Mesh(w, f, name=name, color=COLORS["bone"]))
    return out


def orient_outward(vertices: NDArray, faces: NDArray) -> NDArray[np.int64]:
    """Faces re-wound consistently (across edges shared by two faces), each connected part
    outward (positive signed volume). Works on open and non-manifold meshes as far as their
    manifold edges allow."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order, connected_components

    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64).copy()
    m = len(f)
    if m == 0:
        return f
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    fid = np.tile(np.arange(m), 3)
    key = np.sort(directed, axis=1)
    _, inv, counts = np.unique(key[:, 0] * (len(v) + 1) + key[:, 1], return_inverse=True, return_counts=True)
    shared = counts[inv] == 2
    order = np.argsort(inv[shared], kind="stable")
    e_f = fid[shared][order].reshape(-1, 2)  # the two faces of each manifold edge
    e_d = directed[shared][order].reshape(-1, 2, 2)
    same_dir = np.all(e_d[:, 0] == e_d[:, 1], axis=1)  # same direction: one of them is flipped
    graph = coo_matrix((np.ones(len(e_f)), (e_f[:, 0], e_f[:, 1])), shape=(m, m)).tocsr()
    inconsistent = {(int(a), int(b)): bool(s) for (a, b), s in zip(e_f, same_dir)}
    inconsistent.update({(b, a): s for (a, b), s in list(inconsistent.items())})
    n_comp, comp = connected_components(graph, directed=False)
    flip = np.zeros(m, bool)
    for c in range(n_comp):
        root = int(np.flatnonzero(comp == c)[0])
        visit, pred = breadth_first_order(graph, root, directed=False, return_predecessors=True)
        for node in visit[1:]:
            p = int(pred[node])
            flip[node] = flip[p] ^ inconsistent[(int(node), p)]
    f[flip] = f[flip][:, ::-1]
    a, b, c_ = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    vol = np.einsum("ij,ij->i", np.cross(a, b), c_)
    part_vol = np.bincount(comp, weights=vol, minlength=n_comp)
    inward = part_vol[comp] < 0
    f[inward] = f[inward][:, ::-1]
    return f


def merge_meshes(meshes: Sequence[Mesh], name: str, color: tuple[int, int, int] | None = None) -> Mesh:
    """One mesh holding all of ``meshes`` (vertex indices offset)."""
    if not meshes:
        raise ModelError(f"nothing to merge into {name!r}")
    vs, fs, off = [], [], 0
    for m in meshes:
        vs.append(m.vertices)
        fs.append(m.faces + off)
        off += len(m.vertices)
    return Mesh(np.concatenate(vs), np.concatenate(fs), name=name, color=color or meshes[0].color)


# -- the skeleton-in-body (default) ------------------------------------------------------------
#: provenance note of the default bone placement
SKELETON_PLACEMENT = ("skeleton-in-body: the BSM (Rajagopal 2015 bones) placed in the subject's rest body "
                      "from Anny landmarks (engine.skeleton.placement), corrected by the skeleton learned from "
                      "ANSUR II (engine.skeleton.learned), posed by the rig fit to the lying "
                      "body (engine.skeleton.fit), with ANSUR II bone-length residuals "
                      "(engine.phantom.bones.skeleton_bones_in_body)")
#: ANSUR II bony quantities drawn as residuals (names of SubjectSkeleton.measurements_mm)
RESIDUAL_QUANTITIES = ("femur", "tibia", "humerus", "forearm", "biacromial", "bicristal")
#: residuals are drawn from the conditional normal, each clipped to this many SDs
RESIDUAL_CLIP_SD = 3.0


def _ansur_bony(sex: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(X (n, 3) = 1, stature mm, weight kg; Y (n, 6) bony quantities mm) of one ANSUR table."""
    from ..skeleton.data import ansur_columns

    cols = ("stature", "weightkg", "trochanterionheight", "lateralfemoralepicondyleheight", "tibialheight",
            "lateralmalleolusheight", "acromionradialelength", "radialestylionlength", "biacromialbreadth",
            "bicristalbreadth")
    _, data = ansur_columns(sex, cols)
    a = np.array(data)
    x = np.c_[np.ones(len(a)), a[:, 0], a[:, 1] / 10.0]  # weight in 0.1 kg
    y = np.stack([a[:, 2] - a[:, 3], a[:, 4] - a[:, 5], a[:, 6], a[:, 7], a[:, 8], a[:, 9]], 1)
    return x, y


@lru_cache(maxsize=2)
def bone_regression(sex: str) -> dict[str, NDArray[np.float64]]:
    """ANSUR II regression of the bony quantities (:data:`RESIDUAL_QUANTITIES`, mm) on
    stature (mm) and weight (kg) for ``sex`` 'F' / 'M': ``coef`` (3, 6) (intercept, stature,
    weight), residual ``sd`` (6,) (n - 3 degrees of freedom), ``corr`` (6, 6) residual
    correlations, ``chol`` the Cholesky factor of the residual covariance. Cached."""
    x, y = _ansur_bony(sex)
    coef = np.linalg.lstsq(x, y, rcond=None)[0]
    r = y - x @ coef
    cov = r.T @ r / (len(r) - x.shape[1])
    sd = np.sqrt(np.diag(cov))
    return {"coef": coef, "sd": sd, "corr": cov / np.outer(sd, sd), "chol": np.linalg.cholesky(cov), "n": np.array(len(r))}


def draw_bone_residuals(sex: str, rng: np.random.Generator, count: int | None = None
                        ) -> dict[str, float] | NDArray[np.float64]:
    """Bone-length residuals (mm) from ANSUR's conditional spread given stature and weight:
    correlated normal draws with the regression's residual covariance
    (:func:`bone_regression`), each clipped to :data:`RESIDUAL_CLIP_SD` SDs. One draw as
    ``{quantity: mm}``, or ``(count, 6)`` draws in :data:`RESIDUAL_QUANTITIES` order."""
    reg = bone_regression("F" if sex == "F" else "M")
    n = 1 if count is None else int(count)
    r = rng.standard_normal((n, len(RESIDUAL_QUANTITIES))) @ reg["chol"].T
    lim = RESIDUAL_CLIP_SD * reg["sd"]
    r = np.clip(r, -lim, lim)
    if count is None:
        return {k: float(v) for k, v in zip(RESIDUAL_QUANTITIES, r[0])}
    return r


def apply_bone_residuals(skeleton, residuals_mm: dict[str, float]):  # type: ignore[no-untyped-def]
    """A copy of the skeleton whose ANSUR measurements differ by ``residuals_mm`` (see
    :func:`_stretched`; a segment's stretch covers only part of some measurements -- the
    humerus is measured from the acromion -- so each factor is corrected once, by secant,
    to give the requested change of the measurement)."""
    m0 = skeleton.measurements_mm()
    first = _stretched(skeleton, residuals_mm)
    m1 = first.measurements_mm()
    adjusted = {}
    for k, r in residuals_mm.items():
        got = m1[k] - m0[k] if k in m1 else r
        adjusted[k] = r * r / got if abs(got) > 0.25 * abs(r) > 1e-9 else r
    return _stretched(skeleton, adjusted)


def _stretched(skeleton, residuals_mm: dict[str, float]):  # type: ignore[no-untyped-def]
    """:func:`engine.skeleton.shape.stretch_skeleton` (imported here: torch loads with it)."""
    from ..skeleton.shape import stretch_skeleton

    return stretch_skeleton(skeleton, residuals_mm)


@dataclass
class PlacedSkeleton:
    """The true skeleton of a phantom: ``skeleton`` (the subject's BSM with its residuals),
    ``q`` (49,) its pose in the lying body (46 DOF then the root translation, m), the posed
    ``bones`` (LPS mm, outward-wound), ``joints_mm`` (BSM joint centres, LPS mm), the drawn
    ``residuals_mm`` and the fit of ``q`` to the body surface (``fit``: mean / max mm)."""

    skeleton: Any
    q: NDArray[np.float64]
    bones: list[Mesh]
    joints_mm: dict[str, NDArray[np.float64]]
    residuals_mm: dict[str, float]
    fit: dict[str, float]
    #: the rig fitted to the lying skin (its skinning weights pose a phantom, :mod:`.pose`)
    rig: Any = field(default=None, repr=False, compare=False)
    #: a posed phantom's pose truth (:func:`engine.phantom.pose.pose_truth`); None: lying pose
    pose: dict[str, Any] | None = None

    def truth(self) -> dict[str, Any]:
        """JSON-ready truth: joint centres (mm), q by name and as a vector, residuals, fit
        (and, for a posed phantom, ``pose``)."""
        from ..skeleton.fit import COORDS

        out = {"joints_mm": {k: [float(x) for x in v] for k, v in self.joints_mm.items()},
               "q": {n: float(v) for n, v in zip(COORDS, self.q)}, "q_vector": [float(v) for v in self.q],
               "q_order": list(COORDS), "q_units": "rad (46 pose DOF), m (pelvis_tx/ty/tz, model frame)",
               "bone_length_residuals_mm": dict(self.residuals_mm),
               "measurements_mm": self.skeleton.measurements_mm(self.q),
               "pose_fit_mm": dict(self.fit), "placement": SKELETON_PLACEMENT}
        if self.pose is not None:
            out["pose"] = self.pose
        return out


def skeleton_bones_in_body(model: Any, phenotype: dict[str, float], tissues: BodyTissues,
                           residuals_mm: dict[str, float] | None = None,
                           cancel: Any = None, placement: str = "learned") -> PlacedSkeleton:
    """The subject's skeleton-in-body posed in the lying body of ``tissues``.

    The rig of the phenotype (:func:`engine.skeleton.rig.build_rig`: the BSM placed in the
    rest body by ``placement``, ``"learned"`` or ``"rules"``, skin and bones on one tree) is fitted to the lying skin (same topology:
    vertex and joint correspondence -- pose-robust regressed joints plus the rest-pose
    glenohumeral centres --, warm-started from the rest pose: the lying pose only lowers the
    arms); the skeleton then gets the bone-length ``residuals_mm``
    (:func:`apply_bone_residuals`) and is posed with the fitted ``q``.
    """
    from ..skeleton.fit import fit_to_mesh, regressed_joints
    from ..skeleton.rig import build_rig

    residuals = dict(residuals_mm or {})
    rig = build_rig(model, phenotype, skeleton=placement)
    skin = tissues.skin.vertices
    if len(skin) != rig.n_vertices:
        raise ModelError("the phantom body and its rig have different topologies")
    rest = rig.joint_centres_mm()
    # the lying pose turns the arms about the shoulders: the glenohumeral centres stay put
    # (without them the vertex fit slides the scapulae out of the body)
    targets = {**regressed_joints(rig, skin), **{k: rest[k] for k in ("acromial_r", "acromial_l")}}
    f = fit_to_mesh(rig, skin, q_init=rig.q_rest, target_joints=targets, warm=True, cancel=cancel)
    sk = apply_bone_residuals(rig.skeleton, residuals) if residuals else rig.skeleton
    posed = sk.bone_meshes(f.q)
    faces = {n: fc for n, _, _, fc in rajagopal_rest_bones()[0]}  # outward winding, same topology
    bones = [Mesh(m.vertices, faces.get(m.name, m.faces), name=m.name, color=COLORS["bone"]) for m in posed]
    return PlacedSkeleton(sk, f.q, bones, sk.joint_centres_mm(f.q), residuals,
                          {"mean_mm": f.mean_mm, "max_mm": f.max_mm, "seconds": f.seconds}, rig=rig)
