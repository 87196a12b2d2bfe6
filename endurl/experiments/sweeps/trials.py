"""The trial functions of a sweep: what runs inside a Tune trial, one process each (docs/sweeps.md).

A trial function ``fn(params, out_dir, context) -> {"metrics": {...}, "figures": {name: path}}``
runs inside a Tune trial (its own process, :func:`run_trial`) and writes only into its own
``out_dir``; the driver (:mod:`endurl.experiments.sweeps.driver`) does the tracking (``context``
carries the tracking URI and experiment for the few trials that log a model run themselves,
e.g. the CSC, and an evaluation trial's request). Registered functions are looked up by name
(:data:`TRIAL_FUNCTIONS`), never imported from a name the sweep file gives.
"""
from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

from endurl.drivers.registry import policy_of
from endurl.experiments.protocol.request import budget_options
from endurl.experiments.sweeps.policies import local_policy_path

# Core metrics that a successful evaluation must give as finite numbers; NaN there means the
# run went wrong (SUMO error, empty window) and the trial is recorded as failed.
FINITE_METRICS = ("fuel_mpg", "throughput_veh_per_h", "mean_speed")
NO_NAN_METRICS = ("ttc_worst_s", "drac_worst", "cav")


def _plain(value):
    """JSON-able metric value: numpy scalars to Python, NaN kept as float('nan')."""
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):
        value = value.item()
    if isinstance(value, (bool, int, float, str)) or value is None:
        return value
    return str(value)


def check_metrics(metrics: dict) -> None:
    """Raise if a core metric is missing or NaN (the trial is then recorded as failed)."""
    bad = [k for k in FINITE_METRICS if not isinstance(metrics.get(k), (int, float))
           or not math.isfinite(metrics[k])]
    bad += [k for k in NO_NAN_METRICS if isinstance(metrics.get(k), float) and math.isnan(metrics[k])]
    if bad:
        raise FloatingPointError("metrics not finite: " + ", ".join(f"{k}={metrics.get(k)!r}" for k in bad))


def _policy_options(params: dict, context: dict | None = None) -> dict:
    """The learned controllers' options: the policy (a ``models:/`` one as the version the sweep
    pinned), where ``train:<name>`` is looked up, and the sweep's MLflow store."""
    if not params.get("policy"):
        return {}
    out = {"policy": f"models:/{params['policy_version']}" if params.get("policy_version") else params["policy"]}
    local = local_policy_path(out["policy"], Path(context["root"])) if context and context.get("root") else None
    if local is not None:  # a relative directory starts where the sweep's results do, not in the trial's
        out["policy"] = str(local)
    if str(params["policy"]).startswith("train:") and context and context.get("trials_dir"):
        out["trials_dir"] = context["trials_dir"]
    if context and context.get("tracking_uri"):
        out["tracking_uri"] = context["tracking_uri"]
    if params.get("policy_forward"):
        out["policy_forward"] = params["policy_forward"]
    if params.get("train_seed") is not None:
        out["train_seed"] = params["train_seed"]
    return out


def models_used(params: dict, context: dict | None = None) -> dict:
    """What a learned controller's trial loads, for the driver to name the registered versions
    on its run (docs/sweeps.md, "Model registry"): per role the policy's configuration key and the
    CSC it was trained with, and the ``NAME/VERSION`` the sweep pinned. Empty for classic ones."""
    options = _policy_options(params, context)
    if not options:
        return {}
    from endurl.experiments.tracking.fetch import local_policy
    from endurl.rl.controller import resolve_policies
    from endurl.rl.policy import read_policy_info

    controller = params["controller"]
    policy = local_policy(options["policy"], options.get("tracking_uri"))  # a models:/ one: its files
    dirs = resolve_policies(policy_of(controller), params["env"], policy, options.get("trials_dir"),
                            params.get("penetration"), options.get("train_seed"))
    policies = {}
    for role, path in dirs.items():
        meta = read_policy_info(path).meta
        policies[role] = {"key": meta.get("key"), "csc": meta.get("csc")}
    return {"policies": policies, "pinned": params.get("policy_version")}


