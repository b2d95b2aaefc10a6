"""A body fitted in one position (a supine DXA scan) drawn on a scan taken in another (a prone
MRI) is flagged on its layer (warning icon, tooltip) and in the log, not silently overlaid."""
from __future__ import annotations

import logging

from intus.app.model.fitting.layers import fit_layers, is_fit_layer, unique_fit_name
from intus.app.panels.layer_panel import layer_tooltip, layer_warnings

from .test_fit_panel import FakeFit, dxa_result, panel  # noqa: F401  (the panel fixture)


def _mri_and_dxa(volume_study, dxa_study, mri_position):
    volume_study.images[0].metadata["patient_position"] = mri_position
    dxa_study.dxa.metadata["position"] = "supine"
    volume_study.dxa = dxa_study.dxa
    volume_study.labels.append(dxa_study.labels[0])  # the skin mask the DXA fit keeps
    return volume_study


def test_a_supine_dxa_fit_over_a_prone_mri_is_flagged(window, panel, volume_study, dxa_study, qtbot,  # noqa: F811
                                                       monkeypatch, caplog):
    FakeFit(monkeypatch, [dxa_result()])
    window.set_study(_mri_and_dxa(volume_study, dxa_study, "HFP"))
    panel.kind_combo.setCurrentIndex(panel.kind_combo.findData("dxa"))
    with caplog.at_level(logging.WARNING):
        handle = panel.run_fit()
        qtbot.waitUntil(lambda: handle.done, timeout=10000)
    body = next(l for l in window.doc.layers if is_fit_layer(l) and l.kind == "mesh")
    (warning,) = layer_warnings(body)
    assert "fitted supine" in warning and "'MRI' was taken prone" in warning
    item = window.layer_panel.items[body.uid]
    assert not item.icon(0).isNull()  # the warning icon
    assert "warning: DXA body fit was fitted supine" in layer_tooltip(body) == item.toolTip(0)
    assert any("was taken prone" in r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)
    agree = next(l for l in window.doc.layers if is_fit_layer(l) and l.kind == "labels")
    assert layer_warnings(agree) == []  # the agreement map lies on the DXA it was fitted to
    # reopened, the study says so too
    window.set_study(window.doc.snapshot())
    assert any("was taken prone" in w for w in window.doc.study.warnings)


def test_the_same_position_is_not_flagged(window, volume_study, dxa_study):
    st = _mri_and_dxa(volume_study, dxa_study, "HFS")
    body = fit_layers(dxa_result(), st)[0]
    assert layer_warnings(body) == []
    st.images[0].metadata.pop("patient_position")  # not known: nothing claimed
    assert layer_warnings(fit_layers(dxa_result(), st)[0]) == []


def test_fit_names_are_kept_apart():
    assert unique_fit_name("Body fit", []) == "Body fit"
    assert unique_fit_name("Body fit", ["Body fit"]) == "Body fit 2"
    assert unique_fit_name("Body fit", ["Body fit", "Body fit 2", "Body fit 3"]) == "Body fit 4"
