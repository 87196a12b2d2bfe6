"""MLflow tracking of CSCs (docs/method.md §4; docs/sweeps.md) and finding one by configuration.

One MLflow run per CSC, tagged ``stage=csc``, ``env`` and ``config_key`` (:meth:`CSCConfig.key`);
params = the configuration; the collected samples as an MLflow dataset input (digest over
every row, sample counts per target stage: :func:`samples_dataset`); metrics per epoch
(train/val loss and accuracy) and the held-out ``test_accuracy``, class counts and wall times;
the network logged with ``mlflow.pytorch``
(pickle format, with an input example) carrying ``csc_state.pt`` (what
:meth:`CongestionStageClassifier.load` reads); figures: the test confusion matrix and a
k-means + t-SNE cluster plot of a subset of the test inputs (:mod:`endurl.viz.csc`).
A sweep's train stage finds the CSC its csc stage trained or reused with :func:`find_csc`.
"""
from __future__ import annotations

import re
import tempfile
import time
from pathlib import Path
from urllib.parse import urlparse

from endurl.csc.labels import STAGE_NAMES
from endurl.experiments.tracking.store import _sqlite_path, ensure_experiment

_SAFE = re.compile(r"^[A-Za-z0-9_.\-]+$")


def samples_dataset(samples, env: str, config_key: str, source: str | None = None):
    """The collected CSC samples as an MLflow dataset (digest: sha256 over every row; target
    ``label_future``) and the tags of its input: the sample count per target stage (docs/csc.md)."""
    import hashlib
    import warnings

    import mlflow.data
    import pandas as pd

    digest = hashlib.sha256(pd.util.hash_pandas_object(samples, index=False).to_numpy().tobytes()).hexdigest()[:16]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a local path reads as more than one kind of dataset source
        dataset = mlflow.data.from_pandas(samples, source=source, name=f"csc-{env}-samples-{config_key[:8]}",
                                          targets="label_future", digest=digest)
    counts = samples["label_future"].value_counts()
    tags = {f"count.{STAGE_NAMES[int(k)]}": str(int(n)) for k, n in sorted(counts.items())}
    tags["samples"] = str(len(samples))
    return dataset, tags


