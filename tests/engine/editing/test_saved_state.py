"""The editor's saved / unsaved state across saves made from a snapshot, restored maps and
the names of the steps that undo and redo would apply."""
from __future__ import annotations

import numpy as np

from intus.engine.editing import Autosaver, SegmentEditor
from intus.engine.geometry import Geometry
from intus.engine.labels import LabelMap, LabelTable


def _editor(tmp_path):
    lm = LabelMap(np.zeros((6, 20, 20), np.uint8), Geometry(spacing=(1.0, 1.0, 2.0)), LabelTable.named("tissues"),
                  name="edits")
    return SegmentEditor(lm, autosaver=Autosaver(lm, tmp_path / "rec"))


def test_a_save_of_an_older_revision_keeps_the_map_modified_and_its_recovery_file(tmp_path):
    ed = _editor(tmp_path)
    ed.paint_at((5.0, 5.0, 2.0))
    rev = ed.revision  # a save starts from a snapshot of this revision...
    ed.paint_at((12.0, 12.0, 2.0))  # ... while the user keeps painting
    path = ed.autosaver.save_if_dirty()
    ed.mark_saved(rev)
    assert ed.modified and path.exists()  # the later stroke is still unsaved and recoverable
    ed.mark_saved()
    assert not ed.modified and not path.exists()


def test_mark_unsaved_flags_a_restored_map_and_schedules_an_autosave(tmp_path):
    ed = _editor(tmp_path)
    assert not ed.modified and ed.autosaver.save_if_dirty() is None
    ed.mark_unsaved()
    assert ed.modified
    assert ed.autosaver.save_if_dirty() is not None


def test_undo_and_redo_names_tell_what_comes_next(tmp_path):
    ed = _editor(tmp_path)
    ed.paint_at((5.0, 5.0, 2.0))
    ed.flood_fill((15.0, 15.0, 3.0), value=2)
    assert ed.undo_stack.undo_names == ["paint", "fill"] and ed.undo_stack.redo_names == []
    ed.undo()
    assert ed.undo_stack.undo_names == ["paint"] and ed.undo_stack.redo_names == ["fill"]
    ed.undo()
    assert ed.undo_stack.redo_names == ["fill", "paint"]  # the next to redo last
    ed.redo()
    assert ed.undo_stack.redo_names == ["fill"]
