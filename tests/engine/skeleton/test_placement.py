"""Landmarks, joint centres and the subject-scaled skeleton inside Anny bodies."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from intus.engine.skeleton.landmarks import LANDMARKS, anny_landmarks, build_anny_landmarks
from intus.engine.mesh import winding_numbers
from intus.engine.skeleton.placement import (JOINT_TARGETS, SOFT_TISSUE_MM, generic_skeleton, joint_centres,
                                       place_skeleton, rotation_between)

#: shapes spanning Anny's adult phenotypes (gender 0 male .. 1 female)
SHAPES = [
    {"gender": 0.0, "height": 1.0, "weight": 1.0, "muscle": 1.0, "age": 0.8},
    {"gender": 1.0, "height": 0.0, "weight": 0.0, "muscle": 0.0, "age": 0.8},
    {"gender": 0.5, "height": 0.5, "weight": 0.5, "muscle": 0.5, "age": 0.8, "proportions": 1.0},
    {"gender": 1.0, "height": 0.9, "weight": 0.9, "muscle": 0.2, "age": 0.78, "proportions": 0.0},
    {"gender": 0.0, "height": 0.2, "weight": 0.1, "muscle": 0.9, "age": 0.83},
]


def _rest(anny, shape):
    with torch.no_grad():
        out = anny(anny.shape_from_dict(shape), anny.zero_pose())
    return out.vertices[0].double().numpy()


def test_shipped_landmarks_are_the_builders_output_and_linear(anny):
    lms = anny_landmarks()
    assert set(LANDMARKS) <= set(lms.names) and lms.n_vertices == anny.num_vertices
    rebuilt = build_anny_landmarks(anny)  # the committed JSON is what the rules give
    for a, b in zip(lms.landmarks, rebuilt.landmarks):
        assert a.name == b.name and a.vertices == b.vertices
        np.testing.assert_allclose(a.weights, b.weights, atol=1e-5)
    v1, v2 = _rest(anny, SHAPES[0]), _rest(anny, SHAPES[1])
    np.testing.assert_allclose(lms.positions(0.3 * v1 + 0.7 * v2),
                               0.3 * lms.positions(v1) + 0.7 * lms.positions(v2), atol=1e-9)
    np.testing.assert_allclose(lms.matrix() @ v1, lms.positions(v1), atol=1e-9)
    t = torch.as_tensor(np.stack([v1, v2]))
    np.testing.assert_allclose(lms.positions(t).numpy(), np.stack([lms.positions(v1), lms.positions(v2)]))
    # the landmarks sit on the correct sides and in the anatomical order (template, LPS)
    p = lms.as_dict(_rest(anny, {}))
    for s, sign in (("L", 1), ("R", -1)):
        assert sign * p[f"ASIS.{s}"][0] > 0 and sign * p[f"femoral_epicondyle_lat.{s}"][0] > sign * p[f"femoral_epicondyle_med.{s}"][0]
        assert p[f"ASIS.{s}"][1] < p[f"PSIS.{s}"][1]  # ASIS anterior (-y) of PSIS
        assert p[f"acromion.{s}"][2] > p[f"humeral_epicondyle_lat.{s}"][2] > p[f"radial_styloid.{s}"][2]
        assert p[f"trochanter.{s}"][2] > p[f"femoral_epicondyle_lat.{s}"][2] > p[f"malleolus_lat.{s}"][2]
    assert p["vertex"][2] > p["C7"][2] > p["suprasternale"][2]


def test_hip_centre_is_harringtons_regression():
    # an axis-aligned pelvis in model axes (+X anterior, +Y up, +Z right), metres -> LPS mm
    asis_r, asis_l = np.array([0.06, 1.0, 0.12]), np.array([0.06, 1.0, -0.12])
    psis_r, psis_l = np.array([-0.10, 1.0, 0.04]), np.array([-0.10, 1.0, -0.04])
    model = {"ASIS.R": asis_r, "ASIS.L": asis_l, "PSIS.R": psis_r, "PSIS.L": psis_l}
    lm = {k: np.zeros(3) for k in LANDMARKS}
    # plausible rest of the body so that every method has its inputs
    rest = {"acromion.R": [0, 1.45, 0.19], "acromion.L": [0, 1.45, -0.19], "C7": [-0.09, 1.5, 0],
            "suprasternale": [0.05, 1.44, 0], "vertex": [0, 1.75, 0]}
    for s, z in (("R", 1), ("L", -1)):
        rest.update({f"femoral_epicondyle_lat.{s}": [0, 0.5, z * 0.14], f"femoral_epicondyle_med.{s}": [0, 0.5, z * 0.04],
                     f"malleolus_lat.{s}": [0, 0.07, z * 0.13], f"malleolus_med.{s}": [0, 0.08, z * 0.06],
                     f"humeral_epicondyle_lat.{s}": [0, 1.15, z * 0.24], f"humeral_epicondyle_med.{s}": [0, 1.15, z * 0.17],
                     f"radial_styloid.{s}": [0.02, 0.85, z * 0.25], f"ulnar_styloid.{s}": [-0.02, 0.85, z * 0.2],
                     f"heel.{s}": [-0.06, 0.02, z * 0.1], f"toe.{s}": [0.2, 0.02, z * 0.1],
                     f"MT1.{s}": [0.13, 0.02, z * 0.06], f"MT5.{s}": [0.11, 0.02, z * 0.14], f"MCP3.{s}": [0.0, 0.75, z * 0.25],
                     f"iliocristale.{s}": [-0.02, 1.04, z * 0.16], f"trochanter.{s}": [-0.02, 0.92, z * 0.19],
                     f"ear.{s}": [0, 1.62, z * 0.08]})
    for k, v in {**rest, **model}.items():
        lm[k] = np.asarray(v, float)
    mm = {k: np.array([-1000 * v[2], -1000 * v[0], 1000 * v[1]]) for k, v in lm.items()}  # model m -> LPS mm
    jc = joint_centres(mm)
    # independent computation: bone = skin moved by the CT thicknesses along the pelvis x (anterior)
    a_r, a_l = asis_r[0] - SOFT_TISSUE_MM["ASIS"] / 1000, asis_l[0] - SOFT_TISSUE_MM["ASIS"] / 1000
    p_x = psis_r[0] + SOFT_TISSUE_MM["PSIS"] / 1000
    pw_mm, pd_mm = 240.0, 1000 * (a_r - p_x)
    for side, z in (("r", 1), ("l", -1)):
        expect = np.array([a_r + (-0.24 * pd_mm - 9.9) / 1000, 1.0 + (-0.30 * pw_mm - 10.9) / 1000,
                           z * (0.33 * pw_mm + 7.3) / 1000])
        np.testing.assert_allclose(jc.joints[f"hip_{side}"], expect, atol=1e-9)
        np.testing.assert_allclose(jc.joints[f"walker_knee_{side}"], [0, 0.5, z * 0.09], atol=1e-12)
        np.testing.assert_allclose(jc.joints[f"elbow_{side}"], [0, 1.15, z * 0.205], atol=1e-12)
        np.testing.assert_allclose(jc.joints[f"radius_hand_{side}"], [0, 0.85, z * 0.225], atol=1e-12)
        # the ankle: the intermalleolar point across, its height the lateral malleolus' less the
        # generic joint's depth below the bony one, scaled by the bony foot length (heel -> toe)
        g = generic_skeleton()
        k = (0.26 - (SOFT_TISSUE_MM["heel"] + SOFT_TISSUE_MM["toe"]) / 1000) / np.linalg.norm(
            g.rest[f"toe_{side}"] - g.rest[f"heel_{side}"])
        depth = g.rest[f"malleolus_lat_{side}"][1] - g.joints[f"ankle_{side}"][1]
        assert 0.005 < depth < 0.02  # the BSM's talocrural centre lies below its malleoli
        np.testing.assert_allclose(jc.joints[f"ankle_{side}"], [0, 0.07 - k * depth, z * 0.095], atol=1e-12)
    assert jc.breadths["pelvis_width"] == pytest.approx(0.24)
    assert jc.breadths["pelvis_depth"] == pytest.approx(pd_mm / 1000)
    assert jc.joints["lumbosacral"][0] < 0.06 and abs(jc.joints["lumbosacral"][2]) < 1e-12


def test_every_joint_centre_lies_inside_the_body(anny):
    lms = anny_landmarks()
    faces = np.asarray(anny.faces)
    for shape in SHAPES:
        v = _rest(anny, shape)
        jc = joint_centres(lms.as_dict(v))
        world = jc.world_mm()
        pts = np.array([world[k] for k in JOINT_TARGETS])
        w = winding_numbers(pts, v, faces)
        outside = [k for k, x in zip(JOINT_TARGETS, w) if x < 0.5]
        assert not outside, f"{shape}: joint centres outside the body: {outside}"
        # and the anatomical order holds
        up = {k: world[k][2] for k in JOINT_TARGETS}
        for s in "rl":
            assert up[f"hip_{s}"] > up[f"walker_knee_{s}"] > up[f"ankle_{s}"] > up[f"mtp_{s}"] - 30
            assert up[f"acromial_{s}"] > up[f"elbow_{s}"] > up[f"radius_hand_{s}"]
        assert up["head_spine"] > up["thorax_spine"] > up["lumbar_spine"] > up["lumbosacral"]


def test_placed_joints_coincide_with_the_regressed_centres_and_bones_grow_with_stature(anny):
    lms = anny_landmarks()
    lengths = []
    statures = []
    for h in (0.1, 0.5, 0.9):
        v = _rest(anny, {"gender": 0.3, "height": h, "age": 0.8})
        sk = place_skeleton(v, lms, skeleton="rules")  # the learned correction moves them on purpose
        target = sk.centres.world_mm()
        placed = sk.joint_centres_mm()
        err = max(float(np.linalg.norm(placed[k] - target[k])) for k in target if k in placed)
        assert err < 1e-6, f"joints off their regressed centres by {err} mm"
        assert sk.ik_residual_mm < 20.0  # the rest pose explains the regressed joints
        m = sk.measurements_mm()
        lengths.append([m["femur"], m["tibia"], m["humerus"], m["forearm"]])
        statures.append(float(np.ptp(v[:, 2])))
        # the skeleton stands where the body does: the feet bones reach the floor region
        bones = sk.bone_meshes()
        low = min(float(b.vertices[:, 2].min()) for b in bones)
        assert abs(low - float(v[:, 2].min())) < 40.0
    lengths = np.array(lengths)
    assert statures[0] < statures[1] < statures[2]
    assert np.all(np.diff(lengths, axis=0) > 0), f"bone lengths do not grow with stature:\n{lengths}"


def test_rotation_between_is_the_smallest_rotation():
    rng = np.random.default_rng(3)
    for _ in range(20):
        a, b = rng.normal(size=3), rng.normal(size=3)
        r = rotation_between(a, b)
        np.testing.assert_allclose(r @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-12)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        axis = np.cross(a, b)
        np.testing.assert_allclose(r @ axis, axis, atol=1e-9)  # turns about a x b only
    np.testing.assert_allclose(rotation_between([1, 0, 0], [-1, 0, 0]) @ [1, 0, 0], [-1, 0, 0], atol=1e-12)


def _ik_energy(sk, q):
    """The rest-pose IK's energy (its residuals and limit term) of skeleton ``sk`` at ``q``."""
    from intus.engine.skeleton.placement import _IK_WEIGHTS, _ik_problem, _scaled_tree, generic_skeleton

    g = generic_skeleton()
    residuals, lo, hi, _ = _ik_problem(_scaled_tree(g, sk.scales), g, sk.centres, sk.scales)
    lim = torch.as_tensor(np.isfinite(lo))
    lo_t, hi_t = torch.as_tensor(lo)[lim], torch.as_tensor(hi)[lim]
    r = residuals(q[None])[0]
    y = q[lim]
    return (r ** 2).sum() + _IK_WEIGHTS["limits"] * ((torch.relu(y - hi_t) + torch.relu(lo_t - y)) ** 2).sum()


