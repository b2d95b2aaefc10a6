"""Long fuzzing runs of every Intus reader (DICOM, NIfTI, NRRD / .seg.nrrd, DICOM-SEG,
PLY / OBJ / STL, study manifests) with the seeded mutation corpus of
``tests/engine/io/fuzzing.py``.

Each case runs in this process under a wall-time cap, with ``INTUS_MAX_IMAGE_BYTES`` set to
``--image-cap``; a case passes when it ends in a valid object or an ``IntusError``.
Writes ``benchmarks/results/fuzz.json`` (date, machine, command, counts per family and
outcome, the failures with their errors, the slowest cases) and saves each failing case
under ``--keep`` to reproduce it.

    python benchmarks/fuzz.py --cases 20000 --seed 1
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def _fuzzing():
    path = ROOT / "tests" / "engine" / "io" / "fuzzing.py"
    spec = importlib.util.spec_from_file_location("intus_test_fuzzing", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["intus_test_fuzzing"] = mod
    spec.loader.exec_module(mod)
    return mod


#: share of the cases per family (as in the suite's corpus)
SHARES = {"dicom": 0.34, "nifti": 0.22, "nrrd": 0.12, "seg": 0.10, "mesh": 0.12, "study": 0.10}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=10000, help="number of mutated cases")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-cap", type=float, default=10.0, help="seconds per case")
    ap.add_argument("--memory-cap-mb", type=float, default=512, help="peak traced MB per case")
    ap.add_argument("--image-cap-mb", type=float, default=64, help="INTUS_MAX_IMAGE_BYTES in MB")
    ap.add_argument("--budget", type=float, default=3600.0, help="seconds for the whole run")
    ap.add_argument("--families", default=",".join(SHARES), help="comma-separated families")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "fuzz.json"))
    ap.add_argument("--keep", default="", help="folder to save failing cases in")
    args = ap.parse_args(argv)
    fz = _fuzzing()
    families = [f for f in args.families.split(",") if f]
    total = sum(SHARES[f] for f in families)
    counts = {f: int(round(args.cases * SHARES[f] / total)) for f in families}
    with tempfile.TemporaryDirectory(prefix="intus-fuzz-") as tmp:
        t0 = time.perf_counter()
        seeds = fz.build_seeds(Path(tmp) / "seeds")
        cases = fz.make_cases(seeds, counts, seed=args.seed)
        rep = fz.run_cases(cases, Path(tmp) / "case", time_cap=args.time_cap,
                           memory_cap=int(args.memory_cap_mb * 2**20), budget=args.budget,
                           image_cap=int(args.image_cap_mb * 2**20))
        wall = time.perf_counter() - t0
        failures = rep.failures()
        if args.keep and failures:
            keep = Path(args.keep)
            keep.mkdir(parents=True, exist_ok=True)
            by_name = {c.name: c for c in cases}
            for o in failures:
                case = by_name[o.case]
                folder = keep / o.case.replace("/", "__").replace("#", "_")
                for rel, data in case.files.items():
                    (folder / rel).parent.mkdir(parents=True, exist_ok=True)
                    (folder / rel).write_bytes(data)
    result = {
        "benchmark": "fuzz",
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "cpus": os.cpu_count(), "python": platform.python_version()},
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "seed": args.seed,
        "cases_planned": len(cases),
        "cases_run": len(rep.outcomes),
        "seeds": {f: len(v) for f, v in seeds.items()},
        "counts": rep.counts(),
        "failures": [{"case": o.case, "outcome": o.outcome, "error": o.error,
                      "seconds": round(o.seconds, 3)} for o in failures],
        "slowest": [{"case": o.case, "outcome": o.outcome, "seconds": round(o.seconds, 3)}
                    for o in rep.slowest(15)],
        "max_case_peak_traced_mb": round(max((o.peak_bytes for o in rep.outcomes), default=0) / 2**20, 1),
        "rss_growth_mb": round(rep.rss_growth_bytes / 2**20, 1),
        "seconds": round(wall, 1),
        "caps": {"time_s": args.time_cap, "memory_mb": args.memory_cap_mb,
                 "image_mb": args.image_cap_mb},
    }
    out = Path(args.out)
    from _results import write_result  # the date, machine and command of every benchmark's JSON

    write_result(out.stem, {k: v for k, v in result.items() if k not in ("benchmark", "date", "machine", "command")},
                 settings=vars(args), folder=out.parent)
    print(json.dumps({k: result[k] for k in ("cases_run", "counts", "seconds", "rss_growth_mb",
                                              "max_case_peak_traced_mb")}, indent=1))
    print(f"{len(failures)} failure(s); written {out}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
