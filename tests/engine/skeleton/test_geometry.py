"""Bone meshes: every Rajagopal PLY loads, meshes pose with FK, the way into LPS mm."""
from __future__ import annotations

import numpy as np
import torch

from intus.engine.skeleton.data import rajagopal_geometry_dir
from intus.engine.skeleton.geometry import (OPENSIM_TO_LPS, load_bone_meshes, lps_to_opensim, opensim_to_lps,
                                      opensim_to_lps_matrix, pose_vertices, read_mesh_arrays, world_meshes)
from intus.engine.skeleton.kinematics import as_tree, fk


def _ply_face_sizes(path) -> list[int]:
    """Polygon sizes of a binary little-endian PLY with float xyz and uchar-counted int lists
    (the layout of the Rajagopal files), read straight from the bytes."""
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    head = raw[:end].decode().split("\n")
    assert "format binary_little_endian 1.0" in head and "property list uchar int vertex_indices" in head
    nv = int(next(line for line in head if line.startswith("element vertex")).split()[2])
    nf = int(next(line for line in head if line.startswith("element face")).split()[2])
    off, sizes = end + nv * 12, []
    for _ in range(nf):
        sizes.append(raw[off])
        off += 1 + 4 * raw[off]
    return sizes


def test_every_rajagopal_ply_loads_as_triangles():
    files = sorted(rajagopal_geometry_dir().glob("*.ply"))
    assert len(files) == 83
    polygonal = 0
    for f in files:
        v, faces = read_mesh_arrays(f)
        assert v.shape[1] == 3 and len(v) > 0 and faces.shape[1] == 3, f.name
        assert faces.min() >= 0 and faces.max() < len(v), f.name
        sizes = _ply_face_sizes(f)
        polygonal += max(sizes) > 3
        expected = sum(k - 2 for k in sizes)  # a k-gon makes k - 2 triangles ...
        assert expected - 0.01 * expected <= len(faces) <= expected, f.name  # ... VTK drops a few degenerate ones
    assert polygonal >= 10  # hat_spine, feet, fibulae, skull, ... have quads / polygons


def test_bone_meshes_are_in_body_frames(rajagopal):
    meshes = load_bone_meshes(rajagopal)
    assert len(meshes) == 81
    assert {m.body for m in meshes} == set(rajagopal.body_names)
    raw, _ = read_mesh_arrays(rajagopal_geometry_dir() / "capitate_rvs.vtp.ply")
    cap = [m for m in meshes if m.name == "capitate_rvs"][0]
    assert cap.body == "hand_r" and np.allclose(cap.vertices, 0.85 * raw)


def test_meshes_pose_with_fk(rajagopal):
    tree = as_tree(rajagopal)
    meshes = load_bone_meshes(rajagopal)
    q = np.tile(rajagopal.default_q(), (2, 1))
    q[1, tree.coordinate_index("knee_angle_r")] = 1.5
    res = fk(rajagopal, torch.tensor(q))
    posed = pose_vertices(meshes, res.transforms, res.body_names)
    by = {m.name: (m, v) for m, v in zip(meshes, posed)}
    # standing default pose: feet on the ground (y ~ 0), skull top at about stature
    foot = torch.cat([by[n][1][0] for n in ("r_foot", "r_bofoot", "l_foot", "l_bofoot")])
    assert -0.05 < float(foot[:, 1].min()) < 0.05
    assert 1.55 < float(by["hat_skull"][1][0][:, 1].max()) < 1.9
    assert float(by["r_femur"][1][0][:, 2].mean()) > 0.05 > -0.05 > float(by["l_femur"][1][0][:, 2].mean())
    # flexing the right knee moves the right tibia, not the femur or the left tibia
    assert torch.allclose(by["r_femur"][1][0], by["r_femur"][1][1])
    assert torch.allclose(by["l_tibia"][1][0], by["l_tibia"][1][1])
    moved = (by["r_tibia"][1][1] - by["r_tibia"][1][0]).norm(dim=-1)
    assert float(moved.max()) > 0.2
    # each mesh moves rigidly with its body
    m, v = by["r_tibia"]
    t = res.body("tibia_r")[1].numpy()
    assert np.allclose(v[1].numpy(), m.vertices @ t[:3, :3].T + t[:3, 3])


def _signed_volume(v, f) -> float:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def test_world_frame_conversion(rajagopal):
    assert np.isclose(np.linalg.det(OPENSIM_TO_LPS), 1.0)
    assert np.allclose(OPENSIM_TO_LPS @ OPENSIM_TO_LPS.T, np.eye(3))
    anterior, up, right = np.eye(3)
    assert np.allclose(opensim_to_lps(anterior), [0, -1000, 0])  # LPS: anterior is -y
    assert np.allclose(opensim_to_lps(up), [0, 0, 1000])         # superior is +z
    assert np.allclose(opensim_to_lps(right), [-1000, 0, 0])     # patient right is -x
    p = np.random.default_rng(0).normal(size=(5, 3))
    assert np.allclose(lps_to_opensim(opensim_to_lps(p, (10, 20, 30)), (10, 20, 30)), p)
    assert np.allclose((opensim_to_lps_matrix((1, 2, 3)) @ np.r_[p[0], 1])[:3], opensim_to_lps(p[0], (1, 2, 3)))
    assert torch.allclose(opensim_to_lps(torch.tensor(p)), torch.tensor(opensim_to_lps(p)))
    meshes = load_bone_meshes(rajagopal)
    res = fk(rajagopal, torch.tensor(rajagopal.default_q()))
    posed = pose_vertices(meshes, res.transforms, res.body_names)
    out = {m.name: m for m in world_meshes(meshes, posed)}
    assert float(out["r_femur"].vertices[:, 0].mean()) < 0 < float(out["l_femur"].vertices[:, 0].mean())
    assert out["hat_skull"].vertices[:, 2].min() > out["r_femur"].vertices[:, 2].max()
    # a proper rotation keeps the winding: the femur's signed volume keeps its sign (x 1e9 mm^3/m^3)
    fem = [m for m in meshes if m.name == "r_femur"][0]
    v0 = _signed_volume(posed[meshes.index(fem)][0].numpy(), fem.faces)
    v1 = _signed_volume(out["r_femur"].vertices, out["r_femur"].faces)
    assert np.isclose(v1, v0 * 1e9, rtol=1e-9) and abs(v0) > 1e-5
