"""The predictor registry finds predictors through real entry points."""
import sys
import textwrap

import pytest

from intus.engine.errors import ModelError
from intus.engine.predictors import ENTRY_POINT_GROUP, discover


@pytest.fixture
def third_party(tmp_path, monkeypatch):
    """An installed-looking third-party distribution declaring two entry points."""
    (tmp_path / "thirdparty_pred.py").write_text(textwrap.dedent('''
        class Thickness:
            name = "thickness"
            title = "Mean skin-fold thickness"
            inputs = ("mri",)
            outputs = ("label_map",)

            def predict(self, inputs, progress, cancel):
                progress(0.5, "thinking")
                cancel.raise_if_cancelled()
                return {"label_map": inputs["mri"] * 2}

        class Broken:
            name = "broken"
    '''))
    dist = tmp_path / "thirdparty_pred-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: thirdparty-pred\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(
        f"[{ENTRY_POINT_GROUP}]\nthickness = thirdparty_pred:Thickness\nbroken = thirdparty_pred:Broken\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    yield
    sys.modules.pop("thirdparty_pred", None)


def test_discover_loads_entry_points_and_keeps_broken_ones_apart(third_party):
    reg = discover()
    assert "thickness" in reg.names()
    assert "broken" in reg.errors and "broken" not in reg.names()
    pred = reg.get("thickness")
    assert pred.inputs == ("mri",) and pred.outputs == ("label_map",)
    seen = []
    out = reg.job("thickness", {"mri": 21}).run(lambda f, m: seen.append((f, m)))
    assert out == {"label_map": 42} and seen == [(0.5, "thinking")]


def test_missing_inputs_and_unknown_names_are_model_errors(third_party):
    reg = discover()
    with pytest.raises(ModelError, match="needs mri"):
        reg.job("thickness", {})
    with pytest.raises(ModelError, match="no predictor named 'nope'"):
        reg.get("nope")


def test_declared_inputs_and_settings_are_checked_and_passed(tmp_path):
    """A predictor's typed inputs and settings: defaults filled in, values checked (ranges,
    choices, files), the predictor's own check run before any job, the settings handed to
    ``predict(inputs, settings, progress, cancel)``; the older 3-argument predict still works."""
    from intus.engine.errors import InputError
    from intus.engine.predictors import (BoolSetting, ChoiceSetting, FileSetting, Input, NumberSetting, Registry,
                                         _validate, input_specs)

    def needs_header(path):
        if not path.read_text().startswith("ok"):
            raise ValueError("no 'ok' header")
        return "old format" if "old" in path.read_text() else None

    class Scaled:
        name, title = "scaled", "Scaled"
        inputs = ("mri", Input("body", "fitted_body", optional=True))
        outputs = ("label_map",)
        settings = (NumberSetting("factor", "Factor", default=2.0, minimum=1.0, maximum=10.0),
                    ChoiceSetting("mode", "Mode", default="a", choices=(("a", "A"), ("b", "B"))),
                    BoolSetting("negate", "Negate"),
                    FileSetting("table", "Table file", validator=needs_header))

        def check_settings(self, settings):
            if settings["mode"] == "b" and settings["table"] is None:
                raise InputError("mode B needs a table file")

        def predict(self, inputs, settings, progress, cancel):
            v = inputs["mri"] * settings["factor"]
            return {"label_map": -v if settings["negate"] else v, "settings": settings}

    class Old:
        name, title, inputs, outputs = "old", "Old", ("dxa",), ("label_map",)

        def predict(self, inputs, progress, cancel):
            return {"label_map": inputs["dxa"] + 1}

    reg = Registry(predictors={"scaled": _validate("scaled", Scaled()), "old": _validate("old", Old())})
    specs = input_specs(reg.get("scaled"))
    assert [(i.key, i.kind, i.optional) for i in specs] == [("mri", "mri", False), ("body", "body_fit", True)]
    out = reg.job("scaled", {"mri": 3}).run()
    assert out["label_map"] == 6.0 and out["settings"] == {"factor": 2.0, "mode": "a", "negate": False, "table": None}
    assert reg.job("scaled", {"mri": 3}, {"factor": "4", "negate": "true"}).run()["label_map"] == -12.0
    with pytest.raises(InputError, match="outside 1.0..10.0"):
        reg.job("scaled", {"mri": 3}, {"factor": 20})
    with pytest.raises(InputError, match="'c' is not one of"):
        reg.job("scaled", {"mri": 3}, {"mode": "c"})
    with pytest.raises(InputError, match="no setting.*colour"):
        reg.job("scaled", {"mri": 3}, {"colour": "red"})
    with pytest.raises(InputError, match="mode B needs"):
        reg.job("scaled", {"mri": 3}, {"mode": "b"})
    table = next(s for s in Scaled.settings if s.key == "table")
    bad, good, old = tmp_path / "bad.txt", tmp_path / "good.txt", tmp_path / "old.txt"
    bad.write_text("nope")
    good.write_text("ok\n")
    old.write_text("ok old\n")
    with pytest.raises(InputError) as e:
        table.validate(bad)
    assert str(bad) in str(e.value) and "no 'ok' header" in str(e.value)
    with pytest.raises(InputError, match="not found"):
        table.validate(tmp_path / "absent.txt")
    assert table.validate(good) is None and table.validate(old) == "old format"
    assert reg.job("scaled", {"mri": 1}, {"table": str(good), "mode": "b"}).run()["settings"]["table"] == good
    good.unlink()
    with pytest.raises(InputError, match="missing") as e:
        reg.job("scaled", {"mri": 1}, {"table": str(good)})
    assert str(good) in str(e.value)
    assert reg.job("old", {"dxa": 1}).run() == {"label_map": 2}  # the older signature


def test_unknown_input_kinds_and_settings_are_refused_at_load():
    from intus.engine.predictors import _validate

    class BadKind:
        name, title, inputs, outputs = "bad", "Bad", ("xray",), ("meshes",)

        def predict(self, inputs, settings, progress, cancel):
            return {}

    class BadSetting(BadKind):
        inputs, settings = ("mri",), ({"key": "x"},)

    with pytest.raises(ModelError, match="xray"):
        _validate("bad", BadKind())
    with pytest.raises(ModelError, match="unknown kinds"):
        _validate("bad", BadSetting())
