"""Label-map files: NRRD / Slicer .seg.nrrd and DICOM-SEG round trips with exact geometry."""
from __future__ import annotations

import gzip
import re

import nrrd
import numpy as np
import pydicom
import pytest

from intus.engine.dxa import DxaScan, coronal_geometry
from intus.engine.errors import InputError, UnsupportedFormatError
from intus.engine.geometry import Geometry
from intus.engine.image import Image
from intus.engine.io.labels import (
    SEG_SOP_CLASS,
    paste_on_grid,
    read_dicom_seg,
    read_labels_any,
    read_nrrd,
    tissue_codes,
    write_dicom_seg,
    write_labels_any,
    write_nrrd,
)
from intus.engine.labels import Label, LabelMap, LabelTable


def _oblique_geometry() -> Geometry:
    a = np.deg2rad(20.0)
    b = np.deg2rad(-12.0)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    return Geometry(origin=(-101.5, 37.25, 412.0), spacing=(0.8, 0.9, 2.5), direction=rz @ rx)


def _labels(shape=(12, 20, 24)) -> np.ndarray:
    a = np.zeros(shape, np.uint8)
    a[3:6, 5:10, 4:12] = 2
    a[7:9, 2:4, 2:20] = 5
    a[10, 0, 0] = 1
    a[0, -1, -1] = 3
    return a


def _check_iod(ds) -> None:
    """Type 1 / 2 attributes of every module the Segmentation IOD requires (or that applies),
    from the DICOM standard tables shipped with highdicom; Type 1 values must not be empty."""
    from highdicom._standard_utils import (
        check_required_attributes,
        get_iod_module_map,
        get_module_attribute_map,
        get_sop_class_iod_map,
    )

    modules = get_iod_module_map()[get_sop_class_iod_map()[str(ds.SOPClassUID)]]
    conditional = {"frame-of-reference": "FrameOfReferenceUID" in ds,
                   "common-instance-reference": "ReferencedSeriesSequence" in ds}
    attrs = get_module_attribute_map()
    for m in modules:
        if m["usage"] == "M" or conditional.get(m["key"], False):
            # functional-group macros sit in the shared or the per-frame item: checked below
            fg = m["key"] == "segmentation-multi-frame-functional-groups"
            check_required_attributes(ds, m["key"], recursive=not fg)
            for item in attrs[m["key"]]:
                if not item["path"] and item["type"] == "1":
                    assert ds.get(item["keyword"]) not in (None, "", []), (m["key"], item["keyword"])
    macros = ["FrameContentSequence", "SegmentIdentificationSequence", "DerivationImageSequence"]
    if "FrameOfReferenceUID" in ds:
        macros += ["PlanePositionSequence", "PlaneOrientationSequence", "PixelMeasuresSequence"]
    shared = ds.SharedFunctionalGroupsSequence[0]
    assert len(ds.PerFrameFunctionalGroupsSequence) == int(ds.NumberOfFrames)
    for frame in ds.PerFrameFunctionalGroupsSequence:
        for kw in macros:
            assert kw in frame or kw in shared, kw


def _header_text(path) -> str:
    raw = path.read_bytes()
    return raw[: raw.index(b"\n\n")].decode("utf-8")


# -- NRRD --------------------------------------------------------------------------------------
def test_nrrd_round_trip_keeps_geometry_table_and_axis_order(tmp_path):
    g = _oblique_geometry()
    lm = LabelMap(_labels(), g, LabelTable.named("tissues"), name="tissues")
    path = tmp_path / "t.seg.nrrd"
    write_nrrd(lm, path)
    back = read_nrrd(path)
    np.testing.assert_array_equal(back.array, lm.array)
    np.testing.assert_allclose(back.geometry.origin, g.origin, atol=1e-12)
    np.testing.assert_allclose(back.geometry.spacing, g.spacing, atol=1e-12)
    np.testing.assert_allclose(back.geometry.direction, g.direction, atol=1e-12)
    assert [(l.value, l.name, l.color) for l in back.table] == [(l.value, l.name, l.color) for l in lm.table]

    # independent check of the on-disk layout: sizes i j k, directions per file axis, origin
    text = _header_text(path)
    assert "space: left-posterior-superior" in text
    assert re.search(r"^sizes: 24 20 12$", text, re.M)
    data_f, hdr = nrrd.read(str(path))  # Fortran order: data[i, j, k]
    for i, j, k in [(4, 5, 3), (2, 2, 7), (0, 0, 10), (23, 19, 0)]:
        assert data_f[i, j, k] == lm.array[k, j, i]
        world = hdr["space origin"] + i * hdr["space directions"][0] + j * hdr["space directions"][1] \
            + k * hdr["space directions"][2]
        np.testing.assert_allclose(world, g.index_to_world([i, j, k]), atol=1e-9)
    # Slicer segment fields
    assert "Segmentation_MasterRepresentation:=Binary labelmap" in text
    assert "Segmentation_ContainedRepresentationNames:=Binary labelmap|" in text
    seg = {m.group(1): m.group(2) for m in re.finditer(r"^(Segment1_\w+):=(.*)$", text, re.M)}
    assert seg["Segment1_Name"] == "LT" and seg["Segment1_LabelValue"] == "2"
    assert seg["Segment1_Layer"] == "0"
    assert seg["Segment1_Extent"] == "4 11 5 9 3 5"  # minI maxI minJ maxJ minK maxK
    np.testing.assert_allclose([float(x) for x in seg["Segment1_Color"].split()],
                               np.array([192, 104, 88]) / 255, atol=1e-6)
    assert "SCT^87784001^Soft tissue" in seg["Segment1_Tags"]


