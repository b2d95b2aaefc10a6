"""``intus predict osso DXA --out DIR`` on the analytic demo study (a DXA pair in DICOM): the
whole chain through the predictor door, and every file it writes."""
from __future__ import annotations

import json
import subprocess
import sys
import xml.etree.ElementTree as ET

import nibabel as nib
import numpy as np
import pytest


@pytest.fixture(scope="module")
def demo_folder(tmp_path_factory):
    from intus.engine.demo import make_demo_study

    folder = tmp_path_factory.mktemp("demo")
    make_demo_study(folder, seed=0)
    return folder


def test_intus_predict_osso_writes_bones_joints_landmarks_projection_agreement_metrics_and_osim(
        demo_folder, tmp_path):
    from intus.engine.io import open_path
    from intus.engine.skeleton.export import read_points

    out = tmp_path / "osso"
    run = subprocess.run([sys.executable, "-m", "intus.app.cli", "predict", "osso", str(demo_folder),
                          "--out", str(out), "--json", "-q"], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    report = json.loads(run.stdout)
    assert report["predictor"] == "osso" and report["metrics"]["refined"] is True
    dxa = open_path(demo_folder).dxa
    ny, nx = dxa.soft.shape[1:]
    # bones (every BSM bone, each format) and the points
    plys = sorted((out / "meshes").glob("*.ply"))
    assert len(plys) > 100 and (out / "meshes" / "bones.glb").is_file()
    assert {p.stem for p in plys} >= {"r_femur", "l_tibia", "hat_skull", "sacrum"}
    joints = read_points(out / "joints.json")
    assert {"hip_r", "walker_knee_l", "elbow_r", "head_spine"} <= set(joints)
    assert len(read_points(out / "landmarks.json")) == 39
    lm2 = json.loads((out / "landmarks_2d.json").read_text())["landmarks"]
    skull = lm2["skull_top"]
    assert 0 <= skull[0] < nx and 0 <= skull[1] < ny * 0.25  # the skull's top near the image's top
    # the projection and the agreement map on the DXA grid
    proj = np.asarray(nib.load(out / "projection.nii.gz").dataobj).squeeze()
    agree = np.asarray(nib.load(out / "agreement.nii.gz").dataobj).squeeze()
    assert proj.size == agree.size == nx * ny
    assert set(np.unique(agree)) <= {0, 1, 2, 3} and set(np.unique(proj)) - {0} <= set(range(1, 19))
    assert (agree % 2 == 1).sum() == (proj > 0).sum()  # prediction only + both = the projection
    m = json.loads((out / "metrics.json").read_text())
    assert m["both_px"] == int((agree == 3).sum()) and m["bone_mask_px"] == int((agree >= 2).sum())
    assert m["intersection_ratio"] == pytest.approx(100.0 * m["both_px"] / m["bone_mask_px"])
    assert m["intersection_ratio"] >= m["unrefined"]["intersection_ratio"]
    assert 0.0 < m["dice"] < 1.0 and m["hd_sym_px"] >= m["hd_px"] >= 0.0
    assert m["refinement"]["rounds"] >= 1 and m["body_fit_iou"] > 0.8
    # DICOM-SEG on the DXA (the demo's DXA is DICOM) and the OpenSim model + motion
    assert (out / "projection.dcm").is_file()
    root = ET.parse(out / "osso.osim").getroot()
    assert root.tag == "OpenSimDocument" and root.find(".//BodySet") is not None
    assert (out / "osso.mot").read_text().splitlines()[0].startswith("osso")
