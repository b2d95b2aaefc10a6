import gzip

import nibabel as nib
import numpy as np
import pytest
import SimpleITK as sitk
from scipy.spatial.transform import Rotation

from intus.engine.errors import InputError, UnsupportedFormatError
from intus.engine.geometry import Geometry
from intus.engine.image import Image
from intus.engine.io import open_path
from intus.engine.io.nifti import read_image, read_labels, write_image, write_labels
from intus.engine.labels import Label, LabelMap, LabelTable

FLIP = np.diag([-1.0, -1.0, 1.0, 1.0])


def _oblique(spacing=(0.7, 1.3, 5.1)) -> Geometry:
    rot = Rotation.from_euler("xyz", [12.0, -21.0, 33.0], degrees=True).as_matrix()
    return Geometry(origin=(-251.123456789, 13.3333333, 812.987654321), spacing=spacing, direction=rot)


GEOMETRIES = {
    "axial": Geometry(origin=(-120.0, -95.5, 30.25), spacing=(0.9, 0.9, 3.0), direction=np.eye(3)),
    "oblique": _oblique(),
    "anisotropic": Geometry(origin=(10.0, -20.0, -300.0), spacing=(0.4, 2.0, 7.5),
                            direction=np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])),
}


def _max_affine_error(a: Geometry, b: Geometry) -> float:
    return float(np.abs(a.affine - b.affine).max())


@pytest.mark.parametrize("geom", list(GEOMETRIES))
@pytest.mark.parametrize("dtype", [np.int16, np.float32, np.uint8])
def test_image_round_trip_keeps_values_dtype_and_geometry(tmp_path, geom, dtype):
    rng = np.random.default_rng(1)
    if dtype == np.float32:
        arr = rng.normal(0, 100, (6, 7, 9)).astype(np.float32)
    else:
        info = np.iinfo(dtype)
        arr = rng.integers(info.min, info.max, (6, 7, 9), endpoint=True).astype(dtype)
    img = Image(arr, GEOMETRIES[geom], name="T1 test", modality="MR")
    path = tmp_path / "vol.nii.gz"
    write_image(img, path)
    back = read_image(path)
    assert back.array.dtype == dtype
    assert np.array_equal(back.array, arr)
    assert back.array.flags.c_contiguous and back.array.flags.writeable
    assert _max_affine_error(back.geometry, img.geometry) < 1e-5
    assert back.name == "vol" and back.modality == "MR"
    assert "warnings" not in back.metadata


def test_label_round_trip_keeps_table_and_stores_uint8(tmp_path):
    rng = np.random.default_rng(2)
    table = LabelTable.named("tissues")
    arr = rng.integers(0, 6, (5, 8, 4)).astype(np.uint8)
    lab = LabelMap(arr, GEOMETRIES["oblique"], table, name="tissues")
    path = tmp_path / "lab.nii.gz"
    write_labels(lab, path)
    on_disk = nib.load(path)
    assert on_disk.get_data_dtype() == np.uint8
    assert on_disk.header.get_intent()[0] == "label"
    back = read_labels(path)
    assert np.array_equal(back.array, arr) and back.array.dtype == np.uint8
    assert back.table == table and back.name == "lab"
    assert _max_affine_error(back.geometry, lab.geometry) < 1e-5
    other = LabelTable([Label(v, f"x{v}", (v, v, v)) for v in range(1, 6)])
    assert read_labels(path, table=other).table == other


def test_labels_written_elsewhere_get_a_default_table(tmp_path):
    data = np.zeros((4, 5, 6), dtype=np.int16)
    data[1:3, 1:3, 1:3] = 7
    data[0, 0, 0] = 2
    nib.save(nib.Nifti1Image(data, np.diag([2.0, 2.0, 2.0, 1.0])), tmp_path / "seg.nii")
    lab = read_labels(tmp_path / "seg.nii")
    assert lab.array.dtype == np.uint8
    assert [l.value for l in lab.table] == [2, 7]
    assert np.array_equal(lab.array, data.T)


def test_label_files_with_bad_values_are_refused(tmp_path):
    aff = np.eye(4)
    nib.save(nib.Nifti1Image(np.full((3, 3, 3), 300, dtype=np.int16), aff), tmp_path / "big.nii.gz")
    with pytest.raises(InputError, match="big.nii.gz.*outside 0..255"):
        read_labels(tmp_path / "big.nii.gz")
    nib.save(nib.Nifti1Image(np.full((3, 3, 3), 1.5, dtype=np.float32), aff), tmp_path / "frac.nii.gz")
    with pytest.raises(InputError, match="non-integer"):
        read_labels(tmp_path / "frac.nii.gz")


