import errno
import json

import numpy as np
import pytest

from intus.engine.dxa import DxaScan, coronal_geometry
from intus.engine.errors import InputError
from intus.engine.geometry import Geometry
from intus.engine.image import Image
from intus.engine.io import open_path
from intus.engine.labels import LabelMap, LabelTable
from intus.engine.mesh import Mesh
from intus.engine.study import Study, is_study_folder


def _study() -> Study:
    rng = np.random.default_rng(3)
    g = Geometry(origin=(-50, 20, 100), spacing=(2, 2, 5), direction=np.eye(3))
    img = Image(rng.integers(0, 1000, (6, 7, 8)).astype(np.int16), g, name="T1", modality="MR")
    lab = LabelMap((img.array > 500).astype(np.uint8), g, LabelTable.named("tissues"), name="tissues",
                   provenance={"method": "threshold"})
    mesh = Mesh(np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10.0]]),
                np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]), name="tet", color=(1, 2, 3))
    dg = coronal_geometry((1.5, 1.0), origin=(-100, 0, 800))
    dxa = DxaScan(Image(rng.random((20, 10)).astype(np.float32), dg, name="soft"),
                  Image(rng.random((20, 10)).astype(np.float32), dg, name="bone"),
                  sex="F", height_m=1.62, weight_kg=58.0)
    return Study(name="case 1", images=[img], labels=[lab], meshes=[mesh], dxa=dxa)


def test_study_round_trip(tmp_path):
    st = _study()
    manifest = st.save(tmp_path / "s")
    assert is_study_folder(tmp_path / "s") and json.loads(manifest.read_text())["name"] == "case 1"
    back = open_path(tmp_path / "s")
    assert back.name == "case 1"
    a, b = st.images[0], back.images[0]
    assert b.name == "T1" and b.modality == "MR"
    assert np.array_equal(a.array, b.array) and a.geometry.isclose(b.geometry)
    la, lb = st.labels[0], back.labels[0]
    assert np.array_equal(la.array, lb.array) and lb.table == la.table
    assert lb.provenance == {"method": "threshold"}
    ma, mb = st.meshes[0], back.meshes[0]
    assert np.allclose(ma.vertices, mb.vertices) and np.array_equal(ma.faces, mb.faces)
    assert mb.color == (1, 2, 3)
    assert back.dxa.sex == "F" and back.dxa.height_m == 1.62
    assert np.allclose(back.dxa.bone.array, st.dxa.bone.array)
    assert back.dxa.geometry.isclose(st.dxa.geometry)


def test_bad_manifest_is_a_typed_error(tmp_path):
    (tmp_path / "study.json").write_text("{broken")
    with pytest.raises(InputError, match="study.json"):
        Study.load(tmp_path)


