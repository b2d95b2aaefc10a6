"""Hostile and broken files found by fuzzing: each ends in a typed error (or a valid object)
quickly and without allocating what its header claims; folders with entries that cannot be
opened load the rest with a warning; the CLI turns a decoder panic into exit code 2."""
from __future__ import annotations

import contextlib
import gzip
import json
import math
import os
import shutil
import signal
import struct
import time
import tracemalloc
from pathlib import Path

import nibabel as nib
import numpy as np
import pydicom
import pytest
from pydicom.uid import RLELossless

from intus.engine.errors import InputError
from intus.engine.geometry import Geometry
from intus.engine.image import Image
from intus.engine.io import dicom, open_path
from intus.engine.io.dicom_write import write_multiframe, write_series
from intus.engine.io.labels import read_labels_any, write_nrrd
from intus.engine.io.limits import ENV_MAX_IMAGE_BYTES, max_image_bytes
from intus.engine.io.mesh import read_mesh
from intus.engine.io.nifti import read_image, write_image
from intus.engine.labels import LabelMap, LabelTable
from intus.engine.study import Study

PYDICOM_FILES = Path(pydicom.__file__).parent / "data" / "test_files"
SMALL_PEAK = 64 << 20  # bytes: what reading any of these tiny files may allocate


class _Hang(BaseException):
    pass