def _marker_volume(affine_ras: np.ndarray, target_ras: np.ndarray, shape=(100, 100, 60)):
    """A nibabel-order volume with a 3x3x3 marker around the voxel nearest ``target_ras``."""
    data = np.zeros(shape, dtype=np.int16)
    ijk = np.rint(np.linalg.solve(affine_ras[:3, :3], target_ras - affine_ras[:3, 3])).astype(int)
    data[ijk[0] - 1:ijk[0] + 2, ijk[1] - 1:ijk[1] + 2, ijk[2] - 1:ijk[2] + 2] = 500
    data[tuple(ijk)] = 1000
    return data, ijk


@pytest.mark.parametrize("kind", ["LAS", "RAS", "oblique"])
def test_ras_to_lps_with_an_asymmetric_marker(tmp_path, kind):
    # the marker sits at the subject's Left (-x RAS), Anterior (+y RAS), Superior (+z) corner
    if kind == "LAS":
        aff = np.array([[-2.0, 0, 0, 90], [0, 2.5, 0, -100], [0, 0, 3.0, -60], [0, 0, 0, 1]])
    elif kind == "RAS":
        aff = np.array([[2.0, 0, 0, -110], [0, 2.5, 0, -100], [0, 0, 3.0, -60], [0, 0, 0, 1]])
    else:
        rot = Rotation.from_euler("zyx", [20.0, -10.0, 7.0], degrees=True).as_matrix()
        aff = np.eye(4)
        aff[:3, :3] = rot * np.array([2.0, 2.5, 3.0])
        aff[:3, 3] = [-20.0, -110.0, -60.0]
    target_ras = np.array([-60.0, 70.0, 80.0])
    data, ijk = _marker_volume(aff, target_ras)
    path = tmp_path / f"marker_{kind}.nii.gz"
    img = nib.Nifti1Image(data, aff)
    img.set_qform(aff, code=1)
    img.set_sform(aff, code=1)
    nib.save(img, path)

    ours = read_image(path)
    k, j, i = np.unravel_index(np.argmax(ours.array), ours.array.shape)
    assert (i, j, k) == tuple(ijk)  # our [k, j, i] is nibabel's [i, j, k] transposed
    world = ours.geometry.index_to_world((i, j, k))
    ras = aff[:3, :3] @ ijk + aff[:3, 3]
    assert world[0] > 0 and world[1] < 0 and world[2] > 0  # L, A, S in LPS
    assert np.allclose(world, [-ras[0], -ras[1], ras[2]], atol=1e-4)

    # SimpleITK (LPS geometry) finds the same world point for the marker
    s = sitk.ReadImage(str(path))
    sarr = sitk.GetArrayFromImage(s)
    sk, sj, si = np.unravel_index(np.argmax(sarr), sarr.shape)
    spoint = np.array(s.TransformIndexToPhysicalPoint((int(si), int(sj), int(sk))))
    assert np.allclose(spoint, world, atol=1e-3)
    assert np.allclose(s.GetOrigin(), ours.geometry.origin, atol=1e-3)
    assert np.allclose(np.array(s.GetDirection()).reshape(3, 3), ours.geometry.direction, atol=1e-5)
    assert np.allclose(s.GetSpacing(), ours.geometry.spacing, atol=1e-5)


def test_simpleitk_reads_our_oblique_files_in_the_same_frame(tmp_path):
    g = _oblique()
    arr = np.arange(4 * 5 * 6, dtype=np.int16).reshape(4, 5, 6)
    write_image(Image(arr, g), tmp_path / "ours.nii.gz")
    s = sitk.ReadImage(str(tmp_path / "ours.nii.gz"))
    assert np.array_equal(sitk.GetArrayFromImage(s), arr)
    assert np.allclose(s.GetOrigin(), g.origin, atol=1e-3)
    assert np.allclose(s.GetSpacing(), g.spacing, atol=1e-5)
    assert np.allclose(np.array(s.GetDirection()).reshape(3, 3), g.direction, atol=1e-5)
    hdr = nib.load(tmp_path / "ours.nii.gz").header
    assert int(hdr["sform_code"]) == 1 and int(hdr["qform_code"]) == 1
    assert hdr.get_xyzt_units() == ("mm", "sec")
    assert np.allclose(hdr.get_qform(), hdr.get_sform(), atol=1e-4)


