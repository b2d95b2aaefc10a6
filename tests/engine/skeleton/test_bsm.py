"""The BSM skeleton: DOF names, rest pose, spine, scapulae and forearm move as specified."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from intus.engine.errors import ModelError
from intus.engine.skeleton.bsm import (BSM_BONES, EXTRA_LIMITS, POSE_DOF, ROOT_TRANSLATION, SPINE_LEVELS,
                                 pose_from_dict)
from intus.engine.skeleton.geometry import load_bone_meshes
from intus.engine.skeleton.kinematics import fk


def _rz(a):
    return Rotation.from_euler("z", a).as_matrix()


def test_pose_dof_are_skels_46(bsm):
    assert len(POSE_DOF) == 46 == len(set(POSE_DOF))
    assert POSE_DOF[:3] == ("pelvis_tilt", "pelvis_list", "pelvis_rotation")
    for side in "rl":  # the list of DESIGN.md / SKEL, r then l
        assert POSE_DOF.index(f"hip_flexion_{side}") < POSE_DOF.index(f"mtp_angle_{side}")
        for stem in ("hip_flexion", "hip_adduction", "hip_rotation", "knee_angle", "ankle_angle",
                     "subtalar_angle", "mtp_angle", "scapula_abduction", "scapula_elevation",
                     "scapula_upward_rot", "elbow_flexion", "pro_sup", "wrist_flexion", "wrist_deviation"):
            assert f"{stem}_{side}" in POSE_DOF
        assert [f"shoulder_{side}_{a}" in POSE_DOF for a in "xyz"] == [True] * 3
    assert POSE_DOF.index("mtp_angle_l") < POSE_DOF.index("lumbar_bending") < POSE_DOF.index("scapula_abduction_r")
    assert POSE_DOF.index("wrist_deviation_r") < POSE_DOF.index("scapula_abduction_l")
    for seg in ("lumbar", "thorax", "head"):
        assert [POSE_DOF.index(f"{seg}_{d}") for d in ("bending", "extension", "twist")] == \
            list(range(POSE_DOF.index(f"{seg}_bending"), POSE_DOF.index(f"{seg}_bending") + 3))
    assert bsm.tree.coordinate_names == list(POSE_DOF) + list(ROOT_TRANSLATION)
    assert set(BSM_BONES) <= set(bsm.body_names) and len(BSM_BONES) == 24
    assert set(bsm.body_names) - set(BSM_BONES) == {"patella_r", "patella_l"}


def test_limits_come_from_the_model(bsm, rajagopal):
    lim = dict(zip(POSE_DOF, bsm.limits()))
    for ours, theirs in [("hip_flexion_r", "hip_flexion_r"), ("knee_angle_l", "knee_angle_l"),
                         ("shoulder_r_z", "arm_flex_r"), ("shoulder_l_x", "arm_add_l"),
                         ("elbow_flexion_r", "elbow_flex_r"), ("pro_sup_l", "pro_sup_l"),
                         ("wrist_deviation_r", "wrist_dev_r"), ("pelvis_list", "pelvis_list")]:
        assert tuple(lim[ours]) == pytest.approx(rajagopal.coordinate(theirs).range), ours
    for name, rng in EXTRA_LIMITS.items():
        assert tuple(lim[name]) == pytest.approx(rng)
    assert all(lo < hi for lo, hi in lim.values())


def test_rest_pose_equals_rajagopal(bsm, rajagopal):
    r0 = fk(rajagopal, torch.tensor(rajagopal.default_q()))
    rb = bsm.fk(pose_from_dict({}))
    shared = [n for n in bsm.body_names if n in r0.body_names]
    assert len(shared) == 21  # every Rajagopal body but the torso
    for n in shared:
        assert torch.allclose(rb.body(n), r0.body(n), atol=1e-12), n
    # the split torso meshes, posed at rest, are the Rajagopal torso meshes (each vertex once)
    torso = r0.body("torso")[0].numpy()
    raj = [m for m in load_bone_meshes(rajagopal) if m.body == "torso"]
    ref = np.concatenate([m.vertices for m in raj]) @ torso[:3, :3].T + torso[:3, 3]
    parts = [m for m in bsm.meshes if m.body in ("lumbar_body", "thorax", "head", "scapula_r", "scapula_l")]
    posed = bsm.pose_meshes(pose_from_dict({}))
    got = np.concatenate([v[0].numpy() for m, v in zip(bsm.meshes, posed) if m in parts])
    assert len(got) == len(ref)
    key = lambda a: a[np.lexsort(np.round(a, 9).T)]  # noqa: E731
    assert np.allclose(key(got), key(ref), atol=1e-12)
    assert sorted(m.name for m in parts if m.name.startswith("hat_spine_")) == \
        sorted(f"hat_spine_{v}" for lv in SPINE_LEVELS.values() for v in lv)


def test_spine_levels_are_ordered_bottom_up(bsm):
    names = [f"hat_spine_{v}" for lv in SPINE_LEVELS.values() for v in lv]
    posed = dict(zip([m.name for m in bsm.meshes], bsm.pose_meshes(pose_from_dict({}))))
    heights = [float(posed[n][0][:, 1].mean()) for n in names]
    assert heights == sorted(heights)
    assert 0.08 < bsm.spine["lumbar"].length < 0.2 and 0.2 < bsm.spine["thorax"].length < 0.35
    assert 0.05 < bsm.spine["head"].length < 0.15


@pytest.mark.parametrize("theta", [0.4, -0.3])
def test_lumbar_extension_bends_at_constant_curvature(bsm, theta):
    rest, bent = bsm.fk(pose_from_dict({})), bsm.fk(pose_from_dict({"lumbar_extension": theta}))
    pelvis = rest.body("pelvis")[0].numpy()
    assert np.allclose(pelvis, bent.body("pelvis")[0].numpy())
    for b in ("thorax", "head", "lumbar_body", "scapula_r", "humerus_l"):  # rotated by theta, sagittal
        r_rel = pelvis[:3, :3].T @ bent.body(b)[0].numpy()[:3, :3]
        assert np.allclose(r_rel, _rz(theta), atol=1e-12), b
    head_in_thorax = [np.linalg.inv(r.body("thorax")[0].numpy()) @ r.body("head")[0].numpy() for r in (rest, bent)]
    assert np.allclose(*head_in_thorax, atol=1e-12)
    # the segment end stays in the sagittal plane at chord distance 2 (L / theta) sin(theta / 2)
    seg = bsm.spine["lumbar"]
    p0 = (rest.body("lumbar_body")[0].numpy() @ np.r_[seg.base - seg.end, 1])[:3]  # lumbar base in world
    p1 = bent.body("lumbar_body")[0].numpy()[:3, 3]
    assert np.isclose(np.linalg.norm(p1 - p0), 2 * seg.length / abs(theta) * np.sin(abs(theta) / 2), atol=1e-12)
    assert np.isclose(p1[2], p0[2], atol=1e-12)
    # the thorax + head move as one rotation by theta about a centre within the lumbar segment
    a0, a1 = rest.body("thorax")[0].numpy(), bent.body("thorax")[0].numpy()
    motion = a1 @ np.linalg.inv(a0)
    r, t = motion[:2, :2], motion[:2, 3]
    centre = np.linalg.solve(np.eye(2) - r, t)
    lumbar_top = rest.body("lumbar_body")[0].numpy()[:3, 3]
    assert p0[1] < centre[1] < lumbar_top[1]
    # each of the 5 lumbar vertebrae turns theta / 5 relative to the one below
    q = bsm.q(pose_from_dict({"lumbar_extension": theta}))
    levels = bsm.level_transforms(bent, q, "lumbar")
    rots = [pelvis[:3, :3]] + [t_[0].numpy()[:3, :3] for t_ in levels]
    for lo, hi in zip(rots[:-1], rots[1:]):
        step = lo.T @ hi
        assert np.allclose(step, _rz(theta / 5 if lo is not rots[0] else theta / 10), atol=1e-12)


def test_spine_keeps_its_length_and_other_axes(bsm):
    seg = bsm.spine["thorax"]
    i = bsm.tree.body_index("thorax")
    joint = bsm.tree.joints[i]
    # one bending plane: the vertebral levels lie on one arc of the segment's length
    for values in ({"thorax_extension": -0.6}, {"thorax_bending": 0.4, "thorax_twist": 0.3}):
        qf = bsm.tree.expand(bsm.q(pose_from_dict(values)))
        pts = np.array([joint.transform(qf, fraction=t)[0, :3, 3].numpy() for t in np.linspace(0, 1, 801)])
        arc = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
        assert np.isclose(arc, seg.length, rtol=1e-6), values
    # any angles: the end lies on the circular arc of length L from +y to the end tangent
    rng = np.random.default_rng(5)
    for _ in range(20):
        values = dict(zip(("thorax_bending", "thorax_extension", "thorax_twist"), rng.uniform(-0.7, 0.7, 3)))
        x = joint.transform(bsm.tree.expand(bsm.q(pose_from_dict(values))))[0].numpy()
        p, tangent = x[:3, 3], x[:3, 1]
        alpha = np.arccos(tangent[1])
        assert np.isclose(np.linalg.norm(p), 2 * seg.length / alpha * np.sin(alpha / 2), rtol=1e-10)
        assert np.isclose(np.arccos(p[1] / np.linalg.norm(p)), alpha / 2, atol=1e-9)  # the chord bisects
        assert abs(np.linalg.det(np.stack([p, [0, 1, 0], tangent]))) < 1e-12  # in the bending plane
    # bending turns about the segment's anterior (x) axis, twist about its long axis; the
    # segment frame is the torso frame turned in the sagittal plane onto the chord
    rest = bsm.fk(pose_from_dict({}))
    lum = bsm.spine["lumbar"]
    u = (lum.end - lum.base) / lum.length
    seg_frame = _rz(np.arctan2(-u[0], u[1]))
    for dof, axis in (("lumbar_bending", "x"), ("lumbar_twist", "y")):
        bent = bsm.fk(pose_from_dict({dof: 0.3}))
        rel = rest.body("thorax")[0].numpy()[:3, :3].T @ bent.body("thorax")[0].numpy()[:3, :3]
        expect = seg_frame @ Rotation.from_euler(axis, 0.3).as_matrix() @ seg_frame.T
        assert np.allclose(rel, expect, atol=1e-12), dof
    twisted = bsm.fk(pose_from_dict({"lumbar_twist": 0.3}))
    assert torch.allclose(twisted.body("lumbar_body")[:, :3, 3], rest.body("lumbar_body")[:, :3, 3], atol=1e-12)


def test_scapulae_slide_on_the_thorax_ellipsoid(bsm):
    rng = np.random.default_rng(11)
    lim = dict(zip(POSE_DOF, bsm.limits()))
    n = 40
    pose = torch.zeros(n, 46, dtype=torch.float64)
    for side in "rl":
        for d in ("abduction", "elevation", "upward_rot"):
            lo, hi = lim[f"scapula_{d}_{side}"]
            pose[:, POSE_DOF.index(f"scapula_{d}_{side}")] = torch.tensor(rng.uniform(lo, hi, n))
    pose[:, POSE_DOF.index("thorax_extension")] = torch.tensor(rng.uniform(-0.5, 0.5, n))
    res = bsm.fk(pose)
    for side in "rl":
        sc = bsm.scapulae[side]
        thorax = res.body("thorax").numpy()
        origin = res.body(f"scapula_{side}").numpy()[:, :3, 3]
        local = np.einsum("bji,bj->bi", thorax[:, :3, :3], origin - thorax[:, :3, 3]) - sc.centre
        assert np.allclose(((local / sc.radii) ** 2).sum(1), 1.0, atol=1e-12)
        # the joint frame's z axis is the surface normal there
        m_frame = res.body(f"scapula_{side}").numpy()[:, :3, :3] @ sc.frame
        z_in_thorax = np.einsum("bji,bj->bi", thorax[:, :3, :3], m_frame[:, :, 2])
        normal = local / sc.radii ** 2
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        assert np.allclose(z_in_thorax, normal, atol=1e-12)


def test_scapula_dof_directions_are_anatomical_and_mirror(bsm):
    rest = bsm.fk(pose_from_dict({}))

    def move(dof, side, v=0.3):
        r = bsm.fk(pose_from_dict({f"scapula_{dof}_{side}": v}))
        return (r.body(f"scapula_{side}") - rest.body(f"scapula_{side}"))[0, :3, 3].numpy()

    for side, lateral in (("r", 1.0), ("l", -1.0)):
        d = move("abduction", side)
        assert d[0] > 0.01 and lateral * d[2] > 0  # protraction: forward and outward
        assert move("elevation", side)[1] > 0.02
        assert np.allclose(move("upward_rot", side), 0.0, atol=1e-12)  # turns in place
    for dof in ("abduction", "elevation"):
        r, l_ = move(dof, "r"), move(dof, "l")
        assert np.allclose(r * [1, 1, -1], l_, atol=1e-12)
    # upward rotation swings the inferior angle outward, the humerus hangs on the scapula
    posed = dict(zip([m.name for m in bsm.meshes], bsm.pose_meshes(pose_from_dict({}))))
    up = dict(zip([m.name for m in bsm.meshes], bsm.pose_meshes(pose_from_dict({"scapula_upward_rot_r": 0.3}))))
    low = int(torch.argmin(posed["scapula_r"][0][:, 1]))
    assert float(up["scapula_r"][0][low, 2] - posed["scapula_r"][0][low, 2]) > 0.005
    moved = bsm.fk(pose_from_dict({"scapula_elevation_r": 0.1}))
    rel = [np.linalg.inv(r.body("scapula_r")[0].numpy()) @ r.body("humerus_r")[0].numpy() for r in (rest, moved)]
    assert np.allclose(*rel, atol=1e-12)
    assert float((moved.body("humerus_r") - rest.body("humerus_r"))[0, 1, 3]) > 0.005


def test_pro_sup_turns_the_radius_about_the_ulna_axis(bsm):
    a, b = 0.1, 0.9
    ra, rb = bsm.fk(pose_from_dict({"pro_sup_r": a})), bsm.fk(pose_from_dict({"pro_sup_r": b}))
    ulna = ra.body("ulna_r")[0].numpy()
    assert np.allclose(ulna, rb.body("ulna_r")[0].numpy())
    rad = [np.linalg.inv(ulna) @ r.body("radius_r")[0].numpy() for r in (ra, rb)]
    motion = rad[1] @ np.linalg.inv(rad[0])  # in the ulna frame
    rv = Rotation.from_matrix(motion[:3, :3]).as_rotvec()
    assert np.isclose(np.linalg.norm(rv), b - a, atol=1e-12)
    axis = rv / np.linalg.norm(rv)
    point = np.linalg.lstsq(np.eye(3) - motion[:3, :3], motion[:3, 3], rcond=None)[0]
    assert np.allclose((np.eye(3) - motion[:3, :3]) @ point, motion[:3, 3], atol=1e-12)  # a pure rotation
    ulna_mesh = [m for m in bsm.meshes if m.body == "ulna_r"][0].vertices
    distal = ulna_mesh[np.argmin(ulna_mesh[:, 1])]
    elbow = np.zeros(3)  # the elbow joint frame is the ulna's origin
    along = (distal - elbow) / np.linalg.norm(distal - elbow)
    assert np.degrees(np.arccos(abs(along @ axis))) < 15  # along the forearm
    assert np.linalg.norm(np.cross(distal - point, axis)) < 0.015  # passes by the distal ulna
    hand = [np.linalg.inv(r.body("radius_r")[0].numpy()) @ r.body("hand_r")[0].numpy() for r in (ra, rb)]
    assert np.allclose(*hand, atol=1e-12)  # the hand follows the radius


def test_bsm_is_differentiable_at_rest(bsm):
    pose = torch.zeros(1, 46, dtype=torch.float64, requires_grad=True)
    verts = bsm.pose_meshes(pose)
    total = sum(v.sum() for v in verts)
    total.backward()
    assert torch.isfinite(pose.grad).all()
    assert float(pose.grad[0, POSE_DOF.index("lumbar_extension")].abs()) > 0
    x = (torch.randn(1, 46, dtype=torch.float64) * 0.2).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: bsm.fk(p).joint_centres, (x,), eps=1e-6, atol=1e-6)


def test_pose_input_errors(bsm):
    with pytest.raises(ModelError, match="46"):
        bsm.fk(torch.zeros(1, 45))
    with pytest.raises(ModelError, match="unknown"):
        pose_from_dict({"lumbar_flexion": 0.1})
    out = bsm.fk(torch.zeros(3, 46), torch.tensor([[0.1, 1.0, 0.2]]))
    assert torch.allclose(out.body("pelvis")[:, :3, 3], torch.tensor([0.1, 1.0, 0.2]).expand(3, 3))
