"""Seeded mutation fuzzing of every reader: 2,050 hostile variants of small valid files
(written here by Intus's own writers, plus small files of pydicom's and nibabel's test data)
through the DICOM, NIfTI, NRRD / .seg.nrrd, DICOM-SEG, PLY / OBJ / STL and study-manifest
readers. Every case must end in a valid object or an :class:`IntusError`, within a
per-case wall-time cap, with a bounded peak allocation. ``benchmarks/fuzz.py`` runs the
same machinery for long runs."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest


def _fuzzing():
    """tests/engine/io/fuzzing.py, loaded by path (test folders are not packages)."""
    name = "intus_test_fuzzing"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name("fuzzing.py"))
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


fz = _fuzzing()

#: cases per family (2,050 in all)
COUNTS = {"dicom": 700, "nifti": 450, "nrrd": 250, "seg": 200, "mesh": 250, "study": 200}
TIME_CAP_S = 10.0        # one case (a loaded 2-core machine; typical cases take ~20 ms)
BUDGET_S = 240.0         # the whole run; the suite expects ~45 s
MEMORY_CAP = 512 << 20   # peak traced allocation of one case
IMAGE_CAP = 64 << 20     # INTUS_MAX_IMAGE_BYTES while fuzzing


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    return fz.build_seeds(tmp_path_factory.mktemp("fuzz_seeds"))


def test_seeds_cover_every_reader_and_read_cleanly(seeds, tmp_path):
    assert all(seeds[f] for f in fz.FAMILIES)
    assert any(s.name.startswith("pydicom:") for s in seeds["dicom"])
    assert any(s.name.startswith("nibabel:") for s in seeds["nifti"])
    own = [s for f in fz.FAMILIES for s in seeds[f] if ":" not in s.name]
    cases = [fz.Case(s.family, s.name, s, dict(s.files)) for s in own]
    rep = fz.run_cases(cases, tmp_path / "case", time_cap=TIME_CAP_S, memory_cap=MEMORY_CAP,
                       image_cap=IMAGE_CAP)
    bad = [o for o in rep.outcomes if o.outcome != "ok"]
    assert not bad, "\n".join(f"{o.case}: {o.outcome} {o.error}" for o in bad)


def test_mutations_are_seeded_and_change_the_files(seeds):
    a = fz.make_cases(seeds, {"nifti": 40, "dicom": 40}, seed=3)
    b = fz.make_cases(seeds, {"nifti": 40, "dicom": 40}, seed=3)
    assert [c.files for c in a] == [c.files for c in b]
    changed = sum(c.files != c.seed.files for c in a)
    assert changed >= 0.9 * len(a)


def test_every_reader_survives_the_mutation_corpus(seeds, tmp_path):
    cases = fz.make_cases(seeds, COUNTS, seed=20261218)
    assert len(cases) >= 2000
    rep = fz.run_cases(cases, tmp_path / "case", time_cap=TIME_CAP_S, memory_cap=MEMORY_CAP,
                       budget=BUDGET_S, image_cap=IMAGE_CAP)
    assert len(rep.outcomes) == len(cases), f"budget of {BUDGET_S} s spent after {len(rep.outcomes)} cases"
    failures = rep.failures()
    assert not failures, f"{len(failures)} of {len(cases)} cases failed:\n" + "\n".join(
        f"{o.case}: {o.outcome}: {o.error}" for o in failures[:30])
    counts = rep.counts()
    for family in fz.FAMILIES:
        # the corpus exercises both outcomes of every reader: rejected and still readable files
        assert counts[family].get("typed", 0) > 0 and counts[family].get("ok", 0) > 0, counts
    assert rep.rss_growth_bytes < MEMORY_CAP, f"resident memory grew {rep.rss_growth_bytes / 1e6:.0f} MB"
