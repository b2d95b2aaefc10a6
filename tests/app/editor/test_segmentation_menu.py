"""The Segmentation menu: automatic methods as jobs (progress, cancel, provenance tooltip),
surfaces of the active label map in the 3-D view and their export in LPS mm."""
from __future__ import annotations

import numpy as np
import pytest

from intus.app.editor.segment_menu import segmentation_actions
from intus.engine.geometry import Geometry
from intus.engine.image import Image
from intus.engine.segmentation import segment
from intus.engine.study import Study


def _tiny_nnunet():
    """tests/engine/segmentation/nnunet_tiny.py, loaded by path (test folders are separate packages)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "engine" / "segmentation" / "nnunet_tiny.py"
    spec = importlib.util.spec_from_file_location("intus_test_nnunet_tiny", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_nnunet_model_folder_chosen_in_the_menu_runs_as_a_job(window, qtbot, tmp_path, monkeypatch):
    tiny = _tiny_nnunet()
    model = tiny.write_model(tmp_path / "Dataset990_Tiny" / "nnUNetTrainer__nnUNetPlans__3d_fullres")
    k, j, i = np.meshgrid(*(np.arange(n) for n in tiny.SHAPE), indexing="ij")
    a = (1.5 + 0.4 * np.sin(i / 3.0) * np.cos(j / 5.0) + 0.02 * k).astype(np.float32)
    st = Study(name="tiny")
    st.images.append(Image(a, Geometry(origin=(0.0, 0.0, 0.0), spacing=tiny.SPACING_IJK), name="MRI", modality="MR"))
    win = window
    win.set_study(st)
    asked = []
    monkeypatch.setattr(win, "ask_model_folder", lambda: asked.append(1) or str(model))
    acts = segmentation_actions(win)
    assert acts["nnunet"].isEnabled() and acts["nnunet"].text().endswith("…")
    n = len(win.doc.layers)
    acts["nnunet"].trigger()
    qtbot.waitUntil(lambda: len(win.doc.layers) == n + 1, timeout=60000)
    assert asked == [1]
    layer = win.doc.layers[-1]
    assert layer.kind == "labels"
    assert [lab.name for lab in layer.labelmap.table] == ["SAT", "liver"]
    expected, sure = tiny.expected_labels(a)
    inner = np.zeros(a.shape, bool)
    inner[1:-1, 1:-1, 1:-1] = True
    np.testing.assert_array_equal(layer.array[sure & inner], expected[sure & inner])
    assert "method: nnunet" in win.layer_panel.items[layer.uid].toolTip(0)


def test_dxa_masks_run_as_a_job_and_become_a_label_layer_with_provenance(window, dxa_study, qtbot):
    win = window
    win.set_study(dxa_study)
    acts = segmentation_actions(win)
    assert acts["dxa-osso"].isEnabled()
    assert not acts["mri-classic"].isEnabled() and "3-D volume" in acts["mri-classic"].toolTip()
    n = len(win.doc.layers)
    started = []
    win.runner.started.connect(started.append)
    acts["dxa-osso"].trigger()
    qtbot.waitUntil(lambda: len(win.doc.layers) == n + 1, timeout=20000)
    assert started and started[-1].state == "finished" and started[-1].fraction == 1.0
    layer = win.doc.layers[-1]
    assert layer.kind == "labels" and layer.space == "dxa"
    np.testing.assert_array_equal(layer.array, segment(dxa_study.dxa, "dxa-osso").array)
    tip = win.layer_panel.items[layer.uid].toolTip(0)
    assert "method: dxa-osso" in tip and "parameters:" in tip and "made by intus" in tip
    assert win.layer_panel.current_layer() is layer


def test_a_cancelled_segmentation_adds_nothing(window, volume_study_no_mesh, qtbot):
    win = window
    win.set_study(volume_study_no_mesh)
    n = len(win.doc.layers)
    handle = win.run_segmentation("mri-classic")
    handle.cancel()
    qtbot.waitUntil(lambda: handle.done, timeout=20000)
    assert handle.state == "cancelled" and len(win.doc.layers) == n
    assert not any(level == "error" for level, *_ in win.notifications)


def test_make_and_export_surfaces_of_the_active_label_map(window, volume_study_no_mesh, qtbot, ui, tmp_path,
                                                           monkeypatch):
    import trimesh

    win = window
    win.set_study(volume_study_no_mesh)
    organ = win.doc.layers.by_name("tissues")
    win.editor.activate(organ)
    try:
        assert segmentation_actions(win) and all(
            a.isEnabled() for a in win.segmentation_menu.actions() if a.text() in ("Make surface", "Export surfaces…"))
        win.act_slices3d.setChecked(False)
        empty = ui.grab(win.view3d).astype(int)
        win.editor_panel.surface_smoothing.setValue(0)
        n = len(win.doc.layers)
        win.make_surfaces()
        qtbot.waitUntil(lambda: len(win.doc.layers) == n + 1, timeout=20000)
        mesh_layer = win.doc.layers[-1]
        assert mesh_layer.kind == "mesh" and mesh_layer.name == "tissues: LT"
        assert mesh_layer.uid in win.view3d.mesh_actors
        win.view3d.reset_view()
        px = ui.grab(win.view3d).astype(int)
        assert (np.abs(px - empty).max(axis=2) > 30).mean() > 0.005  # the organ is drawn in 3-D
        # the mesh encloses the organ's voxels (LPS mm): closed, volume near the voxel volume (a 7x9x9
        # box: marching cubes bevels its edges, hence the loose bound)
        g = organ.geometry
        voxel_mm3 = np.count_nonzero(organ.array == 2) * float(np.prod(g.spacing))
        m = mesh_layer.mesh
        tm = trimesh.Trimesh(m.vertices, m.faces, process=False)
        assert tm.is_watertight and tm.volume == pytest.approx(voxel_mm3, rel=0.2)
        monkeypatch.setattr(win, "ask_export_surfaces", lambda: (str(tmp_path / "meshes"), "stl"))
        win.segmentation_menu.actions()[-1].trigger()  # Export surfaces…
        qtbot.waitUntil(lambda: (tmp_path / "meshes").is_dir() and any((tmp_path / "meshes").glob("*.stl")),
                        timeout=20000)
        win.runner.wait(5000)
        qtbot.wait(10)
        files = sorted((tmp_path / "meshes").glob("*.stl"))
        assert [f.name for f in files] == ["LT.stl"]
        back = trimesh.load(files[0])
        k, j, i = np.nonzero(organ.array == 2)
        w = g.index_to_world(np.stack([i, j, k], 1))
        half = g.spacing.max() / 2 + 1e-3
        assert np.all(back.bounds[0] >= w.min(0) - half) and np.all(back.bounds[1] <= w.max(0) + half)
    finally:
        win.editor.drop_sessions()