def test_rest_pose_ik_converges_to_a_minimum(rig):
    """Levenberg-Marquardt ends at a minimum of the IK energy, checked independently of the
    solver: the autograd gradient vanishes and the Newton step (exact Hessian) is tiny."""
    sk = rig.skeleton
    assert sk.ik["stop"] == "ptol" and sk.ik["evaluations"] < 60, sk.ik
    q = torch.as_tensor(sk.q_rest).clone().requires_grad_(True)
    e = _ik_energy(sk, q)
    (grad,) = torch.autograd.grad(e, q)
    assert float(e.detach()) == pytest.approx(sk.ik["energy"], rel=1e-12)
    hess = torch.autograd.functional.hessian(lambda z: _ik_energy(sk, z), q.detach())
    newton = torch.linalg.solve(hess, grad)
    assert float(grad.abs().max()) < 1e-6 and float(newton.abs().max()) < 1e-4, (grad, newton)
    assert torch.linalg.eigvalsh(hess).min() > 0  # a minimum, not a saddle
    # about the former LBFGS solver's joint residual on this body (10.06 mm; 10.41 mm now):
    # it was 9.42 mm while a uniform bi-acromial scale of the shoulder blades lifted their
    # glenohumeral centres toward the skin acromions, which lie over the deltoid, lateral to
    # the bone; scaled as the thorax they lie on, the scapulae near neutral fall ~10 mm short
    assert sk.ik_residual_mm < 11.0
    # the thorax, the lumbar twist and the shoulder blades stay near neutral (without their
    # prior the minimum pitched the thorax to 45 deg and slid the scapulae to their limits)
    from intus.engine.skeleton.bsm import POSE_DOF
    from intus.engine.skeleton.placement import _IK_NEUTRAL

    neutral = [i for i, c in enumerate(POSE_DOF) if c.startswith(_IK_NEUTRAL)]
    assert np.abs(sk.q_rest[neutral]).max() < 0.2


