"""File > Generate phantom…: the dialog, the job (progress, the chosen seed and sex) and the
study it opens. The generator (about a minute per subject, tested in tests/engine/phantom) is
replaced by one writing a small real study."""
from __future__ import annotations

from intus.engine.study import Study


def test_the_phantom_dialog_returns_folder_seed_and_sex(qtbot, tmp_path):
    from intus.app.fitting.phantom import PhantomDialog

    dlg = PhantomDialog(folder="")
    qtbot.addWidget(dlg)
    assert not dlg.ok_button.isEnabled()  # no folder yet
    dlg.folder.setText(str(tmp_path / "subject"))
    dlg.seed.setValue(42)
    dlg.sex.setCurrentIndex(dlg.sex.findData("male"))
    assert dlg.ok_button.isEnabled()
    assert dlg.values() == (str(tmp_path / "subject"), 42, "male")


def test_generate_phantom_runs_as_a_job_and_opens_the_study(window, qtbot, tmp_path, monkeypatch, volume_study):
    from intus.engine.phantom import generate

    calls, steps = [], []

    def fake(folder, seed=0, sex=None, progress=None, cancel=None):
        calls.append((str(folder), seed, sex))
        progress(0.5, "rendering the MRI")
        cancel.raise_if_cancelled()
        volume_study.name = f"phantom {seed}"
        volume_study.save(folder)
        return Study.load(folder)

    monkeypatch.setattr(generate, "make_phantom_study", fake)
    assert window.act_phantom in window.menuBar().actions()[0].menu().actions()  # in the File menu
    out = tmp_path / "ph"
    window.ask_phantom = lambda: (str(out), 7, "female")
    try:
        window.runner.started.connect(lambda h: h.progress.connect(lambda f, m: steps.append(m)))
        window.act_phantom.trigger()
        qtbot.waitUntil(lambda: window.doc.study.name == "phantom 7", timeout=10000)
    finally:
        del window.ask_phantom
    assert calls == [(str(out), 7, "female")]
    assert "rendering the MRI" in steps
    assert window.doc.source_path == out and str(out.resolve()) in window.recent_paths()
    assert not window.doc.volume.empty and window.doc.layers.by_name("MRI").kind == "image"
