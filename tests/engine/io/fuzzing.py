"""Seeded mutation fuzzing of every Intus reader.

Shared by ``tests/engine/io/test_fuzz.py`` (a fixed, small corpus in the suite) and
``benchmarks/fuzz.py`` (long runs); loaded by file path (test folders are not packages).

* :func:`build_seeds` writes small valid files with Intus's own writers (a DICOM series, an
  enhanced multi-frame file, an RLE series, a DXA pair, NIfTI-1 / NIfTI-2 images and label
  maps, NRRD and ``.seg.nrrd`` label maps, a DICOM-SEG, PLY / OBJ / STL meshes, a study
  folder) and adds small files of pydicom's and nibabel's test data when installed.
* :func:`make_cases` derives ``n`` seeded mutations per family: truncation, byte flips,
  inserted / deleted chunks, header fields set to 0 / negative / huge / NaN / inf (NIfTI-1
  and -2 binary fields, DICOM elements, NRRD and PLY header lines, STL counts, study-manifest
  values), NIfTI extension and CIFTI XML corruption.
* :func:`run_case` runs the family's reader in this process under a wall-time cap (SIGALRM)
  and records the outcome: ``ok`` (a valid object), ``typed`` (an :class:`IntusError`),
  ``crash`` (anything else), ``slow`` (over the cap) or ``memory`` (peak traced allocation
  over the bound).
"""
from __future__ import annotations

import copy
import gzip
import io
import json
import os
import random
import shutil
import signal
import struct
import time
import tracemalloc
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

FAMILIES = ("dicom", "nifti", "nrrd", "seg", "mesh", "study")


@dataclass
class Seed:
    """A valid input: ``files`` (relative name -> bytes) written into one case folder; the
    reader opens ``target`` (a file name, or ``"."`` for the folder); ``mutable`` names
    the files mutations may touch."""

    family: str
    name: str
    files: dict[str, bytes]
    target: str
    mutable: tuple[str, ...]
    reader: str = ""


@dataclass
class Case:
    family: str
    name: str
    seed: Seed
    files: dict[str, bytes]


@dataclass
class Outcome:
    case: str
    family: str
    outcome: str
    seconds: float
    peak_bytes: int
    error: str = ""


class CaseTimeout(BaseException):
    """Raised by the alarm in a case over its wall-time cap."""


