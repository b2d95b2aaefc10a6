"""The open document: a study, its layers and the two grid scenes (volume, DXA). Qt-free."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from intus.engine.jobs import CancelToken, Progress, no_progress
from intus.engine.study import Study

from .layers import ImageLayer, LabelLayer, Layer, LayerList, MeshLayer, layers_from_study
from .scene import GridScene


@dataclass
class Document:
    """What the main window shows: ``study`` and the layers made from it; ``source_path``
    is the file or folder it was opened from (DICOM-SEG references it)."""

    study: Study
    layers: LayerList
    volume: GridScene
    dxa: GridScene
    source_path: Path | None = None

    @classmethod
    def empty(cls) -> "Document":
        layers = LayerList()
        return cls(Study(name="(empty)"), layers, GridScene(layers, "volume"), GridScene(layers, "dxa"))

    def scene_of(self, layer: Layer) -> GridScene | None:
        return {"volume": self.volume, "dxa": self.dxa}.get(layer.space)

    def add(self, layer: Layer, prepared: Any = None) -> Layer:
        """Add ``layer`` (and its item to the study); ``prepared`` is a resampled array from
        :meth:`GridScene.precompute` computed off the GUI thread."""
        st = self.study
        if isinstance(layer, MeshLayer):
            st.meshes.append(layer.mesh)
        elif isinstance(layer, LabelLayer):
            st.labels.append(layer.labelmap)
        elif isinstance(layer, ImageLayer) and layer.role == "volume":
            st.images.append(layer.image)
        self.layers.append(layer)
        scene = self.scene_of(layer)
        if scene is not None and prepared is not None and scene.reference is not layer:
            scene.store(layer, prepared)
        return layer


def build_document(study: Study, progress: Progress | None = None,
                   cancel: CancelToken | None = None) -> Document:
    """Layers and scenes for ``study``, with every layer off the reference grid already
    resampled (heavy work: run it in a job)."""
    progress = progress or no_progress()
    cancel = cancel or CancelToken()
    progress(0.0, "preparing layers")
    layers = layers_from_study(study)
    if study.fits:  # the latest fitted body: its mesh, and its agreement with a DXA scan
        from .fitting.layers import add_fit_layers

        add_fit_layers(layers, study, progress.sub(0.0, 0.2), cancel)
    doc = Document(study, layers, GridScene(layers, "volume"), GridScene(layers, "dxa"))
    todo = [(s, l) for s in (doc.volume, doc.dxa) for l in s.members() if not s.on_grid(l)]
    for n, (scene, layer) in enumerate(todo):
        cancel.raise_if_cancelled()
        progress(n / max(len(todo), 1), f"resampling {layer.name}")
        scene.store(layer, scene.precompute(layer))
    progress(1.0, "ready")
    return doc


def available_inputs(study: Study) -> dict[str, Any]:
    """Predictor inputs (kinds of :data:`engine.predictors.INPUT_KINDS`) the study offers."""
    out: dict[str, Any] = {}
    if study.dxa is not None:
        out["dxa"] = study.dxa
    if study.images:
        out["mri"] = study.images[0]
    if study.meshes:
        out["mesh"] = study.meshes[0]
    body = study.provenance.get("fitted_body") if isinstance(study.provenance, dict) else None
    if study.fits:  # the latest fit (DxaFit / PointFit / MeshFit: model_name, shape, pose, vertices...)
        body = study.fits[-1].fit
    if body is not None:
        out["fitted_body"] = body
    return out
