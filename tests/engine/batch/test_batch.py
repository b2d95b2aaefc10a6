"""``intus batch`` on Dask: a 4-subject DXA phantom cohort, serial vs a 2-worker LocalCluster,
a worker killed mid-run, --resume after an interrupted run, a broken subject."""
from __future__ import annotations

import json
import os
import shutil
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from intus.engine.batch import discover_subjects, parse_params, parse_steps, read_manifest, run_batch
from intus.engine.batch.steps import STEP_JSON
from intus.engine.errors import InputError, ModelError

# the Anny cache (about 60 s to build) must survive temporary INTUS_CACHE_DIRs
os.environ.setdefault("INTUS_ANNY_CACHE_DIR", str(Path.home() / ".cache" / "intus" / "anny"))

STEPS = "segment,fit,predict:skel"
# a short DXA fit (the batch machinery is under test here, not the fit: tests/engine/fitting)
PARAMS = ["fit.stage1_iterations=10", "fit.stage2_iterations=20", "fit.work_spacing_mm=6"]
#: (id, columns the DXA images are shifted by, sex, height m, weight kg)
COHORT = [("P01", 0, "F", 1.60, 52.0), ("P02", 4, "M", 1.76, 74.0), ("P03", -4, "F", 1.52, 49.0),
          ("P04", 8, "M", 1.83, 88.0)]


def _volatile(col: str) -> bool:
    """Columns that differ between runs by nature: timings and the worker's pid."""
    return col == "seconds" or col.endswith("_s") or col.endswith("_worker")


def _stable(rows):
    return [{k: v for k, v in r.items() if not _volatile(k)} for r in rows]


#: known: the BSM export's scapulothoracic joint in skel.osim differs between processes (it
#: follows PYTHONHASHSEED; the .mot, joints, bone meshes and every number are identical)
NOT_COMPARED = ("skel.osim",)


def _no_timing(d):
    if isinstance(d, dict):
        return {k: _no_timing(v) for k, v in d.items() if k != "seconds"}
    return [_no_timing(v) for v in d] if isinstance(d, list) else d


def _digests(out: Path, ids, steps=("segment", "fit", "predict_skel")):
    """Every output file of every step: its SHA-256 as the step's record lists it (checked
    against the file), JSON files by their content less the timings ("seconds")."""
    import hashlib

    got = {}
    for i in ids:
        for s in steps:
            files = json.loads((out / i / s / STEP_JSON).read_text())["files"]
            assert sorted(files) == sorted(str(f.relative_to(out / i / s)) for f in (out / i / s).rglob("*")
                                           if f.is_file() and f.name != STEP_JSON)
            for rel, sha in files.items():
                f = out / i / s / rel
                assert hashlib.sha256(f.read_bytes()).hexdigest() == sha
                if f.name in NOT_COMPARED:
                    continue
                if f.suffix == ".json":
                    sha = json.dumps(_no_timing(json.loads(f.read_text())), sort_keys=True)
                got[(i, s, rel)] = sha
    return got


def _leftovers(out: Path):
    return sorted(str(p.relative_to(out)) for p in out.rglob(".*") if ".partial-" in p.name or ".old-" in p.name)


