"""The CSC network, its run-time wrapper, training and configuration keys (pure, small)."""
import numpy as np
import pandas as pd
import pytest
import torch

from endurl.csc.bench import bench_csc_inference
from endurl.csc.dataset import OBS_COLUMNS
from endurl.csc.labels import N_STAGES
from endurl.csc.model import CongestionStageClassifier, CSCNet
from endurl.csc.train import CSCConfig, split_runs, train_csc


def test_network_is_20_32_16_16_6_relu():
    net = CSCNet()
    linears = [m for m in net.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(20, 32), (32, 16), (16, 16), (16, 6)]
    assert sum(isinstance(m, torch.nn.ReLU) for m in net.modules()) == 3


def test_predict_one_hot_and_round_trip(tmp_path):
    torch.manual_seed(0)
    clf = CongestionStageClassifier(CSCNet(), {"env": "ring"})
    obs = np.random.default_rng(0).uniform(-1, 1, (50, 20)).astype(np.float32)
    pred = clf.predict(obs)
    assert pred.shape == (50,) and pred.dtype == np.int64 and set(pred) <= set(range(N_STAGES))
    oh = clf.one_hot(obs)
    assert oh.shape == (50, 6) and (oh.sum(axis=1) == 1).all() and (oh.argmax(axis=1) == pred).all()
    np.testing.assert_array_equal(pred, clf.logits(obs).argmax(axis=1))
    back = CongestionStageClassifier.load(clf.save(tmp_path / "csc_state.pt"))
    np.testing.assert_array_equal(back.predict(obs), pred)
    assert back.meta == {"env": "ring"}
    assert CongestionStageClassifier.load(tmp_path).predict(obs[:3]).tolist() == pred[:3].tolist()  # a directory
    assert clf.predict(np.zeros((0, 20))).shape == (0,)


def test_bad_inputs():
    clf = CongestionStageClassifier(CSCNet())
    with pytest.raises(ValueError, match="obs"):
        clf.predict(np.zeros((4, 18)))
    with pytest.raises(FileNotFoundError, match="path_or_uri"):
        CongestionStageClassifier.load("/nonexistent/csc_state.pt")


def _learnable_samples(n_runs=4, per_run=900, seed=0, shuffle_targets=False):
    """Targets decided by the RV's speed bin (learnable), half of them 'transitions'."""
    rng = np.random.default_rng(seed)
    frames = []
    for r in range(n_runs):
        X = rng.uniform(0, 1, (per_run, 20)).astype(np.float32)
        fut = np.minimum((X[:, 1] * N_STAGES).astype(int), N_STAGES - 1)
        if shuffle_targets:
            fut = rng.permutation(fut)
        lab = np.where(rng.random(per_run) < 0.5, fut, (fut + 1) % 5)
        df = pd.DataFrame(X, columns=OBS_COLUMNS)
        df["label"], df["label_future"] = lab, fut
        df["run_id"], df["condition"], df["seed"], df["env"] = f"r{r}", float(r), 0, "ring"
        frames.append(df)
    return pd.concat(frames, ignore_index=True)


def test_training_learns_held_out_and_keeps_best_validation_epoch():
    res = train_csc(_learnable_samples(), "ring", epochs=6, batch_size=32, lr=0.01, seed=0)
    assert res.test_accuracy > 0.85
    assert res.best_epoch == int(res.history["val_accuracy"].idxmax()) + 1
    assert len(res.history) == 6 and set(res.history.columns) >= {"train_loss", "val_accuracy"}
    assert not set(res.splits["test"]) & set(res.splits["train"]) and not set(res.splits["val"]) & set(res.splits["train"])
    assert res.confusion.sum() == len(res.test_y) and np.trace(res.confusion) / res.confusion.sum() == pytest.approx(res.test_accuracy)
    # the returned classifier is the best checkpoint: it reproduces the test predictions
    np.testing.assert_array_equal(res.classifier.predict(res.test_X), res.test_pred)


def test_the_same_samples_and_seed_train_the_same_weights():
    def weights(seed):
        net = train_csc(_learnable_samples(n_runs=3, per_run=300), "ring", epochs=2, batch_size=32, lr=0.01,
                        seed=seed).classifier.net
        return [p.detach().numpy().copy() for p in net.state_dict().values()]

    a, b, c = weights(0), weights(0), weights(1)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, z) for x, z in zip(a, c))


def test_held_out_accuracy_is_chance_when_targets_carry_no_signal():
    res = train_csc(_learnable_samples(shuffle_targets=True, seed=1), "ring", epochs=3, batch_size=64, lr=0.01)
    assert res.test_accuracy < 0.4  # 1/6 is chance; No vehicle (synthetic) is the only learnable class


def test_split_runs_holds_out_whole_runs_across_conditions():
    runs = pd.DataFrame([{"run_id": f"{c}-{s}", "condition": c, "seed": s} for c in (70, 90, 110, 130) for s in (0, 1, 2)])
    sp = split_runs(runs, 0.2, 0.1)
    assert sorted(r for part in sp.values() for r in part) == sorted(runs.run_id)
    assert len(sp["test"]) == 2 and len(sp["val"]) == 1
    assert len({r.split("-")[0] for r in sp["test"]}) == 2  # different conditions
    with pytest.raises(ValueError, match="3 runs"):
        split_runs(runs.head(2), 0.2, 0.1)


def test_config_key_and_validation():
    a = CSCConfig.preset("ring", "quick")
    assert a.key() == CSCConfig.preset("ring", "quick").key() and len(a.key()) == 16
    assert a.key() != CSCConfig.preset("ring", "quick", epochs=a.epochs + 1).key()
    assert a.key() != CSCConfig.preset("bottleneck", "quick").key()
    p = CSCConfig.preset("ring", "paper")
    assert (p.epochs, p.batch_size, p.lr) == (50, 32, 0.01)
    assert min(p.conditions) == 70 and max(p.conditions) == 140
    b = CSCConfig.preset("bottleneck", "paper")
    assert (b.epochs, b.batch_size, b.lr) == (100, 256, 0.001)
    assert min(b.conditions) == 3000 and max(b.conditions) == 4500
    for kwargs, field in [({"conditions": (200,)}, "conditions"), ({"epochs": 0}, "epochs"), ({"lr": -1}, "lr"),
                          ({"seeds": ()}, "seeds"), ({"test_fraction": 1.5}, "test_fraction")]:
        with pytest.raises(ValueError, match=field):
            CSCConfig.preset("ring", "quick", **kwargs)
    with pytest.raises(ValueError, match="preset"):
        CSCConfig.preset("ring", "huge")


def test_inference_cost_is_measured():
    us = bench_csc_inference(4, steps=50)
    assert 0 < us < 10_000
