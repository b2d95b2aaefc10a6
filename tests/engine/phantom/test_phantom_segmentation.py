"""The segmentation pipelines on a default-resolution phantom: Dice against its truth.

Prints the figures (run with ``-s`` to see them); the floors are set below what was
measured on several seeds, so a regression in either the phantoms or the segmentation
shows up.
"""
import numpy as np
import pytest

from intus.engine.phantom.generate import simulate_phantom
from intus.engine.segmentation import dxa_masks, segment_mri

BT, LT, SAT, IMVAT = 1, 2, 3, 4


def dice(a: np.ndarray, b: np.ndarray) -> float:
    return float(2 * np.logical_and(a, b).sum() / max(a.sum() + b.sum(), 1))


@pytest.fixture(scope="module")
def phantom():
    return simulate_phantom(7)


def test_mri_tissue_dice_on_a_phantom(phantom):
    labels = segment_mri(phantom.mri)
    truth = phantom.labels.array
    got = labels.array
    scores = {name: dice(got == v, truth == v) for v, name in ((BT, "BT"), (LT, "LT"), (SAT, "SAT"),
                                                                 (IMVAT, "IMVAT"))}
    scores["body"] = dice(got > 0, truth > 0)
    print("phantom MRI Dice: " + ", ".join(f"{k} {v:.3f}" for k, v in scores.items()))
    assert scores["body"] >= 0.95
    assert scores["LT"] >= 0.85
    assert scores["SAT"] >= 0.75
    assert scores["IMVAT"] >= 0.3
    assert scores["BT"] >= 0.05  # HIT's BT = long bones; the phantom truth counts every bone


def test_dxa_mask_agreement_on_a_phantom(phantom):
    masks = dxa_masks(phantom.dxa)
    truth = phantom.dxa_masks.array
    body_iou = float(np.logical_and(masks.array > 0, truth > 0).sum() / np.logical_or(masks.array > 0, truth > 0).sum())
    bone = dice(masks.array == 2, truth == 2)
    precision = float(np.logical_and(masks.array == 2, truth == 2).sum() / max((masks.array == 2).sum(), 1))
    print(f"phantom DXA: body IoU {body_iou:.3f}, bone Dice {bone:.3f}, bone precision {precision:.3f}")
    assert body_iou >= 0.95
    assert bone >= 0.4 and precision >= 0.9
