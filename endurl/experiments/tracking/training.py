"""A policy's training as an MLflow run (docs/sweeps.md, "Finding things in MLflow"): the policy
directory, its per-iteration curves (``train/…``, step = env steps), the validations of its
checkpoints (``validation/…``) and its figures; tags ``stage=train``, ``env``, ``policy``."""
from __future__ import annotations

import json
import math
from pathlib import Path

from endurl.rl.config import TrainSpec
from endurl.rl.meta import PROGRESS_FILE, SELECTION_FILE
from endurl.rl.train import TrainResult

# per-iteration values logged to MLflow (step = env steps)
MLFLOW_CURVES = ("return_mean", "return_mean_unscaled", "vf_explained_var", "vf_loss", "entropy", "action_std_mps2",
                 "mean_kl", "steps_per_s")


def log_training_run(result: TrainResult, spec: TrainSpec, tracking_uri: str, experiment: str,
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
