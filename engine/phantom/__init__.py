"""Anatomical phantoms: digital subjects with body, bones and tissues, rendered as MRI and DXA.

Modules (import them directly; this package imports nothing heavy):

* :mod:`.subjects` -- subjects drawn from the ANSUR II survey and their Anny phenotype;
* :mod:`.tissues` -- skin, SAT, lungs, visceral and intra-muscular fat as meshes;
* :mod:`.bones` -- the true skeleton: the subject's placed BSM skeleton posed in the body, bone-length
  residuals drawn from ANSUR II (the old rough placement stays selectable);
* :mod:`.pose` -- posed phantoms (``PhantomSettings(pose="random")``): body and true skeleton
  moved together out of the lying pose, the pose truth saved;
* :mod:`.table` -- the volume-preserving flattening on the scanner table;
* :mod:`.voxelize` -- meshes to voxel fractions and projection path lengths;
* :mod:`.render_mri`, :mod:`.render_dxa` -- scanner physics shared with :mod:`engine.demo`;
* :mod:`.generate` -- :func:`~engine.phantom.generate.generate`, the study folders.
"""
from __future__ import annotations

from typing import Any

__all__ = ["generate"]


def __getattr__(name: str) -> Any:  # lazy: generate pulls in torch and the body model
    if name == "generate":
        from .generate import generate

        return generate
    raise AttributeError(name)
