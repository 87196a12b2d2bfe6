"""The learned-RV envs as RLlib sees them: one creator, sub-envs in their own processes.

libsumo runs one simulation per process (a second `libsumo.start` in a process fails), so RLlib's default SYNC vectorisation
(several envs in the env runner's process) would silently share one SUMO. The creator below
is registered with RLlib's ``gym_env_vectorize_mode="vector_entry_point"``: when RLlib asks for
``num_envs`` sub-envs it gets a gymnasium ``AsyncVectorEnv`` (a process per sub-env) whose
sub-envs each hold one simulation;
the env runner batches the policy over them (one forward pass per step for all sub-envs).
The multi-agent envs (ring platoon, bottleneck RVs) are built directly (RLlib's multi-agent runner does not vectorise).

RLlib's multi-agent runner iterates *sets* of agent ids (``MultiAgentEpisode.get_agents_to_act``),
whose order follows Python's string hashing. Under a random hash seed each process samples the
agents in another order, draws other actions and trains another policy from the same seed, so
every process that trains runs under :data:`HASH_SEED`: Ray's workers through
:data:`RAY_RUNTIME_ENV` (the sweeps' trials), ``jobs/train_policy.py`` by restarting itself
(:func:`restart_with_fixed_hash_seed`).

Sub-env processes are forked (``ENDURL_SUBENV_CONTEXT`` may say ``spawn``): ``spawn``
re-imports the caller's ``__main__``, which breaks scripts without an ``if __name__ ==
"__main__"`` guard. Forking is safe here because it happens when the env runner is built,
before the parent has started SUMO (the envs start it at their first reset) or run torch.

``env_config`` keys: ``kind`` (a key of :data:`ENV_KINDS`) plus the env constructor's keyword
arguments; for the platoon, ``leader_policy_dir`` (a policy directory, loaded here with
:func:`endurl.rl.policy.load_policy`) replaces ``leader_policy``.
"""
from __future__ import annotations

import os
import sys
from functools import partial

import gymnasium as gym

ENV_KINDS = ("ring_leader", "ring_local", "ring_platoon", "bottleneck_rv", "bottleneck_global")
MULTI_AGENT_KINDS = ("ring_platoon", "bottleneck_rv")  # built directly: RLlib does not vectorise them
RLLIB_ENV_NAME = "endurl"  # tune registry name; the kind is in env_config
HASH_SEED = "0"  # PYTHONHASHSEED of every training process (see the module doc)
RAY_RUNTIME_ENV = {"env_vars": {"PYTHONHASHSEED": HASH_SEED}}  # ray.init(runtime_env=...): its workers'


def hash_seed_fixed() -> bool:
    """Whether this interpreter hashes strings with :data:`HASH_SEED` (``PYTHONHASHSEED=0`` at its start)."""
    return not sys.flags.hash_randomization


def restart_with_fixed_hash_seed() -> None:
    """Run this script again under ``PYTHONHASHSEED`` = :data:`HASH_SEED`, unless it already runs so."""
    if not hash_seed_fixed():
        os.execve(sys.executable, [sys.executable, *sys.argv], {**os.environ, "PYTHONHASHSEED": HASH_SEED})


def scale_rewards(env, scale: float):
    """``env`` whose ``step`` returns its rewards × ``scale`` (one number, or one per agent): the
    critic's targets in training (rl/config.py: REWARD_SCALE); the env itself is unchanged."""
    if scale == 1.0:
        return env
    step = env.step

    def scaled_step(action):
        obs, reward, terminated, truncated, info = step(action)
        reward = {k: r * scale for k, r in reward.items()} if isinstance(reward, dict) else reward * scale
        return obs, reward, terminated, truncated, info

    env.step = scaled_step
    return env


def make_single_env(kind: str, kwargs: dict):
    """One env of ``kind`` (in this process), its rewards × ``kwargs["reward_scale"]`` (default 1)."""
    kwargs = dict(kwargs)
    scale = float(kwargs.pop("reward_scale", 1.0))
    return scale_rewards(_make_env(kind, kwargs), scale)


def _make_env(kind: str, kwargs: dict):
    if kind == "ring_leader":
        from endurl.envs.ring import RingLeaderEnv

        return RingLeaderEnv(**kwargs)
    if kind == "ring_local":
        from endurl.envs.ring import RingLocalEnv

        return RingLocalEnv(**kwargs)
    if kind == "ring_platoon":
        from endurl.envs.ring_platoon import RingPlatoonEnv
        from endurl.rl.policy import load_policy

        kwargs = dict(kwargs)
        leader_dir = kwargs.pop("leader_policy_dir", None)
        if leader_dir is None:
            raise ValueError("leader_policy_dir: the platoon env needs the leader policy trained at 5 %")
        return RingPlatoonEnv(leader_policy=load_policy(leader_dir).normalized_actions, **kwargs)
    if kind == "bottleneck_rv":
        from endurl.envs.bottleneck_agents import BottleneckRVEnv

        return BottleneckRVEnv(**kwargs)
    if kind == "bottleneck_global":
        from endurl.envs.bottleneck import BottleneckGlobalEnv

        return BottleneckGlobalEnv(**kwargs)
    raise ValueError(f"kind: unknown env kind {kind!r} (choose from {', '.join(ENV_KINDS)})")


def make_rllib_env(config):
    """RLlib env creator: a single env, or (``num_envs`` in ``config``) an async vector of them."""
    cfg = dict(config)
    kind = cfg.pop("kind", None)
    num_envs = cfg.pop("num_envs", None)
    if num_envs is None:
        return make_single_env(kind, cfg)
    if kind in MULTI_AGENT_KINDS:
        raise ValueError(f"num_envs_per_env_runner: the multi-agent {kind} env is not vectorised (use 1)")
    if kind not in ENV_KINDS:
        raise ValueError(f"kind: unknown env kind {kind!r} (choose from {', '.join(ENV_KINDS)})")
    return gym.vector.AsyncVectorEnv([partial(make_single_env, kind, cfg) for _ in range(int(num_envs))],
                                     context=os.environ.get("ENDURL_SUBENV_CONTEXT", "fork"), shared_memory=True)


def register_rllib_env() -> str:
    """Register :func:`make_rllib_env` in Ray Tune's env registry (idempotent)."""
    from ray.tune.registry import register_env

    register_env(RLLIB_ENV_NAME, make_rllib_env)
    return RLLIB_ENV_NAME
