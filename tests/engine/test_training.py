"""The trainer registry behind ``intus train NAME``: one CLI shape, a model card beside the weights."""
from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from intus.app.cli import main
from intus.engine.errors import InputError, ModelError
from intus.engine.training import BUILTIN, get_trainer, register_trainer, run_training, trainer_names, unregister_trainer


def _line_fit(out, data=None, seed=0, threads=1, progress=None, cancel=None, degree=1, points=200):
    """Least-squares polynomial through noisy samples of y = 3 x - 1 (or the CSV ``data``: x,y)."""
    import torch

    if data is not None:
        xy = np.loadtxt(data, delimiter=",", skiprows=1)
        x, y = xy[:, 0], xy[:, 1]
    else:
        rng = np.random.default_rng(seed)
        x = rng.uniform(-1, 1, points)
        y = 3 * x - 1 + rng.normal(0, 0.05, points)
    progress(0.5, "solving")
    coef = np.polyfit(x, y, degree)
    np.savez(out / "line.npz", coef=coef)
    return {"coef": coef.tolist(), "rmse": float(np.sqrt(np.mean((np.polyval(coef, x) - y) ** 2))),
            "torch_threads": torch.get_num_threads(), "points": int(len(x))}


@pytest.fixture
def line_trainer():
    register_trainer("line", _line_fit, title="Line fit", data_help="CSV x,y")
    yield
    unregister_trainer("line")


def test_train_writes_weights_and_a_model_card_deterministically(line_trainer, tmp_path):
    a = run_training("line", out=tmp_path / "a", seed=3, threads=1, options={"points": 300})
    b = run_training("line", out=tmp_path / "b", seed=3, threads=2, options={"points": 300})
    c = run_training("line", out=tmp_path / "c", seed=4, threads=1, options={"points": 300})
    assert a.metrics["torch_threads"] == 1 and b.metrics["torch_threads"] == 2  # set for the call
    assert a.metrics["coef"] == b.metrics["coef"] != c.metrics["coef"]
    assert abs(a.metrics["coef"][0] - 3) < 0.05 and abs(a.metrics["coef"][1] + 1) < 0.05
    card = json.loads((tmp_path / "a" / "model_card.json").read_text())
    assert (card["trainer"], card["title"], card["seed"], card["threads"], card["options"]) == \
        ("line", "Line fit", 3, 1, {"points": 300})
    assert card["files"]["line.npz"]["sha256"] == hashlib.sha256((tmp_path / "a" / "line.npz").read_bytes()).hexdigest()
    assert "MODEL_CARD.md" in card["files"] and card["metrics"]["points"] == 300 and card["versions"]["python"]
    md = (tmp_path / "a" / "MODEL_CARD.md").read_text()
    assert "Line fit" in md and "seed 3" in md and "line.npz" in md


def test_the_cli_shape_data_out_seed_threads_and_progress(line_trainer, tmp_path, capsys):
    data = tmp_path / "xy.csv"
    x = np.linspace(0, 1, 50)
    np.savetxt(data, np.c_[x, 2 * x + 5], delimiter=",", header="x,y", comments="")
    rc = main(["train", "line", "--data", str(data), "--out", str(tmp_path / "m"), "--seed", "1", "--threads", "1",
               "--option", "degree=1", "--json"])
    cap = capsys.readouterr()
    assert rc == 0
    out = json.loads(cap.out)
    assert out["name"] == "line" and out["card"] == str(tmp_path / "m" / "model_card.json")
    assert np.allclose(out["metrics"]["coef"], [2, 5]) and out["metrics"]["points"] == 50
    assert "train line" in cap.err and "100.0%" in cap.err  # the progress bar on stderr
    card = json.loads((tmp_path / "m" / "model_card.json").read_text())
    assert card["data"] == str(data) and card["command"].startswith("intus train line")
    assert main(["train", "line", "--data", str(tmp_path / "missing.csv"), "--out", str(tmp_path / "n")]) == 2
    assert "no such training data" in capsys.readouterr().err


def test_unknown_trainers_and_bad_arguments_are_typed_errors(line_trainer, tmp_path):
    assert "line" in trainer_names() and set(BUILTIN) <= set(trainer_names())
    from intus.engine.skeleton.learned_training import train_skeleton

    assert get_trainer("skeleton").train is train_skeleton  # Intus's own, loaded on first use
    with pytest.raises(ModelError, match="no trainer named 'nope'.*line"):
        get_trainer("nope")
    with pytest.raises(InputError, match="--threads"):
        run_training("line", out=tmp_path, threads=0)
    with pytest.raises(InputError, match="needs --out"):
        run_training("line")
