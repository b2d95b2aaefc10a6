"""HIT (thesis chapter 5): the tissues inside a body -- bone, lean, subcutaneous and
intra-muscular / visceral fat -- predicted from its shape in the body model's canonical space.

* :mod:`.canonical` -- scan space <-> canonical space of a fitted body (skinning inverted per
  point from the nearest vertices, table compression field, fixed-point steps);
* :mod:`.truth` -- a phantom's ideal fit and its true deformation (to check the mapping);
* :mod:`.network`, :mod:`.data`, :mod:`.train`, :mod:`.infer`, :mod:`.prediction` -- the
  occupancy network, its training data, training, inference and result type;
* :mod:`.products` -- uncertainty overlay and exports of a prediction; :mod:`.thickness` --
  the prediction projected as a DXA sees it.

Modules are imported on demand (torch loads with the network and the mapping's builder).
"""