def test_nrrd_2d_dxa_mask_round_trip(tmp_path):
    g = coronal_geometry((1.2, 0.9), origin=(-250.0, 0.0, 900.0))
    a = np.zeros((1, 40, 30), np.uint8)
    a[0, 5:35, 4:26] = 1
    a[0, 10:30, 12:18] = 2
    lm = LabelMap(a, g, LabelTable.named("dxa"), name="dxa masks")
    write_labels_any(lm, tmp_path / "m.nrrd")
    back = read_labels_any(tmp_path / "m.nrrd")
    np.testing.assert_array_equal(back.array, a)
    assert back.geometry.isclose(g, tol=1e-12)
    assert [l.name for l in back.table] == ["Body", "Bone"]
    assert "Entire body" in _header_text(tmp_path / "m.nrrd")


def _slicer_header(directions, origin, segments, dims=3, extent_offset="0 0 0"):
    """A header laid out the way 3D Slicer 5 writes .seg.nrrd files."""
    h = {
        "type": "unsigned char",
        "dimension": dims,
        "space": "left-posterior-superior",
        "space directions": directions,
        "kinds": (["list"] if dims == 4 else []) + ["domain", "domain", "domain"],
        "encoding": "gzip",
        "space origin": np.asarray(origin, float),
    }
    for n, s in enumerate(segments):
        p = f"Segment{n}_"
        h[p + "Color"] = s["color"]
        h[p + "ColorAutoGenerated"] = "1"
        h[p + "Extent"] = s.get("extent", "0 1 0 1 0 1")
        h[p + "ID"] = s["id"]
        h[p + "LabelValue"] = str(s["value"])
        h[p + "Layer"] = str(s.get("layer", 0))
        h[p + "Name"] = s["name"]
        h[p + "NameAutoGenerated"] = "1"
        h[p + "Tags"] = ("Segmentation.Status:inprogress|TerminologyEntry:Segmentation category and type - "
                         "3D Slicer General Anatomy list~SCT^123037004^Anatomical Structure~SCT^113197003^Rib"
                         "~^^~Anatomic codes - DICOM master list~^^~^^|")
    h["Segmentation_ContainedRepresentationNames"] = "Binary labelmap|Closed surface|"
    h["Segmentation_ConversionParameters"] = ("Collapse labelmaps|1|Merge the labelmaps into as few shared "
                                              "labelmaps as possible 1 = created labelmaps will be shared.&")
    h["Segmentation_MasterRepresentation"] = "Binary labelmap"
    h["Segmentation_ReferenceImageExtentOffset"] = extent_offset
    return h


