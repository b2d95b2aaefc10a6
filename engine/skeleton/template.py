"""The template skeleton scaled to the body's height: the Anatomy Transfer baseline.

OSSO (thesis chapter 3, section 3.5) compares its skeleton with *Anatomy Transfer*
(Ali-Hamadi et al. 2013): one template skeleton deformed to the body. The simplest faithful
version, used as the baseline here, keeps the template's proportions: the generic BSM
(:func:`engine.skeleton.placement.generic_skeleton`, the Rajagopal 2015 bones) scaled
**uniformly** by ``s = (stature - soft tissue) / (template bone height)`` and placed in the
body:

* stature: the body's rest-surface height (vertex to sole, mm), or a given one (the DXA
  header's); the template's bone height runs from its skull top to the lowest point of its
  foot bones at ``q = 0``; the soft tissue over both ends is the scalp and heel pad of
  :data:`engine.skeleton.placement.SOFT_TISSUE_MM` (6 + 15 mm, Intus' assumption);
* place and pose: the scaled template is brought onto the body's joint centres
  (:func:`engine.skeleton.placement.joint_centres`, from the body's skin landmarks) by the
  placement's own rest-pose inverse kinematics (joint centres, the bony pelvis -- ASIS and
  PSIS -- and acromion points, anatomical axes), after the root alone has been aligned
  with the body's bony pelvis and hip centres and then held: the pelvis sits where the
  body's is, and the limbs point along the body's (``align="joints"``: one IK over all
  targets instead, the template centred on the body's joints as a whole), but no bone
  changes length or width. The joints are *not* moved onto the body's (the rule and
  learned placements do that): a long-legged body keeps the template's femur.

The result is a :class:`~engine.skeleton.placement.SubjectSkeleton` (``placement =
"template"``) like :func:`~engine.skeleton.placement.place_skeleton`'s: pose it with
``bone_meshes(q)`` / ``joint_centres_mm(q)``, or rig it with the body (:func:`template_rig`)
and fit ``q`` to a posed body (:func:`engine.skeleton.fit.fit_to_mesh`).
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from ..body.model import WorldTransform
from ..errors import InputError, ModelError
from .bsm import POSE_DOF
from .geometry import MODEL_TO_MM, OPENSIM_TO_LPS, opensim_to_lps
from .landmarks import LandmarkSet, landmarks_for
from .kinematics import CompiledTree
from .lm import LMResult, levenberg_marquardt, torch_threads
from .placement import (SOFT_TISSUE_MM, GenericSkeleton, SubjectSkeleton, _ik, _ik_problem, _initial_pose,
                        _scaled_tree, _subject_bsm, generic_skeleton, joint_centres)

#: the placements of :func:`height_scaled_template`
ALIGNMENTS = ("pelvis", "joints")
#: soft tissue (mm) above the skull top and below the heel bone, between stature and bone height
STATURE_SOFT_TISSUE_MM = SOFT_TISSUE_MM["vertex"] + SOFT_TISSUE_MM["heel"]


def template_bone_height_mm(generic: GenericSkeleton | None = None) -> float:
    """Height (mm) of the template's bones at ``q = 0``: skull top to the lowest foot bone."""
    g = generic or generic_skeleton()
    posed = g.bsm.pose_meshes(torch.zeros(1, len(POSE_DOF), dtype=torch.float64))
    z = np.concatenate([opensim_to_lps(v[0].numpy())[:, 2] for v in posed])
    return float(z.max() - z.min())


def _rest_surface(fit_or_body: Any, model: Any) -> tuple[NDArray[np.float64], str]:
    """(rest vertices (N, 3) LPS mm, body model name) of a fit / body / vertex array."""
    if isinstance(fit_or_body, np.ndarray) or isinstance(fit_or_body, (list, tuple)):
        v = np.asarray(fit_or_body, float)
        if v.ndim != 2 or v.shape[1] != 3:
            raise InputError(f"a body's rest surface must be (N, 3) vertices, got shape {v.shape}")
        return v, getattr(model, "name", "anny")
    shape = getattr(fit_or_body, "shape", None)
    if not isinstance(shape, dict):
        raise InputError("the template skeleton needs a fitted body (with its shape) or rest-surface vertices")
    name = getattr(fit_or_body, "model_name", None) or getattr(fit_or_body, "model", None) or "anny"
    if model is None:
        if name != "anny":
            raise ModelError(f"no body model {name!r} to rebuild the rest surface of this fit")
        from ..body.anny_model import anny_model

        model = anny_model()
    from .rig import rest_surface

    return rest_surface(model, shape)[1], str(name)


#: the pelvis targets of the alignment stage: bony points (JointCentres.bony) and hip joints
_PELVIS_POINTS = ("ASIS_r", "ASIS_l", "PSIS_r", "PSIS_l")
_PELVIS_JOINTS = ("hip_r", "hip_l")
_ROOT = (0, 1, 2) + tuple(range(len(POSE_DOF), len(POSE_DOF) + 3))  # pelvis rotations + translation


