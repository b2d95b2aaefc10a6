"""The method registry of engine.segmentation (``intus segment``)."""
import numpy as np
import pytest

from intus.engine.errors import InputError
from intus.engine.image import Image
from intus.engine.study import Study
from intus.engine.segmentation import METHODS, default_method, segment, segment_job

from .conftest import make_mri_phantom

FAST = {"bias_correction": False}


@pytest.fixture(scope="module")
def legs():
    """The legs of the MRI phantom: a small volume."""
    ph = make_mri_phantom()
    return Image(ph.image.array[:14], ph.image.geometry, "legs", "MR")


def test_methods_registered():
    assert set(METHODS) == {"dxa-osso", "mri-classic", "nnunet"}
    assert METHODS["dxa-osso"].input_kind == "dxa" and METHODS["mri-classic"].input_kind == "mri"
    assert "bone_percent" in METHODS["dxa-osso"].parameters
    assert "skin_mm" in METHODS["mri-classic"].parameters
    assert "model_folder" in METHODS["nnunet"].parameters


def test_default_by_input_kind(dxa_phantom, legs):
    assert default_method(dxa_phantom.scan) == "dxa-osso"
    assert default_method(legs) == "mri-classic"
    assert default_method(Study(dxa=dxa_phantom.scan)) == "dxa-osso"
    assert default_method(Study(images=[legs], dxa=dxa_phantom.scan)) == "mri-classic"
    with pytest.raises(InputError, match="neither"):
        default_method(Study())
    with pytest.raises(InputError, match="2-D"):
        default_method(dxa_phantom.scan.soft)


def test_segment_dispatches(dxa_phantom, legs):
    lm = segment(dxa_phantom.scan)
    assert lm.provenance["method"] == "dxa-osso" and lm.shape == dxa_phantom.scan.soft.shape
    both = Study(images=[legs], dxa=dxa_phantom.scan)
    lm = segment(both, **FAST)
    assert lm.provenance["method"] == "mri-classic" and lm.shape == legs.shape
    assert lm.provenance["parameters"]["bias_correction"] is False
    lm = segment(both, "dxa-osso", sex="F")
    assert lm.provenance["parameters"]["bone_percent"] == 17.0
    with pytest.raises(InputError, match="unknown segmentation method"):
        segment(legs, "magic")
    with pytest.raises(InputError, match="unknown parameter"):
        segment(dxa_phantom.scan, colour=1)
    with pytest.raises(InputError, match="unknown MRI segmentation parameter"):
        segment(legs, colour=1)
    with pytest.raises(InputError, match="no DXA scan"):
        segment(Study(images=[legs]), "dxa-osso")
    with pytest.raises(InputError, match="no 3-D volume"):
        segment(Study(dxa=dxa_phantom.scan), "mri-classic")
    with pytest.raises(InputError, match="needs a DXA scan"):
        segment(legs, "dxa-osso")


def test_segment_job_reports_progress(legs):
    seen = []
    lm = segment_job(legs, "mri-classic", **FAST).run(lambda f, m: seen.append(f))
    assert seen[-1] == 1.0 and (lm.array == 3).any()


def test_segment_a_study_folder(tmp_path, dxa_phantom):
    Study(name="case", dxa=dxa_phantom.scan).save(tmp_path / "case")
    lm = segment(tmp_path / "case")
    ref = segment(dxa_phantom.scan)
    assert np.array_equal(lm.array, ref.array)
