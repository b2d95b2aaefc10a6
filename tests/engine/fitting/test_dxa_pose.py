"""The coronal pose estimate from a DXA skin mask, and the body fit that starts from it."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from intus.engine.dxa import coronal_geometry
from intus.engine.errors import InputError
from intus.engine.fitting.dxa_pose import (coronal_angles, estimate_dxa_pose, pose_from_angles,
                                           to_model_angles)
from intus.engine.geometry import Geometry

#: a posed phantom of another seed than the ones the estimate was tuned on (21) and measured
#: on in benchmarks/dxa_pose.py (31)
SEED = 7
#: largest errors (deg) allowed per angle: about 1.4 x the largest measured on 30 posed
#: phantoms (seeds 21, 7, 8 and the benchmark's 31: upper arm 17.6, forearm 20.3, thigh 5.1,
#: shank 2.9, head tilt 5.4; mean errors 7, 7, 1.5, 0.9, 2.6)
BOUNDS = {"shoulder_abduction": 25.0, "forearm_abduction": 28.0, "hip_abduction": 8.0,
          "shank_abduction": 5.0, "head_tilt": 8.0}


@pytest.fixture(scope="module")
def posed(anny):
    from intus.engine.phantom.generate import PhantomSettings, simulate_phantom
    from intus.engine.phantom.table import TableSettings
    from intus.engine.phantom.tissues import TissueModel

    cfg = PhantomSettings(mri_spacing=(6.0, 6.0, 20.0), mri_supersample=(1, 2), dxa_pixel_mm=4.0,
                          tissue=TissueModel(coarse_mm=6.0), table=TableSettings(grid_mm=10.0, gap_mm=10.0, outer=5))
    return simulate_phantom(SEED, 0, settings=cfg, model=anny, pose="random")


def test_estimate_recovers_the_phantom_pose(posed):
    from intus.engine.phantom.pose import BSM_JOINTS

    mask, geom = posed.dxa_masks.array[0] > 0, posed.dxa_masks.geometry
    est = estimate_dxa_pose(mask, geom, posed.dxa.height_m)
    truth = posed.pose["coronal_angles_deg"]
    errors = {}
    for name, bound in BOUNDS.items():
        for k in ([f"{name}_l", f"{name}_r"] if name != "head_tilt" else [name]):
            errors[k] = est.angles[k] - truth[k]
            assert abs(errors[k]) <= bound, (k, est.angles[k], truth[k])
    limbs = [abs(v) for k, v in errors.items() if k != "head_tilt"]
    assert np.mean(limbs) <= 7.0, errors  # measured mean 4.2 deg over the 8 limb angles (seed 31)
    # the arms are told apart from the lying pose: a drawn abduction shows in the estimate
    lying = posed.pose["coronal_angles_lying_deg"]
    for s in "lr":
        drawn = posed.pose["movements_deg"][f"arm_abduction_{s}"]
        got = est.angles[f"shoulder_abduction_{s}"] - lying[f"shoulder_abduction_{s}"]
        assert abs(got - drawn) <= BOUNDS["shoulder_abduction"]
    # joint centres: in the image plane, near the true skeleton's
    true = {BSM_JOINTS[k]: np.asarray(v)[[0, 2]] for k, v in posed.skeleton["joints_mm"].items() if k in BSM_JOINTS}
    err = [np.linalg.norm(est.joints[k] - true[k]) for k in ("hip.L", "hip.R", "knee.L", "knee.R", "ankle.L",
                                                             "ankle.R", "shoulder.L", "shoulder.R", "elbow.L",
                                                             "elbow.R", "wrist.L", "wrist.R")]
    assert np.mean(err) < 0.03 * est.stature_mm, err  # measured 24 mm mean (at most 38) on seed 31
    assert est.to_dict()["angles_deg"] == est.angles


def test_fit_starts_from_the_estimate(posed, anny):
    from intus.engine.fitting.dxa import DxaFitOptions, fit_dxa

    mask, geom = posed.dxa_masks.array[0] > 0, posed.dxa_masks.geometry
    fits = {init: fit_dxa(mask, geom, anny, sex=posed.subject.sex, height_m=posed.dxa.height_m,
                          options=DxaFitOptions(pose_init=init)) for init in (False, True)}
    assert "pose_estimate" in fits[True].metrics and "pose_estimate" not in fits[False].metrics
    truth = {k: np.asarray(v) for k, v in posed.tissues.joints.items()}

    def joint_error(fit) -> float:  # type: ignore[no-untyped-def]
        return float(np.mean([np.linalg.norm((fit.joints[anny.landmarks[k]] - truth[k])[[0, 2]])
                              for k in ("elbow.L", "elbow.R", "wrist.L", "wrist.R", "knee.L", "knee.R")]))

    # 4 mm pixels: the IoU of a good fit is about 0.93 here (the outline is 1-2 pixels)
    assert fits[True].iou >= fits[False].iou - 0.005
    assert fits[True].iou > 0.9 and not fits[True].flagged
    assert joint_error(fits[True]) <= joint_error(fits[False]) + 2.0


def test_a_flexed_elbow_lifts_the_fitted_hand(posed, anny):
    """The phantom's elbows are flexed out of the coronal plane (the lying rig's 9-14 degrees
    plus the drawn 0-25), its wrists 40-115 mm in front of the elbows; the silhouette shows
    it only as a foreshortened forearm. The fit lets the hands rise in front of the thighs
    (``hand_anterior_mm``) and gets the wrists' depth closer than the symmetric prior.
    Measured (mean |error| of the wrist's A-P offset from the hip, mm, free / symmetric):
    seed 7 36.6 / 77.3, seed 8 11.1 / 85.8, seed 9 27.5 / 95.5."""
    from intus.engine.fitting.dxa import DxaFitOptions, fit_dxa

    mask, geom = posed.dxa_masks.array[0] > 0, posed.dxa_masks.geometry
    truth = {k: np.asarray(v) for k, v in posed.tissues.joints.items()}
    errors = {}
    for label, opts in (("free", DxaFitOptions()), ("symmetric", DxaFitOptions(hand_anterior_mm=20.0))):
        fit = fit_dxa(mask, geom, anny, sex=posed.subject.sex, height_m=posed.dxa.height_m, options=opts)
        lm = anny.landmarks
        # the wrist's A-P offset from the hip joint (the table shifts the whole body alike)
        errors[label] = [abs((fit.joints[lm[f"wrist.{s}"]] - fit.joints[lm[f"hip.{s}"]])[1]
                             - (truth[f"wrist.{s}"] - truth[f"hip.{s}"])[1]) for s in ("L", "R")]
    assert np.mean(errors["free"]) < np.mean(errors["symmetric"]) - 15.0
    assert np.mean(errors["free"]) < 60.0


def test_pose_from_angles_gives_the_model_angles(anny):
    target = {"shoulder_abduction_l": 50.0, "shoulder_abduction_r": 20.0, "forearm_abduction_l": 60.0,
              "forearm_abduction_r": 25.0, "hip_abduction_l": 15.0, "hip_abduction_r": 5.0,
              "shank_abduction_l": 12.0, "shank_abduction_r": 6.0, "head_tilt": 8.0}
    with torch.no_grad():
        out = anny(None, pose_from_angles(anny, target), anny.native_transform)
    j = out.joints[0].double().numpy()
    got = coronal_angles({k: j[i] for k, i in anny.landmarks.items()})
    for k, v in target.items():
        if k != "head_tilt":
            assert got[k] == pytest.approx(v, abs=0.5), k
    # the Anny neck turns the head about the A-P axis toward the subject's left
    assert got["head_tilt"] > 4.0
    # anatomical -> Anny chain angles: the upper arm's Anny angle lies above the anatomical one
    m = to_model_angles(anny, {"shoulder_abduction_l": 10.0, "head_tilt": 3.0})
    assert m["shoulder_abduction_l"] > 15.0 and m["head_tilt"] == 3.0


def test_bad_masks_and_grids():
    geom = coronal_geometry((4.0, 4.0))
    with pytest.raises(InputError):
        estimate_dxa_pose(np.zeros((100, 60), bool), geom)
    mask = np.zeros((100, 60), bool)
    mask[10:90, 20:40] = True
    axial = Geometry(origin=np.zeros(3), spacing=np.array([4.0, 4.0, 4.0]), direction=np.eye(3))
    with pytest.raises(InputError):
        estimate_dxa_pose(mask, axial)
    small = np.zeros((100, 60), bool)
    small[10:40, 20:40] = True  # 120 mm tall: no body
    with pytest.raises(InputError):
        estimate_dxa_pose(small, geom)
