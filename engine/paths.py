"""Per-user folders Intus writes to (never inside the installed package)."""
from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    """``$INTUS_CACHE_DIR``, else ``$XDG_CACHE_HOME/intus``, else ``~/.cache/intus``."""
    env = os.environ.get("INTUS_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "intus"


def demo_dir() -> Path:
    """Where ``make run`` keeps the demo study."""
    return Path(os.environ.get("INTUS_DEMO_DIR") or cache_dir() / "demo")


def recovery_dir() -> Path:
    """Autosave / crash-recovery files of the editor: ``$INTUS_RECOVERY_DIR``, else
    ``cache_dir() / "recovery"``."""
    env = os.environ.get("INTUS_RECOVERY_DIR")
    if env:
        return Path(env).expanduser()
    return cache_dir() / "recovery"


def resources_dir() -> Path:
    """The shipped read-only resources (label tables, landmark sets, trained weights):
    ``resources/`` of a source checkout, ``intus/resources`` inside an installed wheel (the
    folder beside this package in both layouts)."""
    return Path(__file__).resolve().parent.parent / "resources"
