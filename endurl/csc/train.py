"""Training the CSC (docs/method.md §4): held-out split by run, balancing, budgets, best checkpoint.

``train_csc`` takes the samples of several runs (:func:`endurl.envs.csc_collection.collect_run`) and
returns the best-validation network and its held-out test accuracy. :class:`CSCConfig`
describes a whole CSC (data grid + budget); its :meth:`CSCConfig.key` is how later stages
find an existing CSC instead of retraining one (:func:`endurl.experiments.tracking.csc.find_existing_csc`).

Held-out data are whole runs (never steps of a training run: consecutive steps of one car are
near copies of each other): runs are ordered by (condition, seed) and evenly spaced ones are set
aside for test and validation, so every split spans the densities/inflows. Each split is
balanced on its own (so the test set is balanced as the paper's was).
"""
from __future__ import annotations

import copy
import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
import pandas as pd
import torch
from torch import nn

from endurl.csc.dataset import HORIZON_STEPS, BalancedSet, balance_samples, make_network
from endurl.csc.labels import N_STAGES, STAGE_NAMES
from endurl.csc.model import CongestionStageClassifier, CSCNet
from endurl.sim.networks import check_network

# bump when labels, observations or balancing change meaning: old CSCs then no longer match
CSC_FORMAT_VERSION = 1


@dataclass(frozen=True)
class TrainBudget:
    epochs: int
    batch_size: int
    lr: float


PAPER_BUDGET = {  # the paper's budgets (docs/csc.md)
    "ring": TrainBudget(epochs=50, batch_size=32, lr=0.01),
    "bottleneck": TrainBudget(epochs=100, batch_size=256, lr=0.001),
}


