"""The 3-D view: meshes (per-layer colour and opacity), the three slice planes placed in
the world, and optional volume rendering of the current image. Trackball camera; the
world frame is LPS mm and the camera starts looking at the patient's front (patient left
on screen right, superior up)."""
from __future__ import annotations

import logging
import os

import numpy as np
import vtkmodules.vtkRenderingFreeType  # noqa: F401
from vtkmodules.vtkInteractionStyle import vtkInteractorStyleTrackballCamera
from vtkmodules.vtkRenderingCore import vtkActor, vtkImageActor, vtkPolyDataMapper, vtkRenderer, vtkTextActor

from ..model.layers import DRAWING_PREPARERS, ImageLayer, Layer, LayerList, MeshLayer, mesh_members
from ..model.scene import CursorMoved, DataChanged, GridScene, LayerChanged, LayersChanged, ReferenceChanged, SceneEvent
from .base import LAZY_RENDER_3D_MAX_MS, LAZY_RENDER_3D_MS, VtkView
from .vtk_utils import mesh_to_polydata, to_vtk_matrix

log = logging.getLogger(__name__)

#: volume rendering works on at most this many voxels along each axis (strided)
VOLUME_MAX_DIM = 256


def prepare_polydata(layer: MeshLayer) -> None:
    """The 3-D view's polydata of ``layer`` (points, faces, normals) into ``layer.cache``;
    run off the GUI thread for new layers (:func:`app.model.layers.prepare_drawing`)."""
    layer.cache["polydata"] = (id(layer.mesh), mesh_to_polydata(layer.mesh))


DRAWING_PREPARERS.append(prepare_polydata)


