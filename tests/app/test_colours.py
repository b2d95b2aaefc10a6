"""One colour scheme (engine.colours): yellow is the fat label's alone; label maps drawn filled
or as outlines; a legend for agreement maps; truth hidden on opening; the view a study opens on.
Visual checks read the views' pixels back."""
from __future__ import annotations

import json

import numpy as np

from intus.app.model.document import apply_view, layer_view
from intus.app.model.fitting.layers import FIT_COLOR, FLAGGED_COLOR
from intus.app.model.layers import LabelLayer, is_truth, legend_entries, majority_space
from intus.app.views.dxa_view import DXA_CROSS_COLOR
from intus.app.views.slice_view import VIEW_COLORS
from intus.engine import colours
from intus.engine.labels import LabelMap, LabelTable
from intus.engine.paths import resources_dir
from intus.engine.surface import mask_surface


def _near(px, rgb, tol=40):
    return (np.abs(px.astype(int) - np.array(rgb)).max(axis=-1) <= tol)


def test_yellow_is_the_fat_labels_alone():
    tissues = LabelTable.named("tissues")
    assert tissues.by_name("SAT").color == colours.FAT and colours.is_yellow(colours.FAT)
    others = {"truth": colours.TRUTH, "fit": FIT_COLOR, "flagged fit": FLAGGED_COLOR,
              "DXA crosshair": tuple(round(c * 255) for c in DXA_CROSS_COLOR),
              **{f"{o} crosshair": tuple(round(c * 255) for c in rgb) for o, rgb in VIEW_COLORS.items()},
              **{f"body agreement {k}": v for k, v in colours.BODY_AGREEMENT.items()},
              **{f"bone agreement {k}": v for k, v in colours.BONE_AGREEMENT.items()}}
    assert [k for k, rgb in others.items() if colours.is_yellow(rgb)] == []
    assert colours.is_yellow((250, 205, 50)) and colours.is_yellow((237, 214, 79))  # the old fit / sagittal line
    # the agreement tables are the palette's
    for table, colour_of in (("agreement", colours.BODY_AGREEMENT), ("osso_agreement", colours.BONE_AGREEMENT)):
        labels = json.loads((resources_dir() / "labels" / f"{table}.json").read_text())["labels"]
        assert {d["name"]: tuple(d["color"]) for d in labels} == colour_of


def test_crosshair_lines_are_drawn_in_the_palette_colours(window, volume_study_no_mesh, ui):
    window.set_study(volume_study_no_mesh)
    organ = window.doc.layers.by_name("tissues")
    organ.visible = False
    views = {v.orientation: v for v in window.slice_views}
    px = ui.grab(views["coronal"])
    # the coronal view shows the sagittal line (blue) and the axial line (red); nothing yellow
    assert _near(px, colours.CROSSHAIR["sagittal"], 25).sum() > 20
    assert _near(px, colours.CROSSHAIR["axial"], 25).sum() > 20
    assert _near(px, (237, 214, 79), 25).sum() == 0


def _organ_pixels(window, ui):
    view = next(v for v in window.slice_views if v.orientation == "axial")
    organ = window.doc.layers.by_name("tissues")
    k, j, i = np.nonzero(organ.array == 2)
    g = organ.geometry
    kc = int(np.median(k))
    view.set_slice(window.doc.volume.world_to_canonical(g.index_to_world([int(i[0]), int(j[0]), kc]))[0])
    centre = view.widget_pos_at_world(g.index_to_world([int(np.median(i)), int(np.median(j)), kc]))
    edge = view.widget_pos_at_world(g.index_to_world([int(i.min()), int(np.median(j)), kc]))
    px = ui.grab(view).astype(int)
    at = lambda p: px[int(round(p.y())), int(round(p.x()))]  # noqa: E731
    return at(centre), at(edge)


def test_label_maps_drawn_filled_or_as_outlines_and_the_choice_is_saved(window, volume_study_no_mesh, ui):
    window.set_study(volume_study_no_mesh)
    organ = window.doc.layers.by_name("tissues")
    lt = np.array(organ.table.by_value(2).color)
    organ.opacity = 1.0
    organ.visible = False
    bare_centre, bare_edge = _organ_pixels(window, ui)
    organ.visible = True
    filled_centre, filled_edge = _organ_pixels(window, ui)
    assert np.abs(filled_centre - lt).max() <= 3 and np.abs(filled_edge - lt).max() <= 3
    # outline only: the panel's combo switches it; inside is the image again, the edge the label
    combo = window.layer_panel.editors[organ.uid]
    combo.setCurrentText("outline")
    assert organ.style == "outline"
    out_centre, out_edge = _organ_pixels(window, ui)
    assert np.abs(out_centre - bare_centre).max() <= 3
    assert np.abs(out_edge - lt).max() <= 3
    # saved with the study's layer display, restored on reopening
    entry = layer_view(organ)
    assert entry["style"] == "outline"
    fresh = LabelLayer(organ.labelmap)
    apply_view([fresh], {"layers": [entry]})
    assert fresh.style == "outline"
    apply_view([fresh], {"layers": [{**entry, "style": "dotted"}]})  # an unknown style changes nothing
    assert fresh.style == "outline"
    organ.style = "filled"
    assert combo.currentText() == "filled"


