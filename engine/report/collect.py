"""Collect a study's numbers into report sections (no Qt, no rendering).

Sections, in order (each builder returns ``None`` when the study has nothing for it, so a new
result kind, e.g. OSSO or HIT predictions, is one more builder in :data:`SECTION_BUILDERS`):

* ``subject``: sex, age, height and weight from the scans; name, patient ID and birth date
  only with ``identify=True`` (read then from the source DICOM files the study lists under
  ``files`` or given as ``sources``; de-identified reports never read them);
* ``scans``: each volume and DXA scan with its grid (shape, spacing mm, origin LPS mm);
* ``dxa``: the vendor-style region table (:mod:`.dxa_regions`) and the DXA figures;
* ``body``: measurements of each fitted body (:func:`engine.body.measure.measure_body`);
* ``tissues``: per-label volumes (ml) and fractions (% of body) of each 3-D label map
  (:func:`engine.stats.label_stats`), the 3-D label maps of the study's predictions (HIT's
  tissues) after the study's own, and each map beside the first with their difference and
  Dice (a map on another grid laid on the first's: :func:`engine.stats.compare_labels`);
* ``skeleton``: segment lengths, breadths and joint centres of a skeleton prediction, and its
  bones projected on the DXA against the bone mask (Dice, IoU, Hausdorff distance), and the
  corrections made by hand (:func:`corrections_table`; also a row under provenance);
* ``osso``: each OSSO prediction's agreement with the DXA bone mask (:data:`OSSO_METRICS`,
  refined and before the refinement) and its agreement map drawn with its legend;
* ``measurements``: the clinician's rulers, angles and landmark points saved with the study
  (:mod:`engine.measurements`): kind, name, value with its unit, the scan and slice plane it
  was made on, its points (LPS mm);
* ``quality``: each fit's metrics and the flags raised;
* ``provenance``: Intus version, methods, parameters, model files with SHA-256.

Number formats: lengths mm 1 decimal; volumes ml 1 decimal; litres, kg, BMI 2 decimals
(``%.2f``); percentages 1 decimal; areas cm² 1 decimal; BMC g 1 decimal; BMD g/cm² 3 decimals;
IoU and Dice 3 decimals.
"""
from __future__ import annotations

import importlib.metadata
import logging
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ..jobs import CancelToken, Progress, no_progress
from ..labels import LabelMap
from ..study import Study
from .context import (ReportContext, bone_silhouette, dxa_fit, dxa_masks_of, dxa_regions_of, fit_landmarks,  # noqa: F401
                      fmt)
from .model import Report, Section, Table

log = logging.getLogger(__name__)






# -- subject ---------------------------------------------------------------------------------
IDENTIFYING = ("PatientName", "PatientID", "PatientBirthDate")


