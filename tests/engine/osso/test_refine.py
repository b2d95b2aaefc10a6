"""The refinement to the bone mask recovers a known in-plane displacement, rotation and scale
of bone groups of a phantom's true skeleton, leaves the unperturbed groups near where they
were, and carries the change to the 3-D bones with their depth kept."""
from __future__ import annotations

import numpy as np
import pytest

from intus.engine.mesh import Mesh
from intus.engine.osso.groups import GROUPS, STITCHES, grouped
from intus.engine.osso.metrics import skeleton_metrics
from intus.engine.osso.refine import GroupTransform, RefineOptions, refine_skeleton


#: the phantoms (seed, sex) the displacement is undone on
SUBJECTS = ((5, "M"), (11, "M"), (7, "F"))
_PHANTOMS: dict = {}


def make_phantom(seed, sex):
    """A phantom (unposed, coarse MRI, 2 mm DXA) with its true bones on the DXA table, the
    bone and skin masks OSSO's rule finds on its DXA, the true joint centres, the DXA grid
    and the bone region R_B of its bone image (built once per test session)."""
    if (seed, sex) not in _PHANTOMS:
        from intus.engine.osso.region import bone_region_mask
        from intus.engine.phantom.generate import PhantomSettings, simulate_phantom
        from intus.engine.segmentation.dxa import dxa_masks

        cfg = PhantomSettings(mri_spacing=(10.0, 10.0, 40.0), mri_supersample=(1, 1), dxa_pixel_mm=2.0)
        ph = simulate_phantom(seed, 0, sex, settings=cfg)
        lab = dxa_masks(ph.dxa).array[0]
        joints = {k: np.asarray(v, float) for k, v in ph.skeleton["joints_mm"].items()}
        region = bone_region_mask(ph.dxa.bone.array[0], lab >= 1, lab == 2)
        _PHANTOMS[seed, sex] = (ph.dxa_tissues.bones, joints, lab == 2, lab >= 1, ph.dxa.geometry, region)
    return _PHANTOMS[seed, sex]


@pytest.fixture(scope="module")
def phantom():
    return make_phantom(*SUBJECTS[0])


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


@pytest.mark.parametrize("subject", SUBJECTS, ids=[f"{s}{x}" for s, x in SUBJECTS])
@pytest.mark.parametrize("case", sorted(CASES))
def test_the_refinement_undoes_a_known_in_plane_move_and_scale_of_a_bone_group(subject, case):
    bones, joints, mb, ms, geom, region = make_phantom(*subject)
    start, truth, members = perturbed(bones, CASES[case])
    before = skeleton_metrics(start, mb, geom)
    # no stitches: the joint centres given are the true ones, which the moved group's own
    # frame no longer has (a placed skeleton's joints move with its bones)
    r = refine_skeleton(start, joints, mb, geom, ms, RefineOptions(w_stitch=0.0), bone_region=region)
    after = skeleton_metrics(r.bones, mb, geom)
    assert r.converged and r.rounds <= RefineOptions().max_rounds + 1
    # the round kept is the one of the lowest objective (the stop rule's measure)
    assert sum(r.terms.values()) == pytest.approx(min(r.objective), rel=1e-9)
    assert after["intersection_ratio"] > before["intersection_ratio"] + 0.5
    assert after["hd_px"] <= before["hd_px"]
    for g, _, _, s in CASES[case]:
        moved = inplane_mm(start, bones, members[g])
        left = inplane_mm(r.bones, bones, members[g])
        print(f"{subject} {g}: {moved:.1f} mm displaced -> {left:.1f} mm ({left / moved:.2f}) after the "
              f"refinement; scale {r.transforms[g].scale:.3f} (want {1 / s:.3f}; error left "
              f"{abs(r.transforms[g].scale - 1.0 / s) / abs(1.0 / s - 1.0):.2f}); {r.rounds} rounds")
        # measured on the three phantoms at 1 and 2 torch threads (the phantoms differ a little):
        # displacement left 0.15-0.21 (femur), 0.10-0.36 (tibiae); scale error left 0.20-0.29
        # (femur), 0.01-0.10 (tibiae). Fitted to M_B alone (no bone region) the tibiae kept
        # 0.25-0.95 of it and their scale 0.34-0.89 of its error: the tibial shaft is outside M_B
        assert moved > 5.0 and left < 0.5 * moved
        assert abs(r.transforms[g].scale - 1.0 / s) < 0.45 * abs(1.0 / s - 1.0)
    # the groups that were not moved stay within a few mm of the truth; those next to a moved
    # one (a foot below a tibia: no stitch holds it here) follow the pixels it uncovered a little
    near = {b if a in truth else a for _, a, b in STITCHES if (a in truth) != (b in truth)}
    still = [k for k in GROUPS if k in members and k not in truth and not k.startswith("hand")]
    drift = {k: inplane_mm(r.bones, bones, members[k]) for k in still}
    far = [v for k, v in drift.items() if k not in near]
    assert np.median(list(drift.values())) < 2.0 and max(far) < 8.0, drift
    assert max(drift.values()) < 12.0, drift  # measured up to 8.1 mm (a foot)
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
    bones, joints, mb, ms, geom, region = phantom
    r = refine_skeleton(bones, joints, mb, geom, ms, bone_region=region)
    members = grouped([m.name for m in bones])
    drift = {k: inplane_mm(r.bones, bones, members[k]) for k in members if not k.startswith("hand")}
    assert np.median(list(drift.values())) < 2.0, drift
    assert skeleton_metrics(r.bones, mb, geom)["intersection_ratio"] >= 99.0