def test_scaled_scapulae_sit_where_the_scaled_thorax_puts_them():
    """On a thorax scaled unevenly (wide, short, shallow) the shoulder blades, scaled as the
    thorax, rest at q = 0 on the scaled ellipsoid at the scaled generic contact, unturned: the
    acromions are the generic ones scaled per axis about the thorax (before, the ellipsoid
    joint slid each scapula to the point with the generic normal, ~S^2 out along the width)."""
    from intus.engine.skeleton.bsm import POSE_DOF
    from intus.engine.skeleton.kinematics import fk
    from intus.engine.skeleton.placement import _scaled_tree, generic_skeleton

    g = generic_skeleton()
    s_thorax = np.array([0.9, 0.88, 1.3])
    scales = {b: np.ones(3) for b in g.bsm.tree.body_names}
    scales.update({"thorax": s_thorax, "scapula_r": s_thorax, "scapula_l": s_thorax})
    q = torch.zeros(1, len(POSE_DOF) + 3, dtype=torch.float64)
    res0, res = fk(g.bsm.tree, q), fk(_scaled_tree(g, scales), q)
    t0, t1 = res0.body("thorax")[0].numpy(), res.body("thorax")[0].numpy()
    for s in "rl":
        body, p = g.bony[f"acromion_{s}"]
        a0 = np.linalg.inv(t0) @ res0.body(body)[0].numpy() @ np.r_[p, 1.0]
        a1 = np.linalg.inv(t1) @ res.body(body)[0].numpy() @ np.r_[scales[body] * p, 1.0]
        np.testing.assert_allclose(a1[:3], s_thorax * a0[:3], atol=1e-9)
        rel = np.linalg.inv(t1) @ res.body(body)[0].numpy()
        np.testing.assert_allclose(rel[:3, :3], (np.linalg.inv(t0) @ res0.body(body)[0].numpy())[:3, :3], atol=1e-12)