def evaluate_trial(params: dict, out_dir: Path, context: dict) -> dict:
    """One evaluation run of docs/method.md §7: the trial's request (``context["request"]``, its
    cell and budgets as the plan built and validated them), with the policy it drives where this
    run keeps it, through ``endurl.experiments.protocol.run.evaluate``; figures into ``out_dir``."""
    from endurl.experiments.protocol.run import evaluate

    request = context["request"].model_copy(update={"controller_options": _policy_options(params, context)})
    result = evaluate(request, out_dir=out_dir, figures=context.get("figures", True))
    metrics = {k: _plain(v) for k, v in result.metrics.as_dict().items()}
    check_metrics(metrics)
    (out_dir / "summary.json").write_text(json.dumps(result.summary(), indent=1, default=str))
    return {"metrics": metrics, "figures": {k: str(v) for k, v in (result.figures or {}).items()},
            "models": models_used(params, context), "timings": result.timings}


def stability_trial(params: dict, out_dir: Path, context: dict) -> dict:
    """The minimum-RV search of docs/method.md §6 Table I for one controller and seed.

    The figures in ``out_dir`` are those of the last run tried: the stabilising one when found.
    """
    from endurl.experiments.protocol.stabilization import min_stabilizing_rvs

    options = {**budget_options("ring", params["steps_scale"], params["horizon_s"]),
               **_policy_options(params, context)}
    study = min_stabilizing_rvs(params["controller"], density=params["density"], seed=params["seed"],
                                max_rvs=params["rvs_to"], min_rvs=params["rvs_from"], out_dir=out_dir, **options)
    (out_dir / "study.json").write_text(json.dumps(study.to_dict(), indent=1, default=str))
    metrics = {"min_rvs": study.min_rvs, "stable": study.min_rvs is not None,
               "time_to_stabilize_s": study.time_to_stabilize_s, "stable_mean_speed": study.stable_mean_speed,
               "war": study.war, "rvs_tried": len(study.tried),
               "collisions": sum(int(t.get("collisions") or 0) for t in study.tried)}
    figures = {p.stem: str(p) for p in sorted(out_dir.glob("*.png"))}
    return {"metrics": {k: _plain(v) for k, v in metrics.items()}, "figures": figures,
            "models": models_used(params, context)}


def csc_collect_trial(params: dict, out_dir: Path, context: dict) -> dict:
    """One CSC collection run (docs/method.md §4) written to ``out_dir`` as parquet."""
    import pyarrow.parquet as pq

    from endurl.csc.train import CSCConfig
    from endurl.experiments.training.csc import collect_to_parquet

    config = CSCConfig(**params["config"])
    condition = params.get("density", params.get("inflow"))
    path = collect_to_parquet(config, condition, params["seed"], out_dir)
    return {"metrics": {"samples": pq.ParquetFile(path).metadata.num_rows}, "figures": {}}


def csc_train_trial(params: dict, out_dir: Path, context: dict) -> dict:
    """Train one CSC on its collection trials' files and log it (``endurl.csc``), or reuse the
    CSC already in the store with the same configuration key."""
    from endurl.csc.train import CSCConfig
    from endurl.experiments.tracking.csc import find_existing_csc
    from endurl.experiments.training.csc import train_and_log

    config = CSCConfig(**params["config"])
    tags = {**context.get("run_tags", {}), "trial_key": context["key"], "sweep": context["sweep"], "stage": "csc",
            "phase": "train"}
    if params.get("reuse", True):
        uri = find_existing_csc(context["tracking_uri"], config.env, config.key())
        if uri is not None:
            return {"metrics": {"reused": True}, "figures": {}, "run_id": None, "model_uri": uri}
    trials_dir = Path(context["trials_dir"])
    paths = [p for key in params["collection_trials"] for p in sorted((trials_dir / key).glob("*.parquet"))]
    if len(paths) != len(params["collection_trials"]):
        raise FileNotFoundError(f"CSC training: {len(paths)} sample files for {len(params['collection_trials'])} "
                                f"collection runs in {trials_dir}")
    outcome = train_and_log(config, paths, context["tracking_uri"], context["experiment"],
                            artifact_root=context.get("artifact_root"), tags=tags)
    metrics = {"test_accuracy": outcome.test_accuracy, "training_wall_s": outcome.training_wall_s, "reused": False}
    (out_dir / "csc.json").write_text(json.dumps({"model_uri": outcome.model_uri, "run_id": outcome.run_id,
                                                  "config_key": outcome.config_key,
                                                  "class_counts": outcome.class_counts}, indent=1, default=str))
    return {"metrics": {k: _plain(v) for k, v in metrics.items()}, "figures": {}, "run_id": outcome.run_id,
            "model_uri": outcome.model_uri}


