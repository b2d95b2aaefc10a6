"""Label-map files of the segment editor: Save / Save As (NIfTI, NRRD, ``.seg.nrrd``,
DICOM-SEG when the image came from DICOM; every write atomic, through
:func:`engine.io.labels.write_labels_any`), Open label map (laid onto the image grid),
crash recovery (offer, restore, discard) and the unsaved-changes prompt.

:class:`SessionFiles` is a collaborator of the editor controller (``controller.files``): it
works on the controller's sessions through the few controller methods named in
:class:`FilesHost`; the questions it asks go through the main window's ``ask_*`` methods
(tests replace them).
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from intus.engine.errors import InputError, IntusError
from intus.engine.jobs import Job
from intus.engine.labels import LabelMap

from ..model.layers import LabelLayer

if TYPE_CHECKING:  # pragma: no cover
    from intus.engine.editing import RecoveryInfo

    from ..model.layers import ImageLayer
    from ..model.scene import GridScene
    from .session import EditSession

log = logging.getLogger(__name__)

#: Save As choices: (filter text, suffix); DICOM-SEG only when the image came from DICOM
SAVE_FORMATS = [("NIfTI (*.nii.gz)", ".nii.gz"), ("NRRD (*.nrrd)", ".nrrd"),
                ("3D Slicer segmentation (*.seg.nrrd)", ".seg.nrrd")]
DICOM_SEG_FORMAT = ("DICOM-SEG (*.dcm)", ".dcm")
OPEN_FILTER = "Label maps (*.nii *.nii.gz *.nrrd *.seg.nrrd *.dcm);;All files (*)"
#: :data:`engine.editing.autosave.SUFFIX`, spelled out so that looking for recovery files at
#: start-up does not load the editing engine (and scipy) when there are none
RECOVERY_SUFFIX = ".intus-recovery"


def snapshot(lm: LabelMap) -> LabelMap:
    """A copy of ``lm`` that later edits do not touch (written by a worker thread)."""
    return LabelMap(lm.array.copy(), lm.geometry, lm.table, name=lm.name, provenance=dict(lm.provenance))


def with_suffix(path: Path, suffix: str) -> Path:
    """``path`` ending in ``suffix`` (replacing a known label-map suffix)."""
    name = path.name
    for known in (".seg.nrrd", ".nii.gz", ".nii", ".nrrd", ".dcm"):
        if name.lower().endswith(known):
            return path if known == suffix else path.with_name(name[: -len(known)] + suffix)
    return path.with_name(name + suffix)


class FilesHost(Protocol):
    """What :class:`SessionFiles` uses of the editor controller."""

    win: Any
    recovery_dir: Path
    sessions: dict[int, "EditSession"]
    active: "EditSession | None"

    @property
    def modified_sessions(self) -> list["EditSession"]: ...

    def need_active(self) -> "EditSession": ...

    def finish_stroke(self) -> None: ...

    def drop_sessions(self) -> None: ...

    def can_edit(self, layer: Any) -> str | None: ...

    def session_for(self, layer: LabelLayer) -> "EditSession": ...

    def activate(self, layer: LabelLayer | None) -> "EditSession | None": ...

    def current_scene(self) -> "GridScene | None": ...

    def image_for(self, scene: "GridScene", layer: LabelLayer) -> "ImageLayer | None": ...

    def set_image(self, s: "EditSession", image: "ImageLayer | None") -> None: ...

    def notify_changed(self) -> None: ...


class SessionFiles:
    """Save / open / recovery for the editor controller ``host`` (see the module docstring)."""

    def __init__(self, host: FilesHost) -> None:
        self.host = host
        self.win = host.win

    # -- DICOM source ---------------------------------------------------------------------------
    def dicom_source(self, s: "EditSession") -> Path | None:
        """The DICOM file or folder the session's image came from (for DICOM-SEG), if any."""
        img = s.image_layer
        src = getattr(self.win.doc, "source_path", None)
        if img is None or src is None or (img.image.metadata or {}).get("source") != "dicom":
            return None
        return Path(src)

    def save_formats(self, s: "EditSession") -> list[tuple[str, str]]:
        return SAVE_FORMATS + ([DICOM_SEG_FORMAT] if self.dicom_source(s) is not None else [])

    # -- saving ---------------------------------------------------------------------------------
    def save(self, s: "EditSession | None" = None, *, wait: bool = False) -> Any:
        """Save the session's label map to its file (Save As when it has none)."""
        s = s or self.host.need_active()
        if s.path is None or not self._writable(s, s.path):
            return self.save_as(s, wait=wait)
        return self.save_to(s, s.path, wait=wait)

    def save_as(self, s: "EditSession | None" = None, path: str | Path | None = None, *, wait: bool = False) -> Any:
        s = s or self.host.need_active()
        if path is None:
            path = self.win.ask_save_path(s, self.save_formats(s))
            if not path:
                return None
        return self.save_to(s, Path(path), wait=wait)

    def _writable(self, s: "EditSession", p: Path) -> bool:
        return not p.name.lower().endswith(".dcm") or self.dicom_source(s) is not None

    def save_to(self, s: "EditSession", path: str | Path, *, wait: bool = False) -> Any:
        """Write the label map to ``path`` (format by name) atomically: at once when
        ``wait`` (returns the path written, or ``None`` after an error), else as a job
        (returns its handle). The map counts as saved as it was when the save started."""
        from intus.engine.io.labels import write_labels_any

        p = Path(path)
        is_seg = p.name.lower().endswith(".dcm")
        source = self.dicom_source(s) if is_seg else None
        if is_seg and source is None:
            self.win.report_error("Cannot save", InputError(
                "DICOM-SEG needs the source DICOM images: this image was not opened from DICOM", p))
            return None
        snap, rev = snapshot(s.labelmap), s.editor.revision
        act = getattr(self.win, "act_deidentify_seg", None)  # File > De-identify DICOM-SEG (on by default)
        deidentify = bool(is_seg and (act is None or act.isChecked()))

        def fn(progress, cancel):
            progress(0.0, f"writing {p.name}")
            return write_labels_any(snap, p, source, deidentify=deidentify)

        if wait:
            try:
                written = fn(lambda *_a: None, None)
            except (IntusError, OSError, ValueError) as e:
                self.win.report_error(f"Cannot save {s.layer.name}", e)
                return None
            self._saved(s, Path(written), rev)
            return Path(written)
        return self.win.run_job(Job(f"save {s.layer.name}", fn),
                                lambda written: self._saved(s, Path(written), rev),
                                f"Cannot save {s.layer.name}")

    def _saved(self, s: "EditSession", written: Path, revision: int) -> None:
        from intus.engine.editing import discard

        s.path = written
        s.labelmap.provenance["source"] = str(written)
        if s.autosaver is not None:
            s.autosaver.source_path = str(written)
        s.editor.mark_saved(revision)
        if not s.modified and s.recovered_from is not None:
            discard(s.recovered_from)
            s.recovered_from = None
        log.info("saved %s to %s", s.layer.name, written)
        self.win.statusBar().showMessage(f"Saved {written.name}", 4000)
        self.host.notify_changed()

    # -- opening --------------------------------------------------------------------------------
    def open_labelmap(self, path: str | Path | None = None, *, wait: bool = False) -> Any:
        """Read a label map into the current study, laid onto the current image's grid
        (exactly when the grids share voxel centres, else resampled to nearest voxels)."""
        from intus.engine.io.labels import read_labels_any
        from intus.engine.resample import labelmap_on_grid

        if path is None:
            path = self.win.ask_open_labels_path()
            if not path:
                return None
        p = Path(path)
        scene = self.host.current_scene()
        ref = None
        if scene is not None and not scene.empty:
            cur = self.win.current_image_layer()
            ref = cur if cur is not None and cur in scene.members() else scene.reference

        def fn(progress, cancel):
            progress(0.0, f"reading {p.name}")
            lm = read_labels_any(p)
            how = "same"
            if ref is not None and (lm.shape[0] == 1) != (ref.array.shape[0] == 1):
                raise InputError(f"{p.name} is {'2-D' if lm.shape[0] == 1 else '3-D'}; the image "
                                 f"{ref.name} is not", p)
            if ref is not None:
                cancel.raise_if_cancelled()
                progress(0.5, f"laying {p.name} onto the grid of {ref.name}")
                lm, how = labelmap_on_grid(lm, ref.geometry, ref.array.shape[:3])
            return lm, how

        def done(out) -> LabelLayer:
            lm, how = out
            lm.provenance.setdefault("source", str(p))
            layer = LabelLayer(lm, space=scene.space if scene is not None and not scene.empty else None)
            self.win.add_layer(layer)
            s = self.host.activate(layer) if self.host.can_edit(layer) is None else None
            if s is not None:
                s.path = p if how in ("same", "pasted") else None  # a resampled map is saved anew
            if how == "resampled":
                log.info("%s was resampled onto the grid of %s", p.name, ref.name if ref else "?")
            return layer

        if wait:
            try:
                return done(fn(lambda *_a: None, _NoCancel()))
            except (IntusError, OSError) as e:
                self.win.report_error(f"Cannot open {p.name}", e)
                return None
        return self.win.run_job(Job(f"open {p.name}", fn), done, f"Cannot open {p.name}")

    # -- recovery -------------------------------------------------------------------------------
    def recoverable(self) -> list["RecoveryInfo"]:
        """Recovery files of sessions that are gone (their process ended)."""
        d = Path(self.host.recovery_dir)
        if not d.is_dir() or not any(p.name.endswith(RECOVERY_SUFFIX) for p in d.iterdir()):
            return []
        from intus.engine.editing import find_recovery

        return [r for r in find_recovery(self.host.recovery_dir) if not r.owner_alive]

    def offer_recovery(self) -> list[LabelLayer]:
        """Ask whether to restore the recovery files found; returns the layers restored."""
        from intus.engine.editing import discard

        infos = self.recoverable()
        if not infos:
            return []
        choice = self.win.ask_restore(infos)
        if choice == "discard":
            for r in infos:
                discard(r.path)
            return []
        if choice != "restore":
            return []  # later: the files stay
        out = []
        for r in infos:
            try:
                out.append(self.restore_recovery(r))
            except (IntusError, OSError) as e:
                self.win.report_error(f"Cannot restore {r.name}", e)
        return out

    def restore_recovery(self, info: "RecoveryInfo") -> LabelLayer:
        """Bring a recovery file back as a label layer marked unsaved; its autosaves keep
        going to the same file until a save removes it."""
        from intus.engine.editing import restore

        lm = restore(info.path)
        layer = LabelLayer(lm)
        self.win.add_layer(layer)
        s = self.host.session_for(layer)
        if s.autosaver is not None:
            s.autosaver.path = Path(info.path)
        s.recovered_from = Path(info.path)
        if info.source_path:
            s.path = Path(info.source_path)
        s.editor.mark_unsaved()
        self.host.activate(layer)
        log.info("restored %s from %s", layer.name, info.path)
        return layer

    # -- unsaved changes --------------------------------------------------------------------------
    def resolve_unsaved(self, sessions: list["EditSession"]) -> bool:
        """Ask what to do with unsaved ``sessions`` (Save / Discard / Cancel); ``True``
        when they were saved or discarded, ``False`` to stay."""
        from intus.engine.editing import discard

        if not sessions:
            return True
        choice = self.win.ask_save_changes(sessions)
        if choice == "save":
            for s in sessions:
                if self.save(s, wait=True) is None:
                    return False
            return True
        if choice == "discard":
            for s in sessions:
                if s.autosaver is not None:
                    s.autosaver.discard()
                if s.recovered_from is not None:
                    discard(s.recovered_from)
            return True
        return False

    def confirm_close(self) -> bool:
        """Before the window closes: unsaved edits are saved or discarded, or the close is
        cancelled (``False``)."""
        self.host.finish_stroke()
        return self.resolve_unsaved(self.host.modified_sessions)

    def release_document(self, new_doc) -> list["EditSession"] | None:
        """Before ``new_doc`` replaces the open document: unsaved label maps that lie on
        one of its grids move over to it (returned, to :meth:`adopt`); the others are
        saved or discarded first. ``None``: the user cancelled."""
        self.host.finish_stroke()
        carry, ask = [], []
        for s in self.host.modified_sessions:
            (carry if _fits(s.labelmap, new_doc) else ask).append(s)
        if not self.resolve_unsaved(ask):
            return None
        self.host.drop_sessions()
        return carry

    def adopt(self, sessions: list["EditSession"]) -> None:
        """Add carried-over sessions (see :meth:`release_document`) to the new document."""
        for s in sessions:
            self.win.add_layer(s.layer)
            scene = self.win.doc.scene_of(s.layer)
            if scene is None or not scene.on_grid(s.layer):
                continue
            s.scene = scene
            self.host.set_image(s, self.host.image_for(scene, s.layer))
            self.host.sessions[s.layer.uid] = s
        if sessions and self.host.active is None and sessions[0].layer.uid in self.host.sessions:
            self.host.activate(sessions[0].layer)
        self.host.notify_changed()


def _fits(lm: LabelMap, doc) -> bool:
    for scene in (doc.volume, doc.dxa):
        ref = scene.reference
        if ref is not None and tuple(ref.array.shape[:3]) == lm.shape and ref.geometry.isclose(lm.geometry):
            return True
    return False


class _NoCancel:
    def raise_if_cancelled(self) -> None:
        return None


__all__ = ["SessionFiles", "SAVE_FORMATS", "DICOM_SEG_FORMAT", "snapshot", "with_suffix"]
