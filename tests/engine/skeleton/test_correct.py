"""Correcting a skel prediction by hand (engine/skeleton/correct.py): a moved joint centre or
bony landmark lands on its target, the rest of the skeleton follows plausibly, a solve is
fast enough to follow the mouse, and the corrections are saved with the prediction and
listed in the report."""
from __future__ import annotations

import time

import numpy as np
import pytest

from intus.engine.errors import InputError
from intus.engine.skeleton.correct import (PointConstraint, SkeletonCorrector, apply_correction, corrections_of,
                                           merge_constraints)

SHAPE = {"gender": 0.8, "height": 0.45, "weight": 0.6}
#: the GUI follows the mouse when a solve takes under 0.3 s; measured 0.10-0.14 s on 2 shared,
#: busy cores (bone meshes included); the bound leaves room for a loaded machine
SOLVE_BOUND_S = 1.0


@pytest.fixture(scope="module")
def prediction():
    """The skel predictor's result on an Anny body given by its shape (the learned skeleton)."""
    from intus.plugins.skel.predictor import SkelPredictor

    return SkelPredictor().predict({"fitted_body": {"model": "anny", "shape": SHAPE}})


def _lengths(joints) -> dict[str, float]:
    pairs = {"femur_r": ("hip_r", "walker_knee_r"), "tibia_r": ("walker_knee_r", "ankle_r"),
             "humerus_l": ("acromial_l", "elbow_l"), "forearm_l": ("elbow_l", "radius_hand_l")}
    return {k: float(np.linalg.norm(joints[a] - joints[b])) for k, (a, b) in pairs.items()}


@pytest.mark.parametrize("name, move_mm", [("walker_knee_r", (0.0, 0.0, -30.0)),  # knee 30 mm lower (LPS: -S)
                                           ("radius_hand_l", (20.0, 15.0, 10.0))])  # wrist out, back and up
def test_a_moved_joint_lands_on_its_target_and_the_skeleton_follows_plausibly(prediction, torch_threads, name,
                                                                              move_mm):
    sk, q = prediction["skeleton"], prediction["q"]
    c = SkeletonCorrector(sk, q)
    before = c.points_mm()
    np.testing.assert_allclose(before[name], prediction["joint_centres"][name], atol=1e-9)  # the same points
    target = before[name] + np.array(move_mm)
    t0 = time.perf_counter()
    c.shape_jacobian()  # once per prediction, before the first drag
    setup = time.perf_counter() - t0
    answer = c.solve([PointConstraint.at(name, target, before[name])])
    times = [answer.seconds]
    # the drag goes on: each move is a warm-started solve
    for k in (1.02, 1.05):
        times.append(c.solve([PointConstraint.at(name, before[name] + k * np.array(move_mm))]).seconds)
    answer = c.solve([PointConstraint.at(name, target, before[name])])
    times.append(answer.seconds)
    print(f"{name}: set-up {setup:.3f} s, solves {', '.join(f'{t:.3f}' for t in times)} s, "
          f"residual {answer.residual_mm[name]:.2f} mm, {answer.iterations} LM iterations, dv {np.round(answer.shape_delta, 3)}")
    assert answer.residual_mm[name] < 2.0
    assert np.linalg.norm(answer.joints_mm[name] - target) < 2.0
    assert max(times) < SOLVE_BOUND_S
    moved = {k: float(np.linalg.norm(answer.joints_mm[k] - before[k])) for k in answer.joints_mm}
    # the chest and the head stay; the pelvis and the lumbar spine move a little (longer legs
    # under the same body: the learned shape keeps the feet and shortens the lumbar arc)
    for k in ("thorax_spine", "head_spine"):
        assert moved[k] < 3.0, (k, moved[k])
    for k in ("ground_pelvis", "lumbar_spine"):
        assert moved[k] < 10.0, (k, moved[k])
    # no joint moves further than the handle did
    assert max(moved.values()) <= np.linalg.norm(move_mm) + 2.0
    # bone lengths stay those of a human (within 15 % of the prediction's)
    l0, l1 = _lengths(before), _lengths(answer.joints_mm)
    for k in l0:
        assert abs(l1[k] / l0[k] - 1) < 0.15, (k, l0[k], l1[k])
    # the bones follow: the meshes are the skeleton's at the new pose and shape
    assert len(answer.bone_meshes) == len(prediction["bone_meshes"])
    femur = next(m for m in answer.bone_meshes if m.name == "r_femur")
    femur0 = next(m for m in prediction["bone_meshes"] if m.name == femur.name)
    if name == "walker_knee_r":
        # the distal femur (its lowest vertices) went down with the knee
        assert femur.vertices[:, 2].min() < femur0.vertices[:, 2].min() - 10.0
        assert answer.shape_delta[0] > 0.0  # a longer femur ...
    else:
        np.testing.assert_allclose(femur.vertices, femur0.vertices, atol=8.0)


