"""What a training writes into a policy directory beside :mod:`endurl.rl.policy`'s files: the
names of its files and ``policy.json`` (:func:`write_meta`: what the policy is, its
configuration key and the run's summary, with the kept checkpoint's ``actor.npz``)."""
from __future__ import annotations

import json
from pathlib import Path

from endurl.rl.config import HIDDEN, OBS_SIZE, PPO_HYPERPARAMETERS, REWARD_OF, TrainSpec
from endurl.rl.policy import POLICY_FILE, export_actor, read_policy_info

STATE_FILE = "train_state.json"
SELECTION_FILE = "selection.csv"  # one row per validated checkpoint
SELECTED_DIR = "selected_checkpoint"  # the validated checkpoint the policy keeps
SNAPSHOT_DIR = ".snapshot"  # a checkpoint as a policy directory, for the validator
PROGRESS_FILE = "training.csv"
CURVE_FILE = "training_curve.png"
SELECTION_FIGURE = "selection.png"
CSC_FILE = "csc_state.pt"


def write_meta(spec: TrainSpec, policy_dir: Path, summary: dict, leader_dir: Path | None) -> dict:
    """``policy.json`` of ``spec``'s policy in ``policy_dir`` (``summary``: the run's), and its actor."""
    from endurl.envs.observations import CSC_SOURCES

    meta = {
        "controller": spec.controller, "role": spec.role, "env": spec.env,
        "penetration": spec.trained_penetration, "reward": REWARD_OF.get(spec.controller, "rl_local"),
        "obs_size": OBS_SIZE[spec.role], "module_id": spec.module_id, "hidden": list(HIDDEN[spec.role]),
        "csc": spec.csc, "csc_file": CSC_FILE if spec.csc else None,
        # RL+L and RL+G observe no congestion stage
        "csc_source": None if spec.role in ("local", "global") else CSC_SOURCES[0] if spec.csc else CSC_SOURCES[1],
        "leader": "leader" if leader_dir is not None else None, "key": spec.key(),
        "spec": spec.fields(), "ppo": PPO_HYPERPARAMETERS, **summary,
    }
    (policy_dir / POLICY_FILE).write_text(json.dumps(meta, indent=1, default=str))
    export_actor(read_policy_info(policy_dir))  # actor.npz: the kept checkpoint's actor, what deployment loads
    return meta
