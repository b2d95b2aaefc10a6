"""The HIT tissue predictor's result: :class:`TissuePrediction`.

HIT (thesis chapter 5) predicts, for every point of a body, one of five tissue classes:
``E`` (outside / empty), ``BT`` (bone tissue), ``LT`` (lean tissue), ``SAT`` (subcutaneous
adipose tissue), ``IMVAT`` (intra-muscular and visceral adipose tissue). The label values
are those of :mod:`intus.engine.segmentation.mri` and ``LabelTable.named("tissues")``:
E = 0, BT = 1, LT = 2, SAT = 3, IMVAT = 4, so a prediction and a classical segmentation of
the same scan compare voxel by voxel.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError
from ..geometry import Geometry
from ..labels import LabelMap
from ..mesh import Mesh

#: class order of :attr:`TissuePrediction.probabilities` (index k = label value k)
CLASSES: tuple[str, ...] = ("E", "BT", "LT", "SAT", "IMVAT")
#: label value of each class (identical to the index; kept explicit for readers)
CLASS_VALUES: dict[str, int] = {name: k for k, name in enumerate(CLASSES)}
#: the body's tissues (every class but E)
BODY_CLASSES: tuple[str, ...] = CLASSES[1:]


@dataclass(eq=False)
class TissuePrediction:
    """HIT's predicted tissues of one body on one target grid.

    ``labels``: the arg-max class per voxel as a :class:`LabelMap` on the target grid
    (values = :data:`CLASS_VALUES`, table ``LabelTable.named("tissues")``);
    ``probabilities``: float32 array ``(K, *labels.shape)`` (``[k, z, y, x]`` like the label
    array), class order :attr:`classes`, summing to 1 over k;
    ``classes``: the class names (:data:`CLASSES`);
    ``volumes_l``: each body class's volume in litres (voxel count x voxel volume);
    ``fractions``: each body class's share of the body volume (all classes but E), 0..1;
    ``meshes``: per body class the surface l_k = p_k / (p_k + max_{j != k} p_j) = 0.5 in
    world LPS mm (a class absent from the grid has no mesh);
    ``info``: free-form numbers about the run (timings, grid, model) for provenance.
    """

    labels: LabelMap
    probabilities: NDArray[np.float32]
    classes: tuple[str, ...] = CLASSES
    volumes_l: dict[str, float] = field(default_factory=dict)
    fractions: dict[str, float] = field(default_factory=dict)
    meshes: dict[str, Mesh] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        p = np.asarray(self.probabilities, dtype=np.float32)
        if p.ndim != 4 or p.shape[0] != len(self.classes) or p.shape[1:] != self.labels.shape:
            raise InputError(f"tissue probabilities must be ({len(self.classes)}, {self.labels.shape}), "
                             f"got {p.shape}")
        self.probabilities = p
        self.classes = tuple(self.classes)

    @property
    def geometry(self) -> Geometry:
        """The target grid (world LPS mm)."""
        return self.labels.geometry

    def probability(self, name: str) -> NDArray[np.float32]:
        """The probability map ``[z, y, x]`` of class ``name`` (e.g. ``"SAT"``)."""
        try:
            return self.probabilities[self.classes.index(name)]
        except ValueError as e:
            raise InputError(f"no tissue class {name!r}; classes are {', '.join(self.classes)}") from e

    def uncertainty(self) -> NDArray[np.float32]:
        """Per-voxel uncertainty 0..1: 1 - (p_first - p_second) of the two likeliest classes
        (0 = sure, 1 = a tie)."""
        top2 = np.sort(self.probabilities, axis=0)[-2:]
        return (1.0 - (top2[1] - top2[0])).astype(np.float32)


def volumes_and_fractions(labels: NDArray, voxel_volume_mm3: float,
                          classes: tuple[str, ...] = CLASSES) -> tuple[dict[str, float], dict[str, float]]:
    """Litres and body fractions (0..1) of each body class (all but index 0 = E) of a label
    array whose values are class indices, with voxels of ``voxel_volume_mm3``."""
    counts = np.bincount(np.asarray(labels, dtype=np.uint8).ravel(), minlength=len(classes))
    body = float(counts[1:len(classes)].sum())
    vols = {name: float(counts[k]) * voxel_volume_mm3 * 1e-6 for k, name in enumerate(classes) if k}
    fr = {name: (float(counts[k]) / body if body else 0.0) for k, name in enumerate(classes) if k}
    return vols, fr
