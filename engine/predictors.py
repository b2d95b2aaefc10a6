"""The predictor protocol and its registry (entry-point group ``intus.predictors``).

A predictor package declares, in its ``pyproject.toml``::

    [project.entry-points."intus.predictors"]
    mypred = "mypackage.module:MyPredictor"

where ``MyPredictor`` is a class (or zero-argument factory) whose instances satisfy
:class:`Predictor`. Nothing else in Intus changes: the GUI builds the Predictors menu, each
predictor's settings dialog and the choice of its inputs from what it declares.

What a predictor declares:

* ``name``, ``title``; ``outputs`` (keys of :data:`OUTPUT_KINDS`: meshes and label maps
  become layers, ``export`` or PLY / NIfTI files write them);
* ``inputs``: the input keys it needs. A key is a kind of :mod:`engine.kinds` (``"body_fit"``
  -- a :class:`~engine.fitting.base.BodyFit`; ``"dxa"`` -- a
  :class:`~engine.dxa.DxaScan`; ``"mri"`` -- a 3-D :class:`~engine.image.Image`;
  ``"mesh"`` -- a :class:`~engine.mesh.Mesh`; ``"image"``; ``"fitted_body"`` is the old
  name of ``"body_fit"``), or an :class:`Input` (its own key, a kind, a label, optional);
  :func:`input_specs` reads both;
* ``settings`` (optional): a tuple of :class:`FileSetting` (a file, checked by a validator
  when it is chosen), :class:`ChoiceSetting`, :class:`NumberSetting` (a range),
  :class:`BoolSetting`; each with ``key``, ``label``, ``help`` and ``default``. The GUI keeps
  the values (per predictor) and passes them, checked, to
  ``predict(inputs, settings, progress, cancel)``. A predictor without settings may keep
  the older ``predict(inputs, progress, cancel)``;
* ``check_settings(settings)`` (optional): raise an :class:`~engine.errors.IntusError` when
  the settings cannot run now (a missing optional package), before any job starts.

A minimal predictor::

    class Thickness:
        name, title = "thickness", "Skin-fold thickness"
        inputs, outputs = ("mri",), ("label_map",)
        settings = (NumberSetting("level", "Threshold", default=0.5, minimum=0.0, maximum=1.0),)

        def predict(self, inputs, settings, progress, cancel):
            image = inputs["mri"]            # a 3-D engine.image.Image
            ...
            return {"label_map": labelmap}   # an engine.labels.LabelMap on the image's grid
"""
from __future__ import annotations

import inspect
import logging
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any, Callable, Mapping, Protocol, runtime_checkable

from . import kinds
from .errors import InputError, ModelError
from .jobs import CancelToken, Job, Progress

log = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "intus.predictors"

#: input kinds a predictor may ask for (:mod:`engine.kinds`; ``fitted_body``: ``body_fit``'s old name)
INPUT_KINDS = kinds.KINDS + ("fitted_body",)
#: output kinds a predictor may produce
OUTPUT_KINDS = ("bone_meshes", "joint_centres", "pose", "tissue_field", "label_map", "meshes")


# -- what a predictor declares -------------------------------------------------------------------

@dataclass(frozen=True)
class Input:
    """One input of a predictor: ``key`` in the ``inputs`` mapping ``predict`` receives,
    ``kind`` of :mod:`engine.kinds` (what the value is), ``label`` / ``help`` for the GUI,
    ``optional`` (the predictor runs without it)."""

    key: str
    kind: str = ""
    label: str = ""
    help: str = ""
    optional: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", kinds.canonical(self.kind or self.key))
        if not self.label:
            object.__setattr__(self, "label", kinds.TITLES[self.kind])


def input_specs(predictor: Any) -> tuple[Input, ...]:
    """A predictor's inputs as :class:`Input` (a bare key is its own kind)."""
    return tuple(i if isinstance(i, Input) else Input(str(i)) for i in getattr(predictor, "inputs", ()))


@dataclass(frozen=True)
class Setting:
    """A setting of a predictor: ``key`` in the ``settings`` mapping ``predict`` receives,
    ``label`` and ``help`` for the GUI, ``default`` when the user chose nothing."""

    key: str
    label: str
    help: str = ""
    default: Any = None

    def parse(self, raw: Any) -> Any:
        """The value from its stored form (``QSettings`` keeps strings)."""
        return raw

    def check(self, value: Any) -> Any:
        """The value, checked (``InputError`` saying what is wrong)."""
        return value

    def describe(self, value: Any) -> str:
        return f"{self.label}: {value}"