# -- seeds ----------------------------------------------------------------------------------
def _read_tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def build_seeds(folder: Path, *, external: bool = True) -> dict[str, list[Seed]]:
    """Small valid files of every family, written under ``folder``; ``external`` adds
    small files of pydicom's and nibabel's test data."""
    import nibabel as nib
    from pydicom.uid import RLELossless

    from intus.engine.dxa import DxaScan, coronal_geometry
    from intus.engine.geometry import Geometry
    from intus.engine.image import Image
    from intus.engine.io.dicom_write import write_dxa, write_multiframe, write_series
    from intus.engine.io.labels import write_dicom_seg, write_nrrd
    from intus.engine.io.mesh import write_mesh
    from intus.engine.io.nifti import write_image, write_labels
    from intus.engine.labels import LabelMap, LabelTable
    from intus.engine.mesh import Mesh
    from intus.engine.study import Study

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    g = Geometry(origin=(-10.0, 5.0, 20.0), spacing=(0.8, 0.9, 2.5))
    vol = rng.integers(-200, 900, size=(4, 12, 10)).astype(np.int16)
    img = Image(vol, g, name="t1", modality="MR")
    lab_arr = np.zeros((4, 12, 10), np.uint8)
    lab_arr[1:3, 3:9, 2:8] = 1
    lab_arr[2, 5:7, 4:6] = 2
    labels = LabelMap(lab_arr, g, LabelTable.default_for([1, 2]), name="seg")
    tetra = Mesh(np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], float),
                 np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]), name="tetra")
    seeds: dict[str, list[Seed]] = {f: [] for f in FAMILIES}

    # DICOM
    series = folder / "series"
    paths = write_series(img, series, description="fuzz T1")
    series_files = _read_tree(series)
    seeds["dicom"].append(Seed("dicom", "series", series_files, ".", tuple(series_files)))
    one = paths[1].name
    seeds["dicom"].append(Seed("dicom", "slice", {one: series_files[one]}, one, (one,)))
    mf = write_multiframe(img, folder / "mf" / "enhanced.dcm")
    seeds["dicom"].append(Seed("dicom", "enhanced", {"e.dcm": mf.read_bytes()}, "e.dcm", ("e.dcm",)))
    mf2 = write_multiframe(img, folder / "mf" / "plain.dcm", enhanced=False)
    seeds["dicom"].append(Seed("dicom", "multiframe", {"m.dcm": mf2.read_bytes()}, "m.dcm", ("m.dcm",)))
    rle = write_series(Image(vol[:2], g), folder / "rle", transfer_syntax=RLELossless)
    seeds["dicom"].append(Seed("dicom", "rle", {"r.dcm": rle[0].read_bytes()}, "r.dcm", ("r.dcm",)))
    dgeom = coronal_geometry((1.2, 1.1))
    soft = Image(rng.integers(0, 3000, size=(1, 16, 12)).astype(np.uint16), dgeom, name="soft")
    bone = Image(rng.integers(0, 1500, size=(1, 16, 12)).astype(np.uint16), dgeom, name="bone")
    dxa = DxaScan(soft, bone, sex="F", height_m=1.65, weight_kg=60.0)
    dxa_files = write_dxa(dxa, folder / "dxa")
    seeds["dicom"].append(Seed("dicom", "dxa", _read_tree(folder / "dxa"), ".",
                               tuple(p.name for p in dxa_files)))
    two = write_dxa(dxa, folder / "dxa2", two_frame=True)[0]
    seeds["dicom"].append(Seed("dicom", "dxa2frame", {"d.dcm": two.read_bytes()}, "d.dcm", ("d.dcm",)))

    # NIfTI (1 and 2, plain and gzip), label maps, CIFTI
    nii = folder / "nifti"
    nii.mkdir(exist_ok=True)
    write_image(img, nii / "img.nii")
    write_image(img, nii / "img.nii.gz")
    write_labels(labels, nii / "lab.nii.gz")
    n2 = nib.Nifti2Image(vol.T.astype(np.float32), np.diag([-0.8, -0.9, 2.5, 1.0]))
    n2.header.set_xyzt_units("mm", "sec")
    nib.save(n2, str(nii / "n2.nii"))
    for name, reader in (("img.nii", "image"), ("img.nii.gz", "image"), ("lab.nii.gz", "labels"),
                         ("n2.nii", "image")):
        seeds["nifti"].append(Seed("nifti", name, {name: (nii / name).read_bytes()}, name, (name,),
                                   reader=reader))

    # NRRD, .seg.nrrd, DICOM-SEG
    write_nrrd(labels, folder / "lab.nrrd")
    write_nrrd(labels, folder / "lab.seg.nrrd")
    for name in ("lab.nrrd", "lab.seg.nrrd"):
        seeds["nrrd"].append(Seed("nrrd", name, {name: (folder / name).read_bytes()}, name, (name,)))
    seg = write_dicom_seg(labels, folder / "seg.dcm", paths)
    seeds["seg"].append(Seed("seg", "seg", {"seg.dcm": seg.read_bytes()}, "seg.dcm", ("seg.dcm",)))

    # meshes
    for name, binary in (("m.ply", True), ("a.ply", False), ("m.obj", False), ("m.stl", True),
                         ("a.stl", False)):
        write_mesh(tetra, folder / name, binary=binary)
        seeds["mesh"].append(Seed("mesh", name, {name: (folder / name).read_bytes()}, name, (name,)))

    # study
    st = Study(name="fuzz", images=[img], labels=[labels], meshes=[tetra])
    st.save(folder / "study")
    tree = _read_tree(folder / "study")
    seeds["study"].append(Seed("study", "study", tree, ".", ("study.json",)))
    seeds["study"].append(Seed("study", "study-items", tree, ".",
                               tuple(k for k in tree if k != "study.json")))

    if external:
        _external_seeds(seeds)
    return seeds


