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
        raise OSError("disk full")

    monkeypatch.setattr(nifti, "write_image", boom)
    with pytest.raises(OSError):
        st.save(tmp_path / "s")
    assert (tmp_path / "s" / "study.json").read_text() == before
    assert Study.load(tmp_path / "s").images[0].array.shape == (6, 7, 8)
