import json

import numpy as np
import pytest

from intus.engine.errors import InputError, JobCancelled
from intus.engine.geometry import Geometry, canonical_view
from intus.engine.image import Image
from intus.engine.segmentation.mri import (MriSegParams, fcm_membership, fuzzy_cmeans_1d, n4_bias_field,
                                     segment_mri, segment_mri_job)

from .conftest import BT, IMVAT, LT, SAT


def dice(a, b):
    return 2 * (a & b).sum() / max(a.sum() + b.sum(), 1)


@pytest.fixture(scope="module")
def result(mri_phantom):
    seen = []
    lm = segment_mri_job(mri_phantom.image).run(lambda f, m: seen.append((f, m)))
    return lm, seen


def test_tissue_dice_on_phantom(result, mri_phantom):
    lm, _ = result
    truth = mri_phantom.truth
    assert lm.shape == truth.shape and lm.geometry.isclose(mri_phantom.image.geometry)
    assert [l.name for l in lm.table][:4] == ["BT", "LT", "SAT", "IMVAT"]
    assert set(np.unique(lm.array)) <= {0, BT, LT, SAT, IMVAT}  # no Skin (5)
    scores = {name: dice(lm.array == v, truth == v)
              for v, name in ((BT, "BT"), (LT, "LT"), (SAT, "SAT"), (IMVAT, "IMVAT"))}
    body = dice(lm.array > 0, truth > 0)
    print("MRI phantom Dice:", {k: round(float(v), 3) for k, v in scores.items()}, "body", round(float(body), 3))
    assert body >= 0.99
    assert scores["LT"] >= 0.95 and scores["SAT"] >= 0.97
    assert scores["IMVAT"] >= 0.9 and scores["BT"] >= 0.7


def test_lungs_are_empty(result, mri_phantom):
    lm, _ = result
    truth = mri_phantom.truth
    inner = np.zeros_like(truth, dtype=bool)
    from scipy import ndimage as ndi

    for z in range(truth.shape[0]):
        inner[z] = ndi.binary_fill_holes(truth[z] > 0) & (truth[z] == 0)
    assert inner.sum() > 1000  # the lungs: empty inside the body
    assert (lm.array[inner] == 0).mean() >= 0.95