def _external_seeds(seeds: dict[str, list[Seed]], max_bytes: int = 40_000) -> None:
    """Small files of pydicom's and nibabel's test data (when installed)."""
    try:
        import importlib.util

        import pydicom

        bases = [Path(pydicom.__file__).parent / "data" / "test_files"]
        spec = importlib.util.find_spec("data_store")  # pydicom-data, a dev dependency
        if spec is not None and spec.origin:
            bases.append(Path(spec.origin).parent / "data")
        files = [p for base in bases if base.is_dir() for p in base.iterdir()
                 if p.is_file() and (p.suffix.lower() == ".dcm" or base.name == "data")]
        for p in sorted(files):
            if p.stat().st_size <= max_bytes:
                seeds["dicom"].append(Seed("dicom", f"pydicom:{p.name}", {p.name: p.read_bytes()},
                                           p.name, (p.name,)))
    except ImportError:
        pass
    try:
        import nibabel

        base = Path(nibabel.__file__).parent / "tests" / "data"
        for p in sorted(base.glob("*.nii*")):
            if p.stat().st_size <= max_bytes * 2:
                seeds["nifti"].append(Seed("nifti", f"nibabel:{p.name}", {p.name: p.read_bytes()},
                                           p.name, (p.name,), reader="image"))
    except ImportError:
        pass


# -- mutations ------------------------------------------------------------------------------
_INTS = (0, -1, 1, -32768, 32767, 65535, 2**31 - 1, -2**31, 2**40, 10**9)
_FLOATS = (0.0, -1.0, float("nan"), float("inf"), float("-inf"), 1e308, -1e308, 3e38, 1e-30,
           1e30)
_TEXTS = ("0", "-1", "1000000000", "1e308", "-1e308", "nan", "inf", "65535", "255", "", "abc",
          "1\\2\\3\\4\\5\\6\\7", "1e-30", "-0", "99999999999999999999")


def _truncate(b: bytes, r: random.Random) -> bytes:
    return b[: r.randrange(len(b))] if b else b


def _flip(b: bytes, r: random.Random) -> bytes:
    if not b:
        return b
    a = bytearray(b)
    for _ in range(r.choice((1, 1, 2, 4, 8, 32))):
        i = r.randrange(len(a))
        a[i] = r.randrange(256)
    return bytes(a)


def _chunk(b: bytes, r: random.Random) -> bytes:
    if not b:
        return b
    i = r.randrange(len(b))
    n = r.choice((1, 4, 16, 256))
    if r.random() < 0.5:
        return b[:i] + b[i + n:]
    return b[:i] + bytes(r.randrange(256) for _ in range(n)) + b[i:]


def _field_value(fmt: str, r: random.Random) -> bytes:
    if fmt in "fd":
        v = r.choice(_FLOATS)
        return struct.pack("<" + fmt, v if fmt == "d" or abs(v) < 3.4e38 or not np.isfinite(v) else 3e38)
    lo, hi = {"b": (-128, 127), "B": (0, 255), "h": (-32768, 32767), "i": (-2**31, 2**31 - 1),
              "q": (-2**63, 2**63 - 1), "H": (0, 65535), "I": (0, 2**32 - 1)}[fmt]
    v = r.choice(_INTS)
    return struct.pack("<" + fmt, min(max(v, lo), hi))


# (offset, struct format) of NIfTI-1 / NIfTI-2 header fields worth corrupting
_NIFTI1_FIELDS = ([(40 + 2 * i, "h") for i in range(8)] + [(70, "h"), (72, "h")]
                  + [(76 + 4 * i, "f") for i in range(8)]
                  + [(108, "f"), (112, "f"), (116, "f"), (123, "B"), (252, "h"), (254, "h")]
                  + [(256 + 4 * i, "f") for i in range(6)] + [(280 + 4 * i, "f") for i in range(12)])
_NIFTI2_FIELDS = ([(12, "h"), (14, "h")] + [(16 + 8 * i, "q") for i in range(8)]
                  + [(104 + 8 * i, "d") for i in range(8)]
                  + [(168, "q"), (176, "d"), (184, "d"), (500, "i"), (344, "i"), (348, "i")]
                  + [(400 + 8 * i, "d") for i in range(12)])


def _nifti_field(b: bytes, r: random.Random) -> bytes:
    gz = b[:2] == b"\x1f\x8b"
    raw = gzip.decompress(b) if gz else b
    if len(raw) < 348:
        return _flip(b, r)
    size = struct.unpack_from("<i", raw, 0)[0]
    fields = _NIFTI2_FIELDS if size == 540 else _NIFTI1_FIELDS
    a = bytearray(raw)
    for _ in range(r.choice((1, 1, 2, 3))):
        off, fmt = r.choice(fields)
        val = _field_value(fmt, r)
        a[off:off + len(val)] = val
    out = bytes(a)
    return gzip.compress(out, 1, mtime=0) if gz else out


