"""File > Export report: the open study's report written through the job runner."""
from __future__ import annotations

import re

import pypdf


def _answer_dialog(monkeypatch, path: str, html: bool = False, identify: bool = False) -> list[dict]:
    """The report dialog answers with ``path`` and the options; returns what it showed first."""
    from PySide6.QtWidgets import QDialog

    from intus.app.dialogs import ReportDialog

    shown = []

    def exec_(d):
        shown.append({"identify": d.identify_box.isChecked(), "html": d.html_box.isChecked(),
                      "warning": d.warning.isVisibleTo(d)})
        d.path_edit.setText(path)
        d.html_box.setChecked(html)
        d.identify_box.setChecked(identify)
        shown.append({"warning": d.warning.isVisibleTo(d)})
        return QDialog.Accepted

    monkeypatch.setattr(ReportDialog, "exec", exec_)
    return shown


def test_export_report_writes_a_deidentified_pdf_of_the_open_study(window, qtbot, tmp_path, dxa_study, monkeypatch):
    win = window
    win.set_study(dxa_study)
    assert win.act_export_report in win.menuBar().actions()[0].menu().actions()
    out = tmp_path / "study report.pdf"
    shown = _answer_dialog(monkeypatch, str(tmp_path / "study report"))  # ".pdf" is added
    win.act_export_report.trigger()  # the menu action: asks for the file and options, runs the job
    assert shown and shown[0] == {"identify": False, "html": False, "warning": False}
    qtbot.waitUntil(lambda: not win.runner.active and out.exists(), timeout=60000)
    assert not [n for n in win.notifications if n[0] == "error"], win.notifications
    r = pypdf.PdfReader(str(out))
    text = re.sub(r"\s+", " ", " ".join(p.extract_text() for p in r.pages))
    assert "De-identified report" in text and "research use only" in text
    # the study's DXA mask: whole-body area = mask pixels x pixel area (2.0 x 1.5 mm)
    mask = dxa_study.labels[0].array[0]
    assert f"Total {(mask >= 1).sum() * 0.03:.1f} " in text
    assert sum(len(p.images) for p in r.pages) >= 1  # the DXA figure


def test_export_report_with_html_and_identify_options(window, qtbot, tmp_path, dxa_study, monkeypatch):
    from PySide6.QtWidgets import QDialog

    from intus.app.dialogs import ReportDialog

    win = window
    win.set_study(dxa_study)
    out = tmp_path / "named.pdf"
    shown = _answer_dialog(monkeypatch, str(out), html=True, identify=True)
    assert win.export_report() is not None
    assert shown[1] == {"warning": True}  # ticking Identify shows the warning
    qtbot.waitUntil(lambda: not win.runner.active and out.exists(), timeout=60000)
    assert not [n for n in win.notifications if n[0] == "error"], win.notifications
    pdf = re.sub(r"\s+", " ", " ".join(p.extract_text() for p in pypdf.PdfReader(str(out)).pages))
    html = out.with_suffix(".html").read_text(encoding="utf-8")
    assert "Identified report" in pdf and "De-identified report" not in pdf
    assert "Identified report" in html and "research use only" in html
    mask = dxa_study.labels[0].array[0]
    assert f"{(mask >= 1).sum() * 0.03:.1f}" in html  # the same whole-body area as the PDF
    # cancelling the dialog writes nothing
    monkeypatch.setattr(ReportDialog, "exec", lambda d: QDialog.Rejected)
    assert win.export_report() is None
