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
    """Dice per tissue against the demo's truth (measured on seed 0: BT 0.56, LT 0.92
    (0.94 with the truth's skin counted as LT), SAT 0.97, IMVAT 0.91, body 0.99).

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


# -- labels worth training on: long bones, spine, head (an analytic body at 2 x 2 x 10 mm) ------
#: T1-like intensities of the anatomical phantoms (engine.phantom.render_mri.T1)
_T1 = {"air": 10.0, "fat": 900.0, "muscle": 350.0, "cortical": 60.0, "marrow": 700.0}
OTHER_BONE = 9  # truth value of bone that BT does not cover (spine)


def make_body_phantom(seed: int = 0, supersample: int = 4):
    """Legs with long bones (2.5 mm cortex: a partial-volume ring at 2 mm voxels, a wider joint
    end), a trunk with visceral fat and a vertebral body on the midline, a neck and a head whose
    skull holds marrow-bright tissue (as the phantoms' filled skull does); 2 x 2 x 10 mm,
    bias field and Rician noise. Returns (image, truth with OTHER_BONE for the spine, head
    mask)."""
    rng = np.random.default_rng(seed)
    nz, ny, nx, s = 56, 110, 170, supersample
    y, x = np.mgrid[0:ny * s, 0:nx * s].astype(np.float64)
    y = ((y + 0.5) / s - ny / 2) * 2.0  # mm
    x = ((x + 0.5) / s - nx / 2) * 2.0
    r = lambda cx, cy: np.hypot(x - cx, y - cy)  # noqa: E731
    inten = np.zeros((nz, ny, nx), np.float32)
    truth = np.zeros((nz, ny, nx), np.uint8)
    head = np.zeros((nz, ny, nx), bool)
    for z in range(nz):
        # 0 air, 1 SAT, 2 muscle, 3/4 long bone cortex/marrow, 5 IMVAT, 6/7 spine cortex/marrow,
        # 8 brain (marrow-bright, truth LT), 9 skull cortex
        mat = np.zeros((ny * s, nx * s), np.uint8)
        if z < 24:  # legs
            for side in (-1, 1):
                cx = side * 90.0
                rr = r(cx, 0.0)
                mat[rr <= 58] = 1
                mat[rr <= 48] = 2
                for bx, by in ((18, -20), (-22, 14), (5, 28)):
                    mat[r(cx + side * bx, by) <= 4.5] = 5
                rb = 28.0 if 9 <= z <= 11 else 13.0  # the knee: a wide bone end
                rb_ = r(cx - side * 6, 4.0)
                mat[rb_ <= rb] = 3
                mat[rb_ <= rb - 2.5] = 4
        elif z < 36:  # trunk
            e = ((x / 150) ** 2 + (y / 100) ** 2)
            mat[e <= 1] = 1
            mat[((x / 138) ** 2 + (y / 88) ** 2) <= 1] = 2
            for bx, by, br in ((-55, -20, 16), (50, -30, 13), (10, -45, 10)):
                mat[r(bx, by) <= br] = 5
            mat[r(0, 50) <= 17] = 6
            mat[r(0, 50) <= 14.5] = 7
        elif z < 38:  # neck
            mat[r(0, 0) <= 52] = 1
            mat[r(0, 0) <= 45] = 2
        else:  # head: 180 mm of an ellipsoid
            h = (z - 38 + 0.5) * 10.0
            rad = 90.0 * np.sqrt(max(0.0, 1 - ((h - 90.0) / 100.0) ** 2))
            if rad > 0:
                rr = r(0, 0)
                mat[rr <= rad] = 1
                mat[rr <= rad - 5] = 9
                mat[rr <= rad - 9] = 8
            head[z] = True
        cls = {0: E_, 1: SAT, 2: LT, 3: BT, 4: BT, 5: IMVAT, 6: OTHER_BONE, 7: OTHER_BONE, 8: LT, 9: OTHER_BONE}
        val = {0: "air", 1: "fat", 2: "muscle", 3: "cortical", 4: "marrow", 5: "fat", 6: "cortical", 7: "marrow",
               8: "marrow", 9: "cortical"}
        sig = np.zeros(mat.shape, np.float32)
        for m, name in val.items():
            sig[mat == m] = _T1[name]
        inten[z] = sig.reshape(ny, s, nx, s).mean(axis=(1, 3))
        # truth: the class with the largest fraction of the voxel
        lut = np.array([cls[m] for m in range(len(cls))], np.uint8)
        frac = np.stack([(lut[mat] == c).reshape(ny, s, nx, s).mean(axis=(1, 3))
                         for c in (E_, BT, LT, SAT, IMVAT, OTHER_BONE)])
        truth[z] = np.array([E_, BT, LT, SAT, IMVAT, OTHER_BONE], np.uint8)[np.argmax(frac, axis=0)]
    zz, yy, xx = np.meshgrid(np.linspace(-1, 1, nz), np.linspace(-1, 1, ny), np.linspace(-1, 1, nx), indexing="ij")
    inten *= np.exp(0.12 * xx + 0.08 * yy - 0.1 * zz).astype(np.float32)
    sig = np.hypot(inten + rng.normal(0, 12.0, inten.shape), rng.normal(0, 12.0, inten.shape))
    geo = Geometry(origin=(-nx + 1.0, -ny + 1.0, -500.0), spacing=(2.0, 2.0, 10.0))
    return Image(sig.astype(np.float32), geo, name="body phantom", modality="MR"), truth, head & (truth > 0)


E_ = 0


@pytest.fixture(scope="module")
def body():
    img, truth, head = make_body_phantom()
    return img, truth, head, segment_mri(img)


def test_long_bones_found_spine_left_out(body):
    img, truth, head, lm = body
    a = lm.array
    bt = dice(a == BT, truth == BT)
    spine = truth == OTHER_BONE
    print(f"body phantom: BT Dice {bt:.3f}, spine as LT {(a[spine] == LT).mean():.3f}")
    assert bt >= 0.9  # measured 0.972 (seeds 0 and 1); the method before the rim rule: 0.835
    assert (a[spine] == BT).mean() <= 0.05  # the spine is not BT ...
    assert (a[spine] == LT).mean() >= 0.7  # ... and its marrow is not fat
    knee = np.zeros_like(spine)
    knee[9:12] = True
    assert (a[knee & (truth == BT)] == BT).mean() >= 0.6  # the wide joint end too
    assert "femur" in lm.provenance["bt_covers"] and "hip" in lm.provenance["bt_covers"]


def test_imvat_and_head_not_fat(body):
    img, truth, head, lm = body
    a = lm.array
    imvat = dice(a == IMVAT, truth == IMVAT)
    fat = (a == SAT) | (a == IMVAT)
    head_fat, head_fat_truth = fat[head].mean(), ((truth == SAT) | (truth == IMVAT))[head].mean()
    brain = head & (truth == LT)
    print(f"body phantom: IMVAT Dice {imvat:.3f}, head fat {head_fat:.3f} (truth {head_fat_truth:.3f}), "
          f"brain as LT {(a[brain] == LT).mean():.3f}, LT {dice(a == LT, truth == LT):.3f}, "
          f"SAT {dice(a == SAT, truth == SAT):.3f}")
    assert imvat >= 0.8  # measured 0.900 (seeds 0 and 1); before: 0.176 (spine marrow and brain as fat)
    assert head_fat <= head_fat_truth + 0.05  # before: 0.884 of the head fat, truth 0.123
    assert (a[brain] == LT).mean() >= 0.9
    assert dice(a == SAT, truth == SAT) >= 0.9 and dice(a == LT, truth == LT) >= 0.9
    assert lm.provenance["measured"]["neck_index"] is not None


def test_no_head_rule_without_a_head(body):
    img, truth, head, _ = body
    legs = Image(img.array[:30], img.geometry, "legs and belly")
    lm = segment_mri(legs, MriSegParams(bias_correction=False))
    assert lm.provenance["measured"]["neck_index"] is None
    assert "head_relabelled_ml" not in lm.provenance["measured"]


def test_neck_found_only_between_one_head_and_the_shoulders():
    from intus.engine.segmentation.mri import _neck_index

    sp = np.array([10.0, 2.0, 2.0])
    y, x = np.mgrid[0:110, 0:170]
    y, x = (y - 55) * 2.0, (x - 85) * 2.0
    disk = lambda cx, rad: np.hypot(x - cx, y) <= rad  # noqa: E731
    trunk = (x / 150) ** 2 + (y / 100) ** 2 <= 1
    head = np.stack([trunk] * 20 + [disk(0, 50)] * 2 + [disk(0, 85)] * 18)
    assert _neck_index(head, sp, MriSegParams()) in (20, 21)
    # arms raised above the head: two forearms and two hands, no neck
    arms = np.stack([trunk] * 20 + [disk(-110, 30) | disk(110, 30)] * 2 + [disk(-110, 45) | disk(110, 45)] * 18)
    assert _neck_index(arms, sp, MriSegParams()) is None
    assert _neck_index(np.stack([trunk] * 40), sp, MriSegParams()) is None  # no head in view