def test_sform_then_qform_then_default(tmp_path):
    data = np.zeros((3, 4, 5), dtype=np.int16)
    a_s = np.diag([1.5, 1.5, 4.0, 1.0])
    a_s[:3, 3] = [10, 20, 30]
    a_q = np.diag([-2.0, 2.0, 2.0, 1.0])
    a_q[:3, 3] = [-5, -6, -7]

    def save(name, s_code, q_code):
        img = nib.Nifti1Image(data, None)
        img.header.set_sform(a_s, code=s_code)
        img.header.set_qform(a_q, code=q_code)
        if q_code == 0:
            img.header.set_zooms((1.5, 1.5, 4.0))  # pixdim, used when no form is coded
        nib.save(img, tmp_path / name)
        hdr = nib.load(tmp_path / name).header
        assert (int(hdr["sform_code"]), int(hdr["qform_code"])) == (s_code, q_code)
        return read_image(tmp_path / name)

    assert np.allclose(save("both.nii", 2, 1).geometry.affine, FLIP @ a_s)
    assert np.allclose(save("qonly.nii", 0, 1).geometry.affine, FLIP @ a_q)
    plain = save("none.nii", 0, 0)
    assert np.allclose(plain.geometry.affine, FLIP @ np.diag([1.5, 1.5, 4.0, 1.0]))
    assert any("no sform or qform" in w for w in plain.metadata["warnings"])


def test_stale_exact_affine_is_ignored_when_another_tool_moves_the_image(tmp_path):
    g = _oblique()
    write_image(Image(np.ones((3, 4, 5), np.float32), g), tmp_path / "a.nii.gz")
    img = nib.load(tmp_path / "a.nii.gz")
    moved = img.affine.copy()
    moved[:3, 3] += [5.0, 0.0, 0.0]
    img.set_sform(moved, code=1)
    nib.save(img, tmp_path / "moved.nii.gz")  # keeps our header extension
    back = read_image(tmp_path / "moved.nii.gz")
    assert np.allclose(back.geometry.affine, FLIP @ moved, atol=1e-4)


def _save_with_scaling(raw: np.ndarray, path, slope: float, inter: float) -> None:
    """A .nii file holding ``raw`` as stored values with scl_slope / scl_inter set."""
    nib.save(nib.Nifti1Image(raw, np.eye(4)), path)
    blob = bytearray(path.read_bytes())
    hdr = nib.load(path).header.copy()
    hdr["scl_slope"], hdr["scl_inter"], hdr["vox_offset"] = slope, inter, 352
    blob[:348] = hdr.binaryblock
    path.write_bytes(bytes(blob))


def test_scaling_is_applied_and_integers_stay_exact(tmp_path):
    raw = np.arange(-50, 70, dtype=np.int16).reshape(4, 5, 6)
    _save_with_scaling(raw, tmp_path / "int.nii", 2.0, -100.0)
    proxy = nib.load(tmp_path / "int.nii").dataobj
    assert (proxy.slope, proxy.inter) == (2.0, -100.0)
    assert np.array_equal(proxy.get_unscaled(), raw)
    back = read_image(tmp_path / "int.nii")
    assert back.array.dtype == np.int16
    assert np.array_equal(back.array, (raw.astype(np.int64) * 2 - 100).T)

    _save_with_scaling(raw, tmp_path / "wide.nii", 1000.0, 0.0)  # exceeds int16: int32
    back = read_image(tmp_path / "wide.nii")
    assert back.array.dtype == np.int32
    assert np.array_equal(back.array, (raw.astype(np.int64) * 1000).T)

    _save_with_scaling(raw, tmp_path / "frac.nii", 0.25, 1.5)
    back = read_image(tmp_path / "frac.nii")
    assert back.array.dtype == np.float32
    assert np.allclose(back.array, (raw * 0.25 + 1.5).T)


def test_big_endian_and_units_in_metres(tmp_path):
    data = np.arange(24, dtype=">i2").reshape(2, 3, 4)
    hdr = nib.Nifti1Header(endianness=">")
    hdr.set_data_dtype(np.int16)
    img = nib.Nifti1Image(data, np.diag([0.002, 0.002, 0.005, 1.0]), header=hdr)
    img.header.set_xyzt_units("meter")
    nib.save(img, tmp_path / "be.nii")
    back = read_image(tmp_path / "be.nii")
    assert back.array.dtype == np.int16 and back.array.dtype.isnative
    assert np.array_equal(back.array, data.T)
    assert np.allclose(back.geometry.spacing, [2.0, 2.0, 5.0])


