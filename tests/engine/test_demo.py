import numpy as np
import pytest
from scipy import ndimage

from intus.engine.demo import SPACING, demo_subject, make_demo_study, simulate
from intus.engine.dxa import CORONAL_DIRECTION
from intus.engine.errors import InputError, JobCancelled
from intus.engine.io import open_path
from intus.engine.io.nifti import read_image, read_labels
from intus.engine.jobs import CancelToken
from intus.engine.study import Study

BT, LT, SAT, IMVAT, SKIN = 1, 2, 3, 4, 5


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    folder = tmp_path_factory.mktemp("demo") / "study"
    calls = []
    study = make_demo_study(folder, seed=0, progress=lambda f, m: calls.append((f, m)))
    return folder, study, calls


def _tissues(study):
    return next(l for l in study.labels if l.name == "Tissues (truth)")


def _dxa_masks(study):
    return next(l for l in study.labels if l.name == "DXA masks (truth)")


def test_files_and_progress(demo):
    folder, study, calls = demo
    for rel in ("study.json", "mri.nii.gz", "truth/tissues.nii.gz", "truth/dxa_masks.nii.gz"):
        assert (folder / rel).is_file(), rel
    assert len(list((folder / "mri_dicom").glob("*.dcm"))) == study.images[0].shape[0]
    assert len(list((folder / "dxa").glob("*.dcm"))) == 2
    for rel in study.files.values():
        assert (folder / rel).exists(), rel
    fractions = [f for f, _ in calls]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0 and len(fractions) > 20
    size = sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())
    assert size < 50e6


def test_same_seed_same_phantom_other_seed_differs(demo):
    _, study, _ = demo
    again = simulate(0)
    assert np.array_equal(again.mri.array, study.images[0].array)
    assert np.array_equal(again.tissues.array, _tissues(study).array)
    assert np.array_equal(again.dxa.bone.array, study.dxa.bone.array)
    assert np.array_equal(again.dxa.soft.array, study.dxa.soft.array)
    other = simulate(1)
    assert demo_subject(1) != demo_subject(0)
    assert not np.array_equal(other.mri.array, again.mri.array)
    assert not np.array_equal(other.tissues.array, again.tissues.array)
    assert not np.array_equal(other.dxa.bone.array, again.dxa.bone.array)


def test_every_tissue_present_with_plausible_fractions(demo):
    _, study, _ = demo
    lab = _tissues(study).array
    body = lab > 0
    frac = {v: (lab == v).sum() / body.sum() for v in (BT, LT, SAT, IMVAT, SKIN)}
    assert 0.03 < frac[BT] < 0.15
    assert 0.35 < frac[LT] < 0.75
    assert 0.10 < frac[SAT] < 0.45
    assert 0.003 < frac[IMVAT] < 0.06
    assert 0.02 < frac[SKIN] < 0.12
    voxel_l = np.prod(SPACING) / 1e6
    assert 35 < body.sum() * voxel_l < 130  # body volume in litres
    # lungs: empty (label 0) inside the body outline of the axial slices
    filled = np.stack([ndimage.binary_fill_holes(s) for s in body])
    lungs = filled & ~body
    assert 1.5 < lungs.sum() * voxel_l < 7.0
    # lungs sit in the thorax: between 60 % and 85 % of the stature above the soles
    g = study.images[0].geometry
    kz = np.flatnonzero(lungs.any(axis=(1, 2)))
    z_lungs = g.index_to_world(np.stack([np.zeros_like(kz), np.zeros_like(kz), kz], 1))[:, 2]
    kb = np.flatnonzero(body.any(axis=(1, 2)))
    z_soles = g.index_to_world((0, 0, kb[0]))[2]
    h = study.dxa.height_m * 1000
    assert 0.6 * h < np.median(z_lungs) - z_soles < 0.85 * h


def test_labels_match_intensities(demo):
    _, study, _ = demo
    mri = study.images[0].array.astype(np.float64)
    lab = _tissues(study).array
    body = lab > 0
    filled = np.stack([ndimage.binary_fill_holes(s) for s in body])
    lungs, outside = filled & ~body, ~filled
    mean = {v: mri[lab == v].mean() for v in (LT, SAT, IMVAT, SKIN)}
    bone = mri[lab == BT]
    marrow, cortex = np.percentile(bone, 90), np.percentile(bone, 10)
    # fat > marrow > muscle > cortical bone, lungs and air
    assert mean[SAT] > marrow > mean[LT] > cortex
    assert mean[IMVAT] > marrow
    assert mean[LT] > 5 * mri[lungs].mean() and mean[LT] > 5 * mri[outside].mean()
    assert mri[outside].mean() < mean[SKIN] < mean[SAT]


def test_stature_and_weight(demo):
    _, study, _ = demo
    lab = _tissues(study).array
    kb = np.flatnonzero((lab > 0).any(axis=(1, 2)))
    stature_mm = (kb[-1] - kb[0] + 1) * SPACING[2]
    assert abs(stature_mm - study.dxa.height_m * 1000) <= 2 * SPACING[2]
    subj = demo_subject(0)
    assert study.dxa.sex == subj.sex and abs(study.dxa.height_m * 1000 - subj.height_mm) < 1
    # weight from the label volumes and typical densities (independent of the generator's sums)
    voxel_cm3 = np.prod(SPACING) / 1000
    density = {BT: 1.5, LT: 1.05, SAT: 0.92, IMVAT: 0.92, SKIN: 1.09}
    kg = sum((lab == v).sum() * voxel_cm3 * rho for v, rho in density.items()) / 1000
    assert 35 < study.dxa.weight_kg < 130
    assert abs(study.dxa.weight_kg - kg) / kg < 0.15


