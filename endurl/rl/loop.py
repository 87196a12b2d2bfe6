"""The training loop of one PPO policy (docs/method.md §5, docs/rl.md): :class:`Training`, a run
as named steps. :func:`endurl.rl.train.train_policy` runs one through the policy cache
(:mod:`endurl.rl.cache`).

Ray: joins the running Ray (a Tune trial) or starts a local one. Torch runs one thread in the
learner: PPO's small minibatches ran 3× slower with two threads contending on two cores
(measured; see docs/rl.md).
"""
from __future__ import annotations

import json
import math
import os
import shutil
import time
from pathlib import Path

from endurl.drivers.base import RV_ACCEL_BOUND_MPS2
from endurl.rl.config import TrainSpec
from endurl.rl.meta import CSC_FILE, PROGRESS_FILE, STATE_FILE
from endurl.rl.policy import CHECKPOINT_DIR
from endurl.rl.selection import Selection

# the columns of training.csv, in order (one row per PPO iteration)
# the columns of training.csv, in order (one row per PPO iteration)
TRAINING_COLUMNS = ("iteration", "env_steps", "return_mean", "return_mean_unscaled", "vf_explained_var", "vf_loss",
                    "vf_loss_unclipped", "policy_loss", "entropy", "action_std_mps2", "mean_kl", "entropy_coeff",
                    "episode_len_mean", "time_s", "iter_s", "steps_per_s", "sample_s", "learn_s")


def action_std_mps2(entropy: float) -> float:
    """The Gaussian policy's action std (m/s²) from its entropy per action dimension
    ``½·ln(2πe·σ²)`` in RLlib's normalised [−1, 1] action space (× 3 m/s²)."""
    return RV_ACCEL_BOUND_MPS2 * math.exp(entropy - 0.5 * (1.0 + math.log(2 * math.pi))) if math.isfinite(entropy) \
        else float("nan")


def _row(result: dict, iteration: int, elapsed: float, iter_s: float, reward_scale: float) -> dict:
    """One row of training.csv from RLlib's result of one iteration."""
    er = result.get("env_runners", {}) or {}
    learners = result.get("learners", {}) or {}
    mod = next((v for k, v in learners.items() if k != "__all_modules__" and isinstance(v, dict)), {})
    timers = result.get("timers", {}) or {}
    sampled = er.get("num_env_steps_sampled", float("nan"))

    def num(v):
        try:
            v = float(v)
        except (TypeError, ValueError):
            return float("nan")
        return v

    ret, entropy = num(er.get("episode_return_mean")), num(mod.get("entropy"))
    row = {
        "iteration": iteration, "env_steps": num(er.get("num_env_steps_sampled_lifetime")),
        "return_mean": ret, "return_mean_unscaled": ret / reward_scale,
        "vf_explained_var": num(mod.get("vf_explained_var")), "vf_loss": num(mod.get("vf_loss")),
        "vf_loss_unclipped": num(mod.get("vf_loss_unclipped")), "policy_loss": num(mod.get("policy_loss")),
        "entropy": entropy, "action_std_mps2": action_std_mps2(entropy), "mean_kl": num(mod.get("mean_kl_loss")),
        "entropy_coeff": num(mod.get("curr_entropy_coeff")), "episode_len_mean": num(er.get("episode_len_mean")),
        "time_s": elapsed, "iter_s": iter_s, "steps_per_s": num(sampled) / iter_s if iter_s > 0 else float("nan"),
        "sample_s": num(timers.get("env_runner_sampling_timer")), "learn_s": num(timers.get("learner_update_timer")),
    }
    return {c: row[c] for c in TRAINING_COLUMNS}


def _ensure_ray(num_cpus: int | None = None) -> bool:
    import ray

    if ray.is_initialized():
        return False
    import logging

    from endurl.rl.envs import RAY_RUNTIME_ENV

    ray.init(num_cpus=num_cpus or os.cpu_count(), include_dashboard=False, log_to_driver=False,
             logging_level=logging.WARNING, runtime_env=RAY_RUNTIME_ENV)
    return True


def _local_csc(csc: str | None, csc_file, policy_dir: Path) -> str | None:
    """A copy of the CSC inside the policy directory (self-contained; readable by sub-envs), read
    from ``csc_file`` (a path, or a function that fetches one: called only here) or, without it,
    from ``csc`` itself (a path)."""
    if not csc:
        return None
    from endurl.csc.model import CongestionStageClassifier

    source = csc_file() if callable(csc_file) else csc if csc_file is None else csc_file
    path = policy_dir / CSC_FILE
    CongestionStageClassifier.load(source).save(path)
    return str(path)


