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
        if getattr(layer, "fit_result", None) is not None:
            pass  # shows a fit of ``study.fits``: not an item of the study itself
        elif isinstance(layer, MeshLayer):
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

    def prepare(self, layers: list[Layer], progress: Progress | None = None,
                cancel: CancelToken | None = None) -> list[tuple[Layer, Any]]:
        """``(layer, prepared)`` for new layers: each resampled onto its scene's grid
        (:meth:`GridScene.precompute`; ``None`` where nothing is to do). Heavy: run it in the
        job that made the layers, then :meth:`add` each on the GUI thread."""
        progress = progress or no_progress()
        cancel = cancel or CancelToken()
        out = []
        for n, layer in enumerate(layers):
            cancel.raise_if_cancelled()
            progress(n / max(len(layers), 1), f"preparing {layer.name}")
            sc = self.scene_of(layer)
            out.append((layer, sc.precompute(layer) if sc is not None and not sc.empty else None))
        return out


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


def input_candidates(study: Study, kind: str) -> list[tuple[str, Any]]:
    """``(label, value)`` of every item of ``study`` that can be a predictor input of
    ``kind`` (:mod:`engine.kinds`; old names accepted), the default first: ``body_fit`` --
    the fits' :class:`~engine.fitting.base.BodyFit` objects, latest first (a study without
    fits may carry a body given by its shape alone in ``provenance["fitted_body"]``);
    ``dxa`` -- the DXA scan; ``mri`` -- the 3-D images; ``image`` -- every image; ``mesh``
    -- the meshes."""
    from intus.engine.kinds import BODY_FIT, DXA, IMAGE, MESH, MRI, canonical

    k = canonical(kind)
    if k == BODY_FIT:
        out = [(r.name, r.fit) for r in reversed(study.fits)]
        body = study.provenance.get("fitted_body") if isinstance(study.provenance, dict) else None
        if not out and body is not None:
            out.append(("fitted body (study provenance)", body))
        return out
    if k == DXA:
        return [] if study.dxa is None else [(f"DXA scan ({study.dxa.soft.name})", study.dxa)]
    if k == MRI:
        return [(im.name, im) for im in study.images if not im.is_2d]
    if k == IMAGE:
        return [(im.name, im) for im in study.images]
    assert k == MESH
    return [(m.name, m) for m in study.meshes]


def available_inputs(study: Study, keys: tuple[str, ...] = ("dxa", "mri", "mesh", "fitted_body")) -> dict[str, Any]:
    """The default predictor input of each kind key the study offers
    (:func:`input_candidates`' first)."""
    out: dict[str, Any] = {}
    for key in keys:
        found = input_candidates(study, key)
        if found:
            out[key] = found[0][1]
    return out
