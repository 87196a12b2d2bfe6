"""PPO training of one learned-RV policy (docs/method.md §5): the sweep's ``train`` stage and
``jobs/train_policy.py`` both call :func:`train_policy`.

What it does, in order:

1. validates the request (:class:`endurl.rl.config.TrainSpec`, ``ValueError`` naming the field);
2. **reuse**: a policy trained earlier with the same configuration (the spec's key: every
   field that changes the result, the hyperparameters and a format version) is copied from
   the policy cache instead of trained again. The cache is ``<results>/.policies/`` for a
   sweep trial (``<results>/<sweep>/trials/<key>``), else ``$ENDURL_POLICY_CACHE`` or
   ``~/.cache/endurl/policies``. A file lock per key makes a second trial that needs the same
   policy (a follower trial needs the 5 % leader) wait for the first instead of training it twice;
3. **followers** first get their frozen 5 % leader (the same way: reused or trained), copied
   into ``<policy_dir>/leader`` so a follower policy directory is self-contained;
4. trains ``iterations`` PPO iterations (a budget of env steps, never of wall time: the policy
   must not depend on the machine's load), checkpointing every
   ``checkpoint_every`` iterations. An interrupted training, rerun, starts again from
   iteration 0: restored from its checkpoint, the algorithm would go on with fresh sub-envs
   whose episodes differ from the uninterrupted run's, and end with another policy under the
   same key (docs/rl.md, "Reproducing a policy"). Only a training that had reached its last
   iteration is restored;
5. writes the policy directory (:mod:`endurl.rl.policy`), ``training.csv`` (one row per
   iteration: env steps, return, the critic's explained variance and loss, entropy, action std,
   ...) and the training curve figure, and (``mlflow_tracking_uri`` given) logs them to MLflow with tags
   ``stage=train``, ``env``, ``policy`` (under a sweep the driver logs the trial instead).

Ray: joins the running Ray (a Tune trial) or starts a local one. Torch runs one thread in the
learner: PPO's small minibatches ran 3× slower with two threads contending on two cores
(measured; see docs/rl.md).
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from endurl.drivers.base import RV_ACCEL_BOUND_MPS2
from endurl.rl.config import HIDDEN, LEADER_PENETRATION, OBS_SIZE, PPO_HYPERPARAMETERS, REWARD_OF, TrainSpec
from endurl.rl.policy import CHECKPOINT_DIR, POLICY_FILE, export_actor, read_policy_info

# the TrainSpec fields train_policy takes as keyword options (the others are its arguments)
TRAINING_OPTIONS = tuple(n for n in TrainSpec.model_fields
                     if n not in ("controller", "env", "penetration", "iterations", "seed", "num_env_runners"))
STATE_FILE = "train_state.json"
SELECTION_FILE = "selection.csv"  # one row per validated checkpoint
SELECTED_DIR = "selected_checkpoint"  # the validated checkpoint the policy keeps
SNAPSHOT_DIR = ".snapshot"  # a checkpoint as a policy directory, for the validator
PROGRESS_FILE = "training.csv"
CURVE_FILE = "training_curve.png"
SELECTION_FIGURE = "selection.png"


@dataclass
class TrainResult:
    """``metrics`` (flat, JSON-able), ``figures`` (name → PNG) and the policy directory."""

    metrics: dict
    figures: dict[str, Path] = field(default_factory=dict)
    policy_dir: Path | None = None


# -- cache -------------------------------------------------------------------------------------
def default_cache_dir(out_dir: Path | None) -> Path:
    if out_dir is not None and out_dir.parent.name == "trials" and len(out_dir.parents) >= 3:
        return out_dir.parents[2] / ".policies"
    if os.environ.get("ENDURL_POLICY_CACHE"):
        return Path(os.environ["ENDURL_POLICY_CACHE"])
    return Path(os.environ.get("ENDURL_CACHE", Path.home() / ".cache" / "endurl")) / "policies"


@contextlib.contextmanager
def _locked(path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _copy_dir(src: Path, dst: Path) -> None:
    """Replace ``dst`` by a copy of ``src`` (via a temporary sibling, then rename)."""
    tmp = dst.parent / f".{dst.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp)
    if dst.exists():
        shutil.rmtree(dst)
    os.replace(tmp, dst)


def _is_policy(path: Path) -> bool:
    return (path / POLICY_FILE).is_file() and (path / CHECKPOINT_DIR).is_dir()


def find_csc(tracking_uri: str | None, experiment: str | None, env: str = "ring") -> str | None:
    """``runs:/<id>/csc/csc_state.pt`` of the newest CSC of ``env`` that the sweep's own ``csc``
    stage trained or reused (a reused CSC's record in ``experiment`` names it by configuration
    key; the trained run may live in another sweep's experiment), or None."""
    if not tracking_uri or not experiment:
        return None
    from mlflow import MlflowClient

    from endurl.csc.tracking import find_existing_csc

    client = MlflowClient(tracking_uri=tracking_uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return None
    runs = client.search_runs([exp.experiment_id], filter_string=f"tags.stage = 'csc' AND tags.env = '{env}' AND "
                              "attributes.status = 'FINISHED'", order_by=["attributes.start_time DESC"], max_results=200)
    for run in runs:
        if "test_accuracy" in run.data.metrics:  # trained here
            return f"runs:/{run.info.run_id}/csc/csc_state.pt"
        key = run.data.tags.get("csc_config_key")
        if key and run.data.metrics.get("reused"):  # reused: the run that trained it, by configuration
            uri = find_existing_csc(tracking_uri, env, key)
            if uri is not None:
                return f"runs:/{uri.split('/')[1]}/csc/csc_state.pt"
    return None


# -- training ------------------------------------------------------------------------------------
# the columns of training.csv, in order (one row per PPO iteration)
TRAINING_COLUMNS = ("iteration", "env_steps", "return_mean", "return_mean_unscaled", "vf_explained_var", "vf_loss",
                    "vf_loss_unclipped", "policy_loss", "entropy", "action_std_mps2", "mean_kl", "entropy_coeff",
                    "episode_len_mean", "time_s", "iter_s", "steps_per_s", "sample_s", "learn_s")
# per-iteration values logged to MLflow (step = env steps)
MLFLOW_CURVES = ("return_mean", "return_mean_unscaled", "vf_explained_var", "vf_loss", "entropy", "action_std_mps2",
                 "mean_kl", "steps_per_s")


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


CSC_FILE = "csc_state.pt"


def _local_csc(csc: str | None, policy_dir: Path, tracking_uri: str | None) -> str | None:
    """A copy of the CSC inside the policy directory (self-contained; readable by sub-envs)."""
    if not csc:
        return None
    from endurl.csc.model import CongestionStageClassifier

    path = policy_dir / CSC_FILE
    CongestionStageClassifier.load(csc, tracking_uri=tracking_uri).save(path)
    return str(path)


def _without_touching_rngs(fn, *args) -> dict:
    """``fn(*args)`` with the global torch, numpy and Python RNG states put back afterwards: the
    validator builds RLModules (whose initialisation draws from torch's global RNG, which the
    env runner samples its actions from), so without this a run with selection would follow
    another training trajectory than the same run without it (measured: identical up to the
    first validation, then diverging)."""
    import random

    import numpy as np
    import torch

    py_state, np_state = random.getstate(), np.random.get_state()
    try:
        with torch.random.fork_rng(devices=[]):
            return dict(fn(*args))
    finally:
        random.setstate(py_state)
        np.random.set_state(np_state)


class Selection:
    """Checkpoint selection on validation seeds: each checkpoint of the run, as a policy
    directory, goes to ``validator`` (supplied by the caller, e.g. the evaluation protocol of
    :mod:`endurl.experiments.selection`), which returns its metrics with a ``score`` (None: not
    eligible). The best score so far (ties: the later checkpoint) is kept in ``selected_checkpoint/``;
    every row is in ``selection.csv``, so a finished run restored from its checkpoint knows its best."""

    def __init__(self, spec: TrainSpec, policy_dir: Path, validator, echo, leader_dir: Path | None = None) -> None:
        import pandas as pd

        self.spec, self.dir, self.validator, self.echo = spec, policy_dir, validator, echo
        self.leader_dir = leader_dir  # a follower's checkpoints drive the platoon behind this leader
        f = policy_dir / SELECTION_FILE
        self.rows = pd.read_csv(f).to_dict("records") if f.is_file() else []

    @property
    def validation_s(self) -> float:
        """Seconds spent validating the checkpoints in ``rows``."""
        return sum(float(r.get("validation_s", 0.0)) for r in self.rows)

    def best(self) -> dict | None:
        scored = [r for r in self.rows if r.get("score") is not None and math.isfinite(float(r["score"]))]
        return max(reversed(scored), key=lambda r: float(r["score"])) if scored else None

    def forget_after(self, iteration: int) -> None:
        """Drop the validations of checkpoints after ``iteration`` (0: a training that starts again)."""
        self.rows = [r for r in self.rows if int(r["iteration"]) <= iteration]
        if not self.rows:
            shutil.rmtree(self.dir / SELECTED_DIR, ignore_errors=True)

    def validate(self, iteration: int, ckpt: Path, csc_path: str | None) -> None:
        import pandas as pd

        t0 = time.perf_counter()
        snap = self.dir / SNAPSHOT_DIR
        shutil.rmtree(snap, ignore_errors=True)
        snap.mkdir(parents=True)
        shutil.copytree(ckpt, snap / CHECKPOINT_DIR)
        if csc_path:
            shutil.copyfile(csc_path, snap / CSC_FILE)
        if self.leader_dir is not None:
            os.symlink(self.leader_dir.resolve(), snap / "leader", target_is_directory=True)
        _write_meta(self.spec, snap, {"iterations_done": iteration}, self.leader_dir)
        out = _without_touching_rngs(self.validator, snap)
        score = out.get("score")
        best = self.best()
        row = {"iteration": iteration, **out, "validation_s": time.perf_counter() - t0}
        self.rows.append(row)
        if score is not None and math.isfinite(score) and (best is None or score >= float(best["score"])):
            tmp = self.dir / f".{SELECTED_DIR}.tmp"
            shutil.rmtree(tmp, ignore_errors=True)
            os.replace(snap / CHECKPOINT_DIR, tmp)
            shutil.rmtree(self.dir / SELECTED_DIR, ignore_errors=True)
            os.replace(tmp, self.dir / SELECTED_DIR)
        shutil.rmtree(snap, ignore_errors=True)
        pd.DataFrame(self.rows).to_csv(self.dir / SELECTION_FILE, index=False)
        kept = self.best()
        self.echo(f"  validation at iteration {iteration}: score {score if score is not None else 'not eligible'}"
                  f" ({out.get('note', '')}); kept: {kept['iteration'] if kept else 'none yet'}")

    def summary(self) -> dict:
        best = self.best()
        if best is None:
            return {"selected_iteration": None, "validation_time_s": self.validation_s,
                    "selection_note": "no checkpoint was eligible on the validation seeds: the last one is kept"}
        return {"selected_iteration": int(best["iteration"]), "selected_score": float(best["score"]),
                "validation_time_s": self.validation_s, "checkpoint": SELECTED_DIR}


def _fit(spec: TrainSpec, policy_dir: Path, leader_dir: Path | None,
         echo, tracking_uri: str | None = None, validator=None, on_iteration=None) -> dict:
    """Train ``spec`` into ``policy_dir`` (from iteration 0 unless a training there had finished);
    returns the summary of the run. With ``spec.select_seeds``, every checkpoint goes through
    ``validator(spec)`` (:class:`Selection`); ``on_iteration(progress)`` hears of each iteration
    (:func:`iteration_progress`)."""
    select = bool(spec.select_seeds)
    if select and validator is None:
        raise ValueError("select_seeds: checkpoint selection needs a validator (the sweep's train stage and "
                         "jobs/train_policy.py supply the evaluation protocol's)")
    import pandas as pd
    import torch

    torch.set_num_threads(1)
    from endurl.rl.envs import hash_seed_fixed

    if spec.multi_agent and not hash_seed_fixed():
        echo(f"warning: {spec.key()}: this process hashes strings with a random seed, so RLlib samples the "
             f"agents in an order of its own and the policy differs from run to run; run it with "
             f"PYTHONHASHSEED=0 (jobs/train_policy.py and the sweeps' trials do)")
    started_ray = _ensure_ray()
    policy_dir.mkdir(parents=True, exist_ok=True)
    state_path, ckpt = policy_dir / STATE_FILE, policy_dir / CHECKPOINT_DIR
    from endurl.rl.config import ppo_config, set_initial_action_std

    csc_path = _local_csc(spec.csc, policy_dir, tracking_uri)
    import ray

    remote, runner_cpus = _env_runner_placement(spec, echo)
    algo = ppo_config(spec, str(leader_dir) if leader_dir else None, csc_path, remote_runners=remote,
                      cpus_per_env_runner=runner_cpus).build_algo()
    nodes = _nodes(algo, remote)
    echo(f"learner on node {nodes['learner_node']}" + (f", env runners on {', '.join(nodes['env_runner_nodes'])}"
                                                       if nodes["env_runner_nodes"] else ", sampling in this process"))
    rows: list[dict] = []
    done, elapsed_before = 0, 0.0
    selection = Selection(spec, policy_dir, validator(spec), echo, leader_dir) if select else None
    try:
        if state_path.is_file() and ckpt.is_dir():
            state = json.loads(state_path.read_text())
            if state.get("key") == spec.key() and int(state["iterations_done"]) >= spec.iterations:
                algo.restore_from_path(str(ckpt))  # trained to the end; only the policy files were not written
                done, elapsed_before = int(state["iterations_done"]), float(state["train_time_s"])
                if (policy_dir / PROGRESS_FILE).is_file():
                    rows = pd.read_csv(policy_dir / PROGRESS_FILE).to_dict("records")[:done]
                echo(f"{spec.key()}: training had finished, writing its policy")
            elif state.get("key") == spec.key():
                echo(f"{spec.key()}: an interrupted training (iteration {state['iterations_done']} of "
                     f"{spec.iterations}) starts again from iteration 0; continued from its checkpoint it "
                     f"would sample other episodes than the uninterrupted run and give another policy")
        if selection is not None:
            selection.forget_after(done)
        if done == 0 and spec.initial_action_std is not None:
            set_initial_action_std(algo, spec.module_id, spec.initial_action_std)
        t0 = time.perf_counter()
        for it in range(done, spec.iterations):
            t_it = time.perf_counter()
            result = algo.train()
            now = time.perf_counter()
            rows.append(_row(result, it + 1, elapsed_before + now - t0, now - t_it, spec.effective_reward_scale))
            done = it + 1
            last = done == spec.iterations
            if done % spec.checkpoint_every == 0 or last:
                tmp = policy_dir / f".{CHECKPOINT_DIR}.tmp"
                shutil.rmtree(tmp, ignore_errors=True)
                algo.save_to_path(str(tmp))
                if ckpt.exists():
                    shutil.rmtree(ckpt)
                os.replace(tmp, ckpt)
                pd.DataFrame(rows).to_csv(policy_dir / PROGRESS_FILE, index=False)
                if selection is not None:
                    selection.validate(done, ckpt, csc_path)
                state_path.write_text(json.dumps({"key": spec.key(), "iterations_done": done,
                                                  "train_time_s": elapsed_before + time.perf_counter() - t0}))
            r = rows[-1]
            if on_iteration is not None:
                on_iteration(iteration_progress(spec, done, r["env_steps"]))
            echo(f"  iter {done}/{spec.iterations}: steps {r['env_steps']:.0f}, return {r['return_mean_unscaled']:.1f}, "
                 f"vf explained var {r['vf_explained_var']:.2f}, action std {r['action_std_mps2']:.2f} m/s², "
                 f"kl {r['mean_kl']:.4f}, {r['steps_per_s']:.0f} steps/s")
        train_time = elapsed_before + time.perf_counter() - t0
    finally:
        algo.stop()
        if started_ray:
            import ray

            ray.shutdown()
    steps = rows[-1]["env_steps"] if rows else 0.0
    return {"iterations_done": done, "env_steps": steps, "train_time_s": train_time,
            "steps_per_s": steps / train_time if train_time > 0 else float("nan"),
            # the last iteration that completed episodes (16 sub-envs finish theirs together)
            "final_episode_return_mean": next((r["return_mean_unscaled"] for r in reversed(rows)
                                               if math.isfinite(r["return_mean_unscaled"])), float("nan")),
            # the critic's fit over the last 10 iterations (explained variance of the value targets)
            "vf_explained_var_last10": _mean_finite(r["vf_explained_var"] for r in rows[-10:]),
            **nodes, **(selection.summary() if selection else {})}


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
                         f"trial's placement group, which has {room} (endurl.rl.train.trial_resources)")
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


def _write_meta(spec: TrainSpec, policy_dir: Path, summary: dict, leader_dir: Path | None) -> dict:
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


def ensure_policy(spec: TrainSpec, cache_dir: Path, target: Path, reuse: bool = True,
                  echo=print, tracking_uri: str | None = None,
                  validator=None, on_iteration=None) -> tuple[dict, bool]:
    """``target`` holds the policy of ``spec`` afterwards: copied from the cache (reused) or
    trained (an interrupted run in ``target`` starts again) and published to the cache. Returns the
    policy's metadata and whether it was reused."""
    key = spec.key()
    cached = cache_dir / key
    with _locked(cache_dir / f"{key}.lock"):
        if reuse and _is_policy(cached):
            if target.resolve() != cached.resolve():
                _copy_dir(cached, target)
            echo(f"reusing policy {key} from {cached}")
            return json.loads((target / POLICY_FILE).read_text()), True
        leader_dir = None
        if spec.role == "follower":
            ensure_policy(spec.leader_spec(), cache_dir, cache_dir / spec.leader_spec().key(),
                          reuse=True, echo=echo, tracking_uri=tracking_uri, validator=validator,
                          on_iteration=on_iteration)
            leader_dir = target / "leader"
            target.mkdir(parents=True, exist_ok=True)
            _copy_dir(cache_dir / spec.leader_spec().key(), leader_dir)
        summary = _fit(spec, target, leader_dir, echo, tracking_uri, validator, on_iteration)
        meta = _write_meta(spec, target, summary, leader_dir)
        if target.resolve() != cached.resolve():
            _copy_dir(target, cached)
        return meta, False


def training_curve_figure(training_csv: Path, path: Path, title: str) -> Path:
    """Return, the critic's explained variance, the action std and the throughput against
    environment steps (one point per PPO iteration)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    df = pd.read_csv(training_csv)
    panels = (("return_mean_unscaled", "episode return (paper's reward units)", "tab:blue"),
              ("vf_explained_var", "value function: explained variance", "tab:purple"),
              ("action_std_mps2", "policy action std (m/s²)", "tab:orange"),
              ("steps_per_s", "env steps / s", "tab:green"))
    fig, axes = plt.subplots(1, len(panels), figsize=(16, 3.8), dpi=110)
    for ax, (col, label, color) in zip(axes, panels):
        if col in df:
            ax.plot(df["env_steps"], df[col], marker=".", color=color)
        ax.set_xlabel("environment steps")
        ax.set_ylabel(label)
    axes[1].axhline(0.5, color="0.6", ls="--", lw=1)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def selection_figure(selection_csv: Path, path: Path, selected: int | None) -> Path:
    """The validation metrics of every checkpoint against the iteration, the kept one marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    df = pd.read_csv(selection_csv)
    # the criterion's metrics present in this run's rows (docs/rl.md, "Checkpoint selection")
    labels = {"war_mean": "WAR (mean)", "ttc_worst_mean_s": "worst TTC, mean (s)",
              "mean_speed_min_mps": "ring speed, min (m/s)", "throughput_ratio": "throughput / IDM's",
              "min_gap_rv_behind_rv_m": "gap RV→RV, min (m)", "override_share_max": "SUMO override share, max"}
    # a follower validated at several platoon sizes has one column per size: "war_mean_p40"
    sized = {c: [k for k in df if k.startswith(f"{c}_p") and df[k].notna().any()] for c in labels}
    panels = [c for c in labels if (c in df and df[c].notna().any()) or sized[c]] or ["score"]
    labels["score"] = "score"
    fig, axes = plt.subplots(len(panels), 1, figsize=(6.5, 2.2 * len(panels)), sharex=True, squeeze=False)
    ok = df["score"].notna()
    for ax, col in zip(axes[:, 0], panels):
        for name in ([col] if col in df else sized[col]):
            y = df[name].replace([float("inf")], float("nan"))
            ax.plot(df["iteration"], y, "o-", ms=3, label=f"{name.rsplit('_p', 1)[1]} %" if name != col else None)
            ax.plot(df["iteration"][~ok], y[~ok], "x", color="tab:red")
        ax.plot([], [], "x", color="tab:red", label="not eligible")
        if selected is not None:
            ax.axvline(selected, color="tab:green", lw=1, label=f"kept: iteration {selected}")
        idm_ttc = [k for k in df if k.startswith("idm_ttc_worst_mean_s")]
        if col == "ttc_worst_mean_s" and idm_ttc:
            ax.axhline(float(df[idm_ttc[0]].iloc[0]), color="0.5", ls="--", lw=1, label="IDM")
            ax.set_yscale("log")
        ax.set_ylabel(labels[col])
    axes[0, 0].legend(fontsize=7)
    axes[-1, 0].set_xlabel("PPO iteration")
    fig.suptitle("checkpoint selection on the validation seeds", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def log_to_mlflow(result: TrainResult, spec: TrainSpec, tracking_uri: str, experiment: str,
                  artifact_root=None, extra_tags: dict | None = None) -> str:
    """The policy directory, progress and curves as an MLflow run (tags stage=train, env, policy)."""
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri=tracking_uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        location = None
        if artifact_root:
            root = str(artifact_root)
            location = f"{root.rstrip('/')}/{experiment}" if "://" in root else (Path(root).resolve() / experiment).as_uri()
        exp_id = client.create_experiment(experiment, artifact_location=location)
    else:
        exp_id = exp.experiment_id
    tags = {"stage": "train", "env": spec.env, "policy": spec.controller, "role": spec.role,
            "penetration": f"{spec.trained_penetration:g}", "policy_key": spec.key(), "reused": str(result.metrics["reused"]),
            **(extra_tags or {})}
    run = client.create_run(exp_id, tags=tags, run_name=f"train-{spec.key()}")
    rid = run.info.run_id
    for k, v in spec.fields().items():
        client.log_param(rid, k, str(v))
    for k in ("learner_node", "env_runner_nodes"):
        client.log_param(rid, k, json.dumps(result.metrics.get(k)))
    for k, v in result.metrics.items():
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            client.log_metric(rid, k, float(v))
    progress = result.policy_dir / PROGRESS_FILE
    if progress.is_file():
        import pandas as pd

        for row in pd.read_csv(progress).to_dict("records"):
            for name in MLFLOW_CURVES:
                v = row.get(name)
                if v is not None and math.isfinite(v):
                    client.log_metric(rid, f"train/{name}", float(v), step=int(row["env_steps"]))
    selection = result.policy_dir / SELECTION_FILE
    if selection.is_file():
        import pandas as pd

        for row in pd.read_csv(selection).to_dict("records"):
            for name in ("war_mean", "ttc_worst_mean_s", "ttc_worst_min_s", "mean_speed_min_mps", "score"):
                v = row.get(name)
                if isinstance(v, (int, float)) and math.isfinite(v):
                    client.log_metric(rid, f"validation/{name}", float(v), step=int(row["iteration"]))
    client.log_artifacts(rid, str(result.policy_dir), artifact_path="policy")
    for path in result.figures.values():
        client.log_artifact(rid, str(path), artifact_path="figures")
    client.set_terminated(rid, "FINISHED")
    return rid


def train_policy(policy: str, env: str = "ring", penetration: float = LEADER_PENETRATION, iterations: int = 100,
                 num_env_runners: int = 0, seed: int = 0, reuse: bool = True, out_dir=None, cache_dir=None,
                 mlflow_tracking_uri: str | None = None,
                 mlflow_experiment: str = "train", mlflow_artifact_root=None, mlflow_tags: dict | None = None,
                 echo=print, validator=None, on_iteration=None, **options) -> TrainResult:
    """Train (or reuse) the policy of learned controller ``policy`` for ``env`` at
    ``penetration`` (docs/method.md §5) into ``out_dir/policy``. ``options``: the other
    :class:`TrainSpec` fields (``num_envs_per_env_runner``, ``train_batch_size``,
    ``minibatch_size``, ``csc``, ``ring_length_m``, ``warmup_steps``, ``horizon_steps``,
    ``checkpoint_every``, ...); ``csc="auto"`` takes the newest ring CSC of ``mlflow_experiment``.
    With ``select_seeds``, ``validator(spec)`` gives the scorer of the checkpoints of ``spec`` (the
    policy's, and a follower's leader's): ``scorer(policy_dir) -> {"score": float | None, ...}``,
    and the best checkpoint is kept (:class:`Selection`). ``on_iteration(progress)`` is called
    after each PPO iteration (:func:`iteration_progress`; a follower's leader, trained first when
    not cached, reports too)."""
    if options.get("csc") == "auto":  # the sweep's own CSC, else the ground-truth-label fallback
        options["csc"] = find_csc(mlflow_tracking_uri, mlflow_experiment, env)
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
    meta, reused = ensure_policy(spec, cache, policy_dir, reuse=reuse, echo=echo,
                                 tracking_uri=mlflow_tracking_uri, validator=validator, on_iteration=on_iteration)
    figures = {}
    if (policy_dir / PROGRESS_FILE).is_file():
        figures["training_curve"] = training_curve_figure(  # kept beside training.csv in the policy
            policy_dir / PROGRESS_FILE, policy_dir / CURVE_FILE, f"{spec.controller} ({spec.role}, {spec.env}, "
            f"p={spec.trained_penetration:g})")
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
        if (policy_dir / SELECTION_FILE).is_file():
            figures["selection"] = selection_figure(policy_dir / SELECTION_FILE, out / SELECTION_FIGURE,
                                                    meta.get("selected_iteration"))
    result = TrainResult(metrics=metrics, figures=figures, policy_dir=policy_dir)
    if mlflow_tracking_uri:
        metrics["mlflow_run_id"] = log_to_mlflow(result, spec, mlflow_tracking_uri, mlflow_experiment,
                                                 mlflow_artifact_root, mlflow_tags)
    return result