def test_reads_slicer_written_seg_nrrd(tmp_path):
    # geometry and fields as in a Slicer CT chest segmentation: negative i/j steps
    directions = np.array([[-3.04687595367432, 0, 0], [0, -3.04687595367432, 0], [0, 0, 9.9999999999999964]])
    origin = (193.09599304199222, 216.39599609374994, -340.24999999999994)
    data_f = np.zeros((16, 12, 6), np.uint8)  # Slicer's file order: i, j, k
    data_f[2:5, 3:7, 1:3] = 1
    data_f[8:12, 2:4, 4] = 7
    segs = [{"id": "Segment_1", "name": "ribs", "value": 1, "color": "0.992157 0.909804 0.619608"},
            {"id": "Segment_7", "name": "tissue", "value": 7, "color": "0.501961 0.682353 0.501961"}]
    path = tmp_path / "Segmentation.seg.nrrd"
    nrrd.write(str(path), data_f, _slicer_header(directions, origin, segs))
    lm = read_labels_any(path)
    assert lm.array.shape == (6, 12, 16)
    np.testing.assert_array_equal(lm.array, data_f.transpose(2, 1, 0))
    assert [(l.value, l.name) for l in lm.table] == [(1, "ribs"), (7, "tissue")]
    assert lm.table.by_value(1).color == (253, 232, 158)
    assert lm.table.by_value(7).color == (128, 174, 128)
    # voxel (i, j, k) = (3, 4, 2) sits at origin + 3 d_i + 4 d_j + 2 d_k
    expect = np.asarray(origin) + 3 * directions[0] + 4 * directions[1] + 2 * directions[2]
    np.testing.assert_allclose(lm.geometry.index_to_world([3, 4, 2]), expect, atol=1e-9)


def test_reads_multilayer_seg_nrrd_merging_overlaps_with_warning(tmp_path):
    directions = np.diag([1.5, 1.5, 3.0])
    layer0 = np.zeros((10, 8, 4), np.uint8)  # i, j, k
    layer0[1:5, 1:5, 1:3] = 1
    layer0[6:9, 1:3, :] = 2
    layer1 = np.zeros_like(layer0)
    layer1[3:7, 3:6, 1:3] = 1  # overlaps segment 0 in [3:5, 3:5, 1:3] and segment 1 in [6:7, ...]
    data_f = np.stack([layer0, layer1])  # list axis first in the file
    segs = [{"id": "a", "name": "ribs", "value": 1, "color": "1 0 0", "layer": 0},
            {"id": "b", "name": "spine", "value": 2, "color": "0 1 0", "layer": 0},
            {"id": "c", "name": "overlapping sphere", "value": 1, "color": "0 0 1", "layer": 1}]
    h = _slicer_header(np.vstack([np.full(3, np.nan), directions]), (0, 0, 0), segs, dims=4)
    path = tmp_path / "over.seg.nrrd"
    nrrd.write(str(path), data_f, h)
    with pytest.warns(UserWarning, match="overlap"):
        lm = read_nrrd(path)
    names = {l.name: l.value for l in lm.table}
    assert set(names) == {"ribs", "spine", "overlapping sphere"}
    assert len(set(names.values())) == 3 and names["spine"] == 2
    expect = np.zeros((4, 8, 10), np.uint8)
    expect[layer0.transpose(2, 1, 0) == 1] = names["ribs"]
    expect[layer0.transpose(2, 1, 0) == 2] = names["spine"]
    expect[layer1.transpose(2, 1, 0) == 1] = names["overlapping sphere"]
    np.testing.assert_array_equal(lm.array, expect)
    overlap = int(((layer0 > 0) & (layer1 > 0)).sum())
    assert any(f"{overlap} voxels" in w for w in lm.provenance["warnings"])


