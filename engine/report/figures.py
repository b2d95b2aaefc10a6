"""Report figures with matplotlib's Agg backend (no GUI), as PNG bytes.

* the DXA bone image with the fitted body's outline, the region lines (boundaries of the
  projected parts) and the android / gynoid boxes, and the skeleton's joint centres projected;
* the agreement map (model only / mask only / both) with its legend;
* MRI slices (coronal, axial) with the tissue labels overlaid, with a legend;
* a 3-D view of the fitted body and the bones (points of their surfaces, matplotlib 3-D).

Images are drawn in the radiological convention: the patient's right on the image left.
"""
from __future__ import annotations

import io
from typing import TYPE_CHECKING, Any

import numpy as np

from ..colours import FIT, unit
from .model import Figure

if TYPE_CHECKING:
    from .context import ReportContext


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure as MplFigure  # no pyplot state: thread-safe enough

    return MplFigure


def _png(fig: Any) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    return buf.getvalue()


def _extent(dxa: Any) -> list[float]:
    sr, sc = dxa.pixel_spacing_mm
    ny, nx = dxa.soft.shape[1:]
    return [0, nx * sc, ny * sr, 0]


def dxa_figures(ctx: "ReportContext", skin: np.ndarray, regions: Any) -> list[Figure]:
    from matplotlib.patches import Patch, Rectangle

    from ..fitting.silhouette import project_np
    from .context import bone_silhouette, dxa_fit

    MplFigure = _plt()
    dxa = ctx.study.dxa
    sr, sc = dxa.pixel_spacing_mm
    ext = _extent(dxa)
    bone = np.asarray(dxa.bone.array[0], float)
    lo, hi = np.percentile(bone[skin] if skin.any() else bone, [1, 99.5])
    fig = MplFigure(figsize=(7.5, 7.0))
    axes = fig.subplots(1, 2)
    ax = axes[0]
    ax.imshow(bone, cmap="gray", vmin=lo, vmax=hi, extent=ext)
    ax.set_title("DXA bone: regions and fitted outline", fontsize=8)
    handles = []
    res = dxa_fit(ctx)
    ny, nx = bone.shape
    xs, ys = (np.arange(nx) + 0.5) * sc, (np.arange(ny) + 0.5) * sr  # pixel centres, mm
    if regions is not None:
        for line in list(regions.lines) + list(regions.outline):  # sub-pixel polylines (row, column)
            ax.plot((line[:, 1] + 0.5) * sc, (line[:, 0] + 0.5) * sr, "-", color="#ffb000", linewidth=0.6)
        for key, colour in (("Android", "#00c8ff"), ("Gynoid", "#ff40c0")):
            m = regions.masks[key]
            if m.any():
                r, c = np.nonzero(m)
                ax.add_patch(Rectangle(
                    (c.min() * sc, r.min() * sr), (c.max() - c.min() + 1) * sc, (r.max() - r.min() + 1) * sr,
                    fill=False, edgecolor=colour, linewidth=0.8))
                handles.append(Patch(edgecolor=colour, facecolor="none", label=key))
        handles.append(Patch(edgecolor="#ffb000", facecolor="none", label="region lines"))
    if res is not None and "agreement" in ctx.cache:
        model = (ctx.cache["agreement"] & 1).astype(float)
        fit_rgb = unit(FIT)  # the fitted body's colour in the viewer too (engine.colours)
        ax.contour(xs, ys, model, levels=[0.5], colors=[fit_rgb], linewidths=0.7)
        handles.append(Patch(edgecolor=fit_rgb, facecolor="none", label="fitted body outline"))
    for p in ctx.predictions:
        pts = np.array([np.asarray(v, float) for v in p["joint_centres"].values()])
        if len(pts):
            px = project_np(pts, dxa.geometry)
            ax.plot(px[:, 0] * sc, px[:, 1] * sr, "o", ms=2.0, color="#ff3030")
            handles.append(Patch(color="#ff3030", label="joint centres (skeleton)"))
            sil = bone_silhouette(ctx, p)
            if sil is not None:
                ax.contour(xs, ys, sil.astype(float), levels=[0.5], colors="#ff5050", linewidths=0.5)
                handles.append(Patch(edgecolor="#ff5050", facecolor="none", label="bone outlines (skeleton)"))
    if handles:
        ax.legend(handles=handles, fontsize=6, loc="lower center", bbox_to_anchor=(0.5, -0.16), ncol=2, frameon=False)
    ax.set_xlabel("mm (patient's left to the right of the image)", fontsize=6)
    ax = axes[1]
    if "agreement" in ctx.cache:
        from matplotlib.colors import ListedColormap

        from ..labels import LabelTable

        table = LabelTable.named("agreement")
        colours = ["#000000"] + ["#%02x%02x%02x" % tuple(lab.color) for lab in table]
        ax.imshow(ctx.cache["agreement"], cmap=ListedColormap(colours), vmin=-0.5, vmax=3.5, extent=ext,
                  interpolation="nearest")
        ax.legend(handles=[Patch(color=colours[lab.value], label=lab.name) for lab in table], fontsize=6,
                  loc="lower center", bbox_to_anchor=(0.5, -0.16), ncol=3, frameon=False)
        ax.set_title("Agreement: fitted body vs skin mask", fontsize=8)
    else:
        soft = np.asarray(dxa.soft.array[0], float)
        ax.imshow(soft, cmap="gray", extent=ext)
        ax.set_title("DXA soft tissue", fontsize=8)
    for a in axes:
        a.tick_params(labelsize=6)
    return [Figure("DXA: the bone image with the region lines, the fitted body's outline and the joint centres; "
                   "the agreement map of the fitted body with the skin mask.", _png(fig))]


