"""The exported .osim in OpenSim 4.6 itself (PyPI ``opensim``): it loads and initialises,
its joint centres agree with Intus's (what ``joints.json`` holds), and OpenSim's own mesh
reader loads every bone mesh in ``Geometry/``."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import opensim
import pytest
import torch

from intus.engine.io.mesh import read_mesh
from intus.engine.skeleton.kinematics import EllipsoidJoint


@pytest.fixture(scope="module")
def exported(rig, tmp_path_factory):
    """The files of ``intus predict skel`` (its export_result) for a posed rig."""
    from intus.plugins.skel.predictor import export_result

    folder = tmp_path_factory.mktemp("opensim_export")
    sk = rig.skeleton
    q = rig.q({"knee_angle_r": 1.0, "elbow_flexion_l": 1.2, "hip_flexion_l": 0.4,
               "shoulder_r_x": -0.3, "scapula_abduction_r": 0.2, "scapula_upward_rot_l": 0.15}).numpy()[0]
    result = {"skeleton": sk, "q": q[None], "joint_centres": sk.joint_centres_mm(q), "metrics": {}}
    paths = export_result(result, folder, formats=("obj",))
    doc = json.loads(paths["joints"].read_text())
    assert doc["frame"] == "LPS mm" and "scapulothoracic" in doc["point"]
    return folder, paths, q, {k: np.asarray(v) for k, v in doc["joints"].items()}


def _posed(osim_path: Path, names, q):
    """(model, state) of OpenSim at tree coordinates ``q``, constraints assembled."""
    model = opensim.Model(str(osim_path))
    state = model.initSystem()
    coords = model.getCoordinateSet()
    for name, value in zip(names, q):
        assert coords.contains(name), name
        coords.get(name).setValue(state, float(value), False)
    model.assemble(state)  # the coupled coordinates (knee beta angles) follow their constraints
    model.realizePosition(state)
    return model, state


def _lps_mm(world, vec3) -> np.ndarray:
    return world.apply_np(np.array([vec3.get(0), vec3.get(1), vec3.get(2)]))


def test_opensim_loads_the_model_and_matches_the_joint_centres(rig, exported, capfd):
    folder, paths, q, joints = exported
    sk = rig.skeleton
    model, state = _posed(paths["osim"], sk.tree.coordinate_names, q)
    log = capfd.readouterr()
    text = (log.out + log.err).lower()
    # OpenSim loads every mesh at initSystem and warns "Couldn't find file" or "Visualizer
    # couldn't open" (e.g. a binary .vtp) when it cannot
    assert "couldn't" not in text and "[error]" not in text and "exception" not in text
    bodies = {model.getBodySet().get(i).getName() for i in range(model.getBodySet().getSize())}
    assert bodies == set(sk.tree.body_names)
    assert model.getMarkerSet().getSize() == len(sk.bony)
    js = model.getJointSet()
    centres = {js.get(i).getName(): js.get(i).getChildFrame() for i in range(js.getSize())}
    assert set(joints) <= set(centres)
    err = {}
    for name, point in joints.items():
        frame = centres[name]
        os_mm = _lps_mm(sk.world, frame.getPositionInGround(state))
        if name.startswith("scapulothoracic_"):
            # OpenSim's joint frame is the centre of the sphere the scapula turns about; Intus's
            # joint (and joints.json) is the contact point on the thorax ellipsoid, r further
            # out along the contact normal (the frame's z axis)
            i = sk.tree.joint_names.index(name)
            joint = sk.tree.joints[i]
            assert isinstance(joint, EllipsoidJoint)
            qf = torch.zeros(1, len(sk.tree.full_coordinate_names), dtype=torch.float64)
            r_mm = 1000 * float(np.linalg.norm(joint.transform(qf)[0, :3, 3].numpy()))
            rot = frame.getTransformInGround(state).R()
            z = sk.world.rotation @ np.array([rot.get(k, 2) for k in range(3)])
            assert 100 < r_mm < 300
            np.testing.assert_allclose(os_mm + r_mm * z, point, atol=1.0)
            continue
        err[name] = float(np.linalg.norm(os_mm - point))
    assert max(err.values()) < 1.0, sorted(err.items(), key=lambda kv: -kv[1])[:5]


def test_opensim_reads_every_bone_mesh(exported):
    folder, paths, _, _ = exported
    model = opensim.Model(str(paths["osim"]))
    model.initSystem()
    referenced = []
    bodies = model.getBodySet()
    for i in range(bodies.getSize()):
        body = bodies.get(i)
        for k in range(body.getPropertyByName("attached_geometry").size()):
            mesh = opensim.Mesh.safeDownCast(body.get_attached_geometry(k))
            assert mesh is not None
            referenced.append(mesh.get_mesh_file())
    on_disk = sorted(p.name for p in (folder / "Geometry").glob("*.vtp"))
    assert sorted(referenced) == on_disk and len(on_disk) > 50
    for name in on_disk:
        poly = opensim.PolygonalMesh()
        poly.loadFile(str(folder / "Geometry" / name))  # Simbody's reader: raises on failure
        ours = read_mesh(folder / "Geometry" / f"{name}.ply")  # the same mesh, binary PLY
        assert poly.getNumVertices() == len(ours.vertices) and poly.getNumFaces() == len(ours.faces)
        first = poly.getVertexPosition(0)
        np.testing.assert_allclose([first.get(k) for k in range(3)], ours.vertices[0], atol=1e-6)