def test_ras_nrrd_and_cropped_seg_onto_reference(tmp_path):
    # a plain RAS label volume (as ITK-SNAP / others may write) comes back in LPS
    data_f = np.zeros((5, 6, 7), np.uint8)
    data_f[1, 2, 3] = 4
    h = {"type": "uint8", "dimension": 3, "space": "right-anterior-superior",
         "space directions": np.diag([2.0, 2.0, 3.0]), "kinds": ["domain"] * 3,
         "encoding": "raw", "space origin": np.array([10.0, 20.0, 30.0])}
    nrrd.write(str(tmp_path / "ras.nrrd"), data_f, h)
    lm = read_nrrd(tmp_path / "ras.nrrd")
    np.testing.assert_allclose(lm.geometry.index_to_world([1, 2, 3]), [-12.0, -24.0, 39.0])
    assert lm.table.by_value(4) is not None
    # a 2-D label image in 3-D space (two space directions) gets a one-slice grid
    flat = np.zeros((4, 5), np.uint8)  # file order i, j
    flat[1, 2] = 1
    nrrd.write(str(tmp_path / "flat.nrrd"), flat, {"space": "left-posterior-superior",
                                                   "space directions": np.array([[0, 0.5, 0], [0, 0, -0.7]]),
                                                   "space origin": np.array([1.0, 2.0, 3.0])})
    lm2 = read_nrrd(tmp_path / "flat.nrrd")
    assert lm2.shape == (1, 5, 4) and lm2.array[0, 2, 1] == 1 and lm2.array.sum() == 1
    np.testing.assert_allclose(lm2.geometry.index_to_world([1, 2, 0]), [1.0, 2.5, 1.6])

    # Slicer may store only the extent holding segments: the origin moves to the crop
    g = _oblique_geometry()
    full = _labels()
    lm_full = LabelMap(full, g, LabelTable.named("tissues"))
    crop = full[3:9, 2:10, 2:20]
    crop_origin = g.index_to_world([2, 2, 3])
    h = _slicer_header((g.direction * g.spacing).T, crop_origin,
                       [{"id": "s2", "name": "LT", "value": 2, "color": "1 0 0"},
                        {"id": "s5", "name": "Skin", "value": 5, "color": "0 1 0"}],
                       extent_offset="2 2 3")
    nrrd.write(str(tmp_path / "crop.seg.nrrd"), np.ascontiguousarray(crop.transpose(2, 1, 0)), h)
    ref = Image(np.zeros(full.shape, np.int16), g)
    back = read_labels_any(tmp_path / "crop.seg.nrrd", reference=ref)
    expect = full.copy()
    expect[(expect != 2) & (expect != 5)] = 0
    np.testing.assert_array_equal(back.array, expect)
    assert back.geometry.isclose(g)
    # the same file against a grid that does not share voxel centres is refused
    shifted = Geometry(g.origin + 0.3, g.spacing, g.direction)
    with pytest.raises(InputError, match="line up"):
        read_labels_any(tmp_path / "crop.seg.nrrd", reference=LabelMap(full, shifted, lm_full.table))


def test_paste_on_grid_handles_flipped_and_permuted_axes():
    g = _oblique_geometry()
    a = _labels()
    # same voxel centres, k reversed and i/j swapped
    d = g.direction
    nk, nj, ni = a.shape
    flipped_origin = g.index_to_world([0, 0, nk - 1])
    g2 = Geometry(flipped_origin, (g.spacing[1], g.spacing[0], g.spacing[2]),
                  np.stack([d[:, 1], d[:, 0], -d[:, 2]], axis=1))
    b, dropped = paste_on_grid(a, g, g2, (nk, ni, nj))
    assert dropped == 0
    for i, j, k in [(4, 5, 3), (2, 2, 7), (0, 0, 10), (23, 19, 0)]:
        ijk2 = np.rint(g2.world_to_index(g.index_to_world([i, j, k]))).astype(int)
        assert b[ijk2[2], ijk2[1], ijk2[0]] == a[k, j, i]
    back, _ = paste_on_grid(b, g2, g, a.shape)
    np.testing.assert_array_equal(back, a)
    assert paste_on_grid(a, g, Geometry(g.origin, g.spacing * 1.1, g.direction), a.shape) is None


def test_bad_nrrd_files(tmp_path):
    bad = tmp_path / "bad.nrrd"
    bad.write_bytes(b"NRRD0004\ntype: what\n\n")
    with pytest.raises(InputError, match="bad.nrrd"):
        read_nrrd(bad)
    (tmp_path / "junk.seg.nrrd").write_bytes(gzip.compress(b"junk"))
    with pytest.raises(InputError):
        read_labels_any(tmp_path / "junk.seg.nrrd")
    fl = tmp_path / "float.nrrd"
    nrrd.write(str(fl), np.full((2, 2, 2), 0.5, np.float32))
    with pytest.raises(InputError, match="integers"):
        read_nrrd(fl)
    with pytest.raises(UnsupportedFormatError):
        read_labels_any(tmp_path / "x.mha")


# -- DICOM-SEG -----------------------------------------------------------------------------------
@pytest.fixture()
def mr_series(tmp_path):
    from intus.engine.io.dicom_write import write_series

    g = _oblique_geometry()
    img = Image(np.random.default_rng(0).integers(0, 1000, (12, 20, 24)).astype(np.int16), g,
                name="T1", modality="MR")
    paths = write_series(img, tmp_path / "mr")
    return img, paths


