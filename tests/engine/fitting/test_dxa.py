"""Body fit to DXA silhouettes rendered from the model itself (known phenotype and pose)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from intus.engine.dxa import coronal_geometry
from intus.engine.errors import InputError, JobCancelled
from intus.engine.fitting.dxa import DxaFit, DxaFitOptions, fit_dxa, fit_dxa_job, lying_pose, threshold_skin_mask
from intus.engine.fitting.silhouette import silhouette

GEOM = coronal_geometry((1.5, 1.5), origin=(-450.0, 0.0, 0.0))  # rows/columns 1.5 mm
SHAPE = (1450, 600)


def _subject(anny, phenotype, arm=(10.0, 15.0), tweak=0.05, shift=(3.0, -1050.0)):
    s = anny.shape_from_dict(phenotype)
    pose = lying_pose(anny, s, arm[0], arm[1], 5.0)
    pose[0, anny.landmarks["shoulder.L"]] += torch.tensor([0.0, -tweak, 0.0])
    pose[0, anny.landmarks["hip.R"]] += torch.tensor([0.0, -0.8 * tweak, 0.0])
    with torch.no_grad():
        out = anny(s, pose, translation_mm=torch.tensor([[shift[0], 0.0, shift[1]]]))
    v = out.vertices[0].double().numpy()
    # the DXA depth convention (engine.dxa): the body's mid-depth lies in the image plane (y = 0)
    ap = np.array([0.0, 0.5 * (v[:, 1].min() + v[:, 1].max()), 0.0])
    return v - ap, out.joints[0].double().numpy() - ap, silhouette(v - ap, anny.faces, GEOM, SHAPE)


def _report(fit, truth, verts, label):
    err = {k: round(fit.shape[k] - v, 3) for k, v in truth.items()}
    vmm = float(np.linalg.norm(fit.vertices - verts, axis=1).mean())
    print(f"\n{label}: IoU {fit.iou:.4f}, outline {fit.metrics['boundary_mm']:.2f} mm, mean vertex error "
          f"{vmm:.1f} mm, {fit.metrics['seconds']:.1f} s, phenotype error {err}")
    return err, vmm


MALE = dict(gender=0.0, age=0.8, muscle=0.6, weight=0.7, height=0.45, proportions=0.4)


@pytest.fixture(scope="module")
def male_fit(anny):
    verts, joints, mask = _subject(anny, MALE)
    fit = fit_dxa(mask, GEOM, anny, sex="M")
    return fit, verts, mask


def test_recovers_a_synthetic_male_silhouette(anny, male_fit):
    fit, verts, mask = male_fit
    err, vmm = _report(fit, MALE, verts, "male, sex known")
    assert fit.iou >= 0.9 and not fit.flagged and fit.reason == ""
    assert vmm < 25.0
    # depth convention (engine.dxa): the fitted skin's A-P extent is centred on the image plane
    assert abs(0.5 * (fit.vertices[:, 1].min() + fit.vertices[:, 1].max()) - GEOM.origin[1]) < 0.5
    assert abs(err["height"]) < 0.06 and abs(err["weight"]) < 0.2
    assert fit.vertices.shape == (anny.num_vertices, 3) and fit.faces.shape == anny.faces.shape
    assert fit.metrics["boundary_mm"] < 3.0 and fit.history[-1] < fit.history[0]
    agree = fit.agreement(mask, GEOM)
    assert set(np.unique(agree)) <= {0, 1, 2, 3} and (agree == 3).sum() > 0.9 * mask.sum()


def test_the_fit_stops_on_convergence_and_keeps_lying_hands_down(anny, male_fit):
    fit, verts, mask = male_fit
    opts = DxaFitOptions()
    stages = fit.metrics["stages"]
    # stage 2 stopped once flat, before its cap (measured: 70 of 100 steps)
    assert stages[1]["converged"] and stages[1]["iterations"] < opts.stage2_iterations
    # the rate ramp: starting stage 2 does not throw the stage-1 fit off (measured here: the
    # energy at most 1.7 x the stage-1 end; 65 x without the ramp, warmup_steps=0)
    n1 = stages[0]["iterations"]
    assert max(fit.history[n1:]) <= 3.0 * fit.history[n1 - 1]
    # hands free to rise in front of the thighs, but these lie in the plane: not lifted
    # (measured 0.6 and 1.3 mm A-P from the truth)
    for side in ("L", "R"):
        idx = anny.part_vertices(f"hand.{side}")
        assert abs(fit.vertices[idx, 1].mean() - verts[idx, 1].mean()) < 10.0


def test_landmarks_and_height_tighten_a_female_fit(anny):
    truth = dict(gender=0.9, age=0.79, muscle=0.4, weight=0.3, height=0.6, proportions=0.6)
    verts, joints, mask = _subject(anny, truth, arm=(12.0, 18.0), tweak=-0.04, shift=(-8.0, -1030.0))
    from intus.engine.fitting.silhouette import project_np

    names = ("shoulder.L", "shoulder.R", "elbow.L", "elbow.R", "hip.L", "hip.R", "knee.L", "knee.R")
    px = project_np(joints[[anny.landmarks[k] for k in names]], GEOM)
    landmarks = {k: (float(p[1]), float(p[0])) for k, p in zip(names, px)}  # (row, column)
    stature = (verts @ [0, 0, 1.0]).ptp() if False else None
    with torch.no_grad():
        rest = anny(anny.shape_from_dict(truth)).rest_vertices[0].numpy()
    height_m = float(rest[:, 2].max() - rest[:, 2].min()) / 1000.0
    fit = fit_dxa(mask, GEOM, anny, landmarks=landmarks, height_m=height_m)
    err, vmm = _report(fit, truth, verts, "female, landmarks + height, sex unknown")
    assert stature is None
    assert fit.iou >= 0.9 and not fit.flagged
    assert vmm < 25.0 and abs(err["height"]) < 0.06


def test_fit_saves_and_reloads_identically(male_fit, tmp_path):
    fit = male_fit[0]
    fit.save(tmp_path / "fit")
    assert {p.name for p in (tmp_path / "fit").iterdir()} == {"fit.json", "fit.npz", "metrics.json", "body.ply"}
    back = DxaFit.load(tmp_path / "fit")
    assert back.shape == fit.shape and back.iou == fit.iou and back.flagged == fit.flagged
    assert np.array_equal(back.vertices, fit.vertices) and np.array_equal(back.pose, fit.pose)
    assert np.array_equal(back.translation_mm, fit.translation_mm) and back.metrics == fit.metrics
    from intus.engine.io.mesh import read_mesh

    ply = read_mesh(tmp_path / "fit" / "body.ply")
    assert np.allclose(ply.vertices, fit.vertices, atol=1e-3) and np.array_equal(ply.faces, fit.faces)
    with pytest.raises(InputError):
        DxaFit.load(tmp_path / "missing")


def test_a_mask_that_is_no_body_is_flagged(anny):
    rr, cc = np.mgrid[: SHAPE[0], : SHAPE[1]]
    blob = ((rr - 700) / 600.0) ** 2 + ((cc - 300) / 250.0) ** 2 < 1.0  # an ellipse
    fit = fit_dxa(blob, GEOM, anny, options=DxaFitOptions(stage1_iterations=10, stage2_iterations=10))
    assert fit.flagged and fit.iou < 0.85 and "IoU" in fit.reason
    with pytest.raises(InputError, match="no body"):
        fit_dxa(np.zeros(SHAPE, bool), GEOM, anny)
    with pytest.raises(InputError, match="landmarks"):
        fit_dxa(blob, GEOM, anny, landmarks={"nose": (1.0, 2.0)})


def test_the_fit_job_reports_progress_and_cancels(anny, male_fit):
    mask = male_fit[2]
    job = fit_dxa_job(mask, GEOM, model=anny)
    seen = []

    def cb(fraction, message):
        seen.append(fraction)
        if len(seen) >= 2:
            job.cancel.cancel()

    with pytest.raises(JobCancelled):
        job.run(cb)
    assert seen == sorted(seen) and 0.0 < seen[-1] < 0.5


def test_lying_pose_puts_the_arms_along_the_body(anny):
    with torch.no_grad():
        out = anny(None, lying_pose(anny))
    j = out.joints[0].numpy()
    lm = anny.landmarks
    for side, sign in (("L", 1.0), ("R", -1.0)):
        sh, el, wr = j[lm[f"shoulder.{side}"]], j[lm[f"elbow.{side}"]], j[lm[f"wrist.{side}"]]
        hip, knee = j[lm[f"hip.{side}"]], j[lm[f"knee.{side}"]]
        assert el[2] < sh[2] - 200 and wr[2] < el[2] - 150  # hanging down along the body
        upper = (el - sh) / np.linalg.norm(el - sh)
        assert np.degrees(np.arcsin(sign * upper[0])) == pytest.approx(8.0, abs=0.5)  # abduction
        assert abs(upper[1]) < 0.01  # in the coronal plane
        hand = out.vertices[0, anny.part_vertices(f"hand.{side}")].mean(0).numpy()
        assert abs(hand[2] - 0.5 * (hip[2] + knee[2])) < 150 and sign * hand[0] > sign * hip[0]


def test_threshold_skin_mask_fills_and_keeps_the_body():
    img = np.zeros((200, 100))
    img[20:180, 30:70] = 100.0
    img[60:70, 40:50] = 5.0  # a dark hole inside (lungs): filled
    img[5:8, 5:8] = 100.0  # a speck: dropped
    m = threshold_skin_mask(img[None])
    assert m[65, 45] and not m[6, 6] and m.sum() == 160 * 40


def test_any_body_model_can_be_fitted(tmp_path):
    """The fit only uses the BodyModel interface: an SMPL-format stand-in works too."""
    from intus.engine.body.smpl import SmplModel

    standin = _load_standin()
    standin_arrays, write_npz = standin.standin_arrays, standin.write_npz

    a = standin_arrays(posedirs_scale=0.0)
    model = SmplModel(write_npz(tmp_path / "standin.npz", a))
    geom = coronal_geometry((5.0, 5.0), origin=(-1000.0, 0.0, 800.0))
    with torch.no_grad():
        truth = model(torch.full((1, 10), 0.5), lying_pose(model))
    mask = silhouette(truth.vertices[0].double().numpy(), model.faces, geom, (400, 400))
    start = fit_dxa(mask, geom, model, options=DxaFitOptions(stage1_iterations=0, stage2_iterations=0))
    fit = fit_dxa(mask, geom, model, options=DxaFitOptions(stage1_iterations=20, stage2_iterations=40))
    assert fit.vertices.shape == (len(a["v_template"]), 3) and set(fit.shape) == set(model.shape_names)
    assert fit.iou > start.iou


def _load_standin():
    """tests/engine/body/smpl_standin.py, loaded by path (test folders are separate packages)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "body" / "smpl_standin.py"
    spec = importlib.util.spec_from_file_location("intus_test_smpl_standin", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
