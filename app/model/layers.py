"""The layer model of the viewer: Qt-free objects with a tiny observer.

A :class:`LayerList` holds the layers of the open study in drawing order (bottom first).
Views and panels subscribe to :attr:`Layer.changed` / :class:`LayerList` signals; nothing
here imports Qt or VTK, so the model is testable headless.

``space`` says where a layer is drawn: ``"volume"`` (the linked slice views), ``"dxa"``
(the 2-D DXA view) or ``"world"`` (meshes: the 3-D view only).
"""
from __future__ import annotations

import itertools
import logging
from typing import Any, Callable, Iterator

import numpy as np
from numpy.typing import NDArray

from intus.engine.dxa import DxaScan
from intus.engine.geometry import Geometry
from intus.engine.image import Image
from intus.engine.labels import LabelMap, LabelTable
from intus.engine.mesh import Mesh
from intus.engine.study import Study

log = logging.getLogger(__name__)

_MISSING = object()
_uids = itertools.count(1)

#: colour maps offered for image layers (see :func:`app.model.render.compose.colormap_lut`)
COLORMAPS = ("gray", "inverted", "hot", "bone", "jet", "viridis")


class Signal:
    """A minimal observer: ``connect(fn)``, ``disconnect(fn)``, ``emit(*args)``."""

    def __init__(self) -> None:
        self._slots: list[Callable[..., Any]] = []

    def connect(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        if fn not in self._slots:
            self._slots.append(fn)
        return fn

    def disconnect(self, fn: Callable[..., Any]) -> None:
        try:
            self._slots.remove(fn)
        except ValueError:
            pass

    def emit(self, *args: Any) -> None:
        for fn in list(self._slots):
            fn(*args)


class Layer:
    """Base layer: ``name``, ``visible``, ``opacity`` (0..1). Setting a watched attribute
    emits ``changed(layer, attribute_name)``."""

    kind = "layer"
    _watched: tuple[str, ...] = ("name", "visible", "opacity")

    def __init__(self, name: str, *, visible: bool = True, opacity: float = 1.0,
                 space: str = "volume") -> None:
        object.__setattr__(self, "changed", Signal())
        self.uid = next(_uids)
        self.space = space
        self.name = name
        self.visible = bool(visible)
        self.opacity = float(opacity)

    def __setattr__(self, key: str, value: Any) -> None:
        old = self.__dict__.get(key, _MISSING)
        object.__setattr__(self, key, value)
        if key in self._watched and old is not _MISSING and not _same(old, value):
            self.changed.emit(self, key)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.uid} {self.name!r} space={self.space}>"


def _same(a: Any, b: Any) -> bool:
    if a is b:
        return True
    try:
        return bool(a == b)
    except (ValueError, TypeError):
        return False