def log_csc_run(result, config, tracking_uri: str, experiment: str, artifact_root: str | Path | None = None,
                tags: dict | None = None, collection_wall_s: float | None = None,
                cluster_points: int = 1000, samples=None, samples_source: str | None = None) -> str:
    """Log a trained CSC (:class:`CSCTrainResult` of ``config``) as one MLflow run; its id.
    ``samples`` (the collected data it trained on) is logged as the run's training dataset."""
    import matplotlib.pyplot as plt
    import mlflow
    import mlflow.pytorch
    import torch
    from mlflow.entities import Metric

    from endurl.viz.csc import cluster_figure, confusion_figure

    exp_id = ensure_experiment(tracking_uri, experiment, artifact_root)
    key = config.key()
    run_tags = {"stage": "csc", "env": result.env, "config_key": key, **(tags or {})}
    client = mlflow.MlflowClient(tracking_uri)
    with mlflow.start_run(experiment_id=exp_id, run_name=f"csc-{result.env}-{key[:8]}", tags=run_tags) as run:
        run_id = run.info.run_id
        mlflow.log_params(config.params())
        if samples is not None:
            dataset, input_tags = samples_dataset(samples, result.env, key, samples_source)
            mlflow.log_input(dataset, context="training", tags=input_tags)
            mlflow.set_tag("csc.dataset_digest", dataset.digest)
        now = int(time.time() * 1000)
        metrics = [Metric(name, float(row[name]), now, int(row["epoch"]))
                   for row in result.history.to_dict("records")
                   for name in ("train_loss", "train_accuracy", "val_loss", "val_accuracy")]
        for i in range(0, len(metrics), 900):
            client.log_batch(run_id, metrics=metrics[i:i + 900])
        final = {"test_accuracy": result.test_accuracy, "best_epoch": result.best_epoch,
                 "best_val_accuracy": float(result.history["val_accuracy"].max()),
                 "training_wall_s": result.wall_s}
        if collection_wall_s is not None:
            final["collection_wall_s"] = collection_wall_s
        for part, counts in result.class_counts.items():
            final[f"{part}_samples"] = sum(counts.values())
            for stage, n in counts.items():
                final[f"{part}_count_{stage}"] = n
        mlflow.log_metrics(final)
        mlflow.log_dict({"class_counts": result.class_counts, "balance": result.balance_info,
                         "splits": result.splits, "confusion": result.confusion.tolist(),
                         "stages": list(STAGE_NAMES)}, "csc/data.json")
        mlflow.log_text(result.history.to_csv(index=False), "csc/history.csv")
        with tempfile.TemporaryDirectory() as tmp:
            clf = result.classifier
            clf.meta.update({"config_key": key, "run_id": run_id})
            state = clf.save(Path(tmp) / "csc_state.pt")
            mlflow.log_artifact(str(state), "csc")
            # requirements given: inferring them costs seconds and finds nothing more
            mlflow.pytorch.log_model(clf.net, name="model", input_example=result.test_X[:5],
                                     serialization_format="pickle", extra_files=[str(state)],
                                     pip_requirements=[f"torch=={torch.__version__.split('+')[0]}"])
        fig = confusion_figure(result.confusion, f"CSC {result.env}: test accuracy {result.test_accuracy:.3f}")
        mlflow.log_figure(fig, "figures/confusion_matrix.png")
        plt.close(fig)
        fig = cluster_figure(result.test_X, result.test_y, n_points=cluster_points,
                             title=f"CSC {result.env}: t-SNE of held-out zone observations")
        mlflow.log_figure(fig, "figures/clusters.png")
        plt.close(fig)
    return run_id


def model_uri(run_id: str) -> str:
    return f"runs:/{run_id}/model"


def find_existing_csc(tracking_uri: str, env: str, config_key: str) -> str | None:
    """The model URI of the newest finished CSC run with this ``env`` and ``config_key`` in any
    experiment of the store, or None (a missing sqlite store is not created)."""
    for name, value in (("env", env), ("config_key", config_key)):
        if not _SAFE.match(str(value)):
            raise ValueError(f"{name}: unexpected characters in {value!r}")
    path = _sqlite_path(tracking_uri)
    if path is not None and not path.exists():
        return None
    if tracking_uri.startswith("file:") and not Path(urlparse(tracking_uri).path).exists():
        return None
    import mlflow

    client = mlflow.MlflowClient(tracking_uri)
    exp_ids = [e.experiment_id for e in client.search_experiments()]
    if not exp_ids:
        return None
    runs = client.search_runs(
        exp_ids,
        filter_string=(f"tags.stage = 'csc' AND tags.env = '{env}' AND tags.config_key = '{config_key}' "
                       "AND attributes.status = 'FINISHED'"),
        order_by=["attributes.start_time DESC"], max_results=1,
    )
    return model_uri(runs[0].info.run_id) if runs else None


def read_run_summary(tracking_uri: str, uri: str) -> dict:
    """Metrics and tags of the run behind a ``runs:/<id>/…`` URI."""
    import mlflow

    run_id = uri.split("/")[1] if uri.startswith("runs:/") else uri
    run = mlflow.MlflowClient(tracking_uri).get_run(run_id)
    return {"run_id": run_id, "metrics": dict(run.data.metrics), "tags": dict(run.data.tags),
            "params": dict(run.data.params)}


def find_csc(tracking_uri: str | None, experiment: str | None, env: str = "ring") -> str | None:
    """``runs:/<id>/csc/csc_state.pt`` of the newest CSC of ``env`` that the sweep's own ``csc``
    stage trained or reused (a reused CSC's record in ``experiment`` names it by configuration
    key; the trained run may live in another sweep's experiment), or None."""
    if not tracking_uri or not experiment:
        return None
    from mlflow import MlflowClient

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
