import numpy as np
import pytest
import tifffile
from PIL import Image as PILImage

from intus.engine.dxa import CORONAL_DIRECTION, DxaScan, coronal_geometry
from intus.engine.errors import InputError
from intus.engine.image import Image
from intus.engine.io import open_path
from intus.engine.io.raster import read_dxa_images, read_raster, write_png


def _gradient(dtype, shape=(30, 20), scale=1) -> np.ndarray:
    r, c = np.mgrid[0:shape[0], 0:shape[1]]
    return ((r * shape[1] + c) * scale).astype(dtype)


def test_8_bit_png_gray_with_coronal_geometry(tmp_path):
    a = _gradient(np.uint8, scale=0.4)
    PILImage.fromarray(a).save(tmp_path / "g8.png")
    img = read_raster(tmp_path / "g8.png", (1.5, 0.75))
    assert img.shape == (1, 30, 20) and img.array.dtype == np.uint8
    assert np.array_equal(img.array[0], a)
    g = img.geometry
    assert np.allclose(g.direction, CORONAL_DIRECTION)
    assert np.allclose(g.spacing, [0.75, 1.5, 1.0])  # (column, row, normal)
    # a row step goes inferior, a column step to the patient's left
    assert np.allclose(g.index_to_world((0, 1, 0)), [0, 0, -1.5])
    assert np.allclose(g.index_to_world((1, 0, 0)), [0.75, 0, 0])
    assert g.isclose(coronal_geometry((1.5, 0.75)))
    assert "warnings" not in img.metadata


def test_16_bit_png_and_tiff_keep_16_bits(tmp_path):
    a = _gradient(np.uint16, scale=97)
    assert a.max() > 255
    PILImage.fromarray(a).save(tmp_path / "g16.png")
    tifffile.imwrite(tmp_path / "g16.tif", a)
    for name in ("g16.png", "g16.tif"):
        img = read_raster(tmp_path / name, (2.0, 2.0))
        assert img.array.dtype == np.uint16, name
        assert np.array_equal(img.array[0], a), name


def test_float_and_32_bit_tiffs_are_kept(tmp_path):
    f = np.random.default_rng(0).normal(1.0, 0.3, (12, 9)).astype(np.float32)
    tifffile.imwrite(tmp_path / "f.tiff", f)
    img = read_raster(tmp_path / "f.tiff", (1.0, 1.0))
    assert img.array.dtype == np.float32 and np.array_equal(img.array[0], f)


def test_rgb_becomes_luminance_with_a_note(tmp_path):
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (10, 14, 3), dtype=np.uint8)
    expected = rgb[..., 0] * 0.299 + rgb[..., 1] * 0.587 + rgb[..., 2] * 0.114
    PILImage.fromarray(rgb).save(tmp_path / "c.png")
    tifffile.imwrite(tmp_path / "c.tif", rgb, photometric="rgb")
    for name in ("c.png", "c.tif"):
        img = read_raster(tmp_path / name, (1.0, 1.0))
        assert img.array.dtype == np.float32
        assert np.allclose(img.array[0], expected, atol=1e-3)
        assert any("luminance" in w for w in img.metadata["warnings"])
    rgba = np.concatenate([rgb, np.full((10, 14, 1), 255, np.uint8)], axis=-1)
    PILImage.fromarray(rgba).save(tmp_path / "ca.png")
    img = read_raster(tmp_path / "ca.png", (1.0, 1.0))
    assert np.allclose(img.array[0], expected, atol=1e-3)
    assert any("alpha" in w for w in img.metadata["warnings"])


def test_gray_stored_as_rgb_stays_exact(tmp_path):
    g = _gradient(np.uint8, (8, 9), scale=3)
    PILImage.fromarray(np.stack([g, g, g], axis=-1)).save(tmp_path / "grey_rgb.png")
    img = read_raster(tmp_path / "grey_rgb.png", (1.0, 1.0))
    assert img.array.dtype == np.uint8 and np.array_equal(img.array[0], g)


def test_multi_page_tiff_reads_the_first_page(tmp_path):
    pages = np.stack([_gradient(np.uint16, (6, 7)), _gradient(np.uint16, (6, 7)) + 1000])
    tifffile.imwrite(tmp_path / "two.tif", pages)
    img = read_raster(tmp_path / "two.tif", (1.0, 1.0))
    assert np.array_equal(img.array[0], pages[0])
    assert any("first" in w for w in img.metadata["warnings"])


