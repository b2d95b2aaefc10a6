"""Redraw economy of the slice views: a slice change recomposes only the view whose slice
changed, linked views' lazy renders are coalesced (with a maximum delay), and an edit
redraws only the views whose slice it touches."""
from __future__ import annotations

import time

import numpy as np

from intus.app.views.base import LAZY_RENDER_MAX_MS


def _recomposes(views):
    counts = {v.orientation: 0 for v in views}
    for v in views:
        v.slice_changed.connect(lambda _i, o=v.orientation: counts.__setitem__(o, counts[o] + 1))
    return counts


def test_a_slice_change_recomposes_only_the_scrolled_view(window, volume_study_no_mesh, qtbot):
    window.set_study(volume_study_no_mesh)
    qtbot.wait(300)
    counts = _recomposes(window.slice_views)
    for _ in range(5):
        window.axial.step(1)
    assert counts == {"axial": 5, "coronal": 0, "sagittal": 0}
    renders = {v.orientation: v.render_count for v in window.slice_views}
    qtbot.waitUntil(lambda: not any(v.render_pending for v in window.slice_views + [window.view3d]), timeout=3000)
    done = {v.orientation: v.render_count - renders[v.orientation] for v in window.slice_views}
    assert done == {"axial": 1, "coronal": 1, "sagittal": 1}  # five changes: one render each


def test_lazy_renders_are_coalesced_but_still_follow_a_long_scroll(window, volume_study_no_mesh, qtbot):
    window.set_study(volume_study_no_mesh)
    qtbot.wait(300)
    follower = window.coronal
    n0 = follower.render_count
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.8:  # a steady stream of lazy requests, every ~10 ms
        follower.request_render(lazy=True)
        qtbot.wait(10)
    elapsed_ms = (time.monotonic() - t0) * 1000
    qtbot.waitUntil(lambda: not follower.render_pending, timeout=3000)
    n = follower.render_count - n0
    assert n >= 2  # the maximum delay keeps it following
    assert n <= elapsed_ms / (0.75 * LAZY_RENDER_MAX_MS) + 2  # far fewer than one per request


def test_an_edit_redraws_only_the_views_whose_slice_it_touches(window, volume_study_no_mesh, qtbot):
    window.set_study(volume_study_no_mesh)
    qtbot.wait(300)
    sc = window.doc.volume
    layer = window.doc.layers.by_name("tissues")
    counts = _recomposes(window.slice_views)
    ax = window.axial
    k_arr = sc.view.axes[ax.axis]
    # a box one array slice wide, away from the axial view's slice
    idx = int(round(sc.view.canonical_to_ijk([ax.index, 0, 0], sc.shape)[::-1][k_arr]))
    other = (idx + 3) % sc.shape[k_arr]
    box = [slice(None)] * 3
    box[k_arr] = slice(other, other + 1)
    layer.array[tuple(box)] = 4
    sc.data_changed(layer, tuple(box))
    assert counts["axial"] == 0 and counts["coronal"] == 1 and counts["sagittal"] == 1
    box[k_arr] = slice(idx, idx + 1)
    layer.array[tuple(box)] = 4
    sc.data_changed(layer, tuple(box))
    assert counts["axial"] == 1
    # the whole axial slice now shows label 4 (IMVAT, orange) blended at 50 % over the gray image
    px = ax._rgba.reshape(-1, 4).astype(int)
    color = layer.table.by_value(4).color
    assert abs((px[:, 0] - px[:, 2]) - (color[0] - color[2]) / 2).max() <= 2


def test_views_other_than_the_painted_one_compose_the_edit_lazily(window, volume_study_no_mesh, qtbot):
    window.set_study(volume_study_no_mesh)
    qtbot.wait(300)
    sc = window.doc.volume
    layer = window.doc.layers.by_name("tissues")
    counts = _recomposes(window.slice_views)
    layer.array[...] = 4  # everywhere: every view's slice is touched
    sc.data_changed(layer, None, origin=window.axial)
    assert counts == {"axial": 1, "coronal": 0, "sagittal": 0}  # the painted view at once
    assert window.coronal.render_pending and window.sagittal.render_pending
    qtbot.waitUntil(lambda: counts["coronal"] == 1 and counts["sagittal"] == 1, timeout=3000)
    color = layer.table.by_value(4).color
    for v in (window.coronal, window.sagittal):  # composed before they rendered: the edit shows
        px = v._rgba.reshape(-1, 4).astype(int)
        assert abs((px[:, 0] - px[:, 2]) - (color[0] - color[2]) / 2).max() <= 2


def test_an_edit_recomposes_just_its_box_and_matches_a_full_compose(window, volume_study_no_mesh, qtbot):
    window.set_study(volume_study_no_mesh)
    qtbot.wait(300)
    sc = window.doc.volume
    layer = window.doc.layers.by_name("tissues")
    for view in window.slice_views:
        idx = np.rint(sc.view.canonical_to_ijk(sc.cursor, sc.shape)[::-1]).astype(int)  # k, j, i of the cursor
        box = tuple(slice(max(int(c) - 2, 0), int(c) + 3) for c in idx)
        layer.array[box] = 5
        before = view._rgba.copy()
        sc.data_changed(layer, box, origin=view)
        partial = view._rgba.copy()
        assert (partial != before).any()  # the edit shows
        view._recompose()
        np.testing.assert_array_equal(partial, view._rgba)  # exactly what a full compose gives
        rows, cols = view.plane.rect(sc.box_to_canonical(box))
        outside = np.ones(before.shape[:2], bool)
        outside[rows, cols] = False
        np.testing.assert_array_equal(partial[outside], before[outside])  # nothing else touched
