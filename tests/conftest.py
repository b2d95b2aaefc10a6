"""Shared test set-up: per-user caches that survive between runs, headless-safe Qt."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator

import pytest

os.environ.setdefault("INTUS_CACHE_DIR", str(Path.home() / ".cache" / "intus"))
os.environ.setdefault("QT_QPA_PLATFORM", "xcb")


@pytest.fixture(params=[1, 2], ids=lambda n: f"{n}thread")
def torch_threads(request: pytest.FixtureRequest) -> Iterator[int]:
    """Runs a numeric test at 1 and at 2 torch intra-op threads (its bounds must hold on both;
    fits that pin their own thread count take it as an option too); restored afterwards."""
    from intus.engine.skeleton.lm import torch_threads as threads

    with threads(request.param):
        yield request.param
