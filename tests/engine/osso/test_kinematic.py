"""The refined skeleton as a kinematic model (engine.osso.kinematic): known in-plane moves,
rotations and scales of every bone group of a placed skeleton go into the bone scales, the
pose and the joint offsets; the written .osim, read back with our reader and posed by the
written .mot, reproduces the moved bones, markers and joint centres."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from intus.engine.osso.groups import grouped
from intus.engine.osso.kinematic import body_groups, group_transforms_from_dicts, refined_skeleton
from intus.engine.osso.refine import GroupTransform, moved_joints

os.environ.setdefault("INTUS_ANNY_CACHE_DIR", str(Path.home() / ".cache" / "intus" / "anny"))


@pytest.fixture(scope="module")
def placed():
    """A placed skeleton (the rig of an Anny body; the rule placement: what is tested here
    is the same for the learned one) in a pose with bent joints."""
    from intus.engine.body.anny_model import anny_model
    from intus.engine.skeleton.rig import build_rig

    torch.set_num_threads(min(2, torch.get_num_threads()))
    rig = build_rig(anny_model(), {"gender": 0.3, "height": 0.6, "weight": 0.5, "age": 0.7},
                    skeleton="rules")
    q = rig.q({"knee_angle_r": 0.3, "elbow_flexion_l": 0.6, "hip_adduction_l": 0.2}).numpy()[0]
    return rig.skeleton, q


def moves(bones, seed, max_deg=4.0, max_mm=6.0, scale=0.04):
    """Random in-plane group transforms (about each group's centroid) and the moved bones."""
    rng = np.random.default_rng(seed)
    members = grouped([m.name for m in bones])
    tr, moved = {}, {}
    for g, idx in members.items():
        v = np.concatenate([bones[i].vertices for i in idx])
        tr[g] = GroupTransform(np.radians(rng.uniform(-max_deg, max_deg)), rng.uniform(-max_mm, max_mm, 2),
                               float(np.log(rng.uniform(1 - scale, 1 + scale))), v.mean(0))
        moved.update({bones[i].name: tr[g].apply(bones[i].vertices) for i in idx})
    return tr, moved


@pytest.mark.parametrize("seed", [0, 1])
def test_the_written_model_posed_by_the_written_motion_reproduces_the_moved_bones_and_joints(placed, seed,
                                                                                             tmp_path):
    from intus.engine.skeleton.export import read_mot, write_mot, write_osim
    from intus.engine.skeleton.geometry import opensim_to_lps, read_mesh_arrays
    from intus.engine.skeleton.kinematics import fk, marker_positions, tree_from_osim
    from intus.engine.skeleton.osim import load_osim

    sk, q = placed
    bones = sk.bone_meshes(q)
    tr, moved = moves(bones, seed)
    joints = moved_joints(sk.joint_centres_mm(q), tr)
    new, q2 = refined_skeleton(sk, q, tr, joints)
    # in our own tree: every bone off the spine and every joint centre exactly where it moved
    spine = {b.name for b in bones if b.name.startswith("hat_spine_")}
    err = {m.name: float(np.linalg.norm(m.vertices - moved[m.name], axis=1).max()) for m in new.bone_meshes(q2)}
    assert max(v for k, v in err.items() if k not in spine) < 1e-6
    # vertebrae between a segment's ends follow its bend, not their group's rigid move
    assert max(err[k] for k in spine) < 10.0  # measured 6.0 / 5.4 mm (L5 or C6)
    jn = new.joint_centres_mm(q2)
    assert max(float(np.linalg.norm(jn[k] - joints[k])) for k in joints) < 1e-6

    # written, read back with our reader and posed by the .mot
    write_osim(new, tmp_path / "osso.osim", name="osso", exact_at=q2)
    write_mot(tmp_path / "osso.mot", q2[None], name="osso")
    model = load_osim(tmp_path / "osso.osim")
    assert not model.warnings
    tree = tree_from_osim(model)
    names, _, vals = read_mot(tmp_path / "osso.mot")
    res = fk(tree, torch.as_tensor(vals[:, [names.index(c) for c in tree.coordinate_names]]))
    centres = opensim_to_lps(res.joint_centres[0].numpy())
    # OpenSim's scapulothoracic frame is its sphere's centre, not Intus's contact point
    # (engine.skeleton.export): the scapula is checked by its bone below
    jerr = {j: float(np.linalg.norm(centres[i] - joints[j])) for i, j in enumerate(res.joint_names)
            if not j.startswith("scapulothoracic")}
    assert max(jerr.values()) < 1.0, jerr  # measured 0.15 mm (the spine's translation splines)
    worst = {}
    for body in model.bodies:
        t = res.body(body.name)[0].numpy()
        for att in body.meshes:
            v, _ = read_mesh_arrays(att.path)
            v = (att.scale * v) @ att.offset[:3, :3].T + att.offset[:3, 3]
            name = att.file.split("__", 1)[1].rsplit(".vtp", 1)[0]
            worst[name] = float(np.linalg.norm(opensim_to_lps(v @ t[:3, :3].T + t[:3, 3]) - moved[name], axis=1).max())
    assert set(worst) == set(moved)
    assert max(v for k, v in worst.items() if k not in spine) < 1.0  # measured 0.15 mm
    assert max(worst[k] for k in spine) < 10.0  # vertebrae ride their segment's end body (export)
    # the markers are the bony landmarks moved with their groups
    mnames, mpos = marker_positions(model, res)
    group, bony = body_groups(sk), sk.bony_points(q)
    want = np.array([tr[group[sk.bony[n][0]]].apply(sk.world.apply_np(bony[n])[None])[0] for n in mnames])
    assert float(np.linalg.norm(opensim_to_lps(mpos[0].numpy()) - want, axis=1).max()) < 1.0


def test_a_frontal_turn_of_the_femur_is_hip_adduction_in_the_pose_and_a_knee_offset(placed):
    sk, q = placed
    bones = sk.bone_meshes(q)
    femur = np.concatenate([b.vertices for b in bones if b.name in ("r_femur", "r_patella")])
    deg = 3.0
    tr = {"femur_r": GroupTransform(np.radians(deg), np.zeros(2), 0.0, femur.mean(0))}
    new, q2 = refined_skeleton(sk, q, tr)
    names = list(sk.tree.coordinate_names)
    dq = dict(zip(names, np.degrees(q2 - q)))
    print({k: round(v, 3) for k, v in dq.items() if abs(v) > 1e-3})
    assert abs(abs(dq["hip_adduction_r"]) - deg) < 0.3
    assert max(abs(v) for k, v in dq.items() if k != "hip_adduction_r") < 0.3
    # the tibia did not move: the knee (one degree of freedom) takes the turn in its offset
    i = sk.tree.body_index("tibia_r")
    r_old, r_new = sk.tree.parent_offsets[i][:3, :3], new.tree.parent_offsets[i][:3, :3]
    angle = np.degrees(np.arccos(np.clip((np.trace(r_old.T @ r_new) - 1) / 2, -1, 1)))
    assert abs(angle - deg) < 0.3
    # nothing moved: the same pose and offsets (the to_dict form is accepted as well)
    same, q3 = refined_skeleton(sk, q, {"femur_r": GroupTransform(0.0, np.zeros(2), 0.0, femur.mean(0)).to_dict()})
    np.testing.assert_allclose(q3, q, atol=1e-7)
    np.testing.assert_allclose(same.tree.parent_offsets, sk.tree.parent_offsets, atol=1e-7)
    assert group_transforms_from_dicts({"femur_r": tr["femur_r"].to_dict()})["femur_r"].theta_rad == pytest.approx(
        np.radians(deg))
