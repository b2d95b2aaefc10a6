"""The open document: a study, its layers and the two grid scenes (volume, DXA). Qt-free."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from intus.engine.jobs import CancelToken, Progress, no_progress
from intus.engine.study import Study

from .layers import (COLORMAPS, LABEL_STYLES, ImageLayer, LabelLayer, Layer, LayerList, MeshLayer, Signal,
                     layers_from_result, layers_from_study)
from .layers import MeshGroupLayer, prepare_drawing
from .scene import GridScene

#: layer attributes whose change is a change of the study (display settings are not saved)
SAVED_ATTRS = ("name", "color", "table")


@dataclass
class Document:
    """What the main window shows: ``study`` and the layers made from it; ``source_path``
    is the file or folder it was opened from (DICOM-SEG references it).

    ``revision`` counts the changes of the study (a layer added or removed, renamed,
    recoloured, a label map edited: :meth:`mark_modified`); ``modified`` is whether any
    happened since it was opened or saved (:meth:`mark_saved`); ``changed`` is emitted with
    no arguments on each."""

    study: Study
    layers: LayerList
    volume: GridScene
    dxa: GridScene
    source_path: Path | None = None
    revision: int = 0
    saved_revision: int = 0
    changed: Signal = field(default_factory=Signal, repr=False)

    def __post_init__(self) -> None:
        from intus.engine.measurements import Measurements

        #: rulers, angles, landmarks: the study's list, changed in place, with undo / redo
        self.measurements = Measurements(self.study.measurements)
        self.measurements.listeners.append(lambda _m: self.mark_modified())
        self.layers.added.connect(lambda _l, _i: self.mark_modified())
        self.layers.removed.connect(lambda _l: self.mark_modified())
        self.layers.layer_changed.connect(self._on_layer_changed)

    def _on_layer_changed(self, layer: Layer, attr: str) -> None:
        if attr in SAVED_ATTRS or (attr == "modified" and getattr(layer, "modified", False)):
            self.mark_modified()

    @property
    def modified(self) -> bool:
        return self.revision != self.saved_revision

    def mark_modified(self) -> None:
        self.revision += 1
        self.changed.emit()

    def mark_saved(self, revision: int) -> None:
        """The study as it was at ``revision`` is saved (later changes stay unsaved)."""
        self.saved_revision = revision
        self.changed.emit()

    def snapshot(self) -> Study:
        """The study as the layers show it now, to save: the study's item lists follow the
        layers (removed layers drop their items; names and mesh colours come from the
        layers), label maps are copied (edits during the save do not tear it); fits and the
        predictions still shown are kept (a prediction's removed meshes are not saved)."""
        from intus.engine.labels import LabelMap

        st = self.study
        images, labels, meshes, preds, kept = [], [], [], [], set()
        for layer in self.layers:
            pred = getattr(layer, "prediction", None)
            item = getattr(layer, "mesh", None) or getattr(layer, "labelmap", None) or getattr(layer, "image", None)
            if item is not None:
                item.name = layer.name
            if isinstance(layer, MeshLayer):
                layer.mesh.color = tuple(layer.color)
            for part in getattr(layer, "children", ()):  # a group's meshes (MeshGroupLayer)
                part.mesh.name, part.mesh.color = part.name, tuple(part.color)
            if getattr(layer, "fit_result", None) is not None:
                continue
            if pred is not None:
                kept.add(id(item))
                kept.update(id(m) for m in getattr(layer, "meshes", ()))  # a group's parts
                if pred not in preds:
                    preds.append(pred)
            elif isinstance(layer, MeshLayer):
                meshes.append(layer.mesh)
            elif isinstance(layer, MeshGroupLayer):
                meshes.extend(layer.meshes)
            elif isinstance(layer, LabelLayer):
                labels.append(layer.labelmap)
            elif isinstance(layer, ImageLayer) and layer.role == "volume":
                images.append(layer.image)
        st.images[:], st.labels[:], st.meshes[:], st.predictions[:] = images, labels, meshes, preds
        tables = {id(l.labelmap): l.table for l in self.layers.of_kind("labels")}
        copies = [LabelMap(lm.array.copy(), lm.geometry, tables[id(lm)], lm.name, dict(lm.provenance))
                  for lm in labels]
        for p in preds:
            p.keep = lambda obj, kept=frozenset(kept): id(obj) in kept
        st.view = {"layers": [layer_view(layer) for layer in self.layers]}
        return Study(st.name, list(images), copies, list(meshes), st.dxa, list(st.fits), list(preds),
                     dict(st.files), dict(st.provenance), dict(st.view), st.root,
                     measurements=list(st.measurements))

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
        pred = getattr(layer, "prediction", None)
        if getattr(layer, "fit_result", None) is not None:
            pass  # shows a fit of ``study.fits``: not an item of the study itself
        elif pred is not None:  # shows part of a prediction, an item of the study
            if pred not in st.predictions:
                st.predictions.append(pred)
        elif isinstance(layer, MeshLayer):
            st.meshes.append(layer.mesh)
        elif isinstance(layer, MeshGroupLayer):
            st.meshes.extend(layer.meshes)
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
        job that made the layers, then :meth:`add` each on the GUI thread. Mesh layers (and
        a group's parts) get their views' drawing caches here too (:func:`prepare_drawing`)."""
        progress = progress or no_progress()
        cancel = cancel or CancelToken()
        out = []
        for n, layer in enumerate(layers):
            cancel.raise_if_cancelled()
            progress(n / max(len(layers), 1), f"preparing {layer.name}")
            prepare_drawing(layer)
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
    layers = LayerList(apply_view(study_layers(study, progress.sub(0.0, 0.2), cancel), study.view))
    doc = Document(study, layers, GridScene(layers, "volume"), GridScene(layers, "dxa"))
    for layer in layers:
        prepare_drawing(layer)  # the views' mesh polydata, off the GUI thread
    todo = [(s, l) for s in (doc.volume, doc.dxa) for l in s.members() if not s.on_grid(l)]
    for n, (scene, layer) in enumerate(todo):
        cancel.raise_if_cancelled()
        progress(n / max(len(todo), 1), f"resampling {layer.name}")
        scene.store(layer, scene.precompute(layer))
    progress(1.0, "ready")
    return doc


#: what :func:`layer_view` keeps of each kind of layer, beside kind, name, visible, opacity
VIEW_ATTRS = {"image": ("colormap", "window", "level"), "labels": ("hidden", "style"), "mesh": ("outline",)}


def layer_view(layer: Layer) -> dict[str, Any]:
    """How ``layer`` is shown (JSON): kind, name, visibility, opacity and its kind's
    :data:`VIEW_ATTRS` (saved with the study, :attr:`Study.view`)."""
    out: dict[str, Any] = {"kind": layer.kind, "name": layer.name, "visible": layer.visible,
                           "opacity": layer.opacity}
    for a in VIEW_ATTRS.get(layer.kind, ()):
        v = getattr(layer, a)
        out[a] = sorted(v) if isinstance(v, frozenset) else v
    if getattr(layer, "children", None):  # a group of meshes: each part's own visibility
        out["visibility"] = list(layer.visibility)
    return out


def apply_view(layers: list[Layer], view: dict[str, Any]) -> list[Layer]:
    """``layers`` in the saved order of ``view["layers"]`` (:func:`layer_view`; matched by
    kind and name, in turn; layers it does not name follow in their order), shown as saved.
    A view that does not fit (an older or hand-edited study) changes nothing it cannot read."""
    saved = view.get("layers") if isinstance(view, dict) else None
    if not isinstance(saved, list):
        return layers
    todo, out = list(layers), []
    for entry in saved:
        if not isinstance(entry, dict):
            continue
        layer = next((l for l in todo if l.kind == entry.get("kind") and l.name == entry.get("name")), None)
        if layer is None:
            continue
        todo.remove(layer)
        out.append(layer)
        try:
            layer.visible = bool(entry.get("visible", layer.visible))
            layer.opacity = float(entry.get("opacity", layer.opacity))
            if getattr(layer, "children", None) and isinstance(entry.get("visibility"), list):
                layer.visibility = [bool(v) for v in entry["visibility"]]
            for a in VIEW_ATTRS.get(layer.kind, ()):
                if a not in entry:
                    continue
                v = entry[a]
                if (a == "colormap" and v not in COLORMAPS or a == "window" and not float(v) > 0
                        or a == "style" and v not in LABEL_STYLES):
                    continue
                setattr(layer, a, frozenset(int(x) for x in v) if a == "hidden" else
                        float(v) if a in ("window", "level") else bool(v) if a == "outline" else str(v))
        except (TypeError, ValueError):
            continue
    return out + todo


def study_layers(study: Study, progress: Progress | None = None,
                 cancel: CancelToken | None = None) -> list[Layer]:
    """Layers for every item of ``study`` (:func:`layers_from_study`), its fitted bodies side
    by side (each one's mesh, and its agreement with a DXA scan) and its predictions
    (:func:`prediction_layers`). Heavy for DXA fits: run it in a job."""
    layers = layers_from_study(study)
    if study.fits:
        from .fitting.layers import add_fit_layers

        add_fit_layers(layers, study, progress, cancel)
    out = list(layers)
    for pred in study.predictions:
        out += prediction_layers(pred)
    return out


def prediction_layers(pred: Any) -> list[Layer]:
    """Layers of every mesh, label map and image of a :class:`~engine.prediction.Prediction`'s
    result, each carrying ``prediction`` (so that it is saved as part of it)."""
    layers = layers_from_result(pred.result)
    for layer in layers:
        layer.prediction = pred
    return layers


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