@dataclass(frozen=True)
class FileSetting(Setting):
    """A file (``default`` ``None``: no file). ``validator(path)`` checks a chosen file (it may
    read it: the GUI runs it in a job) and raises an :class:`~engine.errors.IntusError` naming
    the file when it cannot be used; it may return a warning to show (or ``None``).
    ``filter``: the file dialog's filter; ``empty``: what no file means (e.g. "Intus BSM
    skeleton")."""

    filter: str = "All files (*)"
    validator: Callable[[Path], str | None] | None = None
    empty: str = "none"

    def parse(self, raw: Any) -> Path | None:
        return Path(str(raw)) if raw not in (None, "") else None

    def validate(self, path: str | Path) -> str | None:
        """Run the validator on a chosen file; the error names the file."""
        p = Path(path)
        if not p.is_file():
            raise InputError(f"{self.label}: file not found", p)
        try:
            return self.validator(p) if self.validator is not None else None
        except InputError:
            raise
        except Exception as e:
            if str(p) in str(e):
                raise
            raise InputError(f"{self.label}: {e}", p) from e

    def check(self, value: Any) -> Path | None:
        p = self.parse(value)
        if p is not None and not p.is_file():
            raise InputError(f"the {self.label} is missing; choose it again in the predictor's settings "
                             "or clear it", p)
        return p

    def describe(self, value: Any) -> str:
        p = self.parse(value)
        if p is None:
            return f"{self.label}: {self.empty}"
        return f"{self.label}: {p.name}" + ("" if p.is_file() else " (missing)")


@dataclass(frozen=True)
class ChoiceSetting(Setting):
    """One of ``choices`` (``(value, label)`` pairs; ``default`` one of the values)."""

    choices: tuple[tuple[str, str], ...] = ()

    def check(self, value: Any) -> str:
        known = [v for v, _ in self.choices]
        if value not in known:
            raise InputError(f"{self.label}: {value!r} is not one of {', '.join(map(repr, known))}")
        return value

    def describe(self, value: Any) -> str:
        return f"{self.label}: {dict(self.choices).get(value, value)}"


@dataclass(frozen=True)
class NumberSetting(Setting):
    """A number in ``[minimum, maximum]`` (``unit`` for the label, ``decimals`` shown;
    ``integer``: a whole number)."""

    default: float = 0.0
    minimum: float = float("-inf")
    maximum: float = float("inf")
    unit: str = ""
    decimals: int = 2
    integer: bool = False

    def parse(self, raw: Any) -> float | int:
        return int(float(raw)) if self.integer else float(raw)

    def check(self, value: Any) -> float | int:
        try:
            v = self.parse(value)
        except (TypeError, ValueError):
            raise InputError(f"{self.label}: {value!r} is not a number") from None
        if not self.minimum <= v <= self.maximum:
            raise InputError(f"{self.label}: {v} is outside {self.minimum}..{self.maximum} {self.unit}".rstrip())
        return v

    def describe(self, value: Any) -> str:
        return f"{self.label}: {value}{' ' + self.unit if self.unit else ''}"


@dataclass(frozen=True)
class BoolSetting(Setting):
    """Yes or no."""

    default: bool = False

    def parse(self, raw: Any) -> bool:
        return raw.strip().lower() in ("1", "true", "yes") if isinstance(raw, str) else bool(raw)

    def check(self, value: Any) -> bool:
        return self.parse(value)

    def describe(self, value: Any) -> str:
        return f"{self.label}: {'yes' if self.parse(value) else 'no'}"


def settings_of(predictor: Any) -> tuple[Setting, ...]:
    return tuple(getattr(predictor, "settings", ()) or ())


