"""Trained policies on disk and their inference without a training process (docs/method.md §5).

A **policy directory** holds::

    <policy_dir>/policy.json     what it is: controller, role, env, penetration, obs size, network,
                                 CSC source, leader policy (followers), budget, config key
    <policy_dir>/actor.npz       the actor network's weights as plain numpy arrays (the deployed
                                 policy: no RLlib, no checkpoint needed to drive it)
    <policy_dir>/checkpoint/     RLlib's ``algo.save_to_path()`` (what training resumes from;
                                 not shipped: policies/ holds policy.json + actor.npz)
    <policy_dir>/training.csv    one row per PPO iteration (return, critic fit, action std); training_curve.png

The actor is RLlib's default PPO network (endurl/rl/config.py ``model_config``): linear layers
with tanh between them, and a linear head whose output is ``[mean, log_std]`` of a diagonal
Gaussian in RLlib's normalised action space [−1, 1]. :class:`LoadedPolicy` runs RLlib's module
where the checkpoint is there, else rebuilds the same torch layers from ``actor.npz``, and
returns the mean (deterministic: no sampling); the two give the same actions bit for bit
(tests/test_policies.py). The role's adapter (:mod:`endurl.envs.adapters`) maps them onto the
env's action space.
"""
from __future__ import annotations

import json
import os
import shutil
import zipfile
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

POLICY_FILE = "policy.json"
ACTOR_FILE = "actor.npz"
CHECKPOINT_DIR = "checkpoint"
ROLES = ("leader", "follower", "local")
REQUIRED_KEYS = ("role", "module_id", "obs_size", "controller")
# the actor's parameters in RLlib's default PPO module (its state dict), in order
_ACTOR_PREFIX, _HEAD_PREFIX = "encoder.actor_encoder.net.mlp.", "pi.net.mlp."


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
    def actor_file(self) -> Path:
        return self.path / ACTOR_FILE

    @property
    def module_dir(self) -> Path:
        # a checkpoint-selected policy keeps its validated checkpoint apart from the last one
        return self.path / self.meta.get("checkpoint", CHECKPOINT_DIR) / "learner_group" / "learner" / "rl_module" / self.module_id


