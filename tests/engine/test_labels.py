import numpy as np
import pytest

from intus.engine.errors import InputError
from intus.engine.geometry import Geometry
from intus.engine.labels import Label, LabelMap, LabelTable


def test_shipped_tables():
    t = LabelTable.named("tissues")
    assert [l.name for l in t] == ["BT", "LT", "SAT", "IMVAT", "Skin"]
    lut = t.lut()
    assert lut.shape == (256, 3) and tuple(lut[t.by_name("SAT").value]) == t.by_name("sat").color
    d = LabelTable.named("dxa")
    assert d.by_value(2).name == "Bone" and d.by_value(7) is None
    assert LabelTable.from_list(t.to_list()) == t


def test_table_rejects_repeated_or_bad_values():
    with pytest.raises(InputError):
        LabelTable([Label(1, "a", (0, 0, 0)), Label(1, "b", (0, 0, 0))])
    with pytest.raises(InputError):
        LabelTable([Label(0, "background", (0, 0, 0))])


def test_default_table_covers_present_values():
    t = LabelTable.default_for(np.array([0, 3, 3, 9]))
    assert [l.value for l in t] == [3, 9]


def test_label_map_casts_and_validates():
    lm = LabelMap(np.array([[0, 1], [2, 3]], dtype=np.int32), Geometry(), LabelTable.named("tissues"))
    assert lm.array.dtype == np.uint8 and lm.shape == (1, 2, 2)
    with pytest.raises(InputError):
        LabelMap(np.array([[0, 300]]), Geometry(), LabelTable())
    with pytest.raises(InputError):
        LabelMap(np.array([[0.5]]), Geometry(), LabelTable())


def test_bad_table_file_names_the_file(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    with pytest.raises(InputError, match="bad.json"):
        LabelTable.load(p)