def agreement_figure(dxa: Any, agreement: Any, caption: str) -> Figure:
    """The DXA bone image with an agreement label map (``(1, ny, nx)`` on the DXA grid, e.g.
    OSSO's: prediction only / bone mask only / both) over it, in its table's colours, with a legend."""
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    MplFigure = _plt()
    bone = np.asarray(dxa.bone.array[0], float)
    lo, hi = np.percentile(bone, [1, 99.5])
    arr = np.asarray(agreement.array[0])
    top = max([lab.value for lab in agreement.table] + [int(arr.max())])
    colours = [(0.0, 0.0, 0.0, 0.0)] * (top + 1)
    for lab in agreement.table:
        colours[lab.value] = tuple(c / 255.0 for c in lab.color) + (1.0,)
    fig = MplFigure(figsize=(4.0, 7.0))
    ax = fig.subplots(1, 1)
    ext = _extent(dxa)
    ax.imshow(bone, cmap="gray", vmin=lo, vmax=hi, extent=ext)
    ax.imshow(np.ma.masked_equal(arr, 0), cmap=ListedColormap(colours), vmin=-0.5, vmax=top + 0.5, extent=ext,
              interpolation="nearest", alpha=0.85)
    ax.legend(handles=[Patch(color=colours[lab.value], label=lab.name) for lab in agreement.table], fontsize=6,
              loc="lower center", bbox_to_anchor=(0.5, -0.12), ncol=3, frameon=False)
    ax.tick_params(labelsize=6)
    return Figure(caption, _png(fig), width_mm=80.0)


