"""A grayscale method started on a colour (RGB) volume asks which grayscale image to use
(luminance, R, G or B) and runs on it: the segmentation's label map is the one the engine
makes from that channel; the MRI body fit gets the channel; cancelling runs nothing."""
from __future__ import annotations

import numpy as np
import pytest

from intus.app import dialogs
from intus.engine.errors import InputError, JobCancelled
from intus.engine.image import Image
from intus.engine.study import Study


@pytest.fixture
def rgb_study(volume_study_no_mesh) -> Study:
    """The conftest's ellipsoid body as a colour volume: G carries the body, R the inverse
    gradient, B a constant (so each channel segments differently)."""
    base = volume_study_no_mesh.images[0]
    a = base.array.astype(np.float64)
    g = np.clip(a * 255.0 / a.max(), 0, 255)
    r = np.where(a > 0, 255 - g, 20)
    rgb = np.stack([r, g, np.full_like(g, 90)], axis=-1).astype(np.uint8)
    st = Study(name="colour")
    st.images.append(Image(rgb, base.geometry, name="colour MRI", modality="MR", rgb=True))
    return st


def _idle(win, qtbot):
    qtbot.waitUntil(lambda: not win.runner.active, timeout=60000)


def test_the_dialog_offers_luminance_and_each_channel(qapp, monkeypatch):
    from PySide6.QtWidgets import QInputDialog

    asked = []

    def get_item(parent, title, label, items, current, editable):
        asked.append((label, list(items)))
        return items[2], True  # the green channel

    monkeypatch.setattr(QInputDialog, "getItem", get_item)
    assert dialogs.ask_channel(None, "colour MRI", "MRI tissue segmentation") == "g"
    label, items = asked[0]
    assert "colour MRI" in label and "grayscale" in label
    assert [k for k, t in dialogs.CHANNEL_CHOICES if t in items] == ["luminance", "r", "g", "b"]
    monkeypatch.setattr(QInputDialog, "getItem", lambda *a: ("", False))
    assert dialogs.ask_channel(None, "colour MRI", "x") is None


@pytest.mark.parametrize("channel", ["g", "luminance"])
def test_segmentation_of_a_colour_volume_runs_on_the_chosen_channel(window, qtbot, monkeypatch, channel, rgb_study):
    from intus.engine.segmentation import segment

    win = window
    st = rgb_study
    win.set_study(st)
    asked = []
    monkeypatch.setattr(dialogs, "ask_channel", lambda parent, name, method: asked.append((name, method)) or channel)
    n = len(win.doc.layers)
    assert win.run_segmentation("mri-classic") is not None
    _idle(win, qtbot)
    assert not [x for x in win.notifications if x[0] == "error"], win.notifications
    assert asked == [("colour MRI", "T1 MRI tissues: N4, fuzzy c-means, fascia split")]
    assert len(win.doc.layers) == n + 1
    got = win.doc.layers[-1].labelmap
    want = segment(st.images[0].grayscale(channel), "mri-classic")
    assert got.array.shape == st.images[0].shape and np.array_equal(got.array, want.array)
    assert got.array.any()
    # the engine alone refuses the colour volume with the choices
    with pytest.raises(InputError, match="channel='luminance'"):
        segment(st.images[0], "mri-classic")


def test_cancelling_the_channel_question_runs_nothing(window, qtbot, monkeypatch, rgb_study):
    win = window
    win.set_study(rgb_study)
    asked = []
    monkeypatch.setattr(dialogs, "ask_channel", lambda parent, name, method: asked.append(method))
    n = len(win.doc.layers)
    assert win.run_segmentation("mri-classic") is None
    panel = win.fit_panel
    panel.raise_()
    qtbot.waitUntil(lambda: panel.specs is not None, timeout=15000)
    panel.kind_combo.setCurrentIndex(panel.kind_combo.findData("mri"))
    assert panel.run_fit() is None and panel.handle is None
    assert asked == ["T1 MRI tissues: N4, fuzzy c-means, fascia split", "The MRI body fit"]
    _idle(win, qtbot)
    assert len(win.doc.layers) == n and not win.notifications


def test_the_mri_fit_of_a_colour_volume_gets_the_chosen_channel(window, qtbot, monkeypatch, rgb_study):
    from intus.engine.body import cache
    from intus.engine.fitting import run
    from intus.engine.jobs import Job

    win = window
    st = rgb_study
    win.set_study(st)
    panel = win.fit_panel
    panel.raise_()  # the panel loads its option specs when first shown
    qtbot.waitUntil(lambda: panel.specs is not None, timeout=15000)
    calls = []

    def fit_input(study, *, kind=None, item=None, progress=None, cancel=None, **weights):
        calls.append((kind, item, weights))
        raise JobCancelled("stopped by the test before optimising")

    monkeypatch.setattr(run, "fit_input", fit_input)
    monkeypatch.setattr(cache, "ensure_cache_job", lambda *a, **k: Job("cache", lambda p, c: None))
    monkeypatch.setattr(dialogs, "ask_channel", lambda *a: "r")
    idx = panel.kind_combo.findData("mri")
    panel.kind_combo.setCurrentIndex(idx)
    assert panel.run_fit() is not None
    _idle(win, qtbot)
    assert calls and calls[0][0] == "mri" and calls[0][2]["channel"] == "r"
    # the engine's MRI fit accepts the setting and masks that channel
    opts, extra = run._split("mri", calls[0][2])
    img = st.images[0]
    assert np.array_equal(run.body_mask(img, channel=extra["channel"]), run.body_mask(img.grayscale("r")))
