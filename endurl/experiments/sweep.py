"""Run a sweep: plan, resume, Ray Tune trials, MLflow tracking and the report (docs/sweeps.md).

The driver (this module, in the launcher's process) is the only writer of the records, of
``runs.csv`` and of the MLflow store. For each stage, in order, and each of its phases:

1. the trials whose record says ``finished`` are skipped (resume); failed and missing ones run;
2. the rest run as one Ray Tune grid, one trial per grid point, ``cpus_per_trial`` each and as
   many at a time as the cluster's CPUs allow;
3. a Tune callback records every trial as it ends (record.json, MLflow run, runs.csv), so a
   kill at any moment loses at most the trials that were running;
4. the models of a phase's finished trials (CSCs, policies) are registered in the MLflow model
   registry, idempotently (a rerun registers what a kill left out, never a version twice).

In MLflow the sweep is one run, each stage a run under it and each trial a run under its stage
(docs/sweeps.md, "Finding things in MLflow"); every run carries :func:`lineage_tags`.

**One process per trial.** libsumo holds one simulation per process (a second `libsumo.start` in a process fails), so every
trial runs in a fresh Ray actor: Tune's ``reuse_actors=False`` starts a new worker process
per trial and ends it afterwards, and the protocol closes its simulation in ``finally``
(``with Scenario``). This costs about 2 s of process start and imports per trial, and buys
isolation: a trial that crashes SUMO (or leaks state) takes only its own process down and is
recorded as failed.

A failed trial (an exception, NaN core metrics, a dead worker) is recorded with its error and
the sweep goes on; rerunning the sweep retries it. ``ENDURL_FAIL_TRIALS`` (comma-separated
glob patterns over trial keys) makes matching trials fail on purpose, to test this path.
"""
from __future__ import annotations

import fcntl
import fnmatch
import hashlib
import json
import os
import shutil
import sys
import time
from collections.abc import Callable
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

from endurl.experiments.progress import Progress, format_duration, training_work
from endurl.experiments.schema import Sweep, SweepError
from endurl.experiments.stages import STAGES, StagePlan, Trial, build_plan
from endurl.experiments.tracking import (
    SHIPPED,
    ResultStore,
    Tracker,
    check_policy_paths,
    local_policy_dirs,
    policy_model_name,
    record_files,
    remove_results,
    resolve_references,
)

REPO_ROOT = Path(__file__).resolve().parents[2]
HEARTBEAT_S = 20.0
RATE_STAGES = ("evaluate", "stability", "csc")  # many short trials: their progress line shows runs per minute
FAIL_ENV = "ENDURL_FAIL_TRIALS"


def results_dir(sweep: Sweep, root: Path = REPO_ROOT) -> Path:
    base = Path(sweep.results_dir)
    return (base if base.is_absolute() else root / base).resolve() / sweep.name


def store_dir(sweep: Sweep, root: Path = REPO_ROOT) -> Path:
    base = Path(sweep.tracking.store)
    return (base if base.is_absolute() else root / base).resolve()


def sweep_digest(sweep: Sweep) -> str:
    """A digest of the validated sweep (its content: comments and key order do not count); the
    sweep's MLflow run is found again by it."""
    return hashlib.sha1(json.dumps(sweep.model_dump(), sort_keys=True).encode()).hexdigest()[:12]


def failing_patterns() -> list[str]:
    return [p.strip() for p in os.environ.get(FAIL_ENV, "").split(",") if p.strip()]


# -- the plan as text (--dry-run) ---------------------------------------------------------------
def _breakdown(trials: list[Trial]) -> list[str]:
    """``ring (density 84.615): idm 20, fs 20`` — trial counts per environment and controller."""
    by: dict[str, dict] = {}
    for t in trials:
        env = t.tags.get("env", "-")
        entry = by.setdefault(env, {"levels": {}, "counts": {}})
        for kind in ("density", "inflow"):
            if kind in t.tags:
                entry["levels"].setdefault(kind, []).append(float(t.tags[kind])) \
                    if float(t.tags[kind]) not in entry["levels"].get(kind, []) else None
        what = t.tags.get("controller", "runs")
        entry["counts"][what] = entry["counts"].get(what, 0) + 1
    lines = []
    for env, entry in by.items():
        levels = ""
        for kind, values in entry["levels"].items():
            unit = "veh/km" if kind == "density" else "veh/h"
            levels = (f" ({kind} {', '.join(f'{v:g}' for v in values)} {unit})" if len(values) <= 3 else
                      f" ({len(values)} {kind} levels, {min(values):g}–{max(values):g} {unit})")
        lines.append(f"{env}{levels}: " + ", ".join(f"{k} {v}" for k, v in entry["counts"].items()))
    return lines