def test_dxa_images_match_the_masks_and_align_with_the_volume(demo):
    _, study, _ = demo
    dxa = study.dxa
    masks = _dxa_masks(study)
    assert masks.shape == dxa.soft.shape and masks.shape[0] == 1
    assert masks.geometry.isclose(dxa.geometry)
    assert np.allclose(dxa.geometry.direction, CORONAL_DIRECTION)
    assert 2.0 <= dxa.pixel_spacing_mm[0] <= 3.0 and 2.0 <= dxa.pixel_spacing_mm[1] <= 3.0
    m, bone, soft = masks.array[0], dxa.bone.array[0], dxa.soft.array[0]
    assert {1, 2} <= set(np.unique(m))
    assert bone[m == 2].mean() > 0.5  # g/cm^2 of bone mineral where the bones are
    assert bone[m == 2].mean() > 20 * abs(bone[m == 1].mean())
    assert abs(bone[m == 0].mean()) < 0.01 and abs(soft[m == 0].mean()) < 0.05
    assert soft[m >= 1].mean() > 5.0  # g/cm^2 of soft tissue across the body
    # the DXA bone mask lies where the bright pixels of the bone image are
    bright = bone > np.percentile(bone[m >= 1], 85)
    assert (m[bright] == 2).mean() > 0.9
    # world alignment: each DXA pixel centre maps to an MRI column (along A-P) that holds body
    lab = _tissues(study)
    rows, cols = np.nonzero(np.ones_like(m, dtype=bool))
    world = dxa.geometry.index_to_world(np.stack([cols, rows, np.zeros_like(rows)], 1))
    ijk = np.rint(lab.geometry.world_to_index(world)).astype(int)
    inside = (ijk[:, 2] >= 0) & (ijk[:, 2] < lab.shape[0]) & (ijk[:, 0] >= 0) & (ijk[:, 0] < lab.shape[2])
    assert inside.mean() > 0.99
    projected = (lab.array > 0).any(axis=1)  # (k, i)
    body_mri = projected[ijk[inside, 2], ijk[inside, 0]]
    body_dxa = m[rows[inside], cols[inside]] >= 1
    iou = (body_mri & body_dxa).sum() / (body_mri | body_dxa).sum()
    assert iou > 0.9


def test_dicom_series_matches_the_nifti(demo):
    folder, study, _ = demo
    nifti = read_image(folder / "mri.nii.gz")
    st = open_path(folder / "mri_dicom")
    dcm = st.images[0]
    assert np.array_equal(dcm.array, nifti.array)
    assert dcm.geometry.isclose(nifti.geometry, 1e-4)
    assert np.array_equal(nifti.array, study.images[0].array)
    truth = read_labels(folder / "truth" / "tissues.nii.gz")
    assert np.array_equal(truth.array, _tissues(study).array)
    assert truth.table == _tissues(study).table


def test_dicom_dxa_pair_reloads(demo):
    folder, study, _ = demo
    dxa = open_path(folder / "dxa").dxa
    assert dxa is not None and dxa.sex == study.dxa.sex
    assert abs(dxa.height_m - study.dxa.height_m) < 1e-3 and abs(dxa.weight_kg - study.dxa.weight_kg) < 0.1
    assert dxa.geometry.isclose(study.dxa.geometry, 1e-3)
    for a, b in ((dxa.soft, study.dxa.soft), (dxa.bone, study.dxa.bone)):
        span = float(b.array.max() - b.array.min())
        assert np.abs(a.array - b.array).max() <= span / 65535 + 1e-6


def test_study_reloads(demo):
    folder, study, _ = demo
    back = Study.load(folder)
    assert back.name == study.name
    assert np.array_equal(back.images[0].array, study.images[0].array)
    assert back.images[0].geometry.isclose(study.images[0].geometry, 1e-9)
    assert [l.name for l in back.labels] == [l.name for l in study.labels]
    for a, b in zip(back.labels, study.labels):
        assert np.array_equal(a.array, b.array) and a.table == b.table and a.geometry.isclose(b.geometry)
    assert np.array_equal(back.dxa.bone.array, study.dxa.bone.array)
    assert back.dxa.geometry.isclose(study.dxa.geometry)
    assert [m.name for m in back.meshes] == ["Skin", "Bones"]
    for a, b in zip(back.meshes, study.meshes):
        assert np.allclose(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)


def test_meshes_wrap_the_body_and_bones(demo):
    _, study, _ = demo
    skin, bones = study.meshes
    lab = _tissues(study)
    g = lab.geometry
    idx = np.argwhere(lab.array > 0)[:, ::-1]  # (i, j, k)
    lo, hi = g.index_to_world(idx.min(0)), g.index_to_world(idx.max(0))
    sb = skin.bounds()
    assert np.all(np.abs(sb[0] - lo) < 12) and np.all(np.abs(sb[1] - hi) < 12)
    bb = bones.bounds()
    assert np.all(bb[0] > sb[0]) and np.all(bb[1] < sb[1])
    assert 5_000 < len(skin.vertices) < 150_000 and 5_000 < len(bones.vertices) < 200_000


def test_cancel_and_bad_seed(tmp_path):
    token = CancelToken()
    seen = []

    def progress(f, m):
        seen.append(f)
        if len(seen) == 3:
            token.cancel()

    with pytest.raises(JobCancelled):
        make_demo_study(tmp_path / "c", seed=0, progress=progress, cancel=token)
    assert len(seen) == 3 and not (tmp_path / "c").exists()
    with pytest.raises(InputError, match="seed"):
        simulate(-1)
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="folder"):
        make_demo_study(tmp_path / "file")