def _nifti_extension(b: bytes, r: random.Random) -> bytes:
    """Corrupt the header extension: size, code (CIFTI = 32), or its content (XML / JSON)."""
    gz = b[:2] == b"\x1f\x8b"
    raw = bytearray(gzip.decompress(b) if gz else b)
    if len(raw) < 352:
        return b
    hdr = 540 if struct.unpack_from("<i", raw, 0)[0] == 540 else 348
    ext = hdr + 4
    choice = r.randrange(5)
    if len(raw) < ext + 8 or raw[hdr] == 0 or choice == 0:
        # add an extension (CIFTI code 32 with broken XML or an Intus JSON one)
        content = r.choice((b"<CIFTI Version='2'><Matrix><MatrixIndicesMap",
                            b"<?xml version='1.0'?><CIFTI Version=\"2\"><Matrix></Matrix></CIFTI>",
                            b"{\"intus\": {\"affine_lps\": [1e999]}}", b"\x00" * 7, b"<a>&bad;</a>"))
        code = r.choice((32, 6, 4, -5, 10**6))
        esize = (len(content) + 8 + 15) // 16 * 16
        blob = struct.pack("<ii", esize, code) + content.ljust(esize - 8, b"\x00")
        raw[hdr:hdr + 4] = b"\x01\x00\x00\x00"
        off_field = (108, "f") if hdr == 348 else (168, "q")
        old_off = int(struct.unpack_from("<" + off_field[1], raw, off_field[0])[0])
        new_off = old_off + len(blob)
        struct.pack_into("<" + off_field[1], raw, off_field[0],
                         float(new_off) if off_field[1] == "f" else new_off)
        raw[ext:ext] = blob
    elif choice == 1:
        struct.pack_into("<i", raw, ext, r.choice((0, -16, 7, 2**31 - 1, 24, 1 << 20)))
    elif choice == 2:
        struct.pack_into("<i", raw, ext + 4, r.choice((32, 0, -1, 2**31 - 1, 6)))
    else:
        esize = struct.unpack_from("<i", raw, ext)[0]
        end = min(len(raw), ext + max(esize, 8))
        for _ in range(r.choice((1, 4, 16))):
            if end > ext + 8:
                raw[r.randrange(ext + 8, end)] = r.randrange(256)
    out = bytes(raw)
    return gzip.compress(out, 1, mtime=0) if gz else out


def _cifti_xml(b: bytes, r: random.Random) -> bytes:
    """Corrupt the XML of a CIFTI extension (truncate tags, unknown elements, bad entities)."""
    i = b.find(b"<CIFTI")
    if i < 0:
        return _nifti_extension(b, r)
    j = b.find(b"</CIFTI>", i)
    j = len(b) if j < 0 else j
    xml = bytearray(b[i:j])
    op = r.randrange(4)
    if op == 0:
        cut = r.randrange(len(xml))
        xml[cut:] = b" " * (len(xml) - cut)
    elif op == 1:
        for _ in range(r.choice((1, 4, 16))):
            xml[r.randrange(len(xml))] = r.choice(b"<>&\"'/=x\x00")
    elif op == 2:
        k = r.randrange(len(xml))
        ins = r.choice((b"<Bogus/>", b"&undefined;", b"IndexCount=\"-5\"", b"<Matrix>"))
        xml[k:k] = ins
        xml = xml[: j - i]
    else:
        xml = bytearray(xml.replace(b"Version=\"2\"", b"Version=\"9\"").replace(b"2", b"x", 1))
    return b[:i] + bytes(xml).ljust(j - i)[: j - i] + b[j:]