def test_4d_files_give_their_first_volume_with_a_warning(tmp_path):
    data = np.stack([np.full((3, 4, 5), v, dtype=np.int16) for v in (7, 8, 9)], axis=-1)
    data[0, 1, 2, 0] = 42
    nib.save(nib.Nifti1Image(data, np.eye(4)), tmp_path / "t.nii.gz")
    img = read_image(tmp_path / "t.nii.gz")
    assert img.shape == (5, 4, 3)
    assert np.array_equal(img.array, data[..., 0].T)
    assert any("3 volumes" in w for w in img.metadata["warnings"])
    nib.save(nib.Nifti1Image(data[..., :1], np.eye(4)), tmp_path / "one.nii.gz")
    one = read_image(tmp_path / "one.nii.gz")
    assert one.shape == (5, 4, 3) and "warnings" not in one.metadata
    assert any("3 volumes" in w for w in open_path(tmp_path / "t.nii.gz").warnings)


def test_2d_files_become_one_slice(tmp_path):
    data = np.arange(12, dtype=np.uint8).reshape(3, 4)
    nib.save(nib.Nifti1Image(data, np.eye(4)), tmp_path / "flat.nii")
    img = read_image(tmp_path / "flat.nii")
    assert img.shape == (1, 4, 3) and np.array_equal(img.array[0], data.T)


def test_rgb_and_vector_files_are_refused(tmp_path):
    data = np.zeros((3, 4, 5, 1, 3), dtype=np.float32)
    nib.save(nib.Nifti1Image(data, np.eye(4)), tmp_path / "vec.nii.gz")
    with pytest.raises(UnsupportedFormatError, match="vec.nii.gz"):
        read_image(tmp_path / "vec.nii.gz")


def test_bad_truncated_and_foreign_files_are_input_errors(tmp_path):
    write_image(Image(np.random.default_rng(0).normal(size=(20, 30, 40)).astype(np.float32)),
                tmp_path / "good.nii.gz")
    raw = (tmp_path / "good.nii.gz").read_bytes()
    (tmp_path / "cut.nii.gz").write_bytes(raw[: len(raw) // 2])
    (tmp_path / "junk.nii.gz").write_bytes(b"this is not a NIfTI file at all" * 20)
    (tmp_path / "junk.nii").write_bytes(b"\x00\x01" * 300)
    (tmp_path / "tiny.nii").write_bytes(b"abc")
    plain = gzip.decompress(raw)
    (tmp_path / "short.nii").write_bytes(plain[: 352 + 100])  # header intact, data missing
    for name in ["cut.nii.gz", "junk.nii.gz", "junk.nii", "tiny.nii", "short.nii", "absent.nii.gz"]:
        with pytest.raises(InputError) as err:
            read_image(tmp_path / name)
        assert name in str(err.value)
        assert err.value.path == tmp_path / name
    with pytest.raises(InputError, match="cut.nii.gz"):
        open_path(tmp_path / "cut.nii.gz")


def test_writes_are_atomic_and_keep_the_gzip_suffix(tmp_path, monkeypatch):
    path = tmp_path / "x.nii.gz"
    write_image(Image(np.ones((2, 3, 4), np.int16)), path)
    assert path.read_bytes()[:2] == b"\x1f\x8b"  # gzip: the temporary name kept .nii.gz
    write_image(Image(np.ones((2, 3, 4), np.int16)), tmp_path / "x.nii")
    assert (tmp_path / "x.nii").read_bytes()[344:348] == b"n+1\x00"
    before = path.read_bytes()

    def boom(img, filename):
        with open(filename, "wb") as fh:
            fh.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(nib, "save", boom)
    with pytest.raises(InputError, match="disk full"):
        write_image(Image(np.zeros((2, 3, 4), np.int16)), path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.nii", "x.nii.gz"]


def test_bool_and_int64_arrays_are_written_compactly(tmp_path):
    write_image(Image(np.eye(4, dtype=bool)[None]), tmp_path / "b.nii.gz")
    assert nib.load(tmp_path / "b.nii.gz").get_data_dtype() == np.uint8
    assert np.array_equal(read_image(tmp_path / "b.nii.gz").array, np.eye(4, dtype=np.uint8)[None])
    big = np.arange(60, dtype=np.int64).reshape(3, 4, 5) * 100000
    write_image(Image(big), tmp_path / "i.nii.gz")
    assert nib.load(tmp_path / "i.nii.gz").get_data_dtype() == np.int32
    assert np.array_equal(read_image(tmp_path / "i.nii.gz").array, big)
    with pytest.raises(InputError, match="must end in"):
        write_image(Image(big), tmp_path / "i.nrrd")


def test_open_path_dispatches_nifti(tmp_path):
    write_image(Image(np.ones((2, 3, 4), np.int16), GEOMETRIES["axial"], name="T2"), tmp_path / "v.nii.gz")
    st = open_path(tmp_path / "v.nii.gz")
    assert st.images[0].geometry.isclose(GEOMETRIES["axial"], 1e-5)
