"""Package layout (the rest of the metadata is in pyproject.toml).

The top-level source folders are installed under one namespace: ``app/`` as ``intus.app``,
``engine/`` as ``intus.engine``, ``plugins/`` as ``intus.plugins``, ``resources/`` (data files)
as ``intus.resources``; ``intus/`` holds the namespace's ``__init__`` and ``__main__``.
"""
from setuptools import find_packages, setup

FOLDERS = ("app", "engine", "plugins", "resources")

packages = ["intus"]
package_dir = {"intus": "intus"}
for folder in FOLDERS:
    package_dir[f"intus.{folder}"] = folder
    packages += [f"intus.{folder}"] + [f"intus.{folder}.{p}" for p in find_packages(folder)]

setup(
    packages=packages,
    package_dir=package_dir,
    package_data={"intus.resources": ["**/*.json", "**/*.npz", "**/*.md", "**/*.txt", "**/*.png",
                                      "**/*.svg", "**/*.pt", "**/*.safetensors"],
                  "": ["*.json"]},
)