def _dicom_elements(b: bytes) -> list[tuple[int, int, bytes, int]]:
    """(tag offset, value offset, VR, value length) of the top-level explicit VR little-endian
    elements (file meta and data set), stopping at pixel data or at anything unexpected."""
    out = []
    if len(b) < 132 or b[128:132] != b"DICM":
        return out
    pos = 132
    long_vrs = {b"OB", b"OD", b"OF", b"OL", b"OV", b"OW", b"SQ", b"SV", b"UC", b"UN", b"UR",
                b"UT", b"UV"}
    while pos + 8 <= len(b):
        group, elem = struct.unpack_from("<HH", b, pos)
        vr = b[pos + 4:pos + 6]
        if not (vr.isalpha() and vr.isupper()):
            break
        if vr in long_vrs:
            length = struct.unpack_from("<I", b, pos + 8)[0]
            voff = pos + 12
        else:
            length = struct.unpack_from("<H", b, pos + 6)[0]
            voff = pos + 8
        out.append((pos, voff, vr, length))
        if (group, elem) == (0x7FE0, 0x0010) or length == 0xFFFFFFFF:
            break
        pos = voff + length
    return out


_DICOM_TARGETS = {
    (0x0028, 0x0010): "US", (0x0028, 0x0011): "US", (0x0028, 0x0100): "US",
    (0x0028, 0x0101): "US", (0x0028, 0x0002): "US", (0x0028, 0x0103): "US",
    (0x0028, 0x0008): "IS", (0x0028, 0x1052): "DS", (0x0028, 0x1053): "DS",
    (0x0028, 0x0030): "DS", (0x0020, 0x0032): "DS", (0x0020, 0x0037): "DS",
    (0x0018, 0x0050): "DS", (0x0018, 0x0088): "DS", (0x0028, 0x0004): "CS",
    (0x0020, 0x0013): "IS", (0x0018, 0x1164): "DS", (0x0002, 0x0010): "UI",
}


