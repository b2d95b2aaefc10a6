"""Biomechanical skeleton models: OpenSim models, forward kinematics, bone meshes, BSM.

* :mod:`.osim` -- read ``.osim`` files (OpenSim 4 and 3.x layouts) into dataclasses.
* :mod:`.functions` -- OpenSim coordinate functions (SimmSpline as OpenSim evaluates it).
* :mod:`.kinematics` -- batched, differentiable torch forward kinematics (``fk``).
* :mod:`.geometry` -- bone meshes, posing, the OpenSim -> LPS mm world transform.
* :mod:`.bsm` -- the SKEL-style BSM skeleton (split spine, scapulothoracic joints, 46 DOF).
* :mod:`.data` -- the default Rajagopal 2015 model and ANSUR II tables (from nimblephysics).
* :mod:`.bony` -- bony landmarks as vertex sets on the BSM bone meshes.
* :mod:`.placement` -- the skeleton inside a body (rule-based; ``skeleton="learned"`` by default).
* :mod:`.shape` / :mod:`.learned` -- the skeleton shape vector and the regressor learned from
  ANSUR II (:mod:`.ansur`: its subjects and the body fitted to their outside measurements).

Importing a submodule other than :mod:`.data` imports torch; import lazily from GUI code.
"""
