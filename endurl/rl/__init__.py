"""RLlib PPO training and inference of the learned RVs (docs/method.md §5). Light to import: the names
below load their modules (and Ray) on first use."""
from __future__ import annotations

_LAZY = {
    "train_policy": "endurl.rl.train",
    "bench_training": "endurl.rl.bench",
    "load_policy": "endurl.rl.policy",
    "TrainSpec": "endurl.rl.config",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'endurl.rl' has no attribute {name!r}")


__all__ = list(_LAZY)
