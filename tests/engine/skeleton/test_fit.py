"""Fitting the rig's pose to posed bodies: known poses are recovered."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from intus.engine.errors import InputError, JobCancelled
from intus.engine.jobs import CancelToken
from intus.engine.mesh import Mesh
from intus.engine.skeleton.fit import COORDS, FitOptions, fit_sequence, fit_to_mesh

#: a pose away from the rest pose (offsets from q_rest, rad / m)
MOVES = {
    "pelvis_tilt": 0.15, "pelvis_list": -0.08, "pelvis_rotation": 0.25,
    "hip_flexion_r": 0.5, "hip_adduction_r": 0.1, "hip_rotation_r": 0.25, "knee_angle_r": 0.8,
    "hip_flexion_l": -0.25, "hip_adduction_l": -0.1, "knee_angle_l": 0.35,
    "ankle_angle_r": 0.2, "ankle_angle_l": -0.15,
    "lumbar_extension": -0.15, "lumbar_bending": 0.08, "thorax_extension": -0.1, "thorax_twist": 0.15,
    "head_extension": 0.15,
    "shoulder_r_x": -0.5, "shoulder_r_z": 0.4, "elbow_flexion_r": 0.5,
    "shoulder_l_z": -0.3, "elbow_flexion_l": 0.4, "pro_sup_r": -0.5,
}


def _pose(rig, moves, trans=(0.04, -0.02, 0.03)):
    q = rig.q_rest.copy()
    for k, d in moves.items():
        q[COORDS.index(k)] += d
    q[-3:] += np.asarray(trans)
    with torch.no_grad():
        out = rig(torch.as_tensor(q[None]))
    joints = {n: out.joints[0, i].numpy() for i, n in enumerate(rig.joint_names)}
    return q, out.vertices[0].numpy(), joints


def _dof_error_deg(q_fit, q_true, names):
    idx = [COORDS.index(n) for n in names]
    return np.degrees(np.abs(q_fit[idx] - q_true[idx]))


def test_fit_recovers_a_known_pose_from_the_rigs_own_output(rig, torch_threads):
    q_true, v, joints = _pose(rig, MOVES)
    fit = fit_to_mesh(rig, Mesh(v, rig.faces), target_joints=joints, options=FitOptions(threads=torch_threads))
    err = _dof_error_deg(fit.q, q_true, MOVES)
    assert err.mean() <= 2.0, dict(zip(MOVES, err.round(2)))
    assert fit.mode == "correspondence" and fit.mean_mm < 3.0
    assert np.linalg.norm(fit.q[-3:] - q_true[-3:]) < 0.005  # root translation (m)
    assert [s["stage"] for s in fit.stages] == ["root", "limbs", "all"]
    assert fit.stages[-1]["energy"] < fit.stages[0]["energy"]
    # without given joints the target's own landmarks give them (regressed from its vertices)
    fit2 = fit_to_mesh(rig, v, options=FitOptions(threads=torch_threads))
    # measured 1.95 deg and 2.29 mm at 1 and at 2 threads (the same fit)
    assert _dof_error_deg(fit2.q, q_true, MOVES).mean() <= 3.0 and fit2.mean_mm < 5.0


def test_sequences_warm_start_from_the_previous_frame(rig):
    frames, truth, joints = [], [], []
    for t in (0.0, 0.5, 1.0):
        moves = {k: d * (0.6 + 0.4 * t) for k, d in MOVES.items()}
        q, v, j = _pose(rig, moves, trans=(0.04 + 0.02 * t, -0.02, 0.03))
        frames.append(v)
        truth.append(q)
        joints.append(j)
    fits = fit_sequence(rig, frames, target_joints=joints)
    for f, q in zip(fits, truth):
        assert _dof_error_deg(f.q, q, MOVES).mean() <= 2.0
    assert [len(f.stages) for f in fits] == [3, 1, 1]
    assert max(f.evaluations for f in fits[1:]) < fits[0].evaluations


@pytest.mark.parametrize("threads, seed", [(1, 5), (2, 5), (1, 6)])
def test_any_topology_fits_by_nearest_points(rig, threads, seed):
    """Measured over threads 1/2 and seeds 5, 6, 7: mean distance 2.54-2.64 mm, DOF errors
    mean 0.68-0.87 deg and max 1.4-2.5 deg (the same fit at 1 and 2 threads)."""
    q_true, v, _ = _pose(rig, {k: MOVES[k] for k in ("knee_angle_r", "hip_flexion_r", "elbow_flexion_r",
                                                     "shoulder_r_x", "lumbar_extension")})
    rng = np.random.default_rng(seed)
    pts = v[rng.choice(len(v), 7000, replace=False)] + rng.normal(scale=0.5, size=(7000, 3))
    fit = fit_to_mesh(rig, pts, options=FitOptions(chamfer_points=4000, vertex_count=2000, threads=threads))
    assert fit.mode == "chamfer" and fit.mean_mm < 4.0
    big = ("knee_angle_r", "hip_flexion_r", "elbow_flexion_r", "shoulder_r_x", "lumbar_extension")
    err = _dof_error_deg(fit.q, q_true, big)
    assert err.mean() < 2.5 and err.max() < 5.0, dict(zip(big, err.round(2)))  # surfaces slide: looser


def test_bad_targets_and_cancel(rig):
    with pytest.raises(InputError, match="target body"):
        fit_to_mesh(rig, np.zeros((5, 2)))
    with pytest.raises(InputError, match="non-finite"):
        fit_to_mesh(rig, np.full((100, 3), np.nan))
    token = CancelToken()
    token.cancel()
    with pytest.raises(JobCancelled):
        fit_to_mesh(rig, rig.rest_vertices_mm, cancel=token)


def test_lm_residuals_square_to_the_energy(rig):
    from intus.engine.skeleton.fit import _Problem, _initial_q, regressed_joints

    _, v, joints = _pose(rig, MOVES)
    rng = np.random.default_rng(2)
    q = torch.as_tensor(rig.q_rest + rng.normal(scale=0.2, size=len(COORDS)))
    q[COORDS.index("knee_angle_r")] = -0.5  # outside its range: the limit term is on
    for corr, target, jts in ((True, v, joints), (False, v[::3], {})):
        p = _Problem(rig, target, jts or regressed_joints(rig, v), _initial_q(rig, target, corr), FitOptions(),
                     corr)
        for trunk_only in (True, False):
            r = p.residuals(torch.stack([q, q + 0.01]), trunk_only)
            assert r.shape[0] == 2
            np.testing.assert_allclose(float((r[0] ** 2).sum()), float(p.energy(q, trunk_only)), rtol=1e-10)
            r2 = p.residuals(q[None], trunk_only, limits=False)
            assert r2.shape[1] == r.shape[1] - p.n_pose


def test_the_former_lbfgs_solver_is_kept_and_lm_is_at_least_as_good(rig):
    q_true, v, joints = _pose(rig, MOVES)
    lm = fit_to_mesh(rig, v, target_joints=joints)
    lb = fit_to_mesh(rig, v, target_joints=joints, options=FitOptions(solver="lbfgs"))
    assert _dof_error_deg(lb.q, q_true, MOVES).mean() <= 2.0
    assert lm.stages[-1]["energy"] <= lb.stages[-1]["energy"] * 1.001
    assert lm.evaluations < lb.evaluations
    lo, hi = rig.skeleton.tree.ranges[:, 0], rig.skeleton.tree.ranges[:, 1]
    n = len(lo)  # the joint ranges hold (up to the penalty's give)
    assert np.all(lm.q[:n] >= np.minimum(lo, rig.q_rest[:n]) - 0.01)
    assert np.all(lm.q[:n] <= np.maximum(hi, rig.q_rest[:n]) + 0.01)
    with pytest.raises(InputError, match="solver"):
        fit_to_mesh(rig, v, options=FitOptions(solver="adam"))
