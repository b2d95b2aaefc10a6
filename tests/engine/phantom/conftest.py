"""Shared fixtures: the Anny model (its cache kept between runs) and small phantom settings."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

# the Anny cache (about 60 s to build, 0.8 GB) must survive temporary INTUS_CACHE_DIRs
os.environ.setdefault("INTUS_ANNY_CACHE_DIR", str(Path.home() / ".cache" / "intus" / "anny"))


@pytest.fixture(scope="session")
def anny():
    """The shared Anny body model (builds the cache on the very first run)."""
    from intus.engine.body.anny_model import anny_model

    return anny_model()


@pytest.fixture(scope="session")
def small_settings():
    """Coarse phantom settings that keep a whole phantom to a few seconds."""
    from intus.engine.phantom.generate import PhantomSettings
    from intus.engine.phantom.table import TableSettings
    from intus.engine.phantom.tissues import TissueModel

    return PhantomSettings(mri_spacing=(6.0, 6.0, 20.0), mri_supersample=(1, 2), dxa_pixel_mm=4.0,
                           tissue=TissueModel(coarse_mm=6.0),
                           table=TableSettings(grid_mm=10.0, gap_mm=10.0, outer=5))