def test_a_bony_landmark_can_be_moved_and_no_constraint_is_the_prediction(prediction):
    c = SkeletonCorrector(prediction["skeleton"], prediction["q"])
    p0 = c.points_mm()
    target = p0["acromion_r"] + np.array([-8.0, 0.0, 5.0])
    a = c.solve([PointConstraint.at("acromion_r", target)])
    assert np.linalg.norm(a.landmarks_mm["acromion_r"] - target) < 2.0
    back = c.solve([])  # every correction undone: the prediction itself
    for k, v in prediction["joint_centres"].items():
        np.testing.assert_allclose(back.joints_mm[k], v, atol=1e-9)
    np.testing.assert_allclose(back.q, prediction["q"], atol=0)
    for m, m0 in zip(back.bone_meshes, prediction["bone_meshes"]):
        np.testing.assert_allclose(m.vertices, m0.vertices, atol=1e-9)
    with pytest.raises(InputError, match="neither a joint centre nor a bony landmark"):
        c.solve([PointConstraint.at("no_such_point", target)])
    with pytest.raises(InputError, match="not a finite point"):
        PointConstraint.at("hip_r", [np.nan, 0, 0])


def test_the_last_move_of_a_point_wins_and_keeps_where_it_started():
    a = PointConstraint.at("hip_r", (1, 2, 3), (0, 0, 0), "t1")
    b = PointConstraint.at("knee_r", (4, 5, 6), None, "t2")
    c = PointConstraint.at("hip_r", (7, 8, 9), (1, 2, 3), "t3")
    m = merge_constraints([a, b, c])
    assert [x.name for x in m] == ["hip_r", "knee_r"]
    assert m[0].target_mm == (7.0, 8.0, 9.0) and m[0].from_mm == (0.0, 0.0, 0.0) and m[0].time == "t3"
    assert PointConstraint.from_dict(m[0].to_dict()) == m[0]
    with pytest.raises(InputError, match="malformed"):
        PointConstraint.from_dict({"target_mm": [1, 2, 3]})


def test_a_corrected_prediction_is_saved_with_its_corrections_and_the_report_lists_them(prediction, tmp_path):
    import copy

    from intus.engine.prediction import Prediction
    from intus.engine.report import build_report
    from intus.engine.study import Study

    result = dict(prediction)
    result["bone_meshes"] = [copy.copy(m) for m in prediction["bone_meshes"]]  # the module's prediction stays
    c = SkeletonCorrector(result["skeleton"], result["q"])
    p0 = c.points_mm()
    target = p0["walker_knee_r"] + np.array([0.0, 0.0, -25.0])
    answer = c.solve([PointConstraint.at("walker_knee_r", target, p0["walker_knee_r"])])
    old_arrays = [m.vertices for m in result["bone_meshes"]]
    apply_correction(result, answer)
    moved = [m for m, v in zip(result["bone_meshes"], old_arrays) if m.vertices is not v]
    assert any(m.name == "r_femur" for m in moved)
    np.testing.assert_allclose(result["joint_centres"]["walker_knee_r"], answer.joints_mm["walker_knee_r"])
    pred = Prediction.of("skel", result, {"skeleton": "learned"})
    pred.provenance["corrections"] = result["corrections"]
    pred.save(tmp_path / "skel")
    back = Prediction.load(tmp_path / "skel")
    [cons] = corrections_of(back.result)
    assert cons.name == "walker_knee_r" and np.allclose(cons.target_mm, target, atol=1e-3)
    assert cons.time and back.provenance["corrections"][0]["name"] == "walker_knee_r"
    np.testing.assert_allclose(back.result["joint_centres"]["walker_knee_r"], answer.joints_mm["walker_knee_r"],
                               atol=1e-9)
    np.testing.assert_allclose(back.result["q"], answer.q, atol=0)
    by_name = {m.name: m for m in back.result["bone_meshes"]}
    for m in result["bone_meshes"]:
        np.testing.assert_allclose(by_name[m.name].vertices, m.vertices, atol=1e-4)  # PLY float32
    rep = build_report(Study(name="corrected"), predictions=[back.result], figures=False)
    sec = rep.section("skeleton")
    [table] = [t for t in sec.tables if t.title.endswith("corrections")]
    assert table.rows[0][0] == "walker_knee_r" and float(table.rows[0][3]) == pytest.approx(25.0, abs=0.1)
    prov = rep.section("provenance")
    assert any("corrected by hand" in r[1] and "walker_knee_r" in r[2] for t in prov.tables for r in t.rows)
    # ... and the PDF a clinician files says so
    import pypdf

    from intus.engine.report import write_pdf

    text = " ".join(page.extract_text() for page in pypdf.PdfReader(str(write_pdf(rep, tmp_path / "r.pdf"))).pages)
    assert "corrections" in text and "walker_knee_r" in text and "corrected by hand" in text
