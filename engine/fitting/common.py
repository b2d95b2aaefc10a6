"""Pieces shared by the body fits: the lying reference pose and its prior, shape priors, normals.

Lying subjects (DXA, MRI) keep the DICOM patient frame (LPS); their pose differs from the
model's rest pose: arms along the body, legs straight, trunk flat on the table.
"""
from __future__ import annotations

import numpy as np
import torch
from numpy.typing import NDArray

from ..body.lbs import rotmat_to_rotvec
from ..body.model import BodyModel

#: joints whose rotation the fit optimises (landmark names) and the lying-pose prior's sigma
#: (radians) about the world L, P and S axes: flexion (about L) is tight, because the table
#: holds trunk and limbs flat and the silhouette cannot see it; in-plane motion (about P) loose
POSE_SIGMA = {
    "pelvis": (0.05, 0.08, 0.05), "spine": (0.05, 0.08, 0.05), "chest": (0.05, 0.08, 0.05),
    "neck": (0.1, 0.15, 0.1),
    "shoulder.L": (0.1, 0.35, 0.2), "shoulder.R": (0.1, 0.35, 0.2),
    "elbow.L": (0.1, 0.35, 0.2), "elbow.R": (0.1, 0.35, 0.2),
    "hip.L": (0.04, 0.15, 0.08), "hip.R": (0.04, 0.15, 0.08),
    "knee.L": (0.04, 0.1, 0.06), "knee.R": (0.04, 0.1, 0.06),
}


def _align(a: NDArray, b: NDArray) -> NDArray:
    """Rotation matrix turning direction a onto direction b (smallest angle)."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if np.linalg.norm(v) < 1e-9:
        if c > 0:
            return np.eye(3)
        u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        return 2 * np.outer(u, u) - np.eye(3)  # half a turn about an axis normal to a
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


def lying_pose(model: BodyModel, shape: torch.Tensor | None = None, arm_abduction_deg: float = 8.0,
               forearm_abduction_deg: float = 12.0, leg_abduction_deg: float = 4.0) -> torch.Tensor:
    """(1, J, 3) pose of a supine DXA/MRI subject: arms straight along the body in the coronal
    plane (upper arms ``arm_abduction_deg`` and forearms ``forearm_abduction_deg`` out from the
    body axis), legs straight, ``leg_abduction_deg`` apart. Built from the model's own joint
    positions, so it works for A-posed (Anny) and T-posed (SMPL) rest poses alike."""
    with torch.no_grad():
        out = model(shape, model.zero_pose())
    j = out.joints[0].double().numpy()
    rw = model.native_transform.rotation  # native -> world (rotation vectors too)
    pose = np.zeros((model.num_joints, 3))
    lm = model.landmarks

    def down(side: str, deg: float) -> NDArray:
        s = 1.0 if side == "L" else -1.0
        a = np.radians(deg)
        return np.array([s * np.sin(a), 0.0, -np.cos(a)])

    for side in ("L", "R"):
        chains = [("shoulder", "elbow", "wrist", arm_abduction_deg, forearm_abduction_deg),
                  ("hip", "knee", "ankle", leg_abduction_deg, leg_abduction_deg)]
        for a, b, c, deg1, deg2 in chains:
            ia, ib, ic = lm.get(f"{a}.{side}"), lm.get(f"{b}.{side}"), lm.get(f"{c}.{side}")
            if ia is None or ib is None or ic is None:
                continue
            q1 = _align(j[ib] - j[ia], down(side, deg1))  # world rotation of the proximal bone
            q2 = _align(q1 @ (j[ic] - j[ib]), down(side, deg2))  # then the distal bone
            # local rotations (child in the parent's rotated frame), in native axes
            r1 = rw.T @ q1 @ rw
            r2 = rw.T @ (q1.T @ q2 @ q1) @ rw
            pose[ia] = rotmat_to_rotvec(torch.as_tensor(r1)).numpy()
            pose[ib] = rotmat_to_rotvec(torch.as_tensor(r2)).numpy()
    return torch.as_tensor(pose, dtype=model.dtype)[None]


# -- the fit ------------------------------------------------------------------------------------

def vertex_normals(v: NDArray, f: NDArray) -> NDArray:
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def pose_sigma_native(model: BodyModel, names: list[str]) -> torch.Tensor:
    """(K, 3) prior sigmas of :data:`POSE_SIGMA` joints ``names`` in the model's native axes
    (world -> native; exact for frames that permute axes, as Anny's and SMPL's)."""
    rot = model.native_transform.rotation
    sig = [np.sqrt(np.diag(rot.T @ np.diag(np.square(POSE_SIGMA[k])) @ rot)) for k in names]
    return torch.as_tensor(np.stack(sig), dtype=torch.float32)


def shape_prior(model: BodyModel, sex: str | None = None, age_years: float = 40.0
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(start, mean, sigma) of the shape parameters, each (1, S); sigma as a fraction of each
    parameter's range. Anny: an adult (``age_years``, sigma 0.05) and the recorded sex
    (gender 0 male / 1 female, sigma 0.15) when known; everything else broad (0.5)."""
    s0 = model.default_shape().clone()
    mu = s0.clone()
    sigma = torch.full_like(s0, 0.5)
    names = model.shape_names
    if "gender" in names and "age" in names:
        from ..body.anny_model import anny_age_from_years

        gi, ai = names.index("gender"), names.index("age")
        s0[0, ai] = mu[0, ai] = anny_age_from_years(age_years)
        sigma[0, ai] = 0.05
        if sex in ("F", "M"):
            s0[0, gi] = mu[0, gi] = 1.0 if sex == "F" else 0.0
            sigma[0, gi] = 0.15
    return s0, mu, sigma


def volume_torch(v: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Signed enclosed volume of a closed mesh (units of v cubed), differentiable."""
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    return (torch.cross(a, b, dim=1) * c).sum() / 6.0


class Convergence:
    """Stop rule of the fits' Adam loops: feed the objective after every step; ``converged``
    once the mean of the last ``window`` values lies less than ``tol`` (relative) below the
    mean of the ``window`` before (Adam's step-to-step noise averages out over a window).
    The loop's own step count stays the cap, so a fit never runs longer than its schedule;
    ``steps`` counts the values seen."""

    def __init__(self, window: int = 10, tol: float = 2e-4) -> None:
        self.window, self.tol = window, tol
        self.values: list[float] = []
        self.converged = False

    @property
    def steps(self) -> int:
        return len(self.values)

    def __call__(self, value: float) -> bool:
        """Record ``value`` (finite objective); True when the loop should stop."""
        self.values.append(float(value))
        w = self.window
        if len(self.values) >= 2 * w:
            before = sum(self.values[-2 * w:-w]) / w
            last = sum(self.values[-w:]) / w
            self.converged = before - last <= self.tol * abs(last)
        return self.converged
