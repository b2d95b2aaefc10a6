"""``intus train hit`` on two small phantoms (their studies: MRI, truth tissue labels, known
body fit) predicts a third phantom of similar shape (three men of 170-172 cm, 75-76 kg)
better than chance: the training set's class frequencies per cell of canonical space, computed
here from the same training points."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from intus.engine.hit.data import phantom_example
from intus.engine.hit.infer import chance_labels, load_model, predict_tissues
from intus.engine.hit.train import chance_occupancy, class_weights, code_names, dice, point_set
from intus.engine.training import run_training

SMALL = dict(mri_spacing=(6.0, 6.0, 20.0), mri_supersample=(1, 2), table_grid_mm=10.0)
SEED, TRAIN, TEST = 7, (3, 5), 10  # sample_subject(7, i): M 1697/75.3, 1724/76.3 | 1707 mm/76.1 kg


@pytest.fixture(scope="module")
def phantoms(tmp_path_factory):
    cache = tmp_path_factory.mktemp("hit_phantoms")
    return [phantom_example(SEED, i, cache=cache, **SMALL) for i in (*TRAIN, TEST)]


@pytest.fixture(scope="module")
def studies(phantoms, tmp_path_factory):
    from intus.engine.fitting.store import BodyFitResult
    from intus.engine.study import Study

    root = tmp_path_factory.mktemp("hit_studies")
    out = []
    for ex in phantoms[:2]:
        st = Study(name=ex.name, images=[ex.mri], labels=[ex.labels], fits=[BodyFitResult.of(ex.fit)])
        st.save(root / ex.name)
        out.append(root / ex.name)
    return out


@pytest.mark.parametrize("threads,seed", [(1, 0), (2, 1)])
def test_two_phantoms_train_a_network_that_beats_chance_on_a_third(phantoms, studies, tmp_path, threads, seed):
    old = torch.get_num_threads()
    res = run_training("hit", out=tmp_path / "model", seed=seed, threads=threads,
                       options={"studies": [str(s) for s in studies], "steps": 600, "batch": 2048, "points": 20000,
                                "width": 64, "depth": 3, "frequencies": 8, "lr": 5e-3, "checkpoint_every": 200})
    assert torch.get_num_threads() == old
    card = json.loads(res.card.read_text())
    assert card["trainer"] == "hit" and "hit_tissues.npz" in card["files"]
    assert res.metrics["train_subjects"] == 2 and res.metrics["final_loss"] < 0.6  # ln 5 = 1.61
    net = load_model(tmp_path / "model" / "hit_tissues.npz")
    assert net.spec.training["train"] == [p.name for p in phantoms[:2]]

    test = phantoms[2]
    truth = test.labels.array
    pred = predict_tissues(net, test.fit, test.labels.geometry, test.labels.shape, sex=test.sex, meshes=False)
    # chance from the same training points (the trainer's sampling, same seed)
    ps = point_set(phantoms[:2], 20000, seed, net.spec.canonical, code_names())
    # the loss's class weights (the default exponent 0.375 of the training points' class shares) are in the header
    assert net.spec.training["class_weighting"] == "0.375"
    w = class_weights(ps.classes, 0.375)
    assert net.spec.training["class_weights"] == pytest.approx(dict(zip(("E", "BT", "LT", "SAT", "IMVAT"), w)))
    share = np.bincount(ps.classes, minlength=5) / len(ps.classes)
    assert float((share * w).sum()) == pytest.approx(1.0)
    assert w[4] > w[2] and w[1] > w[2]  # sparse IMVAT and thin BT weigh more than LT
    base = chance_labels(chance_occupancy(ps), test.fit, test.labels.geometry, test.labels.shape, net.spec.canonical)
    got = {k: dice(pred.labels.array, truth, k) for k in (1, 2, 3)}
    ref = {k: dice(base, truth, k) for k in (1, 2, 3)}
    assert np.mean(list(got.values())) > np.mean(list(ref.values())) + 0.03, (got, ref)  # BT, LT, SAT
    assert got[2] > ref[2] + 0.03 and got[3] > ref[3] + 0.1, (got, ref)  # LT and SAT each
    assert got[2] > 0.75 and got[3] > 0.5
    # volumes and fractions describe the label map
    body = (pred.labels.array > 0).sum()
    assert abs(sum(pred.fractions.values()) - 1.0) < 1e-9
    assert pred.fractions["SAT"] == pytest.approx((pred.labels.array == 3).sum() / body)


def test_class_weights_follow_inverse_sqrt_frequency():
    classes = np.repeat(np.arange(5), [400, 100, 400, 100, 0])  # IMVAT absent
    w = class_weights(classes)
    f = np.array([0.4, 0.1, 0.4, 0.1, 0.0])
    assert w[1] / w[0] == pytest.approx(2.0) and w[3] == pytest.approx(w[1])
    assert w[4] == pytest.approx(w[1])  # absent: the largest present weight
    assert float((f * w).sum()) == pytest.approx(1.0)
    assert np.all(class_weights(classes, "none") == 1.0)
    assert class_weights(classes, 0.5) == pytest.approx(w)  # inverse_sqrt is the exponent 0.5
    mild = class_weights(classes, "0.25")  # the CLI may pass the exponent as text
    assert mild[1] / mild[0] == pytest.approx(2.0 ** 0.5) and float((f * mild).sum()) == pytest.approx(1.0)
    assert np.all(class_weights(classes, 0) == 1.0)
    for bad in ("focal", 1.5, -0.1):
        with pytest.raises(Exception, match="class_weighting"):
            class_weights(classes, bad)