class ImageLayer(Layer):
    """A scalar image drawn through a window/level and a colour map.

    ``role`` is ``"volume"``, ``"dxa_bone"`` or ``"dxa_soft"`` (or a predictor's overlay:
    ``"overlay"``, ``"dxa_overlay"``, :func:`result_image_layer`). ``window``/``level`` are in
    the image's intensity units.
    """

    kind = "image"
    _watched = Layer._watched + ("colormap", "window", "level")

    def __init__(self, image: Image, *, role: str = "volume", colormap: str = "gray",
                 visible: bool = True, opacity: float = 1.0, space: str | None = None) -> None:
        self.image = image
        self.role = role
        sample = _sample(image.array)
        finite = sample[np.isfinite(sample)] if sample.dtype.kind == "f" else sample
        if finite.size:
            self.value_range = (float(np.nanmin(image.array)), float(np.nanmax(image.array)))
            p1, p99 = np.percentile(finite, [1.0, 99.0])
        else:
            self.value_range, p1, p99 = (0.0, 1.0), 0.0, 1.0
        if p99 <= p1:
            p1, p99 = self.value_range
        if p99 <= p1:
            p99 = p1 + 1.0
        self.auto_window = (float(p99 - p1), float((p99 + p1) / 2.0))
        if image.rgb:  # RGB: the full 0..255 on every channel (as napari)
            self.auto_window = (255.0, 127.5)
        super().__init__(image.name, visible=visible, opacity=opacity,
                         space=space or ("dxa" if role.startswith("dxa") else "volume"))
        self.colormap = colormap
        self.window, self.level = self.auto_window

    @property
    def geometry(self) -> Geometry:
        return self.image.geometry

    @property
    def array(self) -> NDArray:
        return self.image.array

    @property
    def modality(self) -> str:
        return self.image.modality or ""

    def set_window_level(self, window: float, level: float) -> None:
        """Set both at once (one ``changed`` event for ``window`` and one for ``level``)."""
        self.window = max(float(window), 1e-6)
        self.level = float(level)

    def reset_window(self) -> None:
        self.set_window_level(*self.auto_window)

    def percentile_window(self, lo_pct: float, hi_pct: float) -> tuple[float, float]:
        """(window, level) spanning the ``lo_pct``..``hi_pct`` percentiles of the finite
        intensities (a strided sample of at most ~1e6 voxels), in the image's units.
        Cached per (lo_pct, hi_pct): the image's voxels do not change under a layer."""
        cache = self.__dict__.setdefault("_pct_windows", {})
        key = (float(lo_pct), float(hi_pct))
        if key not in cache:
            sample = _sample(self.image.array).astype(np.float64, copy=False)
            finite = sample[np.isfinite(sample)]
            lo, hi = ((float(v) for v in np.percentile(finite, key)) if finite.size else (0.0, 0.0))
            cache[key] = (hi - lo, (hi + lo) / 2.0) if hi > lo else self.auto_window
        return cache[key]

    @property
    def limits(self) -> tuple[float, float]:
        """(low, high) intensities mapped to the ends of the colour map."""
        return (self.level - self.window / 2.0, self.level + self.window / 2.0)


#: how a label map layer can be drawn in the slice views
LABEL_STYLES = ("filled", "outline")


class LabelLayer(Layer):
    """A label map drawn with its table colours; value 0 is transparent.

    ``hidden`` is the set of label values not drawn; ``modified`` says the label map holds
    edits not saved yet (the layer list shows a ``*``).
    """

    kind = "labels"
    _watched = Layer._watched + ("hidden", "table", "modified", "style")

    def __init__(self, labelmap: LabelMap, *, visible: bool = True, opacity: float = 0.5,
                 space: str | None = None) -> None:
        self.labelmap = labelmap
        counts = np.bincount(labelmap.array.ravel(), minlength=256)
        self.present = frozenset(int(v) for v in np.nonzero(counts)[0] if v)
        table = labelmap.table
        if len(table) == 0 or any(table.by_value(v) is None for v in self.present):
            known = {lab.value for lab in table}
            extra = LabelTable.default_for(sorted(self.present - known))
            table = LabelTable(list(table) + list(extra))
        super().__init__(labelmap.name, visible=visible, opacity=opacity,
                         space=space or ("dxa" if labelmap.shape[0] == 1 else "volume"))
        self.table = table
        self.hidden: frozenset[int] = frozenset()
        self.modified = False
        #: how the slice views draw it: ``"filled"`` (at the layer opacity) or ``"outline"``
        #: (each label's one-pixel edge, opaque); one of :data:`LABEL_STYLES`
        self.style = "filled"

    @property
    def geometry(self) -> Geometry:
        return self.labelmap.geometry

    @property
    def array(self) -> NDArray[np.uint8]:
        return self.labelmap.array

    def set_label_visible(self, value: int, visible: bool) -> None:
        h = set(self.hidden)
        (h.discard if visible else h.add)(int(value))
        self.hidden = frozenset(h)

    def colors(self) -> NDArray[np.uint8]:
        """(256, 3) RGB lookup table of the label colours."""
        return self.table.lut()

    def alphas(self) -> NDArray[np.uint8]:
        """(256,) alpha lookup (0..255) from the layer opacity; 0 and hidden values are 0."""
        a = np.zeros(256, dtype=np.uint8)
        a[[lab.value for lab in self.table]] = int(round(255 * min(max(self.opacity, 0.0), 1.0)))
        a[0] = 0
        if self.hidden:
            a[list(self.hidden)] = 0
        return a


