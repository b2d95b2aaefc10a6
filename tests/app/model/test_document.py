import numpy as np

from intus.app.model.document import available_inputs, build_document
from intus.engine.geometry import Geometry
from intus.engine.jobs import Progress
from intus.engine.labels import LabelMap, LabelTable
from intus.engine.study import Study


def test_build_document_resamples_off_grid_layers_in_advance(volume_study):
    g = volume_study.images[0].geometry
    shifted = Geometry(origin=g.origin + 3.0, spacing=g.spacing, direction=g.direction)
    lab = LabelMap(volume_study.labels[0].array.copy(), shifted, LabelTable.named("tissues"), name="shifted")
    volume_study.labels.append(lab)
    steps = []
    doc = build_document(volume_study, progress=Progress(lambda f, m: steps.append(m)))
    layer = doc.layers.by_name("shifted")
    assert layer.uid in doc.volume._cache  # prepared before reaching the GUI thread
    assert doc.volume.canonical(layer).shape == doc.volume.shape_c
    assert any("resampling" in s for s in steps)
    assert doc.dxa.empty


def test_available_inputs(volume_study, dxa_study):
    assert set(available_inputs(volume_study)) == {"mri", "mesh"}
    assert set(available_inputs(dxa_study)) == {"dxa"}
    assert available_inputs(Study()) == {}
