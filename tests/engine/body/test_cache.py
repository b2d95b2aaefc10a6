"""The Anny cache: per-user folder, reuse, a build job that reports progress and cancels cleanly."""
from __future__ import annotations

import threading
from pathlib import Path

import pytest

from intus.engine.body import cache
from intus.engine.errors import JobCancelled


def test_cache_folder_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv(cache.ENV_VAR, str(tmp_path / "a"))
    assert cache.anny_cache_dir() == tmp_path / "a"
    monkeypatch.delenv(cache.ENV_VAR)
    monkeypatch.setenv("INTUS_CACHE_DIR", str(tmp_path / "intus"))
    assert cache.anny_cache_dir() == tmp_path / "intus" / "anny"


def test_model_uses_the_configured_cache_and_the_job_is_instant_when_ready(anny):
    import anny.paths

    assert Path(anny.paths.get_anny_cache_path()) == cache.anny_cache_dir()
    f = cache.anny_cache_file()
    assert f is not None and f.is_file() and f.parent.parent == cache.anny_cache_dir()
    assert cache.anny_cache_ready()
    seen: list[tuple[float, str]] = []
    assert cache.ensure_cache_job().run(lambda p, m: seen.append((p, m))) == cache.anny_cache_dir()
    assert seen[-1][0] == 1.0


def test_a_build_in_a_fresh_folder_reports_progress_and_cancels(monkeypatch, tmp_path, anny):
    monkeypatch.setenv(cache.ENV_VAR, str(tmp_path / "fresh"))
    assert not cache.anny_cache_ready()
    job = cache.ensure_cache_job()
    seen: list[tuple[float, str]] = []

    def on_progress(fraction: float, message: str) -> None:
        seen.append((fraction, message))
        if "reading MakeHuman" in message or len(seen) > 400:  # the child got going: stop it
            job.cancel.cancel()

    errors: list[BaseException] = []
    t = threading.Thread(target=lambda: _run(job, on_progress, errors))
    t.start()
    t.join(timeout=120)
    assert not t.is_alive()
    assert errors and isinstance(errors[0], JobCancelled)
    assert any("reading MakeHuman" in m for _, m in seen)
    assert all(0.0 <= p <= 1.0 for p, _ in seen)
    # nothing half-written: no cache entry, no temporary file left
    assert not cache.anny_cache_ready()
    assert not list((tmp_path / "fresh").rglob("*.safetensors"))
    # the session's model still uses the persistent cache
    monkeypatch.undo()
    import anny.paths

    cache.configure_anny_cache()
    assert Path(anny.paths.get_anny_cache_path()) == cache.anny_cache_dir()


def _run(job, cb, errors):
    try:
        job.run(cb)
    except BaseException as exc:  # noqa: BLE001 - recorded for the test thread
        errors.append(exc)


def test_progress_milestones_are_parsed():
    assert cache._milestone("No cached model data found at /x/v14/load_data_ab.safetensors, building")[0] == 0.03
    assert cache._milestone("Saved built model data to cache at /x/v14/build_compact_model_data_1.safetensors")[0] == 1.0
    assert cache._milestone("something else") is None
    with pytest.raises(SystemExit):
        cache._main(["--help"])
