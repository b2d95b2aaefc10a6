import io
import threading

import pytest

from intus.engine.errors import JobCancelled
from intus.engine.jobs import CancelToken, Job, Progress, TextProgressBar


def counting_job(n: int):
    def fn(progress: Progress, cancel: CancelToken) -> int:
        total = 0
        for i in range(n):
            cancel.raise_if_cancelled()
            total += i
            progress((i + 1) / n, f"step {i + 1}")
        return total

    return Job("count", fn)


def test_job_reports_progress_and_returns():
    seen = []
    assert counting_job(10).run(lambda f, m: seen.append((f, m))) == 45
    assert seen[0] == (0.1, "step 1") and seen[-1] == (1.0, "step 10")
    assert all(a[0] <= b[0] for a, b in zip(seen, seen[1:]))


def test_sub_progress_maps_onto_range():
    seen = []
    p = Progress(lambda f, m: seen.append(f)).sub(0.5, 1.0).sub(0.0, 0.5)
    p(0.0)
    p(1.0)
    p(2.0)  # clamped
    assert seen == [0.5, 0.75, 0.75]


def test_cancel_from_another_thread_stops_the_job():
    job = counting_job(10**9)
    started = threading.Event()

    def fn(progress, cancel):
        started.set()
        return job.fn(progress, cancel)

    j = Job("long", fn)
    threading.Timer(0.05, j.cancel.cancel).start()
    with pytest.raises(JobCancelled):
        j.run()
    assert started.is_set()


def test_text_progress_bar_draws_to_stream():
    buf = io.StringIO()
    bar = TextProgressBar("load", stream=buf, width=10)
    counting_job(4).run(bar)
    out = buf.getvalue()
    assert "load [##########] 100.0%" in out and out.endswith("s\n")
