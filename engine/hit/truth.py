"""A phantom's own body fit and its true deformation, to train and to check the canonical map.

A phantom (:func:`intus.engine.phantom.generate.simulate_phantom`) knows its Anny phenotype,
its free body (``data.tissues``, lying or posed, before any table) and the same body pressed
on the MRI table (``data.mri_tissues``, same vertex order). :func:`phantom_fit` turns that into
the MRI body fit a perfect fit would give (:class:`~intus.engine.fitting.points.PointFit`:
true shape; the lying pose, or for a posed phantom the Anny pose fitted to the free body by
vertex correspondence; ``tight_vertices`` = the pressed skin), so the mapping can be
measured without the fit's own error, and training can skip the MRI fit on phantoms.

:func:`phantom_truth` gives point pairs whose canonical and scan positions are both known:

* the **skin** vertices: canonical = the true shape's zero pose (the canonical frame of
  :mod:`.canonical`), scan = the pressed skin;
* the **bone** vertices (phantoms with bones): canonical = the true skeleton at its rest
  pose ``q_rest`` in the zero-pose body (:mod:`intus.engine.skeleton.rig`), free = the
  skeleton at the phantom's ``q`` (rigid per bone), scan = the pressed bones. Bones move
  rigidly in the phantom, the canonical map moves them by blended skinning: their error is
  the map's interior error.

All coordinates LPS mm (the phantom's world frame; canonical as in :mod:`.canonical`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError, ModelError


@dataclass
class PhantomTruth:
    """Known point pairs of one phantom (module docstring); each (n, 3) LPS mm. ``bone_*``
    are None for phantoms without bones; ``bone_fit_mm`` the largest distance between the
    rebuilt posed skeleton and the phantom's bones (a check of the rebuild);
    ``skeleton_skin_mm`` (V,) per skin vertex, how far the skeleton's own skinning at the
    phantom's ``q`` lies from the phantom's free skin: where it is large (the upper arms,
    about 20 mm) the true bones do not follow the skin, and no skin-driven map can follow them."""

    skin_canonical: NDArray[np.float64]
    skin_free: NDArray[np.float64]
    skin_scan: NDArray[np.float64]
    bone_canonical: NDArray[np.float64] | None = None
    bone_free: NDArray[np.float64] | None = None
    bone_scan: NDArray[np.float64] | None = None
    bone_fit_mm: float | None = None
    skeleton_skin_mm: NDArray[np.float64] | None = None


def _pose_to_vertices(model: Any, shape: Any, target: NDArray, start: Any, iterations: int = 60
                      ) -> NDArray[np.float64]:
    """Anny pose (J, 3) whose surface best matches ``target`` (V, 3) mm vertex by vertex
    (least squares; L-BFGS with a strong-Wolfe line search from ``start``, at most
    ``iterations`` steps, stopping once the step or the gradient is tiny)."""
    import torch

    from ..body.model import cpu_fit_mode

    tgt = torch.as_tensor(np.asarray(target, float), dtype=torch.float32)
    pose = start.clone().requires_grad_(True)
    opt = torch.optim.LBFGS([pose], lr=1.0, max_iter=iterations, history_size=20, tolerance_grad=1e-6,
                            tolerance_change=1e-7, line_search_fn="strong_wolfe")

    def closure() -> Any:
        opt.zero_grad()
        loss = ((model(shape, pose).vertices[0] - tgt) ** 2).sum(1).mean()
        loss.backward()
        return loss

    with cpu_fit_mode(threads=1):
        opt.step(closure)
    return pose.detach()[0].double().numpy()


def phantom_fit(data: Any, model: Any = None) -> Any:
    """The ideal MRI body fit of a phantom (``PhantomData``): a
    :class:`~intus.engine.fitting.points.PointFit` with the true phenotype, the phantom's
    pose (the lying pose exactly; a posed phantom's pose fitted to its free skin), placed at
    the world origin like the phantom, ``tight_vertices`` = the skin on the MRI table.
    ``metrics``: ``pose_fit_mean_mm`` / ``pose_fit_max_mm`` (model vs free skin)."""
    from ..phantom.tissues import lying_pose
    from .data import phantom_truth_fit

    if model is None:
        from ..body.anny_model import anny_model

        model = anny_model()
    free = np.asarray(data.tissues.skin.vertices, float)
    if len(free) != model.num_vertices:
        raise InputError("this phantom's skin is not the body model's surface")
    shape = model.shape_from_dict(data.fit.phenotype)
    pose0 = lying_pose(model)
    pose = pose0[0].double().numpy()
    if getattr(data, "pose", None) is not None:
        pose = _pose_to_vertices(model, shape, free, pose0)
    fit = phantom_truth_fit(model, data.fit.phenotype, free, data.mri_tissues.skin.vertices, pose=pose,
                            model_vertices=True, metrics={"source": "phantom truth"})
    d = np.linalg.norm(fit.vertices - free, axis=1)
    fit.metrics.update({"pose_fit_mean_mm": float(d.mean()), "pose_fit_max_mm": float(d.max())})
    return fit


def phantom_truth(data: Any, model: Any = None, bones: bool = True) -> PhantomTruth:
    """Known canonical / free / scan point pairs of a phantom (module docstring); with
    ``bones`` (and a phantom with the skeleton bones) the bone vertices too (rebuilds the
    phantom's skeleton rig: a few seconds)."""
    import torch

    if model is None:
        from ..body.anny_model import anny_model

        model = anny_model()
    shape = model.shape_from_dict(data.fit.phenotype)
    with torch.no_grad():
        zero = model(shape, model.zero_pose()).vertices[0].double().numpy()
    truth = PhantomTruth(zero, np.asarray(data.tissues.skin.vertices, float),
                         np.asarray(data.mri_tissues.skin.vertices, float))
    sk_truth = getattr(data, "skeleton", None)
    if not bones or sk_truth is None or not data.tissues.bones:
        return truth
    from ..phantom.bones import apply_bone_residuals
    from ..skeleton.rig import build_rig

    rig = build_rig(model, data.fit.phenotype)
    residuals = data.provenance.get("bone_length_residuals_mm") or {}
    sk = apply_bone_residuals(rig.skeleton, residuals) if residuals else rig.skeleton
    q = np.asarray(sk_truth["q_vector"], float)
    rest = np.concatenate([m.vertices for m in sk.bone_meshes(sk.q_rest)])
    posed = np.concatenate([m.vertices for m in sk.bone_meshes(q)])
    free = np.concatenate([m.vertices for m in data.tissues.bones])
    scan = np.concatenate([m.vertices for m in data.mri_tissues.bones])
    if posed.shape != free.shape:
        raise ModelError("the rebuilt skeleton does not match this phantom's bones")
    truth.bone_canonical, truth.bone_free, truth.bone_scan = rest, free, scan
    truth.bone_fit_mm = float(np.linalg.norm(posed - free, axis=1).max())
    truth.skeleton_skin_mm = np.linalg.norm(rig.skin_mesh(q).vertices - truth.skin_free, axis=1)
    return truth
