"""The MLflow store: its URI (sqlite, ``<store>/mlflow.db``; artifacts in ``<store>/artifacts``),
its experiments (docs/sweeps.md, "Finding things in MLflow") and the downloads from a remote one
(:func:`cached_download`)."""
from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path


def tracking_uri(store_dir: Path) -> str:
    return f"sqlite:///{Path(store_dir).resolve() / 'mlflow.db'}"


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


def cached_download(name: str, download: Callable[[Path], str | Path]) -> Path:
    """``$ENDURL_CACHE/models/<name>``: the directory ``download(into)`` fetched (into the fresh
    path ``into``) and returned, published once; a second process that finds it there uses it."""
    cache = Path(os.environ.get("ENDURL_CACHE", Path.home() / ".cache" / "endurl")) / "models"
    target = cache / name
    if not target.is_dir():
        cache.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{name}-", dir=cache))
        try:
            os.replace(download(tmp / "files"), target)
        except OSError:  # another process published it first
            if not target.is_dir():
                raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return target
