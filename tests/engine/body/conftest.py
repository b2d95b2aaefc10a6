"""Shared fixtures: one Anny model per test session, its cache kept between runs."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

# the Anny cache (about 60 s to build, 0.8 GB) must survive temporary INTUS_CACHE_DIRs
os.environ.setdefault("INTUS_ANNY_CACHE_DIR", str(Path.home() / ".cache" / "intus" / "anny"))


@pytest.fixture(scope="session")
def anny():
    """The shared Anny body model (builds the cache on the very first run)."""
    import torch

    from intus.engine.body.anny_model import anny_model

    torch.set_num_threads(min(2, torch.get_num_threads()))
    return anny_model()