class Training:
    """One PPO run of ``spec`` into ``policy_dir`` (from iteration 0 unless a training there had
    finished), its steps in the order :meth:`run` takes them:

    1. :meth:`build`: Ray, the CSC copied into the policy directory, the PPO algorithm, and with
       ``spec.select_seeds`` the checkpoint selection (``validator(spec)``, :class:`Selection`);
    2. :meth:`restore`: a training there that had reached its last iteration (only its policy files
       were not written); an interrupted one starts again from iteration 0 (module doc of
       :mod:`endurl.rl.train`), with ``initial_action_std`` set on the fresh module;
    3. :meth:`iterate`: the PPO iterations, each ``checkpoint_every``-th (and the last) saved and
       validated (:meth:`checkpoint`), each reported (:meth:`report`, ``on_iteration(progress)``:
       :func:`iteration_progress`);
    4. :meth:`summary`: what ``policy.json`` records of the run.
    """

    def __init__(self, spec: TrainSpec, policy_dir: Path, leader_dir: Path | None, echo, csc_file=None,
                 validator=None, on_iteration=None) -> None:
        if spec.select_seeds and validator is None:
            raise ValueError("select_seeds: checkpoint selection needs a validator (the sweep's train stage and "
                             "jobs/train_policy.py supply the evaluation protocol's)")
        self.spec, self.dir, self.leader_dir, self.echo = spec, policy_dir, leader_dir, echo
        self.csc_file, self.validator, self.on_iteration = csc_file, validator, on_iteration
        self.state_path, self.ckpt = policy_dir / STATE_FILE, policy_dir / CHECKPOINT_DIR
        self.rows: list[dict] = []
        self.done, self.elapsed_before, self.train_time = 0, 0.0, 0.0
        self.selection: Selection | None = None

    def run(self) -> dict:
        self.build()
        try:
            self.restore()
            self.iterate()
        finally:
            self.stop()
        return self.summary()

    def build(self) -> None:
        import torch

        torch.set_num_threads(1)
        from endurl.rl.envs import hash_seed_fixed

        spec = self.spec
        if spec.multi_agent and not hash_seed_fixed():
            self.echo(f"warning: {spec.key()}: this process hashes strings with a random seed, so RLlib samples the "
                      f"agents in an order of its own and the policy differs from run to run; run it with "
                      f"PYTHONHASHSEED=0 (jobs/train_policy.py and the sweeps' trials do)")
        self.started_ray = _ensure_ray()
        self.dir.mkdir(parents=True, exist_ok=True)
        from endurl.rl.config import ppo_config

        self.csc_path = _local_csc(spec.csc, self.csc_file, self.dir)
        remote, runner_cpus = _env_runner_placement(spec, self.echo)
        self.algo = ppo_config(spec, str(self.leader_dir) if self.leader_dir else None, self.csc_path,
                               remote_runners=remote, cpus_per_env_runner=runner_cpus).build_algo()
        self.nodes = _nodes(self.algo, remote)
        self.echo(f"learner on node {self.nodes['learner_node']}"
                  + (f", env runners on {', '.join(self.nodes['env_runner_nodes'])}"
                     if self.nodes["env_runner_nodes"] else ", sampling in this process"))
        if spec.select_seeds:
            self.selection = Selection(spec, self.dir, self.validator(spec), self.echo, self.leader_dir)

    def restore(self) -> None:
        import pandas as pd

        from endurl.rl.config import set_initial_action_std

        spec = self.spec
        if self.state_path.is_file() and self.ckpt.is_dir():
            state = json.loads(self.state_path.read_text())
            if state.get("key") == spec.key() and int(state["iterations_done"]) >= spec.iterations:
                # trained to the end; only the policy files were not written
                self.algo.restore_from_path(str(self.ckpt))
                self.done, self.elapsed_before = int(state["iterations_done"]), float(state["train_time_s"])
                if (self.dir / PROGRESS_FILE).is_file():
                    self.rows = pd.read_csv(self.dir / PROGRESS_FILE).to_dict("records")[:self.done]
                self.echo(f"{spec.key()}: training had finished, writing its policy")
            elif state.get("key") == spec.key():
                self.echo(f"{spec.key()}: an interrupted training (iteration {state['iterations_done']} of "
                          f"{spec.iterations}) starts again from iteration 0; continued from its checkpoint it "
                          f"would sample other episodes than the uninterrupted run and give another policy")
        if self.selection is not None:
            self.selection.forget_after(self.done)
        if self.done == 0 and spec.initial_action_std is not None:
            set_initial_action_std(self.algo, spec.module_id, spec.initial_action_std)

    def iterate(self) -> None:
        spec = self.spec
        t0 = time.perf_counter()
        for it in range(self.done, spec.iterations):
            t_it = time.perf_counter()
            result = self.algo.train()
            now = time.perf_counter()
            self.rows.append(_row(result, it + 1, self.elapsed_before + now - t0, now - t_it,
                                  spec.effective_reward_scale))
            self.done = it + 1
            if self.done % spec.checkpoint_every == 0 or self.done == spec.iterations:
                self.checkpoint(t0)
            self.report()
        self.train_time = self.elapsed_before + time.perf_counter() - t0

    def checkpoint(self, t0: float) -> None:
        """Save the algorithm (replacing the last checkpoint), training.csv, the validation of the
        checkpoint (with selection) and the run's state, in that order."""
        import pandas as pd

        tmp = self.dir / f".{CHECKPOINT_DIR}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        self.algo.save_to_path(str(tmp))
        if self.ckpt.exists():
            shutil.rmtree(self.ckpt)
        os.replace(tmp, self.ckpt)
        pd.DataFrame(self.rows).to_csv(self.dir / PROGRESS_FILE, index=False)
        if self.selection is not None:
            self.selection.validate(self.done, self.ckpt, self.csc_path)
        self.state_path.write_text(json.dumps({"key": self.spec.key(), "iterations_done": self.done,
                                               "train_time_s": self.elapsed_before + time.perf_counter() - t0}))

    def report(self) -> None:
        spec, r = self.spec, self.rows[-1]
        if self.on_iteration is not None:
            self.on_iteration(iteration_progress(spec, self.done, r["env_steps"]))
        self.echo(f"  iter {self.done}/{spec.iterations}: steps {r['env_steps']:.0f}, "
                  f"return {r['return_mean_unscaled']:.1f}, vf explained var {r['vf_explained_var']:.2f}, "
                  f"action std {r['action_std_mps2']:.2f} m/s², kl {r['mean_kl']:.4f}, {r['steps_per_s']:.0f} steps/s")

    def stop(self) -> None:
        self.algo.stop()
        if self.started_ray:
            import ray

            ray.shutdown()

    def summary(self) -> dict:
        rows, train_time = self.rows, self.train_time
        steps = rows[-1]["env_steps"] if rows else 0.0
        return {"iterations_done": self.done, "env_steps": steps, "train_time_s": train_time,
                "steps_per_s": steps / train_time if train_time > 0 else float("nan"),
                # the last iteration that completed episodes (16 sub-envs finish theirs together)
                "final_episode_return_mean": next((r["return_mean_unscaled"] for r in reversed(rows)
                                                   if math.isfinite(r["return_mean_unscaled"])), float("nan")),
                # the critic's fit over the last 10 iterations (explained variance of the value targets)
                "vf_explained_var_last10": _mean_finite(r["vf_explained_var"] for r in rows[-10:]),
                **self.nodes, **(self.selection.summary() if self.selection else {})}


