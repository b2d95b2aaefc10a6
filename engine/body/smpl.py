"""SMPL-family model files (SMPL, SMPL-H, SMPL-X bodies, STAR) behind :class:`BodyModel`.

A file holds ``v_template`` (N, 3), ``shapedirs`` (N, 3, S), ``posedirs`` (N, 3, P),
``J_regressor`` (J, N; dense or scipy sparse), ``weights`` (N, J), ``kintree_table``
(2, J; row 0 the parent of each joint, the root's being -1 or 2**32 - 1) and ``f`` (F, 3),
in metres, in a ``.npz`` archive or a Python 2/3 pickle. The published pickles store some
arrays as ``chumpy`` objects and ``J_regressor`` as a scipy sparse matrix; they are read
without chumpy by :func:`engine.io.safe_pickle.load_pickle`, which only builds numpy /
scipy.sparse objects and inert stand-ins for chumpy nodes, turned into plain arrays here (no
code from the file runs).

Pose blend shapes: ``P = 9 (J - 1)`` -> SMPL rotation-matrix features; ``P = 4 (J - 1) + 1``
-> STAR quaternion features (plus ``betas[1]``). The files are licensed by their authors and
never shipped with Intus; the user points to them.

Native frame of these models: +X the subject's left, +Y up, +Z anterior (the T-posed body
faces +Z), metres; :data:`SMPL_TO_LPS` maps it to LPS mm.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from ..errors import InputError, ModelError, UnsupportedFormatError
from ..io.safe_pickle import InertNode, load_pickle
from .lbs import lbs
from .model import BodyModel, WorldTransform

#: SMPL native axes (x left, y up, z anterior) as columns in LPS
SMPL_TO_LPS = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

_BODY22 = [
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist",
]
_FINGERS = [f"{f}{k}" for f in ("index", "middle", "pinky", "ring", "thumb") for k in (1, 2, 3)]


def smpl_joint_names(num_joints: int) -> list[str]:
    """Joint names of SMPL (24), SMPL-H (52), SMPL-X (55); ``joint_k`` otherwise."""
    if num_joints == 24:
        return _BODY22 + ["left_hand", "right_hand"]
    if num_joints == 52:
        return _BODY22 + [f"left_{f}" for f in _FINGERS] + [f"right_{f}" for f in _FINGERS]
    if num_joints == 55:
        return (_BODY22 + ["jaw", "left_eye", "right_eye"] + [f"left_{f}" for f in _FINGERS]
                + [f"right_{f}" for f in _FINGERS])
    return [f"joint_{k}" for k in range(num_joints)]


def _smpl_part(name: str) -> str:
    side = ".L" if name.startswith("left_") else ".R" if name.startswith("right_") else ""
    base = name.split("_", 1)[1] if side else name
    if base in ("pelvis",):
        return "pelvis"
    if base.startswith("spine") or base == "collar":
        return "torso"
    if base == "neck":
        return "neck"
    if base in ("head", "jaw", "eye"):
        return "head"
    table = {"hip": "thigh", "knee": "shank", "ankle": "foot", "foot": "foot",
             "shoulder": "upper_arm", "elbow": "forearm", "wrist": "hand", "hand": "hand"}
    if side and base in table:
        return table[base] + side
    if side and base.rstrip("123") in ("index", "middle", "pinky", "ring", "thumb"):
        return "hand" + side
    return "torso"


_SMPL_LANDMARKS = {
    "pelvis": "pelvis", "spine": "spine2", "chest": "spine3", "neck": "neck", "head": "head",
    "shoulder.L": "left_shoulder", "elbow.L": "left_elbow", "wrist.L": "left_wrist",
    "shoulder.R": "right_shoulder", "elbow.R": "right_elbow", "wrist.R": "right_wrist",
    "hip.L": "left_hip", "knee.L": "left_knee", "ankle.L": "left_ankle",
    "hip.R": "right_hip", "knee.R": "right_knee", "ankle.R": "right_ankle",
}


# -- chumpy-free, restricted unpickling (engine.io.safe_pickle) --------------------------------

def _to_array(value: Any, key: str, path: Path, depth: int = 0) -> NDArray:
    """Resolve chumpy nodes / sparse matrices / arrays to a dense numpy array."""
    if isinstance(value, InertNode):  # a chumpy node, kept as its pickled state
        if depth > 32:  # chumpy graphs are shallow; a cycle or a deep chain is a crafted file
            raise UnsupportedFormatError(f"{key}: chumpy objects nested too deeply in the model file", path)
        d = value.__dict__
        if value._stub_of.endswith("Select") and "a" in d and "idxs" in d:
            a = _to_array(d["a"], key, path, depth + 1)
            out = a.ravel()[np.asarray(d["idxs"]).ravel()]
            shape = d.get("preferred_shape")
            return out.reshape(tuple(shape)) if shape is not None else out
        for attr in ("x", "r", "_data", "a", "_state"):
            if attr in d:
                return _to_array(d[attr], key, path, depth + 1)
        raise UnsupportedFormatError(f"{key}: unsupported chumpy object "
                                     f"{value._stub_of} in the model file", path)
    if hasattr(value, "toarray"):
        return np.asarray(value.toarray())
    return np.asarray(value)


def _read_raw(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise InputError("body-model file not found", path)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except ValueError as exc:  # object arrays need pickles: refuse them
            raise UnsupportedFormatError(f"cannot read the .npz body model ({exc})", path) from exc
        except (OSError, EOFError) as exc:
            raise InputError(f"cannot read the .npz body model ({exc})", path) from exc
    if suffix in (".pkl", ".pickle"):
        data = load_pickle(path, stub_modules=("chumpy",))
        if not isinstance(data, dict):
            raise UnsupportedFormatError(f"the pickle holds a {type(data).__name__}, "
                                         "expected a dict of model arrays", path)
        return data
    raise UnsupportedFormatError(f"unknown body-model file type {suffix!r} (expected .npz or .pkl)", path)


@dataclass
class SmplData:
    """Plain arrays of an SMPL-family model (native units, metres)."""

    v_template: NDArray[np.float64]
    shapedirs: NDArray[np.float64]
    posedirs: NDArray[np.float64] | None
    j_regressor: NDArray[np.float64]
    weights: NDArray[np.float64]
    parents: list[int]
    faces: NDArray[np.int64]
    path: Path | None = None

    @property
    def pose_kind(self) -> str:
        nj = len(self.parents)
        p = 0 if self.posedirs is None else self.posedirs.shape[-1]
        if p == 0 or p == 9 * (nj - 1):
            return "rotmat"
        if p == 4 * (nj - 1) + 1:
            return "quat"
        raise ModelError(f"posedirs has {p} pose features; expected {9 * (nj - 1)} (SMPL) "
                         f"or {4 * (nj - 1) + 1} (STAR) for {nj} joints"
                         + (f" in {self.path}" if self.path else ""))


def load_smpl_file(path: str | Path) -> SmplData:
    """Read an SMPL/STAR-format ``.npz`` or ``.pkl`` into :class:`SmplData` (validated)."""
    path = Path(path)
    raw = _read_raw(path)
    need = ["v_template", "shapedirs", "J_regressor", "weights", "kintree_table", "f"]
    missing = [k for k in need if k not in raw]
    if missing:
        raise ModelError(f"{path}: not an SMPL-family model, missing {missing} "
                         f"(has {sorted(raw)})")
    arr = {k: _to_array(raw[k], k, path) for k in need + (["posedirs"] if "posedirs" in raw else [])}
    v = arr["v_template"].astype(np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ModelError(f"{path}: v_template must be (N, 3), got {v.shape}")
    n = v.shape[0]
    sd = arr["shapedirs"].astype(np.float64)
    if sd.ndim == 2 and sd.shape[0] == n * 3:
        sd = sd.reshape(n, 3, -1)
    if sd.ndim != 3 or sd.shape[:2] != (n, 3):
        raise ModelError(f"{path}: shapedirs must be ({n}, 3, S), got {sd.shape}")
    kt = np.asarray(arr["kintree_table"]).astype(np.int64)
    if kt.ndim != 2 or kt.shape[0] != 2:
        raise ModelError(f"{path}: kintree_table must be (2, J), got {kt.shape}")
    nj = kt.shape[1]
    # row 1 holds joint ids (0..J-1 in every published file); map parents through it
    ids = {int(j): k for k, j in enumerate(kt[1])}
    parents = []
    for k in range(nj):
        p = int(kt[0, k])
        parents.append(-1 if (p < 0 or p >= 2**31 or p not in ids) else ids[p])
    if parents[0] != -1 or any(p < 0 for p in parents[1:]) or any(p >= k for k, p in enumerate(parents) if k):
        raise ModelError(f"{path}: kintree_table is not a tree rooted at joint 0 with parents "
                         f"before children: {parents}")
    jr = arr["J_regressor"].astype(np.float64)
    if jr.shape != (nj, n):
        raise ModelError(f"{path}: J_regressor must be ({nj}, {n}), got {jr.shape}")
    w = arr["weights"].astype(np.float64)
    if w.shape != (n, nj):
        raise ModelError(f"{path}: weights must be ({n}, {nj}), got {w.shape}")
    f = arr["f"].astype(np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or f.min() < 0 or f.max() >= n:
        raise ModelError(f"{path}: f must be (F, 3) vertex indices below {n}, got shape {f.shape}")
    pd = None
    if "posedirs" in arr:
        pd = arr["posedirs"].astype(np.float64)
        if pd.ndim == 2 and pd.shape[0] == n * 3:
            pd = pd.reshape(n, 3, -1)
        if pd.ndim != 3 or pd.shape[:2] != (n, 3):
            raise ModelError(f"{path}: posedirs must be ({n}, 3, P), got {pd.shape}")
    data = SmplData(v, sd, pd, jr, w, parents, f, path)
    data.pose_kind  # validates the pose-feature count
    return data


class SmplModel(BodyModel):
    """An SMPL-family file run through :func:`engine.body.lbs.lbs`.

    Shape parameters ``beta_0..beta_{S-1}`` (unit-variance PCA coefficients, range ±3 by
    default); pose (B, J, 3) axis-angle about each joint in native-aligned axes at rest.
    """

    def __init__(self, data: SmplData | str | Path, num_betas: int | None = None,
                 native_transform: WorldTransform | None = None, name: str | None = None) -> None:
        if not isinstance(data, SmplData):
            data = load_smpl_file(data)
        self.data = data
        s = data.shapedirs.shape[2] if num_betas is None else min(int(num_betas), data.shapedirs.shape[2])
        self.name = name or (data.path.stem if data.path else "smpl")
        self.shape_names = [f"beta_{k}" for k in range(s)]
        self.shape_ranges = np.tile([-3.0, 3.0], (s, 1))
        self.shape_default = np.zeros(s)
        nj = len(data.parents)
        self.joint_names = smpl_joint_names(nj)
        self.joint_parents = list(data.parents)
        self.native_transform = native_transform or WorldTransform(SMPL_TO_LPS, np.zeros(3), 1000.0)
        self.landmarks = {k: self.joint_names.index(v) for k, v in _SMPL_LANDMARKS.items()
                          if v in self.joint_names}
        t = lambda a: torch.as_tensor(a, dtype=self.dtype)  # noqa: E731
        self._v_template = t(data.v_template)
        self._shapedirs = t(data.shapedirs[..., :s])
        self._posedirs = None if data.posedirs is None else t(data.posedirs)
        self._j_regressor = t(data.j_regressor)
        self._weights = t(data.weights)
        self._pose_kind = data.pose_kind
        self._faces = np.asarray(data.faces, dtype=np.int64)

    @property
    def faces(self) -> NDArray[np.int64]:
        return self._faces

    @property
    def skinning_weights(self) -> torch.Tensor:
        return self._weights

    def joint_part(self, joint: int) -> str:
        return _smpl_part(self.joint_names[joint])

    def _forward_native(self, shape, pose):
        return lbs(shape, pose, self._v_template, self._shapedirs, self._posedirs,
                   self._j_regressor, self.joint_parents, self._weights, self._pose_kind)
