"""benchmarks/_results.py: every benchmark's JSON has date, machine, command, settings and
strict-JSON numbers (loaded by file path: benchmarks/ is not a package)."""
import importlib.util
import json
import math
from datetime import datetime
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def _module():
    spec = importlib.util.spec_from_file_location("bench_results", ROOT / "benchmarks" / "_results.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_write_result_records_the_run_and_writes_strict_json(tmp_path):
    r = _module()
    path = r.write_result("demo", {"seconds": np.float64(1.5), "dice": {"BT": math.nan, "LT": 0.9},
                                   "shape": (3, 4), "n": np.int64(7)},
                          command=["python", "benchmarks/x.py", "--repeat", "1"], settings={"repeat": 1},
                          folder=tmp_path)
    assert path == tmp_path / "demo.json"
    doc = json.loads(path.read_text(), parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    assert doc["name"] == "demo" and doc["command"][-2:] == ["--repeat", "1"] and doc["settings"] == {"repeat": 1}
    assert datetime.fromisoformat(doc["date"]).utcoffset().total_seconds() == 0
    assert doc["numbers"] == {"seconds": 1.5, "dice": {"BT": None, "LT": 0.9}, "shape": [3, 4], "n": 7}
    m = doc["machine"]
    assert m["cores"] >= 1 and m["cpu"] and m["python"].count(".") == 2 and m["numpy"] == np.__version__
    assert "torch" in m and "torch_threads" in m and "platform" in m


def test_scalars_keeps_only_plain_values():
    r = _module()
    assert r.scalars({"iou": np.float32(0.5), "flagged": False, "energy": {"a": 1}, "v": np.zeros(3), "k": "dxa"}) \
        == {"iou": 0.5, "flagged": False, "k": "dxa"}


def test_every_benchmark_writes_its_figures_through_write_result():
    missing = [p.name for p in sorted((ROOT / "benchmarks").glob("[!_]*.py"))
               if "write_result(" not in p.read_text()]
    assert not missing, f"benchmarks not writing benchmarks/results/NAME.json via write_result: {missing}"
