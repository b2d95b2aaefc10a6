import importlib.metadata
from datetime import datetime

import numpy as np
import pytest

from intus.engine.dxa import DxaScan
from intus.engine.errors import InputError, JobCancelled
from intus.engine.image import Image
from intus.engine.jobs import CancelToken
from intus.engine.segmentation.dxa import dxa_masks, dxa_masks_job

from .conftest import make_dxa_phantom


def iou(a, b):
    return (a & b).sum() / (a | b).sum()


def dice(a, b):
    return 2 * (a & b).sum() / (a.sum() + b.sum())


def test_masks_match_known_masks(dxa_phantom):
    lm = dxa_masks(dxa_phantom.scan)
    assert lm.shape == (1, *dxa_phantom.body.shape)
    assert lm.geometry.isclose(dxa_phantom.scan.geometry)
    assert [l.name for l in lm.table] == ["Body", "Bone"]
    assert set(np.unique(lm.array)) <= {0, 1, 2}
    body, bone = lm.array[0] > 0, lm.array[0] == 2
    print(f"DXA phantom: body IoU {iou(body, dxa_phantom.body):.3f}, bone Dice {dice(bone, dxa_phantom.bone):.3f}")
    assert iou(body, dxa_phantom.body) >= 0.97
    # bone pixels found are bone of the phantom (X % < true bone share: precision, not recall)
    assert (bone & dxa_phantom.bone).sum() / bone.sum() >= 0.95


def expected_bone(scan, body, percent, min_px=50):
    """The OSSO bone mask computed independently (numpy percentile + scikit-image)."""
    from skimage.morphology import remove_small_objects

    bone = scan.bone.array[0]
    thr = np.percentile(bone[body], 100 - percent)
    return remove_small_objects(body & (bone >= thr), max_size=min_px - 1, connectivity=2)


def test_bone_fraction_follows_sex(dxa_phantom):
    scan = dxa_phantom.scan
    for sex, pct in (("M", 20.0), ("F", 17.0)):
        lm = dxa_masks(scan, sex=sex)
        a = lm.array[0]
        assert lm.provenance["parameters"]["sex"] == sex and not lm.provenance["warnings"]
        assert lm.provenance["parameters"]["bone_percent"] == pct
        assert np.array_equal(a == 2, expected_bone(scan, a > 0, pct))
        # before removing small components, the X % brightest body pixels
        removed = expected_bone(scan, a > 0, pct, min_px=1).sum()
        assert removed / (a > 0).sum() == pytest.approx(pct / 100, abs=0.002)
    unknown = DxaScan(scan.soft, scan.bone, sex=None)
    lm = dxa_masks(unknown)
    a = lm.array[0]
    assert lm.provenance["parameters"]["bone_percent"] == 18.5
    assert np.array_equal(a == 2, expected_bone(scan, a > 0, 18.5))
    assert any("sex unknown" in w for w in lm.provenance["warnings"])
    # the scan's sex is used when no argument is given; an explicit percentage wins
    assert dxa_masks(scan).provenance["parameters"]["bone_percent"] == 20.0
    a = dxa_masks(scan, bone_percent=10).array[0]
    assert np.array_equal(a == 2, expected_bone(scan, a > 0, 10))


def test_true_bone_share_gives_the_true_bone_mask(dxa_phantom):
    share = 100.0 * dxa_phantom.bone.sum() / dxa_phantom.body.sum()
    bone = dxa_masks(dxa_phantom.scan, bone_percent=share).array[0] == 2
    d = dice(bone, dxa_phantom.bone)
    print(f"DXA phantom bone Dice at the true share {share:.1f} %: {d:.3f}")
    assert d >= 0.9


def test_lung_holes_filled_large_gap_kept(dxa_phantom):
    body = dxa_masks(dxa_phantom.scan).array[0] > 0
    assert dxa_phantom.lung_holes.sum() > 0 and body[dxa_phantom.lung_holes].all()
    assert dxa_phantom.gap.sum() * 4.0 > 2000  # the gap is larger than the hole limit (mm²)
    assert not body[dxa_phantom.gap].any()
    # with a larger hole limit the gap between arm and thigh is filled too
    body_big = dxa_masks(dxa_phantom.scan, max_hole_mm2=1e5).array[0] > 0
    assert body_big[dxa_phantom.gap].all()
    # without filling, the lung pixels stay holes
    body_none = dxa_masks(dxa_phantom.scan, max_hole_mm2=0).array[0] > 0
    assert not body_none[dxa_phantom.lung_holes].any()


def test_small_bone_components_removed(dxa_phantom):
    assert 5 <= dxa_phantom.earring.sum() < 50
    bone = dxa_masks(dxa_phantom.scan).array[0] == 2
    assert not bone[dxa_phantom.earring].any()
    bone5 = dxa_masks(dxa_phantom.scan, min_component_px=5).array[0] == 2
    assert bone5[dxa_phantom.earring].all()