def test_marrow_is_bone_not_imvat(result, mri_phantom):
    lm, _ = result
    bone = mri_phantom.truth == BT
    # the marrow (bright, fat-like) of the legs is labelled bone
    legs = np.zeros_like(bone)
    legs[: mri_phantom.truth.shape[0] * 2 // 5] = True
    assert (lm.array[bone & legs] == BT).mean() >= 0.8
    assert (lm.array[bone] == IMVAT).mean() <= 0.1


def test_progress_and_provenance(result):
    lm, seen = result
    fr = [f for f, _ in seen]
    assert fr[-1] == 1.0 and all(a <= b for a, b in zip(fr, fr[1:]))
    assert any("bias" in m for _, m in seen)
    p = lm.provenance
    json.dumps(p)
    assert p["method"] == "mri-classic" and p["parameters"]["bias_correction"] is True
    assert p["measured"]["fat_centre"] > 2 * p["measured"]["lean_centre"] > 0
    assert p["measured"]["cavities"] >= 2  # two lungs
    assert set(p["measured"]["volumes_ml"]) == {"BT", "LT", "SAT", "IMVAT"}


def reoriented(img: Image) -> tuple[Image, callable]:
    """The same physical image stored as coronal slices: A2[j, nz-1-k, i] = A[k, j, i]."""
    a = img.array
    nz = a.shape[0]
    g = img.geometry
    m = g.direction * g.spacing
    cols = np.stack([m[:, 0], -m[:, 2], m[:, 1]], axis=1)
    sp = np.linalg.norm(cols, axis=0)
    geo = Geometry(origin=g.origin + m[:, 2] * (nz - 1), spacing=sp, direction=cols / sp)
    return Image(np.ascontiguousarray(a.transpose(1, 0, 2)[:, ::-1, :]), geo, img.name), \
        (lambda x: np.ascontiguousarray(x.transpose(1, 0, 2)[:, ::-1, :]))


def test_orientation_does_not_matter(result, mri_phantom):
    img2, fwd = reoriented(mri_phantom.image)
    # the reoriented image is the same object in the world frame
    p = np.array([10, 20, 5])
    w1 = mri_phantom.image.geometry.index_to_world(p)
    k2 = fwd(np.arange(mri_phantom.image.array.size).reshape(mri_phantom.image.shape))
    idx2 = np.argwhere(k2 == np.ravel_multi_index(p[::-1], mri_phantom.image.shape))[0][::-1]
    assert np.allclose(img2.geometry.index_to_world(idx2), w1)
    assert canonical_view(img2.geometry) != canonical_view(mri_phantom.image.geometry)
    lm2 = segment_mri(img2)
    assert lm2.geometry.isclose(img2.geometry)
    assert np.array_equal(lm2.array, fwd(result[0].array))


def test_n4_recovers_the_bias_field(mri_phantom):
    vol = mri_phantom.image.array.astype(np.float32)  # identity direction: canonical already
    sp = mri_phantom.image.geometry.spacing[::-1]
    mask = mri_phantom.truth > 0
    field = n4_bias_field(vol, sp, mask, MriSegParams())
    true = mri_phantom.field[mask] / mri_phantom.field[mask].mean()
    est = field[mask]
    r = np.corrcoef(np.log(true), np.log(est))[0, 1]
    print(f"N4 log-field correlation with the truth: {r:.3f}")
    assert r >= 0.9
    # correcting shrinks the spread of fat intensities (one tissue, away from its edges)
    from scipy import ndimage as ndi

    fat = ndi.binary_erosion(mri_phantom.truth == SAT, structure=np.ones((1, 3, 3), bool))
    raw, corr = vol[fat], (vol / field)[fat]
    cv_raw, cv_corr = np.std(raw) / np.mean(raw), np.std(corr) / np.mean(corr)
    print(f"fat intensity CV: raw {cv_raw:.3f}, corrected {cv_corr:.3f}")
    assert cv_corr < 0.6 * cv_raw


def test_fuzzy_cmeans_finds_two_tissues():
    rng = np.random.default_rng(1)
    v = np.concatenate([rng.normal(300, 30, 60000), rng.normal(1000, 60, 25000)])
    c = fuzzy_cmeans_1d(v, 2)
    assert c[0] == pytest.approx(300, abs=15) and c[1] == pytest.approx(1000, abs=25)
    u = fcm_membership(np.array([300, 650, 1000], np.float32), c)
    assert u[0] < 0.05 and u[2] > 0.95 and 0.3 < u[1] < 0.7


def test_cancel_and_bad_inputs(mri_phantom):
    job = segment_mri_job(mri_phantom.image, MriSegParams(bias_correction=False))
    with pytest.raises(JobCancelled):
        job.run(lambda f, m: job.cancel.cancel())
    with pytest.raises(InputError, match="3-D"):
        segment_mri(Image(np.zeros((1, 8, 8)), name="flat"))
    with pytest.raises(InputError, match="unknown MRI segmentation parameter"):
        MriSegParams.from_dict({"nope": 1})
    assert MriSegParams.from_dict({"skin_mm": 2.0}).skin_mm == 2.0


def test_without_bones_marrow_is_fat(mri_phantom):
    small = Image(mri_phantom.image.array[:16], mri_phantom.image.geometry, "legs")
    lm = segment_mri(small, MriSegParams(bones=False, bias_correction=False))
    assert not (lm.array == BT).any()
    marrow = (mri_phantom.truth[:16] == BT) & (mri_phantom.image.array[:16] > 600)
    assert marrow.sum() > 100 and (lm.array[marrow] == IMVAT).mean() > 0.8


# -- the demo study -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def demo_result(demo):
    vols = [im for im in demo.study.images if not im.is_2d]
    assert len(vols) == 1
    return segment_mri(vols[0])


def test_tissue_dice_on_demo_study(demo, demo_result):
    """Dice per tissue against the demo's truth (measured on seed 0: BT 0.44, LT 0.91
    (0.94 with the truth's skin counted as LT), SAT 0.97, IMVAT 0.76, body 0.99).

    The truth's BT holds every bone (ribs, vertebrae, skull, hands, feet) while the method
    finds long bones only, and its Skin (5) is a class of its own, which the method gives
    to LT or SAT by intensity.
    """
    a, t = demo_result.array, demo.tissues
    assert demo_result.geometry.isclose(demo.study.images[0].geometry) and a.shape == t.shape
    scores = {name: dice(a == v, t == v) for v, name in ((BT, "BT"), (LT, "LT"), (SAT, "SAT"), (IMVAT, "IMVAT"))}
    lt_skin = dice(a == LT, (t == LT) | (t == 5))
    body = dice(a > 0, t > 0)
    print("demo MRI Dice:", {k: round(float(v), 3) for k, v in scores.items()},
          f"LT+skin {lt_skin:.3f} body {body:.3f}")
    assert body >= 0.98
    assert scores["LT"] >= 0.88 and lt_skin >= 0.91 and scores["SAT"] >= 0.94
    assert scores["IMVAT"] >= 0.65 and scores["BT"] >= 0.35
    # long bones found are bone: few false positives
    assert (t[a == BT] == BT).mean() >= 0.8


def test_demo_lungs_empty_and_no_skin_label(demo, demo_result):
    a, t = demo_result.array, demo.tissues
    assert not (a == 5).any()
    from scipy import ndimage as ndi

    inner = np.zeros_like(t, dtype=bool)
    for z in range(t.shape[0]):
        inner[z] = ndi.binary_fill_holes(t[z] > 0) & (t[z] == 0)
    assert inner.sum() > 50_000  # the lungs
    assert (a[inner] == 0).mean() >= 0.95
    assert demo_result.provenance["measured"]["cavities"] >= 2


def test_cancel_inside_n4(mri_phantom):
    from intus.engine.jobs import CancelToken, Progress

    tok = CancelToken()
    seen = []

    def cb(f, m):
        seen.append(m)
        if "N4" in m:
            tok.cancel()

    with pytest.raises(JobCancelled):
        segment_mri(mri_phantom.image, progress=Progress(cb), cancel=tok)
    assert any("N4" in m for m in seen)
