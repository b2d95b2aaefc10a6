"""Posed phantoms: body and true skeleton moved together, the pose truth saved."""
import json

import numpy as np
import pytest

from intus.engine.errors import InputError
from intus.engine.io.mesh import read_mesh
from intus.engine.mesh import winding_numbers
from intus.engine.phantom.generate import PhantomSettings, generate, simulate_phantom
from intus.engine.phantom.pose import ARM_ABDUCTION_DEG, LEG_ABDUCTION_DEG, POSES, draw_pose

SEED = 6


@pytest.fixture(scope="module")
def posed(tmp_path_factory, anny, small_settings):
    out = tmp_path_factory.mktemp("posed")
    studies = generate(out, SEED, count=1, settings=small_settings, pose="random")
    return out / f"phantom_{SEED}_000", studies[0]


@pytest.fixture(scope="module")
def lying(anny, small_settings):
    return simulate_phantom(SEED, 0, settings=small_settings, model=anny)


def test_pose_truth_is_saved(posed, lying):
    from intus.engine.skeleton.fit import COORDS

    folder, study = posed
    truth = json.loads((folder / "truth" / "phantom.json").read_text())
    pose = truth["pose"]
    assert pose["pose"] == "random" and truth["provenance"]["pose"] == "random"
    assert truth["provenance"]["settings"]["pose"] == "random"
    assert study.dxa.metadata["pose"] == "random"
    assert len(pose["q_posed"]) == len(pose["q_lying"]) == len(COORDS)
    # the skeleton truth is the posed one: its q and joints are the pose's
    assert np.allclose(truth["skeleton"]["q_vector"], pose["q_posed"])
    assert np.allclose(truth["skeleton"]["joints_mm"]["elbow_l"], pose["joints_mm"]["elbow.L"])
    # the lying q is the unposed phantom's (same subject, same streams): only the posed DOF moved
    assert np.allclose(pose["q_lying"], lying.skeleton["q_vector"])
    moved = {COORDS[i] for i in np.flatnonzero(np.abs(np.subtract(pose["q_posed"], pose["q_lying"])) > 1e-9)}
    assert moved <= {"shoulder_l_x", "shoulder_r_x", "elbow_flexion_l", "elbow_flexion_r", "hip_adduction_l",
                     "hip_adduction_r", "head_twist", "head_bending"} and len(moved) >= 6
    assert truth["subject"] == lying.subject.to_dict()
    assert truth["skeleton"]["bone_length_residuals_mm"] == lying.skeleton["bone_length_residuals_mm"]
    # the drawn abductions are what the posed joint centres show in the coronal plane
    mv, a, a0 = pose["movements_deg"], pose["coronal_angles_deg"], pose["coronal_angles_lying_deg"]
    for s in "lr":
        assert ARM_ABDUCTION_DEG[0] <= mv[f"arm_abduction_{s}"] <= ARM_ABDUCTION_DEG[1]
        assert LEG_ABDUCTION_DEG[0] <= mv[f"leg_abduction_{s}"] <= LEG_ABDUCTION_DEG[1]
        assert abs(a[f"shoulder_abduction_{s}"] - a0[f"shoulder_abduction_{s}"] - mv[f"arm_abduction_{s}"]) < 3.0
        assert abs(a[f"hip_abduction_{s}"] - a0[f"hip_abduction_{s}"] - mv[f"leg_abduction_{s}"]) < 3.0


def _inside(skin_v, skin_f, bones_v, bones_f, joints):  # type: ignore[no-untyped-def]
    """(joints outside the skin, volume fraction of the bones inside it on a 2 x 2 x 4 mm grid)."""
    from intus.engine.mesh import Mesh
    from intus.engine.phantom.generate import _bone_union
    from intus.engine.phantom.voxelize import fractions, grid_for_bounds, intervals, sub_rays

    w = winding_numbers(np.array(list(joints.values())), skin_v, skin_f)
    g, shape = grid_for_bounds(skin_v.min(0), skin_v.max(0), (2.0, 2.0, 4.0))
    xs, zs = sub_rays(g, shape, (1, 1))
    fb = fractions(_bone_union([Mesh(bones_v, bones_f)], xs, zs), g, shape, (1, 1))
    fs = fractions(intervals(skin_v, skin_f, xs, zs), g, shape, (1, 1))
    return {n for n, x in zip(joints, w) if x <= 0.5}, float(np.minimum(fb, fs).sum() / fb.sum())


