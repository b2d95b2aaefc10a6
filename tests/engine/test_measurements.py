"""Measurements (engine/measurements.py): values in mm and degrees, the undo history, the study
manifest round trip and its typed errors, CSV / JSON export read back."""
from __future__ import annotations

import json

import numpy as np
import pytest

from intus.engine.errors import InputError
from intus.engine.measurements import Measurement, Measurements, angle_deg, distance_mm
from intus.engine.skeleton.export import read_points
from intus.engine.study import Study


def test_values_in_mm_and_degrees():
    rng = np.random.default_rng(3)
    for _ in range(20):
        a, v = rng.normal(0, 50, 3), rng.normal(0, 50, 3)
        u = rng.normal(0, 1, 3)
        w = np.cross(u, rng.normal(0, 1, 3))  # perpendicular to u
        assert distance_mm(a, a + 7.5 * u / np.linalg.norm(u)) == pytest.approx(7.5)
        assert angle_deg(v + u, v, v + 3 * w) == pytest.approx(90.0)
        assert angle_deg(v + u, v, v + 2 * u) == pytest.approx(0.0, abs=1e-5)
        assert angle_deg(v + u, v, v - u) == pytest.approx(180.0)
    assert np.isnan(angle_deg([1, 0, 0], [1, 0, 0], [0, 1, 0]))
    m = Measurement("angle", "knee", [[10, 0, 0], [0, 0, 0], [10, 10, 0]])
    assert m.value == pytest.approx(45.0) and m.text() == "45.0°" and m.unit == "deg"


def test_bad_measurements_are_refused():
    with pytest.raises(InputError, match="2 point"):
        Measurement("distance", "d", [[0, 0, 0]])
    with pytest.raises(InputError, match="finite"):
        Measurement("point", "p", [[0, np.nan, 0]])
    with pytest.raises(InputError, match="kind"):
        Measurement("area", "a", [[0, 0, 0]])
    with pytest.raises(InputError, match="space"):
        Measurement("point", "p", [[0, 0, 0]], space="mri")


def test_undo_redo_of_add_move_rename_delete():
    ms = Measurements()
    seen = []
    ms.listeners.append(seen.append)
    d = ms.create("distance", [[0, 0, 0], [3, 4, 0]])
    p = ms.create("point", [[1, 2, 3]], space="dxa")
    assert [m.name for m in ms] == ["Distance 1", "F-1"] and ms.new_name("point") == "F-2"
    for step in range(5):  # a drag: many moves, one undo step
        ms.set_points(d, [[0, 0, 0], [3, 4, step + 1.0]])
    ms.set_points(d, [[0, 0, 0], [6, 8, 0]], undo_from=[[0, 0, 0], [3, 4, 0]])
    ms.rename(p, "nasion")
    ms.remove(d)
    assert [m.name for m in ms] == ["nasion"]
    ms.undo()  # delete
    assert ms.items == [d, p] and d.value == pytest.approx(10.0)
    ms.undo()  # rename
    assert p.name == "F-1"
    ms.undo()  # the whole drag
    assert d.value == pytest.approx(5.0)
    ms.undo()
    ms.undo()
    assert len(ms) == 0 and not ms.can_undo and not ms.undo()
    for _ in range(5):
        ms.redo()
    assert [m.name for m in ms] == ["nasion"] and not ms.can_redo
    ms.undo()
    ms.create("angle", [[1, 0, 0], [0, 0, 0], [0, 1, 0]])  # a new change drops the redo history
    assert not ms.can_redo
    assert len(seen) > 10 and seen[-1].kind == "angle"


def test_saved_with_the_study_and_exported(tmp_path):
    st = Study(name="s")
    ms = Measurements(st.measurements)
    ms.create("distance", [[0, 0, 0], [0, 30, 40]])
    ms.create("angle", [[1, 0, 0], [0, 0, 0], [0, 1, 0]], space="dxa")
    ms.create("point", [[-12.25, 40.5, 101.125]], name="L4, top")  # a comma in the name
    st.save(tmp_path / "st")
    back = Study.load(tmp_path / "st")
    assert [(m.kind, m.name, m.space) for m in back.measurements] == [
        (m.kind, m.name, m.space) for m in st.measurements]
    for a, b in zip(back.measurements, st.measurements):
        assert np.allclose(a.points, b.points) and a.value == pytest.approx(b.value, nan_ok=True)
    for suffix in (".csv", ".json"):
        pts = read_points(ms.export(tmp_path / f"m{suffix}"))
        assert list(pts) == ["Distance 1/1", "Distance 1/2", "Angle 1/1", "Angle 1/vertex", "Angle 1/2", "L4, top"]
        assert np.allclose(pts["L4, top"], [-12.25, 40.5, 101.125])
    doc = json.loads((tmp_path / "m.json").read_text())
    assert doc["frame"] == "LPS mm" and doc["measurements"][0]["value"] == pytest.approx(50.0)
    with pytest.raises(InputError, match="no measurements"):
        Measurements().export(tmp_path / "none.csv")


def test_a_damaged_manifest_list_is_a_typed_error(tmp_path):
    st = Study(name="s")
    st.measurements.append(Measurement("point", "p", [[0, 0, 0]]))
    st.save(tmp_path / "st")
    man = tmp_path / "st" / "study.json"
    doc = json.loads(man.read_text())
    doc["measurements"][0]["points_lps_mm"] = [[0, "x", 0]]
    man.write_text(json.dumps(doc))
    with pytest.raises(InputError, match="study manifest"):
        Study.load(tmp_path / "st")
    doc["measurements"] = {"not": "a list"}
    man.write_text(json.dumps(doc))
    with pytest.raises(InputError, match="must be a list"):
        Study.load(tmp_path / "st")
