"""The wheel installs and runs outside the source tree.

A copy of the sources is built into a wheel (``python -m build --wheel --no-isolation``; setuptools
builds wheels itself, the ``wheel`` package of the build requirements is not needed),
installed with ``--no-deps`` into a fresh virtual environment that reuses the installed
dependencies (``--system-site-packages`` plus a ``.pth`` line naming this environment's
site-packages, appended after the new environment's own, so the editable checkout install
never shadows the wheel), and run from a temporary folder: ``intus info``, ``intus demo
--analytic``, ``intus fit``, ``intus predict skel``.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SOURCES = ("setup.py", "pyproject.toml", "README.md", "intus", "app", "engine", "plugins", "resources")


def _run(cmd, cwd, env, timeout=300):
    p = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, f"{' '.join(map(str, cmd))} failed ({p.returncode}):\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
    return p.stdout


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    src = tmp_path_factory.mktemp("src")
    for name in SOURCES:
        s = ROOT / name
        if s.is_dir():
            shutil.copytree(s, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(s, src / name)
    dist = tmp_path_factory.mktemp("dist")
    _run([sys.executable, "-m", "build", "--wheel", "--no-isolation", "--skip-dependency-check", "--outdir", str(dist)], src, dict(os.environ))
    wheel = next(dist.glob("intus-*.whl"))
    venv = tmp_path_factory.mktemp("venv") / "env"
    _run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip", str(venv)], src, dict(os.environ))
    py = venv / "bin" / "python"
    site = Path(_run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], src,
                     dict(os.environ)).strip())
    (site / "zz_intus_test_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    _run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "--no-index", "-q", str(wheel)],
         src, dict(os.environ))
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PATH"] = f"{venv / 'bin'}:{env.get('PATH', '')}"
    cwd = tmp_path_factory.mktemp("cwd")
    return {"wheel": wheel, "venv": venv, "py": py, "env": env, "cwd": cwd}


def test_the_wheel_holds_the_package_and_its_resources(installed):
    names = zipfile.ZipFile(installed["wheel"]).namelist()
    for want in ("intus/__init__.py", "intus/app/cli.py", "intus/engine/batch/run.py", "intus/plugins/skel/predictor.py",
                 "intus/resources/labels/tissues.json", "intus/resources/landmarks/anny.json"):
        assert want in names
    shipped = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "resources").rglob("*")
                     if p.is_file() and p.suffix in (".json", ".npz", ".md", ".txt", ".png", ".svg"))
    assert shipped and all(f"intus/{f}" in names for f in shipped)
    assert not any(n.startswith(("engine/", "app/", "tests/")) for n in names)  # no generic top-level packages
    meta = next(n for n in names if n.endswith("entry_points.txt"))
    ep = zipfile.ZipFile(installed["wheel"]).read(meta).decode()
    assert "intus = intus.app.cli:main" in ep and "skel = intus.plugins.skel:SkelPredictor" in ep


def test_the_installed_wheel_runs_info_demo_fit_and_predict_outside_the_tree(installed):
    py, env, cwd, venv = installed["py"], installed["env"], installed["cwd"], installed["venv"]
    where = _run([str(py), "-c", "import intus, intus.engine.paths as p; print(intus.__file__); "
                 "print(p.resources_dir())"], cwd, env).split()
    assert all(Path(w).resolve().is_relative_to(venv.resolve()) for w in where), where
    intus = str(venv / "bin" / "intus")
    demo = cwd / "demo"
    out = json.loads(_run([intus, "demo", "--analytic", "--out", str(demo), "--json", "-q"], cwd, env))
    assert out["dxa"] is True and (demo / "study.json").is_file()
    info = json.loads(_run([intus, "info", str(demo / "dxa"), "--json"], cwd, env))
    assert info["kind"] == "dxa" and info["sex"] in ("F", "M")
    fit = json.loads(_run([intus, "fit", str(demo / "dxa"), "--out", str(cwd / "fit"), "--json", "-q"], cwd, env))
    assert fit["kind"] == "dxa" and fit["iou"] > 0.8
    pred = json.loads(_run([intus, "predict", "skel", str(cwd / "fit"), "--out", str(cwd / "skel"), "--json", "-q"],
                           cwd, env))
    assert pred["predictor"] == "skel" and (cwd / "skel" / "skel.osim").is_file() and (cwd / "skel" / "joints.json").is_file()
    # the predictor and the landmarks came from the installed wheel, not from the checkout
    origin = _run([str(py), "-c", "import intus.plugins.skel.predictor as m, intus.engine.skeleton.landmarks as l; "
                   "print(m.__file__); print(l.__file__)"], cwd, env).split()
    assert all(not Path(o).resolve().is_relative_to(ROOT) for o in origin)
