"""Write a :class:`~.model.Report` as PDF (reportlab) or HTML (Jinja2, figures inlined).

Both carry the same text, tables and figures; every page of the PDF says "research use only"
in its footer. Files are written atomically (:mod:`engine.atomic`).
"""
from __future__ import annotations

import base64
import io
from pathlib import Path

from ..atomic import write_bytes_atomic
from ..errors import InputError
from .model import Report

_HTML = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{{ r.title }}</title>
<style>
body{font-family:sans-serif;max-width:60em;margin:2em auto;color:#222}
table{border-collapse:collapse;margin:.5em 0 1em}td,th{border:1px solid #bbb;padding:2px 6px;font-size:90%}
th{background:#eee}td.num{text-align:right}.notice{border:2px solid #c00;padding:.5em;color:#900}
figure img{max-width:100%}caption{font-weight:bold;text-align:left}
</style></head><body>
<h1>{{ r.title }}</h1>
<p>Created {{ r.created }} &middot; {{ "identified" if r.identified else "de-identified" }}</p>
<p class="notice">{{ r.notice }}</p>
{% for s in r.sections %}<h2>{{ s.title }}</h2>
{% for p in s.paragraphs %}<p>{{ p }}</p>
{% endfor %}{% for t in s.tables %}<table><caption>{{ t.title }}</caption>
<tr>{% for c in t.columns %}<th>{{ c }}</th>{% endfor %}</tr>
{% for row in t.rows %}<tr>{% for c in row %}<td>{{ c }}</td>{% endfor %}</tr>
{% endfor %}</table>{% if t.note %}<p><small>{{ t.note }}</small></p>{% endif %}
{% endfor %}{% for f in s.figures %}<figure><img alt="{{ f.caption }}" src="data:image/png;base64,{{ b64(f.png) }}">
<figcaption>{{ f.caption }}</figcaption></figure>
{% endfor %}{% endfor %}
<p class="notice">{{ r.notice }}</p>
</body></html>
"""


def html_text(report: Report) -> str:
    """The report as one self-contained HTML page (figures as data URIs; text escaped)."""
    import jinja2

    env = jinja2.Environment(autoescape=True, undefined=jinja2.StrictUndefined)
    return env.from_string(_HTML).render(r=report, b64=lambda b: base64.b64encode(b).decode("ascii"))


def _write_report(path: str | Path, data: bytes) -> Path:
    """Write the report's bytes atomically; an OS error becomes an InputError naming ``path``."""
    path = Path(path)
    try:
        write_bytes_atomic(path, data)
    except OSError as exc:
        raise InputError(f"cannot write the report ({exc.strerror or exc})", path) from exc
    return path


def write_html(report: Report, path: str | Path) -> Path:
    """Write the report as one self-contained HTML file (figures inlined)."""
    return _write_report(path, html_text(report).encode("utf-8"))


def pdf_bytes(report: Report) -> bytes:
    """The report as a PDF (A4, reportlab platypus)."""
    from reportlab.lib import colors
    from reportlab.lib.pagesizes import A4
    from reportlab.lib.styles import getSampleStyleSheet
    from reportlab.lib.units import mm
    from reportlab.platypus import Image, KeepTogether, Paragraph, SimpleDocTemplate, Spacer, Table, TableStyle
    from xml.sax.saxutils import escape

    styles = getSampleStyleSheet()
    small = styles["BodyText"].clone("small", fontSize=7, leading=8.5)
    cell = styles["BodyText"].clone("cell", fontSize=7, leading=8.5)
    notice = styles["BodyText"].clone("notice", textColor=colors.HexColor("#990000"), fontSize=8)
    story: list = [Paragraph(escape(report.title), styles["Title"]),
                   Paragraph(f"Created {escape(report.created)} - "
                             f"{'identified' if report.identified else 'de-identified'}", styles["BodyText"]),
                   Paragraph(escape(report.notice), notice), Spacer(1, 4 * mm)]
    width = A4[0] - 30 * mm
    for sec in report.sections:
        story.append(Paragraph(escape(sec.title), styles["Heading2"]))
        for p in sec.paragraphs:
            story.append(Paragraph(escape(p), styles["BodyText"]))
        for t in sec.tables:
            data = [[Paragraph(f"<b>{escape(c)}</b>", cell) for c in t.columns]]
            data += [[Paragraph(escape(c), cell) for c in row] for row in t.rows]
            tab = Table(data, repeatRows=1, hAlign="LEFT",
                        colWidths=None if len(t.columns) > 3 else [width / max(len(t.columns), 1) * 0.8] * len(t.columns))
            tab.setStyle(TableStyle([("GRID", (0, 0), (-1, -1), 0.3, colors.grey),
                                     ("BACKGROUND", (0, 0), (-1, 0), colors.HexColor("#eeeeee")),
                                     ("VALIGN", (0, 0), (-1, -1), "TOP")]))
            block = [Paragraph(f"<b>{escape(t.title)}</b>", styles["BodyText"]), tab]
            if t.note:
                block.append(Paragraph(escape(t.note), small))
            story.append(KeepTogether(block) if len(t.rows) < 30 else block[0])
            if len(t.rows) >= 30:
                story.extend(block[1:])
            story.append(Spacer(1, 2 * mm))
        for f in sec.figures:
            img = Image(io.BytesIO(f.png))
            scale = min(f.width_mm * mm, width) / img.imageWidth
            img.drawWidth, img.drawHeight = img.imageWidth * scale, img.imageHeight * scale
            if img.drawHeight > 200 * mm:
                s = 200 * mm / img.drawHeight
                img.drawWidth, img.drawHeight = img.drawWidth * s, img.drawHeight * s
            story.append(KeepTogether([img, Paragraph(escape(f.caption), small)]))
    story.append(Spacer(1, 4 * mm))
    story.append(Paragraph(escape(report.notice), notice))

    def footer(canvas, doc) -> None:  # type: ignore[no-untyped-def]
        canvas.saveState()
        canvas.setFont("Helvetica", 7)
        canvas.drawString(15 * mm, 8 * mm, f"Intus report - research use only - page {doc.page}")
        canvas.restoreState()

    buf = io.BytesIO()
    doc = SimpleDocTemplate(buf, pagesize=A4, leftMargin=15 * mm, rightMargin=15 * mm, topMargin=15 * mm,
                            bottomMargin=15 * mm, title=report.title, author="Intus")
    doc.build(story, onFirstPage=footer, onLaterPages=footer)
    return buf.getvalue()


def write_pdf(report: Report, path: str | Path) -> Path:
    """Write the report as a PDF."""
    return _write_report(path, pdf_bytes(report))