def legend_entries(layer: Layer) -> list[tuple[str, tuple[int, int, int]]]:
    """``(label name, RGB)`` of the labels a view's legend lists for ``layer``: an agreement
    map (a label map whose provenance method or name says "agreement": a fitted body against
    the DXA skin mask, a skeleton against the bone mask), its labels not hidden; else []."""
    lm = getattr(layer, "labelmap", None)
    if lm is None:
        return []
    method = str((lm.provenance or {}).get("method", "")) if isinstance(lm.provenance, dict) else ""
    if "agreement" not in method.lower() and not layer.name.lower().endswith("agreement"):
        return []
    hidden = getattr(layer, "hidden", frozenset())
    present = getattr(layer, "present", None)
    return [(lab.name, tuple(lab.color)) for lab in layer.table  # type: ignore[attr-defined]
            if lab.value not in hidden and (not present or lab.value in present)]


#: mesh names that get their outline drawn in the slice views by default (bones, fitted bodies)
OUTLINE_WORDS = ("bone", "skeleton", "body fit", "fitted")


def default_outline(name: str) -> bool:
    """Whether a mesh called ``name`` is outlined in the slice views by default."""
    n = name.lower()
    return any(w in n for w in OUTLINE_WORDS)


class MeshLayer(Layer):
    """A surface mesh drawn in the 3-D view; ``color`` is RGB 0..255. ``outline``: also drawn
    as its intersection contour in the slice views and its projected outline on the DXA view
    (:mod:`app.views.mesh_outline`); default :func:`default_outline` of the name."""

    kind = "mesh"
    _watched = Layer._watched + ("color", "outline")

    def __init__(self, mesh: Mesh, *, visible: bool = True, opacity: float = 1.0,
                 outline: bool | None = None) -> None:
        self.mesh = mesh
        #: the :class:`MeshGroupLayer` this mesh is a part of (None: a layer of its own)
        self.group: MeshGroupLayer | None = None
        #: drawing caches the views build off the GUI thread (:func:`prepare_drawing`)
        self.cache: dict[str, Any] = {}
        super().__init__(mesh.name, visible=visible, opacity=opacity, space="world")
        self.color = tuple(int(c) for c in mesh.color)
        self.outline = default_outline(mesh.name) if outline is None else bool(outline)

    @property
    def drawn(self) -> bool:
        """Whether it is shown: visible, and so is its group (if any)."""
        return bool(self.visible and (self.group is None or self.group.visible))

    @property
    def drawn_opacity(self) -> float:
        """Its opacity times its group's (0..1)."""
        return float(self.opacity) * (1.0 if self.group is None else float(self.group.opacity))


class MeshGroupLayer(Layer):
    """Many meshes shown as one layer (a prediction's bones): ``children`` are
    :class:`MeshLayer` objects (not in the :class:`LayerList` themselves) with their own
    visibility, colour and outline; the group's ``visible`` / ``opacity`` apply on top.

    A child's change is emitted by the group as ``changed(child, attribute)``, so a layer
    list forwards it as ``layer_changed(child, attribute)`` (``child.group`` is the group).
    What is saved is plain: :attr:`meshes` (the :class:`~engine.mesh.Mesh` objects, their
    names) and :attr:`visibility`.
    """

    kind = "mesh_group"

    def __init__(self, name: str, meshes: list[Mesh], *, visible: bool = True, opacity: float = 1.0,
                 outline: bool | None = None) -> None:
        super().__init__(name, visible=visible, opacity=opacity, space="world")
        self.children: list[MeshLayer] = []
        for m in meshes:
            child = MeshLayer(m, outline=outline)
            child.group = self
            child.changed.connect(self._child_changed)
            self.children.append(child)

    def _child_changed(self, child: Layer, attr: str) -> None:
        self.changed.emit(child, attr)

    @property
    def meshes(self) -> list[Mesh]:
        return [c.mesh for c in self.children]

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.children]

    @property
    def visibility(self) -> list[bool]:
        """Each part's own visibility, in the order of :attr:`meshes`."""
        return [bool(c.visible) for c in self.children]

    @visibility.setter
    def visibility(self, flags: list[bool]) -> None:
        for c, v in zip(self.children, flags):
            c.visible = bool(v)

    def set_all_visible(self, visible: bool) -> None:
        """Show (``True``) or hide every part; the group itself is shown when showing all."""
        for c in self.children:
            c.visible = bool(visible)
        if visible:
            self.visible = True

    def hide_all(self) -> None:
        self.set_all_visible(False)

    def show_all(self) -> None:
        self.set_all_visible(True)

    def child(self, name: str) -> MeshLayer:
        for c in self.children:
            if c.name == name:
                return c
        raise KeyError(name)


