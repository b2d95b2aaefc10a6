"""Trainers: what ``intus train NAME --data PATH --out DIR --seed N --threads N`` runs.

A trainer is a function registered under a name::

    from intus.engine.training import register_trainer

    @register_trainer("skeleton", title="Learned skeleton (ANSUR II)",
                      data_help="folder with ANSUR II's two CSV tables (default: nimblephysics')",
                      default_out=lambda: resources_dir() / "skeleton")
    def train_skeleton(out, data=None, seed=0, threads=1, progress=None, cancel=None, **options):
        ...                       # write the weights into ``out``
        return metrics            # JSON-able dict (cross-validated errors, data, split, ...)

It is called with keywords only: ``out`` (a :class:`~pathlib.Path`, created), ``data`` (a
``Path`` or ``None``: the trainer's default data), ``seed`` (int), ``threads`` (torch
intra-op threads; already set for the call), ``progress`` (a
:class:`~engine.jobs.Progress`), ``cancel`` (a :class:`~engine.jobs.CancelToken`) and the
user's ``--option KEY=VALUE`` pairs (values parsed as JSON when they parse). It must be
deterministic for given arguments and thread count, and returns its metrics.

:func:`run_training` then writes the **model card** beside the weights: ``model_card.json``
(trainer, title, date, command, seed, threads, data, versions of Intus / Python / numpy /
torch, every file in ``out`` with its size and SHA-256, the metrics), and ``MODEL_CARD.md``
when the trainer did not write its own. A trained model is used with ``intus predict NAME
--model PATH`` (the predictor's ``model`` setting).

Where trainers come from: :func:`register_trainer` (in code, e.g. a plugin's import),
:data:`BUILTIN` (Intus's own, imported when first asked for), and the entry-point group
``intus.trainers`` (a third-party package: ``name = "pkg.module:function"``).
"""
from __future__ import annotations

import contextlib
import importlib
import json
import logging
import platform
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

from .atomic import sha256_file, write_text_atomic
from .errors import InputError, ModelError
from .jobs import CancelToken, Progress, no_progress

log = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "intus.trainers"
CARD_JSON = "model_card.json"
CARD_MD = "MODEL_CARD.md"

#: Intus's own trainers: name -> "module:function" (imported on first use; the function is
#: registered with :func:`register_trainer` by its module, or taken as it is)
BUILTIN: dict[str, str] = {
    "skeleton": "intus.engine.skeleton.learned_training:train_skeleton",
    "hit": "intus.engine.hit.train:train_hit",
}


@dataclass(frozen=True)
class Trainer:
    """A registered trainer (see the module docstring for the call)."""

    name: str
    train: Callable[..., Mapping[str, Any]]
    title: str = ""
    data_help: str = ""
    default_out: Callable[[], Path] | None = None


_REGISTRY: dict[str, Trainer] = {}


def register_trainer(name: str, train: Callable[..., Mapping[str, Any]] | None = None, *, title: str = "",
                     data_help: str = "", default_out: Callable[[], Path] | None = None) -> Any:
    """Register ``train`` under ``name`` (re-registering replaces); usable as a decorator
    (``@register_trainer("skeleton", title=...)``). Returns the function."""
    def add(fn: Callable[..., Mapping[str, Any]]) -> Callable[..., Mapping[str, Any]]:
        if not callable(fn):
            raise ModelError(f"trainer {name!r} is not callable")
        _REGISTRY[name] = Trainer(name, fn, title or (fn.__doc__ or name).strip().splitlines()[0],
                                  data_help, default_out)
        return fn

    return add if train is None else add(train)


def unregister_trainer(name: str) -> None:
    _REGISTRY.pop(name, None)


def _load(name: str, target: str) -> None:
    module, _, attr = target.partition(":")
    fn = getattr(importlib.import_module(module), attr)
    if name not in _REGISTRY:  # the module did not register it itself
        register_trainer(name, fn)


def trainer_names() -> list[str]:
    """Every trainer that can be asked for (registered, built in, entry points)."""
    names = set(_REGISTRY) | set(BUILTIN)
    names |= {ep.name for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}
    return sorted(names)