def simulation_runs(plan: list[StagePlan]) -> dict[str, int]:
    """SUMO runs the plan makes, by kind (the paper's "1500+ simulation runs", docs/method.md §7):
    one per CSC collection and evaluation trial; per stabilisation trial up to one per RV count
    searched (one for IDM); per trained policy up to ``iterations × batch / horizon`` PPO training
    episodes (each a full SUMO run), counted once per distinct policy (RL+L at any rate is the
    one-RV policy)."""
    out = {"csc_collection": 0, "evaluation": 0, "stabilisation_min": 0, "stabilisation_max": 0,
           "training_episodes": sum(s.iterations * s.train_batch_size // s.horizon_steps
                                    for s in _trained_policies(plan))}
    for sp in plan:
        if sp.status in ("absent", "disabled") or sp.name in ("report", "train"):
            continue
        for ph in sp.phases:
            for t in ph.trials:
                p = t.params
                if sp.name == "csc" and ph.name == "collect":
                    out["csc_collection"] += 1
                elif sp.name == "evaluate":
                    out["evaluation"] += 1
                elif sp.name == "stability":
                    out["stabilisation_min"] += 1
                    out["stabilisation_max"] += 1 if p["controller"] == "idm" else p["rvs_to"] - p["rvs_from"] + 1
    return out


def _trained_policies(plan: list[StagePlan]) -> list:
    """The distinct policies (:class:`endurl.rl.config.TrainSpec`, one per policy key) the plan's
    train stage trains; several trials may share one (RL+L at any rate is the one-RV policy)."""
    from endurl.rl.config import TrainSpec

    specs: dict[str, TrainSpec] = {}
    for sp in plan:
        if sp.name != "train" or sp.status in ("absent", "disabled"):
            continue
        for t in (t for ph in sp.phases for t in ph.trials):
            p = t.params
            spec = TrainSpec(controller=p["policy"], env=p["env"], penetration=p["penetration"],
                             iterations=p["iterations"], seed=p["seed"],
                             **{k: p[k] for k in ("train_batch_size",) if k in p})
            specs[spec.key()] = spec
    return list(specs.values())


def training_env_steps(plan: list[StagePlan]) -> dict[str, int]:
    """PPO env steps the plan's train stage asks for, by role (each distinct policy once; a
    follower's 5 % leader is one of the plan's leaders or trained with it, and not counted again)."""
    out: dict[str, int] = {}
    for spec in _trained_policies(plan):
        out[spec.role] = out.get(spec.role, 0) + spec.iterations * spec.train_batch_size
    return out


def _training_line(steps: dict[str, int]) -> str:
    from endurl.rl.bench import MEASURED_TRAINING_STEPS_PER_S as rate

    core_h = sum(n / rate[role] for role, n in steps.items()) / 3600.0
    parts = ", ".join(f"{role} {n / 1e6:.2f} M at {rate[role]:g}/s" for role, n in steps.items())
    return (f"  PPO training: {sum(steps.values()) / 1e6:.2f} M env steps ({parts}: the env steps/s of one training "
            f"trial measured on a 2-core machine beside a second trial) ≈ {core_h:,.1f} core-hours")


def _span(lo: int, hi: int) -> str:
    return f"{lo:,}" if lo == hi else f"{lo:,}–{hi:,}"


def _runs_line(runs: dict[str, int]) -> str:
    lo = runs["csc_collection"] + runs["evaluation"] + runs["stabilisation_min"]
    hi = runs["csc_collection"] + runs["evaluation"] + runs["stabilisation_max"]
    ep = runs["training_episodes"]
    return (f"  simulation runs: CSC collection {runs['csc_collection']} + evaluation {runs['evaluation']} + "
            f"stabilisation {_span(runs['stabilisation_min'], runs['stabilisation_max'])} (RV counts searched) = "
            f"{_span(lo, hi)}; PPO training episodes {ep:,} → {_span(lo + ep, hi + ep)} in all")


