"""Where a benchmark's figures go: ``benchmarks/results/NAME.json``.

Every benchmark ends with :func:`write_result`; the README quotes these files, so each
figure there names the run (date, machine, command and settings) that measured it::

    {"name": ..., "date": "2026-12-18T06:10:00+00:00", "command": [...],
     "settings": {...}, "machine": {...}, "numbers": {...}}

Not a benchmark itself (``make bench`` skips files starting with ``_``).
"""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Mapping, Sequence

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _commit() -> str | None:
    """``git describe``-like ``HEAD`` hash of the checkout, with ``+dirty`` for local changes."""
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True,
                              text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return (head + ("+dirty" if dirty else "")) or None


def machine() -> dict[str, Any]:
    """Platform, CPU model, cores, torch threads and the versions the figures depend on."""
    import numpy as np

    out: dict[str, Any] = {
        "platform": platform.platform(),
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "load_average_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
        "python": platform.python_version(),
        "numpy": np.__version__,
    }
    try:
        import torch

        out["torch"] = torch.__version__
        out["torch_threads"] = torch.get_num_threads()
    except ImportError:
        out["torch"] = out["torch_threads"] = None
    out["commit"] = _commit()
    return out


def _finite(o: Any) -> Any:
    """``o`` with NaN / infinite floats as ``None`` (strict JSON has no NaN)."""
    import math

    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    return o


def scalars(d: Mapping[str, Any]) -> dict[str, Any]:
    """The numbers, strings and booleans of ``d`` (e.g. a fit's metrics), nested dicts dropped."""
    import numpy as np

    return {k: (v.item() if isinstance(v, np.generic) else v) for k, v in d.items()
            if isinstance(v, (bool, int, float, str, np.generic))}


def write_result(name: str, numbers: Mapping[str, Any], command: Sequence[str] | None = None,
                 settings: Mapping[str, Any] | None = None, folder: Path | None = None) -> Path:
    """Write ``numbers`` (JSON-able; units in the key names) as ``results/NAME.json``.

    ``command``: the command line (default ``sys.argv``, with the interpreter);
    ``settings``: the options the run used (e.g. ``vars(args)``), so a reduced run says so.
    Returns the file written (atomically).
    """
    from intus.engine.atomic import write_text_atomic
    from intus.engine.study import json_default

    doc = {
        "name": name,
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "command": list(command) if command is not None else [Path(sys.executable).name, *sys.argv],
        "settings": dict(settings or {}),
        "machine": machine(),
        "numbers": dict(numbers),
    }
    path = (folder or RESULTS_DIR) / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = _finite(json.loads(json.dumps(doc, default=json_default)))
    write_text_atomic(path, json.dumps(doc, indent=2, allow_nan=False) + "\n")
    print(f"results written to {path}", file=sys.stderr)
    return path
