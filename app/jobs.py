"""Running :class:`engine.jobs.Job` s on a ``QThreadPool`` without blocking the GUI thread.

:meth:`JobRunner.submit` returns a :class:`JobHandle` (a QObject living on the GUI thread)
whose signals ``progress(float, str)``, ``finished(object)`` and ``failed(object)`` are
delivered on the GUI thread, so results are applied there. Cancelling sets the job's
cancel token; the job ends with :class:`engine.errors.JobCancelled` at its next check.
"""
from __future__ import annotations

import logging
import time
import traceback
from typing import Any, Callable

from PySide6.QtCore import QObject, QRunnable, QThreadPool, Signal, Slot

from intus.engine.errors import JobCancelled
from intus.engine.jobs import Job

log = logging.getLogger(__name__)


class _WorkerSignals(QObject):
    progress = Signal(float, str)
    finished = Signal(object)
    failed = Signal(object)


class _Runnable(QRunnable):
    def __init__(self, job: Job, signals: _WorkerSignals, min_interval_s: float = 0.03) -> None:
        super().__init__()
        self.job, self.signals = job, signals
        self._last = 0.0
        self._min_interval = min_interval_s

    def _progress(self, fraction: float, message: str) -> None:
        now = time.monotonic()
        if now - self._last >= self._min_interval or fraction >= 1.0:
            self._last = now
            self.signals.progress.emit(float(fraction), str(message))

    def run(self) -> None:
        try:
            result = self.job.run(callback=self._progress)
        except BaseException as e:  # delivered to the GUI thread, never lost
            e.__intus_traceback__ = traceback.format_exc()  # type: ignore[attr-defined]
            self.signals.failed.emit(e)
        else:
            self.signals.finished.emit(result)


class JobHandle(QObject):
    """A submitted job. ``state``: ``"running"``, ``"finished"``, ``"failed"`` or
    ``"cancelled"``; ``result`` / ``error`` once it ended."""

    progress = Signal(float, str)
    finished = Signal(object)
    failed = Signal(object)
    ended = Signal(object)  # the handle, after finished/failed

    def __init__(self, job: Job, parent: QObject | None = None) -> None:
        super().__init__(parent)
        self.job = job
        self.state = "running"
        self.result: Any = None
        self.error: BaseException | None = None
        self.fraction = 0.0
        self.message = ""
        self._signals = _WorkerSignals()
        self._signals.progress.connect(self._on_progress)
        self._signals.finished.connect(self._on_finished)
        self._signals.failed.connect(self._on_failed)

    @property
    def name(self) -> str:
        return self.job.name

    @property
    def done(self) -> bool:
        return self.state != "running"

    def cancel(self) -> None:
        """Ask the job to stop (it raises ``JobCancelled`` at its next check)."""
        self.job.cancel.cancel()

    @Slot(float, str)
    def _on_progress(self, fraction: float, message: str) -> None:
        if self.state == "running":
            self.fraction, self.message = fraction, message
            self.progress.emit(fraction, message)

    @Slot(object)
    def _on_finished(self, result: Any) -> None:
        self.state, self.result, self.fraction = "finished", result, 1.0
        log.info("%s: done", self.name)
        self.finished.emit(result)
        self.ended.emit(self)

    @Slot(object)
    def _on_failed(self, error: BaseException) -> None:
        self.error = error
        if isinstance(error, JobCancelled):
            self.state = "cancelled"
            log.info("%s: cancelled", self.name)
        else:
            self.state = "failed"
        self.failed.emit(error)
        self.ended.emit(self)


class JobRunner(QObject):
    """Submits jobs to a thread pool and keeps the running ones.

    Signals: ``started(handle)``, ``ended(handle)``, ``busy_changed(bool)``.
    """

    started = Signal(object)
    ended = Signal(object)
    busy_changed = Signal(bool)

    def __init__(self, parent: QObject | None = None, max_threads: int = 2) -> None:
        super().__init__(parent)
        self.pool = QThreadPool(self)
        self.pool.setMaxThreadCount(max_threads)
        self.active: list[JobHandle] = []
        self.history: list[JobHandle] = []  # the last ended handles (kept alive a while)

    def submit(self, job: Job, on_result: Callable[[Any], None] | None = None,
               on_error: Callable[[BaseException], None] | None = None) -> JobHandle:
        """Start ``job``; ``on_result(result)`` / ``on_error(exception)`` run on the GUI
        thread (``on_error`` also for a cancelled job)."""
        handle = JobHandle(job, self)
        if on_result is not None:
            handle.finished.connect(on_result)
        if on_error is not None:
            handle.failed.connect(on_error)
        handle.ended.connect(self._on_ended)
        self.active.append(handle)
        log.info("%s: started", job.name)
        self.started.emit(handle)
        if len(self.active) == 1:
            self.busy_changed.emit(True)
        runnable = _Runnable(job, handle._signals)
        runnable.setAutoDelete(False)
        handle._runnable = runnable  # owned by the handle, outlives the worker's run()
        self.pool.start(runnable)
        return handle

    @property
    def busy(self) -> bool:
        return bool(self.active)

    def cancel_all(self) -> None:
        for h in list(self.active):
            h.cancel()

    def wait(self, msecs: int = -1) -> bool:
        """Block until the pool is idle (tests, shutdown); ``True`` when it is."""
        return self.pool.waitForDone(msecs)

    @Slot(object)
    def _on_ended(self, handle: JobHandle) -> None:
        if handle in self.active:
            self.active.remove(handle)
        self.ended.emit(handle)
        self.history.append(handle)
        while len(self.history) > 50:
            self.history.pop(0).setParent(None)
        if not self.active:
            self.busy_changed.emit(False)
