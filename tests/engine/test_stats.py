"""Label statistics: counts, volumes, areas, body share, intensity mean/SD, CSV."""
from __future__ import annotations

import csv
import io

import numpy as np
import pytest

from intus.engine.dxa import coronal_geometry
from intus.engine.errors import InputError
from intus.engine.geometry import Geometry
from intus.engine.image import Image
from intus.engine.labels import LabelMap, LabelTable
from intus.engine.stats import label_stats, to_csv, to_dicts


def _volume():
    rng = np.random.default_rng(1)
    g = Geometry(origin=(5, 6, 7), spacing=(0.5, 0.8, 2.0))
    a = rng.choice([0, 1, 2, 3, 5], size=(30, 20, 10), p=[0.4, 0.1, 0.2, 0.2, 0.1]).astype(np.uint8)
    img = Image(rng.normal(100, 15, a.shape) + a * 50.0, g)
    return LabelMap(a, g, LabelTable.named("tissues")), img


def test_volume_stats_against_direct_computation():
    lm, img = _volume()
    rows = label_stats(lm, img, non_body=[5], total=True)
    a, x = lm.array, img.array
    voxel_ml = 0.5 * 0.8 * 2.0 / 1000.0
    body = np.isin(a, [1, 2, 3, 4])
    by_value = {r.value: r for r in rows}
    assert [r.value for r in rows] == [1, 2, 3, 5, None]  # empty IMVAT (4) left out
    for v in (1, 2, 3, 5):
        m = a == v
        r = by_value[v]
        assert r.voxels == m.sum()
        assert r.volume_ml == pytest.approx(m.sum() * voxel_ml)
        assert r.area_cm2 is None
        assert r.mean == pytest.approx(x[m].mean(), rel=1e-12)
        assert r.sd == pytest.approx(x[m].std(), rel=1e-10)
        if v != 5:
            assert r.percent_body == pytest.approx(100.0 * m.sum() / body.sum())
    assert by_value[5].percent_body is None  # not part of the body
    tot = rows[-1]
    assert tot.name.startswith("Body") and tot.voxels == body.sum()
    assert tot.mean == pytest.approx(x[body].mean(), rel=1e-12)
    assert tot.sd == pytest.approx(x[body].std(), rel=1e-10)
    assert tot.volume_ml == pytest.approx(body.sum() * voxel_ml)
    assert by_value[2].name == "LT"
    with_empty = label_stats(lm, include_empty=True)
    assert [r.value for r in with_empty] == [1, 2, 3, 4, 5]
    assert with_empty[3].voxels == 0 and with_empty[3].mean is None


def test_dxa_areas_and_csv():
    g = coronal_geometry((1.2, 0.9))
    a = np.zeros((1, 40, 30), np.uint8)
    a[0, 2:38, 3:27] = 1
    a[0, 10:30, 10:20] = 2
    rows = label_stats(LabelMap(a, g, LabelTable.named("dxa")), total=True)
    px_cm2 = 1.2 * 0.9 / 100.0
    assert rows[0].area_cm2 == pytest.approx((a == 1).sum() * px_cm2)
    assert rows[1].area_cm2 == pytest.approx(200 * px_cm2)
    assert rows[0].volume_ml is None
    assert rows[2].area_cm2 == pytest.approx((a > 0).sum() * px_cm2)  # the skin mask M_S
    text = to_csv(rows)
    parsed = list(csv.DictReader(io.StringIO(text)))
    assert [p["name"] for p in parsed] == ["Body", "Bone", "Body (all labels)"]
    assert float(parsed[1]["area_cm2"]) == pytest.approx(200 * px_cm2, abs=1e-4)
    assert parsed[0]["mean"] == "" and parsed[2]["value"] == ""
    assert to_dicts(rows)[1]["voxels"] == 200


def test_stats_errors():
    lm, img = _volume()
    with pytest.raises(InputError, match="shape"):
        label_stats(lm, np.zeros((3, 3, 3)))
    with pytest.raises(InputError, match="grid"):
        label_stats(lm, Image(img.array, Geometry(origin=(0, 0, 0), spacing=(1, 1, 1))))
    with pytest.raises(InputError):
        label_stats(lm, values=[0])
