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
    from intus.engine.skeleton.bony import load_bony_landmarks

    assert len(read_points(out / "landmarks.json")) == len(load_bony_landmarks())  # every bony landmark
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
    # the bones were fitted to the bone region, which holds M_B (the brightest part of the bone)
    assert m["refinement"]["bone_region_px"] > m["bone_mask_px"]
    # DICOM-SEG on the DXA (the demo's DXA is DICOM) and the OpenSim model + motion
    assert (out / "projection.dcm").is_file()
    root = ET.parse(out / "osso.osim").getroot()
    assert root.tag == "OpenSimDocument" and root.find(".//BodySet") is not None
    assert (out / "osso.mot").read_text().splitlines()[0].startswith("osso")
    # the model is the refined skeleton: read back and posed by the .mot, its joint centres are
    # the refined ones (joints.json) and its bones the refined meshes, in the DXA's LPS frame
    import torch

    from intus.engine.io.mesh import read_mesh
    from intus.engine.skeleton.export import read_mot
    from intus.engine.skeleton.geometry import opensim_to_lps, read_mesh_arrays
    from intus.engine.skeleton.kinematics import fk, tree_from_osim
    from intus.engine.skeleton.osim import load_osim

    model = load_osim(out / "osso.osim")
    tree = tree_from_osim(model)
    names, _, vals = read_mot(out / "osso.mot")
    res = fk(tree, torch.as_tensor(vals[:, [names.index(c) for c in tree.coordinate_names]]))
    centres = opensim_to_lps(res.joint_centres[0].numpy())
    err = {j: float(np.linalg.norm(centres[i] - joints[j])) for i, j in enumerate(res.joint_names)
           if not j.startswith("scapulothoracic")}  # OpenSim's frame there: the sphere's centre
    assert max(err.values()) < 1.0, err  # measured 0.004 mm (the spine's translation splines)
    femur = next(a for a in model.body("femur_r").meshes if "r_femur" in a.file)
    v, _ = read_mesh_arrays(femur.path)
    t = res.body("femur_r")[0].numpy()
    posed = opensim_to_lps(((femur.scale * v) @ femur.offset[:3, :3].T + femur.offset[:3, 3]) @ t[:3, :3].T + t[:3, 3])
    refined = read_mesh(out / "meshes" / "r_femur.ply").vertices
    assert float(np.abs(np.sort(posed, 0) - np.sort(refined, 0)).max()) < 0.5
    assert m["refinement"]["groups"]["femur_r"]["scale"] != 1.0  # it was refined (moved)
    # and so in OpenSim 4.6 itself
    import opensim

    osm = opensim.Model(str(out / "osso.osim"))
    state = osm.initSystem()
    coords = osm.getCoordinateSet()
    for name, value in zip(names, vals[0]):
        coords.get(name).setValue(state, float(value), False)
    osm.assemble(state)
    osm.realizePosition(state)
    js = osm.getJointSet()
    err = {}
    for i in range(js.getSize()):
        name = js.get(i).getName()
        if name in joints and not name.startswith("scapulothoracic"):
            p = js.get(i).getChildFrame().getPositionInGround(state)
            err[name] = float(np.linalg.norm(opensim_to_lps(np.array([p.get(k) for k in range(3)])) - joints[name]))
    assert len(err) == len(joints) - 2 and max(err.values()) < 1.0, err  # measured 0.014 mm
