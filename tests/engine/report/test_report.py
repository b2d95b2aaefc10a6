"""The study report (engine/report): PDF text and tables against the study's own numbers,
de-identification, images, HTML, the CLI verb.

One analytic demo study (``intus demo --analytic``) with a DXA body fit and the skel
predictor's skeleton is built once for the module (about 40 s on two loaded cores)."""
from __future__ import annotations

import io
import re
from pathlib import Path

import numpy as np
import pypdf
import pytest

from intus.engine.demo import make_demo_study
from intus.engine.report import build_report, export_report, html_text
from intus.engine.report.collect import fmt
from intus.engine.report.dxa_regions import REGIONS
from intus.engine.stats import label_stats

IDENT = {"name": "Doe^Jane", "id": "PAT-8812345", "birth_date": "19610203"}


def _text(pdf: Path) -> str:
    r = pypdf.PdfReader(str(pdf))
    return re.sub(r"\s+", " ", " ".join(p.extract_text() for p in r.pages))


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    from intus.engine.fitting.run import fit_input
    from intus.plugins.skel import SkelPredictor

    root = tmp_path_factory.mktemp("report") / "demo"
    study = make_demo_study(root)
    fit = fit_input(study, kind="dxa")
    study.fits.append(fit)
    pred = SkelPredictor().predict({"fitted_body": fit})
    pred["name"] = "skel skeleton"
    out = root.parent / "out"
    written = export_report(study, out / "report.pdf", html=True, predictions=[pred])
    return study, pred, written, _text(written["pdf"])


def _row(text: str, *cells: str) -> bool:
    return " ".join(cells) in text


