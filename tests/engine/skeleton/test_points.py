"""Named points (joint centres, landmarks) as JSON / CSV (engine/skeleton/export.py)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from intus.engine.errors import InputError
from intus.engine.skeleton.export import read_points, write_points


def test_points_round_trip_through_json_and_csv(tmp_path):
    rng = np.random.default_rng(3)
    pts = {f"joint_{i}": rng.normal(0, 300, 3) for i in range(12)}
    for ext in ("json", "csv"):
        p = write_points(pts, tmp_path / f"p.{ext}", {"point": "joint centres"})
        got = read_points(p)
        assert list(got) == list(pts)
        for k, v in pts.items():
            np.testing.assert_allclose(got[k], v, atol=5e-4)  # 3 decimals of a mm
    doc = json.loads((tmp_path / "p.json").read_text())
    assert doc["frame"] == "LPS mm" and doc["point"] == "joint centres"
    assert (tmp_path / "p.csv").read_text().splitlines()[0] == "name,x_mm,y_mm,z_mm"


def test_bad_points_and_formats_are_input_errors(tmp_path):
    with pytest.raises(InputError, match=r"\.json or \.csv"):
        write_points({"a": [0, 0, 0]}, tmp_path / "p.txt")
    with pytest.raises(InputError, match="three finite"):
        write_points({"a": [0, np.nan, 0]}, tmp_path / "p.csv")
    with pytest.raises(InputError, match="three finite"):
        write_points({"a": [0, 1]}, tmp_path / "p.json")
    assert not list(tmp_path.iterdir())