def test_rest_pose_is_independent_of_the_thread_count_and_stable_under_tiny_changes(anny):
    lms = anny_landmarks()
    v = _rest(anny, SHAPES[2])
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = place_skeleton(v, lms)
        torch.set_num_threads(2)
        two = place_skeleton(v, lms)
    finally:
        torch.set_num_threads(old)
    nudged = place_skeleton(v + np.random.default_rng(0).normal(scale=1e-9, size=v.shape), lms)
    upright = one.q_rest.copy()
    upright[: len(upright) - 3] = 0.0  # q = 0: Rajagopal's upright pose, the rest pose's root
    for other, tol in ((two, 1e-6), (nudged, 0.01)):  # mm
        for q in (None, upright):
            a, b = one.joint_centres_mm(q), other.joint_centres_mm(q)
            err = max(float(np.linalg.norm(a[k] - b[k])) for k in a)
            assert err < tol, (q is None, err)
        assert np.abs(other.q_rest - one.q_rest).max() < 1e-4


def test_bone_meshes_follow_the_world_rotation_like_the_joint_centres(rig):
    """A skeleton placed in a turned body (``world`` rotated, as the skel predictor places it):
    its bone meshes turn with its joint centres (the bones were once left unturned)."""
    import dataclasses

    from intus.engine.body.model import WorldTransform

    sk = rig.skeleton
    w = sk.world
    c, s = np.cos(0.4), np.sin(0.4)
    r = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.array([[1.0, 0, 0], [0, np.cos(0.2), -np.sin(0.2)],
                                                                      [0, np.sin(0.2), np.cos(0.2)]])
    t = np.array([12.0, -40.0, 300.0])
    turned = dataclasses.replace(sk, world=WorldTransform(r @ w.rotation, t, w.scale))
    move = lambda x: (np.asarray(x) - w.translation_mm) @ r.T + t  # noqa: E731
    for a, b in zip(sk.bone_meshes(), turned.bone_meshes()):
        assert a.name == b.name
        np.testing.assert_allclose(b.vertices, move(a.vertices), atol=1e-6)
    ja, jb = sk.joint_centres_mm(), turned.joint_centres_mm()
    for k in ja:
        np.testing.assert_allclose(jb[k], move(ja[k]), atol=1e-6)