@pytest.fixture(scope="module")
def cohort(tmp_path_factory):
    """Four DXA phantoms (the analytic demo subject's dual-energy scan, shifted sideways, with
    other sex / height / weight in the header and the manifest) and a broken fifth (its
    soft-tissue file truncated), as DICOM pairs with a CSV manifest."""
    from intus.engine.demo import simulate
    from intus.engine.dxa import DxaScan
    from intus.engine.image import Image
    from intus.engine.io.dicom_write import write_dxa

    root = tmp_path_factory.mktemp("cohort")
    dxa = simulate(0).dxa
    lines = ["subject,path,sex,height_m,weight_kg"]
    for sid, shift, sex, h, w in COHORT + [("P05", 0, "F", 1.65, 60.0)]:
        soft, bone = (Image(np.roll(im.array, shift, axis=-1), im.geometry, im.name, im.modality)
                      for im in (dxa.soft, dxa.bone))
        write_dxa(DxaScan(soft, bone, sex, h, w), root / "scans" / sid)
        lines.append(f"{sid},scans/{sid},{sex},{h},{w}")
    soft = root / "scans" / "P05" / "DXA_soft.dcm"
    with open(soft, "r+b") as fh:
        fh.truncate(soft.stat().st_size * 6 // 10)
    (root / "cohort.csv").write_text("\n".join(lines[:5]) + "\n")
    (root / "cohort_broken.csv").write_text("\n".join(lines) + "\n")
    return root


@pytest.fixture(scope="module")
def serial(cohort, tmp_path_factory):
    """The serial run (every task in this process, in order) of the four subjects."""
    out = tmp_path_factory.mktemp("serial")
    res = run_batch(read_manifest(cohort / "cohort.csv"), STEPS, out, params=parse_params(PARAMS), workers=0)
    return res


def test_the_serial_run_completes_every_subject_with_its_metrics(serial):
    assert (serial.done, serial.failed, serial.run_steps, serial.resumed_steps) == (4, 0, 12, 0)
    rows = {r["subject"]: r for r in serial.rows}
    assert list(rows) == [c[0] for c in COHORT]
    for sid, _, sex, h, w in COHORT:
        r = rows[sid]
        assert r["status"] == "done" and r["error"] is None and (r["sex"], r["height_m"], r["weight_kg"]) == (sex, h, w)
        assert r["segment_body_cm2"] > 3000 and 0 < r["segment_bone_cm2"] < r["segment_body_cm2"]
        assert r["fit_kind"] == "dxa" and 0.8 < r["fit_iou"] <= 1.0 and r["fit_body_volume_l"] > 30
        assert 250 < r["skel_femur_r_mm"] < 550 and 200 < r["skel_tibia_l_mm"] < 500 and r["skel_hip_width_mm"] > 100
        assert r["skel_mean_vertex_mm"] < 30
    # the manifest's sex and height reach the fit: the two men come out taller than the two women
    assert min(rows["P02"]["fit_stature_mm"], rows["P04"]["fit_stature_mm"]) > \
        max(rows["P01"]["fit_stature_mm"], rows["P03"]["fit_stature_mm"])
    # the table on disk: CSV and Parquet hold the same rows
    import csv

    import pyarrow.parquet as pq

    table = pq.read_table(serial.parquet).to_pylist()
    assert table == serial.rows
    with open(serial.csv) as fh:
        back = list(csv.DictReader(fh))
    assert [r["subject"] for r in back] == list(rows)
    assert float(back[2]["fit_iou"]) == rows["P03"]["fit_iou"]


@pytest.fixture(scope="module")
def client2():
    """A LocalCluster of two process workers as ``intus batch --workers 2`` makes it, and its client
    (shared by the two tests below: the second kills one of its workers)."""
    from distributed import Client

    from intus.engine.batch.run import _local_cluster

    with _local_cluster(2, 1) as cluster, Client(cluster) as client:
        yield client


def test_two_workers_equal_the_serial_run_exactly(cohort, serial, client2, tmp_path):
    res = run_batch(read_manifest(cohort / "cohort.csv"), STEPS, tmp_path, params=parse_params(PARAMS), client=client2)
    assert (res.done, res.failed, res.workers, res.scheduler) == (4, 0, 2, "client")
    assert _stable(res.rows) == _stable(serial.rows)
    ids = [c[0] for c in COHORT]
    # every output file of every step is byte-identical (the digest covers each file's SHA-256)
    assert _digests(tmp_path, ids) == _digests(serial.out, ids)
    workers = {r[c] for r in res.rows for c in r if c.endswith("_worker")}
    assert all(w.split(":")[1] != str(os.getpid()) for w in workers)  # ran on worker processes
    assert _leftovers(tmp_path) == []


def test_a_killed_worker_loses_and_duplicates_nothing_and_a_broken_subject_is_reported(cohort, serial, client2,
                                                                                        tmp_path):
    subjects = read_manifest(cohort / "cohort_broken.csv")
    killed: dict[str, str] = {}
    client = client2
    pids = client.run(os.getpid)
    stop = threading.Event()

    def killer() -> None:  # SIGKILL the worker that is in the middle of a fit
        while not stop.is_set() and not killed:
            running = list(tmp_path.glob("*/.fit.partial-*"))
            if running:
                sid = running[0].parent.name
                for addr, keys in client.processing().items():
                    if any(str(k).startswith(f"fit:{sid}:") for k in keys):
                        os.kill(pids[addr], signal.SIGKILL)
                        killed.update(subject=sid, pid=str(pids[addr]))
                        return
            time.sleep(0.02)

    t = threading.Thread(target=killer, daemon=True)
    t.start()
    try:
        res = run_batch(subjects, "segment,fit", tmp_path, params=parse_params(PARAMS), client=client)
    finally:
        stop.set()
        t.join(5)
    assert killed, "no fit was seen running"
    rows = {r["subject"]: r for r in res.rows}
    assert list(rows) == ["P01", "P02", "P03", "P04", "P05"]  # one row each: nothing lost, nothing twice
    assert (res.done, res.failed) == (4, 1)
    # the killed subject's fit was run again on another worker process, to the same result
    assert rows[killed["subject"]]["status"] == "done"
    assert rows[killed["subject"]]["fit_worker"].split(":")[1] != killed["pid"]
    ref = {r["subject"]: r for r in _stable(serial.rows)}
    for sid in ("P01", "P02", "P03", "P04"):
        mine = {k: v for k, v in _stable([rows[sid]])[0].items() if not k.startswith("skel_")}
        assert mine == {k: v for k, v in ref[sid].items() if not k.startswith("skel_")}
    assert _digests(tmp_path, list(ref), ("segment", "fit")) == _digests(serial.out, list(ref), ("segment", "fit"))
    assert _leftovers(tmp_path) == []  # the killed attempt's partial folder was cleared
    # the truncated DICOM: a typed error in the table, no outputs, the rest complete
    bad = rows["P05"]
    assert (bad["status"], bad["failed_step"], bad["error_type"]) == ("failed", "segment", "InputError")
    assert "truncated" in bad["error"] and "DXA_soft.dcm" in bad["error"]
    assert bad["fit_status"] == "skipped"
    assert sorted(p.name for p in (tmp_path / "P05").iterdir()) == ["segment.error.json"]
    assert json.loads((tmp_path / "P05" / "segment.error.json").read_text())["error_type"] == "InputError"


def test_resume_finishes_only_what_an_interrupted_run_left_missing(cohort, serial, tmp_path, capsys):
    from intus.app.cli import main

    out = tmp_path / "out"
    shutil.copytree(serial.out, out)
    # what an interrupted run leaves: P02 stopped inside its prediction (a partial folder, no
    # result); P03's fit damaged afterwards (a truncated mesh); P01 and P04 complete
    shutil.rmtree(out / "P02" / "predict_skel")
    (out / "P02" / ".predict_skel.partial-x1y2").mkdir()
    (out / "P02" / ".predict_skel.partial-x1y2" / "skel.osim").write_text("<half")
    ply = out / "P03" / "fit" / "body.ply"
    ply.write_bytes(ply.read_bytes()[:1000])
    untouched = {p: p.stat().st_mtime_ns for p in (out / "P04").rglob("*") if p.is_file()}
    untouched.update({p: p.stat().st_mtime_ns for p in (out / "P01").rglob("*") if p.is_file()})

    rc = main(["batch", str(cohort / "cohort.csv"), "--steps", STEPS, "--out", str(out), "--resume",
               "--workers", "0", "--json", *[a for p in PARAMS for a in ("--param", p)]])
    summary = json.loads(capsys.readouterr().out)
    assert rc == 0 and (summary["done"], summary["failed"]) == (4, 0)
    assert (summary["run_steps"], summary["resumed_steps"]) == (3, 9)  # P02 predict; P03 fit + predict
    import pyarrow.parquet as pq

    rows = {r["subject"]: r for r in pq.read_table(out / "results.parquet").to_pylist()}
    assert [rows["P02"][f"{s}_status"] for s in ("segment", "fit", "skel")] == ["resumed", "resumed", "done"]
    assert [rows["P03"][f"{s}_status"] for s in ("segment", "fit", "skel")] == ["resumed", "done", "done"]
    assert all(rows[s][f"{p}_status"] == "resumed" for s in ("P01", "P04") for p in ("segment", "fit", "skel"))
    assert {p: p.stat().st_mtime_ns for p in untouched} == untouched  # complete subjects not rewritten
    assert _leftovers(out) == []
    ids = [c[0] for c in COHORT]
    assert _digests(out, ids) == _digests(serial.out, ids)  # as if never interrupted
    def strip(rs):
        return [{k: v for k, v in r.items() if not k.endswith("_status")} for r in _stable(rs)]

    assert strip(list(rows.values())) == strip(serial.rows)  # the same table, but for the step statuses


def test_a_report_step_after_a_finished_run_adds_only_the_reports(cohort, serial, tmp_path):
    """--resume with ``report`` added: the earlier steps are reused as they are, and each
    subject gets a de-identified PDF + HTML report holding its fit and skeleton."""
    from pypdf import PdfReader

    out = tmp_path / "out"
    shutil.copytree(serial.out, out)
    ids = [c[0] for c in COHORT[:2]]
    manifest = [s for s in read_manifest(cohort / "cohort.csv") if s.id in ids]
    res = run_batch(manifest, STEPS + ",report", out, params=parse_params(PARAMS), workers=0, resume=True)
    assert (res.done, res.failed, res.run_steps, res.resumed_steps) == (2, 0, 2, 6)
    rows = {r["subject"]: r for r in res.rows}
    for sid in ids:
        assert rows[sid]["report_status"] == "done" and rows[sid]["report_report_pdf_bytes"] > 10_000
        text = "".join(page.extract_text() for page in PdfReader(out / sid / "report" / "report.pdf").pages)
        assert "research use only" in text.lower() and "Skeleton" in text and "IoU" in text
        assert (out / sid / "report" / "report.html").is_file()
    assert _digests(out, ids) == _digests(serial.out, ids)  # earlier steps untouched


def test_steps_that_do_not_exist_fail_before_anything_runs(cohort, tmp_path):
    with pytest.raises(ModelError, match="not available") as e:
        run_batch(read_manifest(cohort / "cohort.csv"), "fit,predict:nosuch", tmp_path / "x", workers=0)
    assert "predict:nosuch" in str(e.value) and "osso" in str(e.value) and "hit" in str(e.value)  # installed ones listed
    assert not (tmp_path / "x").exists()
    assert [s.name for s in parse_steps("fit,predict:hit,predict:osso")] == ["fit", "predict:hit", "predict:osso"]
    with pytest.raises(InputError, match="add 'fit'"):
        parse_steps("segment,predict:skel")
    with pytest.raises(InputError, match="unknown step"):
        parse_steps("segment,fitt")
    assert [s.name for s in parse_steps("predict:skel,fit,segment")] == ["segment", "fit", "predict:skel"]
    with pytest.raises(InputError, match="not in --steps"):
        run_batch(read_manifest(cohort / "cohort.csv"), "segment", tmp_path / "y", params={"fit": {"a": 1}},
                  workers=0)


def test_inputs_folders_and_manifests(cohort, tmp_path):
    subs = discover_subjects(cohort / "scans")  # a folder of DXA pairs: one subject each
    assert [s.id for s in subs] == ["P01", "P02", "P03", "P04", "P05"] and subs[0].sex is None
    one = discover_subjects(cohort / "scans" / "P02")  # a folder of DICOM files: one subject
    assert [s.id for s in one] == ["P02"]
    m = read_manifest(cohort / "cohort.csv")
    assert (m[1].id, m[1].sex, m[1].height_m, m[1].weight_kg) == ("P02", "M", 1.76, 74.0)
    assert m[1].paths == (str((cohort / "scans" / "P02").resolve()),)
    bad = tmp_path / "bad.csv"
    bad.write_text("subject,path,sex\nA,nowhere,F\n")
    with pytest.raises(InputError, match="no such file or folder 'nowhere'"):
        read_manifest(bad)
    bad.write_text(f"subject,path,sex\nA,{cohort / 'scans' / 'P01'},X\n")
    with pytest.raises(InputError, match="sex 'X'"):
        read_manifest(bad)
    bad.write_text(f"id,path\nA b,{cohort / 'scans' / 'P01'}\nA_b,{cohort / 'scans' / 'P02'}\n")
    with pytest.raises(InputError, match="two subjects have the id 'A_b'"):
        discover_subjects(bad)
