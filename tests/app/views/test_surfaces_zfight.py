"""Touching labels' surfaces in the 3-D view: one colour where they meet, no z-fighting.

Separate per-label surfaces, smoothed separately, cross each other along the boundary; the
shared multi-label surfaces (engine.surface.shared_label_surfaces) meet and are depth-ordered
by their small inset, so the face behind a translucent label is tinted the same everywhere.
The pixels are read back from the app's own 3-D view."""
from __future__ import annotations

import numpy as np

from intus.app.model.layers import MeshLayer
from intus.engine.geometry import Geometry
from intus.engine.labels import Label, LabelMap, LabelTable
from intus.engine.surface import label_surfaces

RED, GREEN = (230, 30, 30), (30, 220, 40)


def shell_and_core() -> LabelMap:
    """A 20 mm box of label 1 (red) holding a 12 mm box of label 2 (green) that touches it
    all round: the outer label's inner surface and the inner label's surface coincide."""
    shape = (32, 32, 32)
    k, j, i = np.indices(shape)
    a = np.zeros(shape, np.uint8)
    a[(k >= 6) & (k < 26) & (j >= 6) & (j < 26) & (i >= 6) & (i < 26)] = 1
    a[(k >= 10) & (k < 22) & (j >= 10) & (j < 22) & (i >= 10) & (i < 22)] = 2
    return LabelMap(a, Geometry(origin=(-16.0, -16.0, -16.0), spacing=(1.0, 1.0, 1.0)),
                    LabelTable([Label(1, "shell", RED), Label(2, "core", GREEN)]), name="pair")


def _core_face_spread(window, ui, meshes) -> float:
    """Fraction of the core's front-face pixels, seen through the translucent shell, whose
    colour is off its neighbourhood's by more than 12 (of 255) on some channel."""
    v = window.view3d
    window.act_slices3d.setChecked(False)
    layers = [window.doc.layers.append(MeshLayer(m)) for m in meshes]
    try:
        shell = next(l for l in layers if l.name == "shell")
        shell.opacity = 0.5
        v.reset_view()  # from the front (anterior), superior up
        cam = v.renderer.GetActiveCamera()
        cam.Zoom(1.6)
        v.renderer.ResetCameraClippingRange()
        px = ui.grab(v).astype(int)
        for layer in layers:
            layer.visible = layer is not shell  # the core alone: where its front face lies
        alone = ui.grab(v).astype(int)
    finally:
        for layer in layers:
            window.doc.layers.remove(layer)
    core = (alone[..., 1] - alone[..., 0] > 60)
    # its flat front face, away from the rounded rim (3-pixel margin eroded)
    from scipy import ndimage

    face = ndimage.binary_erosion(core, iterations=3)
    assert face.sum() > 2000, "the core is not in view"
    # speckle: a pixel off its 5 x 5 neighbourhood's median (the shading's smooth gradient is not)
    local = np.stack([ndimage.median_filter(px[..., c], size=5) for c in range(3)], axis=-1)
    off = np.abs(px - local).max(axis=2) > 12
    return float(off[face].mean())


def test_touching_label_surfaces_do_not_z_fight(window, ui):
    lm = shell_and_core()
    window.set_study(_study(lm))
    shared = label_surfaces(lm, smoothing=15)  # what Make surfaces builds (the GUI's default smoothing)
    spread = _core_face_spread(window, ui, shared)
    assert spread < 0.01
    # the same scene from separate per-label marching-cubes surfaces (the old way) speckles
    separate = label_surfaces(lm, shared=False, smoothing=15)
    assert _core_face_spread(window, ui, separate) > 10 * max(spread, 0.005)


def _study(lm: LabelMap):
    from intus.engine.image import Image
    from intus.engine.study import Study

    st = Study(name="pair")
    st.images.append(Image((lm.array * 100).astype(np.int16), lm.geometry, name="MRI", modality="MR"))
    return st
