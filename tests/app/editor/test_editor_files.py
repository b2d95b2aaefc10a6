"""Label-map files from the GUI: Save / Save As in every format, Open label map onto the
image grid, the unsaved-changes prompt, autosave and restoring after a real crash."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from PySide6.QtCore import QPoint, QSettings, Qt

from intus.engine.editing import find_recovery
from intus.engine.geometry import Geometry
from intus.engine.image import Image
from intus.engine.io.labels import read_labels_any, write_labels_any
from intus.engine.labels import LabelMap, LabelTable

REPO = Path(__file__).resolve().parents[3]


def _paint(qtbot, win, view=None, voxels=(0.0, 0.0, 0.0), radius=4.0):
    view = view or win.axial
    win.editor.set_tool("paint")
    win.editor.set_radius(radius)
    sc = view.scene
    zyx = (np.array(sc.shape_c, dtype=float) - 1) / 2 + np.asarray(voxels)
    zyx[view.axis] = view.index
    p = view.widget_pos(zyx)
    pos = QPoint(int(round(p.x())), int(round(p.y())))
    qtbot.mousePress(view, Qt.LeftButton, pos=pos)
    qtbot.mouseRelease(view, Qt.LeftButton, pos=pos)


def _cleanup(win):
    for s in list(win.editor.sessions.values()):
        if s.autosaver is not None:
            s.autosaver.discard()
        s.editor.mark_saved()
    win.editor.drop_sessions()


@pytest.fixture
def ed(window, volume_study_no_mesh):
    window.set_study(volume_study_no_mesh)
    yield window
    _cleanup(window)


def _own_window(qtbot, tmp_path, **kwargs):
    from intus.app.main_window import MainWindow
    from intus.engine.predictors import Registry

    settings = QSettings(str(tmp_path / "settings.ini"), QSettings.IniFormat)
    kwargs.setdefault("recovery_dir", tmp_path / "recovery")
    win = MainWindow(registry=Registry(), settings=settings, **kwargs)
    win.resize(900, 700)
    win.show()
    qtbot.waitExposed(win)
    return win


def test_save_in_each_format_reads_back_exactly_and_removes_the_recovery_file(ed, qtbot, tmp_path, monkeypatch):
    win = ed
    layer = win.editor.new_labelmap("tissues")
    _paint(qtbot, win)
    s = win.editor.active
    assert s.modified and win.windowTitle().endswith(" *")
    rec = win.editor.autosave_now()
    assert rec and rec[0].exists()
    target = tmp_path / "out" / "edits.nii.gz"
    asked = []
    monkeypatch.setattr(win, "ask_save_path", lambda sess, formats: asked.append(formats) or target)
    win.act_save_labels.trigger()  # no file yet: Save asks where (Save As), then writes in a job
    qtbot.waitUntil(lambda: not s.modified, timeout=10000)
    assert [f for _, f in asked[0]] == [".nii.gz", ".nrrd", ".seg.nrrd"]  # no DICOM source: no DICOM-SEG
    assert not rec[0].exists() and not layer.modified
    assert win.windowTitle().endswith(" *")  # the label map's file is saved, the study (a new layer) is not
    assert not win.layer_panel.items[layer.uid].text(0).endswith("*")
    assert s.path == target
    for name in ("edits.nii.gz", "edits.nrrd", "edits.seg.nrrd"):
        if name != "edits.nii.gz":
            _paint(qtbot, win, voxels=(0, 3.0, 2.0), radius=2.0 + len(name) / 10)
            assert s.modified
            assert win.editor.files.save_as(s, tmp_path / "out" / name, wait=True) == tmp_path / "out" / name
            assert not s.modified
        back = read_labels_any(tmp_path / "out" / name)
        np.testing.assert_array_equal(back.array, layer.array)  # what was on screen when saved
        assert back.geometry.isclose(layer.geometry, tol=1e-4)
        assert back.table.by_value(2).name == "LT"
    leftovers = [p.name for p in (tmp_path / "out").iterdir() if p.name.startswith(".")]
    assert leftovers == []  # atomic writes leave no temporary files
    # Save (not As) now writes to the last file at once
    _paint(qtbot, win, voxels=(0, -4.0, -3.0), radius=1.5)
    assert win.editor.files.save(s, wait=True) == tmp_path / "out" / "edits.seg.nrrd"
    np.testing.assert_array_equal(read_labels_any(tmp_path / "out" / "edits.seg.nrrd").array, layer.array)


def test_open_label_map_is_laid_onto_the_image_grid(ed, qtbot, tmp_path, monkeypatch):
    win = ed
    img = win.doc.layers.by_name("MRI")
    g = img.geometry
    # the same grid: read as it is and saved back to the same file
    same = np.zeros(img.array.shape, np.uint8)
    same[5:9, 10:20, 8:12] = 3
    write_labels_any(LabelMap(same, g, LabelTable.named("tissues"), name="same"), tmp_path / "same.nrrd")
    monkeypatch.setattr(win, "ask_open_labels_path", lambda: str(tmp_path / "same.nrrd"))
    n = len(win.doc.layers)
    win.act_open_labels.trigger()
    qtbot.waitUntil(lambda: len(win.doc.layers) == n + 1, timeout=10000)
    layer = win.doc.layers[-1]
    np.testing.assert_array_equal(layer.array, same)
    assert win.editor.active.layer is layer and win.editor.active.path == tmp_path / "same.nrrd"
    # a coarser grid with other axes: resampled to the nearest voxel centres of the image
    coarse = Geometry(origin=g.index_to_world([-0.25, 0.4, 0.1]), spacing=(3.0, 2.0, 6.0))
    shape = (12, 20, 18)
    lab = np.zeros(shape, np.uint8)
    lab[3:7, 6:14, 4:12] = 1
    write_labels_any(LabelMap(lab, coarse, LabelTable.named("tissues"), name="coarse"), tmp_path / "coarse.nii.gz")
    out = win.editor.files.open_labelmap(tmp_path / "coarse.nii.gz", wait=True)
    assert out.array.shape == img.array.shape and out.geometry.isclose(g)
    kk, jj, ii = np.indices(img.array.shape)
    w = g.index_to_world(np.stack([ii, jj, kk], -1).reshape(-1, 3))
    src = coarse.world_to_index(w)
    near = np.rint(src).astype(int)
    tie = np.any(np.abs(np.abs(src - np.floor(src)) - 0.5) < 1e-3, axis=1)
    ok = np.all((near >= 0) & (near < np.array(shape[::-1])), axis=1)
    expect = np.zeros(len(w), np.uint8)
    expect[ok] = lab[near[ok, 2], near[ok, 1], near[ok, 0]]
    np.testing.assert_array_equal(out.array.reshape(-1)[~tie], expect[~tie])
    assert win.editor.active.layer is out and win.editor.active.path is None  # saved anew
    assert "resampling" in out.labelmap.provenance["laid_onto_grid"]


def test_dicom_seg_is_offered_and_written_when_the_image_came_from_dicom(window, qtbot, tmp_path):
    from intus.engine.io.dicom_write import write_series

    g = Geometry(origin=(-20.0, -30.0, 10.0), spacing=(1.2, 1.2, 2.5))
    vol = (np.indices((10, 24, 20)).sum(axis=0) * 10).astype(np.int16)
    write_series(Image(vol, g, name="T1", modality="MR"), tmp_path / "mr")
    window.open_path(tmp_path / "mr")
    qtbot.waitUntil(lambda: bool(window.doc.study.images), timeout=20000)
    try:
        layer = window.editor.new_labelmap("tissues")
        _paint(qtbot, window)
        s = window.editor.active
        assert (("DICOM-SEG (*.dcm)", ".dcm") in window.editor.files.save_formats(s))
        out = window.editor.files.save_as(s, tmp_path / "seg" / "edits.dcm", wait=True)
        assert out is not None and not s.modified
        back = read_labels_any(out, reference=window.doc.study.images[0])
        np.testing.assert_array_equal(back.array, layer.array)
        import pydicom

        # de-identified by default (File > De-identify DICOM-SEG is checked)
        anon = pydicom.dcmread(out, stop_before_pixels=True)
        assert window.act_deidentify_seg.isChecked()
        assert anon.PatientIdentityRemoved == "YES" and anon.PatientID != "ANON0000"
        window.act_deidentify_seg.setChecked(False)  # the user opts in to the identifiers
        kept = pydicom.dcmread(window.editor.files.save_as(s, tmp_path / "seg" / "kept.dcm", wait=True),
                               stop_before_pixels=True)
        assert kept.get("PatientIdentityRemoved") != "YES"
    finally:
        window.act_deidentify_seg.setChecked(True)
        _cleanup(window)


def test_close_prompt_cancel_discard_and_save(qtbot, tmp_path, volume_study_no_mesh, volume_study):
    win = _own_window(qtbot, tmp_path / "a", autosave_s=0)
    win.set_study(volume_study_no_mesh)
    layer = win.editor.new_labelmap("tissues")
    _paint(qtbot, win)
    rec = win.editor.autosave_now()[0]
    asked = []  # one question on close: the study's (its label maps included)
    win.ask_save_study = lambda: asked.append([x.layer for x in win.editor.modified_sessions]) or "cancel"
    assert not win.close()  # Cancel: the window stays, nothing is lost
    assert win.isVisible() and asked == [[layer]] and rec.exists()
    win.ask_save_study = lambda: "discard"
    assert win.close()
    assert not rec.exists()  # Discard: the recovery file goes too
    win.deleteLater()

    win = _own_window(qtbot, tmp_path / "b", autosave_s=0)
    win.set_study(volume_study)
    layer = win.editor.new_labelmap("tissues")
    _paint(qtbot, win)
    target = tmp_path / "saved"
    win.ask_save_study = lambda: "save"
    win.ask_study_folder = lambda: str(target)
    assert win.close()  # Save: asks where, writes the study with the label map, then closes
    from intus.engine.study import Study

    back = {lm.name: lm for lm in Study.load(target).labels}
    np.testing.assert_array_equal(back[layer.name].array, layer.array)
    win.deleteLater()


def test_a_new_document_carries_unsaved_maps_of_its_grid_and_asks_for_the_others(ed, qtbot, volume_study, dxa_study):
    win = ed
    layer = win.editor.new_labelmap("tissues")
    _paint(qtbot, win)
    asked = []
    win.ask_save_changes = lambda sessions: asked.append(sessions) or "cancel"
    try:
        win.set_study(volume_study)  # the same grid: the unsaved map comes along, no question
        assert not asked and layer in list(win.doc.layers) and layer.modified
        assert win.doc.study.name == volume_study.name and win.editor.active.layer is layer
        assert win.editor.active.scene is win.doc.volume
        _paint(qtbot, win, voxels=(0, 5.0, 0.0), radius=2.0)  # still editable in the new document
        doc = win.doc
        win.set_study(dxa_study)  # another grid: Save / Discard / Cancel
        assert len(asked) == 1 and win.doc is doc  # cancelled: nothing replaced
        win.ask_save_changes = lambda sessions: "discard"
        win.set_study(dxa_study)
        assert win.doc is not doc and layer not in list(win.doc.layers) and not win.editor.sessions
    finally:
        del win.ask_save_changes


CHILD = textwrap.dedent("""
    import os, signal, sys
    import numpy as np
    sys.path.insert(0, sys.argv[1])
    from PySide6.QtCore import QPoint, QSettings, Qt
    from PySide6.QtTest import QTest
    from intus.app.main import create_application
    from intus.app.main_window import MainWindow
    from intus.engine.editing import find_recovery
    from intus.engine.geometry import Geometry
    from intus.engine.image import Image
    from intus.engine.predictors import Registry
    from intus.engine.study import Study

    app = create_application()
    rec, out = sys.argv[2], sys.argv[3]
    win = MainWindow(registry=Registry(), settings=QSettings(out + ".ini", QSettings.IniFormat),
                     recovery_dir=rec, autosave_s=0.1)
    win.resize(800, 600)
    win.show()
    QTest.qWaitForWindowExposed(win)
    g = Geometry(origin=(5.0, -3.0, 20.0), spacing=(1.5, 1.0, 3.0))
    st = Study(name="crash", images=[Image(np.full((12, 30, 26), 100, np.int16), g, name="MRI")])
    win.set_study(st)
    layer = win.editor.new_labelmap("tissues")
    view = win.axial
    for dx in (-20, 0, 25):
        p = view.widget_pos(np.array([view.index, 15.0, 13.0])) + QPoint(dx, dx // 2)
        QTest.mouseClick(view, Qt.LeftButton, Qt.NoModifier, QPoint(int(p.x()), int(p.y())))
    assert layer.array.any()
    for _ in range(200):  # the autosave timer writes the recovery file
        QTest.qWait(20)
        if find_recovery(rec) and not win.editor.active.autosaver.dirty:
            break
    np.save(out, layer.array)
    sys.stdout.flush()
    os.kill(os.getpid(), signal.SIGKILL)  # a crash: no close, no prompt, no clean-up
""")


def test_autosave_then_crash_then_the_next_start_restores_the_edits(qtbot, tmp_path, monkeypatch):
    from intus.app.main_window import MainWindow

    rec = tmp_path / "recovery"
    expected = tmp_path / "expected.npy"
    proc = subprocess.run([sys.executable, "-c", CHILD, str(REPO), str(rec), str(expected)],
                          env=dict(os.environ), capture_output=True, text=True, timeout=120)
    assert proc.returncode == -9, proc.stderr[-2000:]
    painted = np.load(expected)
    found = find_recovery(rec)
    assert len(found) == 1 and not found[0].owner_alive
    asked = []
    monkeypatch.setattr(MainWindow, "ask_restore", lambda self, infos: asked.append(infos) or "restore")
    win = _own_window(qtbot, tmp_path / "second", autosave_s=0, recovery_dir=rec)
    try:
        qtbot.waitUntil(lambda: bool(asked), timeout=5000)  # offered on first show
        assert [r.path for r in asked[0]] == [found[0].path]
        qtbot.waitUntil(lambda: win.editor.active is not None, timeout=5000)
        s = win.editor.active
        np.testing.assert_array_equal(s.layer.array, painted)  # bit for bit
        assert s.layer.modified and s.modified and win.windowTitle().endswith(" *")
        assert s.recovered_from == found[0].path and s.autosaver.path == found[0].path
        assert "recovered_from" in s.labelmap.provenance
        out = win.editor.files.save_as(s, tmp_path / "recovered.nii.gz", wait=True)
        np.testing.assert_array_equal(read_labels_any(out).array, painted)
        assert not s.modified and find_recovery(rec) == []  # saved: the recovery file is gone
    finally:
        _cleanup(win)
        win.close()
        win.deleteLater()


def test_autosave_interval_comes_from_the_settings(qtbot, tmp_path):
    from intus.app.main_window import MainWindow
    from intus.engine.predictors import Registry

    settings = QSettings(str(tmp_path / "s.ini"), QSettings.IniFormat)
    settings.setValue("editor/autosave_s", 2.5)
    win = MainWindow(registry=Registry(), settings=settings, recovery_dir=tmp_path / "rec")
    try:
        assert win.editor.autosave_timer.isActive() and win.editor.autosave_timer.interval() == 2500
        win.editor.set_autosave_interval(0)
        assert not win.editor.autosave_timer.isActive()
    finally:
        win.close()
        win.deleteLater()


def test_the_start_up_recovery_check_knows_the_engine_suffix():
    from intus.app.editor.files import RECOVERY_SUFFIX
    from intus.engine.editing.autosave import SUFFIX

    assert RECOVERY_SUFFIX == SUFFIX