def test_agreement_map_has_a_legend_in_its_colours(window, dxa_study, ui):
    g = dxa_study.labels[0].geometry
    arr = np.zeros((1, 60, 40), np.uint8)
    arr[0, 10:30, 10:20], arr[0, 10:30, 20:30], arr[0, 30:50, 10:30] = 1, 2, 3
    agree = LabelMap(arr, g, LabelTable.named("agreement"), name="Body fit agreement",
                     provenance={"method": "fit-agreement"})
    dxa_study.labels.append(agree)
    window.set_study(dxa_study)
    layer = window.doc.layers.by_name("Body fit agreement")
    assert legend_entries(layer) == list(colours.BODY_AGREEMENT.items())
    assert legend_entries(window.doc.layers.by_name("masks")) == []  # not an agreement map
    view = window.dxa_view.bone_view
    px = ui.grab(view)
    h, w = px.shape[:2]
    corner = px[h // 2:, w // 2:]  # the legend: lower right
    for rgb in colours.BODY_AGREEMENT.values():
        assert _near(corner, rgb, 30).sum() > 10
    assert [t.GetInput().strip() for t in view.legend if t.GetVisibility()] == list(reversed(colours.BODY_AGREEMENT))
    layer.visible = False
    px = ui.grab(view)
    assert not any(t.GetVisibility() for t in view.legend)
    assert _near(px[h // 2:, w // 2:], colours.MODEL_ONLY, 30).sum() == 0


def test_truth_layers_start_hidden_and_a_study_opens_on_its_main_modality(window, volume_study, dxa_study, ui):
    st = volume_study
    truth = LabelMap(st.labels[0].array.copy(), st.labels[0].geometry, LabelTable.named("tissues"),
                     name="Tissues (truth)")
    st.labels.append(truth)
    st.meshes.append(mask_surface(truth.array > 0, truth.geometry, name="Bones (MRI)", color=colours.BONE))
    st.provenance["truth_layers"] = ["Bones (MRI)", "Tissues (truth)"]
    st.dxa = dxa_study.dxa  # an MRI study with a DXA scan beside it
    window.set_study(st)
    layers = window.doc.layers
    shown = {l.name: l.visible for l in layers}
    assert shown["Tissues (truth)"] is False and shown["Bones (MRI)"] is False
    assert shown["tissues"] and shown["body"] and shown["MRI"]
    bones = layers.by_name("Bones (MRI)")
    assert is_truth(bones, st) and tuple(bones.color) == colours.TRUTH
    assert not is_truth(layers.by_name("body"), st)
    assert window.tabs.currentWidget() is not window.dxa_view  # the MRI study opens on the volume
    assert window.view3d.mesh_actors[bones.uid].GetVisibility() == 0
    # shown again: its outline is drawn in the truth colour (teal), not yellow
    bones.visible = True
    view = next(v for v in window.slice_views if v.orientation == "axial")
    assert _near(ui.grab(view), colours.TRUTH, 30).sum() > 10
    # a saved display wins over the default: reopened as it was saved
    entries = [layer_view(l) for l in layers]
    st.view = {"layers": entries}
    window.set_study(st)
    assert window.doc.layers.by_name("Bones (MRI)").visible is True


def test_majority_space_counts_the_studys_own_data(dxa_study, volume_study):
    from intus.app.model.layers import layers_from_study

    assert majority_space(layers_from_study(dxa_study), dxa_study) == "dxa"
    assert majority_space(layers_from_study(volume_study), volume_study) == "volume"
    volume_study.dxa = dxa_study.dxa
    volume_study.labels.append(dxa_study.labels[0])
    volume_study.labels.append(LabelMap(dxa_study.labels[0].array, dxa_study.labels[0].geometry,
                                        LabelTable.named("dxa"), name="masks 2"))
    # DXA: the scan and two masks (3) against the MRI, its labels and its mesh (3): a tie goes to the volume
    assert majority_space(layers_from_study(volume_study), volume_study) == "volume"
    volume_study.labels.append(LabelMap(dxa_study.labels[0].array, dxa_study.labels[0].geometry,
                                        LabelTable.named("dxa"), name="masks 3"))
    assert majority_space(layers_from_study(volume_study), volume_study) == "dxa"