def test_dicom_seg_round_trip_on_source_grid(tmp_path, mr_series):
    import highdicom as hd

    img, paths = mr_series
    a = _labels()
    lm = LabelMap(a, img.geometry, LabelTable.named("tissues"), name="tissues", provenance={"method": "manual"})
    out = write_labels_any(lm, tmp_path / "seg", source=tmp_path / "mr")
    assert out.suffix == ".dcm" and out.parent == tmp_path / "seg"

    # strict re-read: pydicom refuses invalid values, highdicom parses the IOD
    old = pydicom.config.settings.reading_validation_mode
    pydicom.config.settings.reading_validation_mode = pydicom.config.RAISE
    try:
        ds = pydicom.dcmread(out)
    finally:
        pydicom.config.settings.reading_validation_mode = old
    assert ds.SOPClassUID == SEG_SOP_CLASS and ds.Modality == "SEG"
    _check_iod(ds)
    assert ds.SegmentationType == "BINARY" and ds.BitsAllocated == 1
    assert ds.file_meta.TransferSyntaxUID == pydicom.uid.ExplicitVRLittleEndian
    src0 = pydicom.dcmread(paths[0])
    assert ds.FrameOfReferenceUID == src0.FrameOfReferenceUID
    assert ds.StudyInstanceUID == src0.StudyInstanceUID
    assert ds.ReferencedSeriesSequence[0].SeriesInstanceUID == src0.SeriesInstanceUID
    names = [s.SegmentLabel for s in ds.SegmentSequence]
    assert names == ["BT", "LT", "SAT", "Skin"]
    bt = ds.SegmentSequence[0]
    assert bt.SegmentedPropertyTypeCodeSequence[0].CodeValue == "272673000"
    assert bt.SegmentedPropertyTypeCodeSequence[0].CodingSchemeDesignator == "SCT"
    assert hd.color.CIELabColor.from_dicom_value(tuple(bt.RecommendedDisplayCIELabValue)).to_rgb() == (241, 214, 145)

    # every frame references the source image at its own position
    by_uid = {pydicom.dcmread(p).SOPInstanceUID: p for p in paths}
    for fr in ds.PerFrameFunctionalGroupsSequence:
        ref_uid = fr.DerivationImageSequence[0].SourceImageSequence[0].ReferencedSOPInstanceUID
        src = pydicom.dcmread(by_uid[ref_uid], stop_before_pixels=True)
        np.testing.assert_allclose([float(x) for x in fr.PlanePositionSequence[0].ImagePositionPatient],
                                   [float(x) for x in src.ImagePositionPatient], atol=1e-4)

    # highdicom's own view, slice by slice: the mask of each segment equals ours
    seg = hd.seg.segread(out)
    src_ds = [pydicom.dcmread(p) for p in paths]
    for k, sds in enumerate(src_ds):
        if not any(np.any(a[k] == v) for v in (1, 2, 3, 5)):
            continue
        px = seg.get_pixels_by_source_instance([sds.SOPInstanceUID],
                                               segment_numbers=[1, 2, 3, 4],
                                               assert_missing_frames_are_empty=True)
        for n, v in enumerate((1, 2, 3, 5)):
            np.testing.assert_array_equal(px[0, :, :, n].astype(bool), a[k] == v)

    # ours: exact on the reference grid
    back = read_labels_any(out, reference=img)
    assert back.name == "tissues"
    np.testing.assert_array_equal(back.array, a)
    assert back.geometry.isclose(img.geometry)
    assert [(l.value, l.name, l.color) for l in back.table] == \
        [(v, lm.table.by_value(v).name, lm.table.by_value(v).color) for v in (1, 2, 3, 5)]
    # and without one: the frames' own grid, same voxel centres
    alone = read_dicom_seg(out.parent)
    onto, dropped = paste_on_grid(alone.array, alone.geometry, img.geometry, a.shape, tol=1e-3)
    assert dropped == 0
    np.testing.assert_array_equal(onto, a)