#: functions ``fn(mesh_layer)`` that views register to fill ``MeshLayer.cache`` with what
#: they draw (VTK polydata, ...); :func:`prepare_drawing` runs them, off the GUI thread
DRAWING_PREPARERS: list[Callable[[MeshLayer], None]] = []


def mesh_members(layer: Layer) -> list[MeshLayer]:
    """The mesh layers ``layer`` draws: itself (a mesh), its children (a group), or none."""
    if isinstance(layer, MeshGroupLayer):
        return list(layer.children)
    return [layer] if isinstance(layer, MeshLayer) else []


def prepare_drawing(layer: Layer) -> None:
    """Build the views' drawing caches of ``layer``'s meshes (:data:`DRAWING_PREPARERS`).
    Thread-safe for a layer not yet shown: run it in the job that made the layer."""
    for m in mesh_members(layer):
        for fn in list(DRAWING_PREPARERS):
            try:
                fn(m)
            except Exception:  # a cache is an optimisation: the view builds it itself
                log.exception("preparing the drawing of %s failed", m.name)


class LayerList:
    """Layers in drawing order. Signals: ``added(layer, index)``, ``removed(layer)``,
    ``layer_changed(layer, attribute)``."""

    def __init__(self, layers: list[Layer] | None = None) -> None:
        self._layers: list[Layer] = []
        self.added = Signal()
        self.removed = Signal()
        self.layer_changed = Signal()
        for layer in layers or []:
            self.append(layer)

    def __iter__(self) -> Iterator[Layer]:
        return iter(list(self._layers))

    def __len__(self) -> int:
        return len(self._layers)

    def __getitem__(self, i: int) -> Layer:
        return self._layers[i]

    def index(self, layer: Layer) -> int:
        return self._layers.index(layer)

    def append(self, layer: Layer) -> Layer:
        self._layers.append(layer)
        layer.changed.connect(self._forward)
        self.added.emit(layer, len(self._layers) - 1)
        return layer

    def remove(self, layer: Layer) -> None:
        self._layers.remove(layer)
        layer.changed.disconnect(self._forward)
        self.removed.emit(layer)

    def by_name(self, name: str) -> Layer:
        for layer in self._layers:
            if layer.name == name:
                return layer
        raise KeyError(name)

    def of_kind(self, kind: str, space: str | None = None) -> list[Layer]:
        return [l for l in self._layers if l.kind == kind and (space is None or l.space == space)]

    def meshes(self) -> list[MeshLayer]:
        """Every mesh layer drawn, group children included (:func:`mesh_members`), in order."""
        return [m for layer in self._layers for m in mesh_members(layer)]

    def _forward(self, layer: Layer, attr: str) -> None:
        self.layer_changed.emit(layer, attr)