def test_posed_bones_stay_inside_the_posed_skin(posed, lying):
    from intus.engine.phantom.bones import merge_meshes

    folder, _ = posed
    truth = json.loads((folder / "truth" / "phantom.json").read_text())
    body = read_mesh(folder / "truth" / "body.ply")
    bones = read_mesh(folder / "truth" / "bones.ply")
    out, inside = _inside(body.vertices, body.faces, bones.vertices, bones.faces, truth["skeleton"]["joints_mm"])
    lb = merge_meshes(lying.tissues.bones, "bones")
    out0, inside0 = _inside(lying.tissues.skin.vertices, lying.tissues.skin.faces, lb.vertices, lb.faces,
                            lying.skeleton["joints_mm"])
    # posing moves skin and bones together: no joint centre leaves the skin (a few lie within
    # 6 mm of it already lying: wrists, subtalar joints) and the bones stay as much inside
    assert out <= out0, out - out0
    # measured 0.909 posed, 0.900 lying for this subject (the skull face, scapulae, ribs, humeri
    # reach through the skin as in every phantom, test_generate)
    assert inside >= inside0 - 0.01 and inside >= 0.85, (inside, inside0)
    # each joint keeps its depth under the skin (skin and bones share the kinematics); at the
    # shoulder the skin blends between scapula and humerus as the arm rises (about 15 mm)
    from scipy.spatial import cKDTree

    j1, j0 = truth["skeleton"]["joints_mm"], lying.skeleton["joints_mm"]
    names = [k for k in j0 if not k.startswith(("acromial_", "scapulothoracic_"))]
    d1 = cKDTree(body.vertices).query(np.array([j1[k] for k in names]))[0]
    d0 = cKDTree(lying.tissues.skin.vertices).query(np.array([j0[k] for k in names]))[0]
    assert np.abs(d1 - d0).max() < 3.0, dict(zip(names, np.round(d1 - d0, 1)))
    # the posed body is wider than the same subject lying: the arms left the trunk (DXA body mask)
    from intus.engine.io.nifti import read_labels

    def width_mm(labels) -> float:  # type: ignore[no-untyped-def]
        cols = np.flatnonzero((labels.array[0] >= 1).any(0))
        return float((cols[-1] - cols[0] + 1) * labels.geometry.spacing[0])

    assert width_mm(read_labels(folder / "truth" / "dxa_masks.nii.gz")) > width_mm(lying.dxa_masks) + 40.0


def test_lying_pose_unchanged_and_options(lying, small_settings):
    assert lying.pose is None and "pose" not in lying.provenance
    assert "pose" not in lying.provenance["settings"]  # the settings read as before the option
    assert "pose" not in lying.dxa.metadata and "pose" not in (lying.skeleton or {})
    assert PhantomSettings().pose is None and POSES == ("random",)
    with pytest.raises(InputError):
        simulate_phantom(SEED, 0, settings=small_settings, pose="dancing")
    from dataclasses import replace

    with pytest.raises(InputError):
        simulate_phantom(SEED, 0, settings=replace(small_settings, bones="rough"), pose="random")
    # the draw is seeded and inside its ranges
    a, b = draw_pose(np.random.default_rng(3)), draw_pose(np.random.default_rng(3))
    assert a == b and all(ARM_ABDUCTION_DEG[0] <= a[f"arm_abduction_{s}"] <= ARM_ABDUCTION_DEG[1] for s in "lr")