def test_bad_files_and_spacings_are_input_errors(tmp_path):
    a = _gradient(np.uint16, (200, 150), scale=2)
    PILImage.fromarray(a).save(tmp_path / "ok.png")
    raw = (tmp_path / "ok.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(raw[: len(raw) // 2])
    (tmp_path / "junk.png").write_bytes(b"not an image" * 50)
    (tmp_path / "junk.tif").write_bytes(b"II*\x00" + b"\xff" * 40)
    (tmp_path / "text.tiff").write_bytes(b"hello")
    for name in ("cut.png", "junk.png", "junk.tif", "text.tiff", "missing.png"):
        with pytest.raises(InputError) as err:
            read_raster(tmp_path / name, (1.0, 1.0))
        assert name in str(err.value) and err.value.path == tmp_path / name
    for bad in [(0, 1), (-1, 1), (float("nan"), 1), (1,), "ab"]:
        with pytest.raises(InputError, match="spacing"):
            read_raster(tmp_path / "ok.png", bad)
    with pytest.raises(InputError, match="spacing"):
        open_path(tmp_path / "ok.png")


def test_open_path_reads_a_png_with_a_spacing(tmp_path):
    a = _gradient(np.uint8, (5, 6))
    PILImage.fromarray(a).save(tmp_path / "x.png")
    st = open_path(tmp_path / "x.png", spacing=(2.0, 3.0))
    assert np.array_equal(st.images[0].array[0], a)
    assert np.allclose(st.images[0].geometry.spacing, [3.0, 2.0, 1.0])


def test_dxa_pair_from_two_files(tmp_path):
    rng = np.random.default_rng(2)
    soft = rng.integers(0, 4000, (40, 25), dtype=np.uint16)
    bone = rng.integers(0, 4000, (40, 25), dtype=np.uint16)
    tifffile.imwrite(tmp_path / "soft.tif", soft)
    PILImage.fromarray(bone).save(tmp_path / "bone.png")
    scan = read_dxa_images(tmp_path / "soft.tif", tmp_path / "bone.png", (2.4, 1.2), sex="female",
                           height_m=1.64, weight_kg=61.5)
    assert isinstance(scan, DxaScan)
    assert np.array_equal(scan.soft.array[0], soft) and np.array_equal(scan.bone.array[0], bone)
    assert scan.pixel_spacing_mm == (2.4, 1.2)
    assert scan.sex == "F" and scan.height_m == 1.64 and scan.weight_kg == 61.5
    assert scan.soft.name == "DXA soft tissue" and scan.bone.name == "DXA bone"
    assert scan.geometry.isclose(scan.bone.geometry)
    assert read_dxa_images(tmp_path / "soft.tif", tmp_path / "bone.png", (1, 1), sex="M").sex == "M"


def test_dxa_pair_errors(tmp_path):
    tifffile.imwrite(tmp_path / "a.tif", np.zeros((10, 12), np.uint16))
    tifffile.imwrite(tmp_path / "b.tif", np.zeros((10, 13), np.uint16))
    with pytest.raises(InputError, match="b.tif"):
        read_dxa_images(tmp_path / "a.tif", tmp_path / "b.tif", (1, 1))
    with pytest.raises(InputError, match="metres"):
        read_dxa_images(tmp_path / "a.tif", tmp_path / "a.tif", (1, 1), height_m=170)
    with pytest.raises(InputError, match="kg"):
        read_dxa_images(tmp_path / "a.tif", tmp_path / "a.tif", (1, 1), weight_kg=-3)
    with pytest.raises(InputError, match="sex"):
        read_dxa_images(tmp_path / "a.tif", tmp_path / "a.tif", (1, 1), sex="X")


def test_write_png_16_bit_exact_for_integers(tmp_path):
    a = _gradient(np.uint16, (33, 17), scale=111)
    img = Image(a[None], coronal_geometry((1.0, 2.0)), name="bone")
    write_png(img, tmp_path / "out.png")
    with PILImage.open(tmp_path / "out.png") as im:
        assert im.mode == "I;16"
        assert np.array_equal(np.array(im), a)
    back = read_raster(tmp_path / "out.png", (1.0, 2.0))
    assert back.array.dtype == np.uint16 and np.array_equal(back.array, img.array)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.png"]  # no temporary left


def test_write_png_rescales_floats_and_reads_them_back(tmp_path):
    f = np.random.default_rng(3).normal(0.5, 0.4, (1, 21, 13)).astype(np.float32)
    write_png(Image(f, coronal_geometry((1.0, 1.0))), tmp_path / "f.png")
    with PILImage.open(tmp_path / "f.png") as im:
        stored = np.array(im)
    assert stored.min() == 0 and stored.max() == 65535
    back = read_raster(tmp_path / "f.png", (1.0, 1.0))
    step = (f.max() - f.min()) / 65535
    assert np.abs(back.array - f).max() <= step * 0.51 + 1e-6
    with pytest.raises(InputError, match="2-D"):
        write_png(Image(np.zeros((3, 4, 5))), tmp_path / "vol.png")
