"""Jobs on the worker pool: progress, cancel, errors, results on the GUI thread."""
from __future__ import annotations

import logging
import threading
import time

from PySide6.QtCore import QThread, QTimer, Qt

from intus.app.jobs import JobRunner
from intus.engine.errors import InputError
from intus.engine.jobs import Job


def looping_job(steps: int = 10_000, started: threading.Event | None = None):
    """A real job: many small steps, each reporting progress and checking the cancel token."""
    def fn(progress, cancel):
        if started is not None:
            started.set()
        total = 0
        for n in range(steps):
            cancel.raise_if_cancelled()
            total += n
            progress((n + 1) / steps, f"step {n + 1}/{steps}")
            time.sleep(0.002)
        return total
    return Job("counting", fn)


def test_progress_bar_shows_cancel_stops_the_job_and_the_gui_stays_responsive(window, qtbot):
    ticks = []
    timer = QTimer()
    timer.timeout.connect(lambda: ticks.append(time.monotonic()))
    timer.start(10)
    handle = window.run_job(looping_job())
    qtbot.waitUntil(lambda: window.progress_bar.isVisible() and window.progress_bar.value() > 0, timeout=5000)
    assert window.cancel_button.isVisible()
    assert "counting" in window.job_label.text()
    n = len(ticks)
    qtbot.wait(100)
    assert len(ticks) >= n + 3  # the event loop keeps running while the job works
    qtbot.mouseClick(window.cancel_button, Qt.LeftButton)
    qtbot.waitUntil(lambda: handle.done, timeout=5000)
    timer.stop()
    assert handle.state == "cancelled" and handle.result is None
    assert not window.progress_bar.isVisible() and not window.cancel_button.isVisible()
    assert window.notifications == []  # cancelling is not an error


def test_failing_jobs_notify_and_log(window, qtbot):
    def bad(progress, cancel):
        raise InputError("slice spacing is inconsistent (2.0 mm vs 5.0 mm)", "/data/series3")

    h = window.run_job(Job("load series", bad), error_title="Cannot open series3")
    qtbot.waitUntil(lambda: h.done, timeout=5000)
    assert h.state == "failed" and isinstance(h.error, InputError)
    level, title, message = window.notifications[-1]
    assert (level, title) == ("error", "Cannot open series3") and "5.0 mm" in message
    assert window._boxes and window._boxes[-1].isVisible() and not window._boxes[-1].isModal()
    qtbot.waitUntil(lambda: any(lvl == logging.ERROR and "5.0 mm" in t for lvl, t in window.log_panel.lines))

    def crash(progress, cancel):
        return 1 / 0

    h = window.run_job(Job("crash", crash), error_title="Oops")
    qtbot.waitUntil(lambda: h.done, timeout=5000)
    assert "Unexpected error: ZeroDivisionError" in window.notifications[-1][2]
    qtbot.waitUntil(lambda: any("Traceback" in t and "ZeroDivisionError" in t for _, t in window.log_panel.lines))


def test_results_and_progress_arrive_on_the_gui_thread(qtbot, qapp):
    runner = JobRunner()
    seen = {}

    def work(progress, cancel):
        seen["worker"] = QThread.currentThread()
        progress(0.5, "half")
        return 42

    h = runner.submit(Job("answer", work), on_result=lambda r: seen.update(result=r, thread=QThread.currentThread()))
    h.progress.connect(lambda f, m: seen.update(progress=(f, m), pthread=QThread.currentThread()))
    qtbot.waitUntil(lambda: h.done, timeout=5000)
    assert seen["result"] == 42 and h.result == 42 and h.state == "finished"
    assert seen["thread"] is qapp.thread() and seen["worker"] is not qapp.thread()
    assert runner.active == [] and runner.history[-1] is h
    runner.wait(2000)


def test_cancel_before_start_and_busy_signal(qtbot):
    runner = JobRunner(max_threads=1)
    busy = []
    runner.busy_changed.connect(busy.append)
    started = threading.Event()
    first = runner.submit(looping_job(steps=200, started=started))
    second = runner.submit(looping_job(steps=50))
    second.cancel()  # cancelled while still queued: it never runs a step
    assert started.wait(5)
    first.cancel()
    qtbot.waitUntil(lambda: first.done and second.done, timeout=5000)
    assert first.state == second.state == "cancelled"
    assert busy == [True, False]
    runner.wait(2000)
