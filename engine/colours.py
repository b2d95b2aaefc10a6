"""The one colour scheme of Intus: every overlay role's colour, RGB 0..255 (Qt/VTK-free).

Each thing a user can see at the same time as another gets its own hue, so a colour on the
screen names one thing. Yellow belongs to fat alone (the tissue convention: SAT is yellow,
IMVAT orange); the crosshair, ground truth, the fitted body and the agreement maps keep out
of it:

* crosshair lines (the colour of the view a line shows): axial red, coronal green,
  sagittal blue (3D Slicer's red/green, with blue for its yellow); on the DXA view light grey;
* ground truth (a phantom's truth meshes and outlines): teal :data:`TRUTH`;
* a fitted body (mesh and outline): violet :data:`FIT`; flagged as failed: magenta
  :data:`FIT_FLAGGED`;
* predicted bones: bone white :data:`BONE`;
* measurements (rulers, angles, landmark points): lime :data:`MEASUREMENT`;
* agreement of a projected body with the DXA skin mask (:data:`BODY_AGREEMENT`): model only
  blue, mask only red, both green; of a projected skeleton with the DXA bone mask
  (:data:`BONE_AGREEMENT`, the OSSO thesis's colours): prediction only green, mask only
  orange, both white.

The label tables in ``resources/labels`` (``tissues.json``, ``agreement.json``,
``osso_agreement.json``) use these values; a test keeps them in step.
"""
from __future__ import annotations

RGB = tuple[int, int, int]

#: fat (the SAT label): the only yellow of the scheme; IMVAT is orange
FAT: RGB = (230, 220, 70)
VISCERAL_FAT: RGB = (255, 150, 40)
#: bone (BT label, predicted bone meshes)
BONE: RGB = (241, 214, 145)
#: ground truth shown beside a result (a phantom's truth meshes and their outlines)
TRUTH: RGB = (0, 200, 200)
#: a fitted body, and one flagged as failed
FIT: RGB = (150, 100, 255)
FIT_FLAGGED: RGB = (240, 80, 200)

#: rulers, angles and landmark points drawn on the slices and the DXA (app/views/tools):
#: lime, a hue nothing else on screen uses (not yellow: hue 80 degrees)
MEASUREMENT: RGB = (170, 255, 0)

#: crosshair line of each orientation in the other views (the colour of the view it shows)
CROSSHAIR: dict[str, RGB] = {"axial": (237, 84, 79), "coronal": (110, 191, 89), "sagittal": (80, 140, 255)}
#: crosshair lines on the DXA view
DXA_CROSSHAIR: RGB = (225, 225, 225)

#: a fitted body's A-P projection against the DXA skin mask (values 1, 2, 3 of agreement.json)
MODEL_ONLY: RGB = (40, 110, 255)
SKIN_MASK_ONLY: RGB = (235, 45, 35)
BODY_BOTH: RGB = (40, 200, 70)
BODY_AGREEMENT: dict[str, RGB] = {"Model only": MODEL_ONLY, "Mask only": SKIN_MASK_ONLY, "Both": BODY_BOTH}

#: a predicted skeleton's A-P projection against the DXA bone mask (osso_agreement.json;
#: OSSO thesis: green prediction only, orange mask only, white both)
PREDICTION_ONLY: RGB = (40, 200, 60)
BONE_MASK_ONLY: RGB = (255, 150, 30)
BONE_BOTH: RGB = (255, 255, 255)
BONE_AGREEMENT: dict[str, RGB] = {"Prediction only": PREDICTION_ONLY, "Bone mask only": BONE_MASK_ONLY,
                                  "Both": BONE_BOTH}


def unit(rgb: RGB) -> tuple[float, float, float]:
    """``rgb`` (0..255) as VTK's 0..1 floats."""
    return (rgb[0] / 255.0, rgb[1] / 255.0, rgb[2] / 255.0)


def is_yellow(rgb: RGB) -> bool:
    """Whether a colour reads as yellow: hue 40-70 degrees, saturated and bright (what the
    scheme keeps for fat)."""
    import colorsys

    h, s, v = colorsys.rgb_to_hsv(*unit(rgb))
    return 40.0 <= h * 360.0 <= 70.0 and s >= 0.3 and v >= 0.6