def read_policy_info(policy_dir) -> PolicyInfo:
    """``policy.json`` of ``policy_dir``, checked: ``FileNotFoundError`` / ``ValueError`` with one
    line naming the file that is missing or unreadable."""
    path = Path(policy_dir)
    f = path / POLICY_FILE
    if not f.is_file():
        raise FileNotFoundError(f"policy: {f} is missing ({path} is not a policy directory)")
    try:
        meta = json.loads(f.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise ValueError(f"policy: {f} is not valid JSON ({e})") from None
    missing = [k for k in REQUIRED_KEYS if not isinstance(meta, dict) or k not in meta]
    if missing:
        raise ValueError(f"policy: {f} lacks {missing[0]!r}")
    info = PolicyInfo(path.resolve(), meta)
    if not info.actor_file.is_file() and not info.module_dir.is_dir():
        raise FileNotFoundError(f"policy: {info.actor_file} is missing (and there is no RLModule checkpoint at "
                                f"{info.module_dir})")
    return info


# -- the actor's weights -----------------------------------------------------------------------------
def actor_layers_of_state(state: dict) -> list[tuple[np.ndarray, np.ndarray]]:
    """``[(weight, bias), …]`` of the actor (hidden layers, then the head) from the state dict of
    RLlib's default PPO torch module."""
    def layers(prefix: str) -> list[tuple[np.ndarray, np.ndarray]]:
        idx = sorted({int(k[len(prefix):].split(".")[0]) for k in state if k.startswith(prefix)})
        return [(np.asarray(state[f"{prefix}{i}.weight"], np.float32), np.asarray(state[f"{prefix}{i}.bias"], np.float32))
                for i in idx]

    hidden, head = layers(_ACTOR_PREFIX), layers(_HEAD_PREFIX)
    if not hidden or len(head) != 1:
        raise ValueError("state: not RLlib's default PPO module (no actor encoder and one-layer pi head)")
    return hidden + head


def write_actor(path, layers: list[tuple[np.ndarray, np.ndarray]]) -> Path:
    """``actor.npz``: ``weight_<k>`` and ``bias_<k>`` per layer, the head last."""
    path = Path(path)
    arrays = {}
    for k, (w, b) in enumerate(layers):
        arrays[f"weight_{k}"], arrays[f"bias_{k}"] = np.asarray(w, np.float32), np.asarray(b, np.float32)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.npz")  # two readers may export at once
    np.savez(tmp, **arrays)
    tmp.replace(path)
    return path


def read_actor(path, obs_size: int | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """The layers of ``actor.npz``; ``ValueError`` naming the file when it is corrupt or its
    shapes do not chain (or do not take ``obs_size`` inputs)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise ValueError(f"policy: {path} is corrupt ({type(e).__name__}: {e})") from None
    n = len(arrays) // 2
    names = {f"{p}_{k}" for k in range(n) for p in ("weight", "bias")}
    if n < 2 or set(arrays) != names:
        raise ValueError(f"policy: {path} is corrupt (expected weight_k / bias_k arrays, found {sorted(arrays)})")
    layers = [(arrays[f"weight_{k}"], arrays[f"bias_{k}"]) for k in range(n)]
    width = obs_size if obs_size is not None else layers[0][0].shape[1]
    for k, (w, b) in enumerate(layers):
        if w.ndim != 2 or w.shape[1] != width or b.shape != (w.shape[0],) or w.dtype != np.float32:
            raise ValueError(f"policy: {path} is corrupt (layer {k}: weight {w.shape} {w.dtype}, bias {b.shape}, "
                             f"after {width} inputs)")
        if not (np.isfinite(w).all() and np.isfinite(b).all()):
            raise ValueError(f"policy: {path} is corrupt (layer {k} has non-finite weights)")
        width = w.shape[0]
    if width % 2:
        raise ValueError(f"policy: {path} is corrupt (the head gives {width} numbers, not [mean, log_std])")
    return layers


def _checkpoint_actor(info: PolicyInfo):
    """``(RLModule, actor layers)`` of the policy's RLlib checkpoint; torch's random state is left
    as it was (training exports between iterations)."""
    import torch
    from ray.rllib.core.rl_module.rl_module import RLModule

    with torch.random.fork_rng(devices=[]):
        module = RLModule.from_checkpoint(str(info.module_dir))
    return module, actor_layers_of_state({k: v.detach().cpu().numpy() for k, v in module.state_dict().items()})


def export_actor(info: PolicyInfo) -> list[tuple[np.ndarray, np.ndarray]]:
    """The actor's layers from the policy's RLModule checkpoint (RLlib needed once, here),
    written to ``actor.npz`` beside it where the directory is writable."""
    layers = _checkpoint_actor(info)[1]
    try:
        write_actor(info.actor_file, layers)
    except OSError:  # a read-only copy: the layers above serve this load
        pass
    return layers


def actor_forward(layers: list[tuple[np.ndarray, np.ndarray]], x: np.ndarray) -> np.ndarray:
    """The actor's forward pass in numpy (float32): ``tanh(x·Wᵀ + b)`` per hidden layer, then the
    linear head's ``[mean, log_std]``. It equals RLlib's torch module to float32 rounding (about
    1e-7, tests/test_policies.py), not bit for bit: BLAS libraries sum in their own order."""
    h = x
    for k, (w, b) in enumerate(layers):
        h = h @ w.T + b
        if k < len(layers) - 1:
            h = np.tanh(h)
    return h


FORWARDS = ("torch", "numpy")


class LoadedPolicy:
    """A trained actor: ``(n, obs_size)`` observations → its ``(n, action size)`` normalised outputs.

    ``forward="torch"`` (the default): a directory with its RLlib checkpoint (a training output:
    the policy cache, a trial, a checkpoint being validated) loads RLlib's module from it, as
    training always has, so that loading a leader inside a training env draws torch's random
    state as it did when the published policies were trained. A directory with ``actor.npz``
    only (the shipped set) loads the same layers from it. The two give the same actions bit for
    bit (tests/test_policies.py), and the published tables reproduce from either.

    ``forward="numpy"``: :func:`actor_forward` on the layers of ``actor.npz`` (exported from the
    checkpoint where it is missing): no torch, and a third of the time per call; its actions
    differ from torch's in the last float32 bits, so a run's trajectory, and its metrics, are
    not bit for bit those of the torch forward."""

    def __init__(self, info: PolicyInfo, num_threads: int | None = 1, forward: str = "torch") -> None:
        if forward not in FORWARDS:
            raise ValueError(f"policy_forward: must be one of {', '.join(FORWARDS)}, got {forward!r}")
        self.info = info
        self.obs_size = int(info.meta["obs_size"])
        if forward == "numpy":
            layers = (read_actor(info.actor_file, self.obs_size) if info.actor_file.is_file()
                      else export_actor(info))
            self.module = layers
            self._forward = partial(actor_forward, layers)
            self._torch = None
            return
        import torch

        if num_threads is not None:
            torch.set_num_threads(num_threads)
        self._torch = torch
        if info.module_dir.is_dir():
            from ray.rllib.core.rl_module.rl_module import RLModule

            module = RLModule.from_checkpoint(str(info.module_dir))
            module.eval()
            self.module = module
            self._forward = lambda x: module.forward_inference({"obs": x})["action_dist_inputs"]
            return
        layers = read_actor(info.actor_file, self.obs_size)
        modules = []
        with torch.random.fork_rng(devices=[]):  # the layers' own initialisation draws nothing of the caller's
            for k, (w, b) in enumerate(layers):
                linear = torch.nn.Linear(w.shape[1], w.shape[0])
                with torch.no_grad():
                    linear.weight.copy_(torch.from_numpy(w))
                    linear.bias.copy_(torch.from_numpy(b))
                modules.append(linear)
                if k < len(layers) - 1:
                    modules.append(torch.nn.Tanh())
        self.module = torch.nn.Sequential(*modules).eval()
        self._forward = self.module

    @property
    def role(self) -> str:
        return self.info.role

    def dist_inputs(self, obs: np.ndarray) -> np.ndarray:
        """The head's ``[mean, log_std]`` per observation, ``(n, 2·action size)``."""
        x = np.asarray(obs, dtype=np.float32)
        if x.ndim == 1:
            x = x[None, :]
        if x.ndim != 2 or x.shape[1] != self.obs_size:
            raise ValueError(f"obs: expected shape (n, {self.obs_size}), got {np.shape(obs)}")
        if self._torch is None:
            return self._forward(x)
        with self._torch.no_grad():
            return self._forward(self._torch.from_numpy(np.ascontiguousarray(x))).numpy()

    def normalized_actions(self, obs: np.ndarray) -> np.ndarray:
        """The Gaussian mean in RLlib's normalised space, (n, action size)."""
        inputs = self.dist_inputs(obs)
        return inputs[:, : inputs.shape[1] // 2]


def load_policy(policy_dir, num_threads: int | None = 1, forward: str = "torch") -> LoadedPolicy:
    """Load a policy directory for inference (no Ray, no training process); ``forward`` as
    :class:`LoadedPolicy` says."""
    return LoadedPolicy(read_policy_info(policy_dir), num_threads=num_threads, forward=forward)


# -- the shipped set (policies/) -------------------------------------------------------------------
CHECK_ROWS = 4  # observations of a shipped policy's recorded check


def check_observations(obs_size: int) -> np.ndarray:
    """The fixed observations a shipped policy's ``check`` records its actions on."""
    return np.random.default_rng(0).uniform(0.0, 1.0, size=(CHECK_ROWS, obs_size)).astype(np.float32)


def _space(space) -> dict:
    return {"shape": list(space.shape), "low": np.asarray(space.low, float).tolist(),
            "high": np.asarray(space.high, float).tolist()}


def ship_policy(policy_dir, target, *, source: str, lineage: dict, leader: Path | None = None) -> Path:
    """Copy the policy of ``policy_dir`` (a training output) to ``target`` as ``policy.json`` +
    ``actor.npz`` (+ its CSC), with its spaces, action mapping, lineage and recorded check."""
    info = read_policy_info(policy_dir)
    module, layers = _checkpoint_actor(info)
    target = Path(target)
    if target.exists():
        shutil.rmtree(target)
    target.mkdir(parents=True)
    write_actor(target / ACTOR_FILE, layers)
    meta = {k: v for k, v in info.meta.items() if k not in ("checkpoint", "learner_node", "env_runner_nodes")}
    if meta.get("csc_file"):
        shutil.copy2(info.path / meta["csc_file"], target / meta["csc_file"])
    if leader is not None:
        meta["leader"] = str(leader)
    meta.update(
        observation_space=_space(module.observation_space), action_space=_space(module.action_space),
        action_mapping=("global: the head's mean per controlled cell, mapped by DesiredSpeedCells "
                        f"({meta.get('spec', {}).get('global_action', 'flow')}; endurl/envs/adapters.py)"
                        if info.role == "global" else
                        "acceleration (m/s²) = clip(3 · mean, −3, 3), mean = the first half of the actor's output "
                        "(RLlib's normalised action, endurl/envs/adapters.py AccelerationAdapter)"),
        network={"layers": [list(w.shape[::-1]) for w, _ in layers], "activation": "tanh (between layers)",
                 "output": "[mean, log_std] of a diagonal Gaussian; deployed: the mean"},
        trained_at=lineage, source=source)
    loaded = LoadedPolicy(PolicyInfo(target.resolve(), meta))
    obs = check_observations(loaded.obs_size)
    meta["check"] = {"observations": "endurl.rl.policy.check_observations(obs_size)",
                     "normalized_actions": loaded.normalized_actions(obs).astype(float).tolist()}
    (target / POLICY_FILE).write_text(json.dumps(meta, indent=1, default=str) + "\n")
    return target
