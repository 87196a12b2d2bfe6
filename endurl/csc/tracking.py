"""MLflow tracking of CSCs (docs/method.md §4; docs/sweeps.md) and finding one by configuration.

One MLflow run per CSC, tagged ``stage=csc``, ``env`` and ``config_key`` (:meth:`CSCConfig.key`);
params = the configuration; the collected samples as an MLflow dataset input (digest over
every row, sample counts per target stage: :func:`samples_dataset`); metrics per epoch
(train/val loss and accuracy) and the held-out ``test_accuracy``, class counts and wall times;
the network logged with ``mlflow.pytorch``
(pickle format, with an input example) carrying ``csc_state.pt`` (what
:meth:`CongestionStageClassifier.load` reads); figures: the test confusion matrix and a
k-means + t-SNE cluster plot of a subset of the test inputs (scikit-learn).
"""
from __future__ import annotations

import re
import tempfile
import time
from pathlib import Path
from urllib.parse import urlparse

import numpy as np

from endurl.csc.labels import N_STAGES, STAGE_NAMES

_SAFE = re.compile(r"^[A-Za-z0-9_.\-]+$")


def default_tracking_uri(root: str | Path) -> str:
    """``sqlite:///<root>/mlruns/mlflow.db`` (absolute)."""
    return f"sqlite:///{(Path(root).resolve() / 'mlruns' / 'mlflow.db')}"


def default_artifact_root(root: str | Path) -> Path:
    return Path(root).resolve() / "mlruns" / "artifacts"


def _sqlite_path(tracking_uri: str) -> Path | None:
    if tracking_uri.startswith("sqlite:///"):
        return Path(tracking_uri[len("sqlite:///"):])
    return None


def ensure_experiment(tracking_uri: str, name: str, artifact_root: str | Path | None = None) -> str:
    """The id of experiment ``name``, created (artifacts under ``artifact_root/name``) if new."""
    import mlflow

    path = _sqlite_path(tracking_uri)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
    mlflow.set_tracking_uri(tracking_uri)
    client = mlflow.MlflowClient(tracking_uri)
    exp = client.get_experiment_by_name(name)
    if exp is not None:
        return exp.experiment_id
    location = None
    if artifact_root is not None:
        root = Path(artifact_root).resolve() / name
        root.mkdir(parents=True, exist_ok=True)
        location = root.as_uri()
    return client.create_experiment(name, artifact_location=location)


# -- figures ----------------------------------------------------------------------------------
def confusion_figure(confusion: np.ndarray, title: str):
    """Counts of true (rows) × predicted (columns) stages."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from sklearn.metrics import ConfusionMatrixDisplay

    fig, ax = plt.subplots(figsize=(7, 6))
    ConfusionMatrixDisplay(confusion, display_labels=list(STAGE_NAMES)).plot(
        ax=ax, values_format="d", colorbar=False, cmap="Blues", xticks_rotation=45)
    ax.set_title(title)
    fig.tight_layout()
    return fig


def cluster_figure(X: np.ndarray, y: np.ndarray, n_points: int = 1000, seed: int = 0, title: str = ""):
    """k-means (k = 6) of a subset of zone observations, shown on their t-SNE embedding, next
    to the same points coloured by their true stage (how well the inputs separate the stages)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from sklearn.cluster import KMeans
    from sklearn.manifold import TSNE
    from threadpoolctl import threadpool_limits

    rng = np.random.default_rng(seed)
    idx = rng.choice(len(y), size=min(n_points, len(y)), replace=False)
    Xs, ys = X[idx], y[idx]
    # one BLAS/OpenMP thread: on a shared 2-core machine more threads made t-SNE ~5× slower
    with threadpool_limits(1):
        clusters = KMeans(n_clusters=N_STAGES, n_init=10, random_state=seed).fit_predict(Xs)
        emb = TSNE(n_components=2, init="pca", perplexity=min(30.0, max(5.0, len(ys) / 10)),
                   random_state=seed, n_jobs=1).fit_transform(Xs)
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.5))
    cmap = plt.get_cmap("tab10")
    for k in range(N_STAGES):
        m = clusters == k
        axes[0].scatter(emb[m, 0], emb[m, 1], s=6, color=cmap(k), label=f"cluster {k}")
        m = ys == k
        axes[1].scatter(emb[m, 0], emb[m, 1], s=6, color=cmap(k), label=STAGE_NAMES[k])
    axes[0].set_title("k-means clusters (k = 6)")
    axes[1].set_title("true stage (t + 10)")
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
        ax.legend(markerscale=3, fontsize=8, loc="best")
    fig.suptitle(title or f"t-SNE of {len(ys)} zone observations")
    fig.tight_layout()
    return fig


# -- logging ----------------------------------------------------------------------------------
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