def mri_figures(ctx: "ReportContext") -> list[Figure]:
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    vols = [im for im in ctx.study.images if not im.is_2d]
    if not vols:
        return []
    im = vols[0]
    lab = next((lb for lb in ctx.study.labels if lb.array.shape == im.shape
                and lb.geometry.isclose(im.geometry, tol=1e-3)), None)
    MplFigure = _plt()
    arr = np.asarray(im.array, float)
    nz, ny, nx = arr.shape
    sp = im.geometry.spacing
    lo, hi = np.percentile(arr, [1, 99.5])
    fig = MplFigure(figsize=(7.5, 4.8))
    axes = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.0, 1.0, 1.2]})
    views = [("coronal", arr[:, ny // 2, :], None if lab is None else lab.array[:, ny // 2, :], sp[0], sp[2], True),
             ("axial (pelvis level)", arr[int(nz * 0.45)], None if lab is None else lab.array[int(nz * 0.45)], sp[0], sp[1], False),
             ("axial (thorax level)", arr[int(nz * 0.72)], None if lab is None else lab.array[int(nz * 0.72)], sp[0], sp[1], False)]
    handles = []
    cmap = None
    if lab is not None:
        colours = [(0, 0, 0, 0)] + [(0.5, 0.5, 0.5, 0.0)] * 255
        for t in lab.table:
            colours[t.value] = tuple(c / 255 for c in t.color) + (0.45,)
            handles.append(Patch(color=tuple(c / 255 for c in t.color), label=t.name))
        cmap = ListedColormap(colours)
    for ax, (title, img, lb, sx, sy, flip) in zip(axes, views):
        ext = [0, img.shape[1] * sx, 0, img.shape[0] * sy] if flip else [0, img.shape[1] * sx, img.shape[0] * sy, 0]
        origin = "lower" if flip else "upper"
        ax.imshow(img, cmap="gray", vmin=lo, vmax=hi, extent=ext, origin=origin, aspect="equal")
        if lb is not None:
            ax.imshow(lb, cmap=cmap, vmin=-0.5, vmax=255.5, extent=ext, origin=origin, interpolation="nearest")
        ax.set_title(title, fontsize=8)
        ax.tick_params(labelsize=5)
    if handles:
        fig.legend(handles=handles, fontsize=6, loc="lower center", ncol=len(handles), frameon=False)
    cap = f"{im.name}: slices" + (f" with {lab.name} overlaid." if lab is not None else ".")
    return [Figure(cap, _png(fig))]


def body_figure(ctx: "ReportContext") -> list[Figure]:
    bodies = [(r.name, np.asarray(r.fit.vertices, float)) for r in ctx.study.fits]
    if not bodies:
        bodies = [(m.name, np.asarray(m.vertices, float)) for m in ctx.study.meshes[:1]]
    bones: list[np.ndarray] = []
    for p in ctx.predictions:
        bones += [np.asarray(m.vertices, float) for m in p.get("bone_meshes") or []]
    if not bones:
        bones = [np.asarray(m.vertices, float) for m in ctx.study.meshes[1:]]
    if not bodies:
        return []
    MplFigure = _plt()
    fig = MplFigure(figsize=(7.0, 4.5))
    rng = np.random.default_rng(0)
    body = bodies[-1][1]
    b = body[rng.choice(len(body), min(len(body), 6000), replace=False)]
    bone = np.concatenate(bones) if bones else np.zeros((0, 3))
    if len(bone):
        bone = bone[rng.choice(len(bone), min(len(bone), 12000), replace=False)]
    for k, (azim, title) in enumerate(((-90, "front"), (0, "left side"))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        ax.scatter(b[:, 0], b[:, 1], b[:, 2], s=0.3, c="#e09070", alpha=0.25, depthshade=False)
        if len(bone):
            ax.scatter(bone[:, 0], bone[:, 1], bone[:, 2], s=0.3, c="#404040", alpha=0.6, depthshade=False)
        ax.view_init(elev=5, azim=azim)
        ax.set_box_aspect(np.ptp(body, axis=0))
        ax.set_axis_off()
        ax.set_title(title, fontsize=8)
    cap = f"3-D: {bodies[-1][0]}" + (" and the predicted bones" if ctx.predictions else
                                       (" and the bones" if bones else "")) + " (surface points)."
    return [Figure(cap, _png(fig), 150.0)]