def _pelvis_aligned_ik(tree: Any, g: GenericSkeleton, jc: Any, scales: dict[str, NDArray], iterations: int
                       ) -> tuple[NDArray[np.float64], float, LMResult]:
    """Rest pose of the uniformly scaled template: first the root (pelvis rotation and
    translation) alone onto the body's bony pelvis (ASIS, PSIS) and hip centres, then every
    other coordinate by the placement's rest-pose IK with the root held (so the pelvis stays
    aligned however the template's limb lengths differ from the body's). Returns (q, rms
    joint-centre residual mm, the second stage's report)."""
    residuals, lo, hi, n_joints = _ik_problem(tree, g, jc, scales)
    names, jn = tree.body_names, tree.joint_names
    pb = torch.tensor([names.index(g.bony[k][0]) for k in _PELVIS_POINTS])
    pl = torch.tensor(np.array([scales[g.bony[k][0]] * g.bony[k][1] for k in _PELVIS_POINTS]), dtype=torch.float64)
    pt = torch.tensor(np.array([jc.bony[k] for k in _PELVIS_POINTS] + [jc.joints[k] for k in _PELVIS_JOINTS]),
                      dtype=torch.float64)
    ji = torch.tensor([jn.index(k) for k in _PELVIS_JOINTS])
    fast = CompiledTree(tree)

    def pelvis(q: torch.Tensor) -> torch.Tensor:
        tr, centres = fast(q)
        wp = (tr[:, pb, :3, :3] @ pl[..., None])[..., 0] + tr[:, pb, :3, 3]
        return (torch.cat([wp, centres[:, ji]], 1) - pt).reshape(q.shape[0], -1)

    q0 = torch.as_tensor(_initial_pose(tree, jc, g), dtype=torch.float64)
    with torch_threads(1):
        root = levenberg_marquardt(pelvis, q0, _ROOT, lo, hi, 10.0, iterations, ptol=1e-12)
        rest = [i for i in range(len(q0)) if i not in _ROOT]
        res = levenberg_marquardt(residuals, root.x, rest, lo, hi, 10.0, iterations, ptol=1e-12, secant=True)
        with torch.no_grad():
            r = residuals(res.x[None])[0, : 3 * n_joints].reshape(-1, 3)
    rms = float(torch.sqrt((r ** 2).sum(-1).mean())) * 1000
    return res.x.numpy().copy(), rms, res


def height_scaled_template(fit_or_body: Any, model: Any = None, stature_mm: float | None = None,
                           landmarks: LandmarkSet | None = None, generic: GenericSkeleton | None = None,
                           ik_iterations: int = 60, align: str = "pelvis") -> SubjectSkeleton:
    """The template BSM scaled uniformly to the body's height and posed onto its rest pose.

    ``fit_or_body``: a fitted body (:class:`~engine.fitting.base.BodyFit`, or anything with a
    body-model ``shape`` dict: its rest surface is rebuilt with ``model``, default Anny) or
    the rest-surface vertices ``(N, 3)`` (world LPS mm, the body model's topology);
    ``stature_mm``: the stature to scale to (default: the rest surface's height);
    ``landmarks``: the topology's landmark set (default the body model's). See the module
    docstring. ``align``: ``"pelvis"`` (default: the root aligned with the body's pelvis
    first, then held) or ``"joints"`` (one IK over all targets: the template centred on the
    body's joints as a whole, its pelvis where that compromise puts it).
    ``q_rest`` poses the template onto the body's rest surface, as
    :func:`~engine.skeleton.placement.place_skeleton`'s does; ``ik_residual_mm`` is its rms
    joint-centre residual (the template's misfit to the body's joints, mm).
    """
    if align not in ALIGNMENTS:
        raise InputError(f"unknown template alignment {align!r}: use one of {', '.join(ALIGNMENTS)}")
    g = generic or generic_skeleton()
    rest, name = _rest_surface(fit_or_body, model)
    lms = landmarks or landmarks_for(name)
    stature = float(np.ptp(rest[:, 2])) if stature_mm is None else float(stature_mm)
    if not np.isfinite(stature) or stature < 500.0:
        raise InputError(f"a stature of {stature:.0f} mm is too small to scale the template skeleton to")
    s = (stature - STATURE_SOFT_TISSUE_MM) / template_bone_height_mm(g)
    skin = lms.as_dict(rest)
    jc = joint_centres(skin, g)
    scales = {b: np.full(3, s) for b in g.bsm.tree.body_names}
    tree = _scaled_tree(g, scales)
    if align == "pelvis":
        q_rest, rms, ik = _pelvis_aligned_ik(tree, g, jc, scales, ik_iterations)
    else:
        q_rest, rms, ik = _ik(tree, g, jc, scales, _initial_pose(tree, jc, g), ik_iterations)
    bsm = _subject_bsm(g.bsm, tree, scales)
    bony = {k: (b, scales[b] * p) for k, (b, p) in g.bony.items()}
    world = WorldTransform(OPENSIM_TO_LPS, np.zeros(3), MODEL_TO_MM)
    return SubjectSkeleton(bsm, q_rest, world, scales, jc, bony, rms, ik.report(), placement="template")


def template_rig(model: Any, shape: Any = None, stature_mm: float | None = None, align: str = "pelvis") -> Any:
    """A :class:`~engine.skeleton.rig.Rig` of the body ``shape`` (body-model shape dict or
    ``(1, S)``; default the model's) carrying the height-scaled template skeleton instead of
    the placed one: fit its ``q`` to a posed body with :func:`engine.skeleton.fit.fit_to_mesh`
    exactly as for the placed skeleton."""
    from .rig import Rig, rest_surface, skin_weights

    shape_t, rest = rest_surface(model, shape)
    lms = landmarks_for(model.name)
    sk = height_scaled_template(rest, model, stature_mm, lms, align=align)
    return Rig(sk, rest, np.asarray(model.faces, np.int64), skin_weights(model, sk, rest), lms, model.name,
               model.shape_to_dict(shape_t))
