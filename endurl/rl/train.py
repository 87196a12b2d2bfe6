"""PPO training of one learned-RV policy (docs/method.md §5): :func:`train_policy`, which
``endurl.experiments.training.policy`` runs for the sweep's ``train`` stage and
``jobs/train_policy.py`` (and logs to MLflow; this layer takes paths and returns results).

What it does, in order:

1. validates the request (:class:`endurl.rl.config.TrainSpec`, ``ValueError`` naming the field);
2. **reuse**: a policy trained earlier with the same configuration (the spec's key: every
   field that changes the result, the hyperparameters and a format version) is copied from
   the policy cache instead of trained again (:mod:`endurl.rl.cache`: where it is, its locks);
3. **followers** first get their frozen 5 % leader (the same way: reused or trained), copied
   into ``<policy_dir>/leader`` so a follower policy directory is self-contained;
4. trains ``iterations`` PPO iterations (:class:`endurl.rl.loop.Training`; a budget of env
   steps, never of wall time: the policy must not depend on the machine's load), checkpointing
   every ``checkpoint_every`` iterations, each checkpoint validated with ``select_seeds``
   (:mod:`endurl.rl.selection`). An interrupted training, rerun, starts again from
   iteration 0: restored from its checkpoint, the algorithm would go on with fresh sub-envs
   whose episodes differ from the uninterrupted run's, and end with another policy under the
   same key (docs/rl.md, "Reproducing a policy"). Only a training that had reached its last
   iteration is restored;
5. writes the policy directory (:mod:`endurl.rl.policy`, :func:`endurl.rl.meta.write_meta`) and
   ``training.csv`` (one row per iteration: env steps, return, the critic's explained variance
   and loss, entropy, action std, ...); its figures are :mod:`endurl.viz.training`'s.
"""
from __future__ import annotations

import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from endurl.rl.cache import default_cache_dir, ensure_policy
from endurl.rl.config import LEADER_PENETRATION, TrainSpec
from endurl.rl.policy import POLICY_FILE

# the TrainSpec fields train_policy takes as keyword options (the others are its arguments)
TRAINING_OPTIONS = tuple(n for n in TrainSpec.model_fields
                     if n not in ("controller", "env", "penetration", "iterations", "seed", "num_env_runners"))


@dataclass
class TrainResult:
    """``metrics`` (flat, JSON-able), ``figures`` (name → PNG, drawn by the caller), the policy
    directory and the spec it was trained for."""

    metrics: dict
    figures: dict[str, Path] = field(default_factory=dict)
    policy_dir: Path | None = None
    spec: TrainSpec | None = None


def train_policy(policy: str, env: str = "ring", penetration: float = LEADER_PENETRATION, iterations: int = 100,
                 num_env_runners: int = 0, seed: int = 0, reuse: bool = True, out_dir=None, cache_dir=None,
                 echo=print, validator=None, on_iteration=None, csc_file=None, **options) -> TrainResult:
    """Train (or reuse) the policy of learned controller ``policy`` for ``env`` at
    ``penetration`` (docs/method.md §5) into ``out_dir/policy``. ``options``: the other
    :class:`TrainSpec` fields (``num_envs_per_env_runner``, ``train_batch_size``,
    ``minibatch_size``, ``csc``, ``ring_length_m``, ``warmup_steps``, ``horizon_steps``,
    ``checkpoint_every``, ...). ``csc`` names the CSC in the spec (its key); ``csc_file`` is
    where its ``csc_state.pt`` is on disk, or a function that fetches it (called only when a
    policy is trained); without it ``csc`` is that path.
    With ``select_seeds``, ``validator(spec)`` gives the scorer of the checkpoints of ``spec`` (the
    policy's, and a follower's leader's): ``scorer(policy_dir) -> {"score": float | None, ...}``,
    and the best checkpoint is kept (:class:`endurl.rl.selection.Selection`). ``on_iteration(progress)``
    is called after each PPO iteration (:func:`endurl.rl.loop.iteration_progress`; a follower's
    leader, trained first when not cached, reports too)."""
    unknown = [k for k in options if k not in TRAINING_OPTIONS]
    if unknown:
        raise ValueError(f"{unknown[0]}: unknown training option (choose from {', '.join(TRAINING_OPTIONS)})")
    spec = TrainSpec(controller=policy, env=env, penetration=penetration, iterations=iterations, seed=seed,
                     num_env_runners=num_env_runners, **options)
    if spec.role == "local" and spec.penetration != LEADER_PENETRATION:
        spec = spec.replace(penetration=LEADER_PENETRATION)  # RL+L: trained with one RV
    out = Path(out_dir if out_dir is not None else Path.cwd() / f"train-{spec.key()}").resolve()
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(cache_dir).resolve() if cache_dir is not None else default_cache_dir(out)
    policy_dir = out / "policy"
    t0 = time.perf_counter()
    meta, reused = ensure_policy(spec, cache, policy_dir, reuse=reuse, echo=echo, csc_file=csc_file,
                                 validator=validator, on_iteration=on_iteration)
    shutil.copyfile(policy_dir / POLICY_FILE, out / POLICY_FILE)
    metrics = {
        "reused": reused, "iterations_done": meta.get("iterations_done"), "env_steps": meta.get("env_steps"),
        "train_time_s": meta.get("train_time_s"), "steps_per_s": meta.get("steps_per_s"),
        "final_episode_return_mean": meta.get("final_episode_return_mean"), "wall_s": time.perf_counter() - t0,
        "vf_explained_var_last10": meta.get("vf_explained_var_last10"),
        "role": spec.role, "csc_source": meta.get("csc_source"), "policy_dir": str(policy_dir),
        "policy_key": spec.key(), "trained_penetration": spec.trained_penetration,
        # where it trained (Ray node ids; a reused policy keeps those of its training)
        "learner_node": meta.get("learner_node"), "env_runner_nodes": meta.get("env_runner_nodes"),
    }
    if spec.select_seeds:
        metrics.update(selected_iteration=meta.get("selected_iteration"), selected_score=meta.get("selected_score"),
                       validation_time_s=meta.get("validation_time_s"))
    return TrainResult(metrics=metrics, policy_dir=policy_dir, spec=spec)
