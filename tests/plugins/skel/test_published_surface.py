"""The published SKEL path on a human-shaped stand-in pickle (Anny + the BSM rig,
:mod:`.skel_standin`): per-bone scaling with the shape, and registration to surfaces of
other topologies (a re-meshed SKEL skin, an Anny fitted body through the predictor)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import body_models  # noqa: F401  (in the dev extra: fails, does not skip, where it is missing)

from intus.engine.errors import InputError
from intus.engine.jobs import CancelToken, Progress
from intus.engine.mesh import winding_numbers
from intus.engine.skeleton.geometry import opensim_to_lps
from intus.plugins.skel import SkelPredictor
from intus.plugins.skel.published import SurfaceFitOptions, check_surface, fit_to_surface

from .conftest import BODY_SHAPE as SHAPE
from .skel_standin import TEMPLATE_SHAPE

#: a shaped body of the stand-in (stature and build away from the template)
BETAS = 0.7 * np.array([-2.0, -0.4, 0.3, 0.0, -0.1, 0.6, 0.2, -0.2, -1.0, -0.1])


def remesh(v, f, jitter_mm=1.0, seed=0):
    """Another topology of the same surface: every triangle split in four at its edge
    midpoints, every vertex jittered."""
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    edges, inv = np.unique(e, axis=0, return_inverse=True)
    m01, m12, m20 = len(v) + inv.reshape(3, -1)
    v2 = np.concatenate([v, 0.5 * (v[edges[:, 0]] + v[edges[:, 1]])])
    f2 = np.concatenate([np.stack(t, 1) for t in ((f[:, 0], m01, m20), (f[:, 1], m12, m01),
                                                   (f[:, 2], m20, m12), (m01, m12, m20))])
    return v2 + np.random.default_rng(seed).normal(0.0, jitter_mm, v2.shape), f2


def joint_errors(skel, fit, truth):
    got = skel.forward(fit.betas, fit.pose, translation_m=fit.translation_m, rotation=fit.rotation)
    return {k: float(np.linalg.norm(got.joint_centres[k] - truth.joint_centres[k])) for k in truth.joint_centres}


def test_a_taller_body_has_proportionally_longer_bones(human_standin, human_skel):
    skel = human_skel
    tall = human_standin.betas_for({**TEMPLATE_SHAPE, "height": 0.95})
    zero, out = skel.forward(), skel.forward(tall)
    with torch.no_grad():
        bones0 = skel.forward_torch(torch.zeros(10), torch.zeros(46), torch.zeros(3))[1].double().numpy()
    np.testing.assert_allclose(bones0, human_standin.data["skel_template_v"], atol=1e-6)  # m: the template
    assert np.ptp(out.skin.vertices[:, 2]) > 1.04 * np.ptp(zero.skin.vertices[:, 2])  # taller
    bent = skel.forward(tall, {"knee_angle_r": 0.9, "elbow_flexion_l": 1.0, "hip_flexion_l": 0.5})
    for bone, end in (("femur_r", "tibia_r"), ("tibia_r", "talus_r"), ("humerus_r", "ulna_r"),
                      ("femur_l", "tibia_l"), ("tibia_l", "talus_l"), ("humerus_l", "ulna_l")):
        def along(o):
            a, b = o.joint_centres[bone], o.joint_centres[end]
            axis = (b - a) / np.linalg.norm(b - a)
            p = ({m.name: m for m in o.bone_meshes}[bone].vertices - a) @ axis
            gap = np.linalg.norm({m.name: m for m in o.bone_meshes}[bone].vertices - a, axis=1).min()
            return np.linalg.norm(b - a), np.ptp(p), gap

        (l0, e0, g0), (l1, e1, g1), (l2, e2, g2) = along(zero), along(out), along(bent)
        ratio = l1 / l0
        assert ratio > 1.04, bone
        assert e1 / e0 == pytest.approx(ratio, rel=0.02), bone  # bone extent follows the limb length
        assert e2 / e0 == pytest.approx(ratio, rel=0.02), bone  # and keeps it when posed
        assert l2 == pytest.approx(l1, rel=1e-3)
        # the bone stays on its joint: its gap to the joint scales with it (a few mm)
        assert g1 == pytest.approx(ratio * g0, abs=1.0) and g2 == pytest.approx(g1, abs=0.5), bone


#: poses fitted back from their surface alone: the right leg and left arm bent, and the mirror
POSE_A = ({"knee_angle_r": 0.5, "hip_flexion_r": 0.3, "elbow_flexion_l": 0.4, "shoulder_r_x": 0.2,
           "lumbar_extension": 0.1, "pelvis_rotation": 0.15}, (20.0, -30.0, 900.0))
POSE_B = ({"knee_angle_l": 0.6, "hip_flexion_l": 0.4, "elbow_flexion_r": 0.5, "shoulder_l_x": 0.25,
           "lumbar_bending": 0.08, "pelvis_rotation": -0.1}, (-15.0, 10.0, 880.0))


@pytest.mark.parametrize("posed_as, seed", [(POSE_A, 3), (POSE_B, 1)], ids=["pose_a-seed3", "pose_b-seed1"])
def test_surface_fit_recovers_a_remeshed_skel_body(human_skel, posed_as, seed):
    """SKEL posed and shaped, its skin re-meshed (another topology, jittered 1 mm): fitted
    back from the surface alone (no joint targets), to convergence.

    Bounds from the measured spread (pose A with re-mesh seeds 0-6 and pose B with 0-2, at
    1 and 2 torch threads, which give the same fit: it runs on one): surface means 0.73-0.77 mm,
    p95 1.8-1.9 mm; joint errors mean 1.0-1.2 mm, max 3.3-6.8 mm (a scapula), the named joints
    at most 3.3 mm. The schedule this replaced, a fixed number of rounds, stopped with the left
    arm bent on pose A seed 3 (hand 18.5 mm off, as another machine reported for seed 0)."""
    skel = human_skel
    pose, translation_mm = posed_as
    truth = skel.forward(BETAS, pose, translation_mm=translation_mm)
    v, f = remesh(truth.skin.vertices, truth.skin.faces, seed=seed)
    assert len(v) != skel.num_skin_vertices
    fit = fit_to_surface(skel, v, f)
    m = fit.metrics
    assert m["converged"] and m["rounds"] < 10 + SurfaceFitOptions().max_polish_rounds, m
    assert m["target_to_skel_mean_mm"] < 2.0 and m["skel_to_target_mean_mm"] < 2.0, m
    assert m["target_to_skel_p95_mm"] < 4.5 and m["skel_to_target_p95_mm"] < 4.5, m
    err = joint_errors(skel, fit, truth)
    assert np.mean(list(err.values())) < 3.0 and max(err.values()) < 12.0, err
    for k in ("pelvis", "femur_r", "tibia_r", "talus_r", "femur_l", "tibia_l", "humerus_r", "humerus_l",
              "ulna_r", "ulna_l", "hand_r", "hand_l", "head"):
        assert err[k] < 7.0, (k, err[k])


def test_surface_fit_with_joint_targets_recovers_a_strong_pose(human_skel):
    """A flexed elbow and knee: with (noisy, 8 mm) joint targets every joint comes back.
    Measured (re-mesh / noise seeds 1/2 and 4/5): surface means 0.71-0.78 mm, worst joint
    3.3-4.5 mm, joints 11.8-12.0 mm from their noisy targets (8 mm per axis: ~13 mm expected)."""
    skel = human_skel
    pose = {"knee_angle_r": 0.8, "hip_flexion_r": 0.5, "elbow_flexion_l": 1.0, "shoulder_r_x": 0.3,
            "lumbar_extension": 0.1, "head_twist": 0.3}
    truth = skel.forward(BETAS, pose, translation_mm=(-10.0, 20.0, 950.0))
    v, f = remesh(truth.skin.vertices, truth.skin.faces, seed=1)
    rng = np.random.default_rng(2)
    targets = {k: x + rng.normal(0.0, 8.0, 3) for k, x in truth.joint_centres.items()}
    fit = fit_to_surface(skel, v, f, targets)
    m = fit.metrics
    assert m["converged"], m
    assert m["target_to_skel_mean_mm"] < 2.0 and m["skel_to_target_mean_mm"] < 2.0, m
    err = joint_errors(skel, fit, truth)
    assert max(err.values()) < 10.0, err
    assert m["joint_targets"] == 24 and m["joint_target_mean_mm"] < 20.0


def test_predictor_fits_the_published_skel_to_an_anny_body(anny, posed, human_standin, tmp_path):
    """End to end: an Anny fitted body (another topology than SKEL's, another shape than the
    stand-in's template, posed) -> published SKEL bones inside it. Threshold: the published
    SKEL-to-SMPL fits are 9-11 mm mean vertex distance (thesis 4.6); here the stand-in's
    linear shape space and its re-rigged skinning approximate Anny's body, measured about
    2.5 mm both ways, so 6 mm mean leaves margin and still fails a misplaced limb."""
    verts = posed[1]  # BODY_SHAPE (not the stand-in's template), right knee and hip flexed
    seen = []
    pred = SkelPredictor()
    res = pred.predict({"skel_model": human_standin.path,
                                   "fitted_body": {"model": "anny", "shape": SHAPE, "vertices": verts}},
                                  Progress(lambda f, m: seen.append(f)), CancelToken())
    assert set(res) >= {"bone_meshes", "joint_centres", "pose", "skin", "betas", "metrics"}
    m = res["metrics"]
    assert m["correspondence"] == "surface" and m["joint_targets"] == 24  # Intus BSM joints as targets
    assert m["target_to_skel_mean_mm"] < 6.0 and m["skel_to_target_mean_mm"] < 6.0, m
    assert m["target_to_skel_p95_mm"] < 20.0, m
    assert seen[-1] == pytest.approx(1.0) and all(b >= a - 1e-9 for a, b in zip(seen, seen[1:]))
    joints = res["joint_centres"]
    # inside the body (the scapulothoracic joints lie on the rib cage just under the skin of
    # the back, where a few mm of the stand-in's regressor decide: not checked)
    names = [k for k in joints if not k.startswith("scapula")]
    w = winding_numbers(np.array([joints[k] for k in names]), verts, np.asarray(anny.faces))
    assert (w > 0.5).all(), [k for k, x in zip(names, w) if x <= 0.5]
    # the pose shows through: right knee and hip flexed, left knee straight
    assert res["pose"]["knee_angle_r"] > 0.6 and res["pose"]["hip_flexion_r"] > 0.3
    assert abs(res["pose"]["knee_angle_l"]) < 0.25
    # bones of the body's size: the femur spans its hip-knee distance
    femur = {b.name: b for b in res["bone_meshes"]}["femur_r"].vertices
    hip, knee = joints["femur_r"], joints["tibia_r"]
    span = np.ptp((femur - hip) @ ((knee - hip) / np.linalg.norm(knee - hip)))
    assert 0.9 < span / np.linalg.norm(knee - hip) < 1.25
    # exported: posed bones, SKEL's parameters, joints, metrics
    paths = pred.export(res, tmp_path)
    assert (tmp_path / "meshes" / "femur_r.ply").is_file() and (tmp_path / "meshes" / "bones.glb").is_file()
    params = json.loads(paths["params"].read_text())
    assert len(params["betas"]) == 10 and params["pose_rad"]["knee_angle_r"] > 0.6
    assert json.loads(paths["metrics"].read_text())["correspondence"] == "surface"


def test_published_path_refuses_missing_or_degenerate_inputs(human_standin, human_skel):
    pred = SkelPredictor(published_model=human_standin.path)
    with pytest.raises(InputError, match="fitted body"):
        pred.predict({}, Progress(), CancelToken())
    with pytest.raises(InputError, match="shape"):
        pred.predict({"fitted_body": {"model": "anny", "vertices": np.zeros((200, 3))}}, Progress(), CancelToken())
    v = human_skel.forward().skin.vertices
    flat = v.copy()
    flat[:, 1] = 0.0
    with pytest.raises(InputError, match="flat"):
        pred.predict({"skel_vertices": flat[:-1]}, Progress(), CancelToken())  # not SKEL's vertex count
    with pytest.raises(InputError, match="tall"):
        check_surface(2.0 * v)  # 3.3 m tall
    with pytest.raises(InputError, match="at least 100"):
        check_surface(v[:50])
    with pytest.raises(InputError, match="non-finite"):
        check_surface(np.where(np.arange(len(v))[:, None] == 3, np.nan, v))
    with pytest.raises(InputError, match="no area"):
        check_surface(v, np.zeros((10, 3), np.int64))
