"""Undo / redo: bit-for-bit restores, redo, strokes as one step, memory bound, budget."""
from __future__ import annotations

import numpy as np

from intus.engine.editing import Delta, SegmentEditor, UndoStack, UndoStep, merge, paint_sphere
from intus.engine.geometry import Geometry
from intus.engine.labels import LabelMap, LabelTable


def _labelmap(shape=(20, 64, 64), seed=0):
    rng = np.random.default_rng(seed)
    a = rng.integers(0, 4, shape).astype(np.uint8)  # busy data: deltas must be exact on it
    return LabelMap(a, Geometry(spacing=(0.8, 0.8, 2.0)), LabelTable.named("tissues"))


def test_delta_round_trip_and_raw_fallback():
    rng = np.random.default_rng(1)
    old = rng.integers(0, 256, (3, 9, 11)).astype(np.uint8)
    new = old.copy()
    new[1, 2:5, 3:8] = rng.integers(0, 256, (3, 5))
    d = Delta.from_change(old, new, (4, 5, 6))
    assert d.start == (5, 7, 9) and d.shape[0] == 1  # cropped to what changed
    assert d.nbytes <= d.box_bytes  # random data is kept raw, never larger
    big = np.zeros((10, 20, 30), np.uint8)
    big[5:6, 1:19, 1:29] = old[1, 2:5, 3:8].sum()  # something
    arr = np.zeros((20, 30, 40), np.uint8)
    arr2 = arr.copy()
    arr2[(slice(4, 14), slice(5, 25), slice(6, 36))] = big
    d2 = Delta.from_change(arr, arr2)
    assert d2.compressed and d2.nbytes < d2.box_bytes / 10
    d2.apply(arr)
    np.testing.assert_array_equal(arr, arr2)
    d2.apply(arr)
    assert not arr.any()
    assert Delta.from_change(arr, arr) is None


def test_editor_stroke_undo_redo_bit_for_bit():
    lm = _labelmap()
    original = lm.array.copy()
    ed = SegmentEditor(lm)
    ed.active_value, ed.radius_mm, ed.axis = 5, 3.0, 0
    boxes = []
    boxes.append(ed.begin_stroke((10.0, 10.0, 7.0)))
    for x in np.linspace(10, 50, 15):
        boxes.append(ed.stroke_to((x, 10 + x / 2, 7.0)))
    step = ed.end_stroke()
    assert step is not None and len(ed.undo_stack) == 1  # a stroke is one undo step
    assert ed.modified and ed.revision >= 2
    after = lm.array.copy()
    assert (after != original).any()
    assert (after[7] == 5).sum() > (original[7] == 5).sum()
    np.testing.assert_array_equal(np.delete(after, 7, axis=0), np.delete(original, 7, axis=0))
    # undo memory at most twice the stroke's bounding box (uint8 voxels)
    assert step.nbytes <= 2 * step.box_bytes
    ed.undo()
    np.testing.assert_array_equal(lm.array, original)
    ed.redo()
    np.testing.assert_array_equal(lm.array, after)
    # a second action, then undo both, redo both
    ed.sphere = True
    ed.paint_at((30.0, 30.0, 10.0))
    after2 = lm.array.copy()
    ed.flood_fill((0.0, 0.0, 0.0), three_d=False, value=7)
    after3 = lm.array.copy()
    assert ed.undo_stack.undo_names == ["paint", "paint", "fill"]
    ed.undo()
    np.testing.assert_array_equal(lm.array, after2)
    ed.undo()
    ed.undo()
    np.testing.assert_array_equal(lm.array, original)
    assert not ed.can_undo and ed.undo() is None
    ed.redo()
    ed.redo()
    ed.redo()
    np.testing.assert_array_equal(lm.array, after3)
    # a new edit after undo drops the redo list
    ed.undo()
    ed.paint_at((5.0, 5.0, 3.0), erase=True)
    assert not ed.can_redo


def test_listeners_and_saved_marker():
    lm = _labelmap((4, 16, 16))
    ed = SegmentEditor(lm)
    seen = []
    ed.add_listener(seen.append)
    box = ed.paint_at((8.0, 8.0, 2.0))
    assert seen == [box] and box[0] == slice(2, 3)
    ed.mark_saved()
    assert not ed.modified
    ed.undo()
    assert ed.modified and len(seen) == 2
    assert ed.scale_brush(2.0) == 10.0


def test_budget_eviction_drops_oldest():
    lm = _labelmap((16, 64, 64))
    lm.array[:] = 0
    snapshots = [lm.array.copy()]
    stack = UndoStack(budget_bytes=1_000)
    sizes = []
    rng = np.random.default_rng(3)
    for n in range(8):
        # noisy spheres so each step holds a few hundred bytes
        d = paint_sphere(lm.array, (10 + 6 * n, 30.0, 8.0), 4.0, 1 + n % 3, spacing=(0.8, 0.8, 2.0))
        noise_box = d.box
        region = lm.array[noise_box]
        old = region.copy()
        region ^= (rng.random(region.shape) < 0.3).astype(np.uint8) * 8
        d2 = Delta.from_change(old, region, [b.start for b in noise_box])
        step = stack.push(UndoStep([d, d2], f"s{n}"))
        sizes.append(step.nbytes)
        snapshots.append(lm.array.copy())
        assert stack.nbytes <= max(1_000, step.nbytes)
    kept = len(stack)
    assert 1 <= kept < 8
    assert stack.undo_names == [f"s{n}" for n in range(8 - kept, 8)]
    assert sum(sizes[-kept:]) <= 1_000 < sum(sizes[-kept - 1:])
    for n in range(kept):
        stack.undo(lm.array)
        np.testing.assert_array_equal(lm.array, snapshots[7 - n])
    assert stack.undo(lm.array) is None  # older steps were dropped
    # one step bigger than the budget is still kept (alone)
    tiny = UndoStack(budget_bytes=1)
    tiny.push(UndoStep([d], "a"))
    tiny.push(UndoStep([d2], "b"))
    assert tiny.undo_names == ["b"]


def test_merge_equals_sequential_application():
    rng = np.random.default_rng(9)
    base = rng.integers(0, 5, (6, 30, 30)).astype(np.uint8)
    work = base.copy()
    deltas = []
    for _ in range(10):
        c = rng.uniform(0, 30, 3)
        deltas.append(paint_sphere(work, (c[0], c[1], c[2] / 5), 3.0, int(rng.integers(1, 9))))
    deltas = [d for d in deltas if d is not None]
    m = merge(deltas)
    final = work.copy()
    m.apply(work)
    np.testing.assert_array_equal(work, base)
    for d in reversed(deltas[::2]):  # any order: XOR deltas commute
        d.apply(work)
    for d in deltas[1::2]:
        d.apply(work)
    np.testing.assert_array_equal(work, final)
