"""A policy from its configuration (docs/method.md §5), as the sweep's ``train`` stage and
``jobs/train_policy.py`` obtain one, in named steps (:func:`train_and_log`):

1. **csc**: the CSC it observes with: a path, an MLflow reference, or ``"auto"`` (the CSC the
   sweep's own ``csc`` stage trained or reused, :func:`endurl.experiments.tracking.csc.find_csc`),
   fetched to a local file only when a policy is trained
   (:func:`endurl.experiments.tracking.fetch.fetch_csc`);
2. **train**: trained, or reused from the policy cache (:func:`endurl.rl.train.train_policy`);
3. **figures**: its training curve beside ``training.csv`` in the policy and, with checkpoint
   selection, ``selection.png`` beside the policy (:mod:`endurl.viz.training`);
4. **log**: with a tracking URI, one MLflow run (:func:`endurl.experiments.tracking.training.log_training_run`).
"""
from __future__ import annotations

from endurl.experiments.tracking.csc import find_csc
from endurl.experiments.tracking.fetch import fetch_csc
from endurl.experiments.tracking.training import log_training_run
from endurl.rl.meta import CURVE_FILE, PROGRESS_FILE, SELECTION_FIGURE, SELECTION_FILE
from endurl.rl.train import TrainResult, train_policy
from endurl.viz.training import selection_figure, training_curve_figure


def train_and_log(policy: str, env: str = "ring", tracking_uri: str | None = None, experiment: str = "train",
                  artifact_root=None, tags: dict | None = None, **train) -> TrainResult:
    """:func:`endurl.rl.train.train_policy` ``(policy, env, **train)`` with the steps of the
    module doc; ``csc="auto"`` takes the CSC of ``experiment``'s own csc stage (none: the
    ground-truth-label fallback). Returns its result with the figures, and ``mlflow_run_id``
    among the metrics when logged."""
    if train.get("csc") == "auto":  # the sweep's own CSC, else the ground-truth-label fallback
        train["csc"] = find_csc(tracking_uri, experiment, env)
    csc = train.get("csc")
    if csc is not None and "csc_file" not in train:
        train["csc_file"] = lambda: fetch_csc(csc, tracking_uri)
    result = train_policy(policy, env=env, **train)
    result.figures = figures(result)
    if tracking_uri:
        result.metrics["mlflow_run_id"] = log_training_run(result, result.spec, tracking_uri, experiment,
                                                           artifact_root, tags)
    return result


def figures(result: TrainResult) -> dict:
    """The training curve (kept beside training.csv in the policy) and, with checkpoint selection,
    the validation of the checkpoints (beside the policy)."""
    spec, policy_dir, out = result.spec, result.policy_dir, {}
    if (policy_dir / PROGRESS_FILE).is_file():
        out["training_curve"] = training_curve_figure(
            policy_dir / PROGRESS_FILE, policy_dir / CURVE_FILE, f"{spec.controller} ({spec.role}, {spec.env}, "
            f"p={spec.trained_penetration:g})")
    if spec.select_seeds and (policy_dir / SELECTION_FILE).is_file():
        out["selection"] = selection_figure(policy_dir / SELECTION_FILE, policy_dir.parent / SELECTION_FIGURE,
                                            result.metrics.get("selected_iteration"))
    return out