@contextlib.contextmanager
def bounded(seconds: float = 20.0, peak: int = SMALL_PEAK):
    """Fail on a hang (alarm) or a traced peak allocation over ``peak`` bytes."""
    def alarm(signum, frame):
        raise _Hang(f"still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    tracemalloc.start()
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
        got = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    assert got < peak, f"peak traced allocation {got / 1e6:.0f} MB"


def _edit(path: Path, **attrs) -> None:
    ds = pydicom.dcmread(path)
    for k, v in attrs.items():
        setattr(ds, k, v)
    ds.save_as(path)


def _vol(shape=(4, 12, 10), seed=0) -> np.ndarray:
    return np.random.default_rng(seed).integers(-100, 900, size=shape).astype(np.int16)


# -- DICOM ---------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["plain", "enhanced", "rle"])
def test_a_billion_frames_fails_fast_without_growing_memory(tmp_path, kind):
    img = Image(_vol(), Geometry(spacing=(1, 1, 2)))
    if kind == "rle":
        path = write_series(img, tmp_path, transfer_syntax=RLELossless)[0]
    else:
        path = write_multiframe(img, tmp_path / "mf.dcm", enhanced=kind == "enhanced")
    _edit(path, NumberOfFrames="1000000000")
    assert path.stat().st_size < 20_000
    t0 = time.perf_counter()
    with bounded(), pytest.raises(InputError, match="NumberOfFrames 1000000000"):
        dicom.load(dicom.scan(path))
    assert time.perf_counter() - t0 < 10


def test_compressed_dicom_claiming_gigapixels_is_refused_before_decoding(tmp_path):
    path = write_series(Image(_vol((1, 12, 10))), tmp_path, transfer_syntax=RLELossless)[0]
    _edit(path, Rows=65535, Columns=65535, NumberOfFrames="10")
    with bounded(), pytest.raises(InputError, match=ENV_MAX_IMAGE_BYTES) as err:
        open_path(path)
    assert "10 frame(s) of 65535x65535" in str(err.value)


def test_memory_cap_is_configurable(tmp_path, monkeypatch):
    paths = write_series(Image(_vol()), tmp_path)
    monkeypatch.setenv(ENV_MAX_IMAGE_BYTES, "0.5k")  # the series holds 960 bytes
    assert max_image_bytes() == 512
    with pytest.raises(InputError, match="more than the 512 bytes"):
        dicom.load(dicom.scan(tmp_path))
    monkeypatch.setenv(ENV_MAX_IMAGE_BYTES, "64M")
    assert max_image_bytes() == 64 << 20
    assert dicom.load(dicom.scan(paths[0].parent)).shape == (4, 12, 10)
    monkeypatch.delenv(ENV_MAX_IMAGE_BYTES)
    assert 0 < max_image_bytes() <= 8 << 30


def test_huge_rescale_intercept_is_a_typed_error(tmp_path):
    paths = write_series(Image(_vol()), tmp_path)
    for p in paths:
        _edit(p, RescaleIntercept="1e308", RescaleSlope="1e10")
    with pytest.raises(InputError, match="RescaleSlope .* RescaleIntercept .* corrupt"):
        dicom.load(dicom.scan(tmp_path))


def test_bits_allocated_255_is_a_typed_error(tmp_path):
    path = write_series(Image(_vol((1, 12, 10))), tmp_path)[0]
    _edit(path, BitsAllocated=255)
    with pytest.raises(InputError, match="unsupported BitsAllocated 255"):
        open_path(path)


def test_unknown_vr_in_the_file_meta_is_read_or_refused_cleanly(tmp_path):
    path = write_series(Image(_vol((1, 12, 10))), tmp_path)[0]
    data = bytearray(path.read_bytes())
    i = data.find(struct.pack("<HH", 0x0002, 0x0002))  # MediaStorageSOPClassUID
    data[i + 4:i + 6] = b"ZZ"
    path.write_bytes(bytes(data))
    try:
        img = open_path(path).images[0]
    except InputError as e:
        assert str(path) in str(e)
    else:
        np.testing.assert_array_equal(img.array, _vol((1, 12, 10)))


def _rle_panic_file(tmp_path: Path) -> Path:
    """pydicom's rtdose_rle.dcm with one byte of RLE data changed: pylibjpeg-rle's Rust
    decoder panics (index out of bounds) on it."""
    data = bytearray((PYDICOM_FILES / "rtdose_rle.dcm").read_bytes())
    data[2200] = 164
    path = tmp_path / "rtdose_rle_bad.dcm"
    path.write_bytes(bytes(data))
    return path


def test_rle_decoder_panic_is_a_typed_error(tmp_path):
    path = _rle_panic_file(tmp_path)
    with pytest.raises(InputError, match="decoder failed") as err:
        open_path(path)
    assert "PanicException" in str(err.value) and str(path) in str(err.value)


def test_cli_reports_a_decoder_panic_with_exit_code_2(tmp_path, capsys):
    from intus.app.cli import main

    path = _rle_panic_file(tmp_path)
    assert main(["info", str(path)]) == 2
    err = capsys.readouterr().err
    assert "intus info: error:" in err and "decoder failed" in err
    assert "Traceback" not in err


# -- NIfTI ---------------------------------------------------------------------------------
def _nifti_bytes(header, data: bytes = b"\x00" * 16) -> bytes:
    buf = header.binaryblock + b"\x00" * 4
    return buf + data


@pytest.mark.parametrize("version", [1, 2])
@pytest.mark.parametrize("gz", [False, True])
def test_nifti_claiming_huge_dimensions_is_refused_before_allocating(tmp_path, version, gz):
    hdr = nib.Nifti2Header() if version == 2 else nib.Nifti1Header()
    n = 100_000 if version == 2 else 32767
    hdr.set_data_shape((n, n))
    hdr.set_data_dtype(np.int16)
    hdr["vox_offset"] = 544 if version == 2 else 352
    raw = _nifti_bytes(hdr)
    assert len(raw) == (560 if version == 2 else 368)
    path = tmp_path / ("big.nii.gz" if gz else "big.nii")
    path.write_bytes(gzip.compress(raw) if gz else raw)
    with bounded(), pytest.raises(InputError, match="truncated|compressed file can hold|allows"):
        read_image(path)


def _written_nifti(tmp_path: Path, name: str = "img.nii") -> tuple[Path, bytearray]:
    path = tmp_path / name
    write_image(Image(_vol(), Geometry(spacing=(1, 1, 2))), path)
    return path, bytearray(path.read_bytes())


@pytest.mark.parametrize("corrupt", ["truncate", "entity", "tag"])
def test_corrupt_cifti_extension_is_a_typed_error(tmp_path, corrupt):
    raw = bytearray((Path(nib.__file__).parent / "tests" / "data" / "row_major.dconn.nii").read_bytes())
    i, j = raw.find(b"<CIFTI"), raw.find(b"</CIFTI>")
    assert 0 < i < j
    if corrupt == "truncate":  # the XML stops half way (ExpatError)
        mid = (i + j) // 2
        raw[mid:j + 8] = b" " * (j + 8 - mid)
    elif corrupt == "entity":
        raw[i + 10:i + 22] = b"&undefined; "
    else:  # well-formed XML that is not CIFTI (Cifti2HeaderError)
        raw[i:i + 6] = b"<Bogus"
        k = raw.find(b"</CIFTI>")
        raw[k:k + 8] = b"</Bogus>"
    path = tmp_path / "bad.dconn.nii"
    path.write_bytes(bytes(raw))
    with bounded(), pytest.raises(InputError) as err:
        read_image(path)
    assert str(path) in str(err.value)


def test_extension_with_a_huge_size_does_not_allocate_it(tmp_path):
    path, raw = _written_nifti(tmp_path, "img.nii.gz")
    raw = bytearray(gzip.decompress(bytes(raw)))
    struct.pack_into("<i", raw, 352, 1 << 30)  # first extension claims 1 GB
    path.write_bytes(gzip.compress(bytes(raw)))
    with bounded(), pytest.raises(InputError, match="extension .* invalid size"):
        read_image(path)


@pytest.mark.parametrize("value", [math.inf, math.nan, -352.0])
def test_invalid_vox_offset_is_a_typed_error(tmp_path, value):
    path, raw = _written_nifti(tmp_path)
    struct.pack_into("<f", raw, 108, value)
    path.write_bytes(bytes(raw))
    with bounded(), pytest.raises(InputError, match="vox_offset"):
        read_image(path)


def test_huge_scl_slope_gives_exact_float_values_or_a_typed_error(tmp_path):
    path, raw = _written_nifti(tmp_path)
    struct.pack_into("<ff", raw, 112, 1e30, 0.0)  # scl_slope, scl_inter
    path.write_bytes(bytes(raw))
    img = read_image(path)
    np.testing.assert_allclose(img.array, _vol().astype(np.float64) * np.float32(1e30), rtol=1e-6)
    struct.pack_into("<ff", raw, 112, 3e38, 0.0)
    struct.pack_into("<h", raw, 70, 64)  # float64 data
    struct.pack_into("<h", raw, 72, 64)
    vox = int(struct.unpack_from("<f", raw, 108)[0])
    raw[vox:] = np.full(_vol().size, 1e300).tobytes()  # 1e300 * 3e38 is beyond float64
    path.write_bytes(bytes(raw))
    with pytest.raises(InputError, match="scl_slope .* corrupt"):
        read_image(path)


def test_unknown_xyzt_units_reads_with_a_warning(tmp_path):
    path, raw = _written_nifti(tmp_path)
    raw[123] = 0x07  # spatial bits 7: no such unit
    path.write_bytes(bytes(raw))
    img = read_image(path)
    assert img.shape == (4, 12, 10)
    assert any("unknown spatial unit code" in w for w in img.metadata["warnings"])


# -- other readers -------------------------------------------------------------------------
def test_nrrd_with_a_detached_device_or_huge_sizes_is_refused(tmp_path):
    lab = LabelMap(np.zeros((4, 12, 10), np.uint8), Geometry(), LabelTable.default_for([]), name="x")
    path = tmp_path / "x.nrrd"
    write_nrrd(lab, path)
    text = path.read_bytes()
    end = text.find(b"\n\n")
    head = text[:end].decode()
    for bad, match in ((head.replace("encoding: gzip", "encoding: raw") + "\ndata file: /dev/zero", "cannot open"),
                       (head.replace("sizes: 10 12 4", "sizes: 100000 100000 100000"), "allows|hold")):
        path.write_bytes(bad.encode() + text[end:])
        with bounded(), pytest.raises(InputError, match=match):
            read_labels_any(path)


def test_ply_header_that_crashed_vtk_is_a_typed_error(tmp_path):
    path = tmp_path / "bad.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty double x\nproperty double y\n"
                    "property double z\nelement face 1\nproperty list uchar int vertex_indices\n"
                    "end_header\n3 0 2 1\n")
    with pytest.raises(InputError, match="file holds no mesh vertices|out of range"):
        read_mesh(path)
    path.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty double x\nproperty double y\n"
                    "property double z\nelement face 1\nproperty list uchar int uint8 float vertex_indices\n"
                    "end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    with pytest.raises(InputError, match="malformed"):
        read_mesh(path)
    path.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty double x\nproperty double y\n"
                    "property double z\nelement face 1\nproperty list uchar int vertex_indices\n"
                    "end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n")
    with pytest.raises(InputError, match="out of range"):
        read_mesh(path)