def iteration_progress(spec: TrainSpec, iterations_done: int, env_steps: float) -> dict:
    """How far the training of ``spec`` is: iterations and env steps done of its budget."""
    return {"policy_key": spec.key(), "iterations_done": iterations_done, "iterations": spec.iterations,
            "env_steps": float(env_steps), "env_steps_budget": float(spec.iterations * spec.train_batch_size)}


def trial_resources(num_env_runners: int, cpus_per_env_runner: float, cpus_per_trial: float):
    """The Tune resources of one training trial: a bundle for the trial's process (the learner and
    the local env runner) and, with ``num_env_runners``, one bundle per remote env runner, packed
    on as few nodes as hold them (so on one machine nothing moves; on a cluster the runners go to
    any node with room)."""
    from ray.tune import PlacementGroupFactory

    return PlacementGroupFactory([{"CPU": cpus_per_trial}] + [{"CPU": cpus_per_env_runner}] * num_env_runners,
                                 strategy="PACK")


def _env_runner_placement(spec: TrainSpec, echo) -> tuple[bool, float]:
    """``(remote runners?, CPUs each asks for)``. Outside Tune, RLlib places its remote runners
    itself (asking for no CPU: their sub-envs are processes of their own). Inside a Tune trial,
    the runners go into the trial's placement group (:func:`trial_resources`), one per bundle after
    the first; a group of one bundle has no room, so the trial samples in its own process."""
    import ray

    group = ray.util.get_current_placement_group()
    if group is None:
        return True, 0.0
    room = len(group.bundle_specs) - 1
    if spec.num_env_runners and room < spec.num_env_runners:
        raise ValueError(f"num_env_runners: {spec.num_env_runners} env runners need as many bundles in the "
                         f"trial's placement group, which has {room} (endurl.rl.loop.trial_resources)")
    if not spec.num_env_runners and spec.role == "follower":
        echo("inside a Tune trial without env runner bundles: sampling with the local env runner only")
    return bool(spec.num_env_runners), float(spec.cpus_per_env_runner)


def _nodes(algo, remote: bool) -> dict:
    """The Ray node ids of the learner (this process) and of each remote env runner."""
    import ray

    runners = algo.env_runner_group
    remote_ids = (runners.foreach_env_runner(lambda _: ray.get_runtime_context().get_node_id(),
                                             local_env_runner=False) if remote and runners.num_remote_env_runners() else [])
    return {"learner_node": ray.get_runtime_context().get_node_id(), "env_runner_nodes": list(remote_ids)}


def _mean_finite(values) -> float:
    xs = [float(v) for v in values if isinstance(v, (int, float)) and math.isfinite(v)]
    return sum(xs) / len(xs) if xs else float("nan")
