"""File > Export report: the open study's report written through the job runner."""
from __future__ import annotations

import re

import pypdf


def test_export_report_writes_a_deidentified_pdf_of_the_open_study(window, qtbot, tmp_path, dxa_study, monkeypatch):
    from PySide6.QtWidgets import QFileDialog

    win = window
    win.set_study(dxa_study)
    assert win.act_export_report in win.menuBar().actions()[0].menu().actions()
    out = tmp_path / "study report.pdf"
    monkeypatch.setattr(QFileDialog, "getSaveFileName", lambda *a, **k: (str(out), "PDF (*.pdf)"))
    win.act_export_report.trigger()  # the menu action: asks for the file, runs the job
    qtbot.waitUntil(lambda: not win.runner.active and out.exists(), timeout=60000)
    assert not [n for n in win.notifications if n[0] == "error"], win.notifications
    r = pypdf.PdfReader(str(out))
    text = re.sub(r"\s+", " ", " ".join(p.extract_text() for p in r.pages))
    assert "De-identified report" in text and "research use only" in text
    # the study's DXA mask: whole-body area = mask pixels x pixel area (2.0 x 1.5 mm)
    mask = dxa_study.labels[0].array[0]
    assert f"Total {(mask >= 1).sum() * 0.03:.1f} " in text
    assert sum(len(p.images) for p in r.pages) >= 1  # the DXA figure
