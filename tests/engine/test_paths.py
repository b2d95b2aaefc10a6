"""Per-user folders: the recovery folder follows its own variable, else the cache folder."""
from __future__ import annotations

from pathlib import Path

from intus.engine.paths import cache_dir, recovery_dir


def test_recovery_dir_from_its_variable_else_inside_the_cache(monkeypatch, tmp_path):
    monkeypatch.setenv("INTUS_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("INTUS_RECOVERY_DIR", raising=False)
    assert cache_dir() == tmp_path / "cache" and recovery_dir() == tmp_path / "cache" / "recovery"
    monkeypatch.setenv("INTUS_RECOVERY_DIR", "~/rec-test")
    assert recovery_dir() == Path("~/rec-test").expanduser()