def _dicom_files(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    if path.is_dir():
        return sorted(p for p in path.rglob("*") if p.is_file())[:50]
    return []


def read_identity(sources: Sequence[Path]) -> dict[str, str]:
    """PatientName, PatientID and PatientBirthDate from the first readable DICOM file of
    ``sources`` (files or folders); empty when none has them."""
    import pydicom

    for src in sources:
        for f in _dicom_files(Path(src)):
            try:
                ds = pydicom.dcmread(f, stop_before_pixels=True, specific_tags=list(IDENTIFYING))
            except Exception:  # not DICOM (NIfTI, JSON...): try the next file
                continue
            out = {k: str(ds.get(k, "") or "") for k in IDENTIFYING}
            if any(out.values()):
                return out
    return {}


def _study_sources(study: Study) -> list[Path]:
    if study.root is None:
        return []
    return [study.root / v for v in study.files.values() if isinstance(v, str)]


def subject_section(ctx: ReportContext) -> Section:
    s = ctx.study
    rows: list[list[str]] = []
    values: dict[str, Any] = {}
    if ctx.identify:
        ident = read_identity(ctx.sources + _study_sources(s))
        names = {"PatientName": "Name", "PatientID": "Patient ID", "PatientBirthDate": "Birth date"}
        for k, label in names.items():
            rows.append([label, ident.get(k) or "not recorded"])
        rows.append(["Study", s.name])
        values.update(ident)
    dxa = s.dxa
    md: dict[str, Any] = {}
    for im in s.images:
        md.update({k: v for k, v in im.metadata.items() if k.startswith("patient_")})
    sex = (dxa.sex if dxa else None) or md.get("patient_sex")
    age = (dxa.metadata.get("patient_age") if dxa else None) or md.get("patient_age")
    height = (dxa.height_m if dxa else None) or md.get("patient_height_m")
    weight = (dxa.weight_kg if dxa else None) or md.get("patient_weight_kg")
    rows.append(["Sex", {"F": "female", "M": "male", "O": "other"}.get(str(sex), "not recorded")])
    rows.append(["Age", str(age) if age else "not recorded"])
    rows.append(["Height (recorded, m)", fmt(height, 2) if height else "not recorded"])
    rows.append(["Weight (recorded, kg)", fmt(weight, 1) if weight else "not recorded"])
    values.update(sex=sex, age=age, height_m=height, weight_kg=weight)
    para = ("Identified report: it holds the subject's name, ID and birth date; handle it as "
            "personal health information." if ctx.identify else
            "De-identified report: no name, patient ID, birth date or study name "
            "(intus report --identify adds them).")
    return Section("subject", "Subject", [para], [Table("Subject", ["Item", "Value"], rows)], values=values)


# -- scans -----------------------------------------------------------------------------------
def _vec(v: Any, digits: int = 2) -> str:
    return " x ".join(fmt(float(x), digits) for x in v)


def scans_section(ctx: ReportContext) -> Section | None:
    s = ctx.study
    rows = []
    for im in s.images:
        g = im.geometry
        rows.append([im.name, im.modality or "-", _vec(im.shape[::-1], 0), _vec(g.spacing), _vec(g.origin, 1)])
    if s.dxa is not None:
        g = s.dxa.geometry
        rows.append(["DXA (soft tissue + bone)", "DXA", _vec(s.dxa.soft.shape[1:][::-1], 0),
                     _vec(s.dxa.pixel_spacing_mm[::-1]), _vec(g.origin, 1)])
    for lab in s.labels:
        g = lab.geometry
        rows.append([f"{lab.name} (labels)", "labels", _vec(lab.array.shape[::-1], 0), _vec(g.spacing), _vec(g.origin, 1)])
    if not rows:
        return None
    t = Table("Scans and their grids", ["Item", "Kind", "Size (i x j x k)", "Spacing (mm)", "Origin (LPS mm)"], rows,
              note="World frame: DICOM patient coordinates (LPS), mm. DXA: columns to the patient's left, rows inferior.")
    return Section("scans", "Scans", tables=[t])


# -- fitted bodies ---------------------------------------------------------------------------


def body_measurements(ctx: ReportContext, result: Any) -> Any:
    """:class:`engine.body.measure.BodyMeasurements` of a fitted body (cached per fit)."""
    from ..body.measure import measure_body

    key = ("measure", id(result))
    if key not in ctx.cache:
        fit = result.fit
        model = ctx.body_model(fit.model_name)
        ring = getattr(model, "waist_ring", None) if model is not None else None
        ring = ring if ring is not None and len(ring) >= 3 else None
        ctx.cache[key] = measure_body(fit.vertices, fit.faces, fit_landmarks(ctx, fit), waist_ring=ring)
    return ctx.cache[key]


def body_section(ctx: ReportContext) -> Section | None:
    if not ctx.study.fits:
        return None
    sec = Section("body", "Body measurements (fitted body)",
                  ["Measured on the fitted body model's surface: stature along the superior axis, volume "
                   "enclosed by the mesh, mass at 985 kg/m3, circumferences as tape (convex hull) lengths."])
    for r in ctx.study.fits:
        m = body_measurements(ctx, r)
        rows = [["Stature (mm)", fmt(m.stature_mm)], ["Mass (kg)", fmt(m.mass_kg, 2)], ["BMI (kg/m2)", fmt(m.bmi, 2)],
                ["Volume (l)", fmt(m.volume_l, 2)], ["Chest circumference (mm)", fmt(m.chest_mm)],
                ["Waist circumference (mm)", fmt(m.waist_mm)], ["Hip circumference (mm)", fmt(m.hip_mm)]]
        for side in ("L", "R"):
            rows.append([f"Thigh circumference {side} (mm)", fmt(m.thigh_mm.get(side))])
            rows.append([f"Upper-arm circumference {side} (mm)", fmt(m.upper_arm_mm.get(side))])
        for k, v in sorted(m.segments_mm.items()):
            rows.append([f"{k.replace('_', ' ')} (mm)", fmt(v)])
        sec.tables.append(Table(f"{r.name} ({r.kind} fit)", ["Measurement", "Value"], rows))
        sec.values[r.name] = m.to_dict()
    return sec


# -- tissues ---------------------------------------------------------------------------------
def prediction_results(study: Study, predictor: str | None = None) -> list[tuple[str, Mapping[str, Any]]]:
    """``(name, result)`` of the predictions a study holds (all, or those of ``predictor``)."""
    out: list[tuple[str, Mapping[str, Any]]] = []
    for p in getattr(study, "predictions", None) or []:
        res = getattr(p, "result", p)
        if isinstance(res, Mapping) and (predictor is None or getattr(p, "predictor", None) == predictor):
            out.append((str(getattr(p, "name", predictor or "prediction")), res))
    return out


def _volume_maps(study: Study) -> list[LabelMap]:
    """The study's 3-D label maps, then the 3-D label maps its predictions hold (HIT's tissues),
    so a prediction is compared with the segmentation it stands beside."""
    maps = [lab for lab in study.labels if lab.array.shape[0] > 1]
    for _, res in prediction_results(study):
        lab = res.get("label_map")
        if isinstance(lab, LabelMap) and lab.array.shape[0] > 1 and all(lab is not m for m in maps):
            maps.append(lab)
    return maps


def _comparison_rows(base: LabelMap, other: LabelMap) -> list[list[str]]:
    """Per label of ``base`` (matched by name): its volume (ml) in both maps, the difference and
    Dice; ``other`` laid on ``base``'s grid (:func:`engine.stats.compare_labels`) when the grids
    differ."""
    same = other.array.shape == base.array.shape and other.geometry.isclose(base.geometry, tol=1e-3)
    if not same:
        from ..stats import compare_labels

        agr, _ = compare_labels(other, base)
        by_name = {a.name: a for a in agr}
        return [[t.name, fmt(a.reference_ml), fmt(a.volume_ml), fmt(a.difference_ml), fmt(a.dice, 3)]
                for t in base.table if (a := by_name.get(t.name)) is not None]
    rows = []
    unit = float(np.prod(base.geometry.spacing)) / 1000.0
    for t in base.table:
        o = next((x for x in other.table if x.name == t.name), None)
        if o is None:
            continue
        a, b = base.array == t.value, other.array == o.value
        va, vb = a.sum() * unit, b.sum() * unit
        rows.append([t.name, fmt(va), fmt(vb), fmt(vb - va), fmt(mask_agreement(a, b)["dice"], 3)])
    return rows


def tissues_section(ctx: ReportContext) -> Section | None:
    from ..stats import label_stats

    maps = _volume_maps(ctx.study)
    if not maps:
        return None
    sec = Section("tissues", "Tissue volumes and fractions",
                  ["Per label: volume = voxels x voxel volume (ml); % of body = share of all labelled voxels."])
    for lab in maps:
        rows = label_stats(lab, total=True)
        sec.tables.append(Table(lab.name, ["Label", "Voxels", "Volume (ml)", "% of body"],
                                [[r.name, str(r.voxels), fmt(r.volume_ml), fmt(r.percent_body)] for r in rows]))
        sec.values[lab.name] = {r.name: {"voxels": r.voxels, "volume_ml": r.volume_ml, "percent_body": r.percent_body}
                                for r in rows}
    base = maps[0]
    for other in maps[1:]:
        rows = _comparison_rows(base, other)
        if rows:
            sec.tables.append(Table(f"{other.name} against {base.name}",
                                    ["Label", f"{base.name} (ml)", f"{other.name} (ml)", "Difference (ml)", "Dice"], rows))
    return sec


# -- DXA -------------------------------------------------------------------------------------






def dxa_section(ctx: ReportContext) -> Section | None:
    from .dxa_regions import calibrated, region_rows

    dxa = ctx.study.dxa
    if dxa is None:
        return None
    skin, bone, src = dxa_masks_of(ctx, dxa)
    sec = Section("dxa", "DXA whole body", [f"Skin and bone masks: {src}."])
    regions = dxa_regions_of(ctx)
    cal = calibrated(dxa)
    if regions is None:
        sec.paragraphs.append("No DXA body fit in the study: the regions (arms, legs, trunk, head, android, "
                              "gynoid) need one (intus fit STUDY --kind dxa); only the whole body is reported.")
        from .dxa_regions import DxaRegions, REGIONS, EXTRA_REGIONS

        empty = np.zeros_like(skin)
        rows = [r for r in region_rows(dxa, DxaRegions({n: empty for n in REGIONS + EXTRA_REGIONS}, 0, 0, ""),
                                       skin, bone) if r.region == "Total"]
    else:
        sec.paragraphs.append(f"Regions: {regions.method} (lines drawn on the image).")
        rows = region_rows(dxa, regions, skin, bone)
    if not cal:
        sec.paragraphs.append("The scan does not carry calibrated areal densities (g/cm2): BMC and BMD are not "
                              "reported.")
    cols = ["Region", "Area (cm2)", "Bone area (cm2)", "BMC (g)", "BMD (g/cm2)", "Soft tissue (g)"]
    body = [[r.region, fmt(r.area_cm2), fmt(r.bone_area_cm2), fmt(r.bmc_g), fmt(r.bmd_g_cm2, 3), fmt(r.soft_g)]
            for r in rows]
    sec.tables.append(Table("Regions", cols, body))
    by = {r.region: r for r in rows}
    diff = []
    for limb in ("Arm", "Leg"):
        a, b = by.get(f"{limb} L"), by.get(f"{limb} R")
        if a is None or b is None:
            continue

        def d(x: float | None, y: float | None, digits: int = 1) -> str:
            if x is None or y is None:
                return "-"
            pct = 100.0 * (x - y) / y if y else float("nan")
            return f"{x - y:.{digits}f} ({fmt(pct)} %)"

        diff.append([f"{limb}s L - R", d(a.area_cm2, b.area_cm2), d(a.bone_area_cm2, b.bone_area_cm2),
                     d(a.bmc_g, b.bmc_g), d(a.bmd_g_cm2, b.bmd_g_cm2, 3), d(a.soft_g, b.soft_g)])
    if diff:
        sec.tables.append(Table("Left / right differences", cols, diff, note="L - R, and in % of the right side."))
    sec.values = {"rows": [r.__dict__ for r in rows], "calibrated": cal, "masks": src}
    r = dxa_fit(ctx)
    if r is not None:
        from ..fitting.agreement import agreement_labelmap

        agr = agreement_labelmap(r, dxa)
        meas = agr.provenance["measured"]
        sec.tables.append(Table(f"Agreement of {r.name} with the skin mask",
                                ["IoU (fit)", "IoU (measured)", "Model only (px)", "Mask only (px)", "Both (px)"],
                                [[fmt(r.fit.iou, 3), fmt(meas["iou"], 3), str(meas["model_only_px"]),
                                  str(meas["mask_only_px"]), str(meas["both_px"])]]))
        sec.values["agreement"] = meas
        ctx.cache["agreement"] = agr.array[0]
    if ctx.figures:
        from .figures import dxa_figures

        sec.figures.extend(dxa_figures(ctx, skin, regions))
    return sec


# -- skeleton --------------------------------------------------------------------------------
def mask_agreement(a: np.ndarray, b: np.ndarray, spacing: Sequence[float] | None = None) -> dict[str, float]:
    """Dice, IoU (∩/∪) and, with ``spacing`` (mm per axis of the arrays), the symmetric
    Hausdorff distance (mm) between the two masks' boundary pixels (``nan`` when one is empty)."""
    from scipy import ndimage
    from scipy.spatial import cKDTree

    a, b = np.asarray(a, bool), np.asarray(b, bool)
    inter, na, nb = int(np.count_nonzero(a & b)), int(a.sum()), int(b.sum())
    out = {"dice": 2 * inter / (na + nb) if na + nb else 1.0,
           "iou": inter / (na + nb - inter) if na + nb - inter else 1.0}
    if spacing is not None:
        sp = np.asarray(spacing, float)
        pa = np.argwhere(a & ~ndimage.binary_erosion(a)) * sp
        pb = np.argwhere(b & ~ndimage.binary_erosion(b)) * sp
        if len(pa) and len(pb):
            out["hausdorff_mm"] = float(max(cKDTree(pb).query(pa)[0].max(), cKDTree(pa).query(pb)[0].max()))
        else:
            out["hausdorff_mm"] = float("nan")
    return out




#: segment lengths between joint centres of the BSM / OpenSim skeleton (name: joints)
SEGMENTS = {"Thigh (hip - knee)": ("hip", "walker_knee"), "Shank (knee - ankle)": ("walker_knee", "ankle"),
            "Foot (ankle - MTP)": ("ankle", "mtp"), "Upper arm (shoulder - elbow)": ("acromial", "elbow"),
            "Forearm (elbow - wrist)": ("elbow", "radius_hand")}
BREADTHS = {"Hip joint breadth": ("hip_l", "hip_r"), "Shoulder joint breadth": ("acromial_l", "acromial_r"),
            "Knee breadth (joint centres)": ("walker_knee_l", "walker_knee_r")}


def skeleton_measures(joints: Mapping[str, Any]) -> tuple[dict[str, float], dict[str, float]]:
    """(segment lengths {"Thigh (hip - knee) L": mm}, breadths {name: mm}) from joint centres."""
    j = {k: np.asarray(v, float) for k, v in joints.items()}
    seg: dict[str, float] = {}
    for name, (a, b) in SEGMENTS.items():
        for side, s in (("L", "l"), ("R", "r")):
            if f"{a}_{s}" in j and f"{b}_{s}" in j:
                seg[f"{name} {side}"] = float(np.linalg.norm(j[f"{a}_{s}"] - j[f"{b}_{s}"]))
    br = {name: float(np.linalg.norm(j[a] - j[b])) for name, (a, b) in BREADTHS.items() if a in j and b in j}
    return seg, br


def _point(v: Any) -> str:
    return ", ".join(fmt(float(x), 1) for x in v)


def corrections_table(name: str, p: Mapping[str, Any]) -> Table | None:
    """The "Corrections" table of a skeleton prediction corrected by hand (its result's
    ``corrections``: :mod:`engine.skeleton.correct`), or None when it has none: each moved
    joint or landmark, where the prediction had it and where it was put (LPS mm), the
    distance moved (mm) and when (UTC)."""
    rows = []
    for c in p.get("corrections") or []:
        if not isinstance(c, Mapping) or "name" not in c or "target_mm" not in c:
            continue
        to = np.asarray(c["target_mm"], float)
        fr = None if c.get("from_mm") is None else np.asarray(c["from_mm"], float)
        rows.append([str(c["name"]), _point(fr) if fr is not None else "-", _point(to),
                     fmt(float(np.linalg.norm(to - fr))) if fr is not None else "-", str(c.get("time", ""))])
    if not rows:
        return None
    return Table(f"{name}: corrections", ["Point", "Predicted (mm)", "Moved to (mm)", "Moved (mm)", "Time (UTC)"],
                 rows, note="Joint centres and bony landmarks moved by hand; the skeleton's pose and learned "
                            "shape were solved again with these points held (LPS mm).")


def skeleton_section(ctx: ReportContext) -> Section | None:
    if not ctx.predictions:
        return None
    sec = Section("skeleton", "Skeleton (predicted)")
    for p in ctx.predictions:
        name = str(p.get("name", "skeleton"))
        seg, br = skeleton_measures(p["joint_centres"])
        sec.tables.append(Table(f"{name}: segment lengths", ["Segment", "Length (mm)"],
                                [[k, fmt(v)] for k, v in seg.items()]))
        sec.tables.append(Table(f"{name}: breadths", ["Breadth", "Length (mm)"], [[k, fmt(v)] for k, v in br.items()]))
        sec.tables.append(Table(f"{name}: joint centres", ["Joint", "x (mm)", "y (mm)", "z (mm)"],
                                [[k] + [fmt(float(c)) for c in np.asarray(v, float)]
                                 for k, v in sorted(p["joint_centres"].items())], note="LPS mm."))
        corr = corrections_table(name, p)
        if corr is not None:
            sec.tables.append(corr)
            sec.values.setdefault("corrections", {})[name] = list(p.get("corrections") or [])
        sil = bone_silhouette(ctx, p)
        if sil is not None:
            _, bone, src = dxa_masks_of(ctx, ctx.study.dxa)
            agr = mask_agreement(sil, bone, ctx.study.dxa.pixel_spacing_mm)
            sec.tables.append(Table(f"{name}: projected bones against the DXA bone mask",
                                    ["Dice", "IoU", "Hausdorff (mm)", "Bone mask"],
                                    [[fmt(agr["dice"], 3), fmt(agr["iou"], 3), fmt(agr["hausdorff_mm"]), src]],
                                    note="The predicted bones projected A-P on the scan (OSSO's check of a "
                                         "skeleton against the DXA bone mask M_B)."))
            sec.values.setdefault("bone_mask_agreement", {})[name] = agr
        met = p.get("metrics") or {}
        if met:
            sec.paragraphs.append(f"{name}: " + ", ".join(f"{k.replace('_', ' ')} {fmt(float(v), 2)}"
                                                          for k, v in met.items() if isinstance(v, (int, float))))
        sec.values[name] = {"segments_mm": seg, "breadths_mm": br}
    return sec


#: OSSO's agreement figures (thesis section 3.5, and the two that do not reward a growing projection)
OSSO_METRICS = (("intersection_ratio", "Bone mask covered by the projection, intersection ratio (%)", 1),
                ("hd_px", "Hausdorff distance, bone mask to projection (px)", 1),
                ("hd_mm", "Hausdorff distance, bone mask to projection (mm)", 1),
                ("dice", "Dice", 3), ("inside_percent", "Projection inside the bone mask (%)", 1),
                ("hd_sym_mm", "Symmetric Hausdorff distance (mm)", 1))


def osso_section(ctx: ReportContext) -> Section | None:
    """OSSO predictions: the agreement of the projected skeleton with the DXA bone mask, refined
    and before the refinement, and the agreement map with its legend."""
    results = prediction_results(ctx.study, "osso")
    if not results:
        return None
    sec = Section("osso", "Skeleton from the DXA (OSSO): agreement with the bone mask",
                  ["The predicted bones projected along anterior-posterior on the DXA grid (P) against the "
                   "bone mask M_B. The intersection ratio and the directed Hausdorff distance reward a "
                   "projection that grows; Dice and the share inside M_B do not."])
    for name, res in results:
        met = res.get("metrics") or {}
        before = met.get("unrefined") or {}
        rows = [[label, fmt(met.get(key), d), fmt(before.get(key), d)] for key, label, d in OSSO_METRICS
                if isinstance(met.get(key), (int, float))]
        if rows:
            sec.tables.append(Table(f"{name}: agreement", ["Measure", "Refined", "Before refinement"], rows))
        sec.values[name] = {k: met.get(k) for k, _, _ in OSSO_METRICS} | {"unrefined": {k: before.get(k)
                                                                                      for k, _, _ in OSSO_METRICS}}
        maps = res.get("label_map") or []
        agree = next((m for m in (maps if isinstance(maps, (list, tuple)) else [maps])
                      if isinstance(m, LabelMap) and "agreement" in m.name.lower()), None)
        if ctx.figures and agree is not None and ctx.study.dxa is not None:
            from .figures import agreement_figure

            sec.figures.append(agreement_figure(ctx.study.dxa, agree, f"{name}: agreement of the projected skeleton "
                                                "with the DXA bone mask"))
    return sec


# -- the clinician's measurements ----------------------------------------------------------
_KIND_NAMES = {"distance": "Distance", "angle": "Angle", "point": "Landmark point"}
#: slice planes a measurement can lie on: (name, LPS axis held constant)
_PLANES = (("axial", 2), ("coronal", 1), ("sagittal", 0))


def measurement_plane(m: Any, tol_mm: float = 1e-3) -> str:
    """Where measurement ``m`` (:class:`engine.measurements.Measurement`) was made, as the
    report says it: ``"DXA (coronal projection)"`` for the DXA; for the volume scans the
    slice plane(s) its points share (``"axial slice z = 120.0 mm"``; several when the points
    lie on more than one, e.g. a vertical ruler on a coronal slice), ``"volume (3-D)"`` when
    they share none, and ``"volume"`` for a single point (its coordinates say where)."""
    if m.space == "dxa":
        return "DXA (coronal projection)"
    p = np.asarray(m.points, float)
    if len(p) < 2:
        return "volume"
    found = [f"{name} slice {'xyz'[ax]} = {fmt(float(p[0, ax]))} mm" for name, ax in _PLANES
             if float(np.ptp(p[:, ax])) <= tol_mm]
    return " / ".join(found) if found else "volume (3-D)"


def measurements_section(ctx: ReportContext) -> Section | None:
    """The study's measurements (rulers, angles, landmark points), in the study's order: one
    row each with its kind, name, value (distance mm / angle degrees, 1 decimal), the scan and
    slice it was made on (:func:`measurement_plane`) and its points (LPS mm, 1 decimal)."""
    ms = list(getattr(ctx.study, "measurements", None) or [])
    if not ms:
        return None
    rows, values = [], []
    for m in ms:
        value = "-" if m.kind == "point" else f"{fmt(m.value)} {m.unit}"
        where = measurement_plane(m)
        rows.append([_KIND_NAMES.get(m.kind, m.kind), m.name, value, where,
                     "; ".join(_point(v) for v in np.asarray(m.points, float))])
        values.append({**m.to_dict(), "plane": where})
    table = Table("Measurements", ["Kind", "Name", "Value", "Scan / slice", "Points (LPS mm)"], rows,
                  note="Made by hand on the study's scans (ruler, angle and landmark tools) and saved with the "
                       "study. An angle's middle point is its vertex.")
    return Section("measurements", "Measurements", tables=[table], values={"measurements": values})


# -- fit quality -----------------------------------------------------------------------------
_METRIC_NAMES = {"iou": ("IoU with the skin mask", 3), "boundary_mm": ("Mean outline distance (mm)", 1),
                 "mean_mm": ("Mean surface distance (mm)", 1), "p95_mm": ("95th percentile distance (mm)", 1),
                 "volume_diff_pct": ("Volume difference (%)", 1), "seconds": ("Fit time (s)", 1),
                 "iterations": ("Iterations", 0)}


def quality_section(ctx: ReportContext) -> Section | None:
    if not ctx.study.fits:
        return None
    sec = Section("quality", "Fit quality")
    for r in ctx.study.fits:
        m = r.metrics
        rows = [[label, fmt(float(m[k]), d) if isinstance(m.get(k), (int, float)) else "-"]
                for k, (label, d) in _METRIC_NAMES.items() if k in m]
        rows.append(["Converged", "yes" if m.get("converged") else "no (stopped at the iteration limit)"])
        rows.append(["Flagged", f"YES: {r.reason}" if r.flagged else "no"])
        sec.tables.append(Table(f"{r.name} ({r.kind} fit)", ["Metric", "Value"], rows))
        sec.values[r.name] = m
        if r.flagged:
            sec.paragraphs.append(f"FLAG: {r.name}: {r.reason}")
    return sec


# -- provenance ------------------------------------------------------------------------------
def intus_version() -> str:
    try:
        return importlib.metadata.version("intus")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _model_files(ctx: ReportContext) -> list[tuple[str, Path]]:
    out: list[tuple[str, Path]] = []
    if any(r.fit.model_name == "anny" for r in ctx.study.fits):
        from ..body.cache import anny_cache_file

        f = anny_cache_file()
        if f is not None and Path(f).is_file():
            out.append(("Anny body model (cache)", Path(f)))
    for p in ctx.predictions:
        for key, label in (("model_file", "SKEL model file"), ("skeleton_file", "skeleton model")):
            if p.get(key):
                out.append((label, Path(p[key])))
    if ctx.predictions:
        from ..paths import resources_dir

        for f in sorted((resources_dir() / "skeleton").glob("*")):
            if f.is_file():
                out.append(("skeleton resource", f))
    return out


def provenance_section(ctx: ReportContext) -> Section:
    from ..atomic import sha256_file

    s = ctx.study
    rows = [["Intus version", intus_version()], ["Report created", datetime.now(timezone.utc).isoformat(timespec="seconds")]]
    methods = []
    for r in s.fits:
        src = {k: v for k, v in r.source.items() if k != "input"} if not ctx.identify else r.source
        methods.append([r.name, f"body fit ({r.kind}), model {r.fit.model_name}", _short(src)])
    for lab in s.labels:
        prov = {k: v for k, v in lab.provenance.items() if k in ("method", "parameters", "params", "version")}
        if prov:
            methods.append([lab.name, "segmentation", _short(prov)])
    for p in ctx.predictions:
        methods.append([str(p.get("name", "skeleton")), f"predictor {p.get('predictor', 'skel')}", _short(p.get("settings", {}))])
        corr = [str(x.get("name")) for x in p.get("corrections") or [] if isinstance(x, Mapping)]
        if corr:
            methods.append([str(p.get("name", "skeleton")), "corrected by hand (point constraints, pose and "
                            "learned shape solved again)", f"{len(corr)} point(s): {', '.join(corr)}"])
    files = [[label, f.name, sha256_file(f)] for label, f in _model_files(ctx)]
    tables = [Table("Software", ["Item", "Value"], rows)]
    if methods:
        tables.append(Table("Methods and parameters", ["Result", "Method", "Parameters"], methods))
    if files:
        tables.append(Table("Model files", ["Model", "File", "SHA-256"], files))
    return Section("provenance", "Provenance", tables=tables,
                   values={"version": intus_version(), "model_files": {r[1]: r[2] for r in files}})


def _short(d: Any, limit: int = 300) -> str:
    import json

    from ..segmentation.provenance import jsonable

    text = json.dumps(jsonable(d), sort_keys=True)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def figures_section(ctx: ReportContext) -> Section | None:
    """MRI slices with tissue overlays and the 3-D body and bones."""
    if not ctx.figures:
        return None
    from .figures import body_figure, mri_figures

    figs = mri_figures(ctx) + body_figure(ctx)
    return Section("snapshots", "Snapshots", figures=figs) if figs else None


#: the section builders, in report order; a new result kind adds its builder here
SECTION_BUILDERS: list[Callable[[ReportContext], Section | None]] = [
    subject_section, scans_section, dxa_section, body_section, tissues_section, skeleton_section,
    osso_section, measurements_section, quality_section, figures_section, provenance_section,
]


def load_prediction(folder: str | Path) -> dict[str, Any]:
    """A skeleton prediction written by ``intus predict skel`` (``joints.json``, ``metrics.json``,
    bone meshes under ``meshes/`` when there) as the dict :class:`ReportContext` takes."""
    import json

    from ..errors import InputError

    folder = Path(folder)
    try:
        joints = json.loads((folder / "joints.json").read_text())["joints"]
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(f"not a skeleton prediction folder (joints.json unreadable: {exc})", folder) from exc
    out: dict[str, Any] = {"name": f"skeleton ({folder.name})", "joint_centres": joints}
    try:
        out["metrics"] = json.loads((folder / "metrics.json").read_text())
    except (OSError, ValueError):
        pass
    meshes = sorted((folder / "meshes").glob("*.ply")) if (folder / "meshes").is_dir() else []
    if meshes:
        from ..io.mesh import read_mesh

        out["bone_meshes"] = [read_mesh(m) for m in meshes]
    return out


def study_predictions(study: Study) -> list[dict[str, Any]]:
    """The skeleton predictions a study holds (:class:`engine.prediction.Prediction` objects
    whose result has joint centres), as the dicts :class:`ReportContext` takes."""
    out = []
    for p in getattr(study, "predictions", None) or []:
        res = getattr(p, "result", p)
        if isinstance(res, Mapping) and "joint_centres" in res:
            d = dict(res)
            d.setdefault("name", str(getattr(p, "name", "skeleton")))
            d.setdefault("predictor", str(getattr(p, "predictor", "skel")))
            d.setdefault("settings", dict(getattr(p, "settings", {}) or {}))
            out.append(d)
    return out


def build_report(study: Study, *, identify: bool = False, predictions: Sequence[Mapping[str, Any]] = (),
                 sources: Sequence[str | Path] = (), figures: bool = True,
                 progress: Progress | None = None, cancel: CancelToken | None = None) -> Report:
    """The :class:`Report` of ``study`` (module docstring for the sections). ``predictions``:
    skeleton predictions (the skel predictor's result dicts, or :func:`load_prediction`);
    the skeleton predictions the study itself holds are
    added (:func:`study_predictions`). ``sources``: DICOM files or folders the identity is read from (``identify``)."""
    progress = progress or no_progress()
    cancel = cancel or CancelToken()
    preds = [dict(p) for p in predictions] + study_predictions(study)
    ctx = ReportContext(study, identify, preds, [Path(p) for p in sources], figures)
    rep = Report("Intus body composition and anatomy report", datetime.now(timezone.utc).isoformat(timespec="seconds"),
                 identify)
    for n, build in enumerate(SECTION_BUILDERS):
        cancel.raise_if_cancelled()
        progress(n / len(SECTION_BUILDERS), f"report: {build.__name__.replace('_section', '')}")
        sec = build(ctx)
        if sec is not None:
            rep.sections.append(sec)
    progress(1.0, "report collected")
    return rep
