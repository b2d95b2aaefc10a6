"""Crash recovery: the recovery file is written while dirty and restores after a kill."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from intus.engine.editing import Autosaver, SegmentEditor, discard, find_recovery, restore
from intus.engine.errors import InputError
from intus.engine.geometry import Geometry
from intus.engine.labels import LabelMap, LabelTable

REPO = Path(__file__).resolve().parents[3]


def _labelmap(shape=(21, 40, 30)):
    a = np.zeros(shape, np.uint8)
    a[3:9, 5:20, 4:12] = 2
    g = Geometry(origin=(-12.5, 30.0, 400.0), spacing=(0.7, 0.8, 2.5),
                 direction=[[0, 0, 1], [1, 0, 0], [0, 1, 0]])
    return LabelMap(a, g, LabelTable.named("tissues"), name="MRI tissues", provenance={"method": "manual"})


def test_save_if_dirty_restore_and_incremental_slabs(tmp_path):
    lm = _labelmap()
    saver = Autosaver(lm, tmp_path / "rec", source_path="/data/case1/tissues.nii.gz", slab_slices=4)
    assert saver.save_if_dirty() is None  # nothing changed yet
    ed = SegmentEditor(lm, autosaver=saver)
    ed.active_value, ed.radius_mm = 3, 4.0
    ed.begin_stroke((10.0, 10.0, 13.0))
    ed.stroke_to((20.0, 30.0, 13.0))
    ed.end_stroke()
    assert saver.dirty
    path = saver.save_if_dirty()
    assert path is not None and path.is_file() and path.name.endswith(".intus-recovery")
    assert saver.save_if_dirty() is None and not saver.dirty
    back = restore(path)
    np.testing.assert_array_equal(back.array, lm.array)
    assert back.geometry.isclose(lm.geometry, tol=1e-12)
    assert back.name == "MRI tissues"
    assert [(l.value, l.name, l.color) for l in back.table] == [(l.value, l.name, l.color) for l in lm.table]
    assert back.provenance["method"] == "manual"
    # a later edit only re-compresses the slabs it touched, and the file follows
    cached = dict(saver._cache)
    ed.paint_at((5.0, 5.0, 2.0))  # slice 2: slab 0
    saver.save_if_dirty()
    changed = [s for s in cached if cached[s] != saver._cache[s]]
    assert changed == [0]
    np.testing.assert_array_equal(restore(path).array, lm.array)
    infos = find_recovery(tmp_path / "rec")
    assert len(infos) == 1
    info = infos[0]
    assert info.path == path and info.source_path == "/data/case1/tissues.nii.gz"
    assert info.shape == lm.shape and info.owner_alive
    # a normal save removes the recovery file
    ed.mark_saved()
    assert not path.exists() and find_recovery(tmp_path / "rec") == []


def test_recovery_after_a_killed_process(tmp_path):
    """A child process edits, autosaves, and is killed; a fresh process restores the edits."""
    rec = tmp_path / "recovery"
    expected = tmp_path / "expected.npy"
    script = textwrap.dedent(f"""
        import os, signal, sys
        import numpy as np
        sys.path.insert(0, {str(REPO)!r})
        from intus.engine.editing import Autosaver, SegmentEditor
        from intus.engine.geometry import Geometry
        from intus.engine.labels import LabelMap, LabelTable
        a = np.zeros((12, 50, 50), np.uint8)
        lm = LabelMap(a, Geometry(origin=(1, 2, 3), spacing=(0.9, 0.9, 3.0)), LabelTable.named("dxa"),
                      name="edited")
        saver = Autosaver(lm, {str(rec)!r}, source_path="case.seg.nrrd")
        ed = SegmentEditor(lm, autosaver=saver)
        ed.radius_mm = 6.0
        ed.begin_stroke((10.0, 10.0, 5.0))
        for x in range(10, 40, 3):
            ed.stroke_to((float(x), 25.0, 5.0))
        ed.end_stroke()
        ed.sphere = True
        ed.active_value = 2
        ed.paint_at((25.0, 25.0, 8.0))
        saver.save_if_dirty()
        np.save({str(expected)!r}, lm.array)
        os.kill(os.getpid(), signal.SIGKILL)  # no clean-up, no atexit
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]
    infos = find_recovery(rec)
    assert len(infos) == 1
    assert infos[0].source_path == "case.seg.nrrd" and infos[0].name == "edited"
    assert not infos[0].owner_alive
    lm = restore(infos[0].path)
    want = np.load(expected)
    assert want.any()
    np.testing.assert_array_equal(lm.array, want)
    np.testing.assert_allclose(lm.geometry.spacing, [0.9, 0.9, 3.0])
    assert lm.table.by_value(2).name == "Bone"
    assert lm.provenance["recovered_from"] == str(infos[0].path)
    discard(infos[0].path)
    assert find_recovery(rec) == []


def test_damaged_recovery_files(tmp_path):
    (tmp_path / "junk.intus-recovery").write_bytes(b"not a zip")
    assert find_recovery(tmp_path) == []
    with pytest.raises(InputError, match="junk"):
        restore(tmp_path / "junk.intus-recovery")
    lm = _labelmap()
    s = Autosaver(lm, tmp_path)
    p = s.save()
    p.write_bytes(p.read_bytes()[:-30])
    with pytest.raises(InputError):
        restore(p)
    assert find_recovery(tmp_path / "missing") == []
    discard(tmp_path / "missing.intus-recovery")  # no error
    assert os.path.exists(p)
