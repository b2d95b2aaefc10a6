"""The ``skel`` predictor: a biomechanical skeleton (BSM) inside a fitted body.

Entry point (``pyproject.toml``)::

    [project.entry-points."intus.predictors"]
    skel = "intus.plugins.skel:SkelPredictor"
"""
from .predictor import FittedBody, SkelPredictor, export_result

__all__ = ["FittedBody", "SkelPredictor", "export_result"]