def _box(centre, half, name):
    """An axis-aligned box mesh (world LPS mm) of half-sizes ``half`` about ``centre``."""
    c, h = np.asarray(centre, float), np.asarray(half, float)
    v = np.array([[x, y, z] for z in (-1, 1) for y in (-1, 1) for x in (-1, 1)], float) * h + c
    f = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                  [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
    return Mesh(v, f, name=name)


@pytest.mark.parametrize("phi_deg", [20.0, 35.0])
def test_a_foreshortened_forearm_turns_out_of_the_plane_by_the_rise_its_length_asks_for(phi_deg):
    """A right forearm of 3-D length 250 mm placed in the coronal plane, whose refined image
    is foreshortened to 250 cos(phi) (the in-plane scale about the elbow): the forearm
    depth step lifts the wrist 250 sin(phi) in front of the elbow (weight 1; half of it with
    weight 0.5), keeps the forearm's projection and carries the hand rigidly with the wrist."""
    from intus.engine.osso.kinematic import _similarity_world, group_transforms_from_dicts
    from intus.engine.osso.refine import forearm_depth, moved_meshes

    e0, w0 = np.array([-200.0, 10.0, 1000.0]), np.array([-200.0, 10.0, 750.0])
    joints = {"elbow_r": e0, "radius_hand_r": w0}
    bones = [_box([-195.0, 10.0, 875.0], [6.0, 8.0, 120.0], "ulna_rv"),
             _box([-210.0, 10.0, 880.0], [5.0, 7.0, 115.0], "radius_rv"),
             _box([-200.0, 10.0, 710.0], [25.0, 10.0, 35.0], "capitate_rvs")]
    phi = np.radians(phi_deg)
    k = float(np.cos(phi))
    for weight in (1.0, 0.5):
        # the refined (in-plane) forearm: scaled by cos(phi) about the elbow; the hand follows the wrist
        fore = GroupTransform(0.0, np.array([0.0, 0.0]), float(np.log(k)), e0.copy())
        hand = GroupTransform(0.0, np.array([0.0, (1.0 - k) * 250.0]), 0.0, w0.copy())
        tr = {"forearm_r": fore, "hand_r": hand}
        before = moved_meshes(bones, tr)
        report = forearm_depth(tr, joints, weight)["r"]
        after = moved_meshes(bones, tr)
        rise = weight * 250.0 * np.sin(phi)
        assert report["foreshortening_rise_mm"] == pytest.approx(250.0 * np.sin(phi), abs=1e-6)
        assert report["fit_rise_mm"] == pytest.approx(0.0, abs=1e-9)
        assert report["rise_mm"] == pytest.approx(rise, abs=1e-6)
        wrist = tr["forearm_r"].apply(w0[None])[0]
        assert wrist[1] == pytest.approx(e0[1] - rise, abs=1e-6)  # anterior (-y) of the elbow
        assert np.allclose(wrist[[0, 2]], [-200.0, 1000.0 - 250.0 * k], atol=1e-6)  # projection kept
        assert np.allclose(tr["forearm_r"].apply(e0[None])[0], e0, atol=1e-9)  # about the elbow
        # the forearm's axis keeps its image; the hand keeps its shape and lands on the wrist
        axis = e0 + np.linspace(0.0, 1.0, 5)[:, None] * (w0 - e0)
        a0 = GroupTransform(0.0, np.zeros(2), float(np.log(k)), e0.copy()).apply(axis)
        assert np.allclose(tr["forearm_r"].apply(axis)[:, [0, 2]], a0[:, [0, 2]], atol=1e-6)
        h0, h1 = before[2].vertices, after[2].vertices
        d0 = np.linalg.norm(h0[:, None] - h0[None], axis=-1)
        assert np.allclose(np.linalg.norm(h1[:, None] - h1[None], axis=-1), d0, atol=1e-6)
        assert np.allclose(tr["hand_r"].apply(w0[None])[0], wrist, atol=1e-6)
        # the transforms' dict form (a prediction's metrics) and the export's 4x4 carry the turn
        back = group_transforms_from_dicts({g: t.to_dict() for g, t in tr.items()})
        pts = np.concatenate([m.vertices for m in bones])
        for g, t in tr.items():
            assert np.allclose(back[g].apply(pts), t.apply(pts), atol=1e-9)
            m4 = _similarity_world(t)
            assert np.allclose(pts @ m4[:3, :3].T + m4[:3, 3], t.apply(pts), atol=1e-9)


def test_a_forearm_the_body_fit_already_lifted_more_keeps_its_rise_and_an_unshortened_one_stays():
    """The foreshortening only ever asks for more rise: a forearm shown at its full length
    keeps the body fit's rise, and so does one the fit lifted beyond what its image asks."""
    from intus.engine.osso.refine import forearm_depth

    e0 = np.array([-200.0, 10.0, 1000.0])
    for lifted_mm, scale in ((0.0, 1.0), (100.0, 1.05)):
        w0 = e0 + np.array([0.0, -lifted_mm, -np.sqrt(250.0 ** 2 - lifted_mm ** 2)])
        # the hand moved as the forearm (the wrist is a stitch: the mean of the two groups' images)
        tr = {g: GroupTransform(0.0, np.zeros(2), float(np.log(scale)), e0.copy()) for g in ("forearm_r", "hand_r")}
        rep = forearm_depth(tr, {"elbow_r": e0, "radius_hand_r": w0}, 0.5)["r"]
        assert rep["rise_mm"] == pytest.approx(lifted_mm * scale, abs=1e-6)
        assert rep["foreshortening_rise_mm"] <= rep["fit_rise_mm"] + 1e-6


def test_superficial_bones_move_into_their_soft_tissue_band_under_the_skin():
    """A shin (a box of skin, y -50..50 mm) with a tibia poking 5 mm out in front and one
    lying 20 mm deep, and an arm whose ulna's olecranon sits 1 mm under the posterior skin:
    each group moves along A-P exactly into its band (tibia 3-10 mm, olecranon 3-12 mm),
    only along A-P; a site already in its band stays."""
    from intus.engine.osso.refine import SUPERFICIAL_SITES, moved_meshes, superficial_depth

    skin = _box([0.0, 0.0, 400.0], [400.0, 50.0, 400.0], "skin")
    (lo_t, hi_t), (lo_o, hi_o) = SUPERFICIAL_SITES["tibia_{s}"][3], SUPERFICIAL_SITES["forearm_{s}"][3]
    for front, want in ((-55.0, -50.0 + lo_t), (-30.0, -50.0 + hi_t), (-45.0, -45.0)):
        tibia = _box([-100.0, front + 15.0, 300.0], [12.0, 15.0, 180.0], "r_tibia")
        tr = {"tibia_r": GroupTransform(0.0, np.zeros(2), 0.0, np.array([-100.0, 0.0, 300.0]))}
        rep = superficial_depth(tr, [tibia], skin)
        moved = moved_meshes([tibia], tr)[0].vertices
        assert moved[:, 1].min() == pytest.approx(want, abs=1e-6)
        assert rep["tibia_r"]["depth_mm"] == pytest.approx(front + 50.0, abs=1e-6)
        assert np.allclose(moved[:, [0, 2]], tibia.vertices[:, [0, 2]])
    # the olecranon: the ulna's most posterior point near the elbow, on the table side (+y)
    humerus = _box([200.0, 20.0, 650.0], [15.0, 15.0, 140.0], "humerus_rv")
    ulna = _box([200.0, 34.0, 380.0], [10.0, 15.0, 120.0], "ulna_rv")  # back at y 49: 1 mm deep
    tr = {"forearm_r": GroupTransform(0.0, np.zeros(2), 0.0, np.array([200.0, 34.0, 380.0]))}
    rep = superficial_depth(tr, [humerus, ulna], skin)
    assert rep["forearm_r"]["depth_mm"] == pytest.approx(1.0, abs=1e-6)
    assert rep["forearm_r"]["moved_mm"] == pytest.approx(-(lo_o - 1.0), abs=1e-6)  # anterior, deeper
    assert moved_meshes([ulna], tr)[0].vertices[:, 1].max() == pytest.approx(50.0 - lo_o, abs=1e-6)
    assert "humerus_r" not in rep
