"""Exports: the subject-scaled .osim reloads (ours and nimblephysics'), .mot and bone meshes."""
from __future__ import annotations

import json
import struct
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from intus.engine.errors import InputError
from intus.engine.io.mesh import read_mesh
from intus.engine.skeleton.bsm import POSE_DOF
from intus.engine.skeleton.export import (euler_from_matrix, export_skeleton, read_mot, write_bone_meshes, write_glb,
                                    write_mot)
from intus.engine.skeleton.kinematics import fk, tree_from_osim
from intus.engine.skeleton.osim import euler_xyz, load_osim


@pytest.fixture(scope="module")
def exported(rig, tmp_path_factory):
    folder = tmp_path_factory.mktemp("skel_export")
    q = np.stack([rig.q_rest, rig.q({"knee_angle_r": 1.0, "elbow_flexion_l": 1.2}).numpy()[0]])
    return folder, export_skeleton(rig.skeleton, folder, q=q, formats=("obj", "ply", "stl", "glb")), q


def _in_model_order(q, model_names, tree):
    return q[:, [list(tree.coordinate_names).index(n) for n in model_names]]


def test_exported_osim_reloads_with_the_same_kinematics(rig, exported):
    folder, paths, _ = exported
    model = load_osim(paths["osim"])
    assert not model.warnings  # every mesh file found
    assert set(model.body_names) == set(rig.skeleton.tree.body_names)
    tree = tree_from_osim(model)
    assert sorted(tree.coordinate_names) == sorted(rig.skeleton.tree.coordinate_names)
    assert {m.name for m in model.markers} == set(rig.skeleton.bony)
    sk = rig.skeleton.tree
    rng = np.random.default_rng(2)
    q = np.repeat(rig.q_rest[None], 12, 0)
    moving = [i for i, n in enumerate(POSE_DOF) if not n.startswith(("lumbar_", "thorax_", "head_", "scapula_"))]
    q[:, moving] = rng.uniform(sk.ranges[moving, 0], sk.ranges[moving, 1], size=(12, len(moving)))
    ours = fk(sk, torch.as_tensor(q))
    back = fk(tree, torch.as_tensor(_in_model_order(q, tree.coordinate_names, sk)))
    err = (ours.transforms[..., :3, 3] - back.transforms[..., :3, 3]).norm(dim=-1).max(0).values
    by_body = dict(zip(ours.body_names, (1000 * err).tolist()))
    # Rajagopal's CustomJoints (pelvis and legs) are exact; above the pelvis the spine's and
    # the scapulae's translation splines (combined rest-pose angles) are within a few mm
    legs = [k for k in by_body if k == "pelvis" or k[:-2] in ("femur", "tibia", "patella", "talus", "calcn", "toes")]
    assert max(by_body[k] for k in legs) < 1e-6
    assert max(by_body.values()) < 3.0, by_body
    # spine motions: extension and twist exact, bending without the arc's shortening
    for dof, tol in (("lumbar_extension", 1e-6), ("thorax_twist", 1e-6), ("head_extension", 1e-6),
                     ("thorax_bending", 0.3 ** 2 / 6 * rig.skeleton.model.spine["thorax"].length + 1e-4)):
        q1 = rig.q_rest[None].copy()
        q1[0, POSE_DOF.index(dof)] = 0.3
        q1[0, [POSE_DOF.index(n) for n in POSE_DOF if n.startswith(("lumbar_", "thorax_", "head_")) and n != dof]] = 0
        a = fk(sk, torch.as_tensor(q1)).body("head")[0, :3, 3]
        b = fk(tree, torch.as_tensor(_in_model_order(q1, tree.coordinate_names, sk))).body("head")[0, :3, 3]
        assert float((a - b).norm()) < tol, dof
    # the bone meshes travel with it, in the body frames
    femur = next(m for m in model.body("femur_r").meshes if "r_femur" in m.file)
    assert femur.path is not None and femur.path.suffix == ".vtp"


def test_nimblephysics_parses_the_exported_model(exported):
    _, paths, _ = exported
    code = textwrap.dedent(f"""
        import nimblephysics as nimble
        osf = nimble.biomechanics.OpenSimParser.parseOsim({str(paths['osim'])!r})
        sk = osf.skeleton
        print("RESULT", sk.getNumBodyNodes(), sk.getNumDofs(), len(osf.markersMap))
    """)
    # in a child process: nimblephysics' native code must not take the test run down with it
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    line = next(s for s in r.stdout.splitlines() if s.startswith("RESULT"))
    _, bodies, dofs, markers = line.split()
    assert int(dofs) == len(POSE_DOF) + 3 and int(bodies) >= 24 and int(markers) > 20


def test_mot_round_trip_and_mesh_formats(rig, exported, tmp_path):
    folder, paths, q = exported
    names, times, vals = read_mot(paths["mot"])
    assert names == list(rig.skeleton.tree.coordinate_names)
    np.testing.assert_allclose(vals, q, atol=1e-7)
    np.testing.assert_allclose(times, [0.0, 1.0])
    text = Path(paths["mot"]).read_text()
    assert "inDegrees=yes" in text and "nRows=2" in text
    with pytest.raises(InputError):
        write_mot(tmp_path / "bad.mot", np.zeros((2, 5)))
    bones = rig.skeleton.bone_meshes(q[0])
    by_ext = {}
    for p in paths["meshes"]:
        by_ext.setdefault(p.suffix, []).append(p)
    assert set(by_ext) == {".obj", ".ply", ".stl", ".glb"}
    femur = next(b for b in bones if b.name == "r_femur")
    for ext in (".obj", ".ply", ".stl"):
        assert len(by_ext[ext]) == len(bones)
        m = read_mesh(next(p for p in by_ext[ext] if p.stem == "r_femur"))
        assert len(m.faces) == len(femur.faces)
        np.testing.assert_allclose(np.sort(m.vertices, axis=0)[[0, -1]], np.sort(femur.vertices, axis=0)[[0, -1]],
                                   atol=1e-3)
    glb = by_ext[".glb"][0].read_bytes()
    magic, version, total = struct.unpack("<III", glb[:12])
    assert magic == 0x46546C67 and version == 2 and total == len(glb)
    jlen = struct.unpack("<I", glb[12:16])[0]
    doc = json.loads(glb[20:20 + jlen])
    assert len(doc["meshes"]) == len(bones)
    import trimesh  # dev dependency: an independent reader
    scene = trimesh.load(by_ext[".glb"][0], force="scene")
    assert len(scene.geometry) == len(bones)
    assert sum(len(g.faces) for g in scene.geometry.values()) == sum(len(b.faces) for b in bones)
    with pytest.raises(InputError):
        write_bone_meshes(bones, tmp_path, formats=("fbx",))
    with pytest.raises(InputError):
        write_glb([], tmp_path / "x.glb")


def test_euler_angles_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(50):
        a = rng.uniform(-1.5, 1.5, 3)
        np.testing.assert_allclose(euler_from_matrix(euler_xyz(a)), a, atol=1e-10)
    np.testing.assert_allclose(euler_xyz(euler_from_matrix(euler_xyz([0.3, np.pi / 2, 0.2]))),
                               euler_xyz([0.3, np.pi / 2, 0.2]), atol=1e-10)