def test_study_manifest_cannot_point_outside_its_folder_or_be_malformed(tmp_path):
    img = Image(_vol(), Geometry(spacing=(1, 1, 2)), name="t1")
    Study(name="s", images=[img]).save(tmp_path / "s")
    shutil.copy(tmp_path / "s" / "images" / "t1.nii.gz", tmp_path / "outside.nii.gz")
    manifest = tmp_path / "s" / "study.json"
    good = json.loads(manifest.read_text())
    for items, match in (({"images": [{"name": "x", "path": "../outside.nii.gz"}]}, "outside the study"),
                         ({"images": [{"name": "x", "path": "/etc/passwd"}]}, "outside the study"),
                         ({"images": [{"name": "x"}]}, "no 'path' file"),
                         ({"images": {"a": 1}}, "must be a list"),
                         ([], "'items' must be an object")):
        manifest.write_text(json.dumps({**good, "items": items}))
        with pytest.raises(InputError, match=match) as err:
            Study.load(tmp_path / "s")
        assert str(manifest) in str(err.value)
    manifest.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(InputError, match="study"):
        Study.load(tmp_path / "s")


# -- folders with entries that cannot be opened -------------------------------------------------
def test_folder_with_dangling_link_fifo_and_link_loop_loads_the_rest(tmp_path):
    vol = _vol()
    write_series(Image(vol, Geometry(spacing=(1, 1, 2))), tmp_path)
    (tmp_path / "gone.dcm").symlink_to(tmp_path / "does-not-exist.dcm")
    os.mkfifo(tmp_path / "pipe.dcm")
    (tmp_path / "loop.dcm").symlink_to(tmp_path / "loop.dcm")
    unreadable = []
    if os.geteuid() != 0:  # root reads any file: permission bits cannot make one unreadable
        extra = tmp_path / "locked.dcm"
        shutil.copy(next(tmp_path.glob("S001_0001.dcm")), extra)
        extra.chmod(0)
        unreadable.append("locked.dcm")
    with bounded():
        st = open_path(tmp_path)
    np.testing.assert_array_equal(st.images[0].array, vol)
    warning = next(w for w in st.warnings if "cannot be read" in w)
    assert "gone.dcm (dangling link)" in warning and "pipe.dcm (FIFO (named pipe))" in warning
    assert "loop.dcm" in warning and all(n in warning for n in unreadable)


def test_a_fifo_is_never_opened_by_any_reader(tmp_path):
    for name in ("x.dcm", "x.nii", "x.nii.gz", "x.nrrd", "x.seg.nrrd", "x.ply", "x.stl", "x.obj"):
        fifo = tmp_path / name
        os.mkfifo(fifo)
        with bounded(5.0), pytest.raises(InputError, match="FIFO"):
            read_labels_any(fifo) if name.endswith(".nrrd") else open_path(fifo)
    os.mkfifo(tmp_path / "seg.dcm")
    with bounded(5.0), pytest.raises(InputError, match="FIFO"):
        read_labels_any(tmp_path / "seg.dcm")