class VolumeView(VtkView):
    """3-D view of a layer list's meshes and of a volume scene's slices / current image."""

    def __init__(self, parent=None) -> None:
        super().__init__(parent, lazy_ms=LAZY_RENDER_3D_MS, lazy_max_ms=LAZY_RENDER_3D_MAX_MS)
        self.setMinimumSize(120, 120)
        self.renderer = vtkRenderer()
        self.renderer.SetBackground(0.10, 0.11, 0.14)
        self.renderer.SetBackground2(0.28, 0.30, 0.36)
        self.renderer.GradientBackgroundOn()
        self.GetRenderWindow().AddRenderer(self.renderer)
        self._style = vtkInteractorStyleTrackballCamera()
        self._Iren.SetInteractorStyle(self._style)
        self.layers: LayerList | None = None
        self.scene: GridScene | None = None
        self.mesh_actors: dict[int, vtkActor] = {}
        self.slice_actors: dict[str, vtkImageActor] = {}
        self._slice_views: dict[str, object] = {}
        self.show_slices = True
        self.volume_rendering = False
        self.volume_layer: ImageLayer | None = None
        self._volume = None
        self._volume_tf = None
        self._needs_camera_reset = True
        t = vtkTextActor()
        t.GetPositionCoordinate().SetCoordinateSystemToNormalizedViewport()
        t.SetPosition(0.01, 0.99)
        t.GetTextProperty().SetVerticalJustification(2)
        t.GetTextProperty().SetFontSize(13)
        t.GetTextProperty().BoldOn()
        t.SetInput("3-D")
        self.renderer.AddViewProp(t)

    # -- model -------------------------------------------------------------------------------
    def set_document(self, layers: LayerList, scene: GridScene) -> None:
        if self.layers is not None:
            self.layers.added.disconnect(self._on_added)
            self.layers.removed.disconnect(self._on_removed)
            self.layers.layer_changed.disconnect(self._on_layer_changed)
        if self.scene is not None:
            self.scene.changed.disconnect(self._on_scene)
        for actor in self.mesh_actors.values():
            self.renderer.RemoveActor(actor)
        self.mesh_actors.clear()
        self._drop_volume()
        self.layers, self.scene = layers, scene
        layers.added.connect(self._on_added)
        layers.removed.connect(self._on_removed)
        layers.layer_changed.connect(self._on_layer_changed)
        scene.changed.connect(self._on_scene)
        for m in layers.meshes():
            self._add_mesh(m)
        self._update_slices()
        if self.volume_rendering:
            self._build_volume()
        self.reset_camera()
        self.request_render()

    def shutdown(self) -> None:
        if self.layers is not None:
            self.layers.added.disconnect(self._on_added)
            self.layers.removed.disconnect(self._on_removed)
            self.layers.layer_changed.disconnect(self._on_layer_changed)
        if self.scene is not None:
            self.scene.changed.disconnect(self._on_scene)
        super().shutdown()

    def attach_slice_view(self, view) -> None:
        """Show ``view``'s slice image (shared ``vtkImageData``) at its place in the world."""
        actor = vtkImageActor()
        actor.GetMapper().SetInputData(view.image_data)
        actor.InterpolateOff()
        actor.ForceOpaqueOn()  # RGBA with alpha 255: skip the translucent pass
        actor.PickableOff()
        self.renderer.AddActor(actor)
        self.slice_actors[view.orientation] = actor
        self._slice_views[view.orientation] = view
        view.slice_changed.connect(lambda _i, o=view.orientation: self._update_slice(o))
        self._update_slice(view.orientation)

    def _on_added(self, layer: Layer, index: int) -> None:
        members = mesh_members(layer)
        if members:
            first = not self.mesh_actors
            for m in members:
                self._add_mesh(m)
            if first:
                self.reset_camera()
            self.request_render()

    def _on_removed(self, layer: Layer) -> None:
        for m in mesh_members(layer):
            actor = self.mesh_actors.pop(m.uid, None)
            if actor is not None:
                self.renderer.RemoveActor(actor)
        if layer is self.volume_layer:
            self._drop_volume()
        self.request_render()

    def _on_layer_changed(self, layer: Layer, attr: str) -> None:
        actor = self.mesh_actors.get(layer.uid)
        if actor is not None:
            self._style_mesh(actor, layer)  # type: ignore[arg-type]
        elif layer.kind == "mesh_group":  # its visibility / opacity: every part
            for m in mesh_members(layer):
                if m.uid in self.mesh_actors:
                    self._style_mesh(self.mesh_actors[m.uid], m)
        elif layer is self.volume_layer and attr in ("window", "level", "visible"):
            self._update_volume_tf()
        self.request_render()

    def _on_scene(self, ev: SceneEvent) -> None:
        if isinstance(ev, (CursorMoved, DataChanged)):  # the slice planes follow through their views' slice_changed
            return
        if isinstance(ev, LayerChanged):  # a slice-layer attribute: the slice images change with their views
            self.request_render(lazy=True)
            return
        if isinstance(ev, ReferenceChanged):
            self._update_slices()
            if self.volume_rendering:
                self._build_volume()
            self.reset_camera()
        elif isinstance(ev, LayersChanged) and self.volume_rendering and self.volume_layer is None:
            self._build_volume()
        self.request_render()

    # -- meshes ------------------------------------------------------------------------------
    def _add_mesh(self, layer: MeshLayer) -> None:
        mapper = vtkPolyDataMapper()
        got = layer.cache.get("polydata")  # built off the GUI thread (prepare_polydata)
        mapper.SetInputData(got[1] if got is not None and got[0] == id(layer.mesh) else mesh_to_polydata(layer.mesh))
        mapper.ScalarVisibilityOff()
        actor = vtkActor()
        actor.SetMapper(mapper)
        actor.GetProperty().SetInterpolationToPhong()
        actor.GetProperty().SetSpecular(0.2)
        self._style_mesh(actor, layer)
        self.renderer.AddActor(actor)
        self.mesh_actors[layer.uid] = actor

    @staticmethod
    def _style_mesh(actor: vtkActor, layer: MeshLayer) -> None:
        p = actor.GetProperty()
        p.SetColor(*(c / 255.0 for c in layer.color))
        p.SetOpacity(layer.drawn_opacity)
        actor.SetVisibility(bool(layer.drawn and layer.drawn_opacity > 0))

    # -- slices in 3-D -----------------------------------------------------------------------
    def set_show_slices(self, on: bool) -> None:
        self.show_slices = bool(on)
        self._update_slices()
        self.request_render()

    def _update_slices(self) -> None:
        for o in self.slice_actors:
            self._update_slice(o)

    def _update_slice(self, orientation: str) -> None:
        actor = self.slice_actors[orientation]
        sc = self.scene
        view = self._slice_views[orientation]
        ok = self.show_slices and sc is not None and not sc.empty and view.scene is sc and view.index >= 0
        actor.SetVisibility(bool(ok))
        if ok:
            actor.SetUserMatrix(to_vtk_matrix(sc.plane_matrix(orientation, view.index)))
        self.request_render(lazy=True)

    # -- volume rendering ----------------------------------------------------------------------
    def set_volume_rendering(self, on: bool) -> None:
        """Volume-render the scene's top image layer (transfer function from its window/level)."""
        self.volume_rendering = bool(on)
        if on:
            self._build_volume()
        else:
            self._drop_volume()
        self.request_render()

    def _drop_volume(self) -> None:
        if self._volume is not None:
            self.renderer.RemoveVolume(self._volume)
        self._volume = self._volume_tf = None
        self.volume_layer = None

    def _build_volume(self) -> None:
        from vtkmodules.util.numpy_support import numpy_to_vtk
        import vtkmodules.vtkRenderingVolumeOpenGL2  # noqa: F401
        from vtkmodules.vtkCommonDataModel import vtkImageData, vtkPiecewiseFunction
        from vtkmodules.vtkRenderingCore import vtkColorTransferFunction, vtkVolume, vtkVolumeProperty

        self._drop_volume()
        sc = self.scene
        imgs = [] if sc is None else [l for l in sc.members() if l.kind == "image"]
        if not imgs:
            return
        layer: ImageLayer = imgs[-1]  # type: ignore[assignment]
        a = layer.array
        steps = [max(1, int(np.ceil(n / VOLUME_MAX_DIM))) for n in a.shape[:3]]
        a = np.ascontiguousarray(a[::steps[0], ::steps[1], ::steps[2]])
        if a.ndim == 4:  # an RGB image: rendered by its luminance
            from intus.engine.image import luminance
            a = luminance(a)
        if a.dtype not in (np.uint8, np.int16, np.uint16, np.float32):
            a = a.astype(np.float32)
        img = vtkImageData()
        img.SetDimensions(a.shape[2], a.shape[1], a.shape[0])
        arr = numpy_to_vtk(a.reshape(-1), deep=True)
        img.GetPointData().SetScalars(arr)
        aff = layer.geometry.affine.copy()
        aff[:3, :3] = aff[:3, :3] * np.array(steps[::-1], dtype=float)[None, :]
        if os.environ.get("INTUS_VOLUME_MAPPER", "").lower() == "cpu":
            from vtkmodules.vtkRenderingVolume import vtkFixedPointVolumeRayCastMapper
            mapper = vtkFixedPointVolumeRayCastMapper()
        else:
            from vtkmodules.vtkRenderingVolumeOpenGL2 import vtkSmartVolumeMapper
            mapper = vtkSmartVolumeMapper()
        mapper.SetInputData(img)
        prop = vtkVolumeProperty()
        prop.SetColor(vtkColorTransferFunction())
        prop.SetScalarOpacity(vtkPiecewiseFunction())
        prop.SetInterpolationTypeToLinear()
        prop.ShadeOff()
        vol = vtkVolume()
        vol.SetMapper(mapper)
        vol.SetProperty(prop)
        vol.SetUserMatrix(to_vtk_matrix(aff))
        self.renderer.AddVolume(vol)
        self._volume, self._volume_tf, self.volume_layer = vol, prop, layer
        self._update_volume_tf()

    def _update_volume_tf(self) -> None:
        layer, prop = self.volume_layer, self._volume_tf
        if layer is None or prop is None:
            return
        lo, hi = layer.limits
        ctf = prop.GetRGBTransferFunction()
        otf = prop.GetScalarOpacity()
        ctf.RemoveAllPoints()
        otf.RemoveAllPoints()
        ctf.AddRGBPoint(lo, 0.0, 0.0, 0.0)
        ctf.AddRGBPoint(hi, 1.0, 1.0, 1.0)
        otf.AddPoint(lo, 0.0)
        otf.AddPoint(hi, 0.6)
        self._volume.SetVisibility(bool(layer.visible))
        self.request_render()

    # -- camera and rendering -------------------------------------------------------------------
    def reset_camera(self) -> None:
        """Look at the patient's front (from anterior), superior up, everything in view."""
        cam = self.renderer.GetActiveCamera()
        self.renderer.ResetCamera()
        fp = np.array(cam.GetFocalPoint())
        dist = max(cam.GetDistance(), 1.0)
        cam.SetPosition(*(fp + np.array([0.0, -dist, 0.0])))
        cam.SetViewUp(0.0, 0.0, 1.0)
        self.renderer.ResetCamera()
        self.renderer.ResetCameraClippingRange()

    def reset_view(self) -> None:
        self.reset_camera()
        self.request_render()

    def before_render(self) -> None:
        self.renderer.ResetCameraClippingRange()

    def keyPressEvent(self, ev) -> None:  # VTK's key bindings ('e' exits, 'w' wireframe) stay off
        ev.ignore()

    def keyReleaseEvent(self, ev) -> None:
        ev.ignore()