def train_policy_trial(params: dict, out_dir: Path, context: dict) -> dict:
    """One PPO policy (docs/method.md §5) through ``endurl.experiments.training.policy.train_and_log``:
    reused from the policy cache or trained, and logged as its own MLflow run (checkpoint,
    progress, curves; tags stage=train, env, policy)."""
    from endurl.experiments.training.policy import train_and_log

    # lineage and the parent (stage) run come from the driver (docs/sweeps.md, "Finding things in MLflow")
    tags = {**context.get("run_tags", {}), "trial_key": context["key"], "sweep": context["sweep"]} if "key" in context else {}
    params = {k: v for k, v in params.items() if k != "selection_format"}  # in the trial key only
    from endurl.experiments.protocol.selection import checkpoint_validator

    validator = checkpoint_validator if params.get("select_seeds") else None
    out = train_and_log(out_dir=out_dir, tracking_uri=context.get("tracking_uri"),
                        experiment=context.get("experiment", "train"), artifact_root=context.get("artifact_root"),
                        tags=tags, csc="auto", validator=validator, on_iteration=context.get("report"), **params)
    return {"metrics": {k: _plain(v) for k, v in out.metrics.items()},
            "figures": {k: str(v) for k, v in out.figures.items()}, "run_id": out.metrics.get("mlflow_run_id")}


TRIAL_FUNCTIONS: dict[str, Callable[[dict, Path, dict], dict]] = {
    "evaluate": evaluate_trial,
    "stability": stability_trial,
    "csc_collect": csc_collect_trial,
    "csc_train": csc_train_trial,
    "train_policy": train_policy_trial,
}


class InjectedFailure(RuntimeError):
    """Raised by a trial the driver marked to fail (``ENDURL_FAIL_TRIALS``, for testing the platform)."""


def trial_resources(config: dict, cpus_per_trial: float):
    """The Tune resources of a trial: ``cpus_per_trial``, and for a training trial with remote env
    runners one placement-group bundle per runner (``endurl.rl.loop.trial_resources``)."""
    from endurl.rl.loop import trial_resources as training_resources

    spec = config["trial"]
    runners = spec["params"].get("num_env_runners", 0) if spec["function"] == "train_policy" else 0
    return training_resources(runners, spec["params"].get("cpus_per_env_runner", 1.0), cpus_per_trial)


_WORKER = {"started": time.time(), "trials": 0}  # this worker process: when it started, trials it ran


def run_trial(config: dict) -> dict:
    """The Tune trainable: run one trial in this worker process and return its outputs, with the
    process (``worker``: pid, its start, how many trials it ran before this one: a warm worker
    has run others)."""
    spec = config["trial"]
    if spec.get("inject_failure"):
        raise InjectedFailure(f"injected failure for trial {spec['key']} (ENDURL_FAIL_TRIALS)")
    out_dir = Path(spec["out_dir"])
    out_dir.mkdir(parents=True, exist_ok=True)
    fn = TRIAL_FUNCTIONS[spec["function"]]
    t0 = time.perf_counter()
    worker = {"pid": os.getpid(), "started": _WORKER["started"], "trials_before": _WORKER["trials"]}
    _WORKER["trials"] += 1
    from ray import tune

    def report(progress: dict) -> None:  # how far a long trial is, for the driver's progress line
        tune.report({"progress": progress})

    out = fn(spec["params"], out_dir, {**spec.get("context", {}), "key": spec["key"], "report": report,
                                       "request": spec.get("request"), "figures": spec.get("figures", True)})
    return {"endurl": {**out, "metrics": out.get("metrics", {}), "figures": out.get("figures", {}),
                       "wall_s": time.perf_counter() - t0, "worker": worker}}