def test_tables_match_the_study_numbers(fitted):
    from intus.engine.body.anny_model import anny_model
    from intus.engine.body.measure import measure_body
    from intus.engine.fitting.agreement import agreement_labelmap

    study, pred, written, text = fitted
    # tissue volumes and fractions from the label map itself
    tissues = next(lab for lab in study.labels if lab.array.shape[0] > 1)
    for r in label_stats(tissues, total=True):
        assert _row(text, r.name, str(r.voxels), fmt(r.volume_ml), fmt(r.percent_body)), r
    # body measurements of the fitted body
    fit = study.fits[0].fit
    model = anny_model()
    m = measure_body(fit.vertices, fit.faces, {k: fit.joints[j] for k, j in model.landmarks.items()},
                     waist_ring=model.waist_ring if len(model.waist_ring) >= 3 else None)
    assert _row(text, "Stature (mm)", fmt(m.stature_mm))
    assert _row(text, "Mass (kg)", fmt(m.mass_kg, 2))
    assert _row(text, "BMI (kg/m2)", fmt(m.bmi, 2))
    assert _row(text, "Volume (l)", fmt(m.volume_l, 2))
    assert _row(text, "Waist circumference (mm)", fmt(m.waist_mm))
    assert _row(text, "Hip circumference (mm)", fmt(m.hip_mm))
    assert abs(m.stature_mm - 1000 * study.dxa.height_m) < 80  # the fit's stature near the recorded height
    # DXA whole body: from the scan and its masks directly (g/cm^2 areal densities)
    dxa = study.dxa
    masks = next(lab for lab in study.labels if lab.array.shape[0] == 1).array[0]
    skin, bone = masks >= 1, masks == 2
    px = 3.0 * 3.0 / 100.0
    bmc = float(dxa.bone.array[0][bone].sum() * px)
    assert _row(text, "Total", fmt(skin.sum() * px), fmt(bone.sum() * px), fmt(bmc), fmt(bmc / (bone.sum() * px), 3))
    # every region row is there, the regions tile the body and left/right are near-symmetric
    rows = {r["region"]: r for r in build_report(study, predictions=[pred], figures=False).section("dxa").values["rows"]}
    assert set(REGIONS) <= set(rows)
    for name in REGIONS + ("Android", "Gynoid"):
        r = rows[name]
        assert _row(text, name, fmt(r["area_cm2"]), fmt(r["bone_area_cm2"]), fmt(r["bmc_g"])), name
        assert r["area_cm2"] > 0 and r["bmc_g"] > 0
    assert sum(rows[n]["pixels"] for n in REGIONS) == int(skin.sum())
    for limb in ("Arm", "Leg"):
        a, b = rows[f"{limb} L"]["area_cm2"], rows[f"{limb} R"]["area_cm2"]
        assert abs(a - b) / b < 0.05  # the demo phantom is symmetric
        assert f"{limb}s L - R {a - b:.1f} (" in text
    # agreement figures
    meas = agreement_labelmap(study.fits[0], dxa).provenance["measured"]
    assert _row(text, fmt(fit.iou, 3), fmt(meas["iou"], 3), str(meas["model_only_px"]), str(meas["mask_only_px"]))
    # skeleton measures from the prediction's joint centres
    j = pred["joint_centres"]
    thigh = float(np.linalg.norm(np.asarray(j["hip_l"]) - np.asarray(j["walker_knee_l"])))
    assert _row(text, "Thigh (hip - knee) L", fmt(thigh))
    hips = float(np.linalg.norm(np.asarray(j["hip_l"]) - np.asarray(j["hip_r"])))
    assert _row(text, "Hip joint breadth", fmt(hips))
    assert _row(text, "hip_l", *(fmt(float(c)) for c in j["hip_l"]))
    # the predicted bones projected on the DXA against its bone mask
    from intus.engine.mesh_slicing import projected_silhouette

    sil = np.zeros(skin.shape, bool)
    for mesh in pred["bone_meshes"]:
        sil |= projected_silhouette(mesh.vertices, mesh.faces, dxa.geometry, skin.shape)
    dice = 2 * np.count_nonzero(sil & bone) / (sil.sum() + bone.sum())
    assert 0.4 < dice < 1.0
    assert f"bone mask Dice IoU Hausdorff (mm) Bone mask {dice:.3f} " in text
    # fit quality and provenance
    assert _row(text, "IoU with the skin mask", fmt(fit.iou, 3))
    assert "Flagged no" in text
    from intus.engine.atomic import sha256_file
    from intus.engine.body.cache import anny_cache_file
    from intus.engine.report.collect import intus_version

    assert f"Intus version {intus_version()}" in text
    digest = sha256_file(anny_cache_file())
    assert digest in text.replace(" ", "")
    # research use only, on every page
    r = pypdf.PdfReader(str(written["pdf"]))
    assert all("research use only" in p.extract_text() for p in r.pages)


def test_images_are_in_the_pdf_and_the_html(fitted):
    from PIL import Image as PilImage

    study, pred, written, _ = fitted
    r = pypdf.PdfReader(str(written["pdf"]))
    images = [im for p in r.pages for im in p.images]
    assert len(images) >= 3  # DXA + agreement, MRI slices, 3-D body and bones
    for im in images:
        pic = PilImage.open(io.BytesIO(im.data))
        assert pic.size[0] > 200 and pic.size[1] > 200
        arr = np.asarray(pic.convert("L"), float)
        assert arr.std() > 5  # not a blank image
    html = written["html"].read_text()
    assert html.count("data:image/png;base64,") == len(images)


def test_html_has_the_same_numbers(fitted):
    study, pred, written, text = fitted
    html = written["html"].read_text()
    rep = build_report(study, predictions=[pred], figures=False)
    from markupsafe import escape  # Jinja2's escaping

    n = 0
    for sec in rep.sections:
        if sec.key == "provenance":  # holds the creation time, which differs between runs
            continue
        for t in sec.tables:
            for row in t.rows:
                for cell in row:
                    assert str(escape(cell)) in html, cell
                    n += 1
    assert n > 100
    assert "For research use only" in html


