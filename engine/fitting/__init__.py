"""Fitting body models to observations (torch on the CPU, run as jobs with progress + cancel).

* :mod:`.run` - :func:`~.run.fit_input`: the fit that suits a study, scan, volume, mesh or path,
  returning a :class:`~.store.BodyFitResult` (``intus fit``, the GUI's fit panel);
* :mod:`.dxa` - shape and pose to a DXA skin mask (orthographic silhouette, OSSO);
* :mod:`.points` - shape, pose, volume and table compression to an MRI skin point cloud (HIT),
  and the shared symmetric point-to-plane energies and free-form tight fit;
* :mod:`.mesh` - registration to any surface mesh (any topology), then free-form;
* :mod:`.base` - :class:`~.base.BodyFit` (what every fit is: kind, model, shape, pose,
  placement, surface, flag) and the fit folder format;
* :mod:`.store` - the registry over the kinds: :func:`~.store.load_fit` and
  :class:`~.store.BodyFitResult`;
* :mod:`.silhouette` - projection into DXA pixel geometry, rasterised silhouettes, IoU;
* :mod:`.common` - the lying reference pose and the priors shared by the fits.

Importing :mod:`.run` or :mod:`.store` does not import torch; running or loading a fit does.
"""
