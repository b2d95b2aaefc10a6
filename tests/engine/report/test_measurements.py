"""The report's "Measurements" section: the clinician's rulers, angles and landmark points saved
with a study come back in the PDF and the HTML (kind, name, value with its unit, the scan and
slice plane, the points), computed from the saved points."""
from __future__ import annotations

import re

import numpy as np
import pypdf
import pytest

from intus.engine.measurements import Measurement, angle_deg, distance_mm
from intus.engine.report import build_report, export_report
from intus.engine.report.collect import measurement_plane
from intus.engine.study import Study


def _measurements():
    return [Measurement("distance", "Femur length R", [[-80.0, 12.5, 420.0], [-95.0, 12.5, 0.5]], space="volume"),
            Measurement("angle", "Knee angle", [[10.0, -5.0, 40.0], [12.0, 20.0, 40.0], [60.0, 30.0, 40.0]]),
            Measurement("point", "F-1", [[1.25, -2.0, 3.0]], space="volume"),
            Measurement("distance", "Bi-iliac", [[-140.0, 0.0, 980.0], [150.0, 0.0, 985.0]], space="dxa"),
            Measurement("distance", "Oblique", [[0.0, 0.0, 0.0], [10.0, 20.0, 30.0]])]


def test_the_measurements_saved_with_a_study_are_a_table_in_the_pdf_and_the_html(tmp_path):
    study = Study(name="measured", measurements=_measurements())
    folder = study.save(tmp_path / "study")
    written = export_report(folder, tmp_path / "report.pdf", html=True)
    reopened = Study.load(folder)
    sec = build_report(reopened, figures=False).section("measurements")
    assert sec is not None and len(sec.tables) == 1
    rows = sec.tables[0].rows
    assert [r[1] for r in rows] == ["Femur length R", "Knee angle", "F-1", "Bi-iliac", "Oblique"]
    ms = _measurements()
    femur = distance_mm(*ms[0].points)
    knee = angle_deg(*ms[1].points)
    assert rows[0][:4] == ["Distance", "Femur length R", f"{femur:.1f} mm", "coronal slice y = 12.5 mm"]
    assert rows[1][:4] == ["Angle", "Knee angle", f"{knee:.1f} deg", "axial slice z = 40.0 mm"]
    assert rows[2] == ["Landmark point", "F-1", "-", "volume", "1.2, -2.0, 3.0"]  # %.1f: 1.25 to even
    assert rows[3][2:4] == [f"{np.hypot(290.0, 5.0):.1f} mm", "DXA (coronal projection)"]
    assert rows[4][3] == "volume (3-D)"
    assert sec.values["measurements"][0]["value"] == pytest.approx(femur, abs=1e-4)
    # the same rows in the PDF and the HTML
    pdf = re.sub(r"\s+", " ", " ".join(p.extract_text() for p in pypdf.PdfReader(str(written["pdf"])).pages))
    html = written["html"].read_text()
    for r in rows:
        for cell in r[1:3]:
            assert cell in pdf and cell in html
    assert "Measurements" in pdf and f"{knee:.1f} deg" in pdf
    # nothing measured: no section
    assert build_report(Study(name="bare"), figures=False).section("measurements") is None


def test_the_plane_of_a_measurement_is_the_slice_its_points_share():
    vertical = Measurement("distance", "v", [[5.0, 7.0, 0.0], [5.0, 7.0, 100.0]])  # on a coronal and a sagittal slice
    assert measurement_plane(vertical) == "coronal slice y = 7.0 mm / sagittal slice x = 5.0 mm"
    assert measurement_plane(Measurement("point", "p", [[1.0, 2.0, 3.0]], space="dxa")) == "DXA (coronal projection)"