def describe_plan(sweep: Sweep, plan: list[StagePlan], done: set[str], cpus: float | None,
                  address: str | None) -> str:
    """Stages, trial counts (and how many an earlier run already finished) and resources."""
    lines = [f"sweep {sweep.name}: {sweep.description}".rstrip(": ")]
    total = 0
    for sp in plan:
        n = len(sp.trials)
        if sp.status == "absent":
            lines.append(f"  {sp.name:<10} absent")
            continue
        if sp.status == "disabled":
            lines.append(f"  {sp.name:<10} skipped (enabled: false){f', would be {n} trials' if n else ''}")
            continue
        if sp.name == "report":
            lines.append(f"  {sp.name:<10} runs after the trials: runs.csv, table.md/csv, stabilization.md, figures")
            continue
        finished = sum(t.key in done for t in sp.trials)
        status = "" if sp.status == "run" else f"  NOT AVAILABLE: {sp.note}"
        lines.append(f"  {sp.name:<10} {n} trials ({finished} done, {n - finished} to run){status}")
        for ph in sp.phases:
            lines.append(f"      {ph.name:<10} {len(ph.trials):>4} trials")
            lines += [f"          {line}" for line in _breakdown(ph.trials)]
        total += n - finished
    where = f"Ray cluster at {address}" if address else "local Ray"
    per = sweep.ray.cpus_per_trial
    conc = sweep.ray.max_concurrent_trials or (max(1, int(cpus // per)) if cpus else None)
    lines.append(f"  {total} trials to run on {where}, {per:g} CPU each, "
                 f"{conc if conc else 'as many as the cluster has CPUs'} at a time"
                 + (f" ({cpus:g} CPUs)" if cpus and not address else ""))
    runs = simulation_runs(plan)
    if any(runs.values()):
        lines.append(_runs_line(runs))
    steps = training_env_steps(plan)
    if steps:
        lines.append(_training_line(steps))
    blocked = [sp for sp in plan if sp.status == "unavailable"]
    if blocked:
        lines.append("  this sweep cannot start yet: " + "; ".join(f"stages.{sp.name}: {sp.note}" for sp in blocked))
    return "\n".join(lines)


def unavailable_error(plan: list[StagePlan], source: str) -> SweepError | None:
    blocked = [sp for sp in plan if sp.status == "unavailable"]
    if not blocked:
        return None
    sp = blocked[0]
    return SweepError(f"{source}: stages.{sp.name}: {sp.note}; set stages.{sp.name}.enabled: false to skip it")


# -- locking -------------------------------------------------------------------------------------
@contextmanager
def sweep_lock(results: Path):
    """One launcher per sweep at a time (a second one would write the same records)."""
    results.parent.mkdir(parents=True, exist_ok=True)
    path = results.parent / f".{results.name}.lock"
    with open(path, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            who = f.read().strip()
            raise SweepError(f"sweep {results.name!r} is already running ({who or 'another process'}; "
                             f"lock {path})") from None
        f.seek(0)
        f.truncate()
        f.write(f"pid {os.getpid()}")
        f.flush()
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


# -- running ---------------------------------------------------------------------------------------
def short_error(text: str) -> str:
    """The exception line of a (remote) traceback: ``ValueError: ...``."""
    lines = [ln.strip() for ln in (text or "").strip().splitlines() if ln.strip()]
    for ln in reversed(lines):
        head = ln.split(":", 1)[0]
        if head and (head.endswith(("Error", "Exception", "Failure", "Interrupt")) or "Error" in head.split(".")[-1]):
            return ln[:500]
    return (lines[-1] if lines else "unknown error")[:500]


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def _sigterm_as_interrupt() -> None:
    """SIGTERM ends the sweep like Ctrl-C: running trials are marked KILLED, Ray is shut down,
    finished trials stay recorded (the next run resumes)."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_interrupt)


def _trial_error_text(trial) -> str:
    """The traceback Tune wrote for a failed trial (its local error file, else its storage copy)."""
    path = Path(trial.error_file) if trial.error_file else None
    with suppress(OSError):  # an unreadable file: Tune's copy below
        if path is not None and path.is_file():
            return path.read_text()
    try:
        return str(trial.get_error() or "") or "unknown error (no traceback recorded)"
    except Exception:  # noqa: BLE001 -- whatever Tune raises, the failure is still recorded
        return "unknown error (no traceback recorded)"


class TrialRecorder:
    """Records each trial of a phase the moment it starts and ends, and prints the phase's
    progress (every trial's end, else every ``HEARTBEAT_S``). Tune calls it in the driver's
    process (:func:`tune_recorder`); its trials are anything with Tune's ``config``,
    ``last_result``, ``error_file`` and ``get_error()``."""

    def __init__(self, driver: Driver, trials: dict[str, Trial], progress: Progress, runs: dict,
                 parent: str | None, self_tracked: bool = False, clock: Callable[[], float] = time.monotonic) -> None:
        self.driver = driver
        self.trials = trials
        self.progress = progress
        self.runs = runs  # trial key → its MLflow run from an earlier run of the sweep
        self.parent = parent
        self.self_tracked = self_tracked
        self.clock = clock
        self.run_ids: dict[str, str] = {}
        self.last_print = clock()

    @staticmethod
    def key(trial) -> str:
        return trial.config["trial"]["key"]

    def print_progress(self, force: bool = False) -> None:
        now = self.clock()
        if force or now - self.last_print >= HEARTBEAT_S:
            self.last_print = now
            self.driver.echo(self.progress.line(now))

    def on_trial_start(self, iteration, trials, trial, **info) -> None:
        key = self.key(trial)
        self.progress.start(key, self.clock())
        if self.self_tracked:
            return
        try:
            self.run_ids[key] = self.driver.tracker.start(key, self.trials[key].tags, key, self.runs.get(key),
                                                          parent=self.parent)
        except Exception as e:  # noqa: BLE001 -- tracking trouble must not stop the sweep; reconciled next run
            self.driver.echo(f"  warning: MLflow could not open the run of {key}: {e}")

    def on_trial_complete(self, iteration, trials, trial, **info) -> None:
        key = self.key(trial)
        result = (trial.last_result or {}).get("endurl")
        try:
            if result is None:
                self.driver.on_failed(self.trials[key], self.run_ids.get(key),
                                      "RuntimeError: the trial returned no result")
            else:
                self.driver.on_finished(self.trials[key], self.run_ids.get(key), result, self.self_tracked)
        except Exception as e:  # noqa: BLE001 -- a finished trial's record is reconciled on the next run
            self.driver.echo(f"  warning: recording {key} failed: {e} (it is reconciled on the next run)")
        self.progress.finish(key, self.clock(), ok=result is not None)
        if result is None:
            self.driver.echo(f"  FAILED {key}: the trial returned no result")
        self.print_progress(force=True)

    def on_trial_error(self, iteration, trials, trial, **info) -> None:
        key = self.key(trial)
        text = _trial_error_text(trial)
        try:
            self.driver.on_failed(self.trials[key], self.run_ids.get(key), str(text))
        except Exception as e:  # noqa: BLE001 -- the failure is still counted and printed
            self.driver.echo(f"  warning: recording the failure of {key} failed: {e}")
        self.progress.finish(key, self.clock(), ok=False)
        self.driver.echo(f"  FAILED {key}: {short_error(str(text))}")
        self.print_progress(force=True)

    def on_trial_result(self, iteration, trials, trial, result, **info) -> None:
        """A long trial's report of how far it is (a training's iterations and env steps)."""
        progress = (result or {}).get("progress")
        if progress:
            self.progress.advance(self.key(trial), *training_work(progress))

    def on_step_end(self, iteration, trials, **info) -> None:
        self.print_progress()

    def interrupted(self) -> None:
        """Mark the MLflow runs of the trials still running as KILLED."""
        for key, run_id in self.run_ids.items():
            if key in self.progress.started_at:
                try:
                    self.driver.tracker.client.set_terminated(run_id, status="KILLED")
                except Exception as e:  # noqa: BLE001 -- the interrupt goes on; the next run reconciles
                    self.driver.echo(f"  warning: could not mark the MLflow run of {key} KILLED: {e}")


def tune_recorder(*args, **kwargs) -> TrialRecorder:
    """A :class:`TrialRecorder` that is also a ``ray.tune.Callback`` (imports Ray)."""
    from ray import tune

    return type("TuneTrialRecorder", (TrialRecorder, tune.Callback), {"__module__": __name__})(*args, **kwargs)


@dataclass
class Driver:
    sweep: Sweep
    source: str
    store: ResultStore
    tracker: Tracker
    echo: Callable[[str], None] = print
    address: str | None = None
    verbose: bool = False
    records: dict[str, dict] = field(default_factory=dict)
    ray_started: bool = False
    concurrency: int = 1
    plan: list[StagePlan] = field(default_factory=list)
    root: Path = REPO_ROOT  # where the sweep's relative paths (results, store, policies) start

    # -- records --------------------------------------------------------------------------------
    def all_trials(self) -> list[Trial]:
        return [t for sp in self.plan if sp.status == "run" for t in sp.trials]

    def write_runs_csv(self) -> None:
        keys = [t.key for t in self.all_trials()]
        self.store.write_runs_csv([self.records[k] for k in keys if k in self.records])

    def make_record(self, t: Trial, status: str, **extra) -> dict:
        return {"key": t.key, "stage": t.stage, "phase": t.phase, "function": t.function, "status": status,
                "params": t.params, "tags": t.tags, "sweep": self.sweep.name,
                "ended_at": time.strftime("%Y-%m-%dT%H:%M:%S"), **extra}

    def on_finished(self, t: Trial, run_id: str | None, result: dict, self_tracked: bool = False) -> None:
        out_dir = self.store.out_dir(t.key)
        figures = {}
        for name, path in (result.get("figures") or {}).items():
            p = Path(path).resolve()
            if p.is_file() and out_dir in p.parents:
                figures[name] = str(p.relative_to(out_dir))
            elif path:
                self.echo(f"  notice: figure {name} of {t.key} is not in its trial directory ({path}); not logged")
        own_run = result.get("run_id") if self_tracked else None
        if self_tracked and own_run is None:  # e.g. a reused model: the driver records the trial itself
            run_id = self.tracker.start(t.key, t.tags, t.key, self.tracker.runs().get(t.key),
                                        parent=self.tracker.stage_run(t.stage))
        extra = {"model_uri": result["model_uri"]} if result.get("model_uri") else {}
        if result.get("models"):  # the registered versions a learned controller loaded
            try:
                extra["models"] = self.tracker.registry.describe_used(result["models"])
            except Exception as e:  # noqa: BLE001 -- the record is written without the model names
                self.echo(f"  warning: could not name the registered models {t.key} used: {e}")
        rec = self.make_record(t, "finished", metrics=result.get("metrics") or {}, figures=figures,
                               wall_s=result.get("wall_s"), run_id=own_run or run_id, **extra)
        self.store.write(rec)
        self.records[t.key] = rec
        self.write_runs_csv()
        if run_id and not own_run:
            self.tracker.finish(run_id, rec, record_files(self.store, rec))

    def on_failed(self, t: Trial, run_id: str | None, error_text: str) -> None:
        if run_id is None:  # a self-tracked trial: the driver records its failure
            run_id = self.tracker.start(t.key, t.tags, t.key, self.tracker.runs().get(t.key),
                                        parent=self.tracker.stage_run(t.stage))
        rec = self.make_record(t, "failed", metrics={}, figures={}, error=short_error(error_text),
                               traceback=error_text[-20000:], run_id=run_id)
        out_dir = self.store.out_dir(t.key)
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "error.txt").write_text(error_text)
        self.store.write(rec)
        self.records[t.key] = rec
        self.write_runs_csv()
        if run_id:
            self.tracker.fail(run_id, rec, [out_dir / "error.txt"])

    # -- Ray ------------------------------------------------------------------------------------
    def ensure_ray(self) -> None:
        if self.ray_started:
            return
        os.environ.setdefault("TUNE_DISABLE_AUTO_CALLBACK_LOGGERS", "1")
        os.environ.setdefault("TUNE_DISABLE_SIGINT_HANDLER", "1")
        os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")
        os.environ.setdefault("TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S", "1e9")
        import logging

        import ray

        # Tune's result analysis looks for the result files of the loggers switched off above, and
        # Tune logs every failed trial's traceback: the TrialRecorder reports both its own way
        logging.getLogger("ray.tune.analysis.experiment_analysis").setLevel(logging.ERROR)
        logging.getLogger("ray.tune.execution.tune_controller").setLevel(logging.CRITICAL)
        logging.getLogger("ray.tune.tune").setLevel(logging.CRITICAL)

        t0 = time.perf_counter()
        from endurl.rl.envs import RAY_RUNTIME_ENV  # the trials' hash seed: multi-agent training is reproducible

        common = {"log_to_driver": self.verbose, "logging_level": logging.WARNING, "runtime_env": RAY_RUNTIME_ENV}
        if self.address:
            ray.init(address=self.address, **common)
        else:
            ray.init(num_cpus=self.sweep.ray.num_cpus or os.cpu_count(), include_dashboard=False, **common)
        self.ray_started = True
        _sigterm_as_interrupt()  # ray.init installs a handler that aborts with a stack dump
        cpus = ray.cluster_resources().get("CPU", 1.0)
        per = self.sweep.ray.cpus_per_trial
        self.concurrency = self.sweep.ray.max_concurrent_trials or max(1, int(cpus // per))
        where = f"cluster at {self.address}" if self.address else "local Ray"
        self.echo(f"Ray: {where}, {cpus:g} CPUs, {self.concurrency} trial(s) at a time "
                  f"({time.perf_counter() - t0:.1f} s to start)")

    def shutdown(self) -> None:
        if self.ray_started:
            import ray

            ray.shutdown()
            self.ray_started = False

    def run_phase(self, stage: str, phase: str, trials: list[Trial], previous: int, total: int,
                  self_tracked: bool = False) -> None:
        """Run ``trials`` as one Tune grid; each is recorded as it ends (:class:`TrialRecorder`)."""
        self.ensure_ray()
        parent = self.tracker.stage_run(stage)
        payload = self.trial_payload(trials, parent)
        progress = Progress(f"{stage}" if stage == phase else f"{stage}/{phase}", total, self.concurrency, previous,
                            rate=stage in RATE_STAGES)
        recorder = tune_recorder(self, {t.key: t for t in trials}, progress, self.tracker.runs(), parent, self_tracked)
        self.echo(progress.line(time.monotonic()))
        self.run_grid(f"{stage}-{phase}", payload, recorder)

    def trial_payload(self, trials: list[Trial], parent: str | None) -> list[dict]:
        """What each trial's process gets: its function and params, its directory, the tracking
        context, and whether it must fail (``ENDURL_FAIL_TRIALS``)."""
        patterns = failing_patterns()
        context = {"sweep": self.sweep.name, "root": str(self.root), "tracking_uri": self.tracker.uri,
                   "experiment": self.sweep.experiment,
                   "artifact_root": self.tracker.artifact_root, "trials_dir": str(self.store.trials_dir),
                   "run_tags": self.tracker.run_tags(parent)}
        return [{"key": t.key, "function": t.function, "params": t.params, "context": context,
                 "out_dir": str(self.store.out_dir(t.key)),
                 "inject_failure": any(fnmatch.fnmatchcase(t.key, p) for p in patterns)} for t in trials]

    def run_grid(self, name: str, payload: list[dict], recorder: TrialRecorder) -> None:
        """One Tune grid over ``payload``, one fresh process per trial (``reuse_actors=False``)."""
        from ray import tune

        from endurl.experiments.stages import run_trial, trial_resources

        tune_dir = self.store.dir / ".tune"
        shutil.rmtree(tune_dir, ignore_errors=True)
        tuner = tune.Tuner(
            tune.with_resources(run_trial, partial(trial_resources, cpus_per_trial=self.sweep.ray.cpus_per_trial)),
            param_space={"trial": tune.grid_search(payload)},
            tune_config=tune.TuneConfig(max_concurrent_trials=self.concurrency, reuse_actors=False,
                                        trial_name_creator=lambda tr: tr.config["trial"]["key"],
                                        trial_dirname_creator=lambda tr: tr.config["trial"]["key"][:120]),
            run_config=tune.RunConfig(name=name, storage_path=str(tune_dir), verbose=0,
                                      callbacks=[recorder], failure_config=tune.FailureConfig(max_failures=0)),
        )
        try:
            tuner.fit()
        except KeyboardInterrupt:
            recorder.interrupted()
            raise
        finally:
            shutil.rmtree(tune_dir, ignore_errors=True)

    # -- the sweep -----------------------------------------------------------------------------
    def run(self) -> int:
        """Run every stage; returns the number of failed trials of this sweep."""
        trials = self.all_trials()
        keys = [t.key for t in trials]
        self.records = self.store.load_all(keys)
        fixed = self.tracker.reconcile(self.store, keys)
        if fixed:
            self.echo(f"resume: logged {fixed} recorded trial(s) that MLflow was missing")
        self.records = self.store.load_all(keys)
        self.write_runs_csv()
        runs = self.tracker.runs()
        for sp in self.plan:
            if sp.status in ("absent", "disabled"):
                self.echo(f"[{sp.name}] skipped ({sp.note})")
                continue
            t_stage = time.monotonic()
            self.tracker.adopt(sp.name, [t.key for t in sp.trials], runs)  # opens the stage's run
            self._run_stage(sp)
            wall = time.monotonic() - t_stage
            self._stage_done(sp.name, wall)
            status = [self.records.get(t.key, {}).get("status") for t in sp.trials]
            self.tracker.close_stage(sp.name, {"trials": len(status), "finished": status.count("finished"),
                                               "failed": status.count("failed"), "wall_s": wall})
        failed = [k for k in keys if self.records.get(k, {}).get("status") == "failed"]
        return len(failed)

    def register(self, label: str, phase) -> None:
        """Register the models of the phase's finished trials (docs/sweeps.md, "Model registry"):
        a CSC per ``csc`` train trial, a policy per ``train`` trial; ``champion`` and the sweep's
        alias go to each model's version of the lowest trained penetration of this sweep."""
        kind = {"csc_train": "csc", "train_policy": "policy"}.get(phase.trials[0].function if phase.trials else "")
        if kind is None:
            return
        recs = [self.records[t.key] for t in phase.trials if self.records.get(t.key, {}).get("status") == "finished"]
        if kind == "policy":
            recs = [r for r in recs if r.get("run_id") and "policy_key" in (r.get("metrics") or {})]
            name_of = {r["key"]: policy_model_name(r["params"]["env"], r["params"]["policy"], r["metrics"]["role"])
                       for r in recs}
            lowest: dict[str, dict] = {}
            for r in sorted(recs, key=lambda r: float(r["metrics"]["trained_penetration"])):
                lowest.setdefault(name_of[r["key"]], r)
            champions = {r["key"] for r in lowest.values()}
        else:
            recs = [r for r in recs if r.get("model_uri")]
            champions = {r["key"] for r in recs}
        registry = self.tracker.registry
        for rec in recs:
            champion = rec["key"] in champions
            try:
                mv, new = (registry.register_csc if kind == "csc" else registry.register_policy)(rec, champion=champion)
                if champion:
                    self.tracker.client.set_tag(self.tracker.sweep_run_id, f"registered.{mv.name}", str(mv.version))
            except Exception as e:  # noqa: BLE001 -- tracking trouble must not stop the sweep; the next run retries
                self.echo(f"  warning: registering the model of {rec['key']} failed: {e}")
                continue
            aliases = f" (aliases champion, {registry.alias})" if champion else ""
            self.echo(f"[{label}] {'registered' if new else 'registered before:'} {mv.name} version {mv.version}{aliases}")

    def _stage_done(self, name: str, wall_s: float) -> None:
        """Print the stage's wall time and keep it in ``<results>/stage_times.json`` (this run's)."""
        self.echo(f"[{name}] stage wall time {format_duration(wall_s)}")
        path = self.store.dir / "stage_times.json"
        try:
            times = json.loads(path.read_text()) if path.is_file() else {}
        except ValueError:
            times = {}
        times[name] = round(wall_s, 1)
        path.write_text(json.dumps(times, indent=1))

    def _run_stage(self, sp) -> None:
        if sp.name == "report":
            self.report()
            return
        reused = STAGES[sp.name].reused(self.sweep, self.tracker.uri)
        for ph in sp.phases:
            done = {t.key for t in ph.trials if self.records.get(t.key, {}).get("status") == "finished"}
            label = sp.name if sp.name == ph.name else f"{sp.name}/{ph.name}"
            skip = [t for t in ph.trials if t.key in reused and t.key not in done]
            if skip:
                self.echo(f"[{label}] {len(skip)} trial(s) not needed: reusing "
                          f"{', '.join(sorted({reused[t.key] for t in skip}))}")
            done |= {t.key for t in skip}
            todo = [t for t in ph.trials if t.key not in done]
            if not ph.trials:
                self.echo(f"[{label}] no trials")
                continue
            if not todo:
                if len(skip) < len(ph.trials):
                    self.echo(f"[{label}] all {len(ph.trials)} trials finished earlier")
            else:
                retry = sum(self.records.get(t.key, {}).get("status") == "failed" for t in todo)
                self.echo(f"[{label}] {len(todo)} of {len(ph.trials)} trials to run"
                          + (f" ({retry} failed before, retried)" if retry else ""))
                self.run_phase(sp.name, ph.name, todo, len(done), len(ph.trials), ph.self_tracked)
            self.register(label, ph)

    def report(self) -> None:
        from endurl.experiments.reports import write_report

        cfg = self.sweep.stages.report
        recs = [self.records[t.key] for t in self.all_trials() if t.key in self.records]
        out = write_report(self.sweep.name, recs, self.store.dir, self.store.trials_dir, figures=cfg.figures)
        files = [self.store.dir / "runs.csv", *out["files"]]
        (self.store.dir / "sweep.json").write_text(json.dumps(self.sweep.model_dump(), indent=1))
        files.append(self.store.dir / "sweep.json")
        copies = self.store.dir / "figures" / "runs"  # per-run figures: already in their own runs
        logged = [f for f in files if Path(f).parent != copies]
        tables = [self.store.dir / n for n in ("table.md", "stabilization.md") if (self.store.dir / n).is_file()]
        note = "\n\n".join(p.read_text() for p in tables)
        self.tracker.log_report(logged, {k: float(v) for k, v in out["summary"].items()}, note=note)
        self.echo(f"[report] {self.store.dir}: runs.csv, table.md, stabilization.md, "
                  f"{sum(Path(f).suffix == '.png' for f in out['files'])} figures; logged as the 'report' run")


def register_named_policies(sweep: Sweep, root: Path, tracker, echo: Callable[[str], None] = print) -> None:
    """Register the policy directories the sweep names (the shipped set, policies/) in its store
    on first use, alias ``shipped`` (docs/sweeps.md, "Model registry"); a tracking failure is a
    warning, never a stop."""
    from endurl.drivers.registry import policy_of
    from endurl.rl.controller import resolve_policies
    from endurl.rl.policy import ACTOR_FILE

    seen: set[Path] = set()
    for _, controller, path in local_policy_dirs(sweep, root):
        for pdir in resolve_policies(policy_of(controller), "ring", str(path)).values():
            pdir = Path(pdir).resolve()
            if pdir in seen or not (pdir / ACTOR_FILE).is_file():
                continue
            seen.add(pdir)
            try:
                mv, new = tracker.registry.register_shipped(pdir, tracker.experiment_id)
            except Exception as e:  # noqa: BLE001 -- tracking trouble must not stop the sweep; the next run retries
                echo(f"  warning: registering {pdir} failed: {e}")
                continue
            echo(f"[policies] {'registered' if new else 'registered before:'} {mv.name} version {mv.version} "
                 f"(alias {SHIPPED}): {pdir}")


def run_sweep(sweep: Sweep, source: str, root: Path = REPO_ROOT, address: str | None = None, fresh: bool = False,
              verbose: bool = False, echo: Callable[[str], None] = print) -> int:
    """Validate availability, then run ``sweep``; returns the number of failed trials."""
    t0 = time.perf_counter()
    try:  # policy directories must exist and models:/ policies name registered versions before anything starts
        check_policy_paths(sweep, root)
        models = resolve_references(sweep, store_dir(sweep, root))
    except ValueError as e:
        raise SweepError(f"{source}: {e}") from None
    plan = build_plan(sweep, models=models)
    err = unavailable_error(plan, source)
    if err is not None:
        raise err
    results = results_dir(sweep, root)
    with sweep_lock(results):
        tracker = Tracker(store_dir(sweep, root), sweep.experiment, sweep.name, description=sweep.description,
                          source=source)
        if fresh:
            n = tracker.delete_runs()
            remove_results(results)
            echo(f"--fresh: removed {results} and deleted {n} MLflow run(s) of experiment {sweep.experiment!r}")
        results.mkdir(parents=True, exist_ok=True)
        note = "\n\n".join(x for x in (sweep.description, f"Sweep file `{source}`; results in `{results}`.") if x)
        tracker.open_sweep(sweep_digest(sweep), note=note, files=[Path(source)])
        register_named_policies(sweep, root, tracker, echo)
        driver = Driver(sweep, source, ResultStore(results), tracker, echo, address, verbose, plan=plan, root=root)
        echo(f"sweep {sweep.name}: results in {results}, MLflow experiment {sweep.experiment!r} at {tracker.uri}")
        status = "KILLED"
        try:
            failed = driver.run()
            status = "FINISHED"
        except Exception:
            status = "FAILED"
            raise
        finally:
            try:
                tracker.close_sweep(status, {"trials": len(driver.all_trials()), "failed": failed}
                                    if status == "FINISHED" else None)
            except Exception as e:  # noqa: BLE001 -- never hides the sweep's own outcome
                echo(f"  warning: could not close the sweep's MLflow run: {e}")
            driver.shutdown()
    wall = time.perf_counter() - t0
    status = f"{failed} trial(s) FAILED (see table.md; rerun to retry them)" if failed else "all trials finished"
    echo(f"sweep {sweep.name} done in {format_duration(wall)}: {status}")
    sys.stdout.flush()
    return failed