def _sample(a: NDArray, max_values: int = 1_000_000) -> NDArray:
    """A strided sample of ``a`` (flattened) of at most about ``max_values`` values."""
    flat = a.reshape(-1)
    step = max(1, flat.size // max_values)
    return flat[::step]


#: meshes of phantom studies written before their provenance listed the truth layers
PHANTOM_TRUTH_MESHES = ("Body (MRI)", "Bones (MRI)")


def is_truth(layer: Layer, study: Study | None = None) -> bool:
    """Whether ``layer`` shows ground truth: its name says "truth", its label map's
    provenance says "ground truth", or ``study`` lists it in ``provenance["truth_layers"]``
    (a phantom; older phantoms, whose ``files`` hold ``truth_phantom``: their body and
    bones meshes)."""
    if "truth" in layer.name.lower():
        return True
    lm = getattr(layer, "labelmap", None)
    if lm is not None and "ground truth" in str((lm.provenance or {}).get("method", "")).lower():
        return True
    if study is None or layer.kind not in ("labels", "mesh"):
        return False
    prov = study.provenance if isinstance(study.provenance, dict) else {}
    listed = prov.get("truth_layers")
    if isinstance(listed, list):
        return layer.name in listed
    return layer.kind == "mesh" and "truth_phantom" in (study.files or {}) and layer.name in PHANTOM_TRUTH_MESHES


def majority_space(layers: Any, study: Study | None = None) -> str:
    """``"volume"`` or ``"dxa"``: where most of a study's own data lies, the view it opens
    on. Counted: images (a DXA bone / soft pair is one scan), label maps and meshes, not
    ground truth (:func:`is_truth`); a tie goes to the volume (an MRI holds far more)."""
    count = {"volume": 0, "dxa": 0}
    for layer in layers:
        if is_truth(layer, study) or getattr(layer, "role", "") == "dxa_soft":
            continue
        space = getattr(layer, "space", "volume")
        count["dxa" if space == "dxa" else "volume"] += 1
    return "dxa" if count["dxa"] > count["volume"] else "volume"


def layers_from_study(study: Study) -> LayerList:
    """Layers for every item of ``study``: images, the DXA pair, label maps, meshes. Ground
    truth (:func:`is_truth`) starts hidden, its meshes in the truth colour
    (:data:`engine.colours.TRUTH`); a study's saved layer display overrides both."""
    from intus.engine.colours import TRUTH

    layers = LayerList()
    for img in study.images:
        layers.append(ImageLayer(img))
    if study.dxa is not None:
        for layer in dxa_layers(study.dxa):
            layers.append(layer)
    for lab in study.labels:
        layers.append(LabelLayer(lab))
    for m in study.meshes:
        layers.append(MeshLayer(m))
    for layer in layers:
        if is_truth(layer, study):
            layer.visible = False
            if layer.kind == "mesh":
                layer.color = TRUTH
    return layers


def dxa_layers(dxa: DxaScan) -> list[ImageLayer]:
    """The bone and soft-tissue image layers of a DXA scan."""
    bone = ImageLayer(dxa.bone, role="dxa_bone")
    soft = ImageLayer(dxa.soft, role="dxa_soft")
    if bone.name == soft.name:
        bone.name, soft.name = "DXA bone", "DXA soft tissue"
    return [bone, soft]


def result_image_layer(image: Image) -> ImageLayer:
    """The layer of an image a predictor returned. ``image.metadata["display"]`` (optional,
    a dict) styles it as an overlay: ``colormap`` (one of :data:`COLORMAPS`), ``opacity``
    (0..1), ``visible`` (default True) and ``space`` (``"dxa"``: drawn over the DXA, e.g. a
    projected thickness map); such overlays take the role ``"overlay"`` / ``"dxa_overlay"``
    (not a scan of the study)."""
    hint = image.metadata.get("display") if isinstance(image.metadata, dict) else None
    if not isinstance(hint, dict):
        return ImageLayer(image)
    cmap = hint.get("colormap") if hint.get("colormap") in COLORMAPS else "gray"
    opacity = min(max(float(hint.get("opacity", 1.0)), 0.0), 1.0)
    role = "dxa_overlay" if hint.get("space") == "dxa" else "overlay"
    return ImageLayer(image, role=role, colormap=cmap, opacity=opacity, visible=bool(hint.get("visible", True)))


def layers_from_result(result: Any) -> list[Layer]:
    """Layers for every mesh, label map or image found in a predictor result (nested
    dicts, lists and tuples are searched). A list or tuple of several meshes becomes one
    :class:`MeshGroupLayer` named after its key (``bone_meshes`` -> "bone meshes"); images
    go through :func:`result_image_layer` (overlay hints)."""
    out: list[Layer] = []

    def walk(v: Any, bones: bool = False, key: str = "meshes") -> None:
        if isinstance(v, (list, tuple)) and len(v) > 1 and all(isinstance(x, Mesh) for x in v):
            out.append(MeshGroupLayer(key.replace("_", " "), list(v), outline=True if bones else None))
        elif isinstance(v, Mesh):
            out.append(MeshLayer(v, outline=True if bones else None))  # bone meshes: outlined
        elif isinstance(v, LabelMap):
            out.append(LabelLayer(v))
        elif isinstance(v, Image):
            out.append(result_image_layer(v))
        elif isinstance(v, dict):
            for k, x in v.items():
                walk(x, bones or "bone" in str(k).lower(), str(k))
        elif isinstance(v, (list, tuple)):
            for x in v:
                walk(x, bones, key)

    walk(result)
    return out
