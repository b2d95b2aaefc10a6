"""The editable weights and options of each body fit, for the fit panel's form (Qt-free).

:func:`weight_specs` lists, for a fit kind, every name :func:`engine.fitting.run.known_weights`
accepts that a form can edit: the fields of the kind's options dataclass (numbers and flags,
with their defaults) and the per-kind settings (sex, height, table side, mesh units...).
Listing them imports the fit modules (and torch): call it in a job.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

#: per-kind settings offered in the form: name -> (type, default, choices, tooltip). A
#: default of ``None`` means "not passed" (the fit decides: the scan's sex, its height...).
_SETTINGS: dict[str, dict[str, tuple[str, Any, tuple, str]]] = {
    "dxa": {
        "sex": ("choice", None, (None, "F", "M"), "sex of the body model (default: the scan's)"),
        "height_m": ("optional_float", None, (), "stature in metres (default: the scan's)"),
        "use_study_masks": ("bool", True, (), "fit the study's DXA skin mask when it has one"),
    },
    "mri": {
        "sex": ("choice", None, (None, "F", "M"), "sex of the body model (default: the DICOM header's)"),
        "table_normal": ("choice", (0.0, -1.0, 0.0), ((0.0, -1.0, 0.0), (0.0, 1.0, 0.0)),
                         "the table side: supine (table under the back, normal anterior) or prone"),
        "use_study_masks": ("bool", True, (), "use the study's tissue label map as the body mask"),
        "smoothing_mm": ("float", 2.0, (), "smoothing (mm) before the body threshold"),
        "threshold": ("optional_float", None, (), "body threshold (default: multi-Otsu)"),
    },
    "mesh": {
        "sex": ("choice", None, (None, "F", "M"), "sex of the body model"),
        "free_form": ("bool", True, (), "finish with a free-form (vertex offset) stage"),
        "units": ("choice", "auto", ("auto", "mm", "cm", "m"), "units of the mesh coordinates"),
        "frame": ("choice", "lps", ("lps", "y-up"), "axes of the mesh: LPS or +Y up / +Z front"),
        "start_pose": ("choice", "auto", ("auto", "rest", "lying"), "pose the registration starts from"),
    },
}
#: how choices are shown
CHOICE_TEXT = {None: "(from the data)", "F": "female", "M": "male", (0.0, -1.0, 0.0): "supine",
               (0.0, 1.0, 0.0): "prone"}


@dataclass(frozen=True)
class WeightSpec:
    """One form field: ``name`` (a :func:`known_weights` name), ``type`` (``"int"``,
    ``"float"``, ``"optional_float"``, ``"bool"`` or ``"choice"``), ``default``, ``choices``
    (for ``"choice"``) and a ``tip``."""

    name: str
    type: str
    default: Any
    choices: tuple = ()
    tip: str = ""

    def parse(self, text: str) -> Any:
        """The value of a text field (``int``/``float``/``optional_float``); ``ValueError``
        with a message naming the field when it is not a number."""
        t = text.strip()
        if self.type == "optional_float" and not t:
            return None
        try:
            if self.type == "int":
                f = float(t)
                if not f.is_integer():
                    raise ValueError
                return int(f)
            return float(t)
        except ValueError:
            kind = "a whole number" if self.type == "int" else "a number"
            raise ValueError(f"{self.name} must be {kind}, not {text!r}") from None

    def text(self, value: Any) -> str:
        """How a text field shows ``value``."""
        return "" if value is None else repr(value) if self.type in ("int", "float", "optional_float") else str(value)


def options_class(kind: str) -> type:
    from intus.engine.fitting.run import options_class as cls

    return cls(kind)


def weight_specs(kind: str) -> list[WeightSpec]:
    """The editable weights and options of fit ``kind`` (``"dxa"``, ``"mri"``, ``"mesh"``) in
    the order of :func:`engine.fitting.run.known_weights`; names it lists that a form cannot
    edit (e.g. DXA ``landmarks``) are left out."""
    from intus.engine.fitting.run import known_weights

    names = known_weights(kind)
    fields = {f.name: f for f in dataclasses.fields(options_class(kind))}
    out: list[WeightSpec] = []
    for name in names:
        if name in fields:
            d = fields[name].default
            optional = "None" in str(fields[name].type)
            if isinstance(d, bool):
                out.append(WeightSpec(name, "bool", d))
            elif isinstance(d, int):
                out.append(WeightSpec(name, "int", d))
            elif isinstance(d, float):
                out.append(WeightSpec(name, "optional_float" if optional else "float", d,
                                      tip="blank: none" if optional else ""))
            elif d is None:
                out.append(WeightSpec(name, "optional_float", None, tip="blank: none"))
        elif name in _SETTINGS.get(kind, {}):
            t, d, choices, tip = _SETTINGS[kind][name]
            out.append(WeightSpec(name, t, d, choices, tip))
    return out


def all_weight_specs() -> dict[str, list[WeightSpec]]:
    """:func:`weight_specs` of every kind (one job loads them all)."""
    return {k: weight_specs(k) for k in ("dxa", "mri", "mesh")}


def changed(specs: list[WeightSpec], values: dict[str, Any]) -> dict[str, Any]:
    """The values that differ from their defaults (what a fit is called with)."""
    by_name = {s.name: s for s in specs}
    return {k: v for k, v in values.items() if k in by_name and v != by_name[k].default}
