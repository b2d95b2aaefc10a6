"""Benchmark: load a 512x512x300 int16 DICOM series.

Times, in the same run and on a warm file cache (best of ``--repeat`` rounds, methods
alternating within each round):

* Intus ``engine.io.dicom.scan`` + ``load``;
* plain sequential pydicom (``dcmread`` + ``pixel_array`` per file, sorted, stacked);
* SimpleITK ``ImageSeriesReader`` (GDCM: series file names + ``Execute``);
* the raw floor: each header parsed by pydicom without pixel data
  (``stop_before_pixels``) + the raw pixel bytes read.

Prints seconds and the ratios Intus / SimpleITK (target <= 0.5) and Intus / raw floor
(target <= 2). The series is generated once and cached under ``--dir``.

    python benchmarks/dicom_load.py --dir /tmp/intus-dicom-bench
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from intus.engine.geometry import Geometry  # noqa: E402
from intus.engine.image import Image  # noqa: E402
from intus.engine.io import dicom  # noqa: E402
from intus.engine.io.dicom_write import write_series  # noqa: E402

from _results import write_result  # noqa: E402


def make_series(folder: Path, shape: tuple[int, int, int]) -> list[Path]:
    """A CT-like int16 series (an ellipsoid body with noise), written once."""
    stamp = folder / "SERIES_OK"
    if stamp.exists() and stamp.read_text() == repr(shape):
        return sorted(folder.glob("*.dcm"))
    folder.mkdir(parents=True, exist_ok=True)
    for p in folder.glob("*.dcm"):
        p.unlink()
    nz, ny, nx = shape
    rng = np.random.default_rng(0)
    z, y, x = np.ogrid[-1:1:nz * 1j, -1:1:ny * 1j, -1:1:nx * 1j]
    body = (x / 0.8) ** 2 + (y / 0.6) ** 2 + (z / 1.1) ** 2 < 1
    arr = np.where(body, 40, -1000).astype(np.int16)
    arr += rng.integers(-20, 21, size=shape, dtype=np.int16)
    g = Geometry(origin=(-179.65, -179.65, -300.0), spacing=(0.7, 0.7, 2.0))
    paths = write_series(Image(arr, g), folder, description="benchmark CT", modality="CT")
    stamp.write_text(repr(shape))
    return paths


def run_intus(folder: Path) -> np.ndarray:
    return dicom.load(dicom.scan(folder)).array


def run_pydicom(files: list[Path]) -> np.ndarray:
    import pydicom

    slices = []
    for p in files:
        ds = pydicom.dcmread(p)
        slices.append((float(ds.ImagePositionPatient[2]), ds.pixel_array))
    slices.sort(key=lambda s: s[0])
    return np.stack([s[1] for s in slices])


def run_sitk(folder: Path):
    """The SimpleITK image (its buffer is the volume; a numpy view costs nothing)."""
    import SimpleITK as sitk

    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(reader.GetGDCMSeriesFileNames(str(folder)))
    return reader.Execute()


def run_raw_floor(files: list[Path]) -> int:
    import pydicom

    total = 0
    for p in files:
        with open(p, "rb") as fp:
            pydicom.dcmread(fp, stop_before_pixels=True)
            total += len(fp.read())
    return total


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dir", type=Path, default=Path("/tmp/intus-dicom-bench"),
                    help="folder caching the generated series")
    ap.add_argument("--slices", type=int, default=300)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)

    shape = (args.slices, args.size, args.size)
    files = make_series(args.dir, shape)
    for p in files:  # warm the file cache: every method reads from memory
        p.read_bytes()

    try:
        import SimpleITK  # noqa: F401
        have_sitk = True
    except ImportError:
        have_sitk = False

    methods = {
        "intus": lambda: run_intus(args.dir),
        "pydicom": lambda: run_pydicom(files),
        "raw_floor": lambda: run_raw_floor(files),
    }
    if have_sitk:
        methods["simpleitk"] = lambda: run_sitk(args.dir)
    times: dict[str, list[float]] = {k: [] for k in methods}
    ref = run_intus(args.dir)  # also warms imports and the allocator
    for name in ("pydicom", "simpleitk"):
        if name in methods:
            other = methods[name]()
            if name == "simpleitk":
                import SimpleITK as sitk

                same = np.array_equal(sitk.GetArrayViewFromImage(other), ref)
            else:
                same = np.array_equal(other, ref)
            if not same:
                print(f"warning: {name} gives a different volume", file=sys.stderr)
            del other
    del ref
    names = list(methods)
    for r in range(args.repeat):
        for name in names[r % len(names):] + names[: r % len(names)]:
            t0 = time.perf_counter()
            out = methods[name]()
            times[name].append(time.perf_counter() - t0)
            del out

    best = {k: min(v) for k, v in times.items()}
    result = {"shape": list(shape), "files": len(files), "repeat": args.repeat,
              "seconds_best": best,
              "seconds_median": {k: statistics.median(v) for k, v in times.items()},
              "intus_over_raw_floor": best["intus"] / best["raw_floor"]}
    if have_sitk:
        result["intus_over_simpleitk"] = best["intus"] / best["simpleitk"]
    write_result("dicom_load", result, settings=vars(args))
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"series {shape[2]}x{shape[1]}x{shape[0]} int16, {len(files)} files, warm cache, "
          f"best of {args.repeat}")
    for k in names:
        print(f"  {k:<10} {best[k]:7.3f} s   (median {result['seconds_median'][k]:.3f} s)")
    if have_sitk:
        print(f"  Intus / SimpleITK  = {result['intus_over_simpleitk']:.2f}  (target <= 0.5)")
    print(f"  Intus / raw floor  = {result['intus_over_raw_floor']:.2f}  (target <= 2)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