def get_trainer(name: str) -> Trainer:
    """The trainer ``name`` (imported on first use); :class:`ModelError` when unknown or
    when it fails to load."""
    if name not in _REGISTRY:
        target = BUILTIN.get(name)
        if target is None:
            eps = [ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP) if ep.name == name]
            target = eps[0].value if eps else None
        if target is None:
            raise ModelError(f"no trainer named {name!r} (available: {', '.join(trainer_names()) or 'none'})")
        try:
            _load(name, target)
        except Exception as e:
            raise ModelError(f"the {name!r} trainer failed to load ({type(e).__name__}: {e})") from e
    return _REGISTRY[name]


@dataclass
class TrainingResult:
    """A finished training: where it wrote, its metrics, the files (relative path -> SHA-256)
    and the model card's path."""

    name: str
    out: Path
    metrics: dict[str, Any]
    files: dict[str, str]
    card: Path
    seconds: float
    extra: dict[str, Any] = field(default_factory=dict)


@contextlib.contextmanager
def _torch_threads(threads: int, seed: int) -> Iterator[None]:
    try:
        import torch
    except ImportError:  # a trainer without torch
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for dist in ("intus", "numpy", "torch"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    return out


def _card_markdown(card: Mapping[str, Any]) -> str:
    lines = [f"# {card['title']} (Intus trainer `{card['trainer']}`): model card", "",
             f"- trained: {card['date']} in {card['seconds']:.1f} s, seed {card['seed']}, "
             f"{card['threads']} torch thread(s)",
             f"- data: {card['data'] or 'the trainer default'}",
             f"- command: `{card['command']}`",
             f"- software: " + ", ".join(f"{k} {v}" for k, v in card["versions"].items()), "",
             "## Files", ""]
    lines += [f"- `{f}` ({d['bytes']} bytes, SHA-256 `{d['sha256'][:16]}...`)" for f, d in card["files"].items()]
    lines += ["", "## Metrics", "", "```json", json.dumps(card["metrics"], indent=1, default=str), "```", ""]
    return "\n".join(lines)


def run_training(name: str, *, out: str | Path | None = None, data: str | Path | None = None, seed: int = 0,
                 threads: int = 1, progress: Progress | None = None, cancel: CancelToken | None = None,
                 options: Mapping[str, Any] | None = None, command: str = "") -> TrainingResult:
    """Run trainer ``name`` into ``out`` (default: the trainer's own folder) and write the
    model card beside what it wrote (module docstring)."""
    trainer = get_trainer(name)
    if threads < 1:
        raise InputError(f"--threads must be at least 1, got {threads}")
    if out is None:
        if trainer.default_out is None:
            raise InputError(f"the {name!r} trainer needs --out (a folder for the trained model)")
        out = trainer.default_out()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError("--out must be a folder", out)
    data_path = None if data is None else Path(data).expanduser()
    if data_path is not None and not data_path.exists():
        raise InputError("no such training data", data_path)
    out.mkdir(parents=True, exist_ok=True)
    progress = progress or no_progress()
    cancel = cancel or CancelToken()
    t0 = time.perf_counter()
    with _torch_threads(threads, seed):
        metrics = trainer.train(out=out, data=data_path, seed=seed, threads=threads, progress=progress,
                                cancel=cancel, **dict(options or {}))
    seconds = time.perf_counter() - t0
    from .segmentation.provenance import jsonable

    metrics = jsonable(dict(metrics or {}))
    files = {str(f.relative_to(out)): f for f in sorted(out.rglob("*"))
             if f.is_file() and f.name != CARD_JSON and not f.name.startswith(".")}
    card = {
        "format": "intus-model-card", "version": 1, "trainer": name, "title": trainer.title,
        "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()), "seconds": seconds,
        "command": command or f"intus train {name}", "seed": seed, "threads": threads,
        "data": None if data_path is None else str(data_path), "options": jsonable(dict(options or {})),
        "versions": _versions(),
        "files": {rel: {"bytes": f.stat().st_size, "sha256": sha256_file(f)} for rel, f in files.items()},
        "metrics": metrics,
    }
    if CARD_MD not in files:
        write_text_atomic(out / CARD_MD, _card_markdown(card))
        card["files"][CARD_MD] = {"bytes": (out / CARD_MD).stat().st_size, "sha256": sha256_file(out / CARD_MD)}
    write_text_atomic(out / CARD_JSON, json.dumps(card, indent=1, default=str) + "\n")
    progress(1.0, f"model card written to {out / CARD_JSON}")
    return TrainingResult(name, out, metrics, {k: v["sha256"] for k, v in card["files"].items()},
                          out / CARD_JSON, seconds)
