"""The ``hit`` predictor: soft tissues inside the body from its shape (HIT, thesis chapter 5).

Entry point (``pyproject.toml``)::

    [project.entry-points."intus.predictors"]
    hit = "intus.plugins.hit:HitPredictor"
"""
from .predictor import HitPredictor, export_result

__all__ = ["HitPredictor", "export_result"]
