import importlib.metadata
import json
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from intus.engine.segmentation.provenance import jsonable, make_provenance, software_version


@dataclass
class P:
    a: float = 1.0
    b: tuple = (1, 2)


def test_jsonable_converts_numpy_paths_dataclasses():
    v = jsonable({"x": np.float32(1.5), "y": np.arange(3), "p": Path("/a/b"), "d": P(), 3: (np.int64(4),),
                  "nan": float("nan")})
    assert v == {"x": 1.5, "y": [0, 1, 2], "p": "/a/b", "d": {"a": 1.0, "b": [1, 2]}, "3": [4], "nan": None}
    json.dumps(v)


def test_make_provenance_fields():
    before = datetime.now(timezone.utc).replace(microsecond=0)
    p = make_provenance("m", P(), measured={"t": np.float64(2.0)}, warnings=["w"], input="img")
    assert p["method"] == "m" and p["parameters"] == {"a": 1.0, "b": [1, 2]}
    assert p["measured"] == {"t": 2.0} and p["warnings"] == ["w"] and p["input"] == "img"
    assert p["version"] == importlib.metadata.version("intus") == software_version()
    t = datetime.fromisoformat(p["time"])
    assert before <= t <= datetime.now(timezone.utc)
    json.dumps(p)