def test_dicom_seg_of_a_flipped_label_grid_and_errors(tmp_path, mr_series):
    img, paths = mr_series
    a = _labels()
    g = img.geometry
    # the same labels held on a grid with k reversed (as a canonical view might give)
    nk = a.shape[0]
    g_flip = Geometry(g.index_to_world([0, 0, nk - 1]), g.spacing,
                      np.stack([g.direction[:, 0], g.direction[:, 1], -g.direction[:, 2]], axis=1))
    lm = LabelMap(a[::-1].copy(), g_flip, LabelTable.named("tissues"))
    out = write_dicom_seg(lm, tmp_path / "flip.dcm", [pydicom.dcmread(p) for p in paths])
    np.testing.assert_array_equal(read_dicom_seg(out, reference=img).array, a)

    # a label map covering part of the source grid is laid onto it
    part = LabelMap(a[:, :10].copy(), g, LabelTable.named("tissues"))
    out = write_dicom_seg(part, tmp_path / "part.dcm", paths)
    expect = np.zeros_like(a)
    expect[:, :10] = a[:, :10]
    np.testing.assert_array_equal(read_dicom_seg(out, reference=img).array, expect)
    # half a voxel off: no source image matches
    wrong = LabelMap(a, Geometry(g.index_to_world([0.5, 0, 0]), g.spacing, g.direction), lm.table)
    with pytest.raises(InputError, match="matches the label map grid"):
        write_dicom_seg(wrong, tmp_path / "w.dcm", paths)
    with pytest.raises(InputError, match="source"):
        write_labels_any(lm, tmp_path / "nosrc.dcm")
    with pytest.raises(InputError, match="empty"):
        write_dicom_seg(LabelMap(np.zeros_like(a), g, LabelTable()), tmp_path / "e.dcm", paths)
    with pytest.raises(InputError, match="not a DICOM Segmentation"):
        read_dicom_seg(paths[0])
    assert not (tmp_path / "w.dcm").exists()


def test_dicom_seg_of_dxa_masks(tmp_path):
    from intus.engine.io.dicom_write import write_dxa

    g = coronal_geometry((1.2, 0.9), origin=(-200.0, 0.0, 900.0))
    rng = np.random.default_rng(3)
    soft = Image(rng.integers(0, 3000, (1, 50, 30)).astype(np.uint16), g, modality="DXA")
    bone = Image(rng.integers(0, 3000, (1, 50, 30)).astype(np.uint16), g, modality="DXA")
    paths = write_dxa(DxaScan(soft, bone), tmp_path / "dxa")
    masks = np.zeros((1, 50, 30), np.uint8)
    masks[0, 5:45, 4:26] = 1
    masks[0, 15:35, 10:20] = 2
    lm = LabelMap(masks, g, LabelTable.named("dxa"), name="osso masks",
                  provenance={"method": "osso-threshold", "version": "1"})
    soft_path = next(p for p in paths if "soft" in p.name)
    out = write_labels_any(lm, tmp_path / "dxa_seg.dcm", source=tmp_path / "dxa")  # the folder of both
    ds = pydicom.dcmread(out)
    src = pydicom.dcmread(soft_path)
    assert ds.SOPClassUID == SEG_SOP_CLASS and ds.NumberOfFrames == 2
    _check_iod(ds)
    assert "FrameOfReferenceUID" not in ds  # a projection has no 3-D patient frame
    ref = ds.PerFrameFunctionalGroupsSequence[0].DerivationImageSequence[0].SourceImageSequence[0]
    assert ref.ReferencedSOPInstanceUID == src.SOPInstanceUID
    assert [s.SegmentLabel for s in ds.SegmentSequence] == ["Body", "Bone"]
    assert ds.SegmentSequence[0].SegmentedPropertyTypeCodeSequence[0].CodeValue == "38266002"
    assert ds.SegmentSequence[0].SegmentAlgorithmType == "AUTOMATIC"
    back = read_labels_any(out, reference=soft)
    np.testing.assert_array_equal(back.array, masks)
    assert back.geometry.isclose(g)
    alone = read_dicom_seg(out)
    np.testing.assert_array_equal(alone.array, masks)
    np.testing.assert_allclose(alone.geometry.spacing[:2], [0.9, 1.2])  # columns, rows (mm)
    np.testing.assert_allclose(alone.geometry.direction, g.direction)


def test_nifti_dispatch_and_tissue_codes(tmp_path):
    g = _oblique_geometry()
    table = LabelTable([Label(2, "LT", (1, 2, 3)), Label(5, "Skin", (4, 5, 6))])
    lm = LabelMap(_labels(), g, table)
    write_labels_any(lm, tmp_path / "l.nii.gz")
    back = read_labels_any(tmp_path / "l.nii.gz", reference=Image(np.zeros(lm.shape), g))
    np.testing.assert_array_equal(back.array, lm.array)
    assert tissue_codes("BT")[2] == "272673000"
    assert tissue_codes("SAT")[2] == "71966008"
    assert tissue_codes("IMVAT")[2] == "55603005"
    assert tissue_codes("left lung nodule") == ("85756007", "Tissue", "85756007", "Tissue")
    assert tissue_codes("Body")[0] == "123037004"