def _dicom_dxa(study, folder: Path) -> Path:
    from intus.engine.io.dicom_write import write_dxa

    write_dxa(study.dxa, folder, patient=IDENT)
    return folder


def test_deidentified_by_default_and_identify_adds_the_identifiers(fitted, tmp_path):
    from intus.app.cli import main

    study, _, written, text = fitted
    src = _dicom_dxa(study, tmp_path / "dicom")
    ids = ("Doe", "Jane", IDENT["id"], IDENT["birth_date"], "1961")
    assert main(["report", str(src), "--out", str(tmp_path / "anon.pdf"), "--html", "-q"]) == 0
    anon = _text(tmp_path / "anon.pdf")
    raw = (tmp_path / "anon.pdf").read_bytes() + (tmp_path / "anon.html").read_bytes()
    for s in ids:
        assert s not in anon and s.encode() not in raw, s
    assert "De-identified report" in anon and "Total" in anon
    assert "BMC and BMD are not reported" in anon  # secondary-capture DICOM: units unknown
    assert main(["report", str(src), "--out", str(tmp_path / "named.pdf"), "--identify", "-q"]) == 0
    named = _text(tmp_path / "named.pdf")
    assert "Name Doe^Jane" in named and f"Patient ID {IDENT['id']}" in named
    assert f"Birth date {IDENT['birth_date']}" in named
    # the demo study's own DICOM identifiers (its files) stay out of its de-identified report
    assert "Demo^Phantom" not in text and "INTUSDEMO" not in text and study.name not in text
    rep = build_report(study, identify=True, figures=False)
    assert rep.section("subject").values["PatientID"] == "INTUSDEMO0000"
    assert "INTUSDEMO0000" in html_text(rep)


def test_report_without_a_fit_says_what_is_missing(fitted, tmp_path):
    from intus.engine.study import Study

    study = fitted[0]
    bare = Study(name="bare", images=study.images, labels=study.labels, dxa=study.dxa)
    rep = build_report(bare, figures=False)
    dxa = rep.section("dxa")
    assert [r["region"] for r in dxa.values["rows"]] == ["Total"]
    assert any("need one" in p for p in dxa.paragraphs)
    assert rep.section("body") is None and rep.section("skeleton") is None


def test_the_studys_own_skeleton_prediction_is_reported(fitted):
    from intus.engine.prediction import Prediction
    from intus.engine.study import Study

    study, pred, _, _ = fitted
    res = {k: v for k, v in pred.items() if k != "name"}
    held = Study(name="held", dxa=study.dxa, labels=study.labels, fits=study.fits,
                 predictions=[Prediction.of("skel", res, name="skel (held)")])
    rep = build_report(held, figures=False)
    seg = rep.section("skeleton").values["skel (held)"]["segments_mm"]
    j = pred["joint_centres"]
    assert seg["Thigh (hip - knee) R"] == pytest.approx(float(np.linalg.norm(np.asarray(j["hip_r"]) - np.asarray(j["walker_knee_r"]))))


def test_label_maps_on_one_grid_are_reported_side_by_side(fitted):
    from intus.engine.labels import LabelMap
    from intus.engine.study import Study

    study = fitted[0]
    truth = next(lab for lab in study.labels if lab.array.shape[0] > 1)
    seg = truth.array.copy()
    sat = truth.table.by_name("SAT").value
    lt = truth.table.by_name("LT").value
    seg[::2][seg[::2] == sat] = lt  # a "segmentation" that misses half the SAT slices
    other = LabelMap(seg, truth.geometry, truth.table, name="Segmentation")
    rep = build_report(Study(name="two", labels=[truth, other]), figures=False)
    table = rep.section("tissues").tables[-1]
    rows = {r[0]: r for r in table.rows}
    ml = float(np.prod(truth.geometry.spacing)) / 1000.0
    a, b = (truth.array == sat), (seg == sat)
    assert rows["SAT"][1:] == [fmt(a.sum() * ml), fmt(b.sum() * ml), fmt((b.sum() - a.sum()) * ml),
                               fmt(2 * np.count_nonzero(a & b) / (a.sum() + b.sum()), 3)]
    assert rows["BT"][3:] == [fmt(0.0), fmt(1.0, 3)]


