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
(docs/sweeps.md, "Finding things in MLflow"); every run carries
:func:`endurl.experiments.tracking.lineage.lineage_tags`. The plan is :mod:`.plan`'s, what runs
in each trial :mod:`.trials`', the record of each trial :mod:`.recorder`'s.

**Processes.** libsumo holds one simulation per process (a second ``libsumo.start`` in a process
fails), and the protocol closes its simulation in ``finally`` (``with Scenario``), so a process
can run one simulation after another. Simulation-only phases (evaluation, stabilisation, CSC
collection) run in **warm workers**: Tune reuses each trial's actor for the next trial
(``reuse_actors``), so the imports (Ray Tune, pandas, libsumo, torch, matplotlib) and the worker's
start are paid once per worker, not once per run. Nothing of a run outlives it: every run builds
its network, controllers and random generators from its own seed, and tests/test_warm_workers.py
checks that a reused worker gives the same metrics as a fresh one. Training trials keep a fresh
process each (their hash seed, their sub-env processes, RLlib's state). A trial that crashes
SUMO takes its worker down; it is recorded as failed, and Tune starts a new worker.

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
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

from endurl.experiments.sweeps.describe import unavailable_error
from endurl.experiments.sweeps.plan import STAGES, StagePlan, Trial, build_plan
from endurl.experiments.sweeps.policies import check_policy_paths, register_named_policies
from endurl.experiments.sweeps.progress import Progress, format_duration
from endurl.experiments.sweeps.recorder import TrialRecorder, short_error, tune_recorder
from endurl.experiments.sweeps.records import REPO_ROOT, ResultStore, remove_results, results_dir, store_dir
from endurl.experiments.sweeps.schema import Sweep, SweepError
from endurl.experiments.tracking.registry import policy_model_name, resolve_references
from endurl.experiments.tracking.runs import Tracker

RATE_STAGES = ("evaluate", "stability", "csc")  # many short trials: their progress line shows runs per minute
FAIL_ENV = "ENDURL_FAIL_TRIALS"


def sweep_digest(sweep: Sweep) -> str:
    """A digest of the validated sweep (its content: comments and key order do not count); the
    sweep's MLflow run is found again by it."""
    return hashlib.sha1(json.dumps(sweep.model_dump(), sort_keys=True).encode()).hexdigest()[:12]


def failing_patterns() -> list[str]:
    return [p.strip() for p in os.environ.get(FAIL_ENV, "").split(",") if p.strip()]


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
def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def _sigterm_as_interrupt() -> None:
    """SIGTERM ends the sweep like Ctrl-C: running trials are marked KILLED, Ray is shut down,
    finished trials stay recorded (the next run resumes)."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_interrupt)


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
        t_tracking = time.perf_counter()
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
        for name in ("timings", "worker"):  # where the trial's time went, and the process that ran it
            if result.get(name):
                extra[name] = result[name]
        rec = self.make_record(t, "finished", metrics=result.get("metrics") or {}, figures=figures,
                               wall_s=result.get("wall_s"), run_id=own_run or run_id, **extra)
        self.store.write(rec)
        self.records[t.key] = rec
        self.write_runs_csv()
        if run_id and not own_run:
            self.tracker.finish(run_id, rec, self.store.record_files(rec))
        rec["tracking_s"] = round(time.perf_counter() - t_tracking, 4)  # this record's files and MLflow run
        self.store.write(rec)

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
                  self_tracked: bool = False, warm_workers: bool = False) -> None:
        """Run ``trials`` as one Tune grid; each is recorded as it ends (:class:`TrialRecorder`).
        ``warm_workers``: Tune reuses each trial's actor for the next (``reuse_actors``)."""
        self.ensure_ray()
        parent = self.tracker.stage_run(stage)
        payload = self.trial_payload(trials, parent)
        progress = Progress(f"{stage}" if stage == phase else f"{stage}/{phase}", total, self.concurrency, previous,
                            rate=stage in RATE_STAGES)
        recorder = tune_recorder(self, {t.key: t for t in trials}, progress, self.tracker.runs(), parent, self_tracked)
        self.echo(progress.line(time.monotonic()))
        self.run_grid(f"{stage}-{phase}", payload, recorder, reuse_workers=warm_workers)

    def trial_payload(self, trials: list[Trial], parent: str | None) -> list[dict]:
        """What each trial's process gets: its function and params, its directory, the tracking
        context, an evaluation trial's request, and whether it must fail (``ENDURL_FAIL_TRIALS``)."""
        patterns = failing_patterns()
        context = {"sweep": self.sweep.name, "root": str(self.root), "tracking_uri": self.tracker.uri,
                   "experiment": self.sweep.experiment,
                   "artifact_root": self.tracker.artifact_root, "trials_dir": str(self.store.trials_dir),
                   "run_tags": self.tracker.run_tags(parent)}
        return [{"key": t.key, "function": t.function, "params": t.params, "context": context,
                 "out_dir": str(self.store.out_dir(t.key)), "request": t.request, "figures": t.figures,
                 "inject_failure": any(fnmatch.fnmatchcase(t.key, p) for p in patterns)} for t in trials]

    def run_grid(self, name: str, payload: list[dict], recorder: TrialRecorder, reuse_workers: bool = False) -> None:
        """One Tune grid over ``payload``: a fresh process per trial, or with ``reuse_workers``
        warm workers that run trial after trial (Tune's ``reuse_actors``)."""
        from ray import tune

        from endurl.experiments.sweeps.trials import run_trial, trial_resources

        tune_dir = self.store.dir / ".tune"
        shutil.rmtree(tune_dir, ignore_errors=True)
        tuner = tune.Tuner(
            tune.with_resources(run_trial, partial(trial_resources, cpus_per_trial=self.sweep.ray.cpus_per_trial)),
            param_space={"trial": tune.grid_search(payload)},
            tune_config=tune.TuneConfig(max_concurrent_trials=self.concurrency, reuse_actors=reuse_workers,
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
                self.run_phase(sp.name, ph.name, todo, len(done), len(ph.trials), ph.self_tracked, ph.warm_workers)
            self.register(label, ph)

    def report(self) -> None:
        from endurl.experiments.reports.write import write_report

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
