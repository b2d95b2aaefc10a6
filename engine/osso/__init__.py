"""OSSO on a DXA scan: the skeleton inside a body, refined to the scan's bone mask.

Qt-free and torch-free at import (thesis chapter 3; :mod:`plugins.osso` runs the chain):

* :mod:`.metrics` -- the projection of a skeleton onto the DXA grid, the agreement map
  (prediction only / bone mask only / both) and the section 3.5 metrics (intersection ratio,
  directed and symmetric Hausdorff distances, Dice, share of the projection inside the mask);
* :mod:`.groups` -- the bone groups of the stitched-puppet refinement and their stitches;
* :mod:`.refine` -- the refinement: per bone group an in-plane similarity fitted to the bone
  mask, carried back to the 3-D bones;
* :mod:`.landmarks` -- bony landmarks on posed bone meshes, 2-D and 3-D;
* :mod:`.kinematic` -- the refined skeleton as a kinematic model (bone scales, pose, joint
  offsets) for the ``.osim`` + ``.mot`` exports.
"""
