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
