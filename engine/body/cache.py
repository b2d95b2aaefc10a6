"""Where the Anny body model keeps its built data, and a job that builds it.

Anny's first construction assembles its blend shapes from the packaged MakeHuman assets
and caches the result (about 60 s of CPU and 0.8 GB on disk); later constructions load the
cache in well under a second. The cache lives in a per-user folder, never inside the
installed package:

* ``$INTUS_ANNY_CACHE_DIR`` when set (tests point it at a persistent folder so that a
  temporary ``INTUS_CACHE_DIR`` does not force a rebuild on every run), else
* ``engine.paths.cache_dir() / "anny"`` (``$INTUS_CACHE_DIR/anny``, else
  ``~/.cache/intus/anny``).

:func:`ensure_cache_job` builds the cache in a child process (so a cancel really stops it,
and the GUI never blocks), with progress parsed from Anny's log messages. Cache files are
written atomically (temporary file + rename) so a killed build never leaves a corrupt file.

Run as ``python -m intus.engine.body.cache --build`` to build it from a shell.
"""
from __future__ import annotations

import logging
import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

from ..errors import JobCancelled, ModelError
from ..jobs import CancelToken, Job, Progress
from ..paths import cache_dir

ENV_VAR = "INTUS_ANNY_CACHE_DIR"

#: Anny construction options Intus uses (part of the cache key)
ANNY_RIG = "anny"
ANNY_TOPOLOGY = "anny"


def anny_cache_dir() -> Path:
    """The folder Anny's cache goes to (see the module docstring)."""
    env = os.environ.get(ENV_VAR)
    return Path(env).expanduser() if env else cache_dir() / "anny"


_patched = False


def configure_anny_cache() -> Path:
    """Point Anny at :func:`anny_cache_dir` and make its cache writes atomic; returns the folder.

    Call before constructing an Anny model (done by :mod:`engine.body.anny_model`).
    """
    global _patched
    import anny.paths
    from anny.models import model_data

    folder = anny_cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    anny.paths.set_anny_cache_path(folder)
    if not _patched:
        from ..atomic import atomic_path

        original = model_data.ModelData.save_safetensors

        def save_atomic(self, path):  # type: ignore[no-untyped-def]
            with atomic_path(path) as tmp:
                original(self, tmp)

        model_data.ModelData.save_safetensors = save_atomic  # type: ignore[method-assign]
        _patched = True
    return folder


def anny_cache_file(local_changes: str = "none") -> Path | None:
    """Path of the final cache file Anny loads for our options, or None if it cannot be told.

    Mirrors the key Anny's ``cache_builder`` computes for ``Anny(rig, topology,
    local_changes)`` with compact phenotype blend shapes.
    """
    try:
        import hashlib
        import json

        from anny.models import build_compact_model_data
        from anny.models.model_data import (
            CURRENT_DATA_VERSION, RigConfig, TopologyConfig, _get_builder_metadata)

        kwargs = dict(rig=RigConfig.from_string(ANNY_RIG), topology=TopologyConfig.from_string(ANNY_TOPOLOGY),
                      local_changes=local_changes, facial_actions="none", phenotypes="default", rank=None)
        fn = build_compact_model_data.__wrapped__  # type: ignore[attr-defined]
        meta = _get_builder_metadata(fn, **kwargs)
        key = hashlib.sha256(json.dumps(meta, sort_keys=True).encode()).hexdigest()[:32]
        return anny_cache_dir() / f"v{CURRENT_DATA_VERSION}" / f"{fn.__name__}_{key}.safetensors"
    except Exception:  # anny internals changed: fall back to a looser check
        return None


def anny_cache_ready(local_changes: str = "none") -> bool:
    """True when constructing the Anny model will only load the cache (fast)."""
    f = anny_cache_file(local_changes)
    if f is not None:
        return f.is_file()
    return any(anny_cache_dir().glob("v*/build_compact_model_data_*.safetensors"))


# Anny's log messages during a build, mapped to progress fractions
_MILESTONES = [
    ("load_data", "No cached", 0.03, "reading MakeHuman assets"),
    ("", "Loading macrodetails", 0.08, "loading blend shapes"),
    ("load_data", "Saved built", 0.55, "blend shapes cached"),
    ("", "Reducing the number of influencing bones", 0.65, "pruning skinning weights"),
    ("build_model_data", "Saved built", 0.8, "model data cached"),
    ("", "Compacted", 0.95, "compacting phenotype blend shapes"),
    ("build_compact_model_data", "Saved built", 1.0, "done"),
]