def test_inverted_soft_image_gives_same_body(dxa_phantom):
    scan = dxa_phantom.scan
    ref = dxa_masks(scan).array
    soft = scan.soft.array
    inv = DxaScan(Image(soft.max() - soft, scan.geometry, "soft"), scan.bone, sex=scan.sex)
    lm = dxa_masks(inv)
    assert np.array_equal(lm.array > 0, ref > 0)
    assert lm.provenance["measured"]["soft_inverted"] is True
    assert dxa_masks(scan).provenance["measured"]["soft_inverted"] is False


def test_explicit_threshold(dxa_phantom):
    scan = dxa_phantom.scan
    thr = 0.5 * float(np.median(scan.soft.array[0][dxa_phantom.body]))
    a = dxa_masks(scan, body_threshold=thr, max_hole_mm2=0, body_keep_fraction=0).array[0]
    expect = scan.soft.array[0] > thr
    from intus.engine.segmentation.dxa import remove_small_components

    expect, _ = remove_small_components(expect, 50)
    assert np.array_equal(a > 0, expect)


def test_provenance(dxa_phantom):
    p = dxa_masks(dxa_phantom.scan).provenance
    assert p["method"] == "dxa-osso"
    assert p["version"] == importlib.metadata.version("intus")
    assert datetime.fromisoformat(p["time"]).tzinfo is not None
    assert p["parameters"]["min_component_px"] == 50
    m = p["measured"]
    assert m["body_px"] > 0 and 0 < m["bone_fraction_of_body"] < 1 and m["holes_filled"] >= 4
    import json

    json.dumps(p)  # JSON-able as it is


def test_job_progress_and_cancel(dxa_phantom):
    seen = []
    lm = dxa_masks_job(dxa_phantom.scan, sex="F").run(lambda f, m: seen.append(f))
    assert lm.provenance["parameters"]["bone_percent"] == 17.0
    assert seen[-1] == 1.0 and all(a <= b for a, b in zip(seen, seen[1:]))
    job = dxa_masks_job(dxa_phantom.scan)
    job.cancel.cancel()
    with pytest.raises(JobCancelled):
        job.run()
    tok = CancelToken()

    def cancel_at_first(f, m):
        tok.cancel()

    from intus.engine.jobs import Progress

    with pytest.raises(JobCancelled):
        dxa_masks(dxa_phantom.scan, progress=Progress(cancel_at_first), cancel=tok)


def test_bad_inputs(dxa_phantom):
    scan = dxa_phantom.scan
    with pytest.raises(InputError, match="sex"):
        dxa_masks(scan, sex="X")
    with pytest.raises(InputError, match="bone_percent"):
        dxa_masks(scan, bone_percent=0)
    flat = Image(np.zeros_like(scan.soft.array), scan.geometry, "soft")
    with pytest.raises(InputError, match="constant"):
        dxa_masks(DxaScan(flat, scan.bone))


def test_other_seed_and_female():
    ph = make_dxa_phantom(seed=3, sex="F", noise=0.02)
    lm = dxa_masks(ph.scan)
    body = lm.array[0] > 0
    assert iou(body, ph.body) >= 0.97
    assert lm.provenance["parameters"]["bone_percent"] == 17.0


def test_masks_on_demo_study(demo):
    """Against the demo's known masks (seed 0, female: body IoU 0.99, bone Dice 0.51 —
    its bone mask holds every pixel with bone mineral, 42 % of the body, while OSSO keeps
    the 17 % brightest; all of those are true bone)."""
    scan = demo.study.dxa
    assert scan is not None and scan.sex == "F"
    lm = dxa_masks(scan)
    assert lm.provenance["parameters"]["bone_percent"] == 17.0
    truth = demo.dxa_masks[0]
    body, bone = lm.array[0] > 0, lm.array[0] == 2
    b_iou, b_dice = iou(body, truth > 0), dice(bone, truth == 2)
    precision = (bone & (truth == 2)).sum() / bone.sum()
    print(f"demo DXA: body IoU {b_iou:.3f}, bone Dice {b_dice:.3f}, bone precision {precision:.3f}")
    assert b_iou >= 0.97
    assert b_dice >= 0.45 and precision >= 0.97


def test_quantised_bone_image_keeps_about_x_percent(dxa_phantom):
    scan = dxa_phantom.scan
    b = scan.bone.array
    q = np.round(b / b.max() * 6).astype(np.float32)  # 7 grey levels: many ties at the threshold
    lm = dxa_masks(DxaScan(scan.soft, Image(q, scan.geometry, "bone"), sex="M"))
    a = lm.array[0]
    assert 0 < (a == 2).sum() / (a > 0).sum() <= 0.20 * 1.05
