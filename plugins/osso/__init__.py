"""The ``osso`` predictor: the skeleton inside a body from a whole-body DXA scan, refined to
the scan's bone mask (OSSO, thesis chapter 3).

Entry point (``pyproject.toml``)::

    [project.entry-points."intus.predictors"]
    osso = "intus.plugins.osso:OssoPredictor"
"""
from .predictor import OssoPredictor, export_result, projection_labelmap, refined_kinematic_skeleton, run_chain

__all__ = ["OssoPredictor", "export_result", "projection_labelmap", "refined_kinematic_skeleton", "run_chain"]