def test_a_tissue_prediction_on_another_grid_is_compared_with_the_segmentation(fitted):
    """HIT's predicted label map (a prediction the study holds, here on a grid twice as fine
    along x) is reported beside the segmentation: volumes, difference and Dice on the
    segmentation's grid."""
    from intus.engine.geometry import Geometry
    from intus.engine.labels import LabelMap
    from intus.engine.prediction import Prediction
    from intus.engine.study import Study

    study = fitted[0]
    truth = next(lab for lab in study.labels if lab.array.shape[0] > 1)
    g = truth.geometry
    shift = np.asarray(g.direction, float) @ np.array([-g.spacing[0] / 4, 0.0, 0.0])  # fine voxel centres
    fine = Geometry(origin=np.asarray(g.origin) + shift, spacing=(g.spacing[0] / 2, g.spacing[1], g.spacing[2]),
                    direction=g.direction)
    arr = np.repeat(truth.array, 2, axis=2)  # (k, j, i): i along x, each voxel split in two
    pred = LabelMap(arr, fine, truth.table, name="HIT tissues")
    held = Study(name="hit", labels=[truth], predictions=[Prediction.of("hit", {"label_map": pred}, name="hit")])
    rep = build_report(held, figures=False)
    table = rep.section("tissues").tables[-1]
    assert table.title == "HIT tissues against " + truth.name
    rows = {r[0]: r for r in table.rows}
    ml = float(np.prod(g.spacing)) / 1000.0
    sat = truth.table.by_name("SAT").value
    v = np.count_nonzero(truth.array == sat) * ml
    assert rows["SAT"][1:] == [fmt(v), fmt(v), fmt(0.0), fmt(1.0, 3)]


def test_an_osso_prediction_reports_its_agreement_and_map(fitted, tmp_path):
    """The OSSO section: the thesis's agreement figures refined and before refinement, from
    the prediction's metrics, and the agreement map drawn with its legend (a figure in the PDF)."""
    from intus.engine.osso.metrics import agreement_labelmap, projection_metrics
    from intus.engine.prediction import Prediction
    from intus.engine.study import Study

    study = fitted[0]
    dxa = study.dxa
    ny, nx = dxa.bone.array.shape[1:]
    mb = np.zeros((ny, nx), bool)
    mb[ny // 4: ny // 2, nx // 3: nx // 2] = True
    p = np.zeros_like(mb)
    p[ny // 4 + 5: ny // 2 + 5, nx // 3: nx // 2 + 3] = True
    sp = dxa.pixel_spacing_mm
    after, before = projection_metrics(p, mb, sp), projection_metrics(p[::-1], mb, sp)
    agree = agreement_labelmap(p, mb, dxa.geometry)
    res = {"label_map": [agree], "metrics": {**after, "unrefined": before}}
    held = Study(name="osso", dxa=dxa, predictions=[Prediction.of("osso", res, name="osso")])
    rep = build_report(held, figures=True)
    sec = rep.section("osso")
    rows = {r[0]: r for r in sec.tables[0].rows}
    key = "Bone mask covered by the projection, intersection ratio (%)"
    assert rows[key][1:] == [fmt(after["intersection_ratio"]), fmt(before["intersection_ratio"])]
    assert rows["Dice"][1] == fmt(after["dice"], 3)
    assert len(sec.figures) == 1 and sec.figures[0].png[:8] == b"\x89PNG\r\n\x1a\n"
    text = _text(export_report(held, tmp_path / "osso.pdf")["pdf"])
    assert _row(text, key, fmt(after["intersection_ratio"]), fmt(before["intersection_ratio"]))
