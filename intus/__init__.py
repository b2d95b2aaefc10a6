"""Intus: predicts the anatomy inside a body from its outer shape and checks it against scans.

One import namespace: the source folders ``app/``, ``engine/``, ``plugins/`` and
``resources/`` of the checkout are installed (and imported) as ``intus.app``,
``intus.engine``, ``intus.plugins`` and ``intus.resources`` (setuptools ``package_dir`` in
``setup.py``), so no generic top-level package of those names is installed.
"""
from __future__ import annotations

__all__ = ["__version__"]


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("intus")
    except Exception:  # running from a source tree that was never installed
        return "0+unknown"


__version__ = _version()