def _dicom_field(b: bytes, r: random.Random) -> bytes:
    """Set an image-describing element to 0 / negative / huge / NaN text, or corrupt a VR
    (file meta included); explicit VR little endian files only, else byte flips."""
    els = _dicom_elements(b)
    if not els:
        return _flip(b, r)
    if r.random() < 0.15:  # an unknown VR, often in the file meta
        pos, _, _, _ = r.choice(els[: max(3, len(els) // 4)])
        return b[:pos + 4] + r.choice((b"ZZ", b"XX", b"QQ", b"un")) + b[pos + 6:]
    cands = [e for e in els if struct.unpack_from("<HH", b, e[0]) in _DICOM_TARGETS]
    if not cands:
        return _flip(b, r)
    pos, voff, vr, length = r.choice(cands)
    tag = struct.unpack_from("<HH", b, pos)
    if vr in (b"US", b"SS") and length == 2:
        value = struct.pack("<H", r.choice((0, 1, 3, 7, 12, 24, 64, 255, 32768, 65535)))
    elif tag == (0x0028, 0x0004):
        value = r.choice((b"RGB ", b"PALETTE COLOR ", b"MONOCHROME1 ", b"", b"YBR_FULL"))
    elif tag == (0x0002, 0x0010):
        value = r.choice((b"1.2.840.10008.1.2.5\x00", b"1.2.840.10008.1.2.4.50", b"1.2.3\x00",
                          b"1.2.840.10008.1.2.2\x00", b""))
    else:
        text = r.choice(_TEXTS)
        if tag in ((0x0028, 0x0030), (0x0020, 0x0032), (0x0020, 0x0037)) and r.random() < 0.6:
            n = {(0x0028, 0x0030): 2, (0x0020, 0x0032): 3, (0x0020, 0x0037): 6}[tag]
            text = "\\".join([text] * n)
        value = text.encode()
    if len(value) % 2:
        value += b" "
    if vr in (b"US", b"SS") or len(value) < 0x10000:
        head = b[pos:pos + 6] + struct.pack("<H", len(value))
        return b[:pos] + head + value + b[voff + length:]
    return b


def _text_header_line(b: bytes, r: random.Random, keys: dict[str, tuple[str, ...]],
                      end_marker: bytes) -> bytes:
    """Replace the value of one ``key: value`` / ``key value`` header line (NRRD, PLY)."""
    end = b.find(end_marker)
    if end < 0:
        return _flip(b, r)
    head = b[:end].decode("latin-1").split("\n")
    key = r.choice(list(keys))
    value = r.choice(keys[key])
    for i, line in enumerate(head):
        if line.startswith(key):
            sep = ": " if ":" in line else " "
            prefix = line.split(":")[0] if ":" in line else " ".join(line.split()[:-1])
            head[i] = f"{prefix}{sep}{value}" if sep == ": " else f"{prefix} {value}"
            break
    else:
        head.insert(1, f"{key}: {value}")
    return "\n".join(head).encode("latin-1") + b[end:]


_NRRD_KEYS = {
    "sizes": ("0 0 0", "-1 12 4", "100000 100000 100000", "10 12", "nan 1 1", "4294967296 1 1",
              "1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1"),
    "type": ("double", "float", "int64", "block", "garbage", "uint8"),
    "dimension": ("0", "-1", "17", "4", "2"),
    "encoding": ("raw", "ascii", "gzip", "bzip2", "hex", "zzz"),
    "space directions": ("(nan,0,0) (0,1,0) (0,0,1)", "(0,0,0) (0,0,0) (0,0,0)",
                         "(1e308,0,0) (0,1e308,0) (0,0,1e308)", "none (1,0,0) (0,1,0)", "(1,0) (0,1)"),
    "space origin": ("(nan,nan,nan)", "(inf,0,0)", "(1,2)", "garbage"),
    "space": ("right-anterior-superior", "scanner-xyz", "bogus"),
    "data file": ("/dev/zero", "missing.raw", "LIST", "../../etc/passwd"),
    "kinds": ("list domain domain domain", "domain domain", "garbage garbage garbage"),
    "endian": ("big", "middle"),
    "Segment0_LabelValue": ("-1", "256", "nan", "999999999999"),
    "Segment0_Layer": ("-1", "5", "1000000", "x"),
    "Segment0_Color": ("nan nan nan", "1e308 0 0", "x"),
    "Segment0_Extent": ("0 -1 0 -1 0 -1", "0 99999999 0 1 0 1"),
}
_PLY_KEYS = {
    "element vertex": ("0", "-1", "1000000000", "2147483647", "4"),
    "element face": ("0", "-1", "1000000000", "2147483647", "100"),
    "format": ("ascii 1.0", "binary_big_endian 1.0", "binary_little_endian 1.0", "bogus 1.0"),
    "property list": ("uchar int vertex_indices", "int int vertex_indices",
                      "uint8 float vertex_indices", "bogus bogus vertex_indices"),
    "property float x": ("double x", "bogus x"),
}


def _obj_lines(b: bytes, r: random.Random) -> bytes:
    extra = r.choice((b"f 1 2 999999999\n", b"v nan nan nan\n", b"f -5 0 1\n", b"v 1e999 0 0\n",
                      b"f 1/2/3 4//5 6\n", b"vn 0 0\n", b"f " + b"1 " * 5000 + b"\n",
                      b"v " + b"9" * 400 + b" 0 0\n", b"usemtl \x00\xff\n", b"mtllib /dev/zero\n"))
    lines = b.split(b"\n")
    lines.insert(r.randrange(len(lines) + 1), extra.rstrip(b"\n"))
    return b"\n".join(lines)


def _stl_count(b: bytes, r: random.Random) -> bytes:
    if b[:5].lower() == b"solid":
        return _chunk(b, r)
    if len(b) < 84:
        return b
    return b[:80] + struct.pack("<I", r.choice((0, 1, 2**31, 2**32 - 1, 3, 5))) + b[84:]


_JSON_VALUES: tuple[Any, ...] = (None, -1, 0, 1e308, float("nan"), "", "../../../etc/passwd",
                                 "/dev/zero", "/proc/self/mem", [], {}, "x" * 5000, [1, 2, 3],
                                 {"path": "images/none.nii.gz"}, True, "images/../../x.nii.gz")


def _json_paths(obj: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if len(prefix) > 40:
        return out
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _json_paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _json_paths(v, prefix + (i,))
    return out


def _study_json(b: bytes, r: random.Random) -> bytes:
    try:
        obj = json.loads(b)
    except (ValueError, RecursionError):
        return _flip(b, r)
    op = r.randrange(6)
    if op == 0:
        return b"[" * 100000 + b"]" * 100000
    paths = [p for p in _json_paths(obj) if p]
    for _ in range(r.choice((1, 1, 2, 3))):
        path = r.choice(paths)
        parent = obj
        try:
            for k in path[:-1]:
                parent = parent[k]
            if op == 1 and isinstance(parent, dict):
                del parent[path[-1]]
            else:
                parent[path[-1]] = copy.deepcopy(r.choice(_JSON_VALUES))
        except (KeyError, IndexError, TypeError):
            continue
        paths = [p for p in _json_paths(obj) if p]
        if not paths:
            break
    return json.dumps(obj, allow_nan=True).encode()


_GENERIC: tuple[Callable[[bytes, random.Random], bytes], ...] = (_truncate, _flip, _flip, _chunk)
_SPECIFIC: dict[str, tuple[Callable[[bytes, random.Random], bytes], ...]] = {
    "dicom": (_dicom_field, _dicom_field, _dicom_field),
    "seg": (_dicom_field, _dicom_field),
    "nifti": (_nifti_field, _nifti_field, _nifti_extension, _cifti_xml),
    "nrrd": (lambda b, r: _text_header_line(b, r, _NRRD_KEYS, b"\n\n"),) * 3,
    "study": (_study_json, _study_json, _study_json),
}


def _mesh_mutators(name: str) -> tuple[Callable[[bytes, random.Random], bytes], ...]:
    if name.endswith(".ply"):
        return (lambda b, r: _text_header_line(b, r, _PLY_KEYS, b"end_header"),) * 3
    if name.endswith(".obj"):
        return (_obj_lines, _obj_lines)
    return (_stl_count, _stl_count)


def make_cases(seeds: dict[str, list[Seed]], counts: dict[str, int], seed: int = 0) -> list[Case]:
    """``counts[family]`` seeded mutations of that family's seeds (round robin over seeds)."""
    r = random.Random(seed)
    cases: list[Case] = []
    for family in FAMILIES:
        pool = seeds.get(family) or []
        for i in range(counts.get(family, 0) if pool else 0):
            s = pool[i % len(pool)]
            files = dict(s.files)
            name = r.choice(s.mutable)
            if family == "study" and name != "study.json":
                muts = _GENERIC + _SPECIFIC["nifti"] if name.endswith((".nii", ".nii.gz")) else _GENERIC
            elif family == "mesh":
                muts = _GENERIC + _mesh_mutators(name)
            else:
                muts = _GENERIC + _SPECIFIC.get(family, ())
            if family == "nifti" and b"<CIFTI" not in (gzip.decompress(files[name]) if files[name][:2] == b"\x1f\x8b" else files[name]):
                muts = tuple(m for m in muts if m is not _cifti_xml)
            mut = r.choice(muts)
            data = files[name]
            for _ in range(r.choice((1, 1, 1, 2))):
                data = mut(data, r)
            files[name] = data
            label = getattr(mut, "__name__", "mutation").strip("_<>")
            cases.append(Case(family, f"{family}/{s.name}/{name}/{label}#{i}", s, files))
    return cases


# -- running --------------------------------------------------------------------------------
def _read(case: Case, folder: Path) -> Any:
    from intus.engine.io import open_path
    from intus.engine.io.labels import read_labels_any
    from intus.engine.io.nifti import read_image, read_labels
    from intus.engine.study import Study

    target = folder if case.seed.target == "." else folder / case.seed.target
    if case.family == "seg":
        return read_labels_any(target)
    if case.family == "nifti":
        return (read_labels if case.seed.reader == "labels" else read_image)(target)
    if case.family == "study":
        return Study.load(target)
    return open_path(target)


def check_valid(obj: Any) -> None:
    """Assert that a reader's result is a usable object (shapes, finite geometry)."""
    from intus.engine.image import Image
    from intus.engine.labels import LabelMap
    from intus.engine.mesh import Mesh
    from intus.engine.study import Study

    items: list[Any] = []
    if isinstance(obj, Study):
        items = [*obj.images, *obj.labels, *obj.meshes]
        if obj.dxa is not None:
            items += [obj.dxa.soft, obj.dxa.bone]
    else:
        items = [obj]
    for it in items:
        if isinstance(it, (Image, LabelMap)):
            rgb = isinstance(it, Image) and it.rgb  # colour: (nk, nj, ni, 3) uint8
            assert np.asarray(it.array).ndim == (4 if rgb else 3), f"array of {np.shape(it.array)}"
            assert np.all(np.isfinite(it.geometry.affine)), "non-finite geometry"
            assert np.all(it.geometry.spacing > 0), "non-positive spacing"
        elif isinstance(it, Mesh):
            assert it.vertices.ndim == 2 and it.vertices.shape[1] == 3
            if len(it.faces):
                assert it.faces.min() >= 0 and it.faces.max() < len(it.vertices), "face index out of range"
        else:
            raise AssertionError(f"unexpected result type {type(it).__name__}")


def _alarm(signum, frame):  # noqa: ANN001
    raise CaseTimeout()


def run_case(case: Case, folder: Path, *, time_cap: float, memory_cap: int) -> Outcome:
    """Write the case's files into ``folder`` (emptied first) and run its reader."""
    from intus.engine.errors import IntusError

    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    for rel, data in case.files.items():
        p = folder / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)
    outcome, error = "ok", ""
    tracemalloc.reset_peak()
    base = tracemalloc.get_traced_memory()[0]
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, time_cap)
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            obj = _read(case, folder)
            check_valid(obj)
    except CaseTimeout:
        outcome, error = "slow", f"over the {time_cap:g} s cap"
    except IntusError as e:
        outcome, error = "typed", f"{type(e).__name__}: {e}"[:300]
    except BaseException as e:  # noqa: BLE001 - what the fuzzer looks for
        if isinstance(e, KeyboardInterrupt):
            raise
        outcome, error = "crash", f"{type(e).__module__}.{type(e).__name__}: {e}"[:500]
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    seconds = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1] - base
    if outcome in ("ok", "typed") and peak > memory_cap:
        outcome, error = "memory", f"peak traced allocation {peak / 1e6:.0f} MB ({error or 'ok'})"
    return Outcome(case.name, case.family, outcome, seconds, peak, error)


@dataclass
class Report:
    outcomes: list[Outcome] = field(default_factory=list)
    seconds: float = 0.0
    rss_growth_bytes: int = 0

    def counts(self) -> dict[str, dict[str, int]]:
        out: dict[str, dict[str, int]] = {}
        for o in self.outcomes:
            d = out.setdefault(o.family, {})
            d[o.outcome] = d.get(o.outcome, 0) + 1
        return out

    def failures(self) -> list[Outcome]:
        return [o for o in self.outcomes if o.outcome not in ("ok", "typed")]

    def slowest(self, n: int = 10) -> list[Outcome]:
        return sorted(self.outcomes, key=lambda o: -o.seconds)[:n]


def _maxrss() -> int:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # kB on Linux


def run_cases(cases: list[Case], folder: Path, *, time_cap: float = 5.0,
              memory_cap: int = 256 << 20, budget: float = 600.0,
              image_cap: int = 128 << 20) -> Report:
    """Run ``cases`` in order until done or ``budget`` seconds have passed, with
    ``INTUS_MAX_IMAGE_BYTES`` set to ``image_cap`` (restored afterwards)."""
    from intus.engine.io.limits import ENV_MAX_IMAGE_BYTES

    old_env = os.environ.get(ENV_MAX_IMAGE_BYTES)
    os.environ[ENV_MAX_IMAGE_BYTES] = str(image_cap)
    started = not tracemalloc.is_tracing()
    if started:
        tracemalloc.start(1)
    rep = Report()
    rss0 = _maxrss()
    t0 = time.perf_counter()
    try:
        for case in cases:
            if time.perf_counter() - t0 > budget:
                break
            rep.outcomes.append(run_case(case, folder, time_cap=time_cap, memory_cap=memory_cap))
    finally:
        if started:
            tracemalloc.stop()
        if old_env is None:
            os.environ.pop(ENV_MAX_IMAGE_BYTES, None)
        else:
            os.environ[ENV_MAX_IMAGE_BYTES] = old_env
        shutil.rmtree(folder, ignore_errors=True)
    rep.seconds = time.perf_counter() - t0
    rep.rss_growth_bytes = _maxrss() - rss0
    return rep


def case_bytes(case: Case) -> bytes:
    """The case's files as one buffer (to save a failing case for a bug report)."""
    buf = io.BytesIO()
    for rel, data in case.files.items():
        buf.write(rel.encode() + b"\n" + struct.pack("<Q", len(data)) + data)
    return buf.getvalue()