def _milestone(message: str) -> tuple[float, str] | None:
    for file_key, text, frac, label in _MILESTONES:
        if text in message and (not file_key or f"/{file_key}_" in message):
            return frac, label
    return None


class _ProgressLogHandler(logging.Handler):
    def __init__(self, emit_fn) -> None:  # type: ignore[no-untyped-def]
        super().__init__(logging.INFO)
        self._emit = emit_fn

    def emit(self, record: logging.LogRecord) -> None:
        m = _milestone(record.getMessage())
        if m is not None:
            self._emit(*m)


def build_in_process(local_changes: str = "none", progress: Progress | None = None) -> Path:
    """Build (or load) the cache in this process; returns the cache folder."""
    folder = configure_anny_cache()
    handler = _ProgressLogHandler(lambda f, m: progress(f, m) if progress else None)
    log = logging.getLogger("anny")
    old_level = log.level
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    try:
        import anny

        anny.Anny(rig=ANNY_RIG, topology=ANNY_TOPOLOGY, local_changes=local_changes, skinning_method="lbs")
    finally:
        log.removeHandler(handler)
        log.setLevel(old_level)
    if progress:
        progress(1.0, "Anny cache ready")
    return folder


def ensure_cache_job(local_changes: str = "none") -> Job[Path]:
    """A job that makes sure the Anny cache exists (builds it in a child process if not).

    Returns the cache folder. Cancelling kills the child; nothing half-written is left
    (writes are atomic). A build failure raises :class:`~engine.errors.ModelError`.
    """

    def run(progress: Progress, cancel: CancelToken) -> Path:
        if anny_cache_ready(local_changes):
            progress(1.0, "Anny cache ready")
            return anny_cache_dir()
        progress(0.0, "building the Anny body model (about a minute, once)")
        env = dict(os.environ)
        env[ENV_VAR] = str(anny_cache_dir())
        proc = subprocess.Popen(
            [sys.executable, "-m", "intus.engine.body.cache", "--build", "--local-changes", local_changes],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        lines: queue.Queue[str] = queue.Queue()
        errors: list[str] = []

        def pump_out() -> None:
            assert proc.stdout is not None
            for line in proc.stdout:
                lines.put(line)

        def pump_err() -> None:
            assert proc.stderr is not None
            for line in proc.stderr:
                errors.append(line)
                del errors[:-40]

        threads = [threading.Thread(target=pump_out, daemon=True), threading.Thread(target=pump_err, daemon=True)]
        for t in threads:
            t.start()
        t0 = time.monotonic()
        frac, label = 0.0, "starting"
        try:
            while True:
                if cancel.cancelled:
                    proc.kill()
                    proc.wait()
                    raise JobCancelled("Anny cache build cancelled")
                try:
                    line = lines.get(timeout=0.25)
                    if line.startswith("PROGRESS "):
                        _, f, msg = line.rstrip("\n").split(" ", 2)
                        frac, label = float(f), msg
                except queue.Empty:
                    pass
                progress(min(frac, 0.99), f"{label} ({time.monotonic() - t0:.0f} s)")
                if proc.poll() is not None and lines.empty():
                    break
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        for t in threads:
            t.join(timeout=1.0)
        if proc.returncode != 0 or not anny_cache_ready(local_changes):
            raise ModelError(f"building the Anny cache in {anny_cache_dir()} failed "
                             f"(exit code {proc.returncode}): {''.join(errors[-5:]).strip()}")
        progress(1.0, "Anny cache ready")
        return anny_cache_dir()

    return Job("Build the Anny body model", run)


def _main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description="Build the Anny body-model cache")
    ap.add_argument("--build", action="store_true")
    ap.add_argument("--local-changes", default="none")
    args = ap.parse_args(argv)
    if not args.build:
        print(anny_cache_dir())
        return 0

    def report(f: float, msg: str) -> None:
        print(f"PROGRESS {f:.3f} {msg}", flush=True)

    build_in_process(args.local_changes, Progress(report))
    return 0


if __name__ == "__main__":
    sys.exit(_main())
