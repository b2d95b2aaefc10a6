"""An example third-party predictor: the surface of a volume's brightest voxels.

It uses only what the predictor protocol documents (``intus.engine.predictors``: the
declarations, ``predict(inputs, settings, progress, cancel)``) and the engine's public
types; Intus's GUI knows nothing about it.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from intus.engine.errors import InputError
from intus.engine.predictors import BoolSetting, ChoiceSetting, FileSetting, Input, NumberSetting

COLOURS = {"blue": (30, 60, 250), "red": (250, 40, 30)}


def read_label_file(path: Path) -> str | None:
    """A label file is one line of text, the name the predicted surface gets."""
    text = path.read_text(encoding="utf-8", errors="replace").strip()
    if not text or "\n" in text:
        raise InputError("a label file holds one line of text (the surface's name)", path)
    return None


class ShellPredictor:
    name = "shell"
    title = "Bright shell (third-party example)"
    inputs = (Input("volume", "mri", "the volume", help="a 3-D image; its brightest voxels are outlined"),)
    outputs = ("meshes",)
    settings = (
        NumberSetting("percentile", "Brightness percentile", help="voxels above this percentile of the "
                      "non-zero values form the shell", default=80.0, minimum=50.0, maximum=99.0, unit="%"),
        ChoiceSetting("colour", "Colour", default="blue", choices=(("blue", "Blue"), ("red", "Red"))),
        BoolSetting("largest_only", "Largest piece only", default=False),
        FileSetting("label_file", "Label file", help="a text file with the surface's name",
                    filter="Text (*.txt)", validator=read_label_file, empty="named 'shell'"),
    )

    def predict(self, inputs, settings, progress, cancel):
        from intus.engine.surface import mask_surface

        image = inputs["volume"]
        a = np.asarray(image.array, float)
        progress(0.2, "threshold")
        mask = a > np.percentile(a[a > 0], settings["percentile"])
        if settings["largest_only"]:
            from scipy import ndimage

            lab, n = ndimage.label(mask)
            if n:
                mask = lab == 1 + int(np.argmax(np.bincount(lab.ravel())[1:]))
        cancel.raise_if_cancelled()
        name = "shell"
        if settings["label_file"] is not None:
            name = Path(settings["label_file"]).read_text(encoding="utf-8").strip()
        progress(0.6, "surface")
        mesh = mask_surface(mask, image.geometry, name=name, color=COLOURS[settings["colour"]])
        return {"meshes": [mesh], "voxels": int(mask.sum())}