def checked_settings(predictor: Any, values: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Every declared setting's value (``values``, else its default), checked; unknown keys
    are an :class:`InputError`; then the predictor's own ``check_settings``."""
    values = dict(values or {})
    decl = settings_of(predictor)
    unknown = sorted(set(values) - {s.key for s in decl})
    if unknown:
        raise InputError(f"predictor {predictor.name!r} has no setting(s) {', '.join(unknown)}; "
                         f"known: {', '.join(s.key for s in decl) or 'none'}")
    out = {s.key: s.check(values.get(s.key, s.default)) if values.get(s.key, s.default) is not None else None
           for s in decl}
    check = getattr(predictor, "check_settings", None)
    if callable(check):
        check(out)
    return out


def _takes_settings(predictor: Any) -> bool:
    try:
        params = inspect.signature(predictor.predict).parameters
    except (TypeError, ValueError):
        return False
    return "settings" in params or len(params) >= 4


@runtime_checkable
class Predictor(Protocol):
    """What every predictor offers (see the module docstring; ``settings`` and
    ``check_settings`` are optional)."""

    name: str
    title: str
    inputs: tuple[str | Input, ...]
    outputs: tuple[str, ...]

    def predict(self, inputs: Mapping[str, Any], settings: Mapping[str, Any], progress: Progress,
                cancel: CancelToken) -> dict[str, Any]:
        """Compute the outputs (keys from ``outputs``) from ``inputs`` (keys from ``inputs``)
        and ``settings`` (every declared setting's checked value; ``None`` for an unset
        file)."""
        ...


def opensim_model(predictor: Any, result: Mapping[str, Any]) -> tuple[Any, Any]:
    """The kinematic skeleton and pose (``(skeleton, q)``) a skeleton prediction exports as
    ``.osim`` + ``.mot``: the predictor's own ``opensim(result)`` when it has one (OSSO: the
    skeleton after its refinement to the bone image), else the result's ``skeleton`` and ``q``."""
    own = getattr(predictor, "opensim", None)
    if callable(own):
        return own(result)
    return result["skeleton"], result["q"]


def export_prediction(predictor: Predictor, result: Mapping[str, Any], folder: str | Path) -> dict[str, Any]:
    """Write a prediction with the predictor's own ``export(result, folder)`` when it has one,
    else its mesh and label-map outputs as PLY / NIfTI files; returns what was written."""
    from .io.mesh import write_mesh
    from .io.nifti import write_labels
    from .labels import LabelMap
    from .mesh import Mesh

    own = getattr(predictor, "export", None)
    if callable(own):
        return dict(own(result, folder))
    root = Path(folder)
    written: dict[str, Any] = {}
    for key, value in result.items():
        items = value if isinstance(value, (list, tuple)) else [value]
        for n, item in enumerate(items):
            if isinstance(item, Mesh):
                path = root / key / f"{item.name or n}.ply"
                write_mesh(item, path)
            elif isinstance(item, LabelMap):
                path = root / f"{key}_{n}.nii.gz"
                write_labels(item, path)
            else:
                continue
            written.setdefault(key, []).append(str(path))
    return written


@dataclass
class Registry:
    """Predictors found through entry points, by name; load errors are kept, not raised."""

    predictors: dict[str, Predictor] = field(default_factory=dict)
    errors: dict[str, str] = field(default_factory=dict)

    def names(self) -> list[str]:
        return sorted(self.predictors)

    def get(self, name: str) -> Predictor:
        try:
            return self.predictors[name]
        except KeyError:
            known = ", ".join(self.names()) or "none"
            raise ModelError(f"no predictor named {name!r} (registered: {known})") from None

    def job(self, name: str, inputs: Mapping[str, Any], settings: Mapping[str, Any] | None = None
            ) -> Job[dict[str, Any]]:
        """A job running predictor ``name`` on ``inputs`` with ``settings`` (its declared
        settings; defaults for those not given); missing inputs and bad settings fail early."""
        pred = self.get(name)
        missing = [i.key for i in input_specs(pred) if not i.optional and i.key not in inputs]
        if missing:
            raise ModelError(f"predictor {name!r} needs {', '.join(missing)}")
        values = checked_settings(pred, settings)
        if _takes_settings(pred):
            return Job(f"predict {name}", lambda progress, cancel: pred.predict(inputs, values, progress, cancel))
        return Job(f"predict {name}", lambda progress, cancel: pred.predict(inputs, progress, cancel))


def _validate(name: str, obj: Any) -> Predictor:
    if not isinstance(obj, Predictor):
        raise ModelError(f"entry point {name!r} does not provide name/title/inputs/outputs/predict")
    try:
        input_specs(obj)
    except InputError as e:
        raise ModelError(f"predictor {name!r} declares an unknown input kind ({e})") from None
    bad = [k for k in obj.outputs if k not in OUTPUT_KINDS]
    bad += [repr(s) for s in settings_of(obj) if not isinstance(s, Setting)]
    if bad:
        raise ModelError(f"predictor {name!r} declares unknown kinds: {', '.join(bad)}")
    return obj


def discover(group: str = ENTRY_POINT_GROUP) -> Registry:
    """Load every predictor registered under ``group``."""
    reg = Registry()
    for ep in metadata.entry_points(group=group):
        try:
            obj = ep.load()
            inst = obj() if isinstance(obj, type) or not isinstance(obj, Predictor) else obj
            reg.predictors[ep.name] = _validate(ep.name, inst)
        except Exception as e:  # a broken plugin must not break the app
            reg.errors[ep.name] = f"{type(e).__name__}: {e}"
            log.warning("predictor %s failed to load: %s", ep.name, e)
    return reg


def predict_to_folder(name: str, inputs: Mapping[str, Any], folder: str | Path, progress: Any = None,
                      registry: Registry | None = None, settings: Mapping[str, Any] | None = None
                      ) -> tuple[dict[str, Any], dict[str, Any]]:
    """Run predictor ``name`` on ``inputs`` with ``settings`` and write its outputs to
    ``folder`` (what ``intus predict`` and ``intus batch --steps predict:NAME`` do); returns
    (result, files written). ``progress``: a ``callback(fraction, message)`` or None."""
    registry = registry or discover()
    predictor = registry.get(name)
    result = registry.job(name, inputs, settings).run(progress)
    return result, export_prediction(predictor, result, folder)
