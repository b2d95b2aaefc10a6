"""Shared fixtures: the Rajagopal model and the BSM built on it (both parsed once)."""
from __future__ import annotations

import pytest

from intus.engine.skeleton.bsm import BsmModel, default_bsm
from intus.engine.skeleton.data import load_rajagopal
from intus.engine.skeleton.osim import OsimModel


@pytest.fixture(scope="session")
def rajagopal() -> OsimModel:
    return load_rajagopal()


@pytest.fixture(scope="session")
def bsm() -> BsmModel:
    return default_bsm()


# -- the skeleton inside the body (placement, rig, fit, export): one Anny model and one rig --
import os  # noqa: E402
from pathlib import Path  # noqa: E402

# the Anny cache (about 60 s to build, 0.8 GB) must survive temporary INTUS_CACHE_DIRs
os.environ.setdefault("INTUS_ANNY_CACHE_DIR", str(Path.home() / ".cache" / "intus" / "anny"))


@pytest.fixture(scope="session")
def anny():
    """The shared Anny body model."""
    import torch

    from intus.engine.body.anny_model import anny_model

    torch.set_num_threads(min(2, torch.get_num_threads()))
    return anny_model()


@pytest.fixture(scope="session")
def rig(anny):
    """The rig of a tall, fairly heavy male Anny (skin and skeleton on one tree)."""
    from intus.engine.skeleton.rig import build_rig

    return build_rig(anny, {"gender": 0.1, "height": 0.7, "weight": 0.6, "muscle": 0.55, "age": 0.8})