@dataclass(frozen=True)
class CSCConfig:
    """One CSC: where its data come from and how it is trained.

    ``conditions`` are ring densities (veh/km) or bottleneck inflows (veh/h); one collection
    run per condition × seed, ``steps`` steps each, samples from ``record_from`` on, every
    ``observer_stride``-th step.
    """

    env: str
    conditions: tuple[float, ...]
    seeds: tuple[int, ...]
    steps: int
    epochs: int
    batch_size: int
    lr: float
    record_from: int = 0
    observer_stride: int = 1
    horizon_steps: int = HORIZON_STEPS
    max_per_group: int | None = None
    test_fraction: float = 0.2
    val_fraction: float = 0.1
    train_seed: int = 0

    def __post_init__(self) -> None:
        check_network(self.env)
        object.__setattr__(self, "conditions", tuple(float(c) for c in self.conditions))
        object.__setattr__(self, "seeds", tuple(int(s) for s in self.seeds))
        name = "densities" if self.env == "ring" else "inflows"
        if not self.conditions:
            raise ValueError(f"conditions: give at least one of the {name}")
        for c in self.conditions:
            try:
                make_network(self.env, c)
            except ValueError as e:
                raise ValueError(f"conditions: {e}") from None
        if not self.seeds:
            raise ValueError("seeds: give at least one seed")
        if len(set(self.runs())) != len(self.runs()):
            raise ValueError("conditions: each condition × seed must be distinct")
        if len(self.runs()) < 3:
            raise ValueError(f"seeds: need at least 3 runs (train, validation, test); got {len(self.runs())}")
        if self.horizon_steps < 1:
            raise ValueError(f"horizon_steps: must be at least 1, got {self.horizon_steps}")
        if self.steps <= self.horizon_steps + self.record_from:
            raise ValueError(f"steps: must exceed record_from + horizon ({self.record_from + self.horizon_steps})")
        if self.record_from < 0:
            raise ValueError(f"record_from: must be non-negative, got {self.record_from}")
        if self.observer_stride < 1:
            raise ValueError(f"observer_stride: must be at least 1, got {self.observer_stride}")
        for f in ("epochs", "batch_size"):
            if getattr(self, f) < 1:
                raise ValueError(f"{f}: must be at least 1, got {getattr(self, f)}")
        if not (self.lr > 0):
            raise ValueError(f"lr: must be positive, got {self.lr}")
        if self.max_per_group is not None and self.max_per_group < 1:
            raise ValueError(f"max_per_group: must be at least 1, got {self.max_per_group}")
        if not (0 < self.test_fraction < 1):
            raise ValueError(f"test_fraction: must be in (0, 1), got {self.test_fraction}")
        if not (0 < self.val_fraction < 1) or self.test_fraction + self.val_fraction >= 1:
            raise ValueError(f"val_fraction: must be in (0, 1 − test_fraction), got {self.val_fraction}")

    def runs(self) -> list[tuple[float, int]]:
        return [(c, s) for c in self.conditions for s in self.seeds]

    def collect_kwargs(self) -> dict:
        """Keyword arguments of :func:`collect_run` shared by all runs of this CSC."""
        return {"steps": self.steps, "record_from": self.record_from, "observer_stride": self.observer_stride,
                "horizon": self.horizon_steps}

    def train_kwargs(self) -> dict:
        """Keyword arguments of :func:`train_csc`."""
        return {"epochs": self.epochs, "batch_size": self.batch_size, "lr": self.lr, "seed": self.train_seed,
                "max_per_group": self.max_per_group, "test_fraction": self.test_fraction,
                "val_fraction": self.val_fraction}

    def to_dict(self) -> dict:
        d = asdict(self)
        d["conditions"] = list(self.conditions)
        d["seeds"] = list(self.seeds)
        return d

    def key(self) -> str:
        """Stable hash of everything that determines the trained CSC (reuse by configuration)."""
        blob = json.dumps({"csc_format": CSC_FORMAT_VERSION, **self.to_dict()}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def params(self) -> dict:
        """Flat parameters for MLflow."""
        d = self.to_dict()
        d["conditions"] = ",".join(f"{c:g}" for c in self.conditions)
        d["seeds"] = ",".join(str(s) for s in self.seeds)
        d["csc_format"] = CSC_FORMAT_VERSION
        return d

    @classmethod
    def preset(cls, env: str, name: str, **overrides) -> CSCConfig:
        """``paper`` (the paper's budgets, docs/csc.md; the data grid of the paper's ranges) or ``quick``."""
        check_network(env)
        if name not in PRESETS[env]:
            raise ValueError(f"preset: unknown preset {name!r} (choose from {', '.join(PRESETS[env])})")
        return cls(env=env, **{**PRESETS[env][name], **overrides})


PRESETS: dict[str, dict[str, dict]] = {
    "ring": {
        # 8 densities × 3 seeds × 600 s from rest: start-up, free flow and waves at every density
        "paper": {"conditions": (70, 80, 90, 100, 110, 120, 130, 140), "seeds": (0, 1, 2), "steps": 6000,
                  "max_per_group": 20000, **asdict(PAPER_BUDGET["ring"])},
        # densities where all five real stages appear within 300 s
        "quick": {"conditions": (90, 100, 110, 120), "seeds": (0, 1), "steps": 3000, "max_per_group": 2000,
                  "epochs": 15, "batch_size": 32, "lr": 0.01},
    },
    "bottleneck": {
        "paper": {"conditions": (3000, 3500, 4000, 4500), "seeds": (0, 1, 2, 3), "steps": 1300,
                  "record_from": 100, "max_per_group": 20000, **asdict(PAPER_BUDGET["bottleneck"])},
        # the road is filling until ~step 500: few early samples carry queues
        "quick": {"conditions": (3500, 4000, 4500), "seeds": (0, 1), "steps": 800, "record_from": 200,
                  "observer_stride": 2, "max_per_group": 3000, "epochs": 40, "batch_size": 256, "lr": 0.001},
    },
}


# -- splitting --------------------------------------------------------------------------------
def split_runs(runs: pd.DataFrame, test_fraction: float, val_fraction: float) -> dict[str, list[str]]:
    """Assign whole runs to train / val / test; ``runs`` has ``run_id, condition, seed``.

    Runs are ordered by (seed, condition) and evenly spaced ones go to test, then val, so the
    held-out runs cover the conditions. Deterministic.
    """
    ordered = runs.drop_duplicates("run_id").sort_values(["seed", "condition", "run_id"])["run_id"].tolist()
    n = len(ordered)
    if n < 3:
        raise ValueError(f"samples: need at least 3 runs to hold out validation and test runs, got {n}")
    n_test = min(n - 2, max(1, round(test_fraction * n)))
    n_val = min(n - 1 - n_test, max(1, round(val_fraction * n)))

    def evenly(items: list[str], k: int) -> list[str]:
        pos = np.linspace(0, len(items) - 1, k + 2)[1:-1].round().astype(int)
        return [items[i] for i in sorted(set(pos.tolist()))]

    test = evenly(ordered, n_test)
    rest = [r for r in ordered if r not in test]
    val = evenly(rest, n_val)
    return {"train": [r for r in rest if r not in val], "val": val, "test": test}


# -- training ---------------------------------------------------------------------------------
@dataclass
class CSCTrainResult:
    env: str
    classifier: CongestionStageClassifier
    history: pd.DataFrame  # epoch, train_loss, train_accuracy, val_loss, val_accuracy
    best_epoch: int
    test_accuracy: float
    confusion: np.ndarray  # (6, 6), rows true stage, columns predicted
    class_counts: dict[str, dict[str, int]]  # split -> stage -> count
    balance_info: dict[str, dict]
    splits: dict[str, list[str]]
    wall_s: float
    test_X: np.ndarray = field(repr=False)
    test_y: np.ndarray = field(repr=False)
    test_pred: np.ndarray = field(repr=False)


def _evaluate(net: CSCNet, X: torch.Tensor, y: torch.Tensor, loss_fn) -> tuple[float, float, np.ndarray]:
    net.eval()
    with torch.no_grad():
        logits = net(X)
        loss = float(loss_fn(logits, y))
        pred = logits.argmax(dim=1)
    return loss, float((pred == y).float().mean()), pred.numpy()


def train_csc(samples: pd.DataFrame, env: str, *, epochs: int, batch_size: int, lr: float, seed: int = 0,
              max_per_group: int | None = None, test_fraction: float = 0.2, val_fraction: float = 0.1,
              num_threads: int = 1, progress: Callable[[dict], None] | None = None) -> CSCTrainResult:
    """Train one CSC on ``samples`` (several runs) and test it on held-out runs (docs/method.md §4).

    Cross-entropy, Adam, ``epochs`` passes over the balanced training set in shuffled batches;
    the checkpoint of the epoch with the best validation accuracy is kept and tested.
    ``progress`` gets each epoch's metrics. ``num_threads`` is torch's intra-op thread count:
    1 by default, because these batches are far too small to split (on this 2-core machine a
    second thread made each step 10–20× slower when the other core was busy); run several
    trainings side by side to use more cores.
    """
    check_network(env)
    for name, v in (("epochs", epochs), ("batch_size", batch_size)):
        if v < 1:
            raise ValueError(f"{name}: must be at least 1, got {v}")
    if not (lr > 0):
        raise ValueError(f"lr: must be positive, got {lr}")
    if "env" in samples.columns and len(samples) and set(samples["env"].unique()) != {env}:
        raise ValueError(f"env: samples are from {sorted(samples['env'].unique())}, not {env!r}")
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    splits = split_runs(samples[["run_id", "condition", "seed"]], test_fraction, val_fraction)
    sets: dict[str, BalancedSet] = {}
    for part in ("train", "val", "test"):
        sub = samples[samples["run_id"].isin(splits[part])]
        cap = max_per_group if part == "train" or max_per_group is None else max(1, max_per_group // 2)
        sets[part] = balance_samples(sub, env, rng, cap)

    threads_before = torch.get_num_threads()
    torch.set_num_threads(num_threads)
    try:
        torch.manual_seed(seed)
        gen = torch.Generator().manual_seed(seed)
        net = CSCNet()
        opt = torch.optim.Adam(net.parameters(), lr=lr)
        loss_fn = nn.CrossEntropyLoss()
        Xtr, ytr = torch.from_numpy(sets["train"].X), torch.from_numpy(sets["train"].y)
        Xva, yva = torch.from_numpy(sets["val"].X), torch.from_numpy(sets["val"].y)
        Xte, yte = torch.from_numpy(sets["test"].X), torch.from_numpy(sets["test"].y)
        rows, best_acc, best_epoch, best_state = [], -1.0, 0, None
        for epoch in range(1, epochs + 1):
            net.train()
            order = torch.randperm(len(ytr), generator=gen)
            loss_sum, correct = 0.0, 0
            for start in range(0, len(order), batch_size):
                b = order[start:start + batch_size]
                logits = net(Xtr[b])
                loss = loss_fn(logits, ytr[b])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                loss_sum += loss.item() * len(b)
                correct += int((logits.argmax(dim=1) == ytr[b]).sum())
            val_loss, val_acc, _ = _evaluate(net, Xva, yva, loss_fn)
            row = {"epoch": epoch, "train_loss": loss_sum / len(ytr), "train_accuracy": correct / len(ytr),
                   "val_loss": val_loss, "val_accuracy": val_acc}
            rows.append(row)
            if val_acc > best_acc:
                best_acc, best_epoch, best_state = val_acc, epoch, copy.deepcopy(net.state_dict())
            if progress is not None:
                progress(row)
        net.load_state_dict(best_state)
        _, test_acc, test_pred = _evaluate(net, Xte, yte, loss_fn)
    finally:
        torch.set_num_threads(threads_before)
    confusion = np.zeros((N_STAGES, N_STAGES), dtype=np.int64)
    np.add.at(confusion, (sets["test"].y, test_pred), 1)
    meta = {"env": env, "stages": list(STAGE_NAMES), "horizon_steps": HORIZON_STEPS, "best_epoch": best_epoch,
            "test_accuracy": test_acc}
    return CSCTrainResult(
        env=env, classifier=CongestionStageClassifier(net, meta, num_threads=None),
        history=pd.DataFrame(rows), best_epoch=best_epoch, test_accuracy=test_acc, confusion=confusion,
        class_counts={part: s.class_counts() for part, s in sets.items()},
        balance_info={part: s.info for part, s in sets.items()}, splits=splits,
        wall_s=time.perf_counter() - t0, test_X=sets["test"].X, test_y=sets["test"].y, test_pred=test_pred,
    )