def test_resave_keeps_the_old_study_when_a_write_fails(tmp_path, monkeypatch):
    st = _study()
    st.save(tmp_path / "s")
    before = (tmp_path / "s" / "study.json").read_text()
    import intus.engine.io.nifti as nifti

    def boom(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(nifti, "write_image", boom)
    with pytest.raises(InputError, match="disk is full"):
        st.save(tmp_path / "s")
    assert (tmp_path / "s" / "study.json").read_text() == before
    assert Study.load(tmp_path / "s").images[0].array.shape == (6, 7, 8)


def _files(folder):
    """{relative path: bytes} of every file under ``folder``."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _named_items():
    """Items whose names collide once sanitised (or up to case), each with distinct data."""
    rng = np.random.default_rng(5)
    g = Geometry(spacing=(1.0, 1.0, 2.0))
    names = ["seg", "seg", "Liver mask", "Liver_mask", "a/b", "a_b", "SEG", "seg_2"]
    labels = [LabelMap(np.full((3, 4, 5), k + 1, np.uint8), g, LabelTable.default_for([k + 1]), name=n)
              for k, n in enumerate(names)]
    images = [Image(rng.random((3, 4, 5)).astype(np.float32), g, name=n) for n in ("T1", "t1", "T1")]
    tet = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    meshes = [Mesh(np.eye(4, 3) * (k + 1), tet, name=n) for k, n in enumerate(("skin", "Skin", "skin"))]
    return Study(name="collide", images=images, labels=labels, meshes=meshes)


def test_items_with_colliding_names_each_keep_their_file(tmp_path):
    st = _named_items()
    manifest = json.loads(st.save(tmp_path / "s").read_text())
    for key in ("images", "labels", "meshes"):
        paths = [it["path"] for it in manifest["items"][key]]
        assert len({p.lower() for p in paths}) == len(paths), paths
    assert [it["path"] for it in manifest["items"]["labels"][:3]] == [
        "labels/seg.nii.gz", "labels/seg_2.nii.gz", "labels/Liver_mask.nii.gz"]
    back = Study.load(tmp_path / "s")
    assert [lab.name for lab in back.labels] == [lab.name for lab in st.labels]
    for a, b in zip(st.labels + st.images, back.labels + back.images):
        assert a.name == b.name and np.array_equal(a.array, b.array)
    for a, b in zip(st.meshes, back.meshes):
        assert a.name == b.name and np.allclose(a.vertices, b.vertices)
    # saved again into the same folder: the same names, nothing left over
    before = sorted(_files(tmp_path / "s"))
    st.save(tmp_path / "s")
    assert sorted(_files(tmp_path / "s")) == before


def test_a_save_failing_half_way_leaves_the_old_study_intact(tmp_path, monkeypatch):
    """Disk full on the second label map of a re-save: the previous study (manifest and
    every file, byte for byte) stays and loads; no staging folder is left."""
    import intus.engine.io.nifti as nifti

    st = _study()
    st.labels.append(LabelMap(st.labels[0].array[::-1].copy(), st.labels[0].geometry,
                              st.labels[0].table, name="second"))
    folder = tmp_path / "s"
    st.save(folder)
    before = _files(folder)
    new = _named_items()
    real, calls = nifti.write_labels, []

    def fills_the_disk(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(*a, **k)

    monkeypatch.setattr(nifti, "write_labels", fills_the_disk)
    with pytest.raises(InputError, match="disk is full") as err:
        new.save(folder)
    assert str(folder) in str(err.value) and len(calls) == 2
    assert _files(folder) == before
    back = Study.load(folder)
    assert [lab.name for lab in back.labels] == ["tissues", "second"]
    assert np.array_equal(back.labels[1].array, st.labels[1].array)


def test_a_crash_after_the_switch_leaves_the_new_study_and_the_next_save_tidies(tmp_path, monkeypatch):
    """Files not yet moved to their final names when the process stops: the manifest names
    the staged copies, the study loads with the new content; the next save puts everything
    at its final name and deletes what the old version had."""
    import intus.engine.study as study

    folder = tmp_path / "s"
    _study().save(folder)
    (folder / "notes").mkdir()
    (folder / "notes" / "user.txt").write_text("mine")
    new = _named_items()
    new.files = {"notes": "notes/user.txt"}

    def crash(src, dst):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(study, "_place", crash)
    new.save(folder)
    monkeypatch.undo()
    manifest = json.loads((folder / "study.json").read_text())
    assert manifest["items"]["labels"][0]["path"].startswith(study.STAGE_PREFIX)
    back = Study.load(folder)
    assert [lab.name for lab in back.labels] == [lab.name for lab in new.labels]
    new.save(folder)
    names = set(_files(folder))
    assert not any(n.startswith(study.STAGE_PREFIX) for n in names)
    assert "labels/tissues.nii.gz" not in names and "images/T1.nii.gz" in names  # old-only label gone
    assert "dxa/soft.nii.gz" not in names and (folder / "notes" / "user.txt").read_text() == "mine"
    assert [lab.name for lab in Study.load(folder).labels] == [lab.name for lab in new.labels]


def test_an_unwritable_destination_is_a_typed_error_naming_it(tmp_path, monkeypatch):
    import os
    import tempfile

    st = _study()
    afile = tmp_path / "plain.txt"
    afile.write_text("x")
    with pytest.raises(InputError, match="is a file") as err:
        st.save(afile / "s")
    assert str(afile / "s") in str(err.value)

    def denied(*a, **k):  # what a read-only folder gives (root ignores chmod, so simulated)
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(tempfile, "mkdtemp", denied)
    with pytest.raises(InputError, match="read-only") as err:
        st.save(tmp_path / "ro")
    assert str(tmp_path / "ro") in str(err.value)
    monkeypatch.undo()
    ro = tmp_path / "ro2"
    ro.mkdir()
    os.chmod(ro, 0o555)
    try:
        if os.geteuid() != 0:  # a real read-only folder where permissions apply
            with pytest.raises(InputError, match="read-only"):
                st.save(ro)
    finally:
        os.chmod(ro, 0o755)


def test_saved_files_are_readable_by_the_group(tmp_path):
    import os
    import stat

    old = os.umask(0o027)
    try:
        _study().save(tmp_path / "s")
    finally:
        os.umask(old)
    for p in (tmp_path / "s").rglob("*"):
        mode = stat.S_IMODE(p.stat().st_mode)
        assert mode == (0o750 if p.is_dir() else 0o640), (p, oct(mode))
