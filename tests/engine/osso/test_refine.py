"""The refinement to the bone mask recovers a known in-plane displacement, rotation and scale
of bone groups of a phantom's true skeleton, leaves the unperturbed groups near where they
were, and carries the change to the 3-D bones with their depth kept."""
from __future__ import annotations

import numpy as np
import pytest

from intus.engine.mesh import Mesh
from intus.engine.osso.groups import GROUPS, grouped
from intus.engine.osso.metrics import skeleton_metrics
from intus.engine.osso.refine import GroupTransform, RefineOptions, refine_skeleton


@pytest.fixture(scope="module")
def phantom():
    """A phantom (unposed, coarse MRI, 2 mm DXA) with its true bones on the DXA table, the
    bone and skin masks OSSO's rule finds on its DXA, and the true joint centres."""
    from intus.engine.phantom.generate import PhantomSettings, simulate_phantom
    from intus.engine.segmentation.dxa import dxa_masks

    cfg = PhantomSettings(mri_spacing=(10.0, 10.0, 40.0), mri_supersample=(1, 1), dxa_pixel_mm=2.0)
    ph = simulate_phantom(5, 0, "M", settings=cfg)
    lab = dxa_masks(ph.dxa).array[0]
    joints = {k: np.asarray(v, float) for k, v in ph.skeleton["joints_mm"].items()}
    return ph.dxa_tissues.bones, joints, lab == 2, lab >= 1, ph.dxa.geometry


#: (group, rotation deg, translation (x, z) mm, scale) of the perturbation, per case; the
#: bones are shrunk, not grown: M_B is the brightest X % of the bone image, a part of the bone,
#: so a grown bone still covers it and only the prior pulls it back (README, OSSO limits)
#: (a group without its partner feels the left/right symmetry term: the tibiae move as a pair)
CASES = {
    "femur": [("femur_r", 0.0, (6.0, -5.0), 0.96)],
    "tibiae": [("tibia_l", -2.0, (-5.0, 4.0), 0.97), ("tibia_r", 2.0, (5.0, 4.0), 0.97)],
}


def perturbed(bones, changes):
    members = grouped([m.name for m in bones])
    out = list(bones)
    truth = {}
    for g, deg, t, s in changes:
        v = np.concatenate([bones[i].vertices for i in members[g]])
        tr = GroupTransform(np.radians(deg), np.asarray(t, float), float(np.log(s)), v.mean(0))
        truth[g] = tr
        for i in members[g]:
            out[i] = Mesh(tr.apply(bones[i].vertices), bones[i].faces, name=bones[i].name)
    return out, truth, members


def inplane_mm(a, b, idx):
    va = np.concatenate([a[i].vertices for i in idx])
    vb = np.concatenate([b[i].vertices for i in idx])
    return float(np.linalg.norm((va - vb)[:, [0, 2]], axis=1).mean())


@pytest.mark.parametrize("case", sorted(CASES))
def test_the_refinement_undoes_a_known_in_plane_move_and_scale_of_a_bone_group(phantom, case):
    bones, joints, mb, ms, geom = phantom
    start, truth, members = perturbed(bones, CASES[case])
    before = skeleton_metrics(start, mb, geom)
    # no stitches: the joint centres given are the true ones, which the moved group's own
    # frame no longer has (a placed skeleton's joints move with its bones)
    r = refine_skeleton(start, joints, mb, geom, ms, RefineOptions(w_stitch=0.0))
    after = skeleton_metrics(r.bones, mb, geom)
    assert r.converged and r.rounds <= RefineOptions().max_rounds + 1
    assert after["intersection_ratio"] > before["intersection_ratio"] + 0.5
    assert after["hd_px"] <= before["hd_px"]
    for g, _, _, s in CASES[case]:
        moved = inplane_mm(start, bones, members[g])
        left = inplane_mm(r.bones, bones, members[g])
        print(f"{g}: {moved:.1f} mm displaced -> {left:.1f} mm after the refinement; "
              f"scale {r.transforms[g].scale:.3f} (want {1 / s:.3f})")
        assert moved > 5.0 and left < 0.5 * moved  # measured: femur 10.4 -> 2.1 mm, tibia 8.3 -> 3.5 mm
        assert abs(r.transforms[g].scale - 1.0 / s) < 0.5 * abs(1.0 / s - 1.0)
    # the groups that were not moved stay within a few mm of the truth
    still = [k for k in GROUPS if k in members and k not in truth and not k.startswith("hand")]
    drift = {k: inplane_mm(r.bones, bones, members[k]) for k in still}
    assert np.median(list(drift.values())) < 2.0 and max(drift.values()) < 8.0, drift
    # depth kept: each moved group's mean A-P position is unchanged
    for g in truth:
        y0 = np.concatenate([start[i].vertices for i in members[g]])[:, 1].mean()
        y1 = np.concatenate([r.bones[i].vertices for i in members[g]])[:, 1].mean()
        assert y1 == pytest.approx(y0, abs=1e-6)
    assert [m.name for m in r.bones] == [m.name for m in bones]
    assert set(r.joint_centres) == set(joints)


def test_the_refinement_with_stitches_keeps_a_consistent_skeleton_together(phantom):
    """The true skeleton (joints consistent with its bones) is already at the optimum of the
    data terms: the refinement moves it little and keeps the joints between its groups."""
    bones, joints, mb, ms, geom = phantom
    r = refine_skeleton(bones, joints, mb, geom, ms)
    members = grouped([m.name for m in bones])
    drift = {k: inplane_mm(r.bones, bones, members[k]) for k in members if not k.startswith("hand")}
    assert np.median(list(drift.values())) < 2.0, drift
    assert skeleton_metrics(r.bones, mb, geom)["intersection_ratio"] >= 99.0
