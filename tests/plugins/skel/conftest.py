"""Fixtures of the skel predictor tests: the shared Anny model (cache kept between runs)."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("INTUS_ANNY_CACHE_DIR", str(Path.home() / ".cache" / "intus" / "anny"))

#: the shape of the posed test body (:func:`posed`)
BODY_SHAPE = {"gender": 0.8, "age": 0.8, "muscle": 0.4, "weight": 0.7, "height": 0.4, "proportions": 0.5}


@pytest.fixture(scope="session")
def anny():
    import torch

    from intus.engine.body.anny_model import anny_model

    torch.set_num_threads(min(2, torch.get_num_threads()))
    return anny_model()


@pytest.fixture(scope="session")
def posed(anny):
    """An Anny body of :data:`BODY_SHAPE`, right knee and hip flexed, left elbow bent, placed
    in the world: (Anny pose (J, 3), vertices (N, 3) LPS mm)."""
    import torch

    pose = torch.zeros(1, anny.num_joints, 3)
    pose[0, anny.joint_index("lowerleg01.R"), 0] = 0.9   # knee flexion
    pose[0, anny.joint_index("upperleg01.R"), 0] = -0.5  # hip flexion
    pose[0, anny.joint_index("lowerarm01.L"), 1] = 0.6
    with torch.no_grad():
        out = anny(anny.shape_from_dict(BODY_SHAPE), pose, translation_mm=torch.tensor([[15.0, -30.0, 920.0]]))
    return pose[0].numpy(), out.vertices[0].double().numpy()


@pytest.fixture(scope="session")
def human_standin(anny, tmp_path_factory):
    """A SKEL-structured pickle with a human body (Anny + the BSM rig; :mod:`.skel_standin`),
    built once per session (a few seconds)."""
    from .skel_standin import build_standin

    return build_standin(anny, tmp_path_factory.mktemp("skel_human") / "skel_male.pkl")


@pytest.fixture(scope="session")
def human_skel(human_standin):
    from intus.plugins.skel.published import PublishedSkel

    return PublishedSkel(human_standin.path)
