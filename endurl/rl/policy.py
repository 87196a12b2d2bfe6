"""Trained policies on disk and their inference without a training process (docs/method.md §5).

A **policy directory** is what :func:`endurl.rl.train.train_policy` writes::

    <policy_dir>/policy.json     what it is: controller, role, env, penetration, obs size, network,
                                 CSC source, leader policy (followers), budget, config key
    <policy_dir>/checkpoint/     RLlib's ``algo.save_to_path()``
    <policy_dir>/training.csv    one row per PPO iteration (return, critic fit, action std); training_curve.png

:func:`load_policy` loads only the RLModule
(``<checkpoint>/learner_group/learner/rl_module/<module_id>``) with
``RLModule.from_checkpoint`` and runs ``forward_inference`` (Ray is not started). It returns the
module's Gaussian mean (deterministic: no sampling) in RLlib's normalised action space [−1, 1];
the role's adapter (:mod:`endurl.envs.adapters`) maps it onto the env's action space.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

POLICY_FILE = "policy.json"
CHECKPOINT_DIR = "checkpoint"
ROLES = ("leader", "follower", "local")


@dataclass(frozen=True)
class PolicyInfo:
    """``policy.json``: what a policy directory holds."""

    path: Path
    meta: dict

    @property
    def role(self) -> str:
        return self.meta["role"]

    @property
    def module_id(self) -> str:
        return self.meta["module_id"]

    @property
    def module_dir(self) -> Path:
        # a checkpoint-selected policy keeps its validated checkpoint apart from the last one
        return self.path / self.meta.get("checkpoint", CHECKPOINT_DIR) / "learner_group" / "learner" / "rl_module" / self.module_id


def read_policy_info(policy_dir) -> PolicyInfo:
    path = Path(policy_dir)
    f = path / POLICY_FILE
    if not f.is_file():
        raise FileNotFoundError(f"policy: {path} is not a policy directory (no {POLICY_FILE})")
    meta = json.loads(f.read_text())
    for key in ("role", "module_id", "obs_size", "controller"):
        if key not in meta:
            raise ValueError(f"policy: {f} lacks {key!r}")
    info = PolicyInfo(path.resolve(), meta)
    if not info.module_dir.is_dir():
        raise FileNotFoundError(f"policy: {path} has no RLModule checkpoint at {info.module_dir}")
    return info


class LoadedPolicy:
    """A trained RLModule: ``(n, obs_size)`` observations → its ``(n, action size)`` normalised outputs."""

    def __init__(self, info: PolicyInfo, num_threads: int | None = 1) -> None:
        import torch
        from ray.rllib.core.rl_module.rl_module import RLModule

        if num_threads is not None:
            torch.set_num_threads(num_threads)
        self._torch = torch
        self.info = info
        self.obs_size = int(info.meta["obs_size"])
        self.module = RLModule.from_checkpoint(str(info.module_dir))
        self.module.eval()

    @property
    def role(self) -> str:
        return self.info.role

    def normalized_actions(self, obs: np.ndarray) -> np.ndarray:
        """The Gaussian mean in RLlib's normalised space, (n, 1)."""
        x = np.asarray(obs, dtype=np.float32)
        if x.ndim == 1:
            x = x[None, :]
        if x.ndim != 2 or x.shape[1] != self.obs_size:
            raise ValueError(f"obs: expected shape (n, {self.obs_size}), got {np.shape(obs)}")
        torch = self._torch
        with torch.no_grad():
            out = self.module.forward_inference({"obs": torch.from_numpy(np.ascontiguousarray(x))})
        inputs = out["action_dist_inputs"].numpy()
        return inputs[:, : inputs.shape[1] // 2]  # [mean, log_std] of a diagonal Gaussian


def load_policy(policy_dir, num_threads: int | None = 1) -> LoadedPolicy:
    """Load a policy directory for inference (no Ray, no training process)."""
    return LoadedPolicy(read_policy_info(policy_dir), num_threads=num_threads)
